#!/usr/bin/env bash
# Install the reference implementation (the DA3 PyTorch package) that scripts/ drive for fixtures and timings, in a
# venv outside the repo:
#
#   scripts/setup_reference_venv.sh VENV
#
# torch is pinned to 2.15.0: `pip install depth-anything-3` alone now resolves torch 2.16, which has no
# `torch.jit.script`, and `depth_anything_3.utils.geometry` fails at import. The PyPI wheel is the CUDA build
# (CPU-only wheels are not on PyPI): about 7.4 GB installed with its CUDA libraries, which it needs to import even on
# a CPU. Does nothing when VENV already imports the package on torch 2.15.0 (FORCE=1 reinstalls). PYTHON picks the
# interpreter (3.11 is what the fixtures were made with).
set -euo pipefail

[[ $# -eq 1 ]] || { echo "usage: $0 VENV (a folder outside the repo)" >&2; exit 2; }
venv=$1
repo=$(cd "$(dirname "$0")/.." && pwd)
case "$(cd "$(dirname "$venv")" 2>/dev/null && pwd)/" in
  "$repo"/*) echo "$venv is inside the repo; put the reference venv outside it" >&2; exit 2 ;;
esac

check='import torch, depth_anything_3.utils.geometry; assert torch.__version__.startswith("2.15.0"), torch.__version__'
if [[ -x "$venv/bin/python" && -z "${FORCE:-}" ]] && "$venv/bin/python" -c "$check" >/dev/null 2>&1; then
  echo "reference already in $venv"
  exit 0
fi

"${PYTHON:-python3}" -m venv "$venv"
"$venv/bin/python" -m pip install -q --disable-pip-version-check \
  torch==2.15.0 depth-anything-3==0.1.1 addict opencv-python-headless safetensors numpy scikit-image==0.26.0
"$venv/bin/python" -c "$check; print('torch', torch.__version__, '- reference installed in $venv')"
