#!/usr/bin/env bash
# Soak test of the deployment (not in CI): one long launch of the built-in scenario, compared
# with the in-process run at the end, reporting steps/s, the largest hop, lost samples and the
# resident memory of every process (the launcher too) sampled every 2 s from /proc, as a table
# at 10^5, 10^6, 10^7 ... steps (flat means the memory does not grow with the run).
#
#   scripts/soak.sh [STEPS] [OUT]                       lock-step, default 10^7 steps
#   scripts/soak.sh --realtime PERIOD_MS [STEPS] [OUT]  real time, e.g. --realtime 0.1 10000000
#                                                      (a day at 1 kHz scaled 10x: 10^7 steps)
#
# The step of each sample is that of the last row in the supervisor's estimates.csv. Every process it starts is ended by its pid when the script exits,
# also on Ctrl-C.
set -euo pipefail
mode=(--mode lockstep)
if [ "${1:-}" = "--realtime" ]; then
  mode=(--mode realtime --period-ms "$2" --max-late-ticks 100%)
  shift 2
fi
steps=${1:-10000000}
out=${2:-$(mktemp -d /tmp/delaytrack-soak.XXXXXX)}
cd "$(dirname "$0")/.."
# DELAYTRACK_BIN: a delaytrack binary to use instead of building this checkout
bin=${DELAYTRACK_BIN:-}
[ -n "$bin" ] || { cargo build --release --quiet; bin=$PWD/target/release/delaytrack; }
samples="$out.rss"
: > "$samples"
"$bin" -q launch "${mode[@]}" --steps "$steps" --out "$out" > "$out.stdout" 2> "$out.stderr" &
launcher=$!
trap 'kill -TERM $launcher 2>/dev/null || true; wait $launcher 2>/dev/null || true' EXIT
t0=$(date +%s)
while kill -0 "$launcher" 2>/dev/null; do
  if [ -f "$out/launch.json" ]; then
    python3 - "$out" "$samples" "$(( $(date +%s) - t0 ))" "$launcher" <<'PY' || true
import json, os, sys
out, samples, t, launcher = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4])
info = json.load(open(os.path.join(out, "launch.json")))
# the step of the last complete row of estimates.csv (trial,step,sensor,...)
step = 0
try:
    with open(os.path.join(out, "estimates.csv"), "rb") as f:
        f.seek(max(0, os.path.getsize(f.name) - 4096))
        lines = f.read().split(b"\n")[1:-1]
        if lines:
            step = int(lines[-1].split(b",")[1])
except (OSError, ValueError, IndexError):
    pass
procs = [("launcher", launcher)] + [(c["name"], c["pid"]) for c in info["children"]]
with open(samples, "a") as f:
    for name, pid in procs:
        try:
            rss = [l.split()[1] for l in open(f"/proc/{pid}/status") if l.startswith("VmRSS:")][0]
        except (OSError, IndexError):
            continue
        f.write(f"{t}\t{step}\t{name}\t{rss}\n")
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
a = s["latency_us"]["all"]
print(f"steps {s['steps']}, {s['steps_per_second']:.0f} steps/s, max hop {a['max_us'] / 1e3:.1f} ms "
      f"(p99 {a['p99_us']:.0f} us), lost {s['lost']}, out of order {s['out_of_order']}, ticks late {s['ticks_late']}")
rows = [l.rstrip("\n").split("\t") for l in open(sys.argv[2])]
names = list(dict.fromkeys(r[2] for r in rows))
marks = [10 ** e for e in range(5, 12) if 10 ** e <= s["steps"]]
print("resident memory (MiB) at the sample nearest each step count; 'end' is the last sample")
print(f"{'process':<16}" + "".join(f"{m:>10.0e}" for m in marks) + f"{'end':>10}{'growth':>9}")
for name in names:
    mine = [(int(t), int(k), int(kb)) for t, k, n, kb in rows if n == name]
    cells = []
    for m in marks:
        near = min(mine, key=lambda r: abs(r[1] - m))
        cells.append(f"{near[2] / 1024:>10.1f}" if abs(near[1] - m) <= 0.2 * m else f"{'-':>10}")
    first = next((r for r in mine if r[1] >= marks[0]), mine[0]) if marks else mine[0]
    end = mine[-1]
    growth = (end[2] - first[2]) / first[2] * 100 if first[2] else 0.0
    print(f"{name:<16}" + "".join(cells) + f"{end[2] / 1024:>10.1f}{growth:>+8.1f}%")
PY
