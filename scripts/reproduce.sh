#!/usr/bin/env bash
# Regenerates the paper's results (Tables II-III, Figs 4-5) into results/ (or the folder given):
# pendulum 5 seeds (SMT-GPS and DDPG), peg 3 seeds (SMT-GPS and Policy1). Complete runs under
# results/runs/ are reused, so a second call only redraws; Ctrl-C leaves partial, readable outputs.
set -euo pipefail
cd "$(dirname "$0")/.."
out="${1:-results}"
cargo build --release --workspace
target/release/smtgps experiment all --out "$out" --seeds 5 --peg-seeds 3
