#!/usr/bin/env bash
# The paper's lifting claims on the CPU budget (not a CI test; docs/reproduction.md §5):
# hybrid vs depth_only vs height_only, each with and without the dense depth/height
# supervision, on the learning benchmark's data and seed, each trained for the same number of
# steps, then evaluated on val and heterologous and swept with the robustness protocol
# (cobev perturb: focal, roll, pitch).
#
#   scripts/ablation_benchmark.sh                    # 6 runs, STEPS=450 each, 1 thread
#   STEPS=1400 LIMIT=400 scripts/ablation_benchmark.sh
#   RUNS="hybrid-on height_only-on" scripts/ablation_benchmark.sh   # a subset (two streams
#   RUNS="depth_only-on hybrid-off" scripts/ablation_benchmark.sh   # can share the machine)
#   COBEV=/tmp/cobev scripts/ablation_benchmark.sh   # a pinned binary, no cargo build
#
# The recipe's learning-rate milestones are scaled to STEPS (at 5/7 and 25/28 of it, where the
# 1400-step recipe has them), so every run ends on the decayed rate like the full recipe.
# Writes $OUT/<mode>-<sup>/ and $OUT/summary.md (the runs present so far).
set -euo pipefail
cd "$(dirname "$0")/.."
OUT="${OUT:-runs/ablation}"
THREADS="${THREADS:-1}"
STEPS="${STEPS:-450}"
LIMIT="${LIMIT:-200}"
PERTURB_LIMIT="${PERTURB_LIMIT:-100}"
RUNS="${RUNS:-hybrid-on depth_only-on height_only-on hybrid-off depth_only-off height_only-off}"
SEED="${SEED:-0}"
DATA="${DATA:-data/synth-v2}"
CONFIG="${CONFIG:-configs/train/cpu_r18_synth.json}"
export RAYON_NUM_THREADS="$THREADS"

if [ -z "${COBEV:-}" ]; then  # COBEV=path/to/cobev pins a binary (e.g. while main is rebuilt)
    cargo build --release --bin cobev
    COBEV="${CARGO_TARGET_DIR:-target}/release/cobev"
fi
if [ ! -f "$DATA/single-infrastructure-split-data.json" ]; then
    "$COBEV" synth --out "$DATA" --seed 2026 --intersections 30 \
    --frames-per-intersection 200 --depth > "$DATA.synth.txt"
fi
mkdir -p "$OUT"
for name in $RUNS; do
    mode="${name%-*}"
    sup="${name##*-}"
    run="$OUT/$name"
    rm -rf "$run"
    mkdir -p "$run"
    scripts/retarget_config.py "$CONFIG" "$run/train.json" "$DATA" --seed "$SEED"
    python3 - "$run/train.json" "$mode" "$sup" "$STEPS" <<'PY'
import json, os, sys
path, mode, sup, steps = sys.argv[1:]
steps = int(steps)
t = json.load(open(path))
t["train"]["schedule"]["milestone_steps"] = [steps * 5 // 7, steps * 25 // 28]
m = json.load(open(t["model"]))
m["lifting"]["mode"] = mode
m["loss"]["depth_weight"] = 3.0 if sup == "on" and mode != "height_only" else 0.0
m["loss"]["height_weight"] = 3.0 if sup == "on" and mode != "depth_only" else 0.0
t["model"] = m
json.dump(t, open(path, "w"), indent=2)
PY
    start=$(date +%s)
    "$COBEV" train --config "$run/train.json" --out "$run/train" --max-steps "$STEPS" --quiet
    echo $(( $(date +%s) - start )) > "$run/train_seconds"
    ckpt=$(ls -d "$run"/train/checkpoints/step-* | sort | tail -1)
    for split in val heterologous; do
        "$COBEV" eval --checkpoint "$ckpt" --config "$run/train.json" --split "$split" \
            --limit "$LIMIT" --out "$run/eval-$split" > "$run/eval-$split.txt"
    done
    "$COBEV" perturb --checkpoint "$ckpt" --config "$run/train.json" --split val \
        --limit "$PERTURB_LIMIT" --out "$run/perturb" --quiet > "$run/perturb.txt"
    touch "$run/done"
done

python3 - "$OUT" <<'PY' | tee "$OUT/summary.md"
import json, os, sys
out = sys.argv[1]
print("| lifting | supervision | train s | val Car M | het Car M | robustness table |")
print("|---|---|---:|---:|---:|---|")
for mode in ["hybrid", "depth_only", "height_only"]:
    for sup in ["on", "off"]:
        d = f"{out}/{mode}-{sup}"
        if not os.path.exists(f"{d}/done"):
            continue
        ap = lambda s: json.load(open(f"{d}/eval-{s}/eval.json"))["headline"]["ap"]["Car"]["moderate"]
        secs = open(f"{d}/train_seconds").read().strip()
        print(f"| {mode} | {sup} | {secs} | {ap('val'):.2f} | {ap('heterologous'):.2f} | {d}/perturb.txt |")
PY
