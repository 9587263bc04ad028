#!/usr/bin/env bash
# Training-step benchmark (not a CI test; docs/performance.md "Whole training step"): the tiny
# config's full training step (data loading, forward, backward, AdamW) with the project's conv
# kernels (COBEV_CONV=fast, the default) and with stock candle's (COBEV_CONV=candle), run
# alternately on the same synthetic set so both see the same machine load. Reports the median
# seconds per step over steps 3..STEPS of each run, and the ratio.
#
#   scripts/train_step_bench.sh                   # 2 threads, 3 rounds of 12 steps
#   THREADS=1 ROUNDS=5 STEPS=20 scripts/train_step_bench.sh
set -euo pipefail
cd "$(dirname "$0")/.."
OUT="${OUT:-runs/train-step-bench}"
THREADS="${THREADS:-2}"
ROUNDS="${ROUNDS:-3}"
STEPS="${STEPS:-12}"
export RAYON_NUM_THREADS="$THREADS"
export RUST_LOG="${RUST_LOG:-warn}"

cargo build --release --bin cobev
COBEV=target/release/cobev
rm -rf "$OUT"
mkdir -p "$OUT"
"$COBEV" synth --out "$OUT/data" > "$OUT/synth.txt"
scripts/retarget_config.py configs/train/tiny_synth.json "$OUT/train.json" "$OUT/data" --no-val
for r in $(seq "$ROUNDS"); do
    for backend in fast candle; do
        COBEV_CONV=$backend "$COBEV" train --config "$OUT/train.json" --out "$OUT/$backend-$r" \
            --max-steps "$STEPS" --quiet > /dev/null
    done
done
python3 - "$OUT" "$ROUNDS" "$THREADS" "$STEPS" <<'PY' | tee "$OUT/summary.md"
import json, statistics, sys
out, rounds, threads, steps = sys.argv[1], int(sys.argv[2]), sys.argv[3], sys.argv[4]
def per_step(run):
    t = [json.loads(l)["elapsed_s"] for l in open(f"{out}/{run}/metrics.jsonl") if '"train"' in l]
    return statistics.median(b - a for a, b in zip(t[1:], t[2:]))  # steps 3.. (after warm-up)
print(f"tiny config, batch 4, {threads} threads, {rounds} alternating rounds of {steps} steps\n")
print("| round | fast s/step | candle s/step | candle / fast |")
print("|---|---:|---:|---:|")
ratios = []
for r in range(1, rounds + 1):
    f, c = per_step(f"fast-{r}"), per_step(f"candle-{r}")
    ratios.append(c / f)
    print(f"| {r} | {f:.3f} | {c:.3f} | {c / f:.2f}x |")
print(f"\nmedian speed-up of the training step: {statistics.median(ratios):.2f}x")
PY
