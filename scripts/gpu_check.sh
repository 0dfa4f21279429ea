#!/usr/bin/env bash
# The CUDA check, for a machine with an NVIDIA GPU (driver for CUDA 13.0 or newer, >= 580); not part of CI.
#
#   scripts/gpu_check.sh [LOGDIR]        (LOGDIR defaults to target/gpu_check)
#
# 1. builds `--features cuda` (release, binary and tests) with the toolkit of scripts/fetch_cuda_toolkit.sh, or the
#    one CUDA_ROOT names when it is set (its bin/nvcc, its lib/ or lib64/ libraries);
# 2. runs the parity tests (tests/parity.rs) with the networks on the GPU: NODRIFT3R_TEST_DEVICE=cuda, bounds 10x
#    the CPU's, TF32 off;
# 3. times DA3-LARGE (random weights, fp32) at 6, 12 and 24 views with `nodrift3r bench --device cuda`, with full
#    f32 matmuls and with TF32 (`--tf32`), and prints a table. The paper reports 0.108 s for 6 views of its Large
#    model on an A100 (its resolution and precision are the reference's: 504 px, mixed precision).
#
# Env: RES (bench side in px, default 504), VIEWS (default 6,12,24), REPEATS (default 5), CUDA_DEVICE (default 0),
# SKIP_TESTS=1, SKIP_BENCH=1. Logs: LOGDIR/{build,parity,bench_f32,bench_tf32}.log and LOGDIR/table.md.
set -euo pipefail

cd "$(dirname "$0")/.."
logs=${1:-target/gpu_check}
mkdir -p "$logs"
res=${RES:-504} views=${VIEWS:-6,12,24} repeats=${REPEATS:-5} dev=cuda:${CUDA_DEVICE:-0}

nvidia-smi --query-gpu=name,driver_version,compute_cap,memory.total --format=csv,noheader ||
  { echo "gpu_check: nvidia-smi failed: this needs a machine with an NVIDIA GPU and its driver" >&2; exit 1; }

command -v cargo >/dev/null || { echo "gpu_check: needs a Rust toolchain (cargo) on this machine" >&2; exit 1; }

if [[ -n "${CUDA_ROOT:-}" ]]; then
  lib=$CUDA_ROOT/lib64
  [[ -d "$lib" ]] || lib=$CUDA_ROOT/lib
  export CUDA_PATH=$CUDA_ROOT CUDA_HOME=$CUDA_ROOT PATH=$CUDA_ROOT/bin:$PATH
  export LD_LIBRARY_PATH=$lib${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}
else
  toolkit_env=$(scripts/fetch_cuda_toolkit.sh)   # (a failure stops here; inside eval "$(...)" it would not)
  eval "$toolkit_env"
fi
export CUDA_COMPUTE_CAP=${CUDA_COMPUTE_CAP:-$(nvidia-smi --query-gpu=compute_cap --format=csv,noheader | head -1 | tr -d '. ')}
echo "gpu_check: $(nvcc --version | grep release), CUDA_COMPUTE_CAP=$CUDA_COMPUTE_CAP"

t0=$(date +%s)
if ! cargo build --release --features cuda --bins --tests > "$logs/build.log" 2>&1; then
  tail -40 "$logs/build.log" >&2
  echo "gpu_check: build failed, see $logs/build.log" >&2
  exit 1
fi
echo "gpu_check: build took $(( $(date +%s) - t0 )) s"
bin=${CARGO_TARGET_DIR:-target}/release/nodrift3r

status=0
if [[ -z "${SKIP_TESTS:-}" ]]; then
  echo "gpu_check: parity tests on $dev"
  if ! NODRIFT3R_TEST_DEVICE=$dev cargo test --release --features cuda --test parity -- --test-threads 1 \
      > "$logs/parity.log" 2>&1; then
    status=1
    grep -E 'panicked|relative error .* > ' "$logs/parity.log" >&2 || tail -20 "$logs/parity.log" >&2
    echo "gpu_check: parity tests FAILED on $dev, see $logs/parity.log" >&2
  fi
  grep -E '^test |test result' "$logs/parity.log" || true
fi

if [[ -z "${SKIP_BENCH:-}" ]]; then
  for mode in f32 tf32; do
    flag=
    [[ $mode == tf32 ]] && flag=--tf32
    echo "gpu_check: bench $mode"
    "$bin" bench --device "$dev" $flag --preset da3-large --views "$views" --res "$res" --repeats "$repeats" \
      2> "$logs/bench_$mode.err" | tee "$logs/bench_$mode.log" || { status=1; tail -5 "$logs/bench_$mode.err" >&2; }
  done
  # rows: "da3-large 6 views x 504x504: total 0.12s (backbone 0.05s, head 0.06s, pose 0.00s), peak RSS ..."
  field() { sed -nE "s/^da3-large $1 views .*$2 ([0-9.]+)s.*/\1/p" "$logs/bench_$3.log"; }
  {
    echo "DA3-LARGE, random weights, ${res}x${res}, $(nvidia-smi --query-gpu=name --format=csv,noheader | head -1)"
    echo
    echo "| views | fp32 total (s) | backbone | head | pose | TF32 total (s) |"
    echo "|---|---|---|---|---|---|"
    for v in ${views//,/ }; do
      echo "| $v | $(field "$v" total f32) | $(field "$v" backbone f32) | $(field "$v" head f32) | $(field "$v" pose f32) | $(field "$v" total tf32) |"
    done
    echo
    echo "paper: 0.108 s for 6 views of DA3-Large on an A100"
  } | tee "$logs/table.md"
fi
exit $status
