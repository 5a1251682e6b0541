//! Checks of a worker binary's command line, shared by every worker's `tests/cli.rs`.
//!
//! (Each worker keeps a `tests/cli.rs` of its own: an integration test is what makes
//! `cargo test --workspace` build that worker's executable next to `smtgps`, where the
//! supervisor's end-to-end tests look for it.)

use std::process::Command;

/// A config file that does not exist is an error naming the file.
pub fn assert_missing_config_is_named(bin: &str) {
    let missing = "/nonexistent/smtgps.toml";
    let o = Command::new(bin)
        .args(["--config", missing, "--run", "cli-test", "--epoch", "1"])
        .output()
        .unwrap_or_else(|e| panic!("cannot run {bin}: {e}"));
    assert!(!o.status.success(), "{bin} accepted a missing config");
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(stderr.contains(missing), "{stderr}");
}

/// Running without arguments is an error naming the required `--config`.
pub fn assert_missing_arguments_are_named(bin: &str) {
    let o = Command::new(bin)
        .output()
        .unwrap_or_else(|e| panic!("cannot run {bin}: {e}"));
    assert!(!o.status.success(), "{bin} ran without arguments");
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(stderr.contains("--config"), "{stderr}");
}

/// Both checks as the `#[test]` functions of a worker's `tests/cli.rs`, for the executable at
/// `$bin` (`env!("CARGO_BIN_EXE_<name>")` of that test).
#[macro_export]
macro_rules! cli_tests {
    ($bin:expr) => {
        #[test]
        fn a_missing_config_is_a_clear_error() {
            $crate::cli_check::assert_missing_config_is_named($bin);
        }

        #[test]
        fn missing_arguments_are_named() {
            $crate::cli_check::assert_missing_arguments_are_named($bin);
        }
    };
}
