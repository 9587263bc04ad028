#!/usr/bin/env bash
# Distillation benchmark (not a CI test; docs/distillation.md, docs/performance.md
# "Distillation"): on the default synthetic set with LiDAR, train the tiny LiDAR + camera
# teacher, then the tiny student twice for the same number of steps with the same seed, data
# order and augmentation — alone, and distilled from the teacher (Appendix B's loss) — and
# evaluate all three on the val and heterologous splits with the DAIR-V2X-I protocol. Prints AP
# per class and difficulty and the training wall times, and writes $OUT/summary.md.
#
#   scripts/distill_benchmark.sh
#   TEACHER_STEPS=1000 STUDENT_STEPS=1000 THREADS=1 OUT=runs/distill-benchmark \
#       scripts/distill_benchmark.sh
set -euo pipefail
cd "$(dirname "$0")/.."
OUT="${OUT:-runs/distill-benchmark}"
THREADS="${THREADS:-1}"
TEACHER_STEPS="${TEACHER_STEPS:-1000}"
STUDENT_STEPS="${STUDENT_STEPS:-1000}"
SEED="${SEED:-0}"
# The benchmark set of scripts/learning_benchmark.sh (270 train frames); the demo's 6 x 15 set is
# learned by heart by the camera-only student (SYNTH_ARGS="" to use it anyway).
SYNTH_ARGS="${SYNTH_ARGS---intersections 9 --frames-per-intersection 60}"
export RAYON_NUM_THREADS="$THREADS"
export RUST_LOG="${RUST_LOG:-warn}"

cargo build --release --bin cobev
COBEV=target/release/cobev

rm -rf "$OUT"
mkdir -p "$OUT"
# shellcheck disable=SC2086 # SYNTH_ARGS is a list of flags
"$COBEV" synth --out "$OUT/data" --lidar --seed "$SEED" $SYNTH_ARGS > "$OUT/synth.txt"

# Private copies of configs/train/{teacher,student}_tiny.json pointed at this run's data, with the
# model file made absolute, the seed set and validation during training off (every model is
# evaluated once at the end, below).
for role in teacher student; do
    scripts/retarget_config.py "configs/train/${role}_tiny.json" "$OUT/$role.json" "$OUT/data" \
        --seed "$SEED" --no-val --threads "$THREADS"
done

train() { # name config steps [extra args…]
    local name=$1 cfg=$2 steps=$3
    shift 3
    local start end
    start=$(date +%s.%N)
    "$COBEV" train --config "$cfg" --out "$OUT/$name" --max-steps "$steps" --quiet "$@" \
        > "$OUT/$name.train.txt"
    end=$(date +%s.%N)
    python3 -c "print(f'{$end - $start:.1f}')" > "$OUT/$name.wall_s"
}
evaluate() { # name config
    local name=$1 cfg=$2
    local ckpt
    ckpt=$(ls -d "$OUT/$name"/checkpoints/step-* | sort | tail -1)
    for split in val heterologous; do
        "$COBEV" eval --config "$cfg" --checkpoint "$ckpt" --split "$split" \
            --out "$OUT/$name.eval-$split" > "$OUT/$name.eval-$split.txt"
    done
}

train teacher "$OUT/teacher.json" "$TEACHER_STEPS"
evaluate teacher "$OUT/teacher.json"
train student-alone "$OUT/student.json" "$STUDENT_STEPS"
evaluate student-alone "$OUT/student.json"
train student-distilled "$OUT/student.json" "$STUDENT_STEPS" --teacher "$OUT/teacher"
evaluate student-distilled "$OUT/student.json"

python3 - "$OUT" "$TEACHER_STEPS" "$STUDENT_STEPS" "$THREADS" <<'EOF' | tee "$OUT/summary.md"
import json, sys
out, ts, ss, threads = sys.argv[1:]
rows = [("teacher (C+L)", "teacher", ts), ("student alone (C)", "student-alone", ss),
        ("student distilled (C)", "student-distilled", ss)]
print(f"Synthetic DAIR-V2X-I set with LiDAR, tiny config, {threads} threads; "
      f"teacher {ts} steps, students {ss} steps each (same seed, order, augmentation).\n")
for split in ["val", "heterologous"]:
    first = json.load(open(f"{out}/teacher.eval-{split}/eval.json"))
    h = first["headline"]
    classes = list(h["ap"].keys())
    print(f"### {split} ({first['num_frames']} frames): {h['setting']} {h['metric']} AP|{h['ap_metric']}\n")
    head = "| model | steps | train wall s | " + " | ".join(f"{c} E / M / H" for c in classes) + " |"
    print(head)
    print("|" + "---|" * (3 + len(classes)))
    for label, name, steps in rows:
        r = json.load(open(f"{out}/{name}.eval-{split}/eval.json"))["headline"]["ap"]
        wall = open(f"{out}/{name}.wall_s").read().strip()
        cells = [f"{r[c]['easy']:.2f} / {r[c]['moderate']:.2f} / {r[c]['hard']:.2f}" for c in classes]
        print(f"| {label} | {steps} | {wall} | " + " | ".join(cells) + " |")
    print()
EOF
