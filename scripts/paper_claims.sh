#!/usr/bin/env bash
# The paper's claims measured on the CPU budget (issue 23; not a CI test). Every experiment runs
# the 30-minute recipe (configs/train/cpu_r18_synth_30min.json, --minutes $MINUTES) on the
# learning benchmark's data and evaluates on the first $LIMIT frames of val and heterologous;
# docs/paper-claims.md is written from whatever has finished (rows not run say so).
#
#   scripts/paper_claims.sh                          # everything, about 12 h on 2 cores
#   STAGES="lifting robustness" scripts/paper_claims.sh
#   COBEV=/tmp/cobev scripts/paper_claims.sh         # a pinned binary, no cargo build
#   MINUTES=0.5 SCREEN_MINUTES=0.5 LIMIT=16 PERTURB_LIMIT=8 TRIALS=1 SEEDS=0 \
#       OUT=/tmp/pc REPORT=/tmp/pc/report.md scripts/paper_claims.sh    # a dry run (~25 min)
#
# Resumable: a finished run leaves `done` and is skipped; a run stopped mid-training resumes
# from its last checkpoint (--resume); an evaluation already written is kept. Models are reused:
# the robustness sweeps and the range/height analysis run on the lifting ablation's checkpoints,
# and the fuser screen's CFS row is the ablation's hybrid.
#
# The plan (2 cores; $MINUTES = 30 for the rows that decide a verdict, $SCREEN_MINUTES = 10 for
# screens; an evaluation of 1000 frames takes about a minute):
#   lifting     hybrid / height_only / depth_only with dense supervision, seeds $SEEDS:
#               6 × 30 min; the same without supervision, first seed, a screen: 3 × 10 min.
#               Equal total supervision weight (hybrid 3 + 3, a single branch 6) and the same
#               BEV layers (single branches: partial pillars + the volume reduction,
#               lifting.single_branch_bev = volume_reduction).
#   robustness  no training: the paper's protocol (focal N(1, 0.2), roll/pitch N(0, 1.67°),
#               each alone and together; $TRIALS trials, $PERTURB_LIMIT frames) on every
#               supervised model, and magnitude sweeps (×0.5 … ×3 of each σ, one trial) on the
#               first seed's: ~45 min.
#   range       no training for the 64 m grid (AP by range and camera height of the first
#               seed's models); the far-range claim (> 70 m) on configs/cpu_r18_w32_far.json
#               (grid to 102.4 m), three modes, first seed: 3 × 30 min, with its ceiling.
#   fusers      cfs add concat ca3d sa3d vis_fuser cbam2d aff, first seed, a screen: 8 × 10 min;
#               the best non-CFS fuser against CFS on the second seed: 2 × 30 min.
#   distill     the LiDAR + camera teacher (30 min, on a LiDAR copy of the set); the student
#               with and without the three losses, seeds $SEEDS: 4 × 30 min; each loss alone,
#               first seed, a screen: 3 × 10 min.
# Training 10.3 h, evaluation and sweeps ~1.7 h, the LiDAR set ~10 min: about 12 h.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT="${OUT:-runs/paper-claims}"
DATA="${DATA:-data/synth-v2}"
LIDAR_DATA="${LIDAR_DATA:-data/synth-v2-lidar}"
SEEDS="${SEEDS:-0 1}"
MINUTES="${MINUTES:-30}"
SCREEN_MINUTES="${SCREEN_MINUTES:-10}"
LIMIT="${LIMIT:-1000}"
PERTURB_LIMIT="${PERTURB_LIMIT:-300}"
TRIALS="${TRIALS:-2}"
STAGES="${STAGES:-lifting robustness range fusers distill report}"
REPORT="${REPORT:-docs/paper-claims.md}"
RECIPE="configs/train/cpu_r18_synth_30min.json"
export RAYON_NUM_THREADS="${THREADS:-2}"
export RUST_LOG="${RUST_LOG:-warn}"
read -r -a seeds <<< "$SEEDS"
first="${seeds[0]}"
second="${seeds[1]:-${seeds[0]}}"

mkdir -p "$OUT"
# One private binary for the whole campaign: a rebuild of main must not change what evaluates
# the later rows.
if [ ! -x "$OUT/cobev" ]; then
    if [ -z "${COBEV:-}" ]; then
        cargo build --release --bin cobev
        COBEV="${CARGO_TARGET_DIR:-target}/release/cobev"
    fi
    cp "$COBEV" "$OUT/cobev"
fi
COBEV="$OUT/cobev"
SYNTH=(--seed 2026 --intersections 30 --frames-per-intersection 200 --depth)
if [ ! -f "$DATA/single-infrastructure-split-data.json" ]; then
    "$COBEV" synth --out "$DATA" "${SYNTH[@]}" > "$DATA.synth.txt"
fi

log() { echo "[$(date +%H:%M:%S)] $*" >&2; }

# config NAME SRC DATA SEED [KEY=JSON ...]: the run's private config.
config() {
    local name=$1 src=$2 data=$3 seed=$4
    shift 4
    mkdir -p "$OUT/$name"
    local sets=()
    for p in "$@"; do sets+=(--set "$p"); done
    scripts/retarget_config.py "$src" "$OUT/$name/train.json" "$data" --seed "$seed" \
        --inline-model --set train.max_steps=100000 "${sets[@]}"
}

last_ckpt() { ls -d "$OUT/$1"/train/checkpoints/step-* 2>/dev/null | sort | tail -1; }

# train NAME MINUTES [train flags ...]: trains once; resumes a run that was cut off.
train() {
    local name=$1 minutes=$2
    shift 2
    local run="$OUT/$name"
    [ -f "$run/trained" ] && return 0
    local resume=()
    [ -n "$(last_ckpt "$name")" ] && resume=(--resume)
    log "train $name ($minutes min)"
    local start
    start=$(date +%s)
    "$COBEV" train --config "$run/train.json" --out "$run/train" --minutes "$minutes" --quiet \
        "${resume[@]}" "$@" > "$run/train.txt" 2> "$run/train.log"
    echo $(( $(date +%s) - start )) >> "$run/train_seconds"
    touch "$run/trained"
}

# evaluate NAME: both splits, kept once written.
evaluate() {
    local name=$1 run="$OUT/$1" ckpt split
    ckpt=$(last_ckpt "$name")
    for split in val heterologous; do
        [ -f "$run/eval-$split/eval.json" ] && continue
        log "eval $name $split"
        "$COBEV" eval --checkpoint "$ckpt" --config "$run/train.json" --split "$split" \
            --limit "$LIMIT" --out "$run/eval-$split" --force > "$run/eval-$split.txt" \
            2> "$run/eval-$split.log"
    done
}

# One lifting mode's patches: equal total supervision (6) and the same BEV layers.
lifting_patches() { # MODE SUP(on|off)
    local mode=$1 sup=$2 d=0 h=0
    if [ "$sup" = on ]; then
        case $mode in
            hybrid) d=3 h=3 ;;
            depth_only) d=6 ;;
            height_only) h=6 ;;
        esac
    fi
    echo "model.lifting.mode=\"$mode\" model.loss.depth_weight=$d model.loss.height_weight=$h"
    [ "$mode" != hybrid ] && echo 'model.lifting.single_branch_bev="volume_reduction"'
    return 0
}

MODES="${MODES:-hybrid height_only depth_only}"

stage_lifting() {
    local seed mode sup name
    for sup in on off; do
        for seed in "${seeds[@]}"; do
            [ "$sup" = off ] && [ "$seed" != "$first" ] && continue
            for mode in $MODES; do
                name="lifting/$mode-$sup-s$seed"
                # shellcheck disable=SC2046 # one patch per word
                config "$name" "$RECIPE" "$DATA" "$seed" $(lifting_patches "$mode" "$sup")
                if [ "$sup" = on ]; then train "$name" "$MINUTES"; else train "$name" "$SCREEN_MINUTES"; fi
                evaluate "$name"
            done
        done
    done
}

# perturb NAME OUTDIR [perturb flags ...]
perturb() {
    local name=$1 out="$OUT/$1/$2"
    shift 2
    [ -f "$out/robustness.json" ] && return 0
    log "perturb $name $*"
    "$COBEV" perturb --checkpoint "$(last_ckpt "$name")" --config "$OUT/$name/train.json" \
        --split val --limit "$PERTURB_LIMIT" --out "$out" --force --quiet "$@" > /dev/null
}

stage_robustness() {
    local seed mode name m
    for seed in "${seeds[@]}"; do
        for mode in $MODES; do
            name="lifting/$mode-on-s$seed"
            [ -f "$OUT/$name/trained" ] || continue
            perturb "$name" perturb --trials "$TRIALS" --seed 0
            [ "$seed" = "$first" ] || continue
            for m in 0.5 1 2 3; do
                perturb "$name" "sweep-focal-$m" --focal --trials 1 --seed 100 \
                    --focal-std "$(python3 -c "print(0.2 * $m)")"
                perturb "$name" "sweep-roll-$m" --roll --trials 1 --seed 100 \
                    --roll-std-deg "$(python3 -c "print(1.67 * $m)")"
                perturb "$name" "sweep-pitch-$m" --pitch --trials 1 --seed 100 \
                    --pitch-std-deg "$(python3 -c "print(1.67 * $m)")"
            done
        done
    done
}

# analyze OUTDIR BY [--checkpoint C --label L --train-config T ...] [flags]
analyze() {
    local out="$OUT/$1" by=$2
    shift 2
    [ -f "$out/$by.json" ] && return 0
    log "analyze --by $by -> $out"
    "$COBEV" analyze --by "$by" --split val --limit "$LIMIT" --out "$out" "$@" > /dev/null
}

models_of() { # PREFIX SUFFIX: --checkpoint/--label/--train-config of each mode present
    local mode name
    for mode in $MODES; do
        name="$1/$mode$2"
        [ -f "$OUT/$name/trained" ] || continue
        echo --checkpoint "$(last_ckpt "$name")" --label "$mode" \
            --train-config "$OUT/$name/train.json"
    done
}

stage_range() {
    local models mode name
    # shellcheck disable=SC2207
    models=($(models_of lifting "-on-s$first"))
    if [ ${#models[@]} -gt 0 ]; then
        analyze range/near range --config "$OUT/lifting/hybrid-on-s$first/train.json" "${models[@]}"
        analyze range/height height --config "$OUT/lifting/hybrid-on-s$first/train.json" "${models[@]}"
    fi
    local far=configs/train/cpu_r18_synth_30min_far.json
    for mode in $MODES; do
        name="far/$mode-on-s$first"
        # shellcheck disable=SC2046
        config "$name" "$far" "$DATA" "$first" $(lifting_patches "$mode" on)
        train "$name" "$MINUTES"
        evaluate "$name"
    done
    if [ ! -f "$OUT/far/ceiling-val.txt" ]; then
        log "ceiling of the far config"
        "$COBEV" ceiling --config "$OUT/far/hybrid-on-s$first/train.json" --split val \
            --limit "$LIMIT" > "$OUT/far/ceiling-val.txt"
    fi
    # shellcheck disable=SC2207
    models=($(models_of far "-on-s$first"))
    [ ${#models[@]} -gt 0 ] && analyze range/far range --max 110 \
        --config "$OUT/far/hybrid-on-s$first/train.json" "${models[@]}"
    return 0
}

FUSERS="${FUSERS:-cfs add concat ca3d sa3d vis_fuser cbam2d aff}"

stage_fusers() {
    local f name best
    for f in $FUSERS; do
        name="fusers/$f-s$first"
        # shellcheck disable=SC2046
        config "$name" "$RECIPE" "$DATA" "$first" $(lifting_patches hybrid on) \
            "model.fusion.method=\"$f\""
        train "$name" "$SCREEN_MINUTES"
        evaluate "$name"
    done
    # The confirmation: the screen's best non-CFS fuser (val Car moderate) against CFS.
    best=$(python3 - "$OUT" "$first" $FUSERS <<'PY'
import json, os, sys
out, seed, *fusers = sys.argv[1:]
def ap(f):
    p = f"{out}/fusers/{f}-s{seed}/eval-val/eval.json"
    return json.load(open(p))["headline"]["ap"]["Car"]["moderate"] if os.path.exists(p) else -1
print(max((f for f in fusers if f != "cfs"), key=ap))
PY
)
    for f in cfs "$best"; do
        name="fusers/confirm-$f-s$second"
        # shellcheck disable=SC2046
        config "$name" "$RECIPE" "$DATA" "$second" $(lifting_patches hybrid on) \
            "model.fusion.method=\"$f\""
        train "$name" "$MINUTES"
        evaluate "$name"
    done
}

stage_distill() {
    if [ ! -f "$LIDAR_DATA/single-infrastructure-split-data.json" ]; then
        log "synth with LiDAR -> $LIDAR_DATA"
        "$COBEV" synth --out "$LIDAR_DATA" "${SYNTH[@]}" --lidar > "$LIDAR_DATA.synth.txt"
    fi
    local teacher="distill/teacher-s$first"
    config "$teacher" "$RECIPE" "$LIDAR_DATA" "$first" \
        'data.train.load_points=true' 'data.val.load_points=true' \
        'teacher={"lidar":{"z_bound":[-1.0,3.0,0.5],"channels":[16,32],"out_channels":16,"intensity_scale":0.00392156862745098},"fuser_kernel":3}'
    train "$teacher" "$MINUTES"
    evaluate "$teacher"
    local seed name w
    local losses='"low_weight":1.0,"high_weight":1.0,"response_weight":1.0'
    local common='"adapter":true,"mask_overlap":0.1,"mask_min_radius":2,"qfl_beta":2.0,"smooth_l1_beta":1.0'
    for seed in "${seeds[@]}"; do
        name="distill/student-alone-s$seed"
        config "$name" "$RECIPE" "$LIDAR_DATA" "$seed"
        train "$name" "$MINUTES"
        evaluate "$name"
        name="distill/student-distilled-s$seed"
        config "$name" "$RECIPE" "$LIDAR_DATA" "$seed" "distill={$losses,$common}"
        train "$name" "$MINUTES" --teacher "$OUT/$teacher/train"
        evaluate "$name"
    done
    for w in low high response; do
        name="distill/student-$w-only-s$first"
        local one
        one=$(python3 -c "print(','.join(f'\"{k}_weight\":{1.0 if k == \"$w\" else 0.0}' for k in ('low','high','response')))")
        config "$name" "$RECIPE" "$LIDAR_DATA" "$first" "distill={$one,$common}"
        train "$name" "$SCREEN_MINUTES" --teacher "$OUT/$teacher/train"
        evaluate "$name"
    done
}

for stage in $STAGES; do
    case $stage in
        lifting) stage_lifting ;;
        robustness) stage_robustness ;;
        range) stage_range ;;
        fusers) stage_fusers ;;
        distill) stage_distill ;;
        report) ;;
        *) echo "unknown stage $stage (lifting robustness range fusers distill report)" >&2; exit 2 ;;
    esac
done
log "report -> $REPORT"
scripts/paper_claims_report.py "$OUT" "$REPORT" "$COBEV" \
    "SEEDS=\"$SEEDS\" MINUTES=$MINUTES SCREEN_MINUTES=$SCREEN_MINUTES LIMIT=$LIMIT PERTURB_LIMIT=$PERTURB_LIMIT TRIALS=$TRIALS scripts/paper_claims.sh"
