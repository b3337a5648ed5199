"""The predictions the codec (codec.py) subtracts: hand, hand_vel and tau from q, qd, qdd; q
and qd by integrating qd and qdd.

hand and hand_vel are the arm's kinematics of q and qd; tau is, away from the joint limits, the
inverse dynamics of the two rigid segments, tau = M(q) qdd + c(q, qd) + g(q): the codec stores
the difference between a value's bits and its prediction's, a few units in the last place
instead of ~20 bits of noise. q and qd are predicted sample by sample from the previous value
and the derivative (:func:`integral_steps`); the solver's dense output leaves ~20 bits there.
The decoder must compute the same prediction bit for bit on any machine, so everything here
is IEEE-754 +, -, * one numpy operation at a time from constants stored in the message: no
libm sin/cos (they differ by an ulp between processors and libraries), no BLAS, no
reductions. sin and cos are a fixed range reduction and Taylor polynomials, within about 1
ulp of libm's.
"""

from __future__ import annotations

import math

import numpy as np

from ..model import ArmModel

_PIO2_HI = 1.57079632673412561417e+00     # first 33 bits of pi/2
_PIO2_LO = 6.07710050650619224932e-11     # pi/2 - _PIO2_HI
_TWO_OVER_PI = 6.36619772367581382433e-01
_SIN_C = tuple((-1.0) ** k / math.factorial(2 * k + 1) for k in range(1, 10))
_COS_C = tuple((-1.0) ** k / math.factorial(2 * k) for k in range(1, 10))
DYNAMICS_KEYS = ("J1", "J2", "K", "AB", "AxB", "Pw", "aPw", "Bw", "aBw")
#: Adams-Moulton (4th order) weights of f[i], f[i-1], f[i-2], f[i-3]; measured on the default
#: run against orders 2-6: the smallest residuals of q (from qd) and qd (from qdd).
AM4 = (9 / 24, 19 / 24, -5 / 24, 1 / 24)


@np.errstate(invalid="ignore", over="ignore")
def integral_steps(f: np.ndarray, h: float) -> np.ndarray:
    """The predicted increments y[i] - y[i-1] of the integral y of f (n, k): h times the AM4
    sum (f before row 0 taken as f[0]); 0 for row 0."""
    g = np.concatenate([f[:1]] * 3 + [f])
    acc = AM4[0] * g[3:]
    for j in range(1, 4):
        acc = acc + AM4[j] * g[3 - j:len(g) - j]
    out = h * acc
    out[:1] = 0.0
    return out


@np.errstate(invalid="ignore", over="ignore")
def sincos(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """sin and cos of x to ~1 ulp, the same bits on every IEEE-754 machine."""
    k = np.rint(x * _TWO_OVER_PI)
    k = np.where(np.abs(k) < 2.0 ** 20, k, 0.0)            # also maps NaN/inf to 0
    r = (x - k * _PIO2_HI) - k * _PIO2_LO
    r2 = r * r
    ps, pc = np.full_like(r, _SIN_C[-1]), np.full_like(r, _COS_C[-1])
    for cs, cc in zip(_SIN_C[-2::-1], _COS_C[-2::-1], strict=True):     # Horner
        ps, pc = ps * r2 + cs, pc * r2 + cc
    s = r + (r * r2) * ps
    co = 1.0 + r2 * pc
    quad = k.astype(np.int64) & 3
    sin = np.where(quad == 0, s, np.where(quad == 1, co, np.where(quad == 2, -s, -co)))
    cos = np.where(quad == 0, co, np.where(quad == 1, -s, np.where(quad == 2, -co, s)))
    return sin, cos


def constants(model: ArmModel) -> dict | None:
    """The geometry and inertia the predictions need, at the reference posture qpos0 (world
    frame), or None when the model is not two hinges in a chain about one shared axis.

    Kinematics: joint ``axis``, ``shoulder`` and ``elbow`` anchors, ``hand`` site. Dynamics,
    with a the axis, v' the part of v normal to a, C = (com1 - shoulder)', A = (elbow -
    shoulder)', B = (com2 - elbow)', I_k segment k's inertia about a through its centre of
    mass, m_k its mass, w = gravity x a: J1 = m1|C|^2 + I1 + m2|A|^2, J2 = m2|B|^2 + I2,
    K = m2, AB = A.B, AxB = A.(a x B), Pw = P.w, aPw = (a x P).w with P = m1 C + m2 A,
    Bw = m2 B.w, aBw = m2 (a x B).w.
    """
    import mujoco

    m = model.mj_model
    hinge = int(mujoco.mjtJoint.mjJNT_HINGE)
    if (m.nv != 2 or m.njnt != 2 or m.nbody != 3 or [int(x) for x in m.jnt_type] != [hinge] * 2
            or [int(x) for x in m.jnt_bodyid] != [1, 2]
            or [int(x) for x in m.body_parentid] != [0, 0, 1]):
        return None
    d = mujoco.MjData(m)
    d.qpos[:] = m.qpos0
    mujoco.mj_kinematics(m, d)
    a = np.array(d.xaxis[0], dtype=float)
    if not np.allclose(d.xaxis[1], a, rtol=0.0, atol=1e-12):
        return None

    def perp(v):
        return v - np.dot(a, v) * a

    def inertia(b: int) -> float:
        r = d.ximat[b].reshape(3, 3)
        return float(a @ (r @ np.diag(m.body_inertia[b]) @ r.T) @ a)

    s, e = d.xanchor[0].copy(), d.xanchor[1].copy()
    C, A, B = perp(d.xipos[1] - s), perp(e - s), perp(d.xipos[2] - e)
    m1, m2 = float(m.body_mass[1]), float(m.body_mass[2])
    gravity = np.zeros(3) if m.opt.disableflags & int(mujoco.mjtDisableBit.mjDSBL_GRAVITY) \
        else np.array(m.opt.gravity, dtype=float)
    w = np.cross(gravity, a)
    P = m1 * C + m2 * A
    aB = np.cross(a, B)
    dyn = {"J1": m1 * (C @ C) + inertia(1) + m2 * (A @ A), "J2": m2 * (B @ B) + inertia(2),
           "K": m2, "AB": A @ B, "AxB": A @ aB, "Pw": P @ w, "aPw": np.cross(a, P) @ w,
           "Bw": m2 * (B @ w), "aBw": m2 * (aB @ w)}
    return {"axis": [float(x) for x in a], "shoulder": [float(x) for x in s],
            "elbow": [float(x) for x in e],
            "hand": [float(x) for x in d.site_xpos[model.hand_site_id]],
            "qref": [float(x) for x in m.qpos0[:2]], **{k: float(v) for k, v in dyn.items()}}


def _rotate(axis, v, sin, cos) -> list[np.ndarray]:
    """Rodrigues: the constant 3-vector v turned about the unit axis by the angles (n,)."""
    ax, ay, az = axis
    vx, vy, vz = v
    cx, cy, cz = ay * vz - az * vy, az * vx - ax * vz, ax * vy - ay * vx     # axis x v
    dot = ax * vx + ay * vy + az * vz
    one_c = 1.0 - cos
    return [vx * cos + cx * sin + (ax * dot) * one_c,
            vy * cos + cy * sin + (ay * dot) * one_c,
            vz * cos + cz * sin + (az * dot) * one_c]


@np.errstate(invalid="ignore", over="ignore")
def predict(c: dict, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray) -> dict[str, np.ndarray]:
    """Predicted hand, hand_vel (x, z) and tau, each (n, 2), from q, qd, qdd (n, 2); non-finite
    predictions are 0 (the bits of a NaN that arithmetic makes differ between processors)."""
    th0 = q[:, 0] - c["qref"][0]
    th2 = q[:, 1] - c["qref"][1]
    n = q.shape[0]
    s, co = sincos(np.concatenate([th0, th0 + th2, th2]))
    (s0, c0), (s1, c1), (s2, c2) = ((s[k * n:(k + 1) * n], co[k * n:(k + 1) * n])
                                    for k in range(3))
    axis = c["axis"]
    ps, pe, ph = (np.array(c[k], dtype=float) for k in ("shoulder", "elbow", "hand"))
    ra = _rotate(axis, [float(x) for x in pe - ps], s0, c0)        # elbow - shoulder
    rb = _rotate(axis, [float(x) for x in ph - pe], s1, c1)        # hand - elbow
    hand = np.stack([(float(ps[k]) + ra[k]) + rb[k] for k in (0, 2)], axis=1)
    w0, w1 = qd[:, 0], qd[:, 0] + qd[:, 1]
    ax, ay, az = axis
    cross = {0: lambda r, w: (ay * r[2] - az * r[1]) * w,             # (w axis) x r
             2: lambda r, w: (ax * r[1] - ay * r[0]) * w}
    vel = np.stack([cross[k](ra, w0) + cross[k](rb, w1) for k in (0, 2)], axis=1)
    J1, J2, K, AB, AxB, Pw, aPw, Bw, aBw = (float(c[k]) for k in DYNAMICS_KEYS)
    KD = K * (AB * c2 + AxB * s2)                # K a.(R(th2) B): the coupling inertia
    KDp = K * (AxB * c2 - AB * s2)               # its derivative by th2
    M12 = J2 + KD
    M11 = (J1 + J2) + (KD + KD)
    v1, v2 = qd[:, 0], qd[:, 1]
    a1, a2 = qdd[:, 0], qdd[:, 1]
    g2 = -(Bw * c1 + aBw * s1)
    g1 = -(Pw * c0 + aPw * s0) + g2
    t1 = ((M11 * a1 + M12 * a2) + KDp * (v2 * ((v1 + v1) + v2))) + g1
    t2 = ((M12 * a1 + J2 * a2) - KDp * (v1 * v1)) + g2
    out = {"hand": hand, "hand_vel": vel, "tau": np.stack([t1, t2], axis=1)}
    return {k: np.where(np.isfinite(v), v, 0.0) for k, v in out.items()}
