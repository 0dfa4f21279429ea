#!/usr/bin/env bash
# Install the part of the CUDA 13.0 toolkit that `cargo build --features cuda` needs, from NVIDIA's PyPI wheels
# (no driver, no GPU, no root), and print the environment to build with:
#
#   eval "$(scripts/fetch_cuda_toolkit.sh [DIR])"
#   cargo build --release --features cuda
#
# DIR defaults to $NODRIFT3R_CUDA_DIR, else $XDG_CACHE_HOME/nodrift3r/cuda-13.0, else ~/.cache/nodrift3r/cuda-13.0.
# Does the work once (FORCE=1 redoes it); progress goes to stderr, the `export` lines to stdout.
#
# What the build needs, and why:
# - candle-kernels (build script, via cudaforge) compiles its .cu files with nvcc: to PTX, and into a static
#   library that links libcudart. nvcc needs cicc (nvvm), ptxas, fatbinary, the crt headers, cuda_runtime.h and
#   the CCCL headers (thrust, cub, cuda/std), and a host g++ (Debian's g++ 12 is supported by CUDA 13.0).
#   Without a GPU there is no nvidia-smi to ask for the compute capability: CUDA_COMPUTE_CAP must be set
#   (80 = A100, 90 = H100; PTX built for 80 also runs on newer GPUs, JIT-compiled by the driver).
# - cudarc is built by candle-core with `dynamic-linking`, so the binary is linked (DT_NEEDED) against libcuda,
#   libcublas, libcublasLt, libcurand, libnvrtc, libcudart and, for our `nccl` feature, libnccl. cudarc's
#   `dynamic-loading` cannot be chosen instead: it panics when both are on, and candle-core turns on the first.
#   The libraries come from the wheels; libcuda is the driver's own library, which no wheel ships, so this
#   script makes a link-time stub of it (lib/stubs/libcuda.so, soname libcuda.so.1, every entry point of cuda.h
#   returning CUDA_ERROR_STUB_LIBRARY), like the stub in NVIDIA's toolkit. At run time the driver's
#   libcuda.so.1 is used; the stub directory must not be on LD_LIBRARY_PATH.
# - cudarc reads the CUDA version from `nvcc --version` (13.0 here: it has bindings for 11.4 to 13.4).
#
# Running needs an NVIDIA driver for CUDA 13.0 or newer (>= 580) and LD_LIBRARY_PATH=$CUDA_ROOT/lib (printed).
set -euo pipefail

# Pinned: the CUDA 13.0 Update 2 set (`cuda-toolkit==13.0.2` on PyPI pins these), and the NCCL whose bindings
# cudarc's `nccl` feature selects (2.30).
wheels=(
  nvidia-cuda-nvcc==13.0.88
  nvidia-cuda-crt==13.0.88
  nvidia-nvvm==13.0.88
  nvidia-cuda-runtime==13.0.96
  nvidia-cuda-cccl==13.0.85
  nvidia-cuda-nvrtc==13.0.88
  nvidia-cublas==13.1.0.3
  nvidia-curand==10.4.0.35
  nvidia-nccl-cu13==2.30.7
)

if [[ $# -ge 1 ]]; then
  dir=$1
elif [[ -n "${NODRIFT3R_CUDA_DIR:-}" ]]; then
  dir=$NODRIFT3R_CUDA_DIR
elif [[ "${XDG_CACHE_HOME:-}" == /* ]]; then
  dir=$XDG_CACHE_HOME/nodrift3r/cuda-13.0
else
  dir=$HOME/.cache/nodrift3r/cuda-13.0
fi
mkdir -p "$dir"
dir=$(cd "$dir" && pwd)
root=$dir/root
log() { echo "fetch_cuda_toolkit: $*" >&2; }

py=${PYTHON:-python3}
stamp=$root/.installed
if [[ -f "$stamp" && "$(cat "$stamp")" == "${wheels[*]}" && -z "${FORCE:-}" ]]; then
  log "CUDA toolkit already in $root"
else
  "$py" -m pip --version >/dev/null 2>&1 || { log "needs python3 with pip"; exit 1; }
  log "downloading ${#wheels[@]} wheels into $dir/wheels (about 1 GB the first time)"
  "$py" -m pip download -q --disable-pip-version-check --no-deps --only-binary=:all: -d "$dir/wheels" "${wheels[@]}" >&2

  rm -rf "$dir/site" "$root"
  mkdir -p "$dir/site"
  for spec in "${wheels[@]}"; do
    name=${spec%%==*} version=${spec##*==}
    whl=$(ls "$dir/wheels/${name//-/_}-$version-"*.whl 2>/dev/null | head -1)
    [[ -n "$whl" ]] || { log "pip did not produce a wheel for $spec"; exit 1; }
    # unzip, keeping the executable bits (nvcc, cicc, ptxas ...)
    "$py" - "$whl" "$dir/site" <<'EOF'
import os, sys, zipfile
with zipfile.ZipFile(sys.argv[1]) as z:
    for info in z.infolist():
        path = z.extract(info, sys.argv[2])
        mode = (info.external_attr >> 16) & 0o777
        if mode:
            os.chmod(path, mode)
EOF
  done

  # The CUDA 13 wheels share one prefix, nvidia/cu13/{bin,include,lib,nvvm}: that is the toolkit root.
  mv "$dir/site/nvidia/cu13" "$root"
  # NCCL's wheel has its own prefix
  nccl=$dir/site/nvidia/nccl
  [[ -d "$nccl/lib" ]] || nccl=$(dirname "$(find "$dir/site" -name 'libnccl.so*' | head -1)")/..
  cp -a "$nccl"/include/. "$root/include/"
  cp -a "$nccl"/lib/libnccl.so* "$root/lib/"
  rm -rf "$dir/site"

  # The wheels ship runtime sonames only (libcublas.so.13): add the names the linker looks for (libcublas.so).
  for f in "$root"/lib/lib*.so.*; do
    base=$(basename "$f")
    dev=${base%%.so.*}.so
    [[ -e "$root/lib/$dev" ]] || ln -s "$base" "$root/lib/$dev"
  done
  ln -sfn lib "$root/lib64"

  # libcuda link stub: the entry points of cuda.h after the preprocessor (i.e. with their versioned names), and
  # cudaProfiler.h's three (that header is not in these wheels).
  mkdir -p "$root/lib/stubs"
  cc=${CC:-cc}
  { "$cc" -E -P -I"$root/include" "$root/include/cuda.h" | tr '\n' ' ' |
      grep -oE '\bCUresult[[:space:]]+cu[A-Za-z0-9_]+[[:space:]]*\(' | sed -E 's/^CUresult[[:space:]]+//; s/[[:space:]]*\($//'
    printf '%s\n' cuProfilerInitialize cuProfilerStart cuProfilerStop; } | sort -u |
    awk '{ printf "int %s(void) { return 34; /* CUDA_ERROR_STUB_LIBRARY */ }\n", $1 }' > "$root/lib/stubs/libcuda_stub.c"
  n=$(wc -l < "$root/lib/stubs/libcuda_stub.c")
  [[ "$n" -gt 300 ]] || { log "found only $n entry points in cuda.h"; exit 1; }
  "$cc" -shared -fPIC -Wl,-soname,libcuda.so.1 -o "$root/lib/stubs/libcuda.so" "$root/lib/stubs/libcuda_stub.c"
  log "libcuda link stub: $n entry points"

  "$root/bin/nvcc" --version >&2
  echo "${wheels[*]}" > "$stamp"
fi

cap=${CUDA_COMPUTE_CAP:-}
if [[ -z "$cap" ]] && command -v nvidia-smi >/dev/null 2>&1; then
  cap=$(nvidia-smi --query-gpu=compute_cap --format=csv,noheader 2>/dev/null | head -1 | tr -d '. ' || true)
fi
cat <<EOF
export CUDA_ROOT="$root"
export CUDA_PATH="$root"
export CUDA_HOME="$root"
export PATH="$root/bin:\$PATH"
export LD_LIBRARY_PATH="$root/lib\${LD_LIBRARY_PATH:+:\$LD_LIBRARY_PATH}"
export CUDA_COMPUTE_CAP="${cap:-80}"
EOF
