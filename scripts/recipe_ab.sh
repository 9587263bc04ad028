#!/usr/bin/env bash
# One arm of an A/B screen of the CPU recipe (issue 21; figures in docs/performance.md
# "Training: the 30-minute recipe"). Not a CI test.
#
#   scripts/recipe_ab.sh NAME TRAIN_CONFIG [KEY=JSON ...]
#
# Patches a copy of TRAIN_CONFIG (the model config inlined; dotted keys, e.g.
# train.max_steps=1000 model.loss.depth_weight=1.0 'model.head.tasks=[["car"],["pedestrian"]]'),
# points it at the benchmark set ($DATA, default data/synth-v2, made by
# scripts/learning_benchmark.sh), trains it on both cores, evaluates the last checkpoint on the
# first $LIMIT frames (default 1000) of val and heterologous, runs the error analysis on val,
# and appends one line to $OUT/summary.tsv (default runs/ab). Extra train flags: $TRAIN_FLAGS;
# ERRORS=0 skips the error analysis (a quick screen).
set -euo pipefail
# (a copy of this script may run from anywhere inside the repository)
cd "$(git -C "$(dirname "$0")" rev-parse --show-toplevel)"
name="$1"; src="$2"; shift 2
OUT="${OUT:-runs/ab}"
DATA="${DATA:-data/synth-v2}"
LIMIT="${LIMIT:-1000}"
THREADS="${THREADS:-2}"
export RAYON_NUM_THREADS="$THREADS"
export RUST_LOG="${RUST_LOG:-info}"
run="$OUT/$name"
mkdir -p "$run"
# A private copy of the binary: a rebuild during the run must not change what evaluates it.
if [ ! -x "$run/cobev" ]; then
    cp "${COBEV:-${CARGO_TARGET_DIR:-target}/release/cobev}" "$run/cobev"
fi
COBEV="$run/cobev"
sets=()
for p in "$@"; do sets+=(--set "$p"); done
scripts/retarget_config.py "$src" "$run/train.json" "$DATA" --inline-model "${sets[@]}"
start=$(date +%s)
if [ -d "$run/train/checkpoints" ]; then resume=--resume; else resume=; fi
"$COBEV" train --config "$run/train.json" --out "$run/train" --quiet $resume ${TRAIN_FLAGS:-} \
    2> "$run/train.log"
train_s=$(( $(date +%s) - start ))
ckpt=$(ls -d "$run"/train/checkpoints/step-* | sort | tail -1)
for split in val heterologous; do
    "$COBEV" eval --checkpoint "$ckpt" --config "$run/train.json" --split "$split" \
        --limit "$LIMIT" --out "$run/eval-$split" --force > "$run/eval-$split.txt" 2> "$run/eval-$split.log"
done
if [ "${ERRORS:-1}" != 0 ]; then
    "$COBEV" analyze --errors --checkpoint "$ckpt" --config "$run/train.json" --split val \
        --limit "$LIMIT" --out "$run/errors" > "$run/errors.txt" 2> "$run/errors.log"
fi
python3 - "$run" "$name" "$train_s" "$ckpt" "$OUT/summary.tsv" "$*" <<'PY'
import json, os, sys
run, name, train_s, ckpt, out, patches = sys.argv[1:]
def ap(split):
    h = json.load(open(f"{run}/eval-{split}/eval.json"))["headline"]["ap"]
    return [h[c]["moderate"] for c in ("Car", "Pedestrian", "Cyclist")]
v, t = ap("val"), ap("heterologous")
step = os.path.basename(ckpt).split("-")[1].lstrip("0")
line = "\t".join([name, step, train_s] + [f"{x:.2f}" for x in v + t] + [patches])
new = not os.path.exists(out)
with open(out, "a") as f:
    if new:
        f.write("name\tsteps\ttrain_s\tval_car\tval_ped\tval_cyc\thet_car\thet_ped\thet_cyc\tpatches\n")
    f.write(line + "\n")
print(line)
PY
