#!/usr/bin/env bash
# Runs every benchmark (single-threaded figures; see README "Benchmarks").
# Reference timings of the GPS Python code are in ../shared/reference/README.md; the LQR and
# dynamics benches run the same reference cases and print the ratio.
set -euo pipefail
cd "$(dirname "$0")/.."
cargo bench -p smtgps-sim --bench env_steps -- --measurement-time 3
cargo bench -p smtgps-shared --bench lqr -- --measurement-time 3
cargo bench -p smtgps-shared --bench dynamics -- --measurement-time 3
cargo bench -p smtgps-shared --bench policy -- --measurement-time 3
cargo bench -p smtgps-wire --bench handoff
