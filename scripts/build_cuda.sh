#!/usr/bin/env bash
# Build the CUDA-enabled `cobev` binary (dist/cobev-cuda) on a machine that has
# no GPU and no CUDA toolkit: only Rust, python3 (with venv and pip), a C/C++
# compiler (g++ is nvcc's host compiler) and access to PyPI and crates.io.
#
#   scripts/build_cuda.sh            # cargo build --release --locked -p cobev-cli --features cuda
#   scripts/build_cuda.sh --cudnn    # the same with --features cudnn (downloads cuDNN, ~500 MB)
#   scripts/build_cuda.sh --env      # only set up the toolkit; print the exports for a manual cargo
#
# What it does (docs/gpu.md, "Building the CUDA binary", says more):
#   1. a Python venv in $COBEV_CUDA_CACHE with NVIDIA's CUDA 13.0 wheels, pinned
#      (the CUDA 12 nvcc wheels ship ptxas but no nvcc/cicc: they cannot compile .cu);
#   2. a CUDA_ROOT-like folder (bin/ include/ nvvm/ lib64/) made of links into the wheels;
#   3. a link-time stub libcuda.so in lib64/stubs (no wheel ships the driver or a stub);
#   4. cargo build with CUDA_ROOT, PATH and CUDA_COMPUTE_CAP set;
#   5. dist/cobev-cuda, stripped, dist/cobev-cuda.xz, and the libraries it needs at run time (ldd).
# A second run reuses the venv (pip finds the pins satisfied and downloads nothing)
# and cargo's target folder.
#
# Environment it honours:
#   COBEV_CUDA_CACHE   where the venv and the toolkit folder go (default $HOME/.cache/cobev/cuda-toolkit)
#   COBEV_CUDA_ROOT    use this existing CUDA 13 toolkit (e.g. /usr/local/cuda) instead of the wheels
#   CUDA_COMPUTE_CAP   the PTX target of candle's kernels (default 80: compute_80 PTX, which the
#                      driver JIT-compiles for A100, H100 and H200; 90 means compute_90a, Hopper only)
#   CARGO_TARGET_DIR   cargo's target folder (default: the workspace's target/)
#   PYTHON             the interpreter that makes the venv (default python3)
#   NVCC_CCBIN         host compiler for nvcc (cudaforge then adds -allow-unsupported-compiler)
#   CUDAFORGE_THREADS  how many nvcc processes candle-kernels runs at once (default: half the cores)
set -euo pipefail

# ---- pinned versions: the CUDA 13.0 Update 2 set (PyPI's cuda-toolkit==13.0.2 pins exactly
# these). The GPU machines this project uses have driver 580 and CUDA 13.0: PTX built by
# nvcc 13.0 needs a driver >= 580, and the binary needs the .so.13 libraries at run time.
CUDA_PINS=(
    nvidia-cuda-nvcc==13.0.88      # nvcc, ptxas, fatbinary, nvlink, cudafe++
    nvidia-cuda-crt==13.0.88       # include/crt (nvcc's own headers)
    nvidia-nvvm==13.0.88           # nvvm/bin/cicc, libnvvm, libdevice
    nvidia-cuda-runtime==13.0.96   # cuda_runtime.h, cuda.h, libcudart.so.13
    nvidia-cuda-cccl==13.0.85      # thrust/cub/libcu++ headers (candle's sort and moe kernels)
    nvidia-cublas==13.1.0.3        # libcublas.so.13, libcublasLt.so.13
    nvidia-curand==10.4.0.35       # libcurand.so.10
    nvidia-cuda-nvrtc==13.0.88     # libnvrtc.so.13
)
# cudarc 0.19.10's `cudnn` feature binds the cuDNN 9.21 API.
CUDNN_PINS=(nvidia-cudnn-cu13==9.21.1.3)
CUDA_RELEASE=13.0 # what nvcc --version must report

usage() { awk 'NR == 1 { next } /^#/ { sub(/^# ?/, ""); print; next } { exit }' "$0"; }

features=cuda
bin_name=cobev-cuda
env_only=0
for arg in "$@"; do
    case "$arg" in
        --cudnn) features=cudnn; bin_name=cobev-cuda-cudnn ;;
        --env) env_only=1 ;;
        -h|--help) usage; exit 0 ;;
        *) echo "build_cuda.sh: unknown argument '$arg' (try --help)" >&2; exit 2 ;;
    esac
done

repo=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$repo"
cache=${COBEV_CUDA_CACHE:-$HOME/.cache/cobev/cuda-toolkit}
export CUDA_COMPUTE_CAP=${CUDA_COMPUTE_CAP:-80}
log() { echo "build_cuda.sh: $*" >&2; }
started=$(date +%s)

if [[ -n "${COBEV_CUDA_ROOT:-}" ]]; then
    # ---- an installed toolkit: it has bin/nvcc, lib64/ and lib64/stubs/libcuda.so already.
    root=$COBEV_CUDA_ROOT
    [[ -x "$root/bin/nvcc" ]] || { log "COBEV_CUDA_ROOT=$root has no bin/nvcc"; exit 1; }
    libdir=$root/lib64
    [[ -d "$libdir" ]] || libdir=$root/lib
else
    # ---- 1. the venv with the pinned wheels.
    venv=$cache/venv
    if [[ ! -x "$venv/bin/python" ]]; then
        log "creating the venv $venv"
        mkdir -p "$cache"
        "${PYTHON:-python3}" -m venv "$venv"
    fi
    pins=("${CUDA_PINS[@]}")
    [[ $features == cudnn ]] && pins+=("${CUDNN_PINS[@]}")
    # Already-satisfied == pins need no network, so a rerun is quick and works offline.
    "$venv/bin/python" -m pip install --disable-pip-version-check --no-input -q "${pins[@]}"
    site=$("$venv/bin/python" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')
    cu=$site/nvidia/cu13 # the CUDA 13 wheels share this prefix: bin/ include/ lib/ nvvm/
    [[ -x "$cu/bin/nvcc" && -x "$cu/nvvm/bin/cicc" ]] || { log "no nvcc/cicc under $cu"; exit 1; }

    # ---- 2. the CUDA_ROOT-like folder. nvcc.profile finds include/ and nvvm/ from nvcc's
    # own folder; cudarc and candle's build scripts look in $CUDA_ROOT/lib64 and lib64/stubs
    # for what to link (-lcuda -lcudart -lcublas -lcublasLt -lcurand -lnvrtc [-lcudnn]), and
    # the wheels hold only versioned names (libcublas.so.13), so lib64/ gets the
    # unversioned links the linker asks for.
    root=$cache/cuda-$CUDA_RELEASE
    mkdir -p "$root"
    for d in bin include nvvm; do ln -sfn "$cu/$d" "$root/$d"; done
    rm -rf "$root/lib64.new" && mkdir -p "$root/lib64.new/stubs"
    libsrc=("$cu/lib")
    [[ $features == cudnn ]] && libsrc+=("$site/nvidia/cudnn/lib")
    for dir in "${libsrc[@]}"; do
        for f in "$dir"/*.so.*; do
            base=$(basename "$f")
            ln -sfn "$f" "$root/lib64.new/$base"
            ln -sfn "$base" "$root/lib64.new/${base%%.so.*}.so" # libcublas.so -> libcublas.so.13
        done
    done
    # The previous run's stub is kept if its symbol list is unchanged (step 3).
    [[ -d "$root/lib64/stubs" ]] && cp -a "$root/lib64/stubs/." "$root/lib64.new/stubs/"
    rm -rf "$root/lib64" && mv "$root/lib64.new" "$root/lib64"
    ln -sfn lib64 "$root/lib"
    libdir=$root/lib64

    # ---- 3. libcuda.so for the linker only. The driver's library (libcuda.so.1) comes with
    # the NVIDIA driver on the GPU machine; no wheel ships it or a stub of it, so we make
    # one: every cu* function that cudarc's driver bindings declare, each returning
    # CUDA_ERROR_STUB_LIBRARY (34), with the driver's soname libcuda.so.1 so the binary
    # records a need for the real one. It lives in lib64/stubs, which the linker searches
    # (cudarc adds $CUDA_ROOT/lib64/stubs) but which is on no run-time path: cargo sets no
    # rpath, LD_LIBRARY_PATH below leaves stubs/ out, and there is no libcuda.so.1 file.
    shipped=$(find "$site/nvidia" -name 'libcuda.so*' -print -quit)
    if [[ -n "$shipped" ]]; then
        ln -sfn "$shipped" "$root/lib64/stubs/libcuda.so"
    else
        cudarc=$(cargo metadata --format-version 1 --locked --features "cobev-cli/$features" |
            "$venv/bin/python" -c 'import json, sys, os
for p in json.load(sys.stdin)["packages"]:
    if p["name"] == "cudarc": print(os.path.dirname(p["manifest_path"]))')
        [[ -n "$cudarc" ]] || { log "cudarc is not in the resolved workspace"; exit 1; }
        stub_c=$root/lib64/stubs/libcuda_stub.c
        {
            echo "/* Link-time stub of libcuda.so.1, generated by scripts/build_cuda.sh from"
            echo "   $(basename "$cudarc")/src/driver/sys/mod.rs. Never load it at run time. */"
            grep -oE '^[[:space:]]+fn cu[A-Za-z0-9_]+\(' "$cudarc/src/driver/sys/mod.rs" |
                tr -d ' (' | sed 's/^fn//' | sort -u |
                sed 's/.*/int &(void) { return 34; }/'
        } >"$stub_c.new"
        if [[ -f "$root/lib64/stubs/libcuda.so" ]] && cmp -s "$stub_c.new" "$stub_c"; then
            rm "$stub_c.new"
        else
            mv "$stub_c.new" "$stub_c"
            "${CC:-cc}" -shared -fPIC -O0 -w -Wl,-soname,libcuda.so.1 \
                -o "$root/lib64/stubs/libcuda.so" "$stub_c"
            log "built the link-time stub $root/lib64/stubs/libcuda.so ($(grep -c '^int' "$stub_c") symbols)"
        fi
    fi
fi

# ---- 4. the build environment. cudaforge (candle-kernels' build script) finds nvcc on PATH
# and reads CUDA_COMPUTE_CAP (it would ask nvidia-smi otherwise); cudarc reads
# `nvcc --version` for the CUDA version and CUDA_ROOT/CUDA_PATH/CUDA_HOME for link paths.
export CUDA_ROOT=$root CUDA_PATH=$root CUDA_HOME=$root
export PATH=$root/bin:$PATH
# For nvcc's tools and for the linker's lookup of libcublas.so.13's own libcublasLt.so.13.
export LD_LIBRARY_PATH=$libdir${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}
nvcc_release=$(nvcc --version | sed -n 's/.*release \([0-9.]*\),.*/\1/p')
if [[ -z "${COBEV_CUDA_ROOT:-}" && "$nvcc_release" != "$CUDA_RELEASE" ]]; then
    log "nvcc reports release '$nvcc_release', expected $CUDA_RELEASE"; exit 1
fi

if [[ $env_only == 1 ]]; then
    echo "export CUDA_ROOT=$root CUDA_PATH=$root CUDA_HOME=$root CUDA_COMPUTE_CAP=$CUDA_COMPUTE_CAP"
    echo "export PATH=$root/bin:\$PATH"
    echo "export LD_LIBRARY_PATH=$libdir\${LD_LIBRARY_PATH:+:\$LD_LIBRARY_PATH}"
    exit 0
fi

log "nvcc $nvcc_release, CUDA_COMPUTE_CAP=$CUDA_COMPUTE_CAP, cargo build --features $features"
cargo build --release --locked -p cobev-cli --features "$features"

# ---- 5. dist/, stripped, and what it needs at run time.
target=$(cargo metadata --format-version 1 --no-deps --locked |
    python3 -c 'import json, sys; print(json.load(sys.stdin)["target_directory"])')
mkdir -p dist
cp "$target/release/cobev" "dist/$bin_name.unstripped"
strip -o "dist/$bin_name" "dist/$bin_name.unstripped"
size() { stat -c %s "$1" | awk '{printf "%.1f MiB", $1 / 1048576}'; }
log "dist/$bin_name: $(size "dist/$bin_name") stripped, $(size "dist/$bin_name.unstripped") before"
rm "dist/$bin_name.unstripped"
# The device machines take the working tree plus carried files up to 64 MiB, and the tree
# is ~56 MiB already: the .xz (~8 MiB) is the form that fits.
xz -T1 -9e -k -f "dist/$bin_name" # one thread: one block, the smallest file
log "dist/$bin_name.xz: $(size "dist/$bin_name.xz")"
{
    echo "binary: dist/$bin_name ($(git describe --always --dirty 2>/dev/null || echo '?'))"
    echo "cargo features: $features; CUDA_COMPUTE_CAP=$CUDA_COMPUTE_CAP; nvcc $nvcc_release"
    echo "built with: $(rustc --version)"
    [[ -z "${COBEV_CUDA_ROOT:-}" ]] && echo "wheels: ${pins[*]}"
    echo "needs at run time (DT_NEEDED):"
    readelf -d "dist/$bin_name" | sed -n 's/.*(NEEDED).*\[\(.*\)\]/  \1/p'
} >"dist/$bin_name.txt"
cat "dist/$bin_name.txt"
echo "ldd dist/$bin_name (libcuda.so.1 comes with the NVIDIA driver, so it is 'not found' on a"
echo "machine without one; the rest resolve here through LD_LIBRARY_PATH=$libdir):"
ldd "dist/$bin_name" | sed 's/^/  /'
log "done in $(($(date +%s) - started)) s"
