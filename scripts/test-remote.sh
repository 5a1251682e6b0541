#!/usr/bin/env bash
# Samplers on other machines, tested on this one: builds smtgps with the `remote` feature
# (iceoryx2's link tunnel over Zenoh; about 12 minutes the first time on 2 cores) into its own
# target directory, so the default build stays as it is, and runs the two-domain tests of
# processes/smtgps/tests/remote.rs: a run in one iceoryx2 domain, a sampler in another,
# two `smtgps tunnel`s between them over loopback TCP.
#
#   scripts/test-remote.sh            # build and test
#   SMTGPS_REMOTE_TARGET=DIR scripts/test-remote.sh
set -euo pipefail
cd "$(dirname "$0")/.."
target=${SMTGPS_REMOTE_TARGET:-target/remote}
export CARGO_TARGET_DIR=$target
start=$(date +%s)
cargo build --release --workspace --features smtgps/remote
built=$(date +%s)
cargo test --release -p smtgps --features remote --test remote -- --test-threads=1 --nocapture
echo "test-remote: build $((built - start)) s, tests $(($(date +%s) - built)) s (target $target)"
