#!/bin/sh
# Long delays: for every link at delay D (default 50 and 100) on paper.toml,
# times the optimal gain design with its certificate (`design --method optimal`) and prints the
# predicted MSE beside the information limit of the same delays (`analyze --json`, with the
# designed gains file, uniform-delay scan kept short). Run from the repository root after
# `cargo build --release`.
set -eu
BIN=${BIN:-target/release/delaytrack}
OUT=${OUT:-$(mktemp -d)}
for D in ${DELAYS:-50 100}; do
    start=$(date +%s.%N)
    "$BIN" --quiet design --method optimal --delays "constant:$D" --out "$OUT/gains_$D.json" > "$OUT/design_$D.txt"
    mid=$(date +%s.%N)
    cat > "$OUT/sc_$D.toml" <<TOML
$(sed -e "s|^path = .*|path = \"$OUT/gains_$D.json\"|" ipc_config/paper.toml)
TOML
    "$BIN" --quiet analyze --json --scan-max 1 --scenario "$OUT/sc_$D.toml" --delays "constant:$D" > "$OUT/analyze_$D.json"
    end=$(date +%s.%N)
    pred=$(grep -o '"predicted_mse": [^,]*' "$OUT/gains_$D.json" | head -1 | cut -d' ' -f2)
    stop=$(grep -o '"stopped_by": "[^"]*"' "$OUT/gains_$D.json" | head -1 | cut -d'"' -f4)
    lim=$(grep -o '"info_limit_mse": [^,}]*' "$OUT/analyze_$D.json" | cut -d' ' -f2)
    rho=$(grep -o '"rho_augmented": [^,]*' "$OUT/analyze_$D.json" | head -1 | cut -d' ' -f2)
    echo "delay $D: design+certificate $(echo "$mid - $start" | bc) s (stopped by $stop), analyze $(echo "$end - $mid" | bc) s; predicted MSE $pred, information limit $lim, ratio $(echo "scale=3; $pred / $lim" | bc -l), rho augmented $rho"
done
