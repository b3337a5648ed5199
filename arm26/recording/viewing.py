"""The Foxglove channels of an episode: ``/arm26/state`` (50 Hz), ``/tf`` (25 Hz,
``foxglove.FrameTransforms``) and ``/arm26/scene`` (once, ``foxglove.SceneUpdate``).

They are for looking at a run, so they hold nothing the trajectory message does not: their
numbers are rounded to fixed decimals (:data:`DECIMALS`) at rates a plot or the 3D view needs.
Their ~400 messages per episode are rendered for all rows at once (:class:`JsonRows`): each
number is a right-aligned field of one width per episode, so every message of an episode has
the same length and zstd finds the repeated text at one offset.
"""

from __future__ import annotations

import json

import numba
import numpy as np

from ..model import ArmModel
from ..trajectory import Trajectory
from .common import TF_EVERY, TOPIC_SCENE, TOPIC_STATE, TOPIC_TF, VIEW_RATE

#: Decimals of the viewing channels' numbers, near what a plot or the 3D view shows.
DECIMALS = {"episode": 0, "t": 3, "q": 4, "qd": 2, "tau": 2, "pos": 4, "speed": 5, "u": 6,
            "gamma": 3, "act": 3, "l_ce": 4, "f_mtu": 0, "time": 0, "trans": 5, "rot": 4}
#: Largest |value| * 10^decimals rendered (int64 digit arithmetic); rows beyond are left out.
_LIMIT = 1e15
_POW = 10 ** np.arange(18, dtype=np.int64)
_SLOT = "\0slot"


class JsonRows:
    """A JSON text with numeric slots, ``spec`` a JSON value whose integers are slots (their
    decimals) and whose other values are literal; :meth:`render` fills the slots of many
    rows, in the order they appear in ``spec``."""

    def __init__(self, spec):
        decs = []

        def walk(v):
            if isinstance(v, dict | list):
                return {k: walk(x) for k, x in v.items()} if isinstance(v, dict) else [
                    walk(x) for x in v]
            if isinstance(v, int) and not isinstance(v, bool):
                decs.append(v)
                return _SLOT
            return v

        text = json.dumps(walk(spec), separators=(",", ":"))
        self.lits = [part.encode() for part in text.split(json.dumps(_SLOT))]
        self.decs = np.array(decs, dtype=np.int64)

    def finite_rows(self, X: np.ndarray) -> np.ndarray:
        with np.errstate(invalid="ignore", over="ignore"):
            return np.all(np.abs(X * 10.0 ** self.decs) < _LIMIT, axis=1)

    def render(self, X: np.ndarray) -> list[bytes]:
        """The JSON texts of the rows of X (n, slots), all of one length (the leading spaces
        of a number are JSON whitespace); X must pass :meth:`finite_rows`."""
        if not len(X):
            return []
        V = np.rint(X * 10.0 ** self.decs).astype(np.int64)
        digits = np.maximum(np.searchsorted(_POW, np.abs(V).max(axis=0), side="right"),
                            self.decs + 1)
        width = digits + (self.decs > 0) + (V < 0).any(axis=0)   # digits, '.', '-'
        template, ends, length = [], [], 0
        for text, w in zip(self.lits, width.tolist(), strict=False):
            template += [text, b" " * w]
            length += len(text) + w
            ends.append(length)
        template.append(self.lits[-1])
        out = np.empty((len(X), length + len(self.lits[-1])), dtype=np.uint8)
        out[:] = np.frombuffer(b"".join(template), dtype=np.uint8)
        _fill(out, V, np.array(ends, dtype=np.int64), self.decs)
        return [row.tobytes() for row in out]


@numba.njit(cache=True)
def _fill(out, V, ends, decs) -> None:  # pragma: no cover (compiled)
    """Write V[i, j] / 10^decs[j] right-aligned, ending before out[i, ends[j]] (numpy alone
    took 5 ms per episode, Python's formatting 6 ms)."""
    for i in range(V.shape[0]):
        for j in range(V.shape[1]):
            v, e, d = V[i, j], ends[j], decs[j]
            a = -v if v < 0 else v
            k = 0
            while a > 0 or k <= d:
                if k == d and d > 0:
                    e -= 1
                    out[i, e] = 46                     # '.'
                e -= 1
                out[i, e] = 48 + a % 10
                a //= 10
                k += 1
            if v < 0:
                out[i, e - 1] = 45                     # '-'


def _quat_rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate (..., 3) vectors by (..., 4) unit quaternions (w, x, y, z)."""
    w, u = q[..., :1], q[..., 1:]
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def _hinge(pos, quat, jpos, axis, ref: float) -> tuple:
    """(pos, quat, ref, u, w, p) of a frame turning by th about the unit ``axis`` through
    ``jpos`` (both in its own frame): its pose in the parent is position pos + (1 - cos th) u
    - sin th w (Rodrigues: the anchor stays put) and rotation cos(th/2) quat + sin(th/2) p
    (quat times the rotation quaternion (cos(th/2), sin(th/2) axis))."""
    pos, quat, jpos, axis = (np.array(v, dtype=float) for v in (pos, quat, jpos, axis))
    u = _quat_rotate(quat, jpos - axis * (axis @ jpos))
    w = _quat_rotate(quat, np.cross(axis, jpos))
    p = np.concatenate([[-(quat[1:] @ axis)], quat[0] * axis + np.cross(quat[1:], axis)])
    return pos, quat, ref, u, w, p


class Viewer:
    """Builds the viewing messages of one model."""

    def __init__(self, model: ArmModel):
        import mujoco

        m = self.m = model.mj_model
        self.model = model

        def named(names, key: str) -> dict:
            return dict.fromkeys(names, DECIMALS[key])

        self.state = JsonRows({
            "episode": DECIMALS["episode"], "t": DECIMALS["t"],
            **{k: named(model.joint_names, k) for k in ("q", "qd", "tau")},
            "hand": {"x": DECIMALS["pos"], "z": DECIMALS["pos"], "speed": DECIMALS["speed"]},
            **{k: named(model.muscle_names, k) for k in ("u", "gamma", "act", "l_ce", "f_mtu")}})

        def joint(b: int) -> int:
            return next((j for j in range(m.njnt) if m.jnt_bodyid[j] == b), -1)

        def frame(b: int) -> str:          # a body's frame: its joint's name, or the body's
            j = joint(b)
            if b == 0:
                return "world"
            if j >= 0:
                return mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, j) or f"joint{j}"
            return mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, b) or f"body{b}"

        self.frame = frame
        # per frame: parent, child, joint (-1: fixed), the pose in the parent (position,
        # quaternion) at the reference angle, and the constants of frame_poses
        self.frames = []
        fixed = (np.zeros(3), np.zeros(3), 0.0)
        for b in range(1, m.nbody):
            j = joint(b)
            hinge = (m.jnt_pos[j], m.jnt_axis[j], float(m.qpos0[m.jnt_qposadr[j]])) if j >= 0 \
                else fixed
            self.frames.append((frame(int(m.body_parentid[b])), frame(b), j,
                                *_hinge(m.body_pos[b], m.body_quat[b], *hinge)))
        sid = model.hand_site_id
        self.frames.append((frame(int(m.site_bodyid[sid])), "hand", -1,
                            *_hinge(m.site_pos[sid], m.site_quat[sid], *fixed)))
        self.tf = JsonRows({"transforms": [
            {"timestamp": {"sec": DECIMALS["time"], "nsec": DECIMALS["time"]},
             "parent_frame_id": parent, "child_frame_id": child,
             "translation": dict.fromkeys("xyz", DECIMALS["trans"]),
             "rotation": dict.fromkeys("xyzw", DECIMALS["rot"])}
            for parent, child, *_ in self.frames]})
        self._scene = json.dumps(self._entities(mujoco), separators=(",", ":"))

    def frame_poses(self, q: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
        """Per frame, translation (n, 3) and rotation quaternion (n, 4; w, x, y, z) relative
        to its parent, for joint angles ``q`` (n, n_joints)."""
        n, out = q.shape[0], []
        for _, _, j, pos, quat, ref, u, w, p in self.frames:
            if j < 0:
                out.append((np.broadcast_to(pos, (n, 3)), np.broadcast_to(quat, (n, 4))))
                continue
            th = q[:, j] - ref
            out.append((pos + np.outer(1.0 - np.cos(th), u) - np.outer(np.sin(th), w),
                        np.outer(np.cos(0.5 * th), quat) + np.outer(np.sin(0.5 * th), p)))
        return out

    def _entities(self, mujoco) -> list[dict]:
        """The model's visible geoms (group < 3) and the hand site, as SceneEntity dicts."""
        m, by_frame = self.m, {}

        def xyz(v, keys="xyz") -> dict:
            return dict(zip(keys, map(float, v), strict=True))

        def add(frame: str, kind: str, pos, quat, size, rgba, **extra) -> None:
            entity = by_frame.setdefault(frame, {k: [] for k in (
                "metadata", "arrows", "cubes", "spheres", "cylinders", "lines", "triangles",
                "texts", "models")})
            entity[kind].append({"pose": {"position": xyz(pos),
                                          "orientation": xyz([*quat[1:], quat[0]], "xyzw")},
                                 "size": xyz(size), **extra, "color": xyz(rgba, "rgba")})

        for g in range(m.ngeom):
            if m.geom_group[g] >= 3 or m.geom_rgba[g, 3] <= 0:
                continue
            f = self.frame(int(m.geom_bodyid[g]))
            pos, quat, size, rgba = m.geom_pos[g], m.geom_quat[g], m.geom_size[g], m.geom_rgba[g]
            t = int(m.geom_type[g])     # a numpy int is not `in` a tuple of mjtGeom members
            if t == mujoco.mjtGeom.mjGEOM_BOX:
                add(f, "cubes", pos, quat, 2 * size, rgba)
            elif t == mujoco.mjtGeom.mjGEOM_SPHERE:
                add(f, "spheres", pos, quat, [2 * size[0]] * 3, rgba)
            elif t in (mujoco.mjtGeom.mjGEOM_CYLINDER, mujoco.mjtGeom.mjGEOM_CAPSULE):
                r, h = size[0], size[1]
                add(f, "cylinders", pos, quat, [2 * r, 2 * r, 2 * h], rgba, bottom_scale=1.0,
                    top_scale=1.0)
                for s in (-1.0, 1.0) if t == mujoco.mjtGeom.mjGEOM_CAPSULE else ():
                    end = pos + _quat_rotate(quat, np.array([0.0, 0.0, s * h]))
                    add(f, "spheres", end, quat, [2 * r] * 3, rgba)
        sid = self.model.hand_site_id
        add("hand", "spheres", [0, 0, 0], [1, 0, 0, 0], [2 * m.site_size[sid, 0]] * 3,
            m.site_rgba[sid])
        return [{"timestamp": "@stamp@", "frame_id": f, "id": f"arm26/{f}",
                 "lifetime": {"sec": 0, "nsec": 0}, "frame_locked": True, **e}
                for f, e in by_frame.items()]

    def scene(self, t0_ns: int) -> bytes:
        """foxglove.SceneUpdate replacing the scene at the start of an episode."""
        sec, nsec = divmod(int(t0_ns), 1_000_000_000)
        stamp = f'{{"sec":{sec},"nsec":{nsec}}}'
        return (f'{{"deletions":[{{"timestamp":{stamp},"type":1,"id":""}}],"entities":'
                f'{self._scene.replace(chr(34) + "@stamp@" + chr(34), stamp)}}}').encode()

    @staticmethod
    def sample_indices(traj: Trajectory) -> np.ndarray:
        """Indices of the samples shown at :data:`VIEW_RATE` (always including the last)."""
        n = traj.n
        step = max(1, int(round(1.0 / (VIEW_RATE * traj.sample_dt)))) if traj.sample_dt else 1
        idx = np.arange(0, n, step)
        return np.append(idx, n - 1) if n and idx[-1] != n - 1 else idx

    def state_rows(self, traj: Trajectory, idx: np.ndarray, episode: int) -> np.ndarray:
        """The numbers of /arm26/state at the samples idx, in layout order."""
        h = traj.hand_vel[idx]
        cols = [np.full((idx.size, 1), float(episode)), traj.t[idx, None], traj.q[idx],
                traj.qd[idx], traj.tau[idx], traj.hand[idx], np.hypot(h[:, :1], h[:, 1:]),
                np.broadcast_to(traj.u, (idx.size, traj.u.size))]
        cols += [getattr(traj, k)[idx] for k in ("gamma", "act", "l_ce", "f_mtu")]
        return np.concatenate(cols, axis=1)

    def messages(self, traj: Trajectory, episode: int, t0_ns: int
                 ) -> list[tuple[str, int, bytes]]:
        """(topic, log time [ns], JSON text) of one episode's viewing messages: the scene,
        then /arm26/state, then /tf. Samples with a non-finite value (a failed episode's last
        rows) are left out."""
        idx = self.sample_indices(traj)
        X = self.state_rows(traj, idx, episode)
        ok = self.state.finite_rows(X)
        idx, X = idx[ok], X[ok]
        times = t0_ns + np.round(traj.t[idx] * 1e9).astype(np.int64)
        rows = np.unique(np.append(np.arange(0, idx.size, TF_EVERY), idx.size - 1)
                         ) if idx.size else idx
        sec, nsec = np.divmod(times[rows], 1_000_000_000)
        cols = [sec[:, None], nsec[:, None]]
        T = np.concatenate([c for trans, rot in self.frame_poses(traj.q[idx[rows]])
                            for c in (*cols, trans, rot[:, 1:], rot[:, :1])], axis=1
                           ) if rows.size else np.zeros((0, 9 * len(self.frames)))
        good = self.tf.finite_rows(T)
        return [(TOPIC_SCENE, t0_ns, self.scene(t0_ns)),
                *zip([TOPIC_STATE] * idx.size, times.tolist(), self.state.render(X), strict=True),
                *zip([TOPIC_TF] * int(good.sum()), times[rows][good].tolist(),
                     self.tf.render(T[good]), strict=True)]
