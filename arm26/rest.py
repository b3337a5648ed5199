"""Where a static stimulation leaves the arm: the rest posture map u -> q_rest(u).

Under a held stimulation u every muscle ends in its static state (spec 1.5: steady calcium
gamma = u, Hatze activity a(u, lambda), v_CE = 0, F_MTU = F_SEE(l_MTU - l_CE)), so at rest the
joint statics are

    R(q, u) = -J(q)^T F(l(q), u) - G(q) + tau_passive(q) + tau_limit(q) = 0,

with J = dl/dq the tendon Jacobian, G the gravity torques (MuJoCo's bias force at zero velocity),
tau_passive MuJoCo's spring forces and tau_limit the soft joint-limit torque MuJoCo's constraint
solver applies at rest (zero velocity and acceleration): for a limit row with distance r below its
margin, f = -k imp(r)^2 r / ((1 - imp(r)) w) where k, imp come from the joint's solref / solimp
(and the refsafe rule on the time step) and w is MuJoCo's diagonal approximation dof_invweight0
(tested against ``mj_inverse``). Since R = -dV/dq for a potential V (muscle statics, gravity and
limits are all position-dependent), rest postures are the critical points of V and the stable
ones its minima: the static stiffness K = -dR/dq is symmetric, and positive definite exactly at a
stable rest posture.

Which rest posture (docs/model.md, "Rest posture"): a static u may have several stable ones
(about 1.5 % of uniform random stimulations have two). The map descends the potential V of the
full stimulation u from the start posture by a modified Newton method (K + mu I positive
definite, each step at most ``max_step`` = 0.25 rad long), i.e. it slides downhill from where the
movement starts into the minimum that basin holds. This was chosen by measurement against the
simulator: on 1000 uniform random u it finds the simulated movement's end in every case, where
following the rest posture quasi-statically along u(s) = u0 + s (u - u0) (``method=
"continuation"``, also available) picks another minimum in 15 multistable cases: the movement
is dynamic, not quasi-static. :func:`rest_alternatives` lists every stable rest posture of a u.

Derivatives by the implicit function theorem: dq/du = K^{-1} dR/du with dR/du = -J^T diag(dF/du),
d hand/du = J_hand dq/du. The muscle part of K is analytic (implicit differentiation of the static
CE equation); the geometric part (the change of J^T F, G and springs with q at fixed forces) is a
forward finite difference of the tendon geometry.

Everything runs in compiled code. The geometry (tendon lengths and moment arms, gravity torques,
springs, the hand and its Jacobian) is arm26._geometry's compiled copy of MuJoCo's, read off the
compiled mjModel and equal to MuJoCo's to rounding (tests/test_geometry.py); a model that uses
something it does not cover (its ``reason``: e.g. an inside wrap, tendon springs, gravity
compensation) falls back, once at load, to MuJoCo's own position stages called through its C
API (mj_kinematics, mj_comPos, mj_tendon, mj_rne, mj_passive, mj_jacSite), as the simulator does.
"""

from __future__ import annotations

import contextlib
import copy
import ctypes
import functools
import math
from dataclasses import dataclass, field

import mujoco
import numba
import numpy as np
from llvmlite import ir as llvm_ir
from numba.extending import intrinsic

from . import _geometry as _geom
from . import _mjc
from .equilibrium import relaxed_start
from .model import ArmModel
from .muscle import HATZE_LAMBDA_MAX, L_CEOPT, _muscle_static

__all__ = ["RestPosture", "RestPostures", "rest_posture", "rest_postures", "rest_alternatives",
           "limit_torque", "RestOptions"]

_njit = numba.njit(cache=True, error_model="numpy")
# small kernels that take tuples or arrays, inlined into their callers at numba's level: a call
# through numba's convention passes every array as a struct and counts references to those
# taken out of tuples, which cost the solver about a tenth of its time
_inline = numba.njit(cache=True, error_model="numpy", inline="always")


# MuJoCo's C functions are called through their addresses (plain integers), not as ctypes
# function objects: numba types a ctypes function argument in Python on every call (about
# 0.3 ms each here), which would dominate a rest posture that costs tens of microseconds.
_VOIDP = llvm_ir.IntType(8).as_pointer()


@intrinsic
def _call2(typingctx, fn, m, d):
    """fn(m, d) for void fn(const mjModel*, mjData*), all three given as addresses."""
    def codegen(context, builder, signature, args):
        fnty = llvm_ir.FunctionType(llvm_ir.VoidType(), [_VOIDP, _VOIDP])
        f = builder.inttoptr(args[0], fnty.as_pointer())
        builder.call(f, [builder.inttoptr(args[1], _VOIDP), builder.inttoptr(args[2], _VOIDP)])
        return context.get_dummy_value()
    return numba.types.void(numba.types.intp, numba.types.intp, numba.types.intp), codegen


@intrinsic
def _call_rne(typingctx, fn, m, d, res):
    """mj_rne(m, d, 0, res) (flg_acc = 0: the bias forces; gravity at zero velocity)."""
    def codegen(context, builder, signature, args):
        fnty = llvm_ir.FunctionType(llvm_ir.VoidType(),
                                    [_VOIDP, _VOIDP, llvm_ir.IntType(32), _VOIDP])
        f = builder.inttoptr(args[0], fnty.as_pointer())
        builder.call(f, [builder.inttoptr(args[1], _VOIDP), builder.inttoptr(args[2], _VOIDP),
                         llvm_ir.Constant(llvm_ir.IntType(32), 0),
                         builder.inttoptr(args[3], _VOIDP)])
        return context.get_dummy_value()
    it = numba.types.intp
    return numba.types.void(it, it, it, it), codegen


@intrinsic
def _call_jac_site(typingctx, fn, m, d, jacp, jacr, site):
    """mj_jacSite(m, d, jacp, jacr, site)."""
    def codegen(context, builder, signature, args):
        fnty = llvm_ir.FunctionType(llvm_ir.VoidType(),
                                    [_VOIDP, _VOIDP, _VOIDP, _VOIDP, llvm_ir.IntType(32)])
        f = builder.inttoptr(args[0], fnty.as_pointer())
        builder.call(f, [builder.inttoptr(a, _VOIDP) for a in args[1:5]]
                     + [builder.trunc(args[5], llvm_ir.IntType(32))])
        return context.get_dummy_value()
    it = numba.types.intp
    return numba.types.void(it, it, it, it, it, it), codegen

# solver status codes
_CONVERGED, _NOT_CONVERGED, _NONPHYSICAL = 0, 1, 2
# how a rest posture is found: descent from the start posture, continuation from the relaxed
# start, local solve from a given posture
_MODE_DESCENT, _MODE_CONTINUATION, _MODE_LOCAL = 0, 1, 2
METHODS = {"descent": _MODE_DESCENT, "continuation": _MODE_CONTINUATION}
# limit table columns per joint
(_LM_ON, _LM_LO, _LM_HI, _LM_MARGIN, _LM_K, _LM_DMIN, _LM_DMAX, _LM_WIDTH, _LM_MID, _LM_POW,
 _LM_W) = range(11)
_MINIMP, _MAXIMP = 0.0001, 0.9999  # MuJoCo's clamp of solimp's dmin / dmax


@dataclass(frozen=True)
class RestOptions:
    """Numerical settings of the rest-posture solve (defaults are what the tests validate).

    Attributes:
        method: "descent" (default): the modified Newton descent on the potential from the
            start posture at the full stimulation, each step at most ``max_step`` long;
            "continuation": follow the rest posture along u(s) = u0 + s (u - u0) from the
            relaxed start (docs/model.md compares both with the simulator: descent matches
            the simulated end in the multistable cases where continuation does not).
        tol: convergence on the joint torque residual [N m].
        fd_step: step of the forward differences of the geometry [rad].
        max_step: largest joint change of one Newton iteration [rad] (keeps each iteration
            inside the basin it descends into).
        ds: continuation step in s along u(s) = u0 + s (u - u0) (also bounded so that no
            muscle's stimulation changes by more than ``du`` in one step).
        du: largest stimulation change of one continuation step.
        max_iter: Newton iterations per continuation step.
        fold_jump: a continuation step whose solution moves further than this from its
            predictor even at the smallest step marks a fold [rad].
    """

    method: str = "descent"
    tol: float = 1e-8
    fd_step: float = 1e-6
    max_step: float = 0.25
    ds: float = 0.25
    du: float = 0.1
    max_iter: int = 60
    fold_jump: float = 0.05


# ---------------------------------------------------------------------------------------------
# Compiled kernels: joint statics
# ---------------------------------------------------------------------------------------------


@_inline
def _impedance(r, L):
    """MuJoCo's solimp impedance of a constraint at distance r past its margin."""
    dmin = min(max(L[_LM_DMIN], _MINIMP), _MAXIMP)
    dmax = min(max(L[_LM_DMAX], _MINIMP), _MAXIMP)
    width, mid, power = L[_LM_WIDTH], L[_LM_MID], L[_LM_POW]
    x = abs(r) / width if width > 1e-15 else 1.0
    if x >= 1.0:
        return dmax
    if power == 1.0:
        y = x
    elif x <= mid:
        y = x ** power / mid ** (power - 1.0)
    else:
        y = 1.0 - (1.0 - x) ** power / (1.0 - mid) ** (power - 1.0)
    return dmin + y * (dmax - dmin)


@_inline
def _limit_one(r, LM, j):
    """Force (>= 0) of one limit row of joint j at distance r - margin < 0, at zero
    velocity/accel."""
    imp = _impedance(r, LM[j])
    return -LM[j, _LM_K] * imp * imp * r / ((1.0 - imp) * LM[j, _LM_W])


@_inline
def _limit_joint(x, LM, j):
    """Joint-limit torque at rest of joint j at angle x, and -1 (lower limit engaged), +1
    (upper) or 0 (free)."""
    tau = 0.0
    engaged = 0
    if LM[j, _LM_ON] == 0.0:
        return tau, engaged
    r = x - LM[j, _LM_LO] - LM[j, _LM_MARGIN]
    if r < 0.0:
        tau += _limit_one(r, LM, j)
        engaged = -1
    r = LM[j, _LM_HI] - x - LM[j, _LM_MARGIN]
    if r < 0.0:
        tau -= _limit_one(r, LM, j)
        engaged = 1
    return tau, engaged


@_njit
def _limit_torque(q, LM, tau, engaged):
    """Joint-limit torque at rest per joint; engaged[j] = -1 lower, +1 upper, 0 free."""
    for j in range(q.shape[0]):
        tau[j], engaged[j] = _limit_joint(q[j], LM, j)


@_inline
def _limit_stiffness(x, LM, j, h):
    """-d tau_limit / dq of joint j at angle x by central differences of the scalar limit law
    (the limit torque of a joint depends on its own angle only)."""
    tp, _ = _limit_joint(x + h, LM, j)
    tm, _ = _limit_joint(x - h, LM, j)
    return -(tp - tm) / (2.0 * h)


@_inline
def _geometry(G, q, l, J, T0, hand, jhand, want):
    """The position stages at rest at q: muscle tendon lengths l and Jacobian J = dl/dq
    (n, 2), T0 = -G + tau_passive, the hand (x, z) and, if want, its Jacobian (2, 2); by the
    compiled statics of arm26._geometry where they cover the model, else by MuJoCo's own
    functions."""
    if G[19]:
        _geom.statics(G[20], G[21], G[22], q, l, J, T0, hand, jhand, want)
        return
    (mp, dp, f_kin, f_com, f_ten, f_rne, f_pas, f_jac, qpos, ten_len, ten_j, jidx, tid, bias,
     passive, site_xpos, hand_id, jacp, jacr) = G[:19]
    for i in range(2):
        qpos[i] = q[i]
    _call2(f_kin, mp, dp)
    _call2(f_com, mp, dp)
    _call2(f_ten, mp, dp)
    _call_rne(f_rne, mp, dp, bias.ctypes.data)
    _call2(f_pas, mp, dp)
    nt = ten_len.shape[0]
    for j in range(tid.shape[0]):
        t = tid[j]
        l[j] = ten_len[t]
        J[j, 0] = 0.0
        J[j, 1] = 0.0
        adr = jidx[t]
        for c in range(jidx[nt + t]):
            J[j, jidx[2 * nt + adr + c]] = ten_j[adr + c]
    for i in range(2):
        T0[i] = -bias[i] + passive[i]
    hand[0] = site_xpos[hand_id, 0]
    hand[1] = site_xpos[hand_id, 2]
    if want:
        _call_jac_site(f_jac, mp, dp, jacp.ctypes.data, jacr.ctypes.data, hand_id)
        for i in range(2):
            jhand[0, i] = jacp[0, i]
            jhand[1, i] = jacp[2, i]


@_inline
def _fixed_force_torque(J, T0, F):
    """-J^T F + T0 (muscle torque at fixed forces plus gravity and springs), as two scalars."""
    t0 = T0[0]
    t1 = T0[1]
    for j in range(F.shape[0]):
        t0 -= J[j, 0] * F[j]
        t1 -= J[j, 1] * F[j]
    return t0, t1


@_inline
def _evaluate(G, P, LM, u, q, lce, F, dFdl, dFdu, l, J, T0, hand, jhand, R, want_jac, lprev,
              dlce, predict):
    """Residual R(q, u) at q; updates the muscle states (lce warm start) in place.
    If predict, lce and dlce = dl_CE/dl_MTU are those of the last evaluation, whose tendon
    lengths l still holds: the warm start then moves along the tangent, lce + dlce (l_new - l),
    and the static CE equation takes fewer Newton steps (to the same root).
    Returns status: 0 ok, 2 non-physical (a CE length outside (0, l_MTU) or lambda > 2.5)."""
    n = P.shape[0]
    for j in range(n):
        lprev[j] = l[j]
    _geometry(G, q, l, J, T0, hand, jhand, want_jac)
    status = 0
    for j in range(n):
        p = P[j]
        guess = lce[j] + dlce[j] * (l[j] - lprev[j]) if predict else lce[j]
        x, f, d_l, d_u, d_m = _muscle_static(l[j], u[j], p, guess)
        lce[j], F[j], dFdl[j], dFdu[j], dlce[j] = x, f, d_l, d_u, d_m
        if not (math.isfinite(x) and 0.0 < x < l[j] and x / p[L_CEOPT] <= HATZE_LAMBDA_MAX):
            status = _NONPHYSICAL
    r0, r1 = _fixed_force_torque(J, T0, F)
    R[0] = r0 + _limit_joint(q[0], LM, 0)[0]
    R[1] = r1 + _limit_joint(q[1], LM, 1)[0]
    return status


@_inline
def _geometric_stiffness(G, P, q, F, T, h, Kg, W):
    """Kg = -d(-J^T F + T0)/dq at fixed muscle forces F (tendon geometry, gravity, springs) by
    forward differences from T = -J^T F + T0 at q; the geometry has no solver noise, so
    h = 1e-6 rad leaves a relative error of about 1e-6. Scratch arrays from the work tuple W."""
    l2, J2, T2, hd, jh, qq = W[13], W[14], W[15], W[16], W[17], W[18]
    qq[0], qq[1] = q[0], q[1]
    # the elbow's column first: right after an evaluation at q the compiled statics then
    # recompute only what the elbow moves (the same numbers as all anew)
    for k in range(1, -1, -1):
        qq[k] = q[k] + h
        _geometry(G, qq, l2, J2, T2, hd, jh, False)
        tp0, tp1 = _fixed_force_torque(J2, T2, F)
        qq[k] = q[k]
        Kg[0, k] = -(tp0 - T[0]) / h
        Kg[1, k] = -(tp1 - T[1]) / h


@_inline
def _assemble(Kg, J, dFdl, LM, q, K):
    """K = -dR/dq = Kg + J^T diag(dF/dl) J (analytic muscle stiffness) + limit stiffness,
    symmetrised (a gradient field has a symmetric Jacobian; this drops the FD asymmetry)."""
    n = J.shape[0]
    for a in range(2):
        for b in range(2):
            acc = Kg[a, b]
            for j in range(n):
                acc += J[j, a] * dFdl[j] * J[j, b]
            K[a, b] = acc
    for i in range(2):
        K[i, i] += _limit_stiffness(q[i], LM, i, 1e-7)
    s = 0.5 * (K[0, 1] + K[1, 0])
    K[0, 1] = s
    K[1, 0] = s


@_inline
def _eig2(K):
    """Eigenvalues (ascending) of a symmetric 2x2 matrix."""
    m = 0.5 * (K[0, 0] + K[1, 1])
    d = math.sqrt(0.25 * (K[0, 0] - K[1, 1]) ** 2 + K[0, 1] * K[0, 1])
    return m - d, m + d


@_inline
def _descent_step(K, R, max_step):
    """dq = (K + mu I)^{-1} R with mu making K + mu I positive definite (a descent step on V,
    R = -dV/dq), scaled to at most max_step."""
    e0, e1 = _eig2(K)
    scale = max(abs(e0), abs(e1), 1e-12)
    mu = 0.0 if e0 > 1e-8 * scale else -e0 + 1e-3 * scale
    a, b, c = K[0, 0] + mu, K[0, 1], K[1, 1] + mu
    det = a * c - b * b
    dq0 = (c * R[0] - b * R[1]) / det
    dq1 = (a * R[1] - b * R[0]) / det
    norm = math.hypot(dq0, dq1)
    if norm > max_step:
        dq0 *= max_step / norm
        dq1 *= max_step / norm
    return dq0, dq1


@_njit
def _new_work(n):
    """Work arrays of one solve: F, dF/dl, dF/du, l (n), J (n, 2), T (2) = -J^T F + T0, T0,
    hand, R (2), hand Jacobian (2, 2), Kg, K (2, 2), flags: [0] the arrays are those of the
    posture the solve ended at, [1] Kg was computed there; then the scratch space of the
    geometric stiffness: l, J, T0, hand, hand Jacobian, q; and per muscle the last
    evaluation's tendon length and dl_CE/dl_MTU (the warm start's tangent)."""
    return (np.zeros(n), np.zeros(n), np.zeros(n), np.zeros(n), np.zeros((n, 2)), np.zeros(2),
            np.zeros(2), np.zeros(2), np.zeros(2), np.zeros((2, 2)), np.zeros((2, 2)),
            np.zeros((2, 2)), np.zeros(2, dtype=np.int64),
            np.zeros(n), np.zeros((n, 2)), np.zeros(2), np.zeros(2), np.zeros((2, 2)),
            np.zeros(2), np.zeros(n), np.zeros(n))


@_inline
def _eval_at(G, P, LM, u, q, lce, W, predict=False):
    """Evaluate everything at q into W; returns the _evaluate status. predict: lce is the
    last evaluation's (into this W), so its muscle tangent predicts the new one."""
    F, dFdl, dFdu, l, J, T, T0, hand, R, jh = W[:10]
    st = _evaluate(G, P, LM, u, q, lce, F, dFdl, dFdu, l, J, T0, hand, jh, R, True, W[19],
                   W[20], predict)
    T[0], T[1] = _fixed_force_torque(J, T0, F)
    return st


@_njit
def _solve(G, P, LM, u, q, lce, have_kg, opts, W):
    """Modified Newton from q (in place) for R(q, u) = 0 -> (status, iterations).

    The geometric stiffness Kg is kept from the start (or from W when have_kg) and refreshed
    only after the posture moved by more than 0.05 rad, or every iteration once convergence
    is slow; the muscle part of K is exact at every iteration. On return W holds the state at
    q (and its Kg, K when converged)."""
    tol, h, max_step, max_iter = opts[0], opts[1], opts[2], int(opts[3])
    F, dFdl, dFdu, l, J, T, T0, hand, R, jh, Kg, K, fl = W[:13]
    moved = 0.0
    fl[0] = 0
    fl[1] = 0
    for it in range(max_iter):
        st = _eval_at(G, P, LM, u, q, lce, W, it > 0)
        if st != 0:
            return _NONPHYSICAL, it
        fresh = False
        if not have_kg or moved > 0.05 or it >= 8:
            _geometric_stiffness(G, P, q, F, T, h, Kg, W)
            have_kg = True
            fresh = True
            moved = 0.0
        _assemble(Kg, J, dFdl, LM, q, K)
        if abs(R[0]) < tol and abs(R[1]) < tol:
            fl[0] = 1
            fl[1] = 1 if fresh else 0
            return _CONVERGED, it
        dq0, dq1 = _descent_step(K, R, max_step)
        q[0] += dq0
        q[1] += dq1
        moved += math.hypot(dq0, dq1)
    return _NOT_CONVERGED, max_iter


@_njit
def _continuation(G, P, LM, u0, u, q, lce, opts, cont, W):
    """Follow the rest posture along u(s) = u0 + s (u - u0) from (q, lce) at s = 0 (in place).

    Returns (status, steps, folds). Each step is predicted along the tangent
    dq/ds = K^{-1} dR/ds and refined by _solve; a solution further than ``fold_jump`` from its
    prediction is retried with half the step, and at the smallest step accepted as a fold
    (the followed minimum ended there)."""
    n = P.shape[0]
    ds_max, du_max, fold_jump = cont[0], cont[1], cont[2]
    span = 0.0
    for j in range(n):
        span = max(span, abs(u[j] - u0[j]))
    ds_max = min(ds_max, du_max / span) if span > 0.0 else 1.0
    ds_min = ds_max / 64.0
    F, dFdl, dFdu, l, J, T, T0, hand, R, jh, Kg, K, fl = W[:13]
    us = u0.copy()
    st, its = _solve(G, P, LM, us, q, lce, False, opts, W)
    if st != _CONVERGED:
        return st, 0, 0
    s = 0.0
    ds = ds_max
    folds = 0
    steps = 0
    q_try = np.empty(2)
    l_try = np.empty(n)
    Kg0 = Kg.copy()
    K0 = K.copy()
    dFdu0 = dFdu.copy()
    J0 = J.copy()
    while s < 1.0:
        s1 = min(1.0, s + ds)
        # predictor along the tangent at s: K dq/ds = dR/ds = -J^T diag(dF/du) (u - u0)
        r0 = 0.0
        r1 = 0.0
        for j in range(n):
            g = dFdu0[j] * (u[j] - u0[j])
            r0 -= J0[j, 0] * g
            r1 -= J0[j, 1] * g
        e0, _e1 = _eig2(K0)
        det = K0[0, 0] * K0[1, 1] - K0[0, 1] * K0[1, 0]
        p0 = p1 = 0.0
        if e0 > 0.0 and det != 0.0:
            p0 = (K0[1, 1] * r0 - K0[0, 1] * r1) / det * (s1 - s)
            p1 = (K0[0, 0] * r1 - K0[1, 0] * r0) / det * (s1 - s)
            norm = math.hypot(p0, p1)
            if norm > opts[2]:
                p0 *= opts[2] / norm
                p1 *= opts[2] / norm
        q_try[0] = q[0] + p0
        q_try[1] = q[1] + p1
        for j in range(n):
            l_try[j] = lce[j]
            us[j] = u0[j] + s1 * (u[j] - u0[j])
        for a in range(2):
            for b in range(2):
                Kg[a, b] = Kg0[a, b]
        st, its = _solve(G, P, LM, us, q_try, l_try, True, opts, W)
        jump = math.hypot(q_try[0] - q[0] - p0, q_try[1] - q[1] - p1)
        if (st != _CONVERGED or jump > fold_jump) and ds > ds_min:
            ds = 0.5 * ds
            continue
        if st != _CONVERGED:
            return st, steps, folds
        if jump > fold_jump:
            folds += 1
        q[0], q[1] = q_try[0], q_try[1]
        for j in range(n):
            lce[j] = l_try[j]
        s = s1
        steps += 1
        ds = min(ds_max, 2.0 * ds)
        if s < 1.0:  # the tangent at the new point needs its stiffness there
            _geometric_stiffness(G, P, q, F, T, opts[1], Kg, W)
            _assemble(Kg, J, dFdl, LM, q, K)
            Kg0[:, :] = Kg
            K0[:, :] = K
            dFdu0[:] = dFdu
            J0[:, :] = J
    return _CONVERGED, steps, folds


@_njit
def _finish(G, P, LM, u, q, lce, opts, W, out_f, out_R, out_hand, out_K, out_dq, out_dh,
            out_eng):
    """At a solution q: forces, residual, hand, stiffness and the IFT derivatives."""
    n = P.shape[0]
    F, dFdl, dFdu, l, J, T, T0, hand, R, jh, Kg, K, fl = W[:13]
    # the last solve already evaluated everything at q (and maybe Kg): do not repeat it
    st = 0 if fl[0] == 1 else _eval_at(G, P, LM, u, q, lce, W)
    if fl[1] != 1:
        _geometric_stiffness(G, P, q, F, T, opts[1], Kg, W)
    _assemble(Kg, J, dFdl, LM, q, out_K)
    fl[0] = 0
    fl[1] = 0
    for i in range(2):
        out_eng[i] = _limit_joint(q[i], LM, i)[1]
    for j in range(n):
        out_f[j] = F[j]
    for i in range(2):
        out_R[i] = R[i]
        out_hand[i] = hand[i]
    a, b, c = out_K[0, 0], out_K[0, 1], out_K[1, 1]
    det = a * c - b * b
    for j in range(n):
        # dR/du_j = -J_j^T dF_j/du_j ;  dq/du = K^{-1} dR/du
        r0 = -J[j, 0] * dFdu[j]
        r1 = -J[j, 1] * dFdu[j]
        if det != 0.0:
            d0 = (c * r0 - b * r1) / det
            d1 = (a * r1 - b * r0) / det
        else:
            d0 = d1 = math.nan
        out_dq[0, j] = d0
        out_dq[1, j] = d1
        out_dh[0, j] = jh[0, 0] * d0 + jh[0, 1] * d1
        out_dh[1, j] = jh[1, 0] * d0 + jh[1, 1] * d1
    return st


@_njit
def _batch(mp, dp, f_kin, f_com, f_ten, f_rne, f_pas, f_jac, qpos, ten_len, ten_j, jidx, tid,
           bias, passive, site_xpos, hand_id, jacp, jacr, native, gi, gf, gw, P, LM, U, u0,
           q_start, lce_start, Q_init, mode, opts, cont, Q, LCE, FM, RES, HAND, KS, EIG, DQ, DH,
           ENG, STATUS, FOLDS, ITER):
    """Rest postures of every row of U (see rest_postures). The MuJoCo handles come as separate
    arguments (numba's dispatcher types a tuple argument in Python, slowly, on every call)."""
    G = (mp, dp, f_kin, f_com, f_ten, f_rne, f_pas, f_jac, qpos, ten_len, ten_j, jidx, tid,
         bias, passive, site_xpos, hand_id, jacp, jacr, native, gi, gf, gw)
    n = P.shape[0]
    W = _new_work(n)
    for i in range(U.shape[0]):
        u = U[i]
        folds = 0
        if mode == _MODE_LOCAL:
            for k in range(2):
                Q[i, k] = Q_init[i, k]
            for j in range(n):
                LCE[i, j] = -1.0
            st, its = _solve(G, P, LM, u, Q[i], LCE[i], False, opts, W)
        elif mode == _MODE_DESCENT:
            for k in range(2):
                Q[i, k] = q_start[k]
            for j in range(n):
                LCE[i, j] = lce_start[j]
            st, its = _solve(G, P, LM, u, Q[i], LCE[i], False, opts, W)
        else:
            for k in range(2):
                Q[i, k] = q_start[k]
            for j in range(n):
                LCE[i, j] = lce_start[j]
            st, its, folds = _continuation(G, P, LM, u0, u, Q[i], LCE[i], opts, cont, W)
        s2 = _finish(G, P, LM, u, Q[i], LCE[i], opts, W, FM[i], RES[i], HAND[i], KS[i], DQ[i],
                     DH[i], ENG[i])
        STATUS[i] = st if st != 0 else s2
        FOLDS[i] = folds
        ITER[i] = its
        # eigenvalues of the symmetric 2 x 2 stiffness in closed form (ascending)
        a, b, c = KS[i, 0, 0], KS[i, 0, 1], KS[i, 1, 1]
        mean = 0.5 * (a + c)
        rad = math.sqrt(0.25 * (a - c) * (a - c) + b * b)
        EIG[i, 0] = mean - rad
        EIG[i, 1] = mean + rad


@_njit
def _nearest_seed(x, UK, QK, DK, best, out):
    """Scan the known solutions (UK, QK, DK) for the nearest to x (squared distance below
    best[0], first of ties); on a hit, out = its q plus the first-order step DK (x - u)."""
    n = x.shape[0]
    for r in range(UK.shape[0]):
        d = 0.0
        for j in range(n):
            e = x[j] - UK[r, j]
            d += e * e
        if d < best[0]:
            best[0] = d
            s0 = 0.0
            s1 = 0.0
            for j in range(n):
                e = x[j] - UK[r, j]
                s0 += DK[r, 0, j] * e
                s1 += DK[r, 1, j] * e
            out[0], out[1], out[2], out[3] = QK[r, 0], QK[r, 1], s0, s1


@_njit
def _local_hands(mp, dp, f_kin, f_com, f_ten, f_rne, f_pas, f_jac, qpos, ten_len, ten_j, jidx,
                 tid, bias, passive, site_xpos, hand_id, jacp, jacr, native, gi, gf, gw, P, LM, U,
                 Q_init, UA, QA, DA, UB, QB, DB, max_pred, opts, HAND, DH, OK, QOUT, DQ):
    """Local solves: only the rest hand, its derivative and whether the rest posture is
    converged, physical and stable (the constraint callbacks of the optimiser). Each row starts
    from Q_init, or if Q_init has no rows, from the nearest of the known solutions (UA, QA, DA)
    then (UB, QB, DB) (stimulation, rest posture, dq/du) moved along its derivative when that
    step is at most max_pred long."""
    G = (mp, dp, f_kin, f_com, f_ten, f_rne, f_pas, f_jac, qpos, ten_len, ten_j, jidx, tid,
         bias, passive, site_xpos, hand_id, jacp, jacr, native, gi, gf, gw)
    n = P.shape[0]
    W = _new_work(n)
    q = np.empty(2)
    lce = np.empty(n)
    fm = np.empty(n)
    res = np.empty(2)
    ks = np.empty((2, 2))
    eng = np.empty(2, dtype=np.int64)
    best = np.empty(1)
    seed = np.empty(4)
    for i in range(U.shape[0]):
        if Q_init.shape[0]:
            q[0], q[1] = Q_init[i, 0], Q_init[i, 1]
        else:
            best[0] = np.inf
            seed[:] = 0.0
            _nearest_seed(U[i], UA, QA, DA, best, seed)
            _nearest_seed(U[i], UB, QB, DB, best, seed)
            if math.sqrt(seed[2] * seed[2] + seed[3] * seed[3]) > max_pred:
                seed[2] = seed[3] = 0.0
            q[0], q[1] = seed[0] + seed[2], seed[1] + seed[3]
        for j in range(n):
            lce[j] = -1.0
        st, _its = _solve(G, P, LM, U[i], q, lce, False, opts, W)
        s2 = _finish(G, P, LM, U[i], q, lce, opts, W, fm, res, HAND[i], ks, DQ[i], DH[i], eng)
        e0, _e1 = _eig2(ks)
        OK[i] = st == _CONVERGED and s2 == 0 and e0 > 0.0
        QOUT[i, 0], QOUT[i, 1] = q[0], q[1]


# ---------------------------------------------------------------------------------------------
# Python side
# ---------------------------------------------------------------------------------------------


@functools.lru_cache(maxsize=1)
def _function_addresses() -> tuple[int, ...]:
    """Addresses of mj_kinematics, mj_comPos, mj_tendon, mj_rne, mj_passive, mj_jacSite in the
    libmujoco the bindings loaded."""
    lib = _mjc._library()
    names = ("mj_kinematics", "mj_comPos", "mj_tendon", "mj_rne", "mj_passive", "mj_jacSite")
    return tuple(int(ctypes.cast(getattr(lib, n), ctypes.c_void_p).value) for n in names)


def limit_table(m: mujoco.MjModel) -> np.ndarray:
    """Per joint: the soft-limit law MuJoCo applies at rest, read off the compiled model
    (range, margin, solref -> stiffness k with the refsafe rule, solimp, dof_invweight0)."""
    out = np.zeros((m.njnt, 11))
    refsafe = not (m.opt.disableflags & int(mujoco.mjtDisableBit.mjDSBL_REFSAFE))
    limits_on = not (m.opt.disableflags & (int(mujoco.mjtDisableBit.mjDSBL_LIMIT)
                                           | int(mujoco.mjtDisableBit.mjDSBL_CONSTRAINT)))
    for j in range(m.njnt):
        timeconst, dampratio = m.jnt_solref[j]
        dmax = min(max(m.jnt_solimp[j, 1], _MINIMP), _MAXIMP)
        if timeconst > 0:
            if refsafe:
                timeconst = max(timeconst, 2.0 * m.opt.timestep)
            k = 1.0 / (dmax ** 2 * timeconst ** 2 * dampratio ** 2)
        else:
            k = -timeconst / dmax ** 2
        out[j] = [float(bool(m.jnt_limited[j]) and limits_on), *m.jnt_range[j],
                  m.jnt_margin[j], k, *m.jnt_solimp[j],
                  m.dof_invweight0[m.jnt_dofadr[j]]]
    return out


class _Solver:
    """Per-model compiled solver state: the compiled statics (or, where they do not cover the
    model, a private MjData for MuJoCo's own), parameter and limit tables."""

    def __init__(self, model: ArmModel):
        m = copy.copy(model.mj_model)
        self.model = model
        self.m = m
        self.d = mujoco.MjData(m)
        self.d.qvel[:] = 0.0  # never set: cvel stays 0, so mj_rne gives the gravity torques
        self.P = np.ascontiguousarray(model.params.table)
        self.LM = limit_table(m)
        self.jidx = np.concatenate([m.ten_J_rowadr, m.ten_J_rownnz, m.ten_J_colind]
                                   ).astype(np.int64)
        self.bias = np.zeros(m.nv)
        self.jacp = np.zeros((3, m.nv))
        self.jacr = np.zeros((3, m.nv))
        start = relaxed_start(model)
        self.u0 = np.ascontiguousarray(start.u0, dtype=float)
        self.q_start = np.ascontiguousarray(start.q, dtype=float)
        self.lce_start = np.ascontiguousarray(start.l_ce0, dtype=float)
        o = RestOptions()
        self.opts = np.array([o.tol, o.fd_step, o.max_step, float(o.max_iter)])

        # the compiled statics where they cover the model (decided once, here), else MuJoCo's
        # own position stages through the private MjData
        self.geometry = _geom.geometry_model(m, model.tendon_ids, int(model.hand_site_id))
        g = self.geometry

        # what the kernels take: addresses and views of the private MjData (built once)
        d = self.d
        self.G = (self.m._address, d._address, *_function_addresses(), d.qpos, d.ten_length,
                  d.ten_J, self.jidx, np.ascontiguousarray(model.tendon_ids, dtype=np.int64),
                  self.bias, d.qfrc_passive, d.site_xpos, int(model.hand_site_id), self.jacp,
                  self.jacr, g.supported, g.gi, g.gf, g.gw)

    @contextlib.contextmanager
    def mujoco_path(self):
        """Within the block, MuJoCo's own position stages instead of the compiled statics
        (for comparisons and benchmarks; the default is the compiled path where supported)."""
        native = self.G
        self.G = native[:19] + (False,) + native[20:]
        try:
            yield self
        finally:
            self.G = native


_SOLVERS: dict[str, _Solver] = {}


def _solver(model: ArmModel) -> _Solver:
    # keyed by content: the solver holds only deterministic functions of the model
    key = model.sha256
    if key not in _SOLVERS:
        if model.mj_model.neq or model.mj_model.tendon_limited.any():
            raise ValueError("rest postures support joint limits only: the model has equality "
                             "constraints or tendon limits")
        _SOLVERS[key] = _Solver(model)
    return _SOLVERS[key]


@dataclass(frozen=True)
class RestPosture:
    """The rest posture of one stimulation (see :func:`rest_posture`).

    Attributes:
        u: the stimulation.
        q: joint angles (shoulder, elbow) [rad].
        hand: hand position (x, z) in the world [m].
        l_ce, lam, f_mtu: per muscle, static CE length [m], l_CE / l_CEopt, MTU force [N].
        residual: joint torque residual R(q, u) [N m] (zero at a rest posture).
        converged: the solve met its tolerance.
        physical: every CE length inside (0, l_MTU) and lambda <= 2.5 (the simulator's range).
        limit: per joint -1 resting on its lower limit, +1 on its upper limit, 0 free.
        stiffness: eigenvalues (ascending) of the static stiffness K = -dR/dq [N m / rad].
        stable: K positive definite (a minimum of the potential).
        fold: the continuation passed a fold (the followed rest posture vanished on the way
            and the arm snapped to another one): the movement's end is less certain there.
        dq_du: dq_rest/du (2, n) [rad]; dhand_du: dhand_rest/du (2, n) [m].
        iterations: Newton iterations of the last solve.
    """

    u: np.ndarray
    q: np.ndarray
    hand: np.ndarray
    l_ce: np.ndarray
    lam: np.ndarray
    f_mtu: np.ndarray
    residual: np.ndarray
    converged: bool
    physical: bool
    limit: np.ndarray
    stiffness: np.ndarray
    stable: bool
    fold: bool
    dq_du: np.ndarray
    dhand_du: np.ndarray
    iterations: int = 0

    @property
    def ok(self) -> bool:
        """Converged, physical and stable: a rest posture the arm can hold."""
        return self.converged and self.physical and self.stable

    @property
    def at_limit(self) -> bool:
        """Whether a joint limit holds the arm at rest."""
        return bool(np.any(self.limit != 0))


@dataclass(frozen=True)
class RestPostures:
    """Rest postures of a batch of stimulations: the fields of :class:`RestPosture`, stacked
    along a leading axis of length len(U)."""

    u: np.ndarray
    q: np.ndarray
    hand: np.ndarray
    l_ce: np.ndarray
    lam: np.ndarray
    f_mtu: np.ndarray
    residual: np.ndarray
    converged: np.ndarray
    physical: np.ndarray
    limit: np.ndarray
    stiffness: np.ndarray
    stable: np.ndarray
    fold: np.ndarray
    dq_du: np.ndarray
    dhand_du: np.ndarray
    iterations: np.ndarray = field(repr=False)

    def __len__(self) -> int:
        return len(self.u)

    @property
    def ok(self) -> np.ndarray:
        return self.converged & self.physical & self.stable

    @property
    def at_limit(self) -> np.ndarray:
        return np.any(self.limit != 0, axis=1)

    def __getitem__(self, i: int) -> RestPosture:
        return RestPosture(**{f: (getattr(self, f)[i].item()
                                  if getattr(self, f)[i].ndim == 0 else getattr(self, f)[i])
                              for f in self.__dataclass_fields__})


@_njit
def _in_unit_box(U):
    """Whether every entry of U (m, n) lies in [0, 1] (False for NaN)."""
    for i in range(U.shape[0]):
        for j in range(U.shape[1]):
            x = U[i, j]
            if not (0.0 <= x <= 1.0):
                return False
    return True


def _check_u(model: ArmModel, U) -> np.ndarray:
    arr = np.asarray(U, dtype=float)
    n = model.n_muscles
    if arr.ndim not in (1, 2) or arr.shape[-1] != n:
        raise ValueError(f"u must have {n} entries per stimulation (one per muscle: "
                         f"{', '.join(model.muscle_names)}), got shape {arr.shape}")
    out = np.ascontiguousarray(arr.reshape(-1, n))
    if not _in_unit_box(out):  # then say what is wrong
        if not np.all(np.isfinite(arr)):
            raise ValueError("u must be finite (got NaN or inf)")
        raise ValueError(f"u must lie in [0, 1], got values in [{arr.min():g}, {arr.max():g}]")
    return out


_DEFAULT_OPTIONS = RestOptions()


@functools.lru_cache(maxsize=64)
def _option_arrays(opts: RestOptions) -> tuple[np.ndarray, np.ndarray]:
    """The kernels' option vectors of a RestOptions (read-only; built once per options)."""
    if opts.method not in METHODS:
        raise ValueError(f"method must be one of {', '.join(METHODS)}, got {opts.method!r}")
    o = np.array([opts.tol, opts.fd_step, opts.max_step, float(opts.max_iter)])
    c = np.array([opts.ds, opts.du, opts.fold_jump])
    o.flags.writeable = False
    c.flags.writeable = False
    return o, c


def _solve_rows(model: ArmModel, U: np.ndarray, q_init, options: RestOptions | None) -> dict:
    """The kernel's outputs for the checked stimulations U (m, n)."""
    opts = _DEFAULT_OPTIONS if options is None else options
    o, c = _option_arrays(opts)
    s = _solver(model)
    m_rows, n = U.shape
    if q_init is None:
        mode = METHODS[opts.method]
        Q_init = np.zeros((m_rows, 2))
    else:
        mode = _MODE_LOCAL
        Q_init = np.asarray(q_init, float)
        if Q_init.shape != (m_rows, 2):
            Q_init = np.broadcast_to(Q_init, (m_rows, 2))
        Q_init = np.ascontiguousarray(Q_init)
        if not np.isfinite(Q_init).all():
            raise ValueError("q_init must be finite")
    out = dict(Q=np.empty((m_rows, 2)), LCE=np.empty((m_rows, n)), FM=np.empty((m_rows, n)),
               RES=np.empty((m_rows, 2)), HAND=np.empty((m_rows, 2)),
               KS=np.empty((m_rows, 2, 2)), EIG=np.empty((m_rows, 2)),
               DQ=np.empty((m_rows, 2, n)), DH=np.empty((m_rows, 2, n)),
               ENG=np.empty((m_rows, 2), dtype=np.int64), STATUS=np.empty(m_rows, np.int64),
               FOLDS=np.empty(m_rows, np.int64), ITER=np.empty(m_rows, np.int64))
    _batch(*s.G, s.P, s.LM, U, s.u0, s.q_start, s.lce_start, Q_init, mode, o, c,
           *out.values())
    return out


def rest_postures(model: ArmModel, U, *, q_init=None, options: RestOptions | None = None
                  ) -> RestPostures:
    """Rest postures of the stimulations U (m, n): the batched :func:`rest_posture`.

    Args:
        model: the arm.
        U: stimulations in [0, 1], shape (m, n_muscles) or (n_muscles,).
        q_init: None (default): each rest posture is followed by continuation from the relaxed
            start (the basin the movement from the start ends in). An array (m, 2) of postures
            near the wanted solutions (e.g. the rest postures of nearby stimulations): a plain
            local solve from there, much faster, for callers that track a solution they got by
            continuation (the result is the rest posture nearest downhill from q_init).
        options: numerical settings (:class:`RestOptions`).
    """
    U = _check_u(model, U)
    out = _solve_rows(model, U, q_init, options)
    eig = out["EIG"]
    status = out["STATUS"]
    return RestPostures(
        u=U.copy(), q=out["Q"], hand=out["HAND"], l_ce=out["LCE"],
        lam=out["LCE"] / model.params["l_CEopt"], f_mtu=out["FM"], residual=out["RES"],
        converged=status != _NOT_CONVERGED, physical=status != _NONPHYSICAL,
        limit=out["ENG"], stiffness=eig, stable=eig[:, 0] > 0.0, fold=out["FOLDS"] > 0,
        dq_du=out["DQ"], dhand_du=out["DH"], iterations=out["ITER"])


def local_rest_hands(model: ArmModel, U: np.ndarray, q_init: np.ndarray | None = None, *,
                     known: tuple | None = None, max_prediction: float = 0.2) -> tuple:
    """(hand (m, 2), dhand/du (m, 2, n), ok (m,), q (m, 2), dq/du (m, 2, n)) of local solves
    from q_init (m, 2), or from the nearest known solution.

    The lean form of ``rest_postures(model, U, q_init=q_init)`` for callbacks called very often
    (the optimiser's constraints): U and q_init must be valid float arrays (not checked).

    Args:
        known: instead of q_init, two sets of known solutions ((U_a, Q_a, D_a), (U_b, Q_b,
            D_b)) of stimulations (k, n), rest postures (k, 2) and dq/du (k, 2, n): each row
            starts from the nearest (squared distance in u; the first of ties, set a before b)
            moved along its derivative, that step dropped when longer than max_prediction.
    """
    s = _solver(model)
    m_rows, n = U.shape[0], s.P.shape[0]
    hand = np.empty((m_rows, 2))
    dh = np.empty((m_rows, 2, n))
    ok = np.empty(m_rows, dtype=np.bool_)
    q = np.empty((m_rows, 2))
    dq = np.empty((m_rows, 2, n))
    if known is None:
        if q_init is None:
            raise ValueError("local_rest_hands needs q_init or known solutions")
        (UA, QA, DA), (UB, QB, DB) = _NO_KNOWN, _NO_KNOWN
        Q0 = np.ascontiguousarray(q_init, dtype=float)
    else:
        (UA, QA, DA), (UB, QB, DB) = known
        Q0 = _NO_KNOWN[1]
    _local_hands(*s.G, s.P, s.LM, np.ascontiguousarray(U, dtype=float), Q0, UA, QA, DA, UB, QB,
                 DB, float(max_prediction), s.opts, hand, dh, ok, q, dq)
    return hand, dh, ok, q, dq


_NO_KNOWN = (np.zeros((0, 0)), np.zeros((0, 2)), np.zeros((0, 2, 0)))


def rest_posture(model: ArmModel, u, *, q_init=None, options: RestOptions | None = None
                 ) -> RestPosture:
    """The posture the arm comes to rest in under the held stimulation u.

    By default the rest posture is followed by continuation from the relaxed start (module
    docstring), which is the one the simulated movement ends in (validated in docs/model.md);
    ``q_init`` instead solves locally from a given posture. Never raises for a stimulation in
    range: a failed or unstable solve is returned with its flags (``converged``, ``physical``,
    ``stable``, ``fold``).

    Raises:
        ValueError: u of the wrong length, outside [0, 1] or not finite.
    """
    u = np.asarray(u, dtype=float)
    if u.ndim != 1:
        raise ValueError(f"rest_posture takes one stimulation of shape ({model.n_muscles},); "
                         "use rest_postures for several")
    U = _check_u(model, u)
    qi = None if q_init is None else np.asarray(q_init, float).reshape(1, 2)
    out = _solve_rows(model, U, qi, options)
    # the row of rest_postures(...)[0], without building the batch first: the fields written
    # out for one row (building them once for both paths measured +17 us, a third of this call)
    eig = out["EIG"][0]
    status = int(out["STATUS"][0])
    l_ce = out["LCE"][0]
    return RestPosture(
        u=U[0].copy(), q=out["Q"][0], hand=out["HAND"][0], l_ce=l_ce,
        lam=l_ce / model.params["l_CEopt"], f_mtu=out["FM"][0], residual=out["RES"][0],
        converged=status != _NOT_CONVERGED, physical=status != _NONPHYSICAL,
        limit=out["ENG"][0], stiffness=eig, stable=bool(eig[0] > 0.0),
        fold=bool(out["FOLDS"][0] > 0), dq_du=out["DQ"][0], dhand_du=out["DH"][0],
        iterations=int(out["ITER"][0]))


def limit_torque(model: ArmModel, q) -> np.ndarray:
    """The joint-limit torque MuJoCo applies at rest (zero velocity and acceleration) at q."""
    tau = np.zeros(2)
    eng = np.zeros(2, dtype=np.int64)
    _limit_torque(np.asarray(q, dtype=float), _solver(model).LM, tau, eng)
    return tau



def _seed_grid(model: ArmModel, grid: int) -> np.ndarray:
    m = model.mj_model
    lo = np.where(m.jnt_limited, m.jnt_range[:, 0], -np.pi)
    hi = np.where(m.jnt_limited, m.jnt_range[:, 1], np.pi)
    s = (np.arange(grid) + 0.5) / grid
    return np.array([[lo[0] + a * (hi[0] - lo[0]), lo[1] + b * (hi[1] - lo[1])]
                     for a in s for b in s])


def rest_alternatives(model: ArmModel, u, grid: int = 4, *, atol: float = 1e-4) -> RestPostures:
    """Every distinct stable rest posture of u: the continuation result first, then those found
    by local solves from a grid x grid of seeds over the joint ranges. More than one means the
    held stimulation is multistable: which posture the movement ends in then depends on its
    dynamics (docs/model.md: how often the continuation map picks another one)."""
    u = _check_u(model, u)
    if u.shape[0] != 1:
        raise ValueError("rest_alternatives takes one stimulation")
    seeds = _seed_grid(model, grid)
    first = rest_postures(model, u)
    local = rest_postures(model, np.repeat(u, len(seeds), axis=0), q_init=seeds)
    picked = [first[0]]
    for i in np.flatnonzero(local.ok):
        if all(np.abs(local.q[i] - r.q).max() > atol for r in picked):
            picked.append(local[int(i)])
    return RestPostures(**{f: np.stack([np.asarray(getattr(r, f)) for r in picked])
                           for f in RestPostures.__dataclass_fields__})
