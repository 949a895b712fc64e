#!/usr/bin/env bash
# Lost wake-ups under load (not in CI): N lock-step launches of the built-in scenario, P at a
# time, and the sum of `recovered_wakeups` (wake-ups caught by the wait-slice safety net) and of
# failed launches. Target: 0 and 0.
#
#   scripts/wakeups.sh [N] [P] [STEPS]      default 200 launches, 4 at a time, 1000 steps
set -euo pipefail
n=${1:-200}; par=${2:-4}; steps=${3:-1000}
cd "$(dirname "$0")/.."
# DELAYTRACK_BIN: a delaytrack binary to use instead of building this checkout
bin=${DELAYTRACK_BIN:-}
[ -n "$bin" ] || { cargo build --release --quiet; bin=$PWD/target/release/delaytrack; }
work=$(mktemp -d /tmp/delaytrack-wakeups.XXXXXX)
pids=()
trap 'for p in "${pids[@]}"; do kill -TERM "$p" 2>/dev/null || true; done; wait' EXIT
t0=$(date +%s)
for ((i = 0; i < n; i += par)); do
  pids=()
  for ((j = i; j < i + par && j < n; j++)); do
    "$bin" -q launch --steps "$steps" --no-verify --out "$work/run$j" > "$work/run$j.stdout" 2> "$work/run$j.stderr" &
    pids+=($!)
  done
  for p in "${pids[@]}"; do wait "$p" || true; done
done
pids=()
python3 - "$work" "$n" "$(( $(date +%s) - t0 ))" <<'PY'
import json, os, sys
work, n, secs = sys.argv[1], int(sys.argv[2]), sys.argv[3]
rec = intr = failed = 0
for j in range(n):
    p = os.path.join(work, f"run{j}", "summary.json")
    try:
        s = json.load(open(p))
    except OSError:
        failed += 1
        print(f"run{j} failed:", open(os.path.join(work, f"run{j}.stderr")).read().strip()[:300])
        continue
    rec += s["recovered_wakeups"]; intr += s["interrupted_waits"]
print(f"{n} launches in {secs} s: {failed} failed, recovered wake-ups {rec}, interrupted waits {intr}")
PY
rm -rf "$work"
