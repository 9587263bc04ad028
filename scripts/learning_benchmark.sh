#!/usr/bin/env bash
# Learning benchmark (not a CI test; figures in docs/performance.md "Training"): generate a
# synthetic set, train the tiny config on its train split and evaluate the last checkpoint on
# its val (homologous) and heterologous splits with the DAIR-V2X-I protocol. Prints the
# training wall time and AP3D|R40 per class (loose IoU 0.5/0.25/0.25 = the paper's metric) and
# writes everything under $OUT, with $OUT/summary.md.
#
# The default is the benchmark set: 9 intersections x 60 frames (270 train frames) and
# configs/train/tiny_synth_large.json (30 epochs, ~2000 steps). The demo's 6 x 15 set
# (48 train frames) is learned by heart instead: SYNTH_ARGS="" CONFIG=configs/train/tiny_synth.json.
#
#   scripts/learning_benchmark.sh                  # 2 threads, out = runs/learning-benchmark
#   THREADS=16 OUT=/tmp/lb scripts/learning_benchmark.sh
set -euo pipefail
cd "$(dirname "$0")/.."
OUT="${OUT:-runs/learning-benchmark}"
THREADS="${THREADS:-2}"
CONFIG="${CONFIG:-configs/train/tiny_synth_large.json}"
SYNTH_ARGS="${SYNTH_ARGS---intersections 9 --frames-per-intersection 60}"
SEED="${SEED:-0}"
export RAYON_NUM_THREADS="$THREADS"
export RUST_LOG="${RUST_LOG:-info}"

cargo build --release --bin cobev
COBEV=target/release/cobev

rm -rf "$OUT"
mkdir -p "$OUT"
# shellcheck disable=SC2086 # SYNTH_ARGS is a list of flags
"$COBEV" synth --out "$OUT/data" --seed "$SEED" $SYNTH_ARGS > "$OUT/synth.txt"
# A private copy of the config pointed at this run's data.
scripts/retarget_config.py "$CONFIG" "$OUT/train.json" "$OUT/data" --seed "$SEED"

start=$(date +%s)
"$COBEV" train --config "$OUT/train.json" --out "$OUT/train" --quiet
end=$(date +%s)
ckpt=$(ls -d "$OUT"/train/checkpoints/step-* | sort | tail -1)
for split in train val heterologous; do
    "$COBEV" eval --checkpoint "$ckpt" --config "$OUT/train.json" --split "$split" \
        --out "$OUT/eval-$split" > "$OUT/eval-$split.txt"
done

python3 - "$OUT" "$((end - start))" "$THREADS" "$ckpt" "$CONFIG" <<'PY' | tee "$OUT/summary.md"
import json, sys
out, wall, threads, ckpt, config = sys.argv[1:]
steps = ckpt.rsplit("-", 1)[1].lstrip("0")
print(f"{config}, {steps} steps, training wall time {wall} s on {threads} threads\n")
for split in ["train", "val", "heterologous"]:
    r = json.load(open(f"{out}/eval-{split}/eval.json"))
    h = r["headline"]
    print(f"{split} ({r['num_frames']} frames), {h['setting']} {h['metric']} AP|{h['ap_metric']} (easy / moderate / hard):")
    for c, v in h["ap"].items():
        print(f"  {c:<11} {v['easy']:6.2f} / {v['moderate']:6.2f} / {v['hard']:6.2f}")
PY
