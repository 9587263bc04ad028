#!/usr/bin/env bash
# The paper's lifting claims on the CPU budget (not a CI test; docs/reproduction.md §5):
# hybrid vs depth_only vs height_only, each with and without the dense depth/height
# supervision, on the learning benchmark's data and seed, each trained for the same number of
# steps, then evaluated on val and heterologous and swept with the robustness protocol
# (cobev perturb: focal, roll, pitch).
#
#   scripts/ablation_benchmark.sh                    # 6 runs, STEPS=600 each, 1 thread
#   STEPS=1400 LIMIT=400 scripts/ablation_benchmark.sh
#
# Writes $OUT/<mode>-<sup>/ and $OUT/summary.md.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT="${OUT:-runs/ablation}"
THREADS="${THREADS:-1}"
STEPS="${STEPS:-600}"
LIMIT="${LIMIT:-300}"
SEED="${SEED:-0}"
DATA="${DATA:-data/synth-v2}"
CONFIG="${CONFIG:-configs/train/cpu_r18_synth.json}"
export RAYON_NUM_THREADS="$THREADS"

cargo build --release --bin cobev
COBEV="${CARGO_TARGET_DIR:-target}/release/cobev"
if [ ! -f "$DATA/single-infrastructure-split-data.json" ]; then
    "$COBEV" synth --out "$DATA" --seed 2026 --intersections 30 \
        --frames-per-intersection 200 --depth > "$DATA.synth.txt"
fi
mkdir -p "$OUT"
for mode in hybrid depth_only height_only; do
    for sup in on off; do
        run="$OUT/$mode-$sup"
        rm -rf "$run"
        mkdir -p "$run"
        scripts/retarget_config.py "$CONFIG" "$run/train.json" "$DATA" --seed "$SEED"
        python3 - "$run/train.json" "$mode" "$sup" <<'PY'
import json, os, sys
path, mode, sup = sys.argv[1:]
t = json.load(open(path))
m = json.load(open(t["model"]))
m["lifting"]["mode"] = mode
m["loss"]["depth_weight"] = 3.0 if sup == "on" and mode != "height_only" else 0.0
m["loss"]["height_weight"] = 3.0 if sup == "on" and mode != "depth_only" else 0.0
t["model"] = m
json.dump(t, open(path, "w"), indent=2)
PY
        "$COBEV" train --config "$run/train.json" --out "$run/train" --max-steps "$STEPS" --quiet
        ckpt=$(ls -d "$run"/train/checkpoints/step-* | sort | tail -1)
        for split in val heterologous; do
            "$COBEV" eval --checkpoint "$ckpt" --config "$run/train.json" --split "$split" \
                --limit "$LIMIT" --out "$run/eval-$split" > "$run/eval-$split.txt"
        done
        "$COBEV" perturb --checkpoint "$ckpt" --config "$run/train.json" --split val \
            --limit "$LIMIT" --out "$run/perturb" --quiet > "$run/perturb.txt"
    done
done

python3 - "$OUT" <<'PY' | tee "$OUT/summary.md"
import json, sys
out = sys.argv[1]
print("| lifting | supervision | val Car M | het Car M | robustness table |")
print("|---|---|---:|---:|---|")
for mode in ["hybrid", "depth_only", "height_only"]:
    for sup in ["on", "off"]:
        d = f"{out}/{mode}-{sup}"
        ap = lambda s: json.load(open(f"{d}/eval-{s}/eval.json"))["headline"]["ap"]["Car"]["moderate"]
        print(f"| {mode} | {sup} | {ap('val'):.2f} | {ap('heterologous'):.2f} | {d}/perturb.txt |")
PY
