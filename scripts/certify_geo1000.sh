#!/bin/sh
# Certifies the local gain design on the shipped 1000-sensor scenario: designs the
# gains, computes the spectral radius of the delayed closed loop by Krylov-Schur on the sparse
# step operator (order ~117 000), and fails unless it is below 1. Takes ~20 s of CPU in release,
# too long for a unit test. Usage: scripts/certify_geo1000.sh [path/to/delaytrack]
set -eu
cd "$(dirname "$0")/.."
BIN=${1:-target/release/delaytrack}
OUT=$(mktemp -d)
trap 'rm -rf "$OUT"' EXIT
"$BIN" --quiet design --scenario ipc_config/geo1000.toml --method local --out "$OUT/gains.json"
python3 - "$OUT/gains.json" <<'PY'
import json, sys
info = json.load(open(sys.argv[1]))["info"]
rho, ok = info["rho_augmented"], info["certified_stable"]
print(f"geo1000 local gains: rho_augmented = {rho:.6f}, certified_stable = {ok}, "
      f"design {info['design_seconds']:.1f} s, certificate {info['certificate_seconds']:.1f} s ({info['certificate']})")
sys.exit(0 if ok and rho < 1.0 else 1)
PY
