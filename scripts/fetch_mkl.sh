#!/usr/bin/env bash
# Fetch Intel MKL (static libraries, from the PyPI wheels) and lay it out for `cargo build --features mkl`.
#
#   scripts/fetch_mkl.sh [OUTDIR]
#   export MKLROOT=$(scripts/fetch_mkl.sh --print-root)   # what the build needs
#   cargo build --release --features mkl
#
# OUTDIR defaults to $XDG_CACHE_HOME/nodrift3r/mkl, else ~/.cache/nodrift3r/mkl. Does nothing when it is
# already there (FORCE=1 redoes it). Needs python3 with venv; downloads about 0.5 GB (mkl-static, mkl-include,
# intel-openmp 2026.2.0) once.
#
# Why a layout of our own: candle's `mkl` feature links through the intel-mkl-src crate, which looks under
# $MKLROOT for mkl.h and the static lp64 + Intel-OpenMP libraries, but would take OpenMP's shared library when
# both are present (leaving a binary that needs LD_LIBRARY_PATH). OUTDIR/mklroot/ holds links to exactly the four
# static archives and the header, so the binary has no runtime dependency on the wheels.
set -euo pipefail

print_root=
if [[ "${1:-}" == "--print-root" ]]; then
  print_root=1
  shift
fi
if [[ $# -ge 1 ]]; then
  out=$1
elif [[ "${XDG_CACHE_HOME:-}" == /* ]]; then
  out=$XDG_CACHE_HOME/nodrift3r/mkl
else
  out=$HOME/.cache/nodrift3r/mkl
fi
version=2026.2.0
libs="libmkl_intel_lp64.a libmkl_intel_thread.a libmkl_core.a libiomp5.a"

have() {
  [[ -e "$out/mklroot/include/mkl.h" ]] || return 1
  for l in $libs; do [[ -e "$out/mklroot/lib/$l" ]] || return 1; done
}

if ! have || [[ -n "${FORCE:-}" ]]; then
  rm -rf "$out"
  mkdir -p "$out/mklroot/include" "$out/mklroot/lib"
  python3 -m venv "$out/wheels" >&2
  "$out/wheels/bin/python" -m pip install -q --disable-pip-version-check \
    "mkl-static==$version" "mkl-include==$version" "intel-openmp==$version" >&2
  # the wheels put their files under the venv's include/ and lib/
  ln -s "$out/wheels/include/mkl.h" "$out/mklroot/include/mkl.h"
  for l in $libs; do
    [[ -e "$out/wheels/lib/$l" ]] || { echo "fetch_mkl.sh: $l missing from the MKL wheels" >&2; exit 1; }
    ln -s "$out/wheels/lib/$l" "$out/mklroot/lib/$l"
  done
  echo "MKL $version in $out/mklroot" >&2
else
  [[ -n "$print_root" ]] || echo "MKL already in $out/mklroot" >&2
fi

if [[ -n "$print_root" ]]; then
  echo "$out/mklroot"
else
  echo "build with: MKLROOT=$out/mklroot cargo build --release --features mkl" >&2
fi
