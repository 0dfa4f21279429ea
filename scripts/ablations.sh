#!/usr/bin/env bash
# The paper's ablations at toy scale, reproducibly (README "Drift benchmark at toy scale").
#
#   scripts/ablations.sh [OUT]        (default OUT=out/ablations; about 20-40 min on 2 cores)
#
# 1. Synthetic data with exact cameras and depth (`nodrift3r synthesize`): 6 training walks/orbits/drifts of 96
#    frames and 3 long evaluation trajectories of 160 frames, 112x84, textured with the bundled photos.
# 2. The bundled tiny any-view model (random weights) fine-tuned with the same steps and seed in variants: the
#    full objective, without the ray loss, without the RGB loss and without replay (NO_CURRICULUM=1 adds a run
#    without the curriculum).
#    LPIPS is off at this scale (its VGG costs more than the tiny model's whole step on a CPU); the overlap scores
#    are computed once and copied into every run's cache.
# 3. `nodrift3r eval` of the base model and the variants at 6, 12, 24 and 48 views: OUT/eval/{table.md,
#    metrics.json, drift.png}.
set -euo pipefail
cd "$(dirname "$0")/.."
out=${1:-out/ablations}
steps=${STEPS:-150}
bin=target/release/nodrift3r
cargo build --release --quiet
mkdir -p "$out"

i=0
for path in forward orbit drift; do
  for seed in 1 2; do
    tex=fixtures/examples/view_$(( i % 3 )).jpg
    [[ -f "$out/train/$path-$seed/cameras.json" ]] ||
      $bin synthesize -o "$out/train/$path-$seed" --frames 96 --size 112x84 --path "$path" --seed "$seed" --texture "$tex" --density 120 >/dev/null
    i=$(( i + 1 ))
  done
done
for path in forward orbit drift; do
  [[ -f "$out/test/$path/cameras.json" ]] ||
    $bin synthesize -o "$out/test/$path" --frames 160 --size 112x84 --path "$path" --seed 11 --texture fixtures/examples/view_1.jpg --density 120 >/dev/null
done

base=fixtures/da3/swiglu
common=(--model "$base" --data "$out/train" --steps "$steps" --views 2-6 --targets 2 --res 112 --renderer cpu
        --lpips-weight 0 --lr 1e-3 --backbone-lr-scale 0.5 --warmup 10 --save-every "$steps" --val-every 50 --seed 7)
run() {  # name, extra options...
  local name=$1; shift
  if [[ -d "$out/runs/full/overlap" && ! -d "$out/runs/$name/overlap" ]]; then
    mkdir -p "$out/runs/$name" && cp -r "$out/runs/full/overlap" "$out/runs/$name/overlap"
  fi
  [[ -f "$out/runs/$name/model/config.json" ]] && return 0
  grep -q "^$name:" "$out/failed.txt" 2>/dev/null && return 0
  # a variant that diverges is reported (OUT/failed.txt) and left out of the evaluation, not retried
  if ! $bin finetune "${common[@]}" -o "$out/runs/$name" "$@" >/dev/null 2>"$out/runs/$name.log"; then
    echo "$name: $(tail -n 1 "$out/runs/$name.log")" >> "$out/failed.txt"
  fi
}
run full
run no-ray --ray-weight 0
run no-rgb --mse-weight 0
run no-replay --no-replay
variants=(full no-ray no-rgb no-replay)
if [[ -n "${NO_CURRICULUM:-}" ]]; then
  run no-curriculum --no-curriculum
  variants+=(no-curriculum)
fi
models=(--model "$out/runs/base-rgc")
for v in "${variants[@]}"; do
  [[ -f "$out/runs/$v/model/config.json" ]] && models+=(--model "$out/runs/$v/model")
done

$bin rgc-init --model "$base" -o "$out/runs/base-rgc" --seed 7 >/dev/null
$bin eval "${models[@]}" --data "$out/test" --views 6,12,24,48 --targets 4 --res 112 --renderer cpu -o "$out/eval"
echo "wrote $out/eval/table.md and $out/eval/drift.png"
[[ -f "$out/failed.txt" ]] && { echo "variants that did not finish:"; cat "$out/failed.txt"; }
exit 0
