"""The scripts that drive the reference package check its venv first: torch must be 2.15.0.

`pip install depth-anything-3` alone now resolves torch 2.16, which has no `torch.jit.script`, so the package fails
at import (in `depth_anything_3.utils.geometry`) with an error that does not say why. scripts/setup_reference_venv.sh
installs the pinned versions.
"""

import sys

PINNED_TORCH = "2.15.0"
SETUP = "scripts/setup_reference_venv.sh VENV (a venv outside the repo)"


def require_pinned_torch():
    try:
        import torch
    except ImportError:
        sys.exit(f"{sys.executable} has no torch: install the reference with {SETUP}")
    if torch.__version__.split("+")[0] != PINNED_TORCH:
        sys.exit(
            f"{sys.executable} has torch {torch.__version__}; the reference package needs torch=={PINNED_TORCH} "
            f"(2.16 lacks torch.jit.script): install it with {SETUP}"
        )
