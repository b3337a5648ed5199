"""Load and validate an arm MJCF into an :class:`ArmModel` (MjModel + muscle table).

A conforming MJCF (docs/model.md) has

* exactly two hinge joints, shoulder then elbow in MuJoCo's order, with parallel axes;
* one spatial (or fixed) tendon per muscle, each driven by exactly one ``motor`` actuator on
  that tendon with gear 1 (the simulator writes ctrl = -F_MTU; MuJoCo muscles are refused);
* per muscle the numerics ``muscle:<TENDON>:F_max``, ``:l_CEopt``, ``:l_SEE0`` and optionally
  ``muscle:<TENDON>:<param>`` overriding any standard-set or activation parameter;
* optionally ``<text name="arm26:muscle_set" data="L|P"/>`` (default L);
* a site named ``hand``; optionally a keyframe ``start`` (default posture: shoulder 0,
  elbow pi/2) and a geom ``bar`` (visual marker of the point-to-manifold task);
* (the MJCF's integrator and time step are not used: arm26 integrates the coupled
  muscle-skeleton state itself, docs/simulation.md)

Anything else (lengths, masses, paths, wrapping, number of muscles) may differ.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import mujoco
import numpy as np

from .muscle import ACTIVATION_PARAMS, MTU_PARAMS, MUSCLE_INPUTS, MuscleParams

#: Sensors the loader adds to every model, read by the simulator.
HAND_POS_SENSOR = "arm26:hand_pos"
HAND_VEL_SENSOR = "arm26:hand_vel"
DEFAULT_START = (0.0, np.pi / 2)


def default_model_path() -> Path:
    """The packaged ``arm26.xml``: inside the installed package, or ``models/`` of a checkout."""
    packaged = resources.files("arm26").joinpath("models", "arm26.xml")
    if packaged.is_file():
        return Path(str(packaged))
    return Path(__file__).resolve().parents[1] / "models" / "arm26.xml"


@dataclass(frozen=True, eq=False)
class ArmModel:
    """A validated arm: the compiled MuJoCo model plus everything the muscles need.

    Attributes:
        mj_model: the compiled ``mujoco.MjModel`` (with the loader's hand sensors added).
        xml: the exact MJCF text that was loaded (what recordings embed).
        path: the file it came from, or None.
        sha256: SHA-256 of ``xml``.
        muscle_names: tendon names of the muscles, in MJCF tendon order.
        joint_names: (shoulder, elbow) joint names.
        params: per-muscle parameters (:class:`arm26.muscle.MuscleParams`).
        tendon_ids, actuator_ids: MuJoCo ids of each muscle's tendon and motor.
        start_qpos: the start posture (shoulder, elbow) [rad].
        upper_arm_length, forearm_length: shoulder-elbow and elbow-hand distances [m].
        shoulder_xz: shoulder joint position (x, z) in the world [m].
    """

    mj_model: mujoco.MjModel
    xml: str
    path: Path | None
    sha256: str
    muscle_names: tuple[str, ...]
    joint_names: tuple[str, ...]
    params: MuscleParams
    tendon_ids: np.ndarray
    actuator_ids: np.ndarray
    hand_site_id: int
    hand_pos_adr: int
    hand_vel_adr: int
    start_qpos: np.ndarray
    upper_arm_length: float
    forearm_length: float
    shoulder_xz: np.ndarray

    @property
    def n_muscles(self) -> int:
        return len(self.muscle_names)

    @property
    def arm_length(self) -> float:
        """L = l1 + l2 (PAPER.md: the bar stands at 0.85 L)."""
        return self.upper_arm_length + self.forearm_length

    @property
    def timestep(self) -> float:
        return float(self.mj_model.opt.timestep)

    def parameter_table(self) -> str:
        """The muscle parameters as a fixed-width text table (inputs and any overrides)."""
        cols = list(MUSCLE_INPUTS) + sorted({k for o in self.params.overrides.values() for k in o})
        head = f"{'muscle':8s}" + "".join(f"{c:>12s}" for c in cols)
        rows = [head]
        for j, m in enumerate(self.muscle_names):
            rows.append(f"{m:8s}" + "".join(f"{self.params[c][j]:12.5g}" for c in cols))
        rows.append(f"standard set: {self.params.standard_set}")
        return "\n".join(rows)


def load_model(path: str | Path | None = None) -> ArmModel:
    """Load and validate an arm MJCF (default: the packaged arm26.xml).

    Raises:
        FileNotFoundError: the file does not exist.
        ValueError: the MJCF does not follow the conventions (module docstring); the message
            names the element and, for parameters, the allowed range.
    """
    path = default_model_path() if path is None else Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"model file not found: {path}")
    xml = path.read_text()
    return _build(xml, path)


def load_model_from_string(xml: str) -> ArmModel:
    """As :func:`load_model`, from MJCF text (e.g. the copy embedded in a recording)."""
    return _build(xml, None)


def _build(xml: str, path: Path | None) -> ArmModel:
    where = str(path) if path is not None else "<string>"
    try:
        spec = (mujoco.MjSpec.from_file(str(path)) if path is not None
                else mujoco.MjSpec.from_string(xml))
    except Exception as exc:  # MuJoCo's parser errors carry the line; keep them
        raise ValueError(f"{where}: not a valid MJCF: {exc}") from exc
    if spec.site("hand") is None:
        raise ValueError(f"{where}: no site named 'hand' (the hand/end point)")
    for name, kind in ((HAND_POS_SENSOR, mujoco.mjtSensor.mjSENS_FRAMEPOS),
                       (HAND_VEL_SENSOR, mujoco.mjtSensor.mjSENS_FRAMELINVEL)):
        spec.add_sensor(name=name, type=kind, objtype=mujoco.mjtObj.mjOBJ_SITE, objname="hand")
    try:
        m = spec.compile()
    except Exception as exc:
        raise ValueError(f"{where}: MuJoCo could not compile the model: {exc}") from exc

    joint_names = _check_joints(m, where)
    muscle_names, params = _muscle_params(m, where)
    tendon_ids, actuator_ids = _check_actuators(m, muscle_names, where)

    start = np.array(DEFAULT_START, dtype=float)
    key = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_KEY, "start")
    if key >= 0:
        start = m.key_qpos[key].copy()
    lo, hi = m.jnt_range[:, 0], m.jnt_range[:, 1]
    limited = m.jnt_limited.astype(bool)
    outside = limited & ((start < lo) | (start > hi))
    if np.any(outside):
        source = "keyframe 'start'" if key >= 0 else f"the default start {DEFAULT_START}"
        bad = "; ".join(f"joint {joint_names[i]!r} = {start[i]:.6g} rad is outside its range "
                        f"[{lo[i]:.6g}, {hi[i]:.6g}]" for i in np.flatnonzero(outside))
        raise ValueError(f"{where}: start posture ({source}) is impossible: {bad}")

    d = mujoco.MjData(m)
    d.qpos[:] = 0.0
    mujoco.mj_kinematics(m, d)
    shoulder = d.xanchor[0]
    elbow = d.xanchor[1]
    hand = d.site_xpos[m.site("hand").id]
    l1 = float(np.linalg.norm(elbow - shoulder))
    l2 = float(np.linalg.norm(hand - elbow))
    return ArmModel(
        mj_model=m, xml=xml, path=path,
        sha256=hashlib.sha256(xml.encode()).hexdigest(),
        muscle_names=muscle_names, joint_names=joint_names, params=params,
        tendon_ids=tendon_ids, actuator_ids=actuator_ids,
        hand_site_id=int(m.site("hand").id),
        hand_pos_adr=int(m.sensor_adr[m.sensor(HAND_POS_SENSOR).id]),
        hand_vel_adr=int(m.sensor_adr[m.sensor(HAND_VEL_SENSOR).id]),
        start_qpos=start, upper_arm_length=l1, forearm_length=l2,
        shoulder_xz=np.array([shoulder[0], shoulder[2]]),
    )


def _check_joints(m: mujoco.MjModel, where: str) -> tuple[str, ...]:
    if m.njnt != 2 or m.nq != 2 or m.nv != 2:
        raise ValueError(f"{where}: expected exactly two hinge joints (shoulder, elbow), got "
                         f"{m.njnt} joints with nq={m.nq}")
    names = tuple(mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, i) or f"joint{i}"
                  for i in range(2))
    for i, name in enumerate(names):
        if m.jnt_type[i] != mujoco.mjtJoint.mjJNT_HINGE:
            raise ValueError(f"{where}: joint {name!r} must be a hinge")
    if abs(abs(float(np.dot(m.jnt_axis[0], m.jnt_axis[1]))) - 1.0) > 1e-9:
        raise ValueError(f"{where}: the two joint axes must be parallel (planar arm)")
    if m.jnt_bodyid[1] == m.jnt_bodyid[0]:
        raise ValueError(f"{where}: shoulder and elbow must sit on two different bodies")
    return names


def _muscle_params(m: mujoco.MjModel, where: str) -> tuple[tuple[str, ...], MuscleParams]:
    tendon_names = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_TENDON, i) for i in range(m.ntendon)]
    values: dict[str, dict[str, float]] = {}
    allowed = MUSCLE_INPUTS + MTU_PARAMS + ACTIVATION_PARAMS
    for i in range(m.nnumeric):
        name = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_NUMERIC, i)
        if not name or not name.startswith("muscle:"):
            continue
        parts = name.split(":")
        if len(parts) != 3:
            raise ValueError(f"{where}: numeric {name!r} must be named muscle:<TENDON>:<param>")
        _, tendon, param = parts
        if tendon not in tendon_names:
            raise ValueError(f"{where}: numeric {name!r} names unknown tendon {tendon!r}; "
                             f"tendons are {tendon_names}")
        if param not in allowed:
            raise ValueError(f"{where}: numeric {name!r}: unknown parameter {param!r}; "
                             f"allowed: {', '.join(allowed)}")
        adr, size = m.numeric_adr[i], m.numeric_size[i]
        if size != 1:
            raise ValueError(f"{where}: numeric {name!r} must hold one value, has {size}")
        values.setdefault(tendon, {})[param] = float(m.numeric_data[adr])
    if not values:
        raise ValueError(f"{where}: no muscle parameters found (numerics muscle:<TENDON>:F_max, "
                         ":l_CEopt, :l_SEE0)")
    muscles = tuple(t for t in tendon_names if t in values)
    for t in muscles:
        missing = [k for k in MUSCLE_INPUTS if k not in values[t]]
        if missing:
            raise ValueError(f"{where}: muscle {t!r} lacks parameter(s) "
                             f"{', '.join('muscle:' + t + ':' + k for k in missing)}")
    muscle_set = "L"
    for i in range(m.ntext):
        if mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_TEXT, i) == "arm26:muscle_set":
            adr, size = m.text_adr[i], m.text_size[i]
            muscle_set = bytes(m.text_data[adr:adr + size]).split(b"\0")[0].decode().strip()
    try:
        params = MuscleParams.from_values(
            muscles,
            [values[t]["F_max"] for t in muscles],
            [values[t]["l_CEopt"] for t in muscles],
            [values[t]["l_SEE0"] for t in muscles],
            standard_set=muscle_set,
            overrides={t: {k: v for k, v in values[t].items() if k not in MUSCLE_INPUTS}
                       for t in muscles},
        )
    except ValueError as exc:
        raise ValueError(f"{where}: {exc}") from exc
    return muscles, params


def _check_actuators(m: mujoco.MjModel, muscles: tuple[str, ...], where: str):
    tendon_ids = np.array([m.tendon(t).id for t in muscles], dtype=np.int64)
    actuator_ids = np.full(len(muscles), -1, dtype=np.int64)
    for a in range(m.nu):
        name = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_ACTUATOR, a) or f"actuator {a}"
        if m.actuator_trntype[a] != mujoco.mjtTrn.mjTRN_TENDON:
            raise ValueError(f"{where}: actuator {name!r} must act on a muscle tendon")
        t = int(m.actuator_trnid[a, 0])
        if t not in tendon_ids:
            tname = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_TENDON, t)
            raise ValueError(f"{where}: actuator {name!r} drives tendon {tname!r}, which has "
                             "no muscle parameters")
        j = int(np.flatnonzero(tendon_ids == t)[0])
        if actuator_ids[j] >= 0:
            raise ValueError(f"{where}: muscle {muscles[j]!r} has more than one actuator")
        is_motor = (m.actuator_dyntype[a] == mujoco.mjtDyn.mjDYN_NONE
                    and m.actuator_gaintype[a] == mujoco.mjtGain.mjGAIN_FIXED
                    and m.actuator_biastype[a] == mujoco.mjtBias.mjBIAS_NONE
                    and m.actuator_gainprm[a, 0] == 1.0)
        if not is_motor or not np.allclose(m.actuator_gear[a], [1, 0, 0, 0, 0, 0]):
            raise ValueError(f"{where}: actuator {name!r} must be a <motor> with gear 1 "
                             "(MuJoCo's own muscle model is not used)")
        if m.actuator_ctrllimited[a]:
            raise ValueError(f"{where}: actuator {name!r} must not be ctrllimited "
                             "(its control is the muscle force)")
        actuator_ids[j] = a
    for j, t in enumerate(muscles):
        if actuator_ids[j] < 0:
            raise ValueError(f"{where}: muscle tendon {t!r} has no motor actuator")
    return tendon_ids, actuator_ids
