#!/usr/bin/env bash
# The fault-injection study: SCHEDULES seeded schedules (1–3 faults each: kill -9 of a random
# worker, of the supervisor, or of the whole process group, at random moments; after the last
# two the run goes on with --resume) on CONFIG, each checked against one undisturbed run's
# results.csv and for iceoryx2 nodes or services left behind. One line per schedule, then the
# total; the lines also go to OUT/study.txt.
#
#   scripts/fault-study.sh OUT [CONFIG] [SCHEDULES]
#   scripts/fault-study.sh /tmp/faults-peg configs/peg.toml 30
#
# Builds in release first (the test spawns the real binaries).
set -euo pipefail
if [ $# -lt 1 ]; then
  sed -n '2,10p' "$0" >&2
  exit 2
fi
root="$(cd "$(dirname "$0")/.." && pwd)"
out=$1 config=${2:-$root/configs/peg.toml} schedules=${3:-30}
mkdir -p "$out"
config="$(cd "$(dirname "$config")" && pwd)/$(basename "$config")"
out="$(cd "$out" && pwd)"
cd "$root"
cargo build --release --workspace
SMTGPS_FAULT_CONFIG="$config" SMTGPS_FAULT_SCHEDULES="$schedules" SMTGPS_FAULT_OUT="$out" \
  cargo test --release -p smtgps --test e2e fault_injection_study -- --ignored --nocapture \
  2>&1 | grep -E '^schedule|schedules gave|panicked|test result'
