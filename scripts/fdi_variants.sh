#!/bin/sh
# FDI variants: on paper.toml with `--fault bias:2:400:2.5 --fdi on`, TRIALS (default
# 100) trials per variant of `[fdi]` (the whitening order, down-weighting, the optional bias and
# jump tests, the NIS window), one line each: detection within 10 steps, mean and max delay, false alarms per 1000
# sensor-steps without faults, steady-state MSE over the fault-free run, and the isolated radii.
# Run from the repository root after `cargo build --release` (python3 reads summary.json).
set -eu
BIN=${BIN:-target/release/delaytrack}
OUT=${OUT:-$(mktemp -d)}
TRIALS=${TRIALS:-100}
cp ipc_config/paper-gains.json "$OUT/"
for v in default "whiten=0,p_fa=1e-4" "whiten=0" "whiten=20" "whiten=60" "whiten=40,window=3" \
    "whiten=40,p_fa=1e-4" "downweight=0.1" "downweight=0.25" "downweight=0.5" "downweight=1.0" \
    "mean_window=1" "mean_window=10" "jump_window=1" "whiten=0,p_fa=1e-4,mean_window=1" \
    "whiten=0,p_fa=1e-4,jump_window=1"; do
    name=$(echo "$v" | tr '=,.' '___')
    { cat ipc_config/paper.toml; echo; echo "[fdi]"; [ "$v" = default ] || echo "$v" | tr ',' '\n' | sed 's/=/ = /'; } > "$OUT/$name.toml"
    "$BIN" --quiet simulate --scenario "$OUT/$name.toml" --trials "$TRIALS" --fault bias:2:400:2.5 --fdi on --out "$OUT/$name" > /dev/null
    python3 - "$OUT/$name/summary.json" "$v" <<'PY'
import json, sys
s = json.load(open(sys.argv[1]))["fdi"]
f = s["faults"][0]
d = sorted(x - f["start"] for x in f["detection_step"] if x is not None)
print(f"{sys.argv[2]:28} detected {len(d)}/{f['trials']}, within 10: {sum(x <= 10 for x in d)}, "
      f"mean {sum(d) / len(d):.2f}, max {max(d)}, false alarms/1000 {s['false_alarms_per_1000']:.3f}, "
      f"MSE ratio {s['ratio_with_fdi_to_fault_free']:.4f}, rho_isolated {[round(r, 5) for r in s['rho_isolated']]}")
PY
done
