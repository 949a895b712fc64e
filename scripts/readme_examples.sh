#!/usr/bin/env bash
# Runs the README's examples as written (not in CI): every line of its `sh` blocks that starts
# with `cargo run`, `cargo install` or `delaytrack`, from the repository's folder, with
# target/release on the PATH (the README's install step), each with a time limit. `delaytrack
# watch` ("in a second terminal") runs while the real-time launch before it goes. The long ones
# (`cargo test`, `paper`, `compare`, `bench`: minutes on 2 cores) are skipped unless --all.
#
#   scripts/readme_examples.sh [--all] [--limit SECONDS]     default limit 900 s per example
#
# Prints one line per example (ok, FAILED with its exit code, or skipped with why) and exits 1
# if any failed. Every process it starts is ended by its pid.
set -uo pipefail
all=0
limit=900
while [ $# -gt 0 ]; do
  case "$1" in
    --all) all=1 ;;
    --limit) limit=$2; shift ;;
    *) echo "usage: $0 [--all] [--limit SECONDS]" >&2; exit 2 ;;
  esac
  shift
done
cd "$(dirname "$0")/.."
cargo build --release --quiet || exit 1
export PATH="$PWD/target/release:$PATH"
logs=$(mktemp -d /tmp/delaytrack-readme.XXXXXX)
# the examples: `sh` blocks only, the command without its trailing comment
mapfile -t examples < <(python3 - <<'PY'
import re
text = open("README.md").read()
for block in re.findall(r"```sh\n(.*?)```", text, re.S):
    for line in block.splitlines():
        cmd = re.sub(r"\s+#.*$", "", line).strip()
        if re.match(r"(cargo (run|install|test)|delaytrack)\b", cmd):
            print(cmd)
PY
)
[ ${#examples[@]} -gt 0 ] || { echo "no examples found in README.md"; exit 1; }
failed=0
background=""
trap '[ -n "$background" ] && kill -TERM "$background" 2>/dev/null; wait 2>/dev/null' EXIT
for i in "${!examples[@]}"; do
  cmd=${examples[$i]}
  log="$logs/$i.log"
  case "$cmd" in
    "cargo test"*|"delaytrack paper"*|"delaytrack compare"*|"delaytrack bench"*)
      if [ "$all" -eq 0 ]; then printf '%-70s skipped (long; --all runs it)\n' "$cmd"; continue; fi ;;
  esac
  next=${examples[$((i + 1))]:-}
  if [[ "$next" == "delaytrack watch"* ]]; then
    # the launch that the next example watches: in the background
    bash -c "$cmd" > "$log" 2>&1 &
    background=$!
    # as a user in a second terminal: once this launch is running (its launch.json in the
    # default folder out-launch/ says so; the one of an earlier run says it ended)
    for _ in $(seq 300); do
      grep -q '"status": "running"' out-launch/launch.json 2>/dev/null && break
      sleep 0.1
    done
    printf '%-70s started (watched by the next example)\n' "$cmd"
    continue
  fi
  t0=$(date +%s)
  if [[ "$cmd" == "delaytrack watch"* ]]; then
    # no terminal here: the plain frames until the run it watches ends
    timeout "$limit" bash -c "$cmd" < /dev/null > "$log" 2>&1
  else
    timeout "$limit" bash -c "$cmd" > "$log" 2>&1
  fi
  rc=$?
  if [ -n "$background" ] && [[ "$cmd" == "delaytrack watch"* ]]; then
    wait "$background"; brc=$?; background=""
    [ "$brc" -eq 0 ] || { printf '%-70s FAILED (the watched launch exited %d; %s)\n' "${examples[$((i - 1))]}" "$brc" "$log"; failed=1; }
  fi
  if [ "$rc" -eq 0 ]; then
    printf '%-70s ok (%d s)\n' "$cmd" "$(( $(date +%s) - t0 ))"
  else
    printf '%-70s FAILED (exit %d; %s)\n' "$cmd" "$rc" "$log"
    tail -3 "$log" | sed 's/^/    /'
    failed=1
  fi
done
exit "$failed"
