#!/usr/bin/env bash
# The training step of cobev against its PyTorch peer (scripts/bench/torch_train_step.py), side
# by side (issue 13; docs/performance.md "Training step against PyTorch"). For each thread count
# and round, each config runs once in cobev (`cobev bench --model train-step`) and once in
# PyTorch, alternately, on the same machine load; each run times WARMUP + STEPS steps of batch
# BATCH. Prints a markdown table of medians and the cobev / PyTorch ratio per round.
#
#   scripts/bench/train_step_vs_pytorch.sh            # cpu_r18 and tiny, 1 and 2 threads, 3 rounds
#   CONFIGS=configs/train/cpu_r18_synth.json THREADS=2 ROUNDS=5 scripts/bench/train_step_vs_pytorch.sh
#
# Needs a release build (cargo build --release --bin cobev, or COBEV=path) and a Python with
# scripts/bench/requirements.txt (PYTHON, default /tmp/torchvenv/bin/python).
set -euo pipefail
cd "$(dirname "$0")/../.."
OUT="${OUT:-runs/step-vs-pytorch}"
CONFIGS="${CONFIGS:-configs/train/cpu_r18_synth.json configs/train/tiny_synth.json}"
THREADS="${THREADS:-1 2}"
ROUNDS="${ROUNDS:-3}"
STEPS="${STEPS:-5}"
WARMUP="${WARMUP:-2}"
BATCH="${BATCH:-4}"
PYTHON="${PYTHON:-/tmp/torchvenv/bin/python}"
COBEV="${COBEV:-${CARGO_TARGET_DIR:-target}/release/cobev}"
export RUST_LOG="${RUST_LOG:-warn}"

[ -x "$COBEV" ] || { echo "no cobev binary at $COBEV (cargo build --release --bin cobev)" >&2; exit 1; }
"$PYTHON" -c "import torch, torchvision" || {
    echo "$PYTHON lacks torch: python3 -m venv /tmp/torchvenv && /tmp/torchvenv/bin/pip install -r scripts/bench/requirements.txt" >&2
    exit 1
}
mkdir -p "$OUT"
# A small synthetic set with depth maps (the dense lifting supervision needs them); the batch
# is loaded once, so its size does not matter.
[ -f "$OUT/data/single-infrastructure-split-data.json" ] ||
    "$COBEV" synth --out "$OUT/data" --intersections 2 --frames-per-intersection 8 --depth > "$OUT/synth.txt"
for c in $CONFIGS; do
    name=$(basename "$c" .json)
    scripts/retarget_config.py "$c" "$OUT/$name.json" "$OUT/data" --no-val
    "$COBEV" model-info --config "$(python3 -c 'import json,sys; print(json.load(open(sys.argv[1]))["model"])' "$OUT/$name.json")" \
        --shapes "$OUT/$name.shapes.json" > "$OUT/$name.model-info.txt"
done
for t in $THREADS; do
    for r in $(seq "$ROUNDS"); do
        for c in $CONFIGS; do
            name=$(basename "$c" .json)
            echo "threads $t round $r $name: cobev" >&2
            RAYON_NUM_THREADS=$t "$COBEV" bench --model train-step --config "$OUT/$name.json" --batch "$BATCH" \
                --steps "$STEPS" --warmup "$WARMUP" --json "$OUT/cobev-$name-t$t-r$r.json" > /dev/null
            echo "threads $t round $r $name: pytorch" >&2
            OMP_NUM_THREADS=$t "$PYTHON" scripts/bench/torch_train_step.py --config "$OUT/$name.json" --batch "$BATCH" \
                --steps "$STEPS" --warmup "$WARMUP" --threads "$t" --shapes "$OUT/$name.shapes.json" \
                --out "$OUT/torch-$name-t$t-r$r.json" > /dev/null
        done
    done
done
python3 - "$OUT" "$ROUNDS" "$BATCH" "$CONFIGS" "$THREADS" <<'PY' | tee "$OUT/summary.md"
import json, os, statistics, sys
out, rounds, batch, configs, threads = sys.argv[1], int(sys.argv[2]), sys.argv[3], sys.argv[4].split(), sys.argv[5].split()
cpu = next((l.split(':', 1)[1].strip() for l in open('/proc/cpuinfo') if l.startswith('model name')), '?')
print(f"Training step, batch {batch}, {cpu}, {os.cpu_count()} cores; medians over each run's timed steps; "
      f"{rounds} alternating rounds.\n")
print("| config | threads | cobev step s (fwd / bwd / opt) | PyTorch step s (fwd / bwd / opt) | cobev / PyTorch per round | median | faults/step cobev / PyTorch | peak RSS MiB cobev / PyTorch |")
print("|---|---:|---|---|---|---:|---|---|")
for c in configs:
    name = os.path.basename(c)[:-5]
    for t in threads:
        ours = [json.load(open(f"{out}/cobev-{name}-t{t}-r{r}.json")) for r in range(1, rounds + 1)]
        peer = [json.load(open(f"{out}/torch-{name}-t{t}-r{r}.json")) for r in range(1, rounds + 1)]
        assert ours[0]["parameters"] == peer[0]["parameters"], (ours[0]["parameters"], peer[0]["parameters"])
        ratios = [a["median"]["step_s"] / b["median"]["step_s"] for a, b in zip(ours, peer)]
        def parts(runs):
            m = lambda k: statistics.median(x["median"][k] for x in runs)
            return f"{m('step_s'):.3f} ({m('forward_s'):.3f} / {m('backward_s'):.3f} / {m('optimizer_s'):.3f})"
        f = lambda runs: statistics.median(x["median"]["minor_faults"] for x in runs)
        rss = lambda runs: max(x["peak_rss_bytes"] for x in runs) / 2**20
        print(f"| {name} ({ours[0]['parameters'] / 1e6:.2f} M) | {t} | {parts(ours)} | {parts(peer)} | "
              f"{' '.join(f'{x:.2f}' for x in ratios)} | **{statistics.median(ratios):.2f}×** | "
              f"{f(ours):.0f} / {f(peer):.0f} | {rss(ours):.0f} / {rss(peer):.0f} |")
PY
