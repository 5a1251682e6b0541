//! Bad bytes in the files a run reads (docs/design.md §2): a checkpoint cut short or with any
//! bytes changed, and a config with any value replaced, a line dropped or repeated, or cut
//! short. Each gets an error or loads, never a panic; a checkpoint that loads is exactly the
//! bytes it was read from (written again, the same file).

use std::path::Path;

use proptest::prelude::*;
use smtgps_shared::config::Config;
use smtgps_shared::policy::{PolicyConfig, PolicyLearner, TaskData};

/// A small trained learner's file: two tasks, so it holds anchors, Adam's state and a
/// normalisation.
fn checkpoint() -> Vec<u8> {
    let config = PolicyConfig {
        hidden: vec![6, 5],
        steps_per_task: 3,
        batch_size: 4,
        ..PolicyConfig::default()
    };
    let mut learner = PolicyLearner::new(2, 1, config).unwrap();
    let obs: Vec<f64> = (0..16).map(|i| (i as f64 * 0.37).sin()).collect();
    let targets: Vec<f64> = (0..8).map(|i| (i as f64 * 0.11).cos()).collect();
    let data = TaskData::new(2, 1, obs, targets, vec![2.0; 8]).unwrap();
    learner.train_task(&data).unwrap();
    learner.train_task(&data).unwrap();
    learner.to_bytes()
}

/// One change to a file's bytes.
#[derive(Debug, Clone)]
enum Edit {
    /// Cut it at this share of its length.
    Cut(f64),
    /// Set the byte at this share of the length.
    Byte(f64, u8),
    /// Write a u64 (a length, say) at this share of the length.
    Word(f64, u64),
}

fn edit() -> impl Strategy<Value = Edit> {
    prop_oneof![
        (0.0..1.0f64).prop_map(Edit::Cut),
        (0.0..1.0f64, any::<u8>()).prop_map(|(p, b)| Edit::Byte(p, b)),
        (
            0.0..1.0f64,
            prop_oneof![
                any::<u64>(),
                0u64..100,
                Just(u64::MAX),
                Just(1 << 61),
                Just(usize::MAX as u64 / 8 + 1)
            ]
        )
            .prop_map(|(p, w)| Edit::Word(p, w)),
    ]
}

fn apply(bytes: &mut Vec<u8>, e: &Edit) {
    let at = |p: f64, len: usize| ((p * len as f64) as usize).min(len.saturating_sub(1));
    match *e {
        Edit::Cut(p) => bytes.truncate(at(p, bytes.len())),
        Edit::Byte(p, b) if !bytes.is_empty() => {
            let i = at(p, bytes.len());
            bytes[i] = b;
        }
        Edit::Word(p, w) if bytes.len() >= 8 => {
            let i = at(p, bytes.len() - 7);
            bytes[i..i + 8].copy_from_slice(&w.to_le_bytes());
        }
        // Too short for the edit: left as it is.
        Edit::Byte(..) | Edit::Word(..) => {}
    }
}

/// A config value or line change.
#[derive(Debug, Clone)]
enum ConfigEdit {
    /// Replace the value of the key on this share of the lines.
    Value(f64, &'static str),
    /// Drop that line.
    Drop(f64),
    /// Write that line twice.
    Twice(f64),
    /// Cut the text at this share of its length.
    Cut(f64),
}

const VALUES: &[&str] = &[
    "nan",
    "inf",
    "-inf",
    "-1",
    "0",
    "1e308",
    "-1e308",
    "99999999999999999999",
    "18446744073709551615",
    "\"x\"",
    "[]",
    "[nan]",
    "[1.0, -1.0, 1e308]",
    "true",
    "{}",
    "[[0.5, nan]]",
    "1.5",
    "-0.0",
];

fn config_edit() -> impl Strategy<Value = ConfigEdit> {
    prop_oneof![
        4 => (0.0..1.0f64, prop::sample::select(VALUES)).prop_map(|(p, v)| ConfigEdit::Value(p, v)),
        1 => (0.0..1.0f64).prop_map(ConfigEdit::Drop),
        1 => (0.0..1.0f64).prop_map(ConfigEdit::Twice),
        1 => (0.0..1.0f64).prop_map(ConfigEdit::Cut),
    ]
}

fn apply_config(text: &str, e: &ConfigEdit) -> String {
    let lines: Vec<&str> = text.lines().collect();
    if lines.is_empty() {
        return text.to_string();
    }
    let at = |p: f64| ((p * lines.len() as f64) as usize).min(lines.len() - 1);
    match *e {
        ConfigEdit::Value(p, v) => {
            // The nearest assignment at or after that line.
            let mut out: Vec<String> = lines.iter().map(|l| l.to_string()).collect();
            if let Some(i) = (at(p)..lines.len()).find(|&i| lines[i].contains(" = ")) {
                let key = lines[i].split(" = ").next().unwrap_or("");
                out[i] = format!("{key} = {v}");
            }
            out.join("\n")
        }
        ConfigEdit::Drop(p) => {
            let i = at(p);
            lines
                .iter()
                .enumerate()
                .filter(|(j, _)| *j != i)
                .map(|(_, l)| *l)
                .collect::<Vec<_>>()
                .join("\n")
        }
        ConfigEdit::Twice(p) => {
            let i = at(p);
            let mut out: Vec<&str> = lines.clone();
            out.insert(i, lines[i]);
            out.join("\n")
        }
        ConfigEdit::Cut(p) => {
            let n = (p * text.len() as f64) as usize;
            let mut n = n.min(text.len());
            while !text.is_char_boundary(n) {
                n -= 1;
            }
            text[..n].to_string()
        }
    }
}

fn shipped(name: &str) -> String {
    std::fs::read_to_string(
        Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../configs")
            .join(name),
    )
    .unwrap()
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
    fn a_damaged_checkpoint_is_refused_or_reads_back_as_itself(edits in prop::collection::vec(edit(), 1..4)) {
        let good = checkpoint();
        let mut bytes = good.clone();
        for e in &edits {
            apply(&mut bytes, e);
        }
        if let Ok(l) = PolicyLearner::from_bytes(&bytes, None) {
            // The version field decides the layout; with it kept, what loads is what was read.
            if bytes.get(8..12) == good.get(8..12) {
                prop_assert_eq!(l.to_bytes(), bytes);
            }
        }
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: cases(30_000), ..ProptestConfig::default() })]

    #[test]
    fn a_damaged_config_is_refused_or_loads(
        peg in any::<bool>(),
        edits in prop::collection::vec(config_edit(), 1..4),
    ) {
        let mut text = shipped(if peg { "peg.toml" } else { "pendulum.toml" });
        for e in &edits {
            text = apply_config(&text, e);
        }
        // Never a panic; a config that loads has passed its range checks.
        let _ = Config::parse(&text, Path::new("fuzzed.toml"));
    }
}
