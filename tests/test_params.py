"""Bad parameters are refused where the physics breaks (issue 12, item 2).

For every range of ``PARAM_RANGES`` the muscle equations stay finite at both ends (an exclusive
end is approached to 1e-9 of the range width), over random physical states; the values and
combinations where they break are refused with a message that names the muscle, the
parameter(s) and why. The MJCF-level checks (a numeric out of range names the file, the tendon
and the parameter) are in tests/test_faults.py.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from arm26.muscle import (
    HATZE_LAMBDA_MAX,
    MUSCLE_INPUTS,
    PARAM_RANGES,
    STANDARD_SETS,
    MuscleParams,
    calcium_rate,
    hatze_activity,
    mtu,
)

BASE = dict(F_max=1000.0, l_CEopt=0.1, l_SEE0=0.2)


def _params(name: str | None = None, value: float | None = None, **more) -> MuscleParams:
    kw = {k: [v] for k, v in BASE.items()}
    over = dict(more)
    if name in MUSCLE_INPUTS:
        kw[name] = [value]
    elif name is not None:
        over[name] = value
    return MuscleParams.from_values(["MX"], **kw, overrides={"MX": over} if over else None)


def _ends(name: str) -> list[float]:
    lo, hi, lo_in, hi_in = PARAM_RANGES[name]
    eps = 1e-9 * (hi - lo)
    return [lo if lo_in else lo + eps, hi if hi_in else hi - eps]


def _states(p: MuscleParams, n: int = 3000, seed: int = 0):
    """Random states of the kind the simulator accepts: 0 < l_CE < l_MTU, lambda in
    [0.2, HATZE_LAMBDA_MAX], the SEE from slack to 15 % strain, |v_MTU| up to 10 l_CEopt/s."""
    rng = np.random.default_rng(seed)
    l_opt, l_see0 = float(p["l_CEopt"][0]), float(p["l_SEE0"][0])
    lam = rng.uniform(0.2, HATZE_LAMBDA_MAX, n)
    lam[:20] = HATZE_LAMBDA_MAX                   # the extreme stretch the kernel still accepts
    l_ce = lam * l_opt
    l_mtu = l_ce + l_see0 * rng.uniform(0.9, 1.15, n)
    v_mtu = rng.uniform(-10.0, 10.0, n) * l_opt
    gamma = rng.uniform(0.0, 1.0, n)
    gamma[:10] = 0.0
    gamma[10:20] = 1.0
    return [x[:, None] for x in (l_ce, l_mtu, v_mtu, gamma, lam)]


def _assert_finite(p: MuscleParams, what: str) -> None:
    assert np.all(np.isfinite(p.table)), what
    l_ce, l_mtu, v_mtu, gamma, lam = _states(p)
    a = hatze_activity(gamma, lam, p)
    assert np.all(np.isfinite(a)), f"{what}: Hatze activity"
    q0 = float(p["q0"][0])
    assert np.all((a >= q0 * (1 - 1e-12)) & (a <= 1.0 + 1e-12)), f"{what}: a outside [q0, 1]"
    assert np.all(np.isfinite(calcium_rate(gamma, gamma[::-1], p))), f"{what}: calcium rate"
    s = mtu(l_ce, l_mtu, v_mtu, a, p)
    for field in ("v_ce", "f_ce", "f_pee", "f_see", "f_sde"):
        x = getattr(s, field)
        bad = ~np.isfinite(x)
        assert not bad.any(), f"{what}: {field} non-finite in {bad.mean():.0%} of the states"


@pytest.mark.parametrize("name", sorted(PARAM_RANGES))
def test_equations_stay_finite_at_both_ends_of_every_range(name):
    """An end is either finite or refused by a combination check (L_PEE0 near 2 with the
    standard dW_des, dU_SEEl near 0); those checks' own ends are tested below."""
    for value in _ends(name):
        try:
            p = _params(name, value)
        except ValueError as exc:
            msg = str(exc)
            assert "'MX'" in msg and name in msg and "range" not in msg, msg
            continue
        _assert_finite(p, f"{name} = {value!r}")


def test_equations_stay_finite_at_the_ends_of_the_combination_checks():
    dw = STANDARD_SETS["L"]["dW_des"]
    _assert_finite(_params(L_PEE0=(1.0 + dw) * (1 - 1e-9)), "L_PEE0 just below 1 + dW_des")
    _assert_finite(_params(L_PEE0=1.9, dW_des=1.0), "L_PEE0 1.9, dW_des 1")
    _assert_finite(_params(dU_SEEl=0.0005), "nu_SEE = 85")
    # steep descending branch: F_isom underflows to 0 well before HATZE_LAMBDA_MAX
    _assert_finite(_params(dW_des=1e-3, nu_des=10.0), "F_isom = 0 at lambda > 1")
    _assert_finite(_params(dW_asc=1e-3, nu_asc=10.0), "F_isom = 0 at lambda < 1")


def _refused(match: str, **kw) -> str:
    with pytest.raises(ValueError, match=match) as err:
        _params(**kw)
    msg = str(err.value)
    assert "'MX'" in msg, msg
    return msg


def test_zero_serial_damping_is_refused_with_the_reason():
    """Issue 12: D_SE = 0 used to load, then 71 % of random eccentric states gave NaN."""
    msg = _refused("D_SE", D_SE=0.0)
    assert "(0, 5]" in msg and "C2 = 0" in msg


def test_hatze_k_must_exceed_the_lambda_clamp():
    for k in (1.5, HATZE_LAMBDA_MAX):
        msg = _refused("k_act", k_act=k)
        assert "singular" in msg and f"({HATZE_LAMBDA_MAX:g}, 10]" in msg


def test_pee_rest_length_beyond_the_descending_width_is_refused():
    msg = _refused("L_PEE0", L_PEE0=1.5)
    assert "dW_des" in msg and "L_PEE0 < 1 + dW_des" in msg
    _refused("L_PEE0", L_PEE0=1.4, dW_des=0.4)


def test_see_exponent_that_overflows_is_refused():
    msg = _refused("dU_SEEl", dU_SEEl=1e-4)
    assert "dU_SEEnll" in msg and "nu_SEE" in msg


@pytest.mark.parametrize("name", sorted(PARAM_RANGES))
def test_values_just_outside_every_range_are_refused(name):
    lo, hi, lo_in, hi_in = PARAM_RANGES[name]
    below = lo - 1e-9 * (hi - lo) if lo_in else lo
    above = hi + 1e-9 * (hi - lo) if hi_in else hi
    for value in (below, above, math.nan, math.inf):
        with pytest.raises(ValueError) as err:
            _params(name, value)
        msg = str(err.value)
        assert "'MX'" in msg and name in msg and "range" in msg, msg
