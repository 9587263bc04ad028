#!/usr/bin/env bash
# The GPU check of issue 14, for a machine with an NVIDIA GPU, no Rust toolchain and no network:
# a prebuilt, stripped CUDA binary (scripts/build_cuda.sh makes dist/cobev-cuda) and this
# repository's configs are all it needs. Within about five minutes it runs
#   1. every custom op's case on the GPU against the CPU kernels (values and gradients), and
#      the bf16 / f16 convolutions against f32;
#   2. one training step (losses, gradient norm) of the tiny config and of the DAIR-V2X-I R50
#      config at 864x1536, batch 2, on the GPU against the CPU;
#   3. timings on the GPU: the eval forward of one image and training steps per second of both
#      configs (and, with BF16=1, of the R50 config in bf16).
# The report goes to $OUT/report.md and $OUT/report.json (docs/gpu.md explains the columns).
#
#   scripts/gpu_check.sh [BINARY] [OUT]        # defaults: dist/cobev-cuda runs/gpu-check
#   DEVICE=cuda:1 TIMED=5 BF16=1 scripts/gpu_check.sh
#   DEVICE=cpu R50=0 scripts/gpu_check.sh target/release/cobev   # a dry run on a CPU machine
set -euo pipefail
ROOT="$(cd "$(dirname "$0")/.." && pwd)"
BIN="$(realpath "${1:-$ROOT/dist/cobev-cuda}")"
OUT="${2:-$ROOT/runs/gpu-check}"
DEVICE="${DEVICE:-cuda}"
TIMED="${TIMED:-3}"
export RUST_LOG="${RUST_LOG:-info}"
# The CPU reference of the R50 step needs ~14 GB; the estimate the check applies is twice that.
export COBEV_MEMORY_CHECK="${COBEV_MEMORY_CHECK:-off}"

[ -x "$BIN" ] || { echo "no CUDA binary at $BIN (build it with scripts/build_cuda.sh)" >&2; exit 2; }

# The binary links libcublas, libcublasLt, libcurand and libnvrtc of CUDA 12/13 and dlopens
# nothing else; libcuda.so.1 comes with the driver. Where the loader cannot find them, look in
# the usual places: a CUDA toolkit, and pip's nvidia-* wheels (e.g. those PyTorch installs).
missing() { ldd "$BIN" | grep -q "not found"; }
if missing; then
    for d in "${CUDA_HOME:-/usr/local/cuda}"/lib64 /usr/local/cuda*/lib64 /usr/lib/x86_64-linux-gnu \
             $(python3 -c 'import site,sys; print(" ".join(site.getsitepackages()))' 2>/dev/null | \
               xargs -n1 -I{} sh -c 'ls -d {}/nvidia/*/lib 2>/dev/null' || true); do
        [ -d "$d" ] && export LD_LIBRARY_PATH="$d${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
    done
fi
if missing; then
    echo "the CUDA binary cannot find these libraries (set LD_LIBRARY_PATH):" >&2
    ldd "$BIN" | grep "not found" >&2
    exit 2
fi

mkdir -p "$OUT"
{ nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv 2>/dev/null || echo "nvidia-smi: not available"; } \
    | tee "$OUT/gpu.txt"
nproc | sed 's/^/cpu cores: /' | tee -a "$OUT/gpu.txt"

# A small synthetic DAIR-V2X-I set (the generator's defaults, 2 intersections × 3 frames).
"$BIN" synth --out "$OUT/data" --intersections 2 --frames-per-intersection 3 \
    --heterologous-every 0 --val-every 3 > "$OUT/synth.txt"
train_config() { # $1 model config, $2 output, $3 precision
    cat > "$2" <<JSON
{"model": "$ROOT/configs/$1",
 "data": {"train": {"format": "dair", "root": "$OUT/data", "split": "train",
                    "split_file": "$OUT/data/single-infrastructure-split-data.json"}},
 "train": {"epochs": 1, "batch_size": 2, "lr": 0.0002, "precision": "$3"},
 "eval": {"protocol": "dair-v2x-i"}}
JSON
}
train_config tiny.json "$OUT/tiny.json" f32
train_config dair_r50_128x128.json "$OUT/dair_r50.json" f32

start=$(date +%s)
configs=(--config "$OUT/tiny.json")
[ "${R50:-1}" = 1 ] && configs+=(--config "$OUT/dair_r50.json")
"$BIN" device-check --device "$DEVICE" "${configs[@]}" \
    --batch 2 --timed "$TIMED" --json "$OUT/report.json" 2> "$OUT/check.log" | tee "$OUT/report.md"
status=${PIPESTATUS[0]}
if [ "${BF16:-0}" = 1 ]; then
    train_config dair_r50_128x128.json "$OUT/dair_r50_bf16.json" bf16
    "$BIN" bench --device "$DEVICE" --model train-step --config "$OUT/dair_r50_bf16.json" \
        --batch 2 --steps "$TIMED" --warmup 1 --json "$OUT/r50_bf16_step.json" 2>> "$OUT/check.log" \
        | tee "$OUT/r50_bf16_step.md"
fi
echo "gpu check: $(( $(date +%s) - start )) s, exit status $status; report in $OUT/report.md"
exit "$status"
