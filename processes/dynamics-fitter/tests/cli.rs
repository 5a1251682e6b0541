//! The binary's command line. (This integration test also makes `cargo test --workspace` build
//! the `smtgps-dynamics-fitter` executable next to `smtgps`, where the supervisor's end-to-end tests
//! look for it.)

use smtgps_process::cli_check;

#[test]
fn a_missing_config_is_a_clear_error() {
    cli_check::assert_missing_config_is_named(env!("CARGO_BIN_EXE_smtgps-dynamics-fitter"));
}

#[test]
fn missing_arguments_are_named() {
    cli_check::assert_missing_arguments_are_named(env!("CARGO_BIN_EXE_smtgps-dynamics-fitter"));
}
