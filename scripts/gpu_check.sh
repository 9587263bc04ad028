#!/usr/bin/env bash
# The GPU check of issue 14, for a machine with an NVIDIA GPU, no Rust toolchain and no network:
# a prebuilt, stripped CUDA binary (scripts/build_cuda.sh makes dist/cobev-cuda and its .xz),
# the driver, CUDA 13's libraries and this repository's configs are all it needs. Within about five minutes it runs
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
BIN="${1:-$ROOT/dist/cobev-cuda}"
OUT="${2:-$ROOT/runs/gpu-check}"
DEVICE="${DEVICE:-cuda}"
TIMED="${TIMED:-3}"
export RUST_LOG="${RUST_LOG:-info}"
# The CPU reference of the R50 step needs ~14 GB; the estimate the check applies is twice that.
export COBEV_MEMORY_CHECK="${COBEV_MEMORY_CHECK:-off}"
mkdir -p "$OUT"

# The stripped binary is 59 MiB; what travels to a GPU machine beside the tree is its .xz.
if [ ! -e "$BIN" ] && [ -e "$BIN.xz" ]; then BIN="$BIN.xz"; fi
case "$BIN" in
    *.xz)
        unpacked="$OUT/$(basename "${BIN%.xz}")"
        if command -v xz > /dev/null; then
            xz -dc "$BIN" > "$unpacked"
        else
            python3 -c 'import lzma,shutil,sys; shutil.copyfileobj(lzma.open(sys.argv[1]), open(sys.argv[2], "wb"))' "$BIN" "$unpacked"
        fi
        chmod +x "$unpacked"
        BIN="$unpacked" ;;
esac
[ -x "$BIN" ] || { echo "no CUDA binary at $BIN (build it with scripts/build_cuda.sh)" >&2; exit 2; }
BIN="$(realpath "$BIN")"

# The binary needs the driver's libcuda.so.1 and CUDA 13's libcudart, libcublas(Lt) and
# libcurand (docs/gpu.md, "Running on a GPU machine"). An explicit COBEV_CUDA_LIBS wins; then
# a pip-installed CUDA 13 next to python3 (e.g. PyTorch's cu130 wheels); then a system toolkit.
cuda_libs=${COBEV_CUDA_LIBS:-}
if [ -z "$cuda_libs" ]; then
    cuda_libs=$(python3 - <<'PY' 2>/dev/null || true
import os, nvidia
for p in nvidia.__path__:
    for sub in ("cu13/lib", "cudnn/lib"):
        if os.path.isdir(os.path.join(p, sub)):
            print(os.path.join(p, sub))
PY
)
    cuda_libs=$(echo $cuda_libs | tr ' ' ':')
fi
if [ -z "$cuda_libs" ] && [ -e /usr/local/cuda/lib64/libcublas.so.13 ]; then
    cuda_libs=/usr/local/cuda/lib64
fi
export LD_LIBRARY_PATH="$cuda_libs${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
if ldd "$BIN" | grep -q "not found"; then
    echo "the CUDA binary cannot find these libraries (set COBEV_CUDA_LIBS or LD_LIBRARY_PATH):" >&2
    ldd "$BIN" | grep "not found" >&2
    exit 2
fi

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
