#!/usr/bin/env bash
# Install the third-party readers the export tests read our files back with (pycolmap, plyfile, numpy) into a venv:
#
#   scripts/fetch_readback_tools.sh [VENV]
#
# VENV defaults to where the tests look: $NODRIFT3R_TOOLS_VENV, else $XDG_CACHE_HOME/nodrift3r/venv-tools
# (an absolute XDG_CACHE_HOME only), else ~/.cache/nodrift3r/venv-tools. Does nothing when the venv already
# imports all three (FORCE=1 reinstalls). Needs python3 with venv and pip (PYTHON picks another interpreter).
set -euo pipefail

if [[ $# -ge 1 ]]; then
  venv=$1
elif [[ -n "${NODRIFT3R_TOOLS_VENV:-}" ]]; then
  venv=$NODRIFT3R_TOOLS_VENV
elif [[ "${XDG_CACHE_HOME:-}" == /* ]]; then
  venv=$XDG_CACHE_HOME/nodrift3r/venv-tools
else
  venv=$HOME/.cache/nodrift3r/venv-tools
fi

check='import pycolmap, plyfile, numpy'
if [[ -x "$venv/bin/python" && -z "${FORCE:-}" ]] && "$venv/bin/python" -c "$check" >/dev/null 2>&1; then
  echo "read-back tools already in $venv"
  exit 0
fi

"${PYTHON:-python3}" -m venv "$venv"
"$venv/bin/python" -m pip install -q --disable-pip-version-check "pycolmap>=3.12" "plyfile>=1.0" numpy
"$venv/bin/python" -c "$check; print('pycolmap', pycolmap.__version__, '- read-back tools installed in $venv')"
