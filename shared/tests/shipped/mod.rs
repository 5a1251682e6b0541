//! The shipped configs (`configs/*.toml`) with a test's edits: each `(from, to)` must occur in
//! the resolved text (every key written out, as `smtgps config show` prints it), so a changed
//! config fails loudly instead of silently testing something else.

use std::path::Path;

use smtgps_shared::config::Config;

/// `configs/<file>` with every `from` replaced by its `to`, parsed as `<name>`.
pub fn shipped_config(file: &str, edits: &[(&str, &str)], name: &str) -> Config {
    let path = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../configs")
        .join(file);
    let (_, mut text) = Config::load_resolved(&path, &[]).expect("shipped config");
    for (from, to) in edits {
        assert!(text.contains(from), "{from} not in {}", path.display());
        text = text.replace(from, to);
    }
    Config::parse(&text, Path::new(name)).expect("config")
}
