"""Haeufle et al. (2014) muscle-tendon unit and Hatze (1977) activation, as pure functions.

Every equation is written once, as a scalar function compiled with numba (the ``_``-prefixed
functions below). The simulator's step kernel calls those scalar functions directly; the public
functions wrap them as numpy-style array functions over arrays of shape ``(..., n_muscles)``
(inputs broadcast against each other, the last axis is the muscle axis, parameters are per
muscle). So the tested array functions and the simulated physics are the same code.

Sections cited as "spec x.y" refer to ``../shared/model_spec.md``.

Units are SI; lengthening velocities are positive; forces are positive in tension.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numba
import numpy as np

# ---------------------------------------------------------------------------------------------
# Parameters
# ---------------------------------------------------------------------------------------------

#: Per-muscle inputs (spec 1.6): maximum isometric force, optimal CE length, SEE slack length.
MUSCLE_INPUTS = ("F_max", "l_CEopt", "l_SEE0")

#: Standard-set parameters of the MTU (spec 1.6). ``dF_SEE0_rel`` is Delta F_SEE0 / F_max: 0.4 in
#: both sets (Set P quotes 568 N = 0.4 * 1420 N for its 1420 N example muscle).
MTU_PARAMS = (
    "dW_des", "dW_asc", "nu_des", "nu_asc", "A_rel0", "B_rel0", "S_e", "F_e", "L_PEE0", "nu_PEE",
    "F_PEE_rel", "dU_SEEnll", "dU_SEEl", "dF_SEE0_rel", "D_SE", "R_SE",
)

#: Hatze activation parameters (spec 2.2): Ca rate m [1/s], c*eta, k, nu, q0.
ACTIVATION_PARAMS = ("m_act", "c_eta", "k_act", "nu_act", "q0")

STANDARD_SETS: dict[str, dict[str, float]] = {
    # Set L: HMM-lib "standard parameters" (current library), the default (spec 1.6 recommendation)
    "L": dict(dW_des=0.45, dW_asc=0.45, nu_des=1.5, nu_asc=3.0, A_rel0=0.2, B_rel0=2.0, S_e=2.0,
              F_e=1.5, L_PEE0=0.95, nu_PEE=2.5, F_PEE_rel=2.0, dU_SEEnll=0.0425, dU_SEEl=0.017,
              dF_SEE0_rel=0.4, D_SE=0.3, R_SE=0.01),
    # Set P: electronic supplementary material of Haeufle et al. 2014 (paper values)
    "P": dict(dW_des=0.35, dW_asc=0.35, nu_des=1.5, nu_asc=3.0, A_rel0=0.25, B_rel0=2.25, S_e=2.0,
              F_e=1.5, L_PEE0=0.9, nu_PEE=2.5, F_PEE_rel=2.0, dU_SEEnll=0.0425, dU_SEEl=0.017,
              dF_SEE0_rel=0.4, D_SE=0.3, R_SE=0.01),
}

#: Hatze parameters of HMM-lib (spec 2.2 recommendation): c*eta = 1.37e-4 * 5.27e4 = 7.2199.
ACTIVATION_DEFAULTS: dict[str, float] = dict(m_act=11.3, c_eta=1.37e-4 * 5.27e4, k_act=2.9,
                                             nu_act=3.0, q0=0.005)

#: Upper clamp of the relative CE length inside the Hatze map (spec 2.1 [P]): rho is singular at
#: lambda = k = 2.9.
HATZE_LAMBDA_MAX = 2.5

#: Physical range of every parameter, (low, high, low_inclusive, high_inclusive). Loading a model
#: with a value outside its range fails with a ValueError that names the muscle and the range.
#: Each range keeps the equations finite over all of it (tests/test_params.py checks both ends);
#: :data:`RANGE_REASONS` says why the ends that the physics needs are excluded, and
#: :func:`_check_combinations` refuses the few combinations of in-range values that break it.
PARAM_RANGES: dict[str, tuple[float, float, bool, bool]] = {
    "F_max": (0.0, 1e5, False, True), "l_CEopt": (0.0, 1.0, False, True),
    "l_SEE0": (0.0, 1.0, False, True),
    "dW_des": (0.0, 2.0, False, True), "dW_asc": (0.0, 2.0, False, True),
    "nu_des": (0.0, 10.0, False, True), "nu_asc": (0.0, 10.0, False, True),
    "A_rel0": (0.0, 2.0, False, True), "B_rel0": (0.0, 50.0, False, True),
    "S_e": (1.0, 10.0, True, True), "F_e": (1.0, 3.0, False, True),
    "L_PEE0": (0.0, 2.0, False, False), "nu_PEE": (1.0, 5.0, True, True),
    "F_PEE_rel": (0.0, 10.0, False, True), "dU_SEEnll": (0.0, 0.5, False, True),
    "dU_SEEl": (0.0, 0.5, False, True), "dF_SEE0_rel": (0.0, 2.0, False, True),
    "D_SE": (0.0, 5.0, False, True), "R_SE": (0.0, 1.0, False, False),
    "m_act": (0.0, 100.0, False, True), "c_eta": (0.0, 100.0, False, True),
    "k_act": (HATZE_LAMBDA_MAX, 10.0, False, True), "nu_act": (0.0, 10.0, False, True),
    "q0": (0.0, 0.5, False, False),
}

#: Derived constants (spec 1.2), precomputed per muscle so the step kernel does no pow() for them.
DERIVED = ("l_PEE0", "K_PEE", "d_SEmax", "l_SEEnll", "nu_SEE", "K_SEEnl", "K_SEEl", "dF_SEE0")

COLUMNS = MUSCLE_INPUTS + MTU_PARAMS + ACTIVATION_PARAMS + DERIVED
_I = {name: i for i, name in enumerate(COLUMNS)}
NCOL = len(COLUMNS)

# Column indices as module constants: numba treats them as compile-time constants.
F_MAX, L_CEOPT, L_SEE0 = _I["F_max"], _I["l_CEopt"], _I["l_SEE0"]
DW_DES, DW_ASC, NU_DES, NU_ASC = _I["dW_des"], _I["dW_asc"], _I["nu_des"], _I["nu_asc"]
A_REL0, B_REL0, S_E, F_E = _I["A_rel0"], _I["B_rel0"], _I["S_e"], _I["F_e"]
NU_PEE, R_SE = _I["nu_PEE"], _I["R_SE"]
M_ACT, C_ETA, K_ACT, NU_ACT, Q0 = (_I[k] for k in ACTIVATION_PARAMS)
L_PEE0_ABS, K_PEE, D_SEMAX, L_SEENLL, NU_SEE, K_SEENL, K_SEEL, DF_SEE0 = (_I[k] for k in DERIVED)

#: Why an end of a range is where it is (where the physics, not plausibility, sets it); quoted by
#: the error message.
RANGE_REASONS: dict[str, str] = {
    "D_SE": "D_SE = 0 removes the serial damper: the eccentric root of the v_CE quadratic "
            "divides by C2 = 0 (spec 1.4)",
    "k_act": f"Hatze's rho = c*eta*(k - 1)*lambda/(k - lambda) is singular at lambda = k; "
             f"lambda reaches HATZE_LAMBDA_MAX = {HATZE_LAMBDA_MAX:g}, so k must exceed it",
}


def _derived(row: np.ndarray) -> None:
    """Fill the derived constants of one parameter row in place (spec 1.2, E2, E3, E5)."""
    g = {name: row[i] for i, name in enumerate(COLUMNS)}
    f_max, l_ceopt, l_see0 = g["F_max"], g["l_CEopt"], g["l_SEE0"]
    df0 = g["dF_SEE0_rel"] * f_max
    nu_see = g["dU_SEEnll"] / g["dU_SEEl"]
    row[_I["l_PEE0"]] = g["L_PEE0"] * l_ceopt
    row[_I["K_PEE"]] = g["F_PEE_rel"] * f_max / (
        l_ceopt * (g["dW_des"] + 1.0 - g["L_PEE0"])) ** g["nu_PEE"]
    row[_I["d_SEmax"]] = g["D_SE"] * f_max * g["A_rel0"] / (l_ceopt * g["B_rel0"])
    row[_I["l_SEEnll"]] = (1.0 + g["dU_SEEnll"]) * l_see0
    row[_I["nu_SEE"]] = nu_see
    row[_I["K_SEEnl"]] = df0 / (g["dU_SEEnll"] * l_see0) ** nu_see
    row[_I["K_SEEl"]] = df0 / (g["dU_SEEl"] * l_see0)
    row[_I["dF_SEE0"]] = df0


def _check_range(muscle: str, name: str, value: float) -> None:
    lo, hi, lo_in, hi_in = PARAM_RANGES[name]
    ok = (value >= lo if lo_in else value > lo) and (value <= hi if hi_in else value < hi)
    if not (math.isfinite(value) and ok):
        interval = f"{'[' if lo_in else '('}{lo:g}, {hi:g}{']' if hi_in else ')'}"
        why = f" ({RANGE_REASONS[name]})" if name in RANGE_REASONS else ""
        raise ValueError(f"muscle {muscle!r}: parameter {name} = {value!r} is outside its "
                         f"physical range {interval}{why}")


def _check_combinations(muscle: str, g: Mapping[str, float]) -> None:
    """Refuse in-range values whose combination breaks the equations (message: muscle, the
    parameters, why)."""
    if not g["L_PEE0"] < 1.0 + g["dW_des"]:
        raise ValueError(
            f"muscle {muscle!r}: parameters L_PEE0 = {g['L_PEE0']!r} and dW_des = "
            f"{g['dW_des']!r} need L_PEE0 < 1 + dW_des (K_PEE divides by "
            "(l_CEopt*(dW_des + 1 - L_PEE0))**nu_PEE, spec 1.2 E2)")
    nu_see = g["dU_SEEnll"] / g["dU_SEEl"]
    base = (g["dU_SEEnll"] * g["l_SEE0"]) ** nu_see
    k_seenl = g["dF_SEE0_rel"] * g["F_max"] / base if base > 0 else math.inf
    if not (math.isfinite(k_seenl) and k_seenl > 0):
        raise ValueError(
            f"muscle {muscle!r}: parameters dU_SEEnll = {g['dU_SEEnll']!r} and dU_SEEl = "
            f"{g['dU_SEEl']!r} give the SEE exponent nu_SEE = dU_SEEnll/dU_SEEl = "
            f"{nu_see:.4g}, and K_SEEnl = dF_SEE0/(dU_SEEnll*l_SEE0)**nu_SEE = {k_seenl!r} is "
            "not a finite positive number (spec 1.2 E3)")


@dataclass(frozen=True)
class MuscleParams:
    """Parameters of n muscles: one row per muscle, one column per name in ``COLUMNS``.

    Build with :meth:`from_values`; read a parameter as ``params["F_max"]`` -> ``(n,)`` array.
    The table is read-only, so a ``MuscleParams`` can be shared and cached safely.
    """

    names: tuple[str, ...]
    table: np.ndarray
    standard_set: str = "L"
    overrides: Mapping[str, Mapping[str, float]] = field(default_factory=dict)

    @classmethod
    def from_values(
        cls,
        names: Sequence[str],
        F_max: Sequence[float],
        l_CEopt: Sequence[float],
        l_SEE0: Sequence[float],
        standard_set: str = "L",
        overrides: Mapping[str, Mapping[str, float]] | None = None,
    ) -> MuscleParams:
        """Parameters from the per-muscle inputs, a standard set ("L" or "P") and overrides.

        ``overrides`` maps a muscle name to ``{parameter: value}`` for any name of the standard
        set or of the activation parameters. Every value is checked against ``PARAM_RANGES``.
        """
        if standard_set not in STANDARD_SETS:
            raise ValueError(f"standard_set must be one of {sorted(STANDARD_SETS)}, "
                             f"got {standard_set!r}")
        names = tuple(names)
        n = len(names)
        inputs = {k: np.asarray(v, dtype=float) for k, v in
                  zip(MUSCLE_INPUTS, (F_max, l_CEopt, l_SEE0), strict=True)}
        for k, v in inputs.items():
            if v.shape != (n,):
                raise ValueError(f"{k} must have one value per muscle, shape ({n},), "
                                 f"got {v.shape}")
        overrides = {m: dict(o) for m, o in (overrides or {}).items()}
        for m, o in overrides.items():
            if m not in names:
                raise ValueError(f"override for unknown muscle {m!r}; muscles are {names}")
            for k in o:
                if k not in MTU_PARAMS + ACTIVATION_PARAMS:
                    raise ValueError(f"muscle {m!r}: unknown parameter {k!r}; allowed: "
                                     f"{', '.join(MTU_PARAMS + ACTIVATION_PARAMS)}")
        table = np.zeros((n, NCOL))
        base = {**STANDARD_SETS[standard_set], **ACTIVATION_DEFAULTS}
        for j, m in enumerate(names):
            values = {**{k: inputs[k][j] for k in MUSCLE_INPUTS}, **base, **overrides.get(m, {})}
            for k, v in values.items():
                _check_range(m, k, float(v))
                table[j, _I[k]] = v
            _check_combinations(m, {k: float(v) for k, v in values.items()})
            _derived(table[j])
            bad = [k for k in DERIVED if not (math.isfinite(table[j, _I[k]])
                                              and table[j, _I[k]] > 0)]
            if bad:  # cannot happen after the checks above; a guard for future parameters
                raise ValueError(f"muscle {m!r}: derived constant(s) {', '.join(bad)} are not "
                                 "finite positive numbers")
        table.flags.writeable = False
        return cls(names, table, standard_set, overrides)

    @property
    def n(self) -> int:
        """Number of muscles."""
        return len(self.names)

    def __getitem__(self, name: str) -> np.ndarray:
        if name not in _I:
            raise KeyError(f"unknown parameter {name!r}; known: {', '.join(COLUMNS)}")
        return self.table[:, _I[name]]

    def as_dict(self) -> dict[str, dict[str, float]]:
        """``{muscle: {parameter: value}}`` for every column, e.g. for reports and recordings."""
        return {m: {k: float(self.table[j, i]) for i, k in enumerate(COLUMNS)}
                for j, m in enumerate(self.names)}


# ---------------------------------------------------------------------------------------------
# Scalar physics (numba). p is one row of MuscleParams.table.
# ---------------------------------------------------------------------------------------------

_jit = numba.njit(cache=True, fastmath=False, error_model="numpy")


@_jit
def _pow(x, e):
    """x ** e for x >= 0, with exact-algebra shortcuts for the exponents of the standard sets
    (1.5, 2.5, 3; about 4x faster than pow(), equal to it within an ulp or two)."""
    if e == 2.5:
        return x * x * math.sqrt(x)
    if e == 1.5:
        return x * math.sqrt(x)
    if e == 3.0:
        return x * x * x
    return x ** e


@_jit
def _f_isom(lam, p):
    """(E1) isometric force-length relation of the CE."""
    if lam >= 1.0:
        return math.exp(-_pow(abs((lam - 1.0) / p[DW_DES]), p[NU_DES]))
    return math.exp(-_pow(abs((lam - 1.0) / p[DW_ASC]), p[NU_ASC]))


@_jit
def _f_pee(l_ce, p):
    """(E2) parallel elastic element force."""
    x = l_ce - p[L_PEE0_ABS]
    if x <= 0.0:
        return 0.0
    return p[K_PEE] * _pow(x, p[NU_PEE])


@_jit
def _f_see(l_see, p):
    """(E3) serial elastic element force: slack, nonlinear toe, then linear."""
    if l_see <= p[L_SEE0]:
        return 0.0
    if l_see < p[L_SEENLL]:
        return p[K_SEENL] * _pow(l_see - p[L_SEE0], p[NU_SEE])
    return p[DF_SEE0] + p[K_SEEL] * (l_see - p[L_SEENLL])


@_jit
def _hatze(gamma, lam, p):
    """(spec 2.1) Hatze activity a(gamma, lambda); lambda clamped to HATZE_LAMBDA_MAX."""
    lam = min(lam, HATZE_LAMBDA_MAX)
    k = p[K_ACT]
    rho = p[C_ETA] * (k - 1.0) * lam / (k - lam)
    x = _pow(rho * max(gamma, 0.0), p[NU_ACT])
    return (p[Q0] + x) / (1.0 + x)


@_jit
def _hill_concentric(a, lam, f_isom, p):
    """(E4) concentric Hill constants A_rel,c and B_rel,c [1/s]."""
    l_a = 1.0 if lam < 1.0 else f_isom
    return p[A_REL0] * l_a * (1.0 + 3.0 * a) / 4.0, p[B_REL0] * (3.0 + 4.0 * a) / 7.0


@_jit
def _f_ce(v_ce, a, f_isom, A, B, p):
    """(E4) CE force for the Hill constants (A, B) of the branch in use."""
    return p[F_MAX] * ((a * f_isom + A) / (1.0 - v_ce / (B * p[L_CEOPT])) - A)


@_jit
def _quadratic(a, f_isom, f_pee, f_see, v_mtu, A, B, p):
    """(spec 1.4) coefficients C2, C1, C0 of the v_CE quadratic for the branch (A, B)."""
    f_max, d, r = p[F_MAX], p[D_SEMAX], p[R_SE]
    lb = p[L_CEOPT] * B
    d0 = lb * d * (r + (1.0 - r) * (a * f_isom + f_pee / f_max))
    c2 = d * (r - (A - f_pee / f_max) * (1.0 - r))
    c1 = -(c2 * v_mtu + d0 + f_see - f_pee + f_max * A)
    c0 = d0 * v_mtu + lb * (f_see - f_pee - f_max * a * f_isom)
    return c2, c1, c0


@_jit
def _mtu(l_ce, l_mtu, v_mtu, a, p):
    """One MTU evaluation (spec 4, steps 2-4): v_CE from the force equilibrium, and the forces.

    Returns (v_ce, f_ce, f_pee, f_see, f_sde, branch), branch 0.0 = concentric, 1.0 = eccentric.
    Root rule of the reference (spec 1.4): concentric minus root, in the numerically safe form
    2 C0 / (-C1 + sqrt(D)) that stays finite as C2 -> 0; if it is positive, the eccentric
    constants and the plus root (kept even if it comes out negative, as the reference does).
    A negative discriminant gives v_CE = 0 (MATLAB reference).
    """
    lam = l_ce / p[L_CEOPT]
    f_isom = _f_isom(lam, p)
    f_pee = _f_pee(l_ce, p)
    f_see = _f_see(l_mtu - l_ce, p)
    A, B = _hill_concentric(a, lam, f_isom, p)
    c2, c1, c0 = _quadratic(a, f_isom, f_pee, f_see, v_mtu, A, B, p)
    disc = c1 * c1 - 4.0 * c2 * c0
    branch = 0.0
    if disc < 0.0:
        v = 0.0
    else:
        v = 2.0 * c0 / (-c1 + math.sqrt(disc))
    if v > 0.0:
        branch = 1.0
        a_fi = a * f_isom
        if a_fi + A > 0.0:
            B = B * (1.0 - p[F_E]) * a_fi / (p[S_E] * (a_fi + A))
        else:  # F_isom underflowed to 0 (lambda >= 1, far out on a steep descending branch):
            # a_fi and A_rel,c are both proportional to F_isom there; their ratio's limit
            B = B * (1.0 - p[F_E]) * a / (p[S_E] * (a + p[A_REL0] * (1.0 + 3.0 * a) / 4.0))
        A = -p[F_E] * a_fi
        c2, c1, c0 = _quadratic(a, f_isom, f_pee, f_see, v_mtu, A, B, p)
        disc = c1 * c1 - 4.0 * c2 * c0
        v = 0.0 if disc < 0.0 else (-c1 + math.sqrt(disc)) / (2.0 * c2)
    f_ce = _f_ce(v, a, f_isom, A, B, p)
    r = p[R_SE]
    f_sde = p[D_SEMAX] * ((1.0 - r) * (f_ce + f_pee) / p[F_MAX] + r) * (v_mtu - v)
    return v, f_ce, f_pee, f_see, f_sde, branch


@_jit
def _static_residual(l_ce, l_mtu, u, a_fixed, p):
    """(spec 1.5) F_SEE - F_CE - F_PEE at rest. a_fixed < 0: Hatze a(gamma = u, l_CE)."""
    lam = l_ce / p[L_CEOPT]
    a = _hatze(u, lam, p) if a_fixed < 0.0 else a_fixed
    return _f_see(l_mtu - l_ce, p) - p[F_MAX] * a * _f_isom(lam, p) - _f_pee(l_ce, p)


@_jit
def _static_l_ce(l_mtu, u, a_fixed, p):
    """Root of the static equilibrium on [0, l_MTU] (spec 1.5) by Brent's method to 1e-15 m.

    The residual is positive at l_CE -> 0 (stretched SEE) and negative at l_CE = l_MTU (slack
    SEE), so the bracket always holds. Own implementation so that it runs inside kernels.
    """
    a, b = 0.0, l_mtu
    fa = _static_residual(a, l_mtu, u, a_fixed, p)
    fb = _static_residual(b, l_mtu, u, a_fixed, p)
    if fa * fb > 0.0:
        return math.nan
    c, fc = a, fa
    d = e = b - a
    for _ in range(200):
        if fb * fc > 0.0:
            c, fc = a, fa
            d = e = b - a
        if abs(fc) < abs(fb):
            a, b, c = b, c, b
            fa, fb, fc = fb, fc, fb
        tol = 2.0 * 2.2e-16 * abs(b) + 0.5e-15
        m = 0.5 * (c - b)
        if abs(m) <= tol or fb == 0.0:
            return b
        if abs(e) >= tol and abs(fa) > abs(fb):
            s = fb / fa
            if a == c:
                pp, q = 2.0 * m * s, 1.0 - s
            else:
                q, r = fa / fc, fb / fc
                pp = s * (2.0 * m * q * (q - r) - (b - a) * (r - 1.0))
                q = (q - 1.0) * (r - 1.0) * (s - 1.0)
            if pp > 0.0:
                q = -q
            else:
                pp = -pp
            if 2.0 * pp < min(3.0 * m * q - abs(tol * q), abs(e * q)):
                e, d = d, pp / q
            else:
                d = e = m
        else:
            d = e = m
        a, fa = b, fb
        b = b + d if abs(d) > tol else b + math.copysign(tol, m)
        fb = _static_residual(b, l_mtu, u, a_fixed, p)
    return b


# ---------------------------------------------------------------------------------------------
# Statics with derivatives (arm26.rest: the rest posture and its implicit-function derivatives)
# ---------------------------------------------------------------------------------------------


@_jit
def _f_isom_d(lam, p):
    """(E1) F_isom(lambda) and its derivative in lambda."""
    if lam >= 1.0:
        w, nu = p[DW_DES], p[NU_DES]
    else:
        w, nu = p[DW_ASC], p[NU_ASC]
    x = (lam - 1.0) / w
    ax = abs(x)
    f = math.exp(-_pow(ax, nu))
    if ax == 0.0:
        return f, 0.0
    return f, -f * nu * _pow(ax, nu) / ax * math.copysign(1.0, x) / w


@_jit
def _f_pee_d(l_ce, p):
    """(E2) F_PEE(l_CE) and its derivative."""
    x = l_ce - p[L_PEE0_ABS]
    if x <= 0.0:
        return 0.0, 0.0
    f = p[K_PEE] * _pow(x, p[NU_PEE])
    return f, p[NU_PEE] * f / x


@_jit
def _f_see_d(l_see, p):
    """(E3) F_SEE(l_SEE) and its derivative."""
    if l_see <= p[L_SEE0]:
        return 0.0, 0.0
    if l_see < p[L_SEENLL]:
        x = l_see - p[L_SEE0]
        f = p[K_SEENL] * _pow(x, p[NU_SEE])
        return f, p[NU_SEE] * f / x
    return p[DF_SEE0] + p[K_SEEL] * (l_see - p[L_SEENLL]), p[K_SEEL]


@_jit
def _hatze_d(gamma, lam, p):
    """(spec 2.1) Hatze a(gamma, lambda) and its partial derivatives (d/dgamma, d/dlambda)."""
    clamped = lam > HATZE_LAMBDA_MAX
    lam = min(lam, HATZE_LAMBDA_MAX)
    k = p[K_ACT]
    rho = p[C_ETA] * (k - 1.0) * lam / (k - lam)
    drho = 0.0 if clamped else p[C_ETA] * (k - 1.0) * k / ((k - lam) * (k - lam))
    g = max(gamma, 0.0)
    nu = p[NU_ACT]
    y = _pow(rho * g, nu)
    a = (p[Q0] + y) / (1.0 + y)
    da_dy = (1.0 - p[Q0]) / ((1.0 + y) * (1.0 + y))
    dy_dg = 0.0 if g == 0.0 else nu * y / g
    dy_drho = 0.0 if rho == 0.0 else nu * y / rho
    return a, da_dy * dy_dg, da_dy * dy_drho * drho


@_jit
def _static_h(l_ce, l_mtu, u, p):
    """Static CE equation h = F_SEE - F_CE - F_PEE (spec 1.5) with dh/dl_CE, dh/dl_MTU, dh/du
    and F_SEE, dF_SEE/dl_SEE."""
    lo = p[L_CEOPT]
    lam = l_ce / lo
    fi, dfi = _f_isom_d(lam, p)
    fp, dfp = _f_pee_d(l_ce, p)
    fs, dfs = _f_see_d(l_mtu - l_ce, p)
    a, da_g, da_l = _hatze_d(u, lam, p)
    fm = p[F_MAX]
    h = fs - fm * a * fi - fp
    h_l = -dfs - fm * (da_l * fi + a * dfi) / lo - dfp
    return h, h_l, dfs, -fm * da_g * fi, fs


@_jit
def _muscle_static(l_mtu, u, p, guess):
    """Static CE length by safeguarded Newton on [0, l_MTU] from ``guess`` (Brent of
    muscle.py without one) -> (l_CE, F, dF/dl_MTU, dF/du, dl_CE/dl_MTU)."""
    if not (guess > 0.0 and guess < l_mtu):
        # no warm start: the SEE stretched to carry the CE's force at its optimal length
        f = _hatze(u, 1.0, p) * p[F_MAX]
        if f < p[DF_SEE0]:
            l_see = p[L_SEE0] + (f / p[K_SEENL]) ** (1.0 / p[NU_SEE])
        else:
            l_see = p[L_SEENLL] + (f - p[DF_SEE0]) / p[K_SEEL]
        guess = l_mtu - l_see
    if not (guess > 0.0 and guess < l_mtu):
        guess = l_mtu - 1.02 * p[L_SEE0]
    if not (guess > 0.0 and guess < l_mtu):
        x = _static_l_ce(l_mtu, u, -1.0, p)
        h, h_l, h_m, h_u, fs = _static_h(x, l_mtu, u, p)
    else:
        a, b = 0.0, l_mtu  # h(a) > 0 > h(b)
        x = guess
        ok = False
        for _ in range(60):
            h, h_l, h_m, h_u, fs = _static_h(x, l_mtu, u, p)
            if h > 0.0:
                a = x
            else:
                b = x
            if h_l < 0.0:
                xn = x - h / h_l
                # converged: the Newton step is below the tolerance (tested before the bracket,
                # which a step below an ulp of x does not leave: x + step == x == a or b)
                if abs(xn - x) <= 1e-15 + 1e-13 * x:
                    ok = True
                    break
            else:
                xn = -1.0
            if not (a < xn < b):
                xn = 0.5 * (a + b)
                if abs(xn - x) <= 1e-15 + 1e-13 * x:  # the bracket closed in on the root
                    x = xn
                    h, h_l, h_m, h_u, fs = _static_h(x, l_mtu, u, p)
                    xn = x
                    ok = True
                    break
            x = xn
        if ok:
            # the root xn, its force to second order from the evaluation at x (l_SEE =
            # l_MTU - l_CE, so dF/dl_CE = -h_m) and the derivatives at x (a relative change of
            # the order of the step, below 1e-13): no further evaluation at xn
            fs = fs - h_m * (xn - x)
            x = xn
        else:
            x = _static_l_ce(l_mtu, u, -1.0, p)
            h, h_l, h_m, h_u, fs = _static_h(x, l_mtu, u, p)
    # implicit differentiation: dl_CE = -(h_m dl_MTU + h_u du) / h_l; F = F_SEE(l_MTU - l_CE)
    dfs = h_m  # dF_SEE/dl_SEE (= dh/dl_MTU)
    if h_l == 0.0:
        return x, fs, 0.0, 0.0, 0.0
    dl_m = -h_m / h_l
    dl_u = -h_u / h_l
    return x, fs, dfs * (1.0 - dl_m), -dfs * dl_u, dl_m


# ---------------------------------------------------------------------------------------------
# Array API: broadcasting wrappers over (..., n_muscles)
# ---------------------------------------------------------------------------------------------


@_jit
def _map1(kind, x, table, out):
    n = table.shape[0]
    for i in range(x.shape[0]):
        for j in range(n):
            p = table[j]
            if kind == 0:
                out[i, j] = _f_isom(x[i, j] / p[L_CEOPT], p)
            elif kind == 1:
                out[i, j] = _f_pee(x[i, j], p)
            else:
                out[i, j] = _f_see(x[i, j], p)


@_jit
def _map_hatze(gamma, lam, table, out):
    for i in range(gamma.shape[0]):
        for j in range(table.shape[0]):
            out[i, j] = _hatze(gamma[i, j], lam[i, j], table[j])


@_jit
def _map_mtu(l_ce, l_mtu, v_mtu, a, table, out):
    for i in range(l_ce.shape[0]):
        for j in range(table.shape[0]):
            v, f_ce, f_pee, f_see, f_sde, ecc = _mtu(l_ce[i, j], l_mtu[i, j], v_mtu[i, j],
                                                     a[i, j], table[j])
            out[0, i, j], out[1, i, j], out[2, i, j] = v, f_ce, f_pee
            out[3, i, j], out[4, i, j], out[5, i, j] = f_see, f_sde, ecc


@_jit
def _map_static(l_mtu, u, a_fixed, table, out):
    for i in range(l_mtu.shape[0]):
        for j in range(table.shape[0]):
            out[i, j] = _static_l_ce(l_mtu[i, j], u[i, j], a_fixed[i, j], table[j])


def _flat(params: MuscleParams, *arrays) -> tuple[tuple[int, ...], list[np.ndarray]]:
    """Broadcast inputs to (..., n) and flatten them to contiguous (N, n) float arrays."""
    n = params.n
    shaped = [np.asarray(a, dtype=float) for a in arrays]
    shape = np.broadcast_shapes(*(a.shape for a in shaped), (n,))
    if shape[-1] != n:
        raise ValueError(f"last axis must be the muscle axis of length {n}, got shape {shape}")
    flat = [np.ascontiguousarray(np.broadcast_to(a, shape).reshape(-1, n)) for a in shaped]
    return shape, flat


def isometric_force_length(l_ce: np.ndarray, params: MuscleParams) -> np.ndarray:
    """F_isom(l_CE / l_CEopt) (E1), dimensionless."""
    shape, (x,) = _flat(params, l_ce)
    out = np.empty_like(x)
    _map1(0, x, params.table, out)
    return out.reshape(shape)


def pee_force(l_ce: np.ndarray, params: MuscleParams) -> np.ndarray:
    """Parallel elastic element force F_PEE(l_CE) [N] (E2)."""
    shape, (x,) = _flat(params, l_ce)
    out = np.empty_like(x)
    _map1(1, x, params.table, out)
    return out.reshape(shape)


def see_force(l_see: np.ndarray, params: MuscleParams) -> np.ndarray:
    """Serial elastic element force F_SEE(l_SEE) [N] (E3)."""
    shape, (x,) = _flat(params, l_see)
    out = np.empty_like(x)
    _map1(2, x, params.table, out)
    return out.reshape(shape)


def hatze_activity(gamma: np.ndarray, lam: np.ndarray, params: MuscleParams) -> np.ndarray:
    """Hatze activity a(gamma, lambda) (spec 2.1), lambda = l_CE / l_CEopt."""
    shape, (g, x) = _flat(params, gamma, lam)
    out = np.empty_like(g)
    _map_hatze(g, x, params.table, out)
    return out.reshape(shape)


def calcium_rate(gamma: np.ndarray, u: np.ndarray, params: MuscleParams) -> np.ndarray:
    """d gamma / dt = m (u - gamma) (spec 2.1)."""
    return params["m_act"] * (np.asarray(u, float) - np.asarray(gamma, float))


@dataclass(frozen=True)
class MTUState:
    """Result of one MTU evaluation; every field has the broadcast shape (..., n_muscles)."""

    v_ce: np.ndarray
    f_ce: np.ndarray
    f_pee: np.ndarray
    f_see: np.ndarray
    f_sde: np.ndarray
    eccentric: np.ndarray

    @property
    def f_mtu(self) -> np.ndarray:
        """MTU force F_SEE + F_SDE (= F_CE + F_PEE at the equilibrium)."""
        return self.f_see + self.f_sde


def mtu(l_ce, l_mtu, v_mtu, a, params: MuscleParams) -> MTUState:
    """Evaluate the MTU (spec 4, steps 2-4) for given CE length, MTU length/velocity, activity."""
    shape, flat = _flat(params, l_ce, l_mtu, v_mtu, a)
    out = np.empty((6,) + flat[0].shape)
    _map_mtu(*flat, params.table, out)
    out = out.reshape((6,) + shape)
    return MTUState(out[0], out[1], out[2], out[3], out[4], out[5].astype(bool))


def static_ce_length(l_mtu, u, params: MuscleParams, activity=None) -> np.ndarray:
    """CE length of the static equilibrium F_SEE = F_CE + F_PEE at rest (spec 1.5).

    With ``activity=None`` the activity is Hatze's a(gamma = u, l_CE), so it depends on the
    root itself (steady calcium); otherwise the given activity is used and ``u`` is ignored.
    """
    a_fixed = -1.0 if activity is None else activity
    shape, (lm, uu, af) = _flat(params, l_mtu, u, a_fixed)
    out = np.empty_like(lm)
    _map_static(lm, uu, af, params.table, out)
    return out.reshape(shape)
