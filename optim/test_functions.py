"""Standard black-box test functions for the optimisers (used by the tests and the benchmark)."""

from __future__ import annotations

import numpy as np

# Hartmann-6 constants (Dixon & Szego 1978; as tabulated in Surjanovic & Bingham's library)
_A = np.array([
    [10.0, 3.0, 17.0, 3.5, 1.7, 8.0],
    [0.05, 10.0, 17.0, 0.1, 8.0, 14.0],
    [3.0, 3.5, 1.7, 10.0, 17.0, 8.0],
    [17.0, 8.0, 0.05, 10.0, 0.1, 14.0],
])
_P = 1e-4 * np.array([
    [1312, 1696, 5569, 124, 8283, 5886],
    [2329, 4135, 8307, 3736, 1004, 9991],
    [2348, 1451, 3522, 2883, 3047, 6650],
    [4047, 8828, 8732, 5743, 1091, 381],
])
_ALPHA = np.array([1.0, 1.2, 3.0, 3.2])

#: Global minimum of Hartmann-6 on [0, 1]^6 and where it is.
HARTMANN6_MIN = -3.32237
HARTMANN6_ARGMIN = np.array([0.20169, 0.150011, 0.476874, 0.275332, 0.311652, 0.6573])


def hartmann6(x) -> np.ndarray | float:
    """Hartmann-6 on [0, 1]^6: a float for one point (6,), an array for rows (n, 6)."""
    x = np.asarray(x, dtype=float)
    rows = np.atleast_2d(x)
    inner = np.einsum("kj,ikj->ik", _A, (rows[:, None, :] - _P) ** 2)
    values = -(np.exp(-inner) @ _ALPHA)
    return float(values[0]) if x.ndim == 1 else values


# A constrained benchmark: Hartmann-6 on the curved band |h(x)| <= 0.05 around the 5-D manifold
# h(x) = x6 - 0.25 - 0.5 ||x[:5] - 0.5||^2 = 0 (the unconstrained minimum lies off it, h = +0.26).
# The band's minimum was found by scipy SLSQP (ftol 1e-14) from the 300 best of 20000 band samples
# (optim.constraints.band_sampler, seed 12345); tests/test_optim_constraints.py repeats the search.
HARTMANN6_BAND_TOL = 0.05
HARTMANN6_BAND_MIN = -2.728641525056738
HARTMANN6_BAND_ARGMIN = np.array(
    [0.10973887, 0.0244389, 0.48271345, 0.24589162, 0.30213928, 0.54124044]
)


def hartmann6_band_h(X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """h(x) = x6 - 0.25 - 0.5 ||x[:5] - 0.5||^2 and its gradient at the rows of X (m, 6)."""
    X = np.asarray(X, dtype=float)
    r = X[:, :5] - 0.5
    v = X[:, 5] - 0.25 - 0.5 * (r**2).sum(axis=1)
    J = np.empty_like(X)
    J[:, :5] = -r
    J[:, 5] = 1.0
    return v, J
