#!/usr/bin/env bash
# The one command to run on a machine with an NVIDIA GPU (driver for CUDA 13.0 or newer, >= 580); not part of CI.
#
#   scripts/gpu_check.sh [LOGDIR]        (LOGDIR defaults to target/gpu_check)
#
# Budget: 10 minutes on a 16-core machine with one H100, build included (README, "GPU check", has the estimate).
#  1. builds `--features cuda` in release for the GPU's compute capability, and only what the checks run: the
#     binary and the parity and gradient test binaries. Toolkit: scripts/fetch_cuda_toolkit.sh, or CUDA_ROOT.
#  2. parity tests (tests/parity.rs) with the networks on the GPU: NODRIFT3R_TEST_DEVICE=cuda, bounds 10x the CPU's,
#     TF32 off;
#  3. the gradient test on the GPU against the CPU (tests/rgc_gradients.rs f32_fast_paths_agree_with_f64_gradients:
#     f32 on CUDA vs f64 on the CPU, relative L2 difference of every parameter's gradient <= 1e-3; the dispatch test);
#  4. a 30-step `finetune` on CUDA of the tiny bundled RGC model on a synthesized scene (3 views + 1 target at 112 px,
#     no LPIPS so that no weights are needed), and the same first 3 steps on the CPU: the loss must fall (mean of the
#     last 5 steps below the first 5) and steps 0-2 must match the CPU's losses to 1e-3 relative;
#  5. `eval --device cuda` of that model on the synthesized scene;
#  6. `bench` (inference) and `bench --train` (one RGC training step, rendered on the same GPU through wgpu) for
#     DA3-LARGE (random weights) at VIEWS, fp32 and TF32, with the peak GPU memory of each run (nvidia-smi, sampled
#     every 50 ms);
#  7. with two or more GPUs: a 2-rank NCCL run against one process with --accumulate 2 (same losses to 1e-4).
# Prints one table and writes it to LOGDIR/table.md; exits non-zero when a check failed.
#
# Env: RES (bench side, default 224), VIEWS (default 6,12,24), TRAIN_VIEWS (default 6,12), REPEATS (default 3),
# CUDA_DEVICE (default 0), SKIP_TESTS=1, SKIP_TRAIN=1, SKIP_BENCH=1, FULL_RES=1 (also bench at 504 px, the paper's
# inference setting; not in the 10-minute budget).
set -euo pipefail

cd "$(dirname "$0")/.."
logs=${1:-target/gpu_check}
mkdir -p "$logs"
res=${RES:-224} views=${VIEWS:-6,12,24} train_views=${TRAIN_VIEWS:-6,12} repeats=${REPEATS:-3}
ordinal=${CUDA_DEVICE:-0} dev=cuda:${CUDA_DEVICE:-0}
rows=()   # "| check | result | detail |"
status=0
row() { rows+=("| $1 | $2 | $3 |"); [[ $2 == FAIL ]] && status=1; echo "gpu_check: $1: $2 $3"; }

gpu=$(nvidia-smi --query-gpu=name,driver_version,compute_cap,memory.total --format=csv,noheader -i "$ordinal") ||
  { echo "gpu_check: nvidia-smi failed: this needs a machine with an NVIDIA GPU and its driver" >&2; exit 1; }
gpus=$(nvidia-smi --query-gpu=name --format=csv,noheader | wc -l)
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
# candle-kernels compiles its PTX for this compute capability only
export CUDA_COMPUTE_CAP=${CUDA_COMPUTE_CAP:-$(nvidia-smi --query-gpu=compute_cap --format=csv,noheader -i "$ordinal" | tr -d '. ')}
echo "gpu_check: $gpu; $(nvcc --version | grep release), CUDA_COMPUTE_CAP=$CUDA_COMPUTE_CAP"

t0=$(date +%s)
build=(cargo build --release --features cuda --bin nodrift3r --test parity --test rgc_gradients)
if ! "${build[@]}" > "$logs/build.log" 2>&1; then
  tail -40 "$logs/build.log" >&2
  echo "gpu_check: build failed, see $logs/build.log" >&2
  exit 1
fi
row build ok "$(( $(date +%s) - t0 )) s wall"
bin=${CARGO_TARGET_DIR:-target}/release/nodrift3r
test_run() { NODRIFT3R_TEST_DEVICE=$dev cargo test --release --features cuda "$@" -- --test-threads 1; }

if [[ -z "${SKIP_TESTS:-}" ]]; then
  if test_run --test parity > "$logs/parity.log" 2>&1; then
    row "parity on $dev" ok "$(grep -E '^test result' "$logs/parity.log" | head -1)"
  else
    row "parity on $dev" FAIL "see $logs/parity.log: $(grep -E 'panicked|relative error .* > ' "$logs/parity.log" | head -3 | tr '\n' ' ')"
  fi
  if test_run --test rgc_gradients f32_fast_paths_agree_with_f64_gradients a_training_step_dispatches \
      > "$logs/gradients.log" 2>&1; then
    row "gradients: CUDA f32 vs CPU f64" ok "$(grep -o 'worst f32-vs-f64 gradient difference: .*' "$logs/gradients.log") (bound 1e-3)"
  else
    row "gradients: CUDA f32 vs CPU f64" FAIL "see $logs/gradients.log"
  fi
fi

# peak GPU memory of a command: nvidia-smi sampled every 50 ms while it runs (MiB, minus the idle baseline)
with_peak_memory() {
  local out=$1; shift
  local idle; idle=$(nvidia-smi --query-gpu=memory.used --format=csv,noheader,nounits -i "$ordinal")
  nvidia-smi --query-gpu=memory.used --format=csv,noheader,nounits -i "$ordinal" -lms 50 > "$out.mem" &
  local smi=$!
  local rc=0
  "$@" || rc=$?
  kill "$smi" 2>/dev/null; wait "$smi" 2>/dev/null || true
  peak_mib=$(( $(sort -n "$out.mem" | tail -1) - idle ))
  return $rc
}

if [[ -z "${SKIP_TRAIN:-}" ]]; then
  scene=$logs/scene
  rm -rf "$scene" "$logs/ft_cuda" "$logs/ft_cpu" "$logs/eval"
  "$bin" synthesize -o "$scene" --frames 24 --size 112x112 --seed 3 > /dev/null 2> "$logs/synthesize.log"
  ft=(finetune --model fixtures/da3/swiglu --data "$scene" --views 3 --targets 1 --res 112 --lpips-weight 0
      --no-curriculum --g-max 3 --save-every 1000 --val-every 0 --seed 1 --lr 2e-3 --warmup 2)
  if with_peak_memory "$logs/ft_cuda" "$bin" "${ft[@]}" --steps 30 --device "$dev" --renderer auto -o "$logs/ft_cuda" \
      > "$logs/ft_cuda.log" 2>&1 &&
     "$bin" "${ft[@]}" --steps 3 --device cpu --renderer cpu --threads 16 -o "$logs/ft_cpu" > "$logs/ft_cpu.log" 2>&1; then
    verdict=$(python3 - "$logs/ft_cuda/log.jsonl" "$logs/ft_cpu/log.jsonl" <<'PY'
import json, sys
gpu = [json.loads(l)["loss"] for l in open(sys.argv[1])]
cpu = [json.loads(l)["loss"] for l in open(sys.argv[2])]
first, last = sum(gpu[:5]) / 5, sum(gpu[-5:]) / 5
rel = max(abs(a - b) / max(abs(b), 1e-12) for a, b in zip(gpu[:3], cpu[:3]))
ok = len(gpu) == 30 and last < first and rel <= 1e-3
print(("ok" if ok else "FAIL") + f" loss {first:.4g} -> {last:.4g} (mean of first/last 5), steps 0-2 vs CPU max rel diff {rel:.1e} (bound 1e-3)")
PY
)
    row "finetune 30 steps on $dev" "${verdict%% *}" "${verdict#* }; $(grep -o 'rasterizing on .*' "$logs/ft_cuda.log" | head -1 || echo 'rasterizer: see log'); peak GPU memory ${peak_mib} MiB"
  else
    row "finetune 30 steps on $dev" FAIL "see $logs/ft_cuda.log, $logs/ft_cpu.log"
  fi
  if "$bin" eval --model "$logs/ft_cuda/model" --data "$scene" --views 3 --targets 2 --res 112 --no-lpips \
      --device "$dev" -o "$logs/eval" > "$logs/eval.log" 2>&1; then
    row "eval on $dev" ok "$(grep -m1 -E 'PSNR|psnr' "$logs/eval.log" | tr -s ' ' | cut -c1-120)"
  else
    row "eval on $dev" FAIL "see $logs/eval.log"
  fi
  if (( gpus >= 2 )); then
    rm -rf "$logs/nccl" "$logs/acc2" "$logs/rendezvous"
    for r in 0 1; do
      "$bin" "${ft[@]}" --steps 6 --world-size 2 --rank $r --rendezvous "$logs/rendezvous" --device cuda:$r \
        -o "$logs/nccl" > "$logs/nccl_$r.log" 2>&1 &
    done
    nccl_ok=1; wait %1 || nccl_ok=0; wait %2 || nccl_ok=0
    if (( nccl_ok )) && "$bin" "${ft[@]}" --steps 6 --accumulate 2 --device "$dev" -o "$logs/acc2" > "$logs/acc2.log" 2>&1; then
      verdict=$(python3 - "$logs/nccl/log.jsonl" "$logs/acc2/log.jsonl" <<'PY'
import json, sys
a = [json.loads(l)["loss"] for l in open(sys.argv[1])]
b = [json.loads(l)["loss"] for l in open(sys.argv[2])]
rel = max(abs(x - y) / max(abs(y), 1e-12) for x, y in zip(a, b))
print(("ok" if len(a) == len(b) == 6 and rel <= 1e-4 else "FAIL") + f" max rel loss diff {rel:.1e} over 6 steps (bound 1e-4)")
PY
)
      row "2-rank NCCL vs --accumulate 2" "${verdict%% *}" "${verdict#* }"
    else
      row "2-rank NCCL vs --accumulate 2" FAIL "see $logs/nccl_*.log, $logs/acc2.log"
    fi
  else
    row "2-rank NCCL vs --accumulate 2" skipped "one GPU"
  fi
fi

if [[ -z "${SKIP_BENCH:-}" ]]; then
  sides=("$res")
  [[ -n "${FULL_RES:-}" ]] && sides+=(504)
  for side in "${sides[@]}"; do
    for mode in f32 tf32; do
      flag=
      [[ $mode == tf32 ]] && flag=--tf32
      for v in ${views//,/ }; do
        if with_peak_memory "$logs/bench" "$bin" bench --device "$dev" $flag --preset da3-large --views "$v" --res "$side" \
            --repeats "$repeats" > "$logs/bench_${mode}_${side}_$v.log" 2> "$logs/bench_${mode}_${side}_$v.err"; then
          row "bench $mode, ${v} views of ${side}²" ok "$(sed -nE 's/.*: (total [0-9.]+s \([^)]*\)).*/\1/p' "$logs/bench_${mode}_${side}_$v.log"); peak GPU memory ${peak_mib} MiB"
        else
          row "bench $mode, ${v} views of ${side}²" FAIL "$(tail -1 "$logs/bench_${mode}_${side}_$v.err")"
        fi
      done
      for v in ${train_views//,/ }; do
        if with_peak_memory "$logs/train" "$bin" bench --train --gpu --device "$dev" $flag --preset da3-large --views "$v" \
            --res "$side" > "$logs/train_${mode}_${side}_$v.log" 2> "$logs/train_${mode}_${side}_$v.err"; then
          row "bench --train $mode, ${v} views of ${side}²" ok "$(sed -nE 's/.*: (total [0-9.]+s \(.*backward [0-9.]+s\)).*/\1/p' "$logs/train_${mode}_${side}_$v.log"); peak GPU memory ${peak_mib} MiB"
        else
          row "bench --train $mode, ${v} views of ${side}²" FAIL "$(tail -1 "$logs/train_${mode}_${side}_$v.err")"
        fi
      done
    done
  done
fi

{
  echo "gpu_check on $gpu ($gpus GPU(s)), $(date -u +%Y-%m-%dT%H:%MZ), commit $(git rev-parse --short HEAD 2>/dev/null || echo '?')"
  echo
  echo "| check | result | detail |"
  echo "|---|---|---|"
  printf '%s\n' "${rows[@]}"
} | tee "$logs/table.md"
exit $status
