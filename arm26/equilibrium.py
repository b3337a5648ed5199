"""Static muscle states and the relaxed (minimum-stimulation) start of model_spec.md 3.6.

At a posture q with zero velocity, every muscle's CE length solves the static equilibrium of
spec 1.5 for its stimulation u_i with steady calcium (gamma_i = u_i), so its force is a
monotone function F_i(u_i). The relaxed start is the u0 in [u_lo, 1]^n that minimises sum(u0)
subject to the joint statics -J(q)^T F(u0) = G(q) (J = dl/dq, G the gravity torques), solved
with SLSQP from u = 0.01 (spec 3.6 [P]).

Results are cached per model content (SHA-256 of the MJCF) and settings; the cache holds
immutable results of a deterministic function, so call order never changes an answer.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np
from scipy.optimize import minimize

from .model import ArmModel
from .muscle import see_force, static_ce_length


@dataclass(frozen=True)
class StaticState:
    """Muscle and joint statics of one posture and stimulation (arrays per muscle / joint)."""

    q: np.ndarray
    u: np.ndarray
    l_mtu: np.ndarray
    l_ce: np.ndarray
    f_mtu: np.ndarray
    moment_arms: np.ndarray  # (n_muscles, n_joints), r = -dl/dq
    tau_muscle: np.ndarray  # -J^T F
    gravity: np.ndarray  # G(q): the torque the muscles must supply at rest
    l_ceopt: np.ndarray

    @property
    def residual(self) -> np.ndarray:
        """Net joint torque tau_muscle - G at rest [N m] (zero at an equilibrium)."""
        return self.tau_muscle - self.gravity

    @property
    def lam(self) -> np.ndarray:
        """Relative CE lengths l_CE / l_CEopt."""
        return self.l_ce / self.l_ceopt


def tendon_jacobian(m: mujoco.MjModel, d: mujoco.MjData) -> np.ndarray:
    """Dense (ntendon, nv) tendon Jacobian dl/dq from MuJoCo's sparse ``ten_J``."""
    out = np.zeros((m.ntendon, m.nv))
    for i in range(m.ntendon):
        a, n = m.ten_J_rowadr[i], m.ten_J_rownnz[i]
        out[i, m.ten_J_colind[a:a + n]] = d.ten_J[a:a + n]
    return out


def posture_geometry(model: ArmModel, q) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(l_MTU per muscle, moment arms (n_muscles, 2), gravity torques G (2,)) at rest at q."""
    m = model.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = np.asarray(q, dtype=float)
    d.qvel[:] = 0.0
    mujoco.mj_forward(m, d)
    jac = tendon_jacobian(m, d)[model.tendon_ids]
    return d.ten_length[model.tendon_ids].copy(), -jac, d.qfrc_bias.copy()


def static_state(model: ArmModel, q, u) -> StaticState:
    """Static CE lengths, forces and joint torques for stimulation u held at posture q."""
    u = np.asarray(u, dtype=float)
    l_mtu, arms, gravity = posture_geometry(model, q)
    l_ce = static_ce_length(l_mtu, u, model.params)
    f = see_force(l_mtu - l_ce, model.params)
    return StaticState(np.asarray(q, float), u, l_mtu, l_ce, f, arms, arms.T @ f, gravity,
                       model.params["l_CEopt"])


@dataclass(frozen=True)
class RelaxedStart:
    """The start state of every episode: posture, stimulation u0 and muscle states."""

    q: np.ndarray
    u0: np.ndarray
    gamma0: np.ndarray
    l_ce0: np.ndarray
    statics: StaticState
    success: bool
    message: str


_CACHE: dict[tuple, RelaxedStart] = {}


def relaxed_start(model: ArmModel, u_lo: float = 0.0, q=None, tol: float = 1e-10
                  ) -> RelaxedStart:
    """The minimum-sum stimulation u0 holding the arm still at q (default: its start posture).

    Raises:
        ValueError: if no stimulation in [u_lo, 1]^n balances gravity at q.
    """
    q = model.start_qpos if q is None else np.asarray(q, dtype=float)
    if not 0.0 <= u_lo < 1.0:
        raise ValueError(f"u_lo must lie in [0, 1), got {u_lo}")
    key = (model.sha256, float(u_lo), tuple(np.round(q, 15)), tol)
    if key not in _CACHE:
        _CACHE[key] = _solve(model, q, u_lo, tol)
    return _CACHE[key]


def _one_blas_thread():
    from threadpoolctl import threadpool_limits

    return threadpool_limits(limits=1, user_api="blas")


def _solve(model: ArmModel, q: np.ndarray, u_lo: float, tol: float) -> RelaxedStart:
    l_mtu, arms, gravity = posture_geometry(model, q)
    params = model.params
    scale = max(1.0, float(np.abs(gravity).max()))

    def torque_residual(u):
        l_ce = static_ce_length(l_mtu, u, params)
        return (arms.T @ see_force(l_mtu - l_ce, params) - gravity) / scale

    n = model.n_muscles
    # one BLAS thread: SLSQP's result differs in the last bits with OpenBLAS's thread count
    # (OPENBLAS_NUM_THREADS / OMP_NUM_THREADS), and every episode starts from it
    with _one_blas_thread():
        res = minimize(
            lambda u: float(np.sum(u)), np.full(n, max(0.01, u_lo)), jac=lambda u: np.ones(n),
            method="SLSQP", bounds=[(u_lo, 1.0)] * n,
            constraints=[{"type": "eq", "fun": torque_residual}],
            options={"ftol": 1e-14, "maxiter": 500},
        )
    u0 = np.clip(res.x, u_lo, 1.0)
    statics = static_state(model, q, u0)
    worst = float(np.abs(statics.residual).max())
    if worst > 1e-6 * scale:
        raise ValueError(
            f"no relaxed start found at q = {q} rad: the muscles cannot balance gravity "
            f"(residual {worst:.3g} N m; SLSQP: {res.message})")
    return RelaxedStart(q=q.copy(), u0=u0, gamma0=u0.copy(), l_ce0=statics.l_ce,
                        statics=statics, success=bool(res.success), message=str(res.message))
