#!/usr/bin/env python3
"""Fits the polynomial of src/model/gelu.rs: (1 + 2a) e^(a^2) erfc(a) - 1 as a polynomial in q = (a - 2) / (a + 2),
for a in [0, 10] (q in [-1, 2/3]), against 40-digit mpmath values; weighted least squares with Lawson's iteration
towards the minimax fit of the relative error of (1 + p). Prints the coefficients (lowest degree first) and the
fit's largest relative error. Needs numpy and mpmath (a venv outside the repo)."""
import sys

import mpmath as mp
import numpy as np

mp.mp.dps = 40
A_MAX = 10.0
DEGREE = int(sys.argv[1]) if len(sys.argv) > 1 else 10


def target(q):
    a = 2 * (1 + q) / (1 - q)
    return (1 + 2 * a) * mp.exp(a * a) * mp.erfc(a) - 1


q_max = (A_MAX - 2) / (A_MAX + 2)
n = 4000
nodes = np.cos(np.pi * (np.arange(n) + 0.5) / n)  # Chebyshev nodes, mapped onto [-1, q_max]
qs = (nodes + 1) / 2 * (q_max + 1) - 1
ys = np.array([float(target(mp.mpf(q))) for q in qs])
basis = np.vander(qs, DEGREE + 1, increasing=True)
relative = 1 / (1 + ys)


def fit(fixed):
    """Minimax-ish fit of the coefficients after the `fixed` (already f32) ones."""
    k = len(fixed)
    rest = ys - (basis[:, :k] @ np.array(fixed) if k else 0)
    lawson = np.ones(n)
    for _ in range(30):
        w = relative * np.sqrt(lawson)
        coef, *_ = np.linalg.lstsq(basis[:, k:] * w[:, None], rest * w, rcond=None)
        err = np.abs((basis[:, k:] @ coef - rest) * relative)
        lawson = lawson * err
        lawson /= lawson.sum()
    return list(coef), err.max()


# round one coefficient at a time to f32 and refit the others around it, so that rounding them adds no bias
fixed = []
while len(fixed) <= DEGREE:
    coef, err = fit(fixed)
    fixed.append(float(np.float32(coef[0])))
exact = basis @ np.array(fixed)
print("largest relative error of 1 + p (f32 coefficients):", np.abs((exact - ys) * relative).max())
print("mean relative error:", ((exact - ys) * relative).mean())
print(", ".join(repr(np.float32(c)) for c in fixed))
