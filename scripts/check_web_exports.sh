#!/usr/bin/env bash
# Reads the web exports (scene.glb, gaussians.spz, gaussians.splat) back with third-party tools: Khronos'
# gltf-validator (no error allowed) and PlayCanvas splat-transform (spz and .splat converted back to PLY and
# compared with gaussians.ply within each format's quantisation; see scripts/check_web_exports.mjs).
#
#   scripts/check_web_exports.sh [OUT_DIR]
#
# Without OUT_DIR it first reconstructs two bundled example views with the bundled tiny model (cargo run) into a
# temporary folder. Needs node >= 18 and npm; the pinned npm tools are installed once into
# $NODRIFT3R_NPM_TOOLS (default ${XDG_CACHE_HOME:-~/.cache}/nodrift3r/npm-tools), never into the repository.
set -euo pipefail
cd "$(dirname "$0")/.."

if ! command -v node >/dev/null || ! command -v npm >/dev/null; then
  echo "check_web_exports.sh: node and npm are needed" >&2
  exit 2
fi
# splat-transform 2.7.1 is the newest that runs on node 18-21 (3.x needs node 22).
packages=(gltf-validator@2.0.0-dev.3.10 @playcanvas/splat-transform@2.7.1)
tools=${NODRIFT3R_NPM_TOOLS:-${XDG_CACHE_HOME:-$HOME/.cache}/nodrift3r/npm-tools}
stamp="$tools/.installed-$(echo "${packages[*]}" | tr ' /@' '+__')"
if [ ! -f "$stamp" ]; then
  mkdir -p "$tools"
  [ -f "$tools/package.json" ] || echo '{"private": true}' >"$tools/package.json"
  npm install --prefix "$tools" --no-audit --no-fund --loglevel=error "${packages[@]}"
  touch "$stamp"
fi

out=${1:-}
if [ -z "$out" ]; then
  out=$(mktemp -d)
  trap 'rm -rf "$out"' EXIT
  cargo run --quiet -- reconstruct fixtures/examples/view_0.jpg fixtures/examples/view_1.jpg \
    --model fixtures/da3/anyview -o "$out" --process-res 98 --export points,gs_ply,glb,spz,splat >/dev/null
fi
for f in scene.glb gaussians.ply gaussians.spz gaussians.splat; do
  [ -f "$out/$f" ] || { echo "check_web_exports.sh: $out/$f is missing (reconstruct --export gs_ply,glb,spz,splat)" >&2; exit 1; }
done
node scripts/check_web_exports.mjs "$out" "$tools"
