//! The binary's command line. (This integration test also makes `cargo test --workspace` build
//! the `smtgps-ewc-learner` executable next to `smtgps`, where the supervisor's end-to-end tests
//! look for it.)

smtgps_process::cli_tests!(env!("CARGO_BIN_EXE_smtgps-ewc-learner"));
