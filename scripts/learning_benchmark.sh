#!/usr/bin/env bash
# Learning benchmark (not a CI test): train the tiny config on the default synthetic set and
# evaluate it on the set's val split with the DAIR-V2X-I protocol. Prints the training wall
# time and the val AP3D|R40 (Car moderate, loose IoU 0.5 = the paper's metric) and writes
# everything under $OUT. The figures of docs/performance.md come from this script.
#
#   scripts/learning_benchmark.sh                  # 2 threads, out = runs/learning-benchmark
#   THREADS=16 OUT=/tmp/lb scripts/learning_benchmark.sh
set -euo pipefail
cd "$(dirname "$0")/.."
OUT="${OUT:-runs/learning-benchmark}"
THREADS="${THREADS:-2}"
export RAYON_NUM_THREADS="$THREADS"
export RUST_LOG="${RUST_LOG:-info}"

cargo build --release --bin cobev
COBEV=target/release/cobev

rm -rf "$OUT"
mkdir -p "$OUT"
# configs/train/tiny_synth.json reads data/synth relative to itself; use a private copy of the
# config pointed at this run's data instead.
"$COBEV" synth --out "$OUT/data"
sed -e "s#\"../tiny.json\"#\"$PWD/configs/tiny.json\"#" \
    -e "s#\"../../data/synth#\"$PWD/$OUT/data#g" \
    configs/train/tiny_synth.json > "$OUT/train.json"

start=$(date +%s)
"$COBEV" train --config "$OUT/train.json" --out "$OUT/train" --quiet
end=$(date +%s)
ckpt=$(ls -d "$OUT"/train/checkpoints/step-* | sort | tail -1)

"$COBEV" eval --checkpoint "$ckpt" --config "$OUT/train.json" --split val --out "$OUT/eval" \
    > "$OUT/eval-table.txt"
python3 - "$OUT/eval/eval.json" "$((end - start))" "$THREADS" <<'EOF'
import json, sys
r = json.load(open(sys.argv[1]))
h = r["headline"]
ap = h["ap"]
print(f"training wall time: {sys.argv[2]} s on {sys.argv[3]} threads")
print(f"val frames: {r['num_frames']}, headline {h['setting']} {h['metric']} AP|{h['ap_metric']}")
for c, v in ap.items():
    print(f"  {c:<11} easy {v['easy']:6.2f}  moderate {v['moderate']:6.2f}  hard {v['hard']:6.2f}")
EOF
