#!/usr/bin/env bash
# The resume table (docs/design.md §2, "resume from any moment"): one undisturbed run of CONFIG,
# then MOMENTS runs each killed with kill -9 at an evenly spread moment of its wall time (the
# supervisor alone, or with --group the whole process group: a power cut) and continued with
# `smtgps run --resume`. One line per moment: when, from where it resumed, and whether
# results.csv, results.md and every checkpoint equal the undisturbed run's; then the total.
#
#   scripts/kill-resume-study.sh OUT CONFIG MOMENTS [--group]
#   scripts/kill-resume-study.sh /tmp/kr-peg configs/peg.toml 10
#
# Build first: cargo build --release --workspace.
set -euo pipefail
if [ $# -lt 3 ]; then
  sed -n '2,10p' "$0" >&2
  exit 2
fi
out=$1 config=$2 moments=$3 group=${4:-}
bin="$(cd "$(dirname "$0")/.." && pwd)/target/release/smtgps"
mkdir -p "$out"
out=$(cd "$out" && pwd)
calm="$out/calm"
if [ ! -f "$calm/results.csv" ]; then
  start=$(date +%s.%N)
  "$bin" run "$config" --run "kr-calm-$$" --out "$calm" > "$calm.log" 2>&1
  echo "$(echo "$(date +%s.%N) - $start" | bc)" > "$calm.seconds"
fi
total=$(cat "$calm.seconds")
same=0
for k in $(seq 1 "$moments"); do
  at=$(echo "scale=2; $total * $k / ($moments + 1)" | bc)
  dir="$out/m$k"
  rm -rf "$dir"
  setsid "$bin" run "$config" --run "kr-$$-$k" --out "$dir" > "$dir.log" 2>&1 &
  job=$!
  sleep "$at"
  if [ "$group" = "--group" ]; then
    kill -9 -- "-$job" 2>/dev/null || true
  else
    kill -9 "$job" 2>/dev/null || true
  fi
  wait "$job" 2>/dev/null || true
  # The workers stop once they see the supervisor gone.
  for _ in $(seq 1 200); do
    pgrep -f "kr-$$-$k" > /dev/null || break
    sleep 0.05
  done
  "$bin" run "$config" --run "kr-$$-$k" --out "$dir" --resume > "$dir.resume.log" 2>&1 ||
    echo "kill-resume-study: moment $k: the resumed run failed, see $dir.resume.log" >&2
  from=$(grep -o 'resuming .*' "$dir.resume.log" | head -1 | sed 's/.*: no task.*/from the beginning/; s/resuming [^ ]* after \(task [0-9]*\).*/after \1/')
  ok=yes
  for f in "$calm"/results.csv "$calm"/results.md "$calm"/learner-after-task*.bin; do
    cmp -s "$f" "$dir/$(basename "$f")" || ok=no
  done
  [ "$ok" = yes ] && same=$((same + 1))
  echo "moment $k: killed at ${at} s of ${total%.*} s${group:+ (the whole group)}, resumed ${from:-?}, identical: $ok"
done
echo "identical to the undisturbed run: $same of $moments"
