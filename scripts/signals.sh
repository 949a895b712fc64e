#!/usr/bin/env bash
# What each signal does to a running deployment (not in CI): for every case, one real-time
# launch (1 ms period) is struck 1.5 s in, and the script prints the launcher's exit code, the
# time from the strike to its exit, whether the run completed byte-identical (`identical`), and
# what was left: live children, /dev/shm files and the root directory of the launch.
#
#   scripts/signals.sh [STEPS]      default 4000 steps (4 s of ticks)
#
# Ctrl-Z (SIGTSTP to the job's process group) is tested by tests/deployment.rs, which gives each
# launch its own process group; a script without job control may run in an orphaned group, where
# the kernel discards SIGTSTP.
set -uo pipefail
steps=${1:-4000}
cd "$(dirname "$0")/.."
bin=${DELAYTRACK_BIN:-}
[ -n "$bin" ] || { cargo build --release --quiet || exit 1; bin=$PWD/target/release/delaytrack; }
work=$(mktemp -d /tmp/delaytrack-signals.XXXXXX)
child_pid() { python3 -c "import json,sys; print([c['pid'] for c in json.load(open('$1/launch.json'))['children'] if c['name']==sys.argv[1]][0])" "$2"; }
all_pids() { python3 -c "import json; print(' '.join(str(c['pid']) for c in json.load(open('$1/launch.json'))['children']))"; }
alive() { local s; s=$(cut -d' ' -f3 "/proc/$1/stat" 2>/dev/null) || return 1; [ "$s" != Z ]; }
printf '%-34s %5s %9s %10s %s\n' case exit "exit(s)" identical leftovers
for case in launcher:INT launcher:TERM launcher:HUP launcher:KILL node:STOP1 node:USR1 node:USR2 node:QUIT \
            node:URG node:PROF node:VTALRM node:TTIN node:CONT node:WINCH node:strace group:STOP1; do
  out=$work/${case/:/-}
  "$bin" -q launch --mode realtime --period-ms 1 --steps "$steps" --out "$out" > "$out.stdout" 2> "$out.stderr" &
  launcher=$!
  for _ in $(seq 200); do [ -s "$out/estimates.csv" ] && break; sleep 0.05; done
  sleep 1.5
  node=$(child_pid "$out" "sensor-node 3")
  pids=$(all_pids "$out")
  who=${case%%:*}; sig=${case#*:}
  t0=$(date +%s.%N)
  case "$who:$sig" in
    launcher:*) kill -"$sig" "$launcher" ;;
    node:STOP1) kill -STOP "$node"; sleep 1; kill -CONT "$node" ;;
    node:strace) timeout 1 strace -p "$node" -o /dev/null 2>/dev/null || true ;;
    node:*) kill -"$sig" "$node" ;;
    group:STOP1) kill -STOP "$launcher" $pids; sleep 1; kill -CONT "$launcher" $pids ;;
  esac
  # with job control, wait also returns when the job is stopped: wait until it has ended
  while :; do wait "$launcher"; rc=$?; alive "$launcher" || break; sleep 0.05; done
  t1=$(date +%s.%N)
  sleep 0.5
  prefix=$(python3 -c "import json; print(json.load(open('$out/launch.json'))['prefix'])")
  live=0; for p in $pids; do alive "$p" && live=$((live + 1)); done
  shm=$(find /dev/shm -maxdepth 1 -name "${prefix}*" | wc -l)
  root=$([ -e "/tmp/iceoryx2/$prefix" ] && echo "root dir" || echo "")
  same=$(python3 -c "import json; v=json.load(open('$out/launch.json')).get('verification'); print('yes' if v and v['identical'] else '-')")
  printf '%-34s %5s %9.2f %10s %s\n' "$case" "$rc" "$(echo "$t1 - $t0" | bc)" "$same" "children $live, shm files $shm $root"
  for p in $pids; do alive "$p" && kill -KILL "$p"; done
done
"$bin" clean > /dev/null
rm -rf "$work"
