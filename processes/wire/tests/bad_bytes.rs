//! Bad bytes on the channels (docs/design.md §2): whatever a message's header says and however
//! long its payload, the subscriber's checks give an error or pass, never panic, and a message
//! that passes splits into exactly the parts its header's dimensions name (no read out of
//! bounds). The headers are drawn around valid ones (each field kept, perturbed or arbitrary),
//! so that both outcomes are exercised.

use proptest::prelude::*;
use smtgps_shared::shape::Shape;
use smtgps_wire::{
    Channel, Expect, Header, Layout, SCHEMA_VERSION, split_controller, split_dynamics,
    split_trajectory, validate,
};

/// A u32 near `good`: itself, off by a little, or anything.
fn near_u32(good: u32) -> impl Strategy<Value = u32> {
    prop_oneof![
        3 => Just(good),
        1 => (0u32..4).prop_map(move |d| good.wrapping_add(d).wrapping_sub(2)),
        1 => any::<u32>(),
    ]
}

/// A (channel, expectation, header, payload length) around a valid message of a run of shape
/// (t, dx, du).
fn message() -> impl Strategy<Value = (Channel, Expect, Header, usize)> {
    (
        0..Channel::ALL.len(),
        (1usize..60, 1usize..12, 1usize..8),
        any::<bool>(),
        any::<u64>(),
    )
        .prop_flat_map(|(c, (t, dx, du), pinned, epoch)| {
            let channel = Channel::ALL[c];
            let shape = Shape::new(t, dx, du);
            let good_len = Layout::of(channel.kind())
                .and_then(|l| l.checked_len(shape))
                .unwrap_or(t * dx);
            let expect = if pinned {
                Expect::shape(shape).with_run_epoch(epoch)
            } else {
                Expect::any()
            };
            (
                Just(channel),
                Just(expect),
                near_u32(SCHEMA_VERSION),
                near_u32(channel.kind().as_u32()),
                prop_oneof![3 => Just(epoch), 1 => any::<u64>()],
                near_u32(t as u32),
                near_u32(dx as u32),
                near_u32(du as u32),
                prop_oneof![3 => Just(good_len), 1 => 0usize..4096],
                prop_oneof![3 => Just(None), 1 => any::<u64>().prop_map(Some)],
            )
                .prop_map(
                    move |(
                        channel,
                        expect,
                        version,
                        kind,
                        run_epoch,
                        t,
                        dx,
                        du,
                        len,
                        header_len,
                    )| {
                        let header = Header {
                            schema_version: version,
                            kind,
                            run_epoch,
                            t,
                            dx,
                            du,
                            len: header_len.unwrap_or(len as u64),
                            ..Header::default()
                        };
                        (channel, expect, header, len)
                    },
                )
        })
}

/// Cases per property: `default`, or `SMTGPS_FUZZ_CASES` for a longer search.
fn cases(default: u32) -> u32 {
    std::env::var("SMTGPS_FUZZ_CASES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

proptest! {
    #![proptest_config(ProptestConfig { cases: cases(100_000), ..ProptestConfig::default() })]

    #[test]
    fn a_message_is_refused_or_splits_within_its_payload((channel, expect, header, len) in message()) {
        // Never a panic; an accepted message's parts lie within its payload.
        if validate(channel, &expect, &header, len).is_ok() {
            let payload = vec![0.0; len];
            let s = header.shape();
            match Layout::of(channel.kind()) {
                Some(Layout::Trajectory) => {
                    let p = split_trajectory(&payload, s).expect("accepted");
                    prop_assert_eq!(p.xs.len() + p.us.len() + p.costs.len(), len);
                    prop_assert_eq!(p.xs.len(), s.t * s.dx);
                }
                Some(Layout::Controller) => {
                    let p = split_controller(&payload, s).expect("accepted");
                    prop_assert_eq!(p.gain.len(), s.t * s.du * s.dx);
                }
                Some(Layout::Dynamics) => {
                    let p = split_dynamics(&payload, s).expect("accepted");
                    prop_assert_eq!(p.fm.len(), s.t * s.dx * (s.dx + s.du));
                }
                Some(Layout::Vector) | None => prop_assert_eq!(header.len, len as u64),
            }
        }
    }

    /// The splitters alone, on any dimensions and any length (overflowing products included):
    /// an error or parts within the slice.
    #[test]
    fn the_splitters_never_read_past_the_payload(
        t in prop_oneof![0usize..70, any::<u32>().prop_map(|v| v as usize)],
        dx in prop_oneof![0usize..20, any::<u32>().prop_map(|v| v as usize)],
        du in prop_oneof![0usize..20, any::<u32>().prop_map(|v| v as usize)],
        len in 0usize..3000,
    ) {
        let payload = vec![0.0; len];
        let s = Shape::new(t, dx, du);
        if let Ok(p) = split_trajectory(&payload, s) {
            prop_assert_eq!(p.xs.len() + p.us.len() + p.costs.len(), len);
        }
        if let Ok(p) = split_controller(&payload, s) {
            prop_assert!(p.gain.len() + p.bias.len() <= len);
        }
        if let Ok(p) = split_dynamics(&payload, s) {
            prop_assert!(p.fm.len() + p.fv.len() <= len);
        }
    }
}
