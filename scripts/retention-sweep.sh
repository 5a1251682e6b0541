#!/usr/bin/env bash
# The retention matrix over seeds (docs/design.md §6): runs `smtgps run CONFIG --seed S` for
# S = 1..SEEDS with the config's values changed by section.key=value overrides (as `--set`),
# then prints `smtgps retention` over the runs (per seed: after each task, which tasks hold;
# ACC, BWT, the lower triangle and the causes of its failures; then the totals).
#
#   scripts/retention-sweep.sh OUT CONFIG SEEDS [section.key=value ...]
#   scripts/retention-sweep.sh /tmp/sweep/lwf1 configs/pendulum.toml 10 policy.lwf_lambda=1.0
#
# Build first: cargo build --release --workspace.
set -euo pipefail
if [ $# -lt 3 ]; then
  sed -n '2,10p' "$0" >&2
  exit 2
fi
out=$1 config=$2 seeds=$3
shift 3
bin="$(dirname "$0")/../target/release/smtgps"
mkdir -p "$out"
# The resolved config with the overrides, kept beside the runs (each key must exist: a
# misspelt one is refused with the nearest valid key).
cfg="$out/config.toml"
sets=()
for kv in "$@"; do
  sets+=(--set "$kv")
done
"$bin" config show "$config" "${sets[@]}" > "$cfg"
dirs=()
for s in $(seq 1 "$seeds"); do
  dir="$out/s$s"
  if [ ! -f "$dir/results.csv" ] || [ "$(grep -c '^[0-9]*,[0-9]*,[0-9]*,local' "$dir/results.csv")" -lt 1 ]; then
    "$bin" run "$cfg" --seed "$s" --run "sweep-$$-$s" --out "$dir" > "$dir.log" 2>&1 ||
      echo "retention-sweep: seed $s failed, see $dir.log" >&2
  fi
  dirs+=("$dir")
done
"$bin" retention "${dirs[@]}" | tee "$out/retention.md"
