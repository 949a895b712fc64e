#!/usr/bin/env bash
# Soak test of the deployment (not in CI): one long lock-step launch of the built-in scenario,
# reporting steps/s, lost samples and every process's resident memory at the start and the end
# of the run (sampled every 2 s from /proc; flat means no leak).
#
#   scripts/soak.sh [STEPS] [OUT]        default 1000000 steps into a temporary folder
#
# Every process it starts is ended by its pid when the script exits, also on Ctrl-C.
set -euo pipefail
steps=${1:-1000000}
out=${2:-$(mktemp -d /tmp/delaytrack-soak.XXXXXX)}
cd "$(dirname "$0")/.."
# DELAYTRACK_BIN: a delaytrack binary to use instead of building this checkout
bin=${DELAYTRACK_BIN:-}
[ -n "$bin" ] || { cargo build --release --quiet; bin=$PWD/target/release/delaytrack; }
samples="$out.rss"
: > "$samples"
"$bin" -q launch --steps "$steps" --no-verify --out "$out" > "$out.stdout" 2> "$out.stderr" &
launcher=$!
trap 'kill -TERM $launcher 2>/dev/null || true; wait $launcher 2>/dev/null || true' EXIT
t0=$(date +%s)
while kill -0 "$launcher" 2>/dev/null; do
  if [ -f "$out/launch.json" ]; then
    python3 - "$out/launch.json" "$samples" "$(( $(date +%s) - t0 ))" <<'PY'
import json, sys
info = json.load(open(sys.argv[1]))
with open(sys.argv[2], "a") as f:
    for c in info["children"]:
        try:
            rss = [l.split()[1] for l in open(f"/proc/{c['pid']}/status") if l.startswith("VmRSS:")][0]
        except (OSError, IndexError):
            continue
        f.write(f"{sys.argv[3]}\t{c['name']}\t{rss}\n")
PY
  fi
  sleep 2
done
set +e
wait "$launcher"; rc=$?
set -e
trap - EXIT
echo "launch exit code $rc after $(( $(date +%s) - t0 )) s"
cat "$out.stdout"
[ "$rc" -eq 0 ] || { cat "$out.stderr"; exit "$rc"; }
python3 - "$out/summary.json" "$samples" <<'PY'
import json, sys
s = json.load(open(sys.argv[1]))
print(f"steps {s['steps']}, {s['steps_per_second']:.0f} steps/s, lost {s['lost']}, out of order {s['out_of_order']}, "
      f"recovered wake-ups {s['recovered_wakeups']}, interrupted waits {s['interrupted_waits']}")
first, last = {}, {}
for line in open(sys.argv[2]):
    t, name, kb = line.rstrip("\n").split("\t")
    first.setdefault(name, (int(t), int(kb)))
    last[name] = (int(t), int(kb))
print(f"{'process':<16} {'RSS start (KiB)':>16} {'RSS end (KiB)':>14} {'growth':>8}")
for name in first:
    (t0, a), (t1, b) = first[name], last[name]
    print(f"{name:<16} {a:>16} {b:>14} {b - a:>+8}   (t = {t0} s .. {t1} s)")
PY
