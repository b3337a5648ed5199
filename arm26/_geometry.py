"""The arm's position-dependent statics in compiled code, read off the compiled mjModel.

For the rest-posture solver (arm26.rest), which needs at each joint configuration q:

* the muscle tendon lengths l(q) and the tendon Jacobian J = dl/dq (moment arms) of spatial
  tendons through sites, cylinders and spheres (with or without side sites, pulleys) and of fixed
  tendons;
* the gravity torques G(q) (MuJoCo's bias force at zero velocity) and the joint springs;
* the hand site's position and its translational Jacobian.

The algorithms are those MuJoCo uses (mj_kinematics for the kinematic tree of hinge and slide
joints, mju_wrap's 2-D circle wrap, the spatial-tendon loop of mj_tendon that builds the
Jacobian from the straight segments between points on different bodies, mj_rne at zero
velocity, mj_passive's joint springs), written anew for numba after MuJoCo's source and
documentation so that the values agree with MuJoCo's to rounding (tests/test_geometry.py:
<= 1e-12 relative on random postures of both packaged models, and mju_wrap itself on random
wraps). One evaluation costs about a microsecond, a few times less than mj_kinematics +
mj_comPos + mj_tendon + mj_rne + mj_passive + mj_jacSite through MuJoCo's C API.

:func:`geometry_model` decides once per model whether everything the statics need is covered;
when not (a feature listed in its ``reason``), arm26.rest keeps calling MuJoCo's own functions.
Covered: a kinematic tree of hinge and slide joints (any number per body; mocap bodies at their
model pose), spatial tendons of sites, sphere / cylinder wraps whose side site (if any) sits on
the geom's body outside the geom, and pulleys; fixed tendons, linear joint springs, gravity.
Not covered (the MuJoCo path): inside wraps (a side site within its geom: MuJoCo 4 solves
them otherwise than MuJoCo 3's published algorithm, ~1e-7 apart, and its source was not at hand)
and side sites on another body than their geom (they could move inside it), wrapping chains
(consecutive geoms) and spools (MuJoCo 4), tendon springs, nonlinear (polynomial) springs,
gravity compensation, fluid forces, plugins, sleeping.

The side-site rule is MuJoCo 4's (changelog 4.0.0, "Changed the semantics of sidesite"): the
wrap is the shortest path homotopic to the polyline end -> side site -> end in the plane
without the disk; MuJoCo 3's half-plane test differs near lift-off. arm26 requires
mujoco >= 4 (pyproject.toml), and tests/test_geometry.py checks the rule against the loaded
library's own mju_wrap.

Everything the kernels take comes packed into three flat arrays (ints with a header of sizes and
offsets, model floats, work space) that the kernels index directly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numba
import numpy as np

__all__ = ["Geometry", "geometry_model", "evaluate", "wrap"]

_njit = numba.njit(cache=True, error_model="numpy")
# small kernels that take tuples or arrays, inlined into their callers at numba's level: a call
# through numba's convention passes every array as a struct and counts references to those
# taken out of tuples, which cost the solver about a tenth of its time
_inline = numba.njit(cache=True, error_model="numpy", inline="always")

_MINVAL = 1e-15  # MuJoCo's mjMINVAL
_JNT_SLIDE, _JNT_HINGE = int(mujoco.mjtJoint.mjJNT_SLIDE), int(mujoco.mjtJoint.mjJNT_HINGE)
_WRAP_JOINT = int(mujoco.mjtWrap.mjWRAP_JOINT)
_WRAP_PULLEY = int(mujoco.mjtWrap.mjWRAP_PULLEY)
_WRAP_SITE = int(mujoco.mjtWrap.mjWRAP_SITE)
_WRAP_SPHERE = int(mujoco.mjtWrap.mjWRAP_SPHERE)
_WRAP_CYLINDER = int(mujoco.mjtWrap.mjWRAP_CYLINDER)

# The header of the int array gi: sizes, the hand site, then the offsets of every array in gi,
# gf (model floats) and gw (work). Kernels index the flat arrays directly (no views: creating
# array views in numba costs tens of nanoseconds each, more than the arithmetic here).
_SIZES = ("nb", "nj", "nq", "nv", "ns", "ng", "nw", "nt", "hand", "nks", "nkg", "nst")
_INT_ARRAYS = ("parent", "jntadr", "jntnum", "jtype", "qadr", "dadr", "moves", "site_body",
               "geom_body", "wtype", "wobj", "wside", "tadr", "tnum", "ksite", "kgeom",
               "stepdofs")
_FLOAT_ARRAYS = ("bpos", "bquat", "bipos", "bmass", "jaxis", "jpos", "qpos0", "stiff",
                 "qspring", "spos", "gpos", "gquat", "grad", "wprm", "grav")
_WORK_ARRAYS = ("xpos", "xquat", "xmat", "xanchor", "xaxis", "sxpos", "gxpos", "gxmat", "subm",
                "submx", "qlast", "steplen", "stepJ")
_NB, _NJ, _NQ, _NV, _NS, _NG, _NW, _NT, _HAND, _NKS, _NKG, _NST = range(len(_SIZES))
_I0 = len(_SIZES)
_F0 = _I0 + len(_INT_ARRAYS)
_O0 = _F0 + len(_FLOAT_ARRAYS)
_HEADER = _O0 + len(_WORK_ARRAYS)
(_I_PARENT, _I_JNTADR, _I_JNTNUM, _I_JTYPE, _I_QADR, _I_DADR, _I_MOVES, _I_SBODY, _I_GBODY,
 _I_WTYPE, _I_WOBJ, _I_WSIDE, _I_TADR, _I_TNUM, _I_KSITE, _I_KGEOM, _I_STEPDOFS) = range(_I0, _F0)
(_F_BPOS, _F_BQUAT, _F_BIPOS, _F_BMASS, _F_JAXIS, _F_JPOS, _F_QPOS0, _F_STIFF, _F_QSPRING,
 _F_SPOS, _F_GPOS, _F_GQUAT, _F_GRAD, _F_WPRM, _F_GRAV) = range(_F0, _O0)
(_O_XPOS, _O_XQUAT, _O_XMAT, _O_XANCHOR, _O_XAXIS, _O_SXPOS, _O_GXPOS, _O_GXMAT, _O_SUBM,
 _O_SUBMX, _O_QLAST, _O_STEPLEN, _O_STEPJ) = range(_O0, _HEADER)


@dataclass(frozen=True)
class Geometry:
    """A model's statics in the packed form of the kernels, or why it is not supported.

    Attributes:
        supported: the compiled geometry covers the model (else ``reason`` says what not).
        reason: empty, or the first unsupported feature found.
        gi, gf, gw: int, float and work arrays of the kernels (empty when unsupported);
            gw is scratch space, one per concurrent user.
    """

    supported: bool
    reason: str
    gi: np.ndarray
    gf: np.ndarray
    gw: np.ndarray

    @property
    def n_tendons(self) -> int:
        return int(self.gi[_NT]) if self.supported else 0


def _unsupported(m: mujoco.MjModel, tendon_ids) -> str:
    """The first feature of m the compiled statics do not cover ('' if none)."""
    dis, enb = int(m.opt.disableflags), int(m.opt.enableflags)
    if enb & int(mujoco.mjtEnableBit.mjENBL_SLEEP):
        return "sleeping (mjENBL_SLEEP)"
    if m.nplugin:
        return "plugins"
    if m.nq != m.nv:
        return "ball or free joints"
    for j in range(m.njnt):
        if int(m.jnt_type[j]) not in (_JNT_SLIDE, _JNT_HINGE):
            return f"joint {j} is neither hinge nor slide"
    springs_on = not (dis & int(mujoco.mjtDisableBit.mjDSBL_SPRING))
    passive_on = not (dis & int(mujoco.mjtDisableBit.mjDSBL_SPRING)
                      and dis & int(mujoco.mjtDisableBit.mjDSBL_DAMPER))
    if springs_on and np.any(m.jnt_stiffnesspoly != 0):
        return "nonlinear joint springs (stiffnesspoly)"
    if springs_on and (np.any(m.tendon_stiffness != 0) or np.any(m.tendon_stiffnesspoly != 0)):
        return "tendon springs"
    gravity_on = not (dis & int(mujoco.mjtDisableBit.mjDSBL_GRAVITY))
    if passive_on and gravity_on and np.any(m.body_gravcomp != 0) and np.any(m.opt.gravity):
        return "gravity compensation"
    if passive_on and (m.opt.density != 0 or m.opt.viscosity != 0):
        return "fluid forces (density / viscosity)"
    for t in tendon_ids:
        adr, num = int(m.tendon_adr[t]), int(m.tendon_num[t])
        for w in range(adr, adr + num):
            ty = int(m.wrap_type[w])
            if ty not in (_WRAP_JOINT, _WRAP_PULLEY, _WRAP_SITE, _WRAP_SPHERE, _WRAP_CYLINDER):
                return f"tendon {t}: wrap type {ty} (e.g. spool)"
            if ty in (_WRAP_SPHERE, _WRAP_CYLINDER):
                g = int(m.wrap_objid[w])
                gt = int(m.geom_type[g])
                want = (int(mujoco.mjtGeom.mjGEOM_SPHERE) if ty == _WRAP_SPHERE
                        else int(mujoco.mjtGeom.mjGEOM_CYLINDER))
                if gt != want:
                    return f"tendon {t}: wrap geom {g} of type {gt}"
                if w + 1 < adr + num and int(m.wrap_type[w + 1]) in (_WRAP_SPHERE, _WRAP_CYLINDER):
                    return f"tendon {t}: a wrapping chain (consecutive geoms)"
                side = int(round(m.wrap_prm[w]))
                if side >= 0:
                    # inside wraps are not covered: a side site must stay outside its geom,
                    # which is sure only on the geom's own body
                    if int(m.site_bodyid[side]) != int(m.geom_bodyid[g]):
                        return (f"tendon {t}: side site {side} not on the body of its wrap "
                                f"geom {g} (it could move inside the geom)")
                    R = np.zeros(9)
                    mujoco.mju_quat2Mat(R, m.geom_quat[g])
                    local = R.reshape(3, 3).T @ (m.site_pos[side] - m.geom_pos[g])
                    if np.linalg.norm(local) < m.geom_size[g, 0]:
                        return f"tendon {t}: side site {side} inside its wrap geom (inside wrap)"
    return ""


def geometry_model(m: mujoco.MjModel, tendon_ids, hand_site: int) -> Geometry:
    """Pack m's kinematic tree, sites, wrapping geoms and the tendons ``tendon_ids`` (in that
    order: the rows of l and J) for the kernels, or say why the model is not covered."""
    tendon_ids = [int(t) for t in tendon_ids]
    reason = _unsupported(m, tendon_ids)
    if reason:
        e = np.zeros(0)
        return Geometry(False, reason, np.zeros(0, np.int64), e, e)
    nb, nj, nq, nv = m.nbody, m.njnt, m.nq, m.nv
    ns, ng = m.nsite, m.ngeom
    # the tendons' wrap objects, concatenated in the order of tendon_ids
    wt, wo, wside, wprm, tadr, tnum = [], [], [], [], [], []
    for t in tendon_ids:
        adr, num = int(m.tendon_adr[t]), int(m.tendon_num[t])
        tadr.append(len(wt))
        tnum.append(num)
        for w in range(adr, adr + num):
            wt.append(int(m.wrap_type[w]))
            wo.append(int(m.wrap_objid[w]))
            wprm.append(float(m.wrap_prm[w]))
            wside.append(int(round(m.wrap_prm[w])) if int(m.wrap_type[w]) in
                         (_WRAP_SPHERE, _WRAP_CYLINDER) else -1)
    # moves[b, v]: dof v moves body b (v belongs to b or one of its ancestors)
    moves = np.zeros((nb, nv), np.int64)
    for b in range(1, nb):
        a = b
        while a > 0:
            for j in range(m.body_jntadr[a], m.body_jntadr[a] + m.body_jntnum[a]):
                moves[b, m.jnt_dofadr[j]] = 1
            a = m.body_parentid[a]
    dis = int(m.opt.disableflags)
    gravity = (np.zeros(3) if dis & int(mujoco.mjtDisableBit.mjDSBL_GRAVITY)
               else np.asarray(m.opt.gravity, float))
    springs_on = not (dis & int(mujoco.mjtDisableBit.mjDSBL_SPRING))
    stiffness = np.asarray(m.jnt_stiffness, float) * (1.0 if springs_on else 0.0)
    # the sites and wrap geoms the statics read; those on bodies no dof moves (the world, and
    # mocap bodies at their model pose: the rest solver's private MjData never moves them) are
    # MuJoCo's own values at qpos0, set once in the work array; the others are recomputed
    sites = sorted({int(hand_site)} | {o for o, ty in zip(wo, wt, strict=True)
                                      if ty == _WRAP_SITE}
                   | {sd for sd in wside if sd >= 0})
    geoms = sorted({o for o, ty in zip(wo, wt, strict=True)
                    if ty in (_WRAP_SPHERE, _WRAP_CYLINDER)})
    moving = moves.any(axis=1)
    ksite = [i for i in sites if moving[m.site_bodyid[i]]]
    kgeom = [g for g in geoms if moving[m.geom_bodyid[g]]]
    # the steps of the spatial tendons' paths (a straight segment site -> site, or a wrap
    # site -> geom -> site) in the order the kernel takes them, and the dofs that move any body
    # a step involves: an evaluation at a q that differs from the last one in one dof only
    # recomputes the steps (and bodies) that dof moves (_statics_mode)
    stepdofs = []
    for t in range(len(tendon_ids)):
        a, num = tadr[t], tnum[t]
        if wt[a] == _WRAP_JOINT:
            continue
        j = 0
        while j < num - 1:
            if _WRAP_PULLEY in (wt[a + j], wt[a + j + 1]):
                j += 1
                continue
            bodies = [m.site_bodyid[wo[a + j]]]
            if wt[a + j + 1] in (_WRAP_SPHERE, _WRAP_CYLINDER):
                bodies += [m.geom_bodyid[wo[a + j + 1]], m.site_bodyid[wo[a + j + 2]]]
                if wside[a + j + 1] >= 0:
                    bodies.append(m.site_bodyid[wside[a + j + 1]])
                j += 2
            else:
                bodies.append(m.site_bodyid[wo[a + j + 1]])
                j += 1
            stepdofs.append(moves[bodies].any(axis=0))
    stepdofs = np.asarray(stepdofs, np.int64).reshape(-1, nv)
    nst = len(stepdofs)
    ints = [m.body_parentid, m.body_jntadr, m.body_jntnum, m.jnt_type, m.jnt_qposadr,
            m.jnt_dofadr, moves.ravel(), m.site_bodyid, m.geom_bodyid, wt, wo, wside, tadr, tnum,
            ksite, kgeom, stepdofs.ravel()]
    floats = [m.body_pos, m.body_quat, m.body_ipos, m.body_mass, m.jnt_axis, m.jnt_pos,
              m.qpos0, stiffness, m.qpos_spring, m.site_pos, m.geom_pos, m.geom_quat,
              m.geom_size[:, 0], wprm, gravity]
    work = [3 * nb, 4 * nb, 9 * nb, 3 * nj, 3 * nj, 3 * ns, 3 * ng, 9 * ng, nb, 3 * nb, nq, nst,
            nst * nv]
    header = np.zeros(_HEADER, np.int64)
    header[:_I0] = [nb, nj, nq, nv, ns, ng, len(wt), len(tendon_ids), int(hand_site),
                    len(ksite), len(kgeom), nst]
    ints = [np.asarray(a, np.int64).ravel() for a in ints]
    floats = [np.asarray(a, np.float64).ravel() for a in floats]
    header[_I0:_F0] = _HEADER + np.concatenate([[0], np.cumsum([len(a) for a in ints])[:-1]])
    header[_F0:_O0] = np.concatenate([[0], np.cumsum([len(a) for a in floats])[:-1]])
    header[_O0:_HEADER] = np.concatenate([[0], np.cumsum(work)[:-1]])
    gi = np.concatenate([header, *ints])
    gf = np.concatenate(floats)
    gw = np.zeros(int(np.sum(work)))
    d = mujoco.MjData(m)
    mujoco.mj_kinematics(m, d)
    o = header[_O0:_HEADER]
    gw[o[5]:o[5] + 3 * ns] = d.site_xpos.ravel()
    gw[o[6]:o[6] + 3 * ng] = d.geom_xpos.ravel()
    gw[o[7]:o[7] + 9 * ng] = d.geom_xmat.ravel()
    gw[o[10]:o[10] + nq] = np.nan  # no last evaluation yet
    return Geometry(True, "", gi, gf, gw)


# ---------------------------------------------------------------------------------------------
# Small vector algebra (quaternions w, x, y, z as MuJoCo stores them)
# ---------------------------------------------------------------------------------------------


@_inline
def _qmul(a0, a1, a2, a3, b0, b1, b2, b3):
    return (a0 * b0 - a1 * b1 - a2 * b2 - a3 * b3,
            a0 * b1 + a1 * b0 + a2 * b3 - a3 * b2,
            a0 * b2 - a1 * b3 + a2 * b0 + a3 * b1,
            a0 * b3 + a1 * b2 - a2 * b1 + a3 * b0)


@_inline
def _qrot(q0, q1, q2, q3, v0, v1, v2):
    """Rotate v by the unit quaternion q: v + 2 w (u x v) + 2 u x (u x v), u = (q1, q2, q3)."""
    c0 = q2 * v2 - q3 * v1
    c1 = q3 * v0 - q1 * v2
    c2 = q1 * v1 - q2 * v0
    d0 = q2 * c2 - q3 * c1
    d1 = q3 * c0 - q1 * c2
    d2 = q1 * c1 - q2 * c0
    return (v0 + 2.0 * (q0 * c0 + d0), v1 + 2.0 * (q0 * c1 + d1), v2 + 2.0 * (q0 * c2 + d2))


@_inline
def _qnormalize(q0, q1, q2, q3):
    n = math.sqrt(q0 * q0 + q1 * q1 + q2 * q2 + q3 * q3)
    if n < _MINVAL:
        return 1.0, 0.0, 0.0, 0.0
    if abs(n - 1.0) > _MINVAL:
        return q0 / n, q1 / n, q2 / n, q3 / n
    return q0, q1, q2, q3


@_inline
def _quat2mat(q0, q1, q2, q3, out, o):
    """The rotation matrix of q, row-major into out[o:o + 9]."""
    q00, q01, q02, q03 = q0 * q0, q0 * q1, q0 * q2, q0 * q3
    q11, q12, q13 = q1 * q1, q1 * q2, q1 * q3
    q22, q23, q33 = q2 * q2, q2 * q3, q3 * q3
    out[o + 0] = q00 + q11 - q22 - q33
    out[o + 4] = q00 - q11 + q22 - q33
    out[o + 8] = q00 - q11 - q22 + q33
    out[o + 1] = 2.0 * (q12 - q03)
    out[o + 2] = 2.0 * (q13 + q02)
    out[o + 3] = 2.0 * (q12 + q03)
    out[o + 5] = 2.0 * (q23 - q01)
    out[o + 6] = 2.0 * (q13 - q02)
    out[o + 7] = 2.0 * (q23 + q01)


@_inline
def _frame_point(gw, b, gi, p, po, out, oo):
    """out[oo:oo + 3] = xpos[b] + xmat[b] p[po:po + 3] (a point fixed in body b)."""
    xp = gi[_O_XPOS] + 3 * b
    xm = gi[_O_XMAT] + 9 * b
    p0, p1, p2 = p[po], p[po + 1], p[po + 2]
    for a in range(3):
        out[oo + a] = gw[xp + a] + (gw[xm + 3 * a] * p0 + gw[xm + 3 * a + 1] * p1
                                    + gw[xm + 3 * a + 2] * p2)


# ---------------------------------------------------------------------------------------------
# Kinematics (MuJoCo's mj_kinematics for hinge and slide joints)
# ---------------------------------------------------------------------------------------------


@_njit
def _kinematics(gi, gf, gw, q, k):
    """Body frames, joint anchors and axes, and the moving sites' positions and wrap geoms'
    frames at qpos = q: all of them (k = -1), or those that dof k moves (k >= 0; the others
    hold their values from the last evaluation, at a q equal to this one but in q[k])."""
    nb, nv, o_mv = gi[_NB], gi[_NV], gi[_I_MOVES]
    o_par, o_ja, o_jn, o_jt, o_qa = (gi[_I_PARENT], gi[_I_JNTADR], gi[_I_JNTNUM], gi[_I_JTYPE],
                                     gi[_I_QADR])
    o_bp, o_bq, o_ax, o_jp, o_q0 = (gi[_F_BPOS], gi[_F_BQUAT], gi[_F_JAXIS], gi[_F_JPOS],
                                    gi[_F_QPOS0])
    o_xp, o_xq, o_xm, o_an, o_xa = (gi[_O_XPOS], gi[_O_XQUAT], gi[_O_XMAT], gi[_O_XANCHOR],
                                    gi[_O_XAXIS])
    for a in range(3):
        gw[o_xp + a] = 0.0
    gw[o_xq] = 1.0
    gw[o_xq + 1] = gw[o_xq + 2] = gw[o_xq + 3] = 0.0
    _quat2mat(1.0, 0.0, 0.0, 0.0, gw, o_xm)
    for b in range(1, nb):
        if k >= 0 and gi[o_mv + b * nv + k] == 0:
            continue
        pid = gi[o_par + b]
        bp = o_bp + 3 * b
        bq = o_bq + 4 * b
        if pid > 0:
            m = o_xm + 9 * pid
            x = o_xp + 3 * pid
            p0 = gw[x] + (gw[m] * gf[bp] + gw[m + 1] * gf[bp + 1] + gw[m + 2] * gf[bp + 2])
            p1 = gw[x + 1] + (gw[m + 3] * gf[bp] + gw[m + 4] * gf[bp + 1]
                              + gw[m + 5] * gf[bp + 2])
            p2 = gw[x + 2] + (gw[m + 6] * gf[bp] + gw[m + 7] * gf[bp + 1]
                              + gw[m + 8] * gf[bp + 2])
            xq = o_xq + 4 * pid
            w0, w1, w2, w3 = _qmul(gw[xq], gw[xq + 1], gw[xq + 2], gw[xq + 3],
                                   gf[bq], gf[bq + 1], gf[bq + 2], gf[bq + 3])
        else:
            p0, p1, p2 = gf[bp], gf[bp + 1], gf[bp + 2]
            w0, w1, w2, w3 = gf[bq], gf[bq + 1], gf[bq + 2], gf[bq + 3]
        ja = gi[o_ja + b]
        for j in range(ja, ja + gi[o_jn + b]):
            a = o_ax + 3 * j
            jp = o_jp + 3 * j
            ax0, ax1, ax2 = _qrot(w0, w1, w2, w3, gf[a], gf[a + 1], gf[a + 2])
            an0, an1, an2 = _qrot(w0, w1, w2, w3, gf[jp], gf[jp + 1], gf[jp + 2])
            an0 += p0
            an1 += p1
            an2 += p2
            qa = gi[o_qa + j]
            x = q[qa] - gf[o_q0 + qa]
            if gi[o_jt + j] == _JNT_SLIDE:
                p0 += ax0 * x
                p1 += ax1 * x
                p2 += ax2 * x
            else:
                s = math.sin(0.5 * x)
                w0, w1, w2, w3 = _qmul(w0, w1, w2, w3, math.cos(0.5 * x), gf[a] * s,
                                       gf[a + 1] * s, gf[a + 2] * s)
                v0, v1, v2 = _qrot(w0, w1, w2, w3, gf[jp], gf[jp + 1], gf[jp + 2])
                p0 = an0 - v0
                p1 = an1 - v1
                p2 = an2 - v2
            gw[o_an + 3 * j], gw[o_an + 3 * j + 1], gw[o_an + 3 * j + 2] = an0, an1, an2
            gw[o_xa + 3 * j], gw[o_xa + 3 * j + 1], gw[o_xa + 3 * j + 2] = ax0, ax1, ax2
        w0, w1, w2, w3 = _qnormalize(w0, w1, w2, w3)
        xq = o_xq + 4 * b
        gw[xq], gw[xq + 1], gw[xq + 2], gw[xq + 3] = w0, w1, w2, w3
        gw[o_xp + 3 * b], gw[o_xp + 3 * b + 1], gw[o_xp + 3 * b + 2] = p0, p1, p2
        _quat2mat(w0, w1, w2, w3, gw, o_xm + 9 * b)
    o_sb, o_sp, o_sx, o_ks = gi[_I_SBODY], gi[_F_SPOS], gi[_O_SXPOS], gi[_I_KSITE]
    for kk in range(gi[_NKS]):
        i = gi[o_ks + kk]
        b = gi[o_sb + i]
        if k < 0 or gi[o_mv + b * nv + k]:
            _frame_point(gw, b, gi, gf, o_sp + 3 * i, gw, o_sx + 3 * i)
    o_gb, o_gp, o_gq, o_gx, o_gm = (gi[_I_GBODY], gi[_F_GPOS], gi[_F_GQUAT], gi[_O_GXPOS],
                                    gi[_O_GXMAT])
    o_kg = gi[_I_KGEOM]
    for kk in range(gi[_NKG]):
        g = gi[o_kg + kk]
        b = gi[o_gb + g]
        if k >= 0 and gi[o_mv + b * nv + k] == 0:
            continue
        _frame_point(gw, b, gi, gf, o_gp + 3 * g, gw, o_gx + 3 * g)
        xq = o_xq + 4 * b
        gq = o_gq + 4 * g
        w0, w1, w2, w3 = _qmul(gw[xq], gw[xq + 1], gw[xq + 2], gw[xq + 3],
                               gf[gq], gf[gq + 1], gf[gq + 2], gf[gq + 3])
        _quat2mat(w0, w1, w2, w3, gw, o_gm + 9 * g)  # as mj_local2Global: not renormalised


# ---------------------------------------------------------------------------------------------
# Tendon wrapping (MuJoCo >= 4.0's mju_wrap for side sites outside the geom)
# ---------------------------------------------------------------------------------------------


@_inline
def _angle(ax, ay, bx, by):
    """Signed angle from a to b (2-D, as seen from the origin), in [-pi, pi]."""
    return math.atan2(ax * by - ay * bx, ax * bx + ay * by)


@_inline
def _wrap_circle(x0, y0, x1, y1, has_side, sx, sy, radius):
    """Wrap of the 2-D path (x0, y0) -> (x1, y1) around the circle of the given radius at the
    origin -> (arc length or -1 for no wrap, tangent point 0 (x, y), tangent point 1 (x, y)).

    The path is the shortest one homotopic, in the plane without the disk, to the polyline
    p0 -> side -> p1 (MuJoCo >= 4.0's side-site rule), or, without a side site, to the straight
    segment: it has the polyline's winding angle about the centre, which differs from the
    straight segment's by 0 or +-2 pi. Winding like the segment, the path is straight unless
    the segment cuts the disk; otherwise it wraps, counterclockwise for a positive winding."""
    sq0 = x0 * x0 + y0 * y0
    sq1 = x1 * x1 + y1 * y1
    sqr = radius * radius
    if sq0 < sqr or sq1 < sqr or radius < _MINVAL:
        return -1.0, 0.0, 0.0, 0.0, 0.0
    dx = x1 - x0
    dy = y1 - y0
    dd = dx * dx + dy * dy
    if dd < _MINVAL:
        return -1.0, 0.0, 0.0, 0.0, 0.0
    # the winding of the polyline differs from the segment's by 2 pi k, where k is the winding
    # number of the closed triangle p0 -> side -> p1 -> p0 about the centre: +-1 (its
    # orientation) if the triangle contains the centre, else 0
    c01 = x0 * y1 - y0 * x1
    turns = 0
    if has_side:
        c0s = x0 * sy - y0 * sx
        cs1 = sx * y1 - sy * x1
        if c0s > 0.0 and cs1 > 0.0 and -c01 > 0.0:
            turns = 1
        elif c0s < 0.0 and cs1 < 0.0 and -c01 < 0.0:
            turns = -1
    if turns == 0:
        # winding like the segment: no wrap if the segment clears the disk (its nearest point
        # to the centre is an end point, or the line's distance from the centre, |p0 x d| /
        # |d|, is at least the radius)
        t = -(dx * x0 + dy * y0)
        if t <= 0.0 or t >= dd:
            return -1.0, 0.0, 0.0, 0.0, 0.0
        cr = x0 * dy - y0 * dx
        if cr * cr >= sqr * dd:
            return -1.0, 0.0, 0.0, 0.0, 0.0
        ccw = c01 > 0.0
    else:
        ccw = turns > 0
    # tangent points: from each end, the one that starts the wrap in that sense
    sg = -1.0 if ccw else 1.0
    r0 = math.sqrt(sq0 - sqr)
    r1 = math.sqrt(sq1 - sqr)
    i0 = 1.0 / sq0
    i1 = 1.0 / sq1
    t0x = (x0 * sqr + sg * radius * y0 * r0) * i0
    t0y = (y0 * sqr - sg * radius * x0 * r0) * i0
    t1x = (x1 * sqr - sg * radius * y1 * r1) * i1
    t1y = (y1 * sqr + sg * radius * x1 * r1) * i1
    arc = _angle(t0x, t0y, t1x, t1y)
    if ccw and arc < 0.0:
        arc += 2.0 * math.pi
    elif not ccw and arc > 0.0:
        arc -= 2.0 * math.pi
    return radius * abs(arc), t0x, t0y, t1x, t1y


@_inline
def _in_frame(gw, ox, ogp, ogm):
    """The point at gw[ox:ox + 3] in the frame of the geom at (gw[ogp:ogp + 3], row-major
    gw[ogm:ogm + 9]): gmat^T (x - gpos)."""
    u0 = gw[ox + 0] - gw[ogp + 0]
    u1 = gw[ox + 1] - gw[ogp + 1]
    u2 = gw[ox + 2] - gw[ogp + 2]
    return (u0 * gw[ogm + 0] + u1 * gw[ogm + 3] + u2 * gw[ogm + 6],
            u0 * gw[ogm + 1] + u1 * gw[ogm + 4] + u2 * gw[ogm + 7],
            u0 * gw[ogm + 2] + u1 * gw[ogm + 5] + u2 * gw[ogm + 8])


@_inline
def _to_world(gw, ogp, ogm, c0, c1, c2):
    """The point c of the geom's frame in the world: gpos + gmat c (the inverse of
    _in_frame)."""
    return (gw[ogp + 0] + gw[ogm + 0] * c0 + gw[ogm + 1] * c1 + gw[ogm + 2] * c2,
            gw[ogp + 1] + gw[ogm + 3] * c0 + gw[ogm + 4] * c1 + gw[ogm + 5] * c2,
            gw[ogp + 2] + gw[ogm + 6] * c0 + gw[ogm + 7] * c1 + gw[ogm + 8] * c2)


@_njit
def _wrap(gw, ox0, ox1, ogp, ogm, radius, cylinder, has_side, oside):
    """Wrap of the straight path x0 -> x1 around a sphere / cylinder with frame (gpos, gmat)
    and the side site at side (if has_side), all read from gw at the offsets given (gmat
    row-major) -> (wrapped length or -1, the two tangent points in the world (6 scalars)). A
    side site must be outside the geom (inside wraps are the MuJoCo path's: geometry_model)."""
    # end points in the geom's frame
    a0, a1, a2 = _in_frame(gw, ox0, ogp, ogm)
    b0, b1, b2 = _in_frame(gw, ox1, ogp, ogm)
    sqa = a0 * a0 + a1 * a1 + a2 * a2
    sqb = b0 * b0 + b1 * b1 + b2 * b2
    nil = (-1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    if sqa < _MINVAL * _MINVAL or sqb < _MINVAL * _MINVAL:
        return nil  # an end point at the centre
    # the 2-D wrapping frame (e, f): the cylinder's cross-section, or for a sphere the plane
    # through its centre and both end points, e along the first one
    if cylinder:
        e0, e1, e2 = 1.0, 0.0, 0.0
        f0, f1, f2 = 0.0, 1.0, 0.0
    else:
        na = math.sqrt(sqa)
        e0, e1, e2 = a0 / na, a1 / na, a2 / na
        n0 = a1 * b2 - a2 * b1
        n1 = a2 * b0 - a0 * b2
        n2 = a0 * b1 - a1 * b0
        nn = math.sqrt(n0 * n0 + n1 * n1 + n2 * n2)
        if nn < _MINVAL:
            # end points on one line through the centre: any plane containing it
            h0, h1, h2 = 1.0, 1.0, 1.0
            if abs(e1) > abs(e0) and abs(e1) > abs(e2):
                h1 = 0.0
            elif abs(e2) > abs(e0) and abs(e2) > abs(e1):
                h2 = 0.0
            else:
                h0 = 0.0
            n0 = e1 * h2 - e2 * h1
            n1 = e2 * h0 - e0 * h2
            n2 = e0 * h1 - e1 * h0
            nn = math.sqrt(n0 * n0 + n1 * n1 + n2 * n2)
        n0, n1, n2 = n0 / nn, n1 / nn, n2 / nn
        f0 = n1 * e2 - n2 * e1
        f1 = n2 * e0 - n0 * e2
        f2 = n0 * e1 - n1 * e0
        nf = math.sqrt(f0 * f0 + f1 * f1 + f2 * f2)
        f0, f1, f2 = f0 / nf, f1 / nf, f2 / nf
    sx = sy = 0.0
    if has_side:
        s0, s1, s2 = _in_frame(gw, oside, ogp, ogm)
        # only the direction of the side site in the plane matters (MuJoCo projects it onto
        # the circle; the side tests below are invariant to its distance)
        sx = s0 * e0 + s1 * e1 + s2 * e2
        sy = s0 * f0 + s1 * f1 + s2 * f2
        if sx * sx + sy * sy < _MINVAL * _MINVAL:
            sx, sy = radius, 0.0
    wlen, t0x, t0y, t1x, t1y = _wrap_circle(
        a0 * e0 + a1 * e1 + a2 * e2, a0 * f0 + a1 * f1 + a2 * f2,
        b0 * e0 + b1 * e1 + b2 * e2, b0 * f0 + b1 * f1 + b2 * f2, has_side, sx, sy, radius)
    if wlen < 0.0:
        return nil
    # tangent points back in 3-D (geom frame)
    c0 = e0 * t0x + f0 * t0y
    c1 = e1 * t0x + f1 * t0y
    c2 = e2 * t0x + f2 * t0y
    d0 = e0 * t1x + f0 * t1y
    d1 = e1 * t1x + f1 * t1y
    d2 = e2 * t1x + f2 * t1y
    dz = b2 - a2
    if cylinder and dz * dz <= 1e-30 * (sqa + sqb):
        # a planar wrap (the end points level along the axis to rounding): the helix below
        # would move the tangent points by at most |dz| <= 1e-15 |p| and leave the length
        c2 = d2 = a2
    elif cylinder:
        # the helix: heights interpolated along the unrolled path
        L0 = math.sqrt((a0 - c0) ** 2 + (a1 - c1) ** 2)
        L1 = math.sqrt((b0 - d0) ** 2 + (b1 - d1) ** 2)
        tot = L0 + wlen + L1
        c2 = a2 + (b2 - a2) * L0 / tot
        d2 = a2 + (b2 - a2) * (L0 + wlen) / tot
        h = abs(d2 - c2)
        wlen = math.sqrt(wlen * wlen + h * h)
    w0, w1, w2 = _to_world(gw, ogp, ogm, c0, c1, c2)
    v0, v1, v2 = _to_world(gw, ogp, ogm, d0, d1, d2)
    return wlen, w0, w1, w2, v0, v1, v2


# ---------------------------------------------------------------------------------------------
# Tendons (MuJoCo's mj_tendon), gravity (mj_rne at zero velocity), springs, hand
# ---------------------------------------------------------------------------------------------


@_inline
def _segment(gi, gw, b0, b1, p0, p1, p2, q0, q1, q2, scale, oj, moment):
    """The length of the straight segment from p (fixed in body b0) to q (fixed in body b1),
    and if moment, gw[oj:oj + nv] += scale (jac(q, b1) - jac(p, b0))^T (q - p) / |q - p|: its
    share of the moment arms. The translational Jacobian of a point r of a body that dof v
    moves is axis_v x (r - anchor_v) (hinge) or axis_v (slide)."""
    d0 = q0 - p0
    d1 = q1 - p1
    d2 = q2 - p2
    n = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
    if not moment:
        return n
    if n < _MINVAL:
        d0, d1, d2 = 1.0, 0.0, 0.0
    else:
        inv = 1.0 / n
        d0, d1, d2 = d0 * inv, d1 * inv, d2 * inv
    nj, nv = gi[_NJ], gi[_NV]
    o_jt, o_da, o_mv = gi[_I_JTYPE], gi[_I_DADR], gi[_I_MOVES]
    o_an, o_xa = gi[_O_XANCHOR], gi[_O_XAXIS]
    for j in range(nj):
        v = gi[o_da + j]
        m0 = gi[o_mv + b0 * nv + v]
        m1 = gi[o_mv + b1 * nv + v]
        if m0 == m1 and (m0 == 0 or gi[o_jt + j] == _JNT_SLIDE):
            continue  # neither end moves, or both translate alike
        a0, a1, a2 = gw[o_xa + 3 * j], gw[o_xa + 3 * j + 1], gw[o_xa + 3 * j + 2]
        c0, c1, c2 = gw[o_an + 3 * j], gw[o_an + 3 * j + 1], gw[o_an + 3 * j + 2]
        acc = 0.0
        if gi[o_jt + j] == _JNT_SLIDE:
            acc = (m1 - m0) * (a0 * d0 + a1 * d1 + a2 * d2)
        else:
            # (axis x r) . d = (r x d) . axis
            if m1:
                r0, r1, r2 = q0 - c0, q1 - c1, q2 - c2
                acc += (a0 * (r1 * d2 - r2 * d1) + a1 * (r2 * d0 - r0 * d2)
                        + a2 * (r0 * d1 - r1 * d0))
            if m0:
                r0, r1, r2 = p0 - c0, p1 - c1, p2 - c2
                acc -= (a0 * (r1 * d2 - r2 * d1) + a1 * (r2 * d0 - r0 * d2)
                        + a2 * (r0 * d1 - r1 * d0))
        gw[oj + v] += scale * acc
    return n


@_njit
def _tendons(gi, gf, gw, q, L, J, k):
    """Lengths L (nt) and Jacobian J (nt, nv) of the packed tendons (after kinematics), as
    MuJoCo's mj_tendon: each straight segment between points on different bodies adds its
    direction times the difference of its end points' Jacobians (a wrap's arc lies on one body
    and adds none), over the pulley divisor.

    A path is taken in steps (a straight segment site -> site, or a wrap site -> geom -> site)
    whose contributions are stored in gw and summed from there: the steps are recomputed all
    (k = -1), none (k = -2: q is the last evaluation's) or those dof k moves (k >= 0), and the
    three agree to the bit."""
    nt, nv = gi[_NT], gi[_NV]
    o_qa, o_da, o_sb, o_gb = gi[_I_QADR], gi[_I_DADR], gi[_I_SBODY], gi[_I_GBODY]
    o_wt, o_wo, o_ws, o_ta, o_tn, o_sd = (gi[_I_WTYPE], gi[_I_WOBJ], gi[_I_WSIDE], gi[_I_TADR],
                                          gi[_I_TNUM], gi[_I_STEPDOFS])
    o_gr, o_wp = gi[_F_GRAD], gi[_F_WPRM]
    o_sx, o_gx, o_gm = gi[_O_SXPOS], gi[_O_GXPOS], gi[_O_GXMAT]
    o_len, o_J = gi[_O_STEPLEN], gi[_O_STEPJ]
    st = 0
    for t in range(nt):
        L[t] = 0.0
        for v in range(nv):
            J[t, v] = 0.0
        adr = gi[o_ta + t]
        num = gi[o_tn + t]
        if gi[o_wt + adr] == _WRAP_JOINT:
            for w in range(adr, adr + num):
                jnt = gi[o_wo + w]
                L[t] += gf[o_wp + w] * q[gi[o_qa + jnt]]
                J[t, gi[o_da + jnt]] += gf[o_wp + w]
            continue
        divisor = 1.0
        j = 0
        while j < num - 1:
            t0 = gi[o_wt + adr + j]
            t1 = gi[o_wt + adr + j + 1]
            if t0 == _WRAP_PULLEY or t1 == _WRAP_PULLEY:
                if t0 == _WRAP_PULLEY:
                    divisor = gf[o_wp + adr + j]
                j += 1
                continue
            wrapped = t1 == _WRAP_SPHERE or t1 == _WRAP_CYLINDER
            oj = o_J + st * nv
            if k == -1 or (k >= 0 and gi[o_sd + st * nv + k]):
                # recompute this step's contributions
                for v in range(nv):
                    gw[oj + v] = 0.0
                s0 = gi[o_wo + adr + j]
                s1 = gi[o_wo + adr + j + 1]
                wlen = -1.0
                g = -1
                w0 = w1 = w2 = w3 = w4 = w5 = 0.0
                if wrapped:
                    g = s1
                    side = gi[o_ws + adr + j + 1]
                    s1 = gi[o_wo + adr + j + 2]
                    wlen, w0, w1, w2, w3, w4, w5 = _wrap(
                        gw, o_sx + 3 * s0, o_sx + 3 * s1, o_gx + 3 * g, o_gm + 9 * g,
                        gf[o_gr + g], t1 == _WRAP_CYLINDER, side >= 0, o_sx + 3 * max(side, 0))
                b0 = gi[o_sb + s0]
                b1 = gi[o_sb + s1]
                x0, y0, z0 = gw[o_sx + 3 * s0], gw[o_sx + 3 * s0 + 1], gw[o_sx + 3 * s0 + 2]
                x1, y1, z1 = gw[o_sx + 3 * s1], gw[o_sx + 3 * s1 + 1], gw[o_sx + 3 * s1 + 2]
                scale = 1.0 / divisor
                if wlen < 0.0:
                    gw[o_len + st] = _segment(gi, gw, b0, b1, x0, y0, z0, x1, y1, z1, scale, oj,
                                              b0 != b1) / divisor
                else:
                    bg = gi[o_gb + g]
                    d0 = _segment(gi, gw, b0, bg, x0, y0, z0, w0, w1, w2, scale, oj, b0 != bg)
                    d1 = _segment(gi, gw, bg, b1, w3, w4, w5, x1, y1, z1, scale, oj, bg != b1)
                    gw[o_len + st] = (d0 + wlen + d1) / divisor
            j += 2 if wrapped else 1
            L[t] += gw[o_len + st]
            for v in range(nv):
                J[t, v] += gw[oj + v]
            st += 1


@_njit
def _gravity_springs(gi, gf, gw, q, T0):
    """T0 = -G(q) + tau_spring(q): minus MuJoCo's bias force at zero velocity (gravity torques
    -sum_b (dx_b/dq)^T m_b g over the bodies' centres of mass) plus the joint springs."""
    nb, nv = gi[_NB], gi[_NV]
    o_par, o_ja, o_jn, o_jt, o_qa, o_da = (gi[_I_PARENT], gi[_I_JNTADR], gi[_I_JNTNUM],
                                           gi[_I_JTYPE], gi[_I_QADR], gi[_I_DADR])
    o_ip, o_bm, o_st, o_qs, o_g = (gi[_F_BIPOS], gi[_F_BMASS], gi[_F_STIFF], gi[_F_QSPRING],
                                   gi[_F_GRAV])
    o_an, o_xa, o_sm, o_smx = gi[_O_XANCHOR], gi[_O_XAXIS], gi[_O_SUBM], gi[_O_SUBMX]
    for b in range(nb):
        gw[o_sm + b] = 0.0
        gw[o_smx + 3 * b] = gw[o_smx + 3 * b + 1] = gw[o_smx + 3 * b + 2] = 0.0
    # subtree mass and mass moment sum m_i x_i, leaves first
    for b in range(nb - 1, 0, -1):
        mass = gf[o_bm + b]
        xm = gi[_O_XMAT] + 9 * b
        xp = gi[_O_XPOS] + 3 * b
        i0, i1, i2 = gf[o_ip + 3 * b], gf[o_ip + 3 * b + 1], gf[o_ip + 3 * b + 2]
        gw[o_sm + b] += mass
        for a in range(3):
            c = gw[xp + a] + (gw[xm + 3 * a] * i0 + gw[xm + 3 * a + 1] * i1
                              + gw[xm + 3 * a + 2] * i2)
            gw[o_smx + 3 * b + a] += mass * c
        pb = gi[o_par + b]
        gw[o_sm + pb] += gw[o_sm + b]
        for a in range(3):
            gw[o_smx + 3 * pb + a] += gw[o_smx + 3 * b + a]
    for v in range(nv):
        T0[v] = 0.0
    g0, g1, g2 = gf[o_g], gf[o_g + 1], gf[o_g + 2]
    for b in range(1, nb):
        ja = gi[o_ja + b]
        M = gw[o_sm + b]
        for j in range(ja, ja + gi[o_jn + b]):
            v = gi[o_da + j]
            a0, a1, a2 = gw[o_xa + 3 * j], gw[o_xa + 3 * j + 1], gw[o_xa + 3 * j + 2]
            if gi[o_jt + j] == _JNT_SLIDE:
                f0, f1, f2 = a0 * M, a1 * M, a2 * M
            else:
                # axis x (sum m_i x_i - M anchor): the subtree's mass moment about the anchor
                r0 = gw[o_smx + 3 * b] - M * gw[o_an + 3 * j]
                r1 = gw[o_smx + 3 * b + 1] - M * gw[o_an + 3 * j + 1]
                r2 = gw[o_smx + 3 * b + 2] - M * gw[o_an + 3 * j + 2]
                f0 = a1 * r2 - a2 * r1
                f1 = a2 * r0 - a0 * r2
                f2 = a0 * r1 - a1 * r0
            T0[v] += f0 * g0 + f1 * g1 + f2 * g2
            k = gf[o_st + j]
            if k != 0.0:
                qa = gi[o_qa + j]
                T0[v] -= k * (q[qa] - gf[o_qs + qa])


@_inline
def _statics_mode(gi, gw, q):
    """What to recompute at q, from the q of the last evaluation (stored in gw, then set to
    q): -1 everything, -2 nothing (the same q), k >= 0 what dof k moves (q differs from the
    last one in q[k] only: the other columns of a forward difference reuse the rest). With
    hinge and slide joints only, the qpos and dof indices coincide."""
    nq = gi[_NQ]
    o = gi[_O_QLAST]
    k = -2
    fresh = False
    for i in range(nq):
        last = gw[o + i]
        if last != last:  # NaN: no last evaluation yet
            fresh = True
        elif q[i] != last:
            k = i if k == -2 else -1
    if fresh:
        k = -1
    for i in range(nq):
        gw[o + i] = q[i]
    return k


@_njit
def statics(gi, gf, gw, q, L, J, T0, hand, jhand, want_jac):
    """Everything the rest solver needs at q: tendon lengths L (nt) and Jacobian J (nt, nv),
    T0 = -G + tau_spring (nv), the hand (x, z) and, if want_jac, its Jacobian (2, nv).

    gw carries the state of the last evaluation: a q that differs from it in one coordinate
    recomputes only what that dof moves (to the bit the same as everything anew)."""
    k = _statics_mode(gi, gw, q)
    if k != -2:
        _kinematics(gi, gf, gw, q, k)
    _tendons(gi, gf, gw, q, L, J, k)
    _gravity_springs(gi, gf, gw, q, T0)
    h = gi[_HAND]
    o = gi[_O_SXPOS] + 3 * h
    p0, p1, p2 = gw[o], gw[o + 1], gw[o + 2]
    hand[0] = p0
    hand[1] = p2
    if want_jac:
        b = gi[gi[_I_SBODY] + h]
        nj, nv = gi[_NJ], gi[_NV]
        o_jt, o_da, o_mv = gi[_I_JTYPE], gi[_I_DADR], gi[_I_MOVES]
        o_an, o_xa = gi[_O_XANCHOR], gi[_O_XAXIS]
        for v in range(nv):
            jhand[0, v] = 0.0
            jhand[1, v] = 0.0
        for j in range(nj):
            v = gi[o_da + j]
            if gi[o_mv + b * nv + v] == 0:
                continue
            a0, a1, a2 = gw[o_xa + 3 * j], gw[o_xa + 3 * j + 1], gw[o_xa + 3 * j + 2]
            if gi[o_jt + j] == _JNT_SLIDE:
                jhand[0, v] = a0
                jhand[1, v] = a2
            else:
                r0 = p0 - gw[o_an + 3 * j]
                r1 = p1 - gw[o_an + 3 * j + 1]
                r2 = p2 - gw[o_an + 3 * j + 2]
                jhand[0, v] = a1 * r2 - a2 * r1
                jhand[1, v] = a0 * r1 - a1 * r0


def evaluate(geo: Geometry, q) -> dict:
    """The compiled statics at q, as arrays (for tests and inspection): l, J (moment arms),
    T0 = -gravity torque + springs, hand (x, z), hand Jacobian (x, z rows)."""
    if not geo.supported:
        raise ValueError(f"the compiled geometry does not cover this model: {geo.reason}")
    nv, nt = int(geo.gi[_NV]), int(geo.gi[_NT])
    out = dict(l=np.zeros(nt), J=np.zeros((nt, nv)), T0=np.zeros(nv), hand=np.zeros(2),
               jhand=np.zeros((2, nv)))
    statics(geo.gi, geo.gf, geo.gw.copy(), np.ascontiguousarray(q, dtype=float), *out.values(),
            True)
    return out


@_njit
def _wrap_py(buf, radius, cylinder, has_side, out):
    r = _wrap(buf, 0, 3, 6, 9, radius, cylinder, has_side, 18)
    for k in range(6):
        out[k] = r[k + 1]
    return r[0]


def wrap(x0, x1, xpos, xmat, radius, cylinder: bool, side=None) -> tuple[float, np.ndarray]:
    """The compiled wrap of x0 -> x1 around a sphere / cylinder at (xpos, xmat), on the side
    of the side site (for tests against MuJoCo's mju_wrap) -> (length or -1, the two tangent
    points (6,))."""
    out = np.zeros(6)
    buf = np.concatenate([np.ravel(x0), np.ravel(x1), np.ravel(xpos), np.ravel(xmat),
                          np.zeros(3) if side is None else np.ravel(side)]).astype(float)
    wl = _wrap_py(buf, float(radius), bool(cylinder), side is not None, out)
    return float(wl), out
