"""Episodes: a static stimulation u held from a relaxed start, one at a time or in a batch.

The state of an episode is y = (q, qd, gamma, l_CE): joint angles and velocities, and per
muscle the free Ca2+ and the CE length. Its time derivative needs, at every evaluation,

1. MuJoCo's position and velocity stages at (q, qd): tendon lengths and velocities, hand site;
2. the muscle kernel (:mod:`arm26.muscle`): Hatze activity, the Haeufle MTU, v_CE from the force
   equilibrium, F_MTU -> ctrl = -F_MTU on the tendon motors;
3. MuJoCo's acceleration stage: qacc (constraints, i.e. the soft joint limits, included).

So y' = (qd, qacc, m (u - gamma), v_CE). MuJoCo's own integrators cannot be used because the
muscle states live outside MuJoCo, so arm26 integrates y itself, with the embedded
Dormand-Prince 5(4) pair and step-size control (docs/simulation.md). Why adaptive: a passive
muscle stretched quickly has a CE time constant of a few tenths of a millisecond (its weak
force-velocity slope plus the small serial damping in series with the tendon stiffness), while
most of a movement is smooth on a scale of tens of milliseconds; fixed explicit steps large
enough to be cheap are unstable there (convergence study in docs/simulation.md), and the slow
final creep of a posture (seconds) would waste small steps. Steps never exceed ``timestep``
(default 20 ms); the samples every ``sample_dt`` come from the fourth-order dense output, each
evaluated like any other state (muscle forces, MuJoCo's forward dynamics); a step whose trial
states leave the physical range is retried with a smaller step.

``simulate`` runs one episode in a single compiled call (MuJoCo's C API as external symbols,
see ``_mjc.py``), or (``threads=2``, the default on two or more cores) pipelined: this thread
integrates while a second one evaluates the samples and applies the termination rule, with the
same results bit for bit (docs/simulation.md); ``simulate_batch`` advances all episodes in
lockstep, one evaluation per episode per iteration, through ``mujoco.batch.Batch``
(``forward(stage=VEL)``, the muscle kernel, then a ``step`` that continues from those stages
and supplies qacc) with the same per-episode kernels, so both give the same trajectories bit
for bit. Failures (non-finite or non-physical states) end an episode with a status, never an
exception.
"""

from __future__ import annotations

import copy
import math
import os
import queue
import threading
from collections.abc import Sequence
from dataclasses import asdict, dataclass

import mujoco
import numba
import numpy as np
from mujoco import batch as mj_batch

from . import _mjc
from .equilibrium import relaxed_start
from .model import ArmModel
from .muscle import HATZE_LAMBDA_MAX, L_CEOPT, M_ACT, _hatze, _mtu
from .trajectory import (
    STATUS_NONFINITE,
    STATUS_NONPHYSICAL,
    STATUS_NOT_SETTLED,
    STATUS_OK,
    Trajectory,
)

__all__ = ["SimOptions", "simulate", "simulate_batch", "check_stimulation"]

# kernel status codes -> Trajectory.status
_RUNNING, _OK, _NOT_SETTLED, _NONFINITE, _NONPHYSICAL = 0, 1, 2, 3, 4
_STATUS = {_OK: STATUS_OK, _NOT_SETTLED: STATUS_NOT_SETTLED, _NONFINITE: STATUS_NONFINITE,
           _NONPHYSICAL: STATUS_NONPHYSICAL}
# integer episode state (ist) slots
(_ST_STATUS, _ST_STARTED, _ST_BELOW, _ST_SETTLE_ROW, _ST_ROWS, _ST_FAIL, _ST_STAGE, _ST_MODE,
 _ST_SAMPLE, _ST_NACC, _ST_NREJ, _ST_NEVAL) = range(12)
_NIST = 12
# _ST_MODE: 0 while evaluating the stages of a step, 1 while evaluating interpolated samples
# float episode state (fst) slots: current step, time of y0, step proposed after the samples
_FS_H, _FS_T0, _FS_HNEXT = range(3)
# integer options (iopt) slots
_IO_HP, _IO_HV, _IO_HOLD, _IO_FIXED, _IO_WINDOW, _IO_CAP, _IO_FORCES = range(7)
# float options (fopt) slots
_FO_SDT, _FO_THR, _FO_RTOL, _FO_HMAX, _FO_HMIN = range(5)
_VEL = int(mujoco.mjtStage.mjSTAGE_VEL)
#: mjMAXVAL of mujoco/mjmodel.h: mju_isBad's bound on a control (and on qpos, qvel, qacc).
_MJ_MAXVAL = 1e10
#: Relative tolerance and largest integration step [s] by default (docs/simulation.md: the
#: convergence study against a tight reference, 2026-12-17).
DEFAULT_RTOL = 1e-7
DEFAULT_MAX_STEP = 0.02
#: The defaults before 2026-12-17 (rtol 1e-6, largest step 5 ms). A run file or a recorded
#: trajectory that does not name a setting was made with these (arm26.experiment and
#: arm26.recording.verify use them to resume and to re-simulate such files as they were made).
LEGACY_SETTINGS = {"rtol": 1e-6, "timestep": 0.005}
#: The convergence study's tight reference (rtol 1e-8, steps of at most 0.5 ms; against rtol
#: 1e-9 and 0.25 ms it moves the costs by 0.001-0.003 %): what tools/convergence_study.py,
#: tools/cost_table.py and the cost tests compare the defaults with.
REFERENCE_SETTINGS = {"rtol": 1e-8, "timestep": 0.0005}


def named_settings(settings: dict, defaults: dict | None = None) -> dict:
    """``settings`` (simulate keywords) with both integrator settings named: one absent (or
    None) is taken from ``defaults`` (None: today's DEFAULT_RTOL and DEFAULT_MAX_STEP). A run
    records its ``sim`` this way, so that its file says how its episodes were made even after
    a default changes."""
    if defaults is None:
        defaults = {"rtol": DEFAULT_RTOL, "timestep": DEFAULT_MAX_STEP}
    out = dict(settings)
    for key, value in defaults.items():
        if out.get(key) is None:
            out[key] = value
    return out


def given_settings(time_cap: float | None = None, rtol: float | None = None,
                   max_step: float | None = None) -> dict:
    """The simulate keywords of the command-line options given (None: not given); the largest
    step, ``--max-step``, is simulate's ``timestep``."""
    given = (("time_cap", time_cap), ("rtol", rtol), ("timestep", max_step))
    return {k: float(v) for k, v in given if v is not None}


def recorded_settings(settings: dict) -> dict:
    """The simulate keywords that re-make an episode or run from its recorded ``settings``
    (a trajectory's meta or a run's ``sim``): a record that names neither integrator setting
    was made before they were recorded, with ``LEGACY_SETTINGS``."""
    return named_settings(settings, LEGACY_SETTINGS)


# Dormand-Prince 5(4) (Dormand & Prince 1980; Hairer, Norsett & Wanner, Solving ODEs I, II.5):
# stage i is evaluated at y0 + h sum_j A[i, j] k_j; the 7th stage is the 5th-order solution
# (first same as last); E holds b - b* for the embedded 4th-order error estimate.
_A = np.zeros((7, 7))
_A[1, :1] = [1 / 5]
_A[2, :2] = [3 / 40, 9 / 40]
_A[3, :3] = [44 / 45, -56 / 15, 32 / 9]
_A[4, :4] = [19372 / 6561, -25360 / 2187, 64448 / 6561, -212 / 729]
_A[5, :5] = [9017 / 3168, -355 / 33, 46732 / 5247, 49 / 176, -5103 / 18656]
_A[6, :6] = [35 / 384, 0.0, 500 / 1113, 125 / 192, -2187 / 6784, 11 / 84]
_E = np.array([71 / 57600, 0.0, -71 / 16695, 71 / 1920, -17253 / 339200, 22 / 525, -1 / 40])
# dense output of fourth order (Hairer, Norsett & Wanner, II.6; their dopri5 contd5)
_D = np.array([-12715105075 / 11282082432, 0.0, 87487479700 / 32700410799,
               -10690763975 / 1880347072, 701980252875 / 199316789632,
               -1453857185 / 822651844, 69997945 / 29380423])
# record columns (widths in _Plan): t q qd qdd hand hand_vel gamma act l_ce v_ce l_mtu f_mtu tau
_FIELDS = ("t", "q", "qd", "qdd", "hand", "hand_vel", "gamma", "act", "l_ce", "v_ce", "l_mtu",
           "f_mtu", "tau")


@dataclass(frozen=True)
class SimOptions:
    """Episode settings. Every field is a keyword of :func:`simulate` (and is recorded).

    Attributes:
        rtol: relative tolerance of the step-size control (``DEFAULT_RTOL``, 1e-7, chosen by
            the convergence study of docs/simulation.md); absolute scales are 1 rad, 10 rad/s, 1
            and 0.1 l_CEopt.
        timestep: the largest integration step [s]; None: ``DEFAULT_MAX_STEP`` (20 ms). The
            recorded value (``Trajectory.meta``) is always the step used.
        sample_dt: interval of the recorded samples [s]; samples inside a step come from the
            integrator's fourth-order dense output, each with its own evaluation of the
            muscles and of MuJoCo's forward dynamics.
        time_cap: free-duration episodes that have not settled by then end "not_settled" [s].
        settle_speed: rest threshold on the tangential hand speed [m/s] (PAPER.md: 1e-4).
        settle_hold: the speed must stay below the threshold this long to count as rest [s];
            it keeps a momentary zero of the speed (a reversal) from ending the movement.
        start_window: if the hand never exceeds settle_speed within this time, the stimulation
            did not move the arm: the episode ends "ok" with settle time 0 [s].
        muscle_forces: False leaves the tendons without force (the muscle states still evolve):
            for tests of the passive skeleton.
    """

    rtol: float = DEFAULT_RTOL
    timestep: float | None = None
    sample_dt: float = 0.002
    time_cap: float = 5.0
    settle_speed: float = 1e-4
    settle_hold: float = 0.02
    start_window: float = 0.5
    muscle_forces: bool = True

    def as_dict(self) -> dict:
        return asdict(self)


def check_stimulation(model: ArmModel, u) -> np.ndarray:
    """u as a float array of shape (..., n_muscles) in [0, 1]; ValueError otherwise."""
    arr = np.asarray(u, dtype=float)
    n = model.n_muscles
    if arr.ndim == 0 or arr.shape[-1] != n:
        raise ValueError(f"u must have {n} entries (one per muscle: "
                         f"{', '.join(model.muscle_names)}), got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError("u must be finite (got NaN or inf)")
    if np.any(arr < 0.0) or np.any(arr > 1.0):
        raise ValueError(f"u must lie in [0, 1], got values in [{arr.min():g}, {arr.max():g}]")
    return arr


# ---------------------------------------------------------------------------------------------
# Compiled kernels, shared by the single-episode loop and the batch
# ---------------------------------------------------------------------------------------------

_njit = numba.njit(cache=True, error_model="numpy")


@_njit
def _sampling(ist):
    """Whether the evaluation about to run is at a sample time, and that sample's row."""
    if ist[_ST_NEVAL] == 0:
        return True, 0
    if ist[_ST_MODE] == 1:
        return True, ist[_ST_SAMPLE] + 1
    return False, 0


@_njit
def _muscles(P, u, ys, scratch, tid, aid, cols, ten_len, ten_vel, ten_j, jidx, sens, ctrl, rec,
             ist, iopt):
    """Evaluate every muscle at the stage state ys and write ctrl = -F_MTU.

    ys = (q0, q1, qd0, qd1, gamma..., l_ce...). scratch[0] receives v_CE per muscle. At a
    sample time the sample row (all but t and qdd) is written; a trial state that leaves the
    physical range is flagged in ist[_ST_FAIL] (the step is then retried smaller).
    """
    n = P.shape[0]
    nt = ten_len.shape[0]
    sample, row = _sampling(ist)
    tau0 = 0.0
    tau1 = 0.0
    for j in range(n):
        p = P[j]
        gamma = ys[4 + j]
        l_ce = ys[4 + n + j]
        l_mtu = ten_len[tid[j]]
        v_mtu = ten_vel[tid[j]]
        lam = l_ce / p[L_CEOPT]
        if not (math.isfinite(l_ce) and math.isfinite(gamma) and math.isfinite(l_mtu)
                and math.isfinite(v_mtu)):
            ist[_ST_FAIL] = _NONFINITE
        elif not (0.0 < l_ce < l_mtu and lam <= HATZE_LAMBDA_MAX) and ist[_ST_FAIL] == 0:
            ist[_ST_FAIL] = _NONPHYSICAL
        a = _hatze(gamma, lam, p)
        v_ce, f_ce, f_pee, f_see, f_sde, ecc = _mtu(l_ce, l_mtu, v_mtu, a, p)
        f = f_see + f_sde
        if not (math.isfinite(f) and math.isfinite(v_ce)):
            ist[_ST_FAIL] = _NONFINITE
        scratch[0, j] = v_ce
        ctrl[aid[j]] = -f if iopt[_IO_FORCES] else 0.0
        if sample:
            t = tid[j]  # net joint torques -J^T F from the sparse tendon Jacobian
            adr = jidx[t]
            for c in range(jidx[nt + t]):
                if jidx[2 * nt + adr + c] == 0:
                    tau0 -= ten_j[adr + c] * f
                else:
                    tau1 -= ten_j[adr + c] * f
            rec[row, cols[6] + j] = gamma
            rec[row, cols[7] + j] = a
            rec[row, cols[8] + j] = l_ce
            rec[row, cols[9] + j] = v_ce
            rec[row, cols[10] + j] = l_mtu
            rec[row, cols[11] + j] = f
    for i in range(4):
        if not math.isfinite(ys[i]):
            ist[_ST_FAIL] = _NONFINITE
    # MuJoCo's acceleration stage sets every control to 0 when one is NaN or beyond mjMAXVAL
    # (mj_fwdActuation), and prints "Nan, Inf or huge value in CTRL ... The simulation is
    # unstable" once per MjData. In practice that is a trial stage whose muscle state is
    # non-finite (flagged above), which the step then rejects; doing the same here gives the
    # same qacc, bit for bit, without the alarming message in every study's log.
    for i in range(ctrl.shape[0]):
        if not abs(ctrl[i]) <= _MJ_MAXVAL:
            ctrl[:] = 0.0
            break
    if sample:
        hp = iopt[_IO_HP]
        hv = iopt[_IO_HV]
        for i in range(2):
            rec[row, cols[1] + i] = ys[i]
            rec[row, cols[2] + i] = ys[2 + i]
        rec[row, cols[4]] = sens[hp]
        rec[row, cols[4] + 1] = sens[hp + 2]
        rec[row, cols[5]] = sens[hv]
        rec[row, cols[5] + 1] = sens[hv + 2]
        rec[row, cols[12]] = tau0
        rec[row, cols[12] + 1] = tau1


@_njit
def _terminate(row, speed, thr, ist, iopt):
    """Termination rule at a sample row: sets ist[_ST_STATUS] and returns True when over."""
    if iopt[_IO_FIXED] >= 0:  # fixed duration: stop at the last sample row
        if row >= iopt[_IO_FIXED]:
            ist[_ST_STATUS] = _OK
            return True
        return False
    if ist[_ST_STARTED] == 0:
        if speed > thr:
            ist[_ST_STARTED] = 1
        elif row >= iopt[_IO_WINDOW]:  # the stimulation never moved the arm
            ist[_ST_STATUS] = _OK
            ist[_ST_SETTLE_ROW] = 0
            return True
    elif speed < thr:
        ist[_ST_BELOW] += 1
        if ist[_ST_BELOW] >= iopt[_IO_HOLD]:
            ist[_ST_STATUS] = _OK
            ist[_ST_SETTLE_ROW] = row - ist[_ST_BELOW] + 1
            return True
    else:
        ist[_ST_BELOW] = 0
    if row >= iopt[_IO_CAP]:
        ist[_ST_STATUS] = _NOT_SETTLED
        return True
    return False


@_njit
def _derivative(P, u, ys, scratch, qacc, k):
    """k = y' at the stage state: (qd, qacc, m (u - gamma), v_CE)."""
    n = P.shape[0]
    for i in range(2):
        k[i] = ys[2 + i]
        k[2 + i] = qacc[i]
    for j in range(n):
        k[4 + j] = P[j, M_ACT] * (u[j] - ys[4 + j])
        k[4 + n + j] = scratch[0, j]


@_njit
def _error_norm(P, y0, y1, K, h, rtol):
    """RMS of the embedded error estimate, scaled by rtol * (scale + |y|) per component."""
    n = P.shape[0]
    nx = y0.shape[0]
    acc = 0.0
    for i in range(nx):
        e = 0.0
        for s in range(7):
            e += _E[s] * K[s, i]
        e *= h
        if i < 2:
            scale = 1.0
        elif i < 4:
            scale = 10.0
        elif i < 4 + n:
            scale = 1.0
        else:
            scale = 0.1 * P[i - 4 - n, L_CEOPT]
        sc = rtol * (scale + max(abs(y0[i]), abs(y1[i])))
        acc += (e / sc) ** 2
    return math.sqrt(acc / nx)


@_njit
def _stage_state(y0, K, h, s, ys):
    """ys = y0 + h sum_j A[s, j] K[j], the state of stage s."""
    for i in range(y0.shape[0]):
        acc = 0.0
        for j in range(s):
            acc += _A[s, j] * K[j, i]
        ys[i] = y0[i] + h * acc


@_njit
def _dense(y0, K, h, theta, ys):
    """ys = the step's fourth-order interpolant at t0 + theta h (K[7] holds its end state)."""
    t1 = 1.0 - theta
    for i in range(y0.shape[0]):
        diff = K[7, i] - y0[i]
        c3 = h * K[0, i] - diff
        c4 = diff - h * K[6, i] - c3
        c5 = 0.0
        for j in range(7):
            c5 += _D[j] * K[j, i]
        c5 *= h
        ys[i] = y0[i] + theta * (diff + t1 * (c3 + theta * (c4 + t1 * c5)))


@_njit
def _to_mujoco(ys, qpos, qvel):
    for i in range(2):
        qpos[i] = ys[i]
        qvel[i] = ys[2 + i]


@_njit
def _next_evaluation(y0, ys, K, qpos, qvel, ist, fst, fopt):
    """After an accepted step (or a sample): interpolate the next sample inside the step, or
    start the next step from the step's end state (first same as last)."""
    t0 = fst[_FS_T0]
    h = fst[_FS_H]
    r = ist[_ST_SAMPLE] + 1
    t_r = r * fopt[_FO_SDT]
    if t_r <= (t0 + h) * (1.0 + 1e-12):
        ist[_ST_MODE] = 1
        _dense(y0, K, h, min(1.0, (t_r - t0) / h), ys)
    else:
        ist[_ST_MODE] = 0
        for i in range(y0.shape[0]):
            y0[i] = K[7, i]
            K[0, i] = K[6, i]
        fst[_FS_T0] = t0 + h
        fst[_FS_H] = fst[_FS_HNEXT]
        ist[_ST_STAGE] = 1
        _stage_state(y0, K, fst[_FS_H], 1, ys)
    _to_mujoco(ys, qpos, qvel)


@_njit
def _finish_sample(row, failed, qacc, cols, rec, ist, iopt, fopt):
    """The evaluated sample row: its time and qdd, the row count, then the failure rule (a
    trial state that left the physical range, ``failed``) and the termination rule. Returns
    True when the episode ends at this row."""
    rec[row, cols[0]] = row * fopt[_FO_SDT]
    rec[row, cols[3]] = qacc[0]
    rec[row, cols[3] + 1] = qacc[1]
    ist[_ST_ROWS] = row + 1
    ist[_ST_SAMPLE] = row
    if failed != 0:
        ist[_ST_STATUS] = failed
        return True
    hv = cols[5]
    return _terminate(row, math.hypot(rec[row, hv], rec[row, hv + 1]), fopt[_FO_THR], ist, iopt)


@_njit
def _after(P, u, y0, ys, K, scratch, qacc, qpos, qvel, cols, rec, ist, fst, iopt, fopt):
    """Use the evaluation just made; set up the next one (writes ys and MuJoCo's qpos/qvel).

    K rows 0-6 hold the stage derivatives of the current step, row 7 its accepted end state
    while the samples inside it are interpolated. Returns True when the episode is over.
    """
    sample, row = _sampling(ist)
    s = ist[_ST_STAGE]
    ist[_ST_NEVAL] += 1
    failed = ist[_ST_FAIL]
    ist[_ST_FAIL] = 0
    if sample:  # a state on the trajectory: finish its row and apply the termination rule
        if _finish_sample(row, failed, qacc, cols, rec, ist, iopt, fopt):
            return True
        if ist[_ST_NEVAL] > 1:
            _next_evaluation(y0, ys, K, qpos, qvel, ist, fst, fopt)
            return False
        # the initial state: its derivative is the first stage of the first step
        _derivative(P, u, ys, scratch, qacc, K[0])
        for i in range(y0.shape[0]):
            y0[i] = ys[i]
        fst[_FS_H] = min(fopt[_FO_HMAX], 1e-3)
        ist[_ST_STAGE] = 1
    elif s < 6:
        _derivative(P, u, ys, scratch, qacc, K[s])
        if failed != 0:  # a trial stage left the physical range: retry with a smaller step
            return _reject(0.25, y0, ys, K, qpos, qvel, ist, fst, fopt)
        ist[_ST_STAGE] = s + 1
    else:
        _derivative(P, u, ys, scratch, qacc, K[6])
        h = fst[_FS_H]
        err = _error_norm(P, y0, ys, K, h, fopt[_FO_RTOL])
        if failed != 0 or not math.isfinite(err):
            return _reject(0.25, y0, ys, K, qpos, qvel, ist, fst, fopt)
        if err > 1.0:
            return _reject(max(0.1, 0.9 * err ** -0.2), y0, ys, K, qpos, qvel, ist, fst, fopt)
        ist[_ST_NACC] += 1
        for i in range(y0.shape[0]):
            K[7, i] = ys[i]
        factor = 5.0 if err < 1e-10 else min(5.0, 0.9 * err ** -0.2)
        fst[_FS_HNEXT] = min(h * factor, fopt[_FO_HMAX])
        _next_evaluation(y0, ys, K, qpos, qvel, ist, fst, fopt)
        return False
    _stage_state(y0, K, fst[_FS_H], ist[_ST_STAGE], ys)
    _to_mujoco(ys, qpos, qvel)
    return False


@_njit
def _reject(factor, y0, ys, K, qpos, qvel, ist, fst, fopt):
    """Retry the step from y0 with the step scaled by factor (K[0] stays valid)."""
    ist[_ST_NREJ] += 1
    h = fst[_FS_H] * factor
    if h < fopt[_FO_HMIN]:
        ist[_ST_STATUS] = _NONFINITE  # the step size collapsed: a genuinely singular state
        return True
    fst[_FS_H] = min(h, fopt[_FO_HMAX])
    ist[_ST_STAGE] = 1
    _stage_state(y0, K, fst[_FS_H], 1, ys)
    _to_mujoco(ys, qpos, qvel)
    return False


# MuJoCo's C functions as numba external symbols (_mjc.py): called without the interpreter, and
# a kernel taking them needs no typing of ctypes arguments on each call from Python (~0.6 ms)
_x_pos, _x_vel, _x_spos, _x_svel, _x_skip = _mjc.EXTERNAL
_njit_nogil = numba.njit(cache=True, error_model="numpy", nogil=True)


@_njit_nogil
def _evaluate(mp, dp, sample, P, u, ys, scratch, tid, aid, cols, ten_len, ten_vel, ten_j, jidx,
              sens, ctrl, rec, ist, iopt):
    """One evaluation at the state in MuJoCo's qpos/qvel (= ys): the position and velocity
    stages (and the sensors at a sample), the muscle kernel (ctrl = -F_MTU; a sample's row of
    rec), then the acceleration stage (qacc)."""
    _x_pos(mp, dp)
    _x_vel(mp, dp)
    if sample:
        _x_spos(mp, dp)
        _x_svel(mp, dp)
    _muscles(P, u, ys, scratch, tid, aid, cols, ten_len, ten_vel, ten_j, jidx, sens, ctrl, rec,
             ist, iopt)
    _x_skip(mp, dp, _VEL, 1)


@_njit_nogil
def _run_episode(mp, dp, max_evals, P, u, y0, ys, K, scratch, tid, aid, cols, ten_len, ten_vel,
                 ten_j, jidx, sens, qpos, qvel, qacc, ctrl, rec, ist, fst, iopt, fopt):
    """One whole episode in compiled code; MuJoCo is called through its C API."""
    for _ in range(max_evals):
        _evaluate(mp, dp, _sampling(ist)[0], P, u, ys, scratch, tid, aid, cols, ten_len,
                  ten_vel, ten_j, jidx, sens, ctrl, rec, ist, iopt)
        if _after(P, u, y0, ys, K, scratch, qacc, qpos, qvel, cols, rec, ist, fst, iopt, fopt):
            return
    ist[_ST_STATUS] = _NONFINITE  # evaluation budget exhausted (cannot happen below the cap)


# The pipelined episode (simulate(threads=2)): the integrator above, with the evaluations of the
# sample states (rows >= 1) moved to a second thread. Neither result feeds the integrator, so
# the main thread only writes each sample's state and step counters to S/SC; the worker thread
# evaluates the rows in order with its own MjData (the same MuJoCo calls and the same _muscles)
# and applies the termination and sample-failure rules. nogil: both run while the other does.


@_njit_nogil
def _integrate(mp, dp, max_evals, P, u, y0, ys, K, scratch, tid, aid, cols, ten_len, ten_vel,
               ten_j, jidx, sens, qpos, qvel, qacc, ctrl, rec, ist, fst, iopt, fopt, S, SC,
               row_stop, stop):
    """_run_episode's loop, each sample row >= 1 written out instead of evaluated.

    A sample row r gets S[r] = its state and SC[r] = (accepted steps, rejected steps,
    evaluations) as _run_episode counts them once that sample is evaluated; the counters and
    ist[_ST_ROWS]/[_ST_SAMPLE] advance as if it had not ended the episode. The initial state
    (row 0) is evaluated here as in _run_episode, termination rule included. Returns False
    after row ``row_stop`` (or a later one) or when ``stop[0]`` is set (the worker ended the
    episode), True when the integration is over: the last row written (its evaluation always
    ends the episode), or an integrator failure / the budget (ist[_ST_STATUS] set).
    """
    last = iopt[_IO_FIXED] if iopt[_IO_FIXED] >= 0 else iopt[_IO_CAP]
    while ist[_ST_NEVAL] < max_evals:
        sample, row = _sampling(ist)
        if sample and ist[_ST_NEVAL] > 0:
            for i in range(ys.shape[0]):
                S[row, i] = ys[i]
            ist[_ST_NEVAL] += 1
            ist[_ST_ROWS] = row + 1
            ist[_ST_SAMPLE] = row
            SC[row, 0] = ist[_ST_NACC]
            SC[row, 1] = ist[_ST_NREJ]
            SC[row, 2] = ist[_ST_NEVAL]
            if row >= last:
                return True
            _next_evaluation(y0, ys, K, qpos, qvel, ist, fst, fopt)
            if row >= row_stop or stop[0] != 0:
                return False
            continue
        _evaluate(mp, dp, sample, P, u, ys, scratch, tid, aid, cols, ten_len, ten_vel, ten_j,
                  jidx, sens, ctrl, rec, ist, iopt)
        if _after(P, u, y0, ys, K, scratch, qacc, qpos, qvel, cols, rec, ist, fst, iopt, fopt):
            return True
    ist[_ST_STATUS] = _NONFINITE  # evaluation budget exhausted, as in _run_episode
    return True


@_njit_nogil
def _evaluate_samples(mp, dp, P, u, S, lo, hi, scratch, tid, aid, cols, ten_len, ten_vel, ten_j,
                      jidx, sens, qpos, qvel, qacc, ctrl, rec, ist, iopt, fopt, stop):
    """Evaluate the sample rows lo..hi-1 of S in order, as _run_episode and _after do: the
    row of rec, then the failure and termination rules (ist: this thread's own). Returns True
    (and sets stop[0]) at the row that ends the episode."""
    for row in range(lo, hi):
        ys = S[row]
        _to_mujoco(ys, qpos, qvel)
        ist[_ST_MODE] = 1  # so that _sampling(ist) in _muscles gives (True, row)
        ist[_ST_NEVAL] = 1
        ist[_ST_SAMPLE] = row - 1
        _evaluate(mp, dp, True, P, u, ys, scratch, tid, aid, cols, ten_len, ten_vel, ten_j, jidx,
                  sens, ctrl, rec, ist, iopt)
        failed = ist[_ST_FAIL]
        ist[_ST_FAIL] = 0
        if _finish_sample(row, failed, qacc, cols, rec, ist, iopt, fopt):  # as _after does
            stop[0] = 1
            return True
    return False


@_njit
def _batch_muscles(active, P, U, YS, SCR, tid, aid, cols, ten_len, ten_vel, ten_j, jidx, sens,
                   ctrl, rec, ist, iopt):
    for i in range(active.shape[0]):
        e = active[i]
        _muscles(P, U[e], YS[e], SCR[e], tid, aid, cols, ten_len[e], ten_vel[e], ten_j[e], jidx,
                 sens[e], ctrl[e], rec[e], ist[e], iopt)


@_njit
def _batch_after(active, done, P, U, Y0, YS, K, SCR, qacc, qpos, qvel, cols, rec, ist, fst,
                 iopt, fopt):
    for i in range(active.shape[0]):
        e = active[i]
        done[i] = _after(P, U[e], Y0[e], YS[e], K[e], SCR[e], qacc[e], qpos[e], qvel[e], cols,
                         rec[e], ist[e], fst[e], iopt, fopt)


# ---------------------------------------------------------------------------------------------
# Python drivers
# ---------------------------------------------------------------------------------------------


def _positive(name: str, value) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not (
            value > 0 and math.isfinite(value)):
        raise ValueError(f"{name} must be a positive number, got {value!r}")
    return float(value)


class _Plan:
    """Everything fixed for a set of episodes: model copy, options, kernel constants."""

    def __init__(self, model: ArmModel, duration: float | None, opts: SimOptions):
        sample_dt = _positive("sample_dt", opts.sample_dt)
        h_max = (DEFAULT_MAX_STEP if opts.timestep is None
                 else _positive("timestep", opts.timestep))
        rtol = _positive("rtol", opts.rtol)
        for name in ("time_cap", "settle_hold", "start_window", "settle_speed"):
            _positive(name, getattr(opts, name))
        if duration is None:
            fixed = -1
            last_row = int(round(opts.time_cap / sample_dt))
        else:
            duration = _positive("duration (None: run until the hand is at rest)", duration)
            fixed = last_row = max(1, int(round(duration / sample_dt)))
        m = copy.copy(model.mj_model)
        # the constraint solver must not carry state between evaluations (a batch step would
        # update its warm start, a single-episode evaluation would not)
        m.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_WARMSTART)
        self.m = m
        self.model, self.opts, self.duration = model, opts, duration
        self.sample_dt, self.h_max = sample_dt, h_max
        self.n_rows = last_row + 1
        # generous budget: one evaluation per sample, 6 per accepted step, steps >= h_max / 2000
        self.max_evals = int(self.n_rows + 6 * 2000 * (last_row * sample_dt / h_max + 1) + 100)
        n = model.n_muscles
        widths = [1, 2, 2, 2, 2, 2, n, n, n, n, n, n, 2]
        self.cols = np.concatenate([[0], np.cumsum(widths)[:-1]]).astype(np.int64)
        self.slices = {f: slice(int(c), int(c) + w)
                       for f, c, w in zip(_FIELDS, self.cols, widths, strict=True)}
        self.ncols = int(sum(widths))
        self.nx = 4 + 2 * n
        self.P = np.ascontiguousarray(model.params.table)
        self.tid = np.ascontiguousarray(model.tendon_ids, dtype=np.int64)
        self.aid = np.ascontiguousarray(model.actuator_ids, dtype=np.int64)
        self.jidx = np.concatenate([m.ten_J_rowadr, m.ten_J_rownnz, m.ten_J_colind]
                                   ).astype(np.int64)
        hold = max(1, int(round(opts.settle_hold / sample_dt)))
        window = max(1, int(round(opts.start_window / sample_dt)))
        self.iopt = np.array([model.hand_pos_adr, model.hand_vel_adr, hold, fixed, window,
                              last_row, int(bool(opts.muscle_forces))], dtype=np.int64)
        self.fopt = np.array([sample_dt, opts.settle_speed, rtol, h_max, 1e-10], dtype=float)
        self.start = relaxed_start(model)

    def initial_state(self) -> np.ndarray:
        s = self.start
        return np.concatenate([s.q, np.zeros(2), s.gamma0, s.l_ce0]).astype(float)

    def trajectory(self, u: np.ndarray, rec: np.ndarray, ist: np.ndarray) -> Trajectory:
        rows = int(ist[_ST_ROWS])
        data = {f: rec[:rows, s].copy() for f, s in self.slices.items()}
        data["t"] = data["t"][:, 0]
        status = _STATUS[int(ist[_ST_STATUS])]
        settle = None
        if self.duration is None and status == STATUS_OK:
            settle = float(ist[_ST_SETTLE_ROW] * self.sample_dt)
        meta = self.opts.as_dict()
        meta["sample_dt"], meta["timestep"] = self.sample_dt, self.h_max
        meta["steps"] = int(ist[_ST_NACC])
        meta["rejected_steps"] = int(ist[_ST_NREJ])
        meta["evaluations"] = int(ist[_ST_NEVAL])
        return Trajectory(
            **data, u=u.copy(), status=status, settle_time=settle, u0=self.start.u0.copy(),
            dt=self.h_max, sample_dt=self.sample_dt, muscle_names=self.model.muscle_names,
            joint_names=self.model.joint_names, duration=self.duration, meta=meta)

    def buffers(self, B: int):
        """Per-episode working arrays for B episodes (leading axis)."""
        ys = np.repeat(self.initial_state()[None], B, axis=0)
        return dict(Y0=np.zeros_like(ys), YS=ys, K=np.zeros((B, 8, self.nx)),
                    SCR=np.zeros((B, 1, self.model.n_muscles)),
                    rec=np.zeros((B, self.n_rows, self.ncols)),
                    ist=np.zeros((B, _NIST), dtype=np.int64), fst=np.zeros((B, 3)))


def _plan(model, duration, rtol, timestep, sample_dt, time_cap, settle_speed, settle_hold,
          start_window, muscle_forces) -> _Plan:
    return _Plan(model, duration, SimOptions(
        rtol=rtol, timestep=timestep, sample_dt=sample_dt, time_cap=time_cap,
        settle_speed=settle_speed, settle_hold=settle_hold, start_window=start_window,
        muscle_forces=muscle_forces))


def simulate(
    model: ArmModel,
    u: Sequence[float] | np.ndarray,
    duration: float | None = None,
    *,
    rtol: float = DEFAULT_RTOL,
    timestep: float | None = None,
    sample_dt: float = 0.002,
    time_cap: float = 5.0,
    settle_speed: float = 1e-4,
    settle_hold: float = 0.02,
    start_window: float = 0.5,
    muscle_forces: bool = True,
    threads: int | None = None,
) -> Trajectory:
    """Simulate one episode: u steps from the relaxed start's u0 at t = 0 and is held.

    Args:
        model: from :func:`arm26.load_model`.
        u: stimulation, one value in [0, 1] per muscle (MJCF tendon order).
        duration: None to run until the hand is at rest (speed below ``settle_speed`` for
            ``settle_hold``) or ``time_cap``; a number of seconds for a fixed duration.
        rtol, timestep, sample_dt, time_cap, settle_speed, settle_hold, start_window,
            muscle_forces: see :class:`SimOptions`.
        threads: 1 runs the episode in one compiled call on this thread; 2 pipelines it over
            two threads (the integrator here, the evaluations of the recorded samples and the
            termination rule on a second thread, docs/simulation.md). The result is the same
            bit for bit, so it is not recorded. None: ``DEFAULT_THREADS`` (2 when this
            process may use at least two CPUs, else 1).

    Returns:
        The :class:`Trajectory`; its ``status`` is "ok" unless the episode failed or did not
        settle. Failures never raise.

    Raises:
        ValueError: bad u (shape, NaN, outside [0, 1]) or bad options.
    """
    u = check_stimulation(model, u)
    if u.ndim != 1:
        raise ValueError(f"simulate takes one stimulation of shape ({model.n_muscles},); "
                         "use simulate_batch for several")
    if threads is None:
        threads = DEFAULT_THREADS
    if isinstance(threads, bool) or threads not in (1, 2):
        raise ValueError(f"threads must be 1 or 2 (or None: DEFAULT_THREADS), got {threads!r}")
    plan = _plan(model, duration, rtol, timestep, sample_dt, time_cap, settle_speed,
                 settle_hold, start_window, muscle_forces)
    if threads == 2 and plan.n_rows > PIPELINE_MIN_ROWS:
        return _simulate_pipelined(plan, u, PIPELINE_CHUNK)
    m = plan.m
    d = mujoco.MjData(m)
    buf = {k: v[0] for k, v in plan.buffers(1).items()}
    d.qpos[:] = buf["YS"][:2]
    d.qvel[:] = buf["YS"][2:4]
    _run_episode(m._address, d._address, plan.max_evals, plan.P, u,
                 buf["Y0"], buf["YS"], buf["K"], buf["SCR"], plan.tid, plan.aid, plan.cols,
                 d.ten_length, d.ten_velocity, d.ten_J, plan.jidx, d.sensordata, d.qpos, d.qvel,
                 d.qacc, d.ctrl, buf["rec"], buf["ist"], buf["fst"], plan.iopt, plan.fopt)
    return plan.trajectory(u, buf["rec"], buf["ist"])


def _cpus() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # not on Linux
        return os.cpu_count() or 1


#: :func:`simulate`'s ``threads`` when not given: 2 (pipelined) when this process may use two
#: or more CPUs. A process that runs beside others of its own kind (``run --jobs``, ``paper
#: --jobs``: one per core) sets 1 here, since two threads each would only contend.
DEFAULT_THREADS = 2 if _cpus() >= 2 else 1
#: :func:`simulate_batch`'s ``nthread`` when not given: 0, all CPUs (``run --jobs`` and ``paper
#: --jobs`` worker processes set 1, like DEFAULT_THREADS).
DEFAULT_BATCH_THREADS = 0
#: Sample rows per hand-off of the pipelined episode (docs/simulation.md: the measurement).
PIPELINE_CHUNK = 64
#: Episodes of at most this many sample rows (fixed duration or time cap) are not pipelined:
#: a chunk or two leave nothing to overlap.
PIPELINE_MIN_ROWS = 64


class _Worker:
    """A thread that runs one job at a time (the sample side of pipelined episodes).

    Starting a thread per episode costs about a millisecond on a busy 2-core machine (measured;
    an episode takes 10-200 ms), so one thread per process is kept and reused.
    """

    def __init__(self) -> None:
        self.busy = threading.Lock()
        self.jobs: queue.SimpleQueue = queue.SimpleQueue()
        threading.Thread(target=self._loop, name="arm26-simulate-samples", daemon=True).start()

    def _loop(self) -> None:
        while True:
            job, finished = self.jobs.get()
            try:
                job()
            finally:
                finished.set()

    def run(self, job) -> threading.Event:
        """Run job() on this thread if it is idle, else on a new one; the Event is set when
        job has returned."""
        finished = threading.Event()
        if self.busy.acquire(blocking=False):
            def release(job=job) -> None:
                try:
                    job()
                finally:
                    self.busy.release()
            self.jobs.put((release, finished))
        else:  # another thread's pipelined episode is using it
            def once() -> None:
                try:
                    job()
                finally:
                    finished.set()
            threading.Thread(target=once, name="arm26-simulate-samples", daemon=True).start()
        return finished


_WORKER: _Worker | None = None
_WORKER_LOCK = threading.Lock()


def _sample_worker() -> _Worker:
    global _WORKER
    with _WORKER_LOCK:
        if _WORKER is None:
            _WORKER = _Worker()
        return _WORKER


def _forget_worker() -> None:  # a forked child has none of its parent's threads
    global _WORKER, _WORKER_LOCK
    _WORKER, _WORKER_LOCK = None, threading.Lock()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_forget_worker)


def _simulate_pipelined(plan: _Plan, u: np.ndarray, chunk: int) -> Trajectory:
    """simulate(threads=2): the same episode, its sample rows evaluated on a second thread.

    This thread runs _integrate ``chunk`` sample rows at a time and passes each chunk's end
    to the worker, which evaluates the rows with its own MjData (warm start disabled: an
    evaluation depends on qpos, qvel and ctrl only) and decides termination and sample
    failures in row order; the integrator stops after its current chunk once the worker has
    ended the episode (stop[0]), and what it computed past the ending row is discarded.
    """
    m = plan.m
    d = mujoco.MjData(m)
    buf = {k: v[0] for k, v in plan.buffers(1).items()}
    d.qpos[:] = buf["YS"][:2]
    d.qvel[:] = buf["YS"][2:4]
    rec, ist = buf["rec"], buf["ist"]
    S = np.zeros((plan.n_rows, plan.nx))
    SC = np.zeros((plan.n_rows, 3), dtype=np.int64)
    stop = np.zeros(1, dtype=np.int64)
    wist = np.zeros(_NIST, dtype=np.int64)  # the worker's episode state
    todo: queue.SimpleQueue = queue.SimpleQueue()
    errors: list[BaseException] = []

    def work() -> None:  # its MjData is made here, while the first chunk is integrated
        try:
            dw = mujoco.MjData(m)
            wscr = np.zeros_like(buf["SCR"])
            lo = 1
            while (hi := todo.get()) is not None:
                if lo == 1:  # the termination rule's state after row 0 (done by the integrator)
                    wist[_ST_STARTED] = ist[_ST_STARTED]
                    wist[_ST_BELOW] = ist[_ST_BELOW]
                if hi > lo and _evaluate_samples(
                        m._address, dw._address, plan.P, u, S, lo, hi, wscr, plan.tid, plan.aid,
                        plan.cols, dw.ten_length, dw.ten_velocity, dw.ten_J, plan.jidx,
                        dw.sensordata, dw.qpos, dw.qvel, dw.qacc, dw.ctrl, rec, wist, plan.iopt,
                        plan.fopt, stop):
                    return
                lo = max(lo, hi)
        except BaseException as exc:  # pragma: no cover - re-raised below, never swallowed
            errors.append(exc)
            stop[0] = 1

    finished = _sample_worker().run(work)
    try:
        last = plan.n_rows - 1  # the fixed duration's or the time cap's row
        row_stop = min(chunk, max(1, last // 2))  # the first call also evaluates row 0
        while True:
            ended = _integrate(m._address, d._address, plan.max_evals, plan.P, u, buf["Y0"],
                               buf["YS"], buf["K"], buf["SCR"], plan.tid, plan.aid, plan.cols,
                               d.ten_length, d.ten_velocity, d.ten_J, plan.jidx, d.sensordata,
                               d.qpos, d.qvel, d.qacc, d.ctrl, rec, ist, buf["fst"], plan.iopt,
                               plan.fopt, S, SC, row_stop, stop)
            todo.put(int(ist[_ST_ROWS]))  # rows 1 .. ROWS-1 are written
            if ended or stop[0]:
                break
            row = int(ist[_ST_ROWS]) - 1
            # halve the chunks towards the last possible row: the worker's share of the last
            # chunk is time this thread waits
            row_stop = row + min(chunk, max(1, (last - row) // 2))
    finally:
        todo.put(None)
        finished.wait()
    if errors:  # pragma: no cover
        raise errors[0]
    if wist[_ST_STATUS] != _RUNNING:  # a sample ended it: the counters as at that sample
        r = int(wist[_ST_ROWS]) - 1
        ist[_ST_STATUS] = wist[_ST_STATUS]
        ist[_ST_SETTLE_ROW] = wist[_ST_SETTLE_ROW]
        ist[_ST_ROWS] = r + 1
        ist[_ST_NACC], ist[_ST_NREJ], ist[_ST_NEVAL] = SC[r]
    elif ist[_ST_STATUS] == _RUNNING:  # pragma: no cover - its last row always ends it
        raise RuntimeError("pipelined episode ended without a status")
    return plan.trajectory(u, rec, ist)


def simulate_batch(
    model: ArmModel,
    U: Sequence[Sequence[float]] | np.ndarray,
    duration: float | None = None,
    *,
    rtol: float = DEFAULT_RTOL,
    timestep: float | None = None,
    sample_dt: float = 0.002,
    time_cap: float = 5.0,
    settle_speed: float = 1e-4,
    settle_hold: float = 0.02,
    start_window: float = 0.5,
    muscle_forces: bool = True,
    nthread: int | None = None,
    stragglers: int = 8,
) -> list[Trajectory]:
    """Simulate several episodes in lockstep; the same trajectories as :func:`simulate`.

    ``U`` has shape (n_episodes, n_muscles). Episodes that end drop out of the lockstep. The
    adaptive step makes episodes need different numbers of evaluations, so once at most
    ``stragglers`` episodes are left, each is finished by the single-episode compiled loop from
    exactly where it stands (same kernels, same MuJoCo stages: bit-identical results) instead
    of paying a whole batch call per evaluation; ``stragglers=0`` keeps all in lockstep.
    ``nthread`` is passed to ``mujoco.batch.Batch`` (0: all CPUs; None:
    :data:`DEFAULT_BATCH_THREADS`); results do not depend on it. On a machine that is busy
    with other work (e.g. several runs in parallel) ``nthread=1`` is faster: the thread
    hand-off of short batch calls then costs more than it saves.
    """
    U = check_stimulation(model, U)
    if U.ndim != 2:
        raise ValueError(f"U must have shape (n_episodes, {model.n_muscles}), got {U.shape}")
    B = U.shape[0]
    if B == 0:
        return []
    plan = _plan(model, duration, rtol, timestep, sample_dt, time_cap, settle_speed,
                 settle_hold, start_window, muscle_forces)
    # the batch's step() only supplies qacc at the evaluated state (its own integration result
    # is overwritten), so it must be a single Euler substep, not MuJoCo's RK4
    m = copy.copy(plan.m)
    m.opt.integrator = mujoco.mjtIntegrator.mjINT_EULER
    nthread = DEFAULT_BATCH_THREADS if nthread is None else nthread
    b = mj_batch.Batch(m, nsim=B, nthread=nthread, persistent=True)
    b.reset(stage=int(mujoco.mjtStage.mjSTAGE_NONE))
    qpos, qvel, ctrl = b.bind("qpos"), b.bind("qvel"), b.bind("ctrl")
    ten_len, ten_vel, ten_j = b.bind("ten_length"), b.bind("ten_velocity"), b.bind("ten_J")
    sens, qacc = b.bind("sensordata"), b.bind("qacc")
    buf = plan.buffers(B)
    qpos[:] = buf["YS"][:, :2]
    qvel[:] = buf["YS"][:, 2:4]
    U = np.ascontiguousarray(U)
    rec, ist = buf["rec"], buf["ist"]
    active = np.arange(B, dtype=np.int32)
    done = np.zeros(B, dtype=np.bool_)
    none = int(mujoco.mjtStage.mjSTAGE_NONE)
    ids = None  # None: every simulation (mujoco.batch's fast path)
    for _ in range(plan.max_evals):
        if active.size <= stragglers:
            break
        try:
            b.forward(ids=ids, stage=_VEL)
            _batch_muscles(active, plan.P, U, buf["YS"], buf["SCR"], plan.tid, plan.aid,
                           plan.cols, ten_len, ten_vel, ten_j, plan.jidx, sens, ctrl, rec, ist,
                           plan.iopt)
            b.step(ids=ids, stage=none)
        except mj_batch.SimulationError as exc:  # MuJoCo failed on some: retry them smaller
            ist[exc.ids, _ST_FAIL] = _NONFINITE
        _batch_after(active, done, plan.P, U, buf["Y0"], buf["YS"], buf["K"], buf["SCR"], qacc,
                     qpos, qvel, plan.cols, rec, ist, buf["fst"], plan.iopt, plan.fopt)
        if done[:active.size].any():
            active = active[~done[:active.size]]
            ids = active
            if not active.size:
                break
    for e in active:  # the stragglers: continue each from its current state and stage
        d = mujoco.MjData(plan.m)
        d.qpos[:] = qpos[e]
        d.qvel[:] = qvel[e]
        _run_episode(plan.m._address, d._address, plan.max_evals, plan.P,
                     U[e], buf["Y0"][e], buf["YS"][e], buf["K"][e], buf["SCR"][e], plan.tid,
                     plan.aid, plan.cols, d.ten_length, d.ten_velocity, d.ten_J, plan.jidx,
                     d.sensordata, d.qpos, d.qvel, d.qacc, d.ctrl, rec[e], ist[e],
                     buf["fst"][e], plan.iopt, plan.fopt)
    return [plan.trajectory(U[e], rec[e], ist[e]) for e in range(B)]
