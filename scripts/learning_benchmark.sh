#!/usr/bin/env bash
# Learning benchmark v2 (not a CI test; figures in docs/performance.md "Training: the learning
# benchmark"): the CPU config (configs/cpu_r18.json, recipe configs/train/cpu_r18_synth.json:
# augmentation on, dense depth/height supervision, a fixed step budget) trained on a large
# synthetic set, then every checkpoint evaluated with the DAIR-V2X-I protocol on val
# (homologous: the training cameras) and heterologous (held-out cameras).
#
# The set: 30 intersections x 200 frames, seed 2026 (the demo uses 0), with exact depth maps:
# 3000 train frames from 20 cameras, 1000 val frames, 2000 heterologous frames from 10 other
# cameras. 1400 steps of 4 samples see each training frame about twice.
#
#   scripts/learning_benchmark.sh                      # seed 0, 1 thread
#   SEEDS="0 1" THREADS=2 scripts/learning_benchmark.sh
#   LIMIT=400 ...                                      # frames per split for the curve points
#
# Writes $OUT/seed-S/{train,curve}/ and $OUT/summary.md (final val/heterologous AP per seed and
# class, the configs' geometric ceilings, wall times).
set -euo pipefail
cd "$(dirname "$0")/.."
OUT="${OUT:-runs/learning-benchmark}"
THREADS="${THREADS:-1}"
SEEDS="${SEEDS:-0}"
CONFIG="${CONFIG:-configs/train/cpu_r18_synth.json}"
DATA="${DATA:-data/synth-v2}"
LIMIT="${LIMIT:-300}"
export RAYON_NUM_THREADS="$THREADS"
export RUST_LOG="${RUST_LOG:-info}"

cargo build --release --bin cobev
COBEV="${CARGO_TARGET_DIR:-target}/release/cobev"

if [ ! -f "$DATA/single-infrastructure-split-data.json" ]; then
    "$COBEV" synth --out "$DATA" --seed 2026 --intersections 30 \
        --frames-per-intersection 200 --depth > "$DATA.synth.txt"
fi
mkdir -p "$OUT"
for split in val heterologous; do
    "$COBEV" ceiling --config "$CONFIG" --split "$split" --quiet \
        --out "$OUT/ceiling-$split" > "$OUT/ceiling-$split.txt"
done

for seed in $SEEDS; do
    run="$OUT/seed-$seed"
    rm -rf "$run"
    mkdir -p "$run"
    scripts/retarget_config.py "$CONFIG" "$run/train.json" "$DATA" --seed "$seed"
    start=$(date +%s)
    "$COBEV" train --config "$run/train.json" --out "$run/train" --quiet
    echo $(( $(date +%s) - start )) > "$run/train_seconds"
    "$COBEV" learning-curve --config "$run/train.json" --run "$run/train" \
        --split val --split heterologous --limit "$LIMIT" --out "$run/curve" > "$run/curve.txt"
    ckpt=$(ls -d "$run"/train/checkpoints/step-* | sort | tail -1)
    for split in val heterologous; do
        "$COBEV" eval --checkpoint "$ckpt" --config "$run/train.json" --split "$split" \
            --out "$run/eval-$split" > "$run/eval-$split.txt"
    done
done

python3 - "$OUT" "$THREADS" "$CONFIG" $SEEDS <<'PY' | tee "$OUT/summary.md"
import json, sys
out, threads, config, *seeds = sys.argv[1:]
print(f"{config}, {threads} thread(s)\n")
for split in ["val", "heterologous"]:
    r = json.load(open(f"{out}/ceiling-{split}/eval.json"))
    car = r["headline"]["ap"]["Car"]["moderate"]
    print(f"geometric ceiling, {split}: Car moderate {car:.2f}")
print()
for s in seeds:
    wall = open(f"{out}/seed-{s}/train_seconds").read().strip()
    print(f"seed {s}: training wall time {wall} s")
    for split in ["val", "heterologous"]:
        r = json.load(open(f"{out}/seed-{s}/eval-{split}/eval.json"))
        h = r["headline"]
        print(f"  {split} ({r['num_frames']} frames), {h['setting']} {h['metric']} AP|{h['ap_metric']} (easy / moderate / hard):")
        for c, v in h["ap"].items():
            print(f"    {c:<11} {v['easy']:6.2f} / {v['moderate']:6.2f} / {v['hard']:6.2f}")
PY
