//! The global policy's payload on the `policy` channel: one vector
//! `[θ | normalisation scale (dO) | normalisation bias (dO) | variance (dU)]`, with the layer
//! sizes `[dX, hidden…, dU]` known to every process from the shared config.

use smtgps_shared::config::Config;
use smtgps_shared::policy::{Features, GlobalPolicy, MlpLayout, Normalization, PolicyError};
use smtgps_shared::shape::Shape;

/// The policy network's layout from the config's `[policy] hidden` and the run's shape.
pub fn policy_layout(config: &Config, shape: Shape) -> Result<MlpLayout, PolicyError> {
    let mut sizes = vec![config.policy().features.dim(shape.dx)];
    sizes.extend_from_slice(&config.policy().hidden);
    sizes.push(shape.du);
    MlpLayout::with_activation(&sizes, config.policy().activation)
}

/// The payload length for `layout`.
pub fn policy_len(layout: &MlpLayout) -> usize {
    layout.n_params() + 2 * layout.n_inputs() + layout.n_outputs()
}

/// The payload's parts, in order (one memcpy each into the loan).
pub fn policy_parts(p: &GlobalPolicy) -> [&[f64]; 4] {
    [
        p.theta(),
        &p.normalization().scale,
        &p.normalization().bias,
        p.variance(),
    ]
}

/// A runnable policy from a received payload (checked: lengths, finiteness, variance > 0).
pub fn policy_from_payload(
    features: Features,
    d_state: usize,
    layout: &MlpLayout,
    payload: &[f64],
) -> Result<GlobalPolicy, PolicyError> {
    let (np, d, du) = (layout.n_params(), layout.n_inputs(), layout.n_outputs());
    if payload.len() != policy_len(layout) {
        return Err(PolicyError::Dimension {
            what: "policy payload length (θ + 2·dO + dU)",
            expected: policy_len(layout),
            got: payload.len(),
        });
    }
    let theta = payload[..np].to_vec();
    let scale = payload[np..np + d].to_vec();
    let bias = payload[np + d..np + 2 * d].to_vec();
    let variance = payload[np + 2 * d..np + 2 * d + du].to_vec();
    GlobalPolicy::new(
        features,
        d_state,
        layout.clone(),
        theta,
        Normalization { scale, bias },
        variance,
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use smtgps_shared::policy::{PolicyConfig, PolicyLearner};

    #[test]
    fn policy_round_trips_through_the_payload() {
        let learner = PolicyLearner::new(
            2,
            1,
            PolicyConfig {
                hidden: vec![5, 4],
                ..PolicyConfig::default()
            },
        )
        .unwrap();
        let p = learner.policy();
        let payload: Vec<f64> = policy_parts(&p).concat();
        assert_eq!(payload.len(), policy_len(p.layout()));
        let q = policy_from_payload(Features::State, 2, p.layout(), &payload).unwrap();
        assert_eq!(p, q);
        assert!(policy_from_payload(Features::State, 2, p.layout(), &payload[1..]).is_err());
    }
}
