//! The binary's command line. (This integration test also makes `cargo test --workspace` build
//! the `smtgps-dynamics-fitter` executable next to `smtgps`, where the supervisor's end-to-end tests
//! look for it.)

use std::process::Command;

#[test]
fn a_missing_config_is_a_clear_error() {
    let o = Command::new(env!("CARGO_BIN_EXE_smtgps-dynamics-fitter"))
        .args([
            "--config",
            "/nonexistent/smtgps.toml",
            "--run",
            "cli-test",
            "--epoch",
            "1",
        ])
        .output()
        .unwrap();
    assert!(!o.status.success());
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(stderr.contains("/nonexistent/smtgps.toml"), "{stderr}");
}

#[test]
fn missing_arguments_are_named() {
    let o = Command::new(env!("CARGO_BIN_EXE_smtgps-dynamics-fitter"))
        .output()
        .unwrap();
    assert!(!o.status.success());
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(stderr.contains("--config"), "{stderr}");
}
