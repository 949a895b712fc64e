#!/usr/bin/env bash
# A local rehearsal of the two-machine run (README, "Across hosts (Zenoh)"): two Linux network
# namespaces joined by a veth pair stand in for the machines `alpha` (10.77.0.1) and `beta`
# (10.77.0.2); each runs `delaytrack launch --deployment FILE --host NAME`, Zenoh between them
# over the veth addresses (not loopback). The estimates of `alpha` (the supervisor's host) must
# be byte-identical to `simulate --trials 1`; the script prints the run's figures (wall time,
# steps/s, cross-domain hop, clock offset) and exits non-zero on a mismatch or a failed run. The
# namespaces are removed on exit, whatever happens.
#
#     cargo build --release --features zenoh
#     sudo scripts/two_hosts_netns.sh                 # paper.toml, 2000 steps
#     sudo scripts/two_hosts_netns.sh --steps 5000 --scenario ipc_config/geo64.toml --split 32
#
# Needs root (ip netns) and iproute2. Not a CI test: CI uses loopback only.
set -euo pipefail

steps=2000
scenario=""
split=3 # sensors 0..split-1 on alpha, the rest on beta
while [ $# -gt 0 ]; do
    case "$1" in
        --steps) steps="$2"; shift 2 ;;
        --scenario) scenario="$2"; shift 2 ;;
        --split) split="$2"; shift 2 ;;
        *) echo "two_hosts_netns.sh: unknown argument $1" >&2; exit 2 ;;
    esac
done

here="$(cd "$(dirname "$0")/.." && pwd)"
bin="${DELAYTRACK:-$here/target/release/delaytrack}"
[ -x "$bin" ] || { echo "two_hosts_netns.sh: no $bin (cargo build --release --features zenoh)" >&2; exit 2; }
command -v ip >/dev/null || { echo "two_hosts_netns.sh: needs iproute2 (apt-get install -y iproute2)" >&2; exit 2; }
[ "$(id -u)" = 0 ] || { echo "two_hosts_netns.sh: needs root (ip netns)" >&2; exit 2; }

tag="dt$$"
ns_a="${tag}a"
ns_b="${tag}b"
work="$(mktemp -d /tmp/delaytrack-netns-XXXXXX)"
pid_b=""

cleanup() {
    if [ -n "$pid_b" ] && kill -0 "$pid_b" 2>/dev/null; then
        kill -TERM "$pid_b" 2>/dev/null || true
        for _ in $(seq 50); do kill -0 "$pid_b" 2>/dev/null || break; sleep 0.1; done
        kill -KILL "$pid_b" 2>/dev/null || true
    fi
    ip netns del "$ns_a" 2>/dev/null || true
    ip netns del "$ns_b" 2>/dev/null || true
    rm -rf "$work"
}
trap cleanup EXIT
trap 'exit 130' INT TERM

# the two "machines"
ip netns add "$ns_a"
ip netns add "$ns_b"
ip link add "${tag}va" type veth peer name "${tag}vb"
ip link set "${tag}va" netns "$ns_a"
ip link set "${tag}vb" netns "$ns_b"
ip -n "$ns_a" addr add 10.77.0.1/24 dev "${tag}va"
ip -n "$ns_b" addr add 10.77.0.2/24 dev "${tag}vb"
for ns in "$ns_a" "$ns_b"; do
    ip -n "$ns" link set lo up
done
ip -n "$ns_a" link set "${tag}va" up
ip -n "$ns_b" link set "${tag}vb" up

sc_args=(--steps "$steps")
[ -n "$scenario" ] && sc_args+=(--scenario "$(realpath "$scenario")")

# the reference, and its gains for both hosts
timeout 600 "$bin" -q simulate --trials 1 "${sc_args[@]}" --out "$work/sim" >/dev/null
n="$(python3 -c 'import json,sys; print(len(json.load(open(sys.argv[1]))["positions"]))' "$work/sim/scenario.json")"
[ "$split" -ge 1 ] && [ "$split" -lt "$n" ] || { echo "two_hosts_netns.sh: --split $split: expected 1..$((n - 1))" >&2; exit 2; }
python3 - "$work/sim/scenario.json" "$work/gains.json" <<'EOF'
import json, sys
sc = json.load(open(sys.argv[1]))
json.dump({"method": "tuned", "gains": sc["gains"]}, open(sys.argv[2], "w"))
EOF
alpha="$(seq -s, 0 $((split - 1)))"
beta="$(seq -s, "$split" $((n - 1)))"
cat >"$work/deployment.toml" <<EOF
run = "netns-$$"
supervisor = "alpha"

[[host]]
name = "alpha"
sensors = [$alpha]
listen = ["tcp/10.77.0.1:7447"]

[[host]]
name = "beta"
sensors = [$beta]
listen = ["tcp/10.77.0.2:7447"]
EOF

common=(-q launch "${sc_args[@]}" --deployment "$work/deployment.toml" --gains "$work/gains.json" --timeout-s 30)
limit=$((120 + steps / 50))
# beta listens and connects to alpha, retrying for --timeout-s
timeout "$limit" ip netns exec "$ns_b" "$bin" "${common[@]}" --host beta --out "$work/beta" >"$work/beta.log" 2>&1 &
pid_b=$!
sleep 0.5
status=0
timeout "$limit" ip netns exec "$ns_a" "$bin" "${common[@]}" --host alpha --out "$work/alpha" >"$work/alpha.log" 2>&1 || status=$?
wait "$pid_b" || status=$((status == 0 ? 1 : status))
pid_b=""
if [ "$status" != 0 ]; then
    echo "two_hosts_netns.sh: the run failed (exit $status)" >&2
    tail -n 20 "$work/alpha.log" "$work/beta.log" >&2
    exit 1
fi

mismatch=0
for f in estimates.csv truth.csv measurements.csv mse.csv scenario.json; do
    if ! cmp -s "$work/alpha/$f" "$work/sim/$f"; then
        echo "MISMATCH: $f of the two-namespace run differs from simulate --trials 1" >&2
        mismatch=1
    fi
done

python3 - "$work" "$n" "$steps" <<'EOF'
import json, sys
w, n, steps = sys.argv[1], sys.argv[2], sys.argv[3]
s = json.load(open(f"{w}/alpha/summary.json"))
a = json.load(open(f"{w}/alpha/bridge.json"))
b = json.load(open(f"{w}/beta/bridge.json"))
print(f"two hosts in network namespaces, Zenoh over veth 10.77.0.1 <-> 10.77.0.2: {n} sensors, {steps} steps, lock-step")
print(f"wall time        {s['wall_s']:.3f} s ({s['steps_per_second']:.0f} steps/s)")
e = s["latency_us"]["estimate_to_emulator"]
print(f"in-host hop      sensor-node -> link emulator p50 {e['p50_us']:.1f} us, p99 {e['p99_us']:.1f} us")
for x in (a, b):
    c = x["cross_domain_estimate_us"]
    print(f"cross-domain hop into {x['host']}: p50 {c['p50_us']:.1f} us, p99 {c['p99_us']:.1f} us ({c['count']} estimates)")
print(f"clock offset     of beta to alpha {b['clock_offset_ns'] / 1e3:.1f} us (round trip {b['clock_rtt_ns'] / 1e3:.1f} us)")
EOF
if [ "$mismatch" != 0 ]; then
    exit 1
fi
echo "estimates        identical to simulate --trials 1, byte for byte"
