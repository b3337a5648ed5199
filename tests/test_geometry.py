"""The compiled statics (arm26._geometry) against MuJoCo's own functions, and their fallback."""

from __future__ import annotations

import ctypes

import mujoco
import numpy as np
import pytest

import arm26
from arm26 import _geometry, _mjc
from arm26.rest import _solver, rest_postures

RTOL = 1e-12


def _mujoco_statics(model, d, q):
    """MuJoCo's tendon lengths, moment arms, -bias + passive, hand and hand Jacobian at q."""
    m = model.mj_model
    d.qpos[:] = q
    d.qvel[:] = 0.0
    mujoco.mj_kinematics(m, d)
    mujoco.mj_comPos(m, d)
    mujoco.mj_tendon(m, d)
    bias = np.zeros(m.nv)
    mujoco.mj_rne(m, d, 0, bias)
    mujoco.mj_passive(m, d)
    jacp = np.zeros((3, m.nv))
    mujoco.mj_jacSite(m, d, jacp, None, model.hand_site_id)
    J = np.zeros((m.ntendon, m.nv))
    for t in range(m.ntendon):
        a = m.ten_J_rowadr[t]
        for c in range(m.ten_J_rownnz[t]):
            J[t, m.ten_J_colind[a + c]] = d.ten_J[a + c]
    ids = model.tendon_ids
    return dict(l=d.ten_length[ids].copy(), J=J[ids], T0=-bias + d.qfrc_passive,
                hand=d.site_xpos[model.hand_site_id][[0, 2]].copy(), jhand=jacp[[0, 2]])


@pytest.mark.parametrize("which", ["default", "setA"])
def test_statics_equal_mujocos(which, default_model, setA_model):
    model = default_model if which == "default" else setA_model
    m = model.mj_model
    geo = _geometry.geometry_model(m, model.tendon_ids, model.hand_site_id)
    assert geo.supported, geo.reason
    d = mujoco.MjData(m)
    rng = np.random.default_rng(20)
    worst = {}
    for q in rng.uniform(m.jnt_range[:, 0], m.jnt_range[:, 1], size=(400, 2)):
        ref = _mujoco_statics(model, d, q)
        out = _geometry.evaluate(geo, q)
        for key, r in ref.items():
            err = np.abs(out[key] - r).max() / np.abs(r).max()
            worst[key] = max(worst.get(key, 0.0), err)
    assert max(worst.values()) <= RTOL, worst


def _mju_wrap():
    f = _mjc._library().mju_wrap
    f.restype = ctypes.c_double
    p = ctypes.POINTER(ctypes.c_double)
    f.argtypes = [p, p, p, p, p, ctypes.c_double, ctypes.c_int, p]

    def call(x0, x1, xpos, xmat, radius, cylinder, side):
        out = np.zeros(6)
        args = [np.ascontiguousarray(a, dtype=float) for a in (x0, x1, xpos, xmat)]
        s = None if side is None else np.ascontiguousarray(side, dtype=float)
        wl = f(out.ctypes.data_as(p), *[a.ctypes.data_as(p) for a in args], radius,
               int(mujoco.mjtWrap.mjWRAP_CYLINDER if cylinder else mujoco.mjtWrap.mjWRAP_SPHERE),
               None if s is None else s.ctypes.data_as(p))
        return wl, out
    return call


def test_wrap_equals_mujocos_mju_wrap():
    """Spheres and cylinders in random frames, with a side site outside the geom or none:
    the same decision (wrap or not), length and tangent points as the loaded MuJoCo."""
    mju_wrap = _mju_wrap()
    rng = np.random.default_rng(4)
    counts = {True: 0, False: 0}
    for k in range(6000):
        quat = rng.normal(size=4)
        R = np.zeros(9)
        mujoco.mju_quat2Mat(R, quat / np.linalg.norm(quat))
        R = R.reshape(3, 3)
        xpos = rng.normal(size=3)
        radius = rng.uniform(0.2, 1.5)
        x0, x1 = xpos + rng.uniform(-3, 3, (2, 3))
        side = xpos + rng.uniform(-3, 3, 3) if k % 3 else None
        if side is not None and np.linalg.norm(R.T @ (side - xpos)) < radius:
            continue  # inside wraps are MuJoCo's (geometry_model refuses them)
        cylinder = k % 2 == 0
        wl, pts = mju_wrap(x0, x1, xpos, R, radius, cylinder, side)
        ours, our_pts = _geometry.wrap(x0, x1, xpos, R, radius, cylinder, side)
        assert (wl < 0) == (ours < 0), (k, wl, ours)
        counts[wl >= 0] += 1
        if wl >= 0:
            assert abs(ours - wl) <= RTOL * radius
            np.testing.assert_allclose(our_pts, pts, rtol=0, atol=RTOL * np.abs(pts).max())
    assert min(counts.values()) > 1000  # both outcomes well covered


def test_incremental_evaluation_is_the_full_one(default_model):
    """After an evaluation at q, one at q + h e_k recomputes only what dof k moves: to the
    bit the same as evaluating anew."""
    model = default_model
    m = model.mj_model
    geo = _geometry.geometry_model(m, model.tendon_ids, model.hand_site_id)
    nt = geo.n_tendons
    gw = geo.gw.copy()

    def ev(work, q):
        out = [np.zeros(nt), np.zeros((nt, 2)), np.zeros(2), np.zeros(2), np.zeros((2, 2))]
        _geometry.statics(geo.gi, geo.gf, work, np.asarray(q, float), *out, True)
        return out

    rng = np.random.default_rng(5)
    for q in rng.uniform(m.jnt_range[:, 0], m.jnt_range[:, 1], size=(100, 2)):
        ev(gw, q)
        for k in (1, 0, None):
            q2 = q.copy()
            if k is not None:
                q2[k] += 1e-6
            for a, b in zip(ev(gw, q2), ev(geo.gw.copy(), q2), strict=True):
                assert np.array_equal(a, b)
            ev(gw, q)


def _variant(xml: str, old: str, new: str):
    assert old in xml
    return arm26.load_model_from_string(xml.replace(old, new))


def test_unsupported_models_use_mujocos_functions(default_model):
    xml = default_model.xml
    variants = {
        "inside wrap": _variant(xml, '<site name="shoulder_front" pos="0.06 0 0"/>',
                                '<site name="shoulder_front" pos="0.01 0 0"/>'),
        "tendon springs": _variant(xml, '<spatial name="SAV">',
                                   '<spatial name="SAV" stiffness="5">'),
        "gravity compensation": _variant(xml, '<body name="forearm" pos="0 0 -0.335">',
                                         '<body name="forearm" pos="0 0 -0.335" '
                                         'gravcomp="0.5">'),
    }
    U = np.random.default_rng(6).uniform(size=(4, 6))
    for label, model in variants.items():
        s = _solver(model)
        assert not s.geometry.supported, label
        assert s.geometry.reason
        R = rest_postures(model, U)
        assert R.converged.all(), label
        assert np.abs(R.residual).max() < 1e-7


def test_rest_postures_are_those_of_mujocos_functions(default_model, setA_model):
    """The rest posture map on the compiled statics and on MuJoCo's own position stages: the
    same postures to the solver's tolerance, and derivatives to the forward differences'."""
    U = np.random.default_rng(8).uniform(size=(24, 6))
    for model in (default_model, setA_model):
        s = _solver(model)
        assert s.geometry.supported
        native = rest_postures(model, U)
        with s.mujoco_path():
            mj = rest_postures(model, U)
        np.testing.assert_array_equal(native.ok, mj.ok)
        np.testing.assert_allclose(native.q, mj.q, rtol=0, atol=1e-8)
        np.testing.assert_allclose(native.hand, mj.hand, rtol=0, atol=1e-8)
        np.testing.assert_allclose(native.dq_du, mj.dq_du, rtol=1e-6,
                                   atol=1e-6 * np.abs(mj.dq_du).max())
