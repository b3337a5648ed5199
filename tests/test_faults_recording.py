"""Damaged run files (issue 12, item 3): bit flips and zeroed ranges in the middle of a file.

The promise tested: ``read_run`` never returns wrong numbers silently - every summary,
trajectory and the configuration read from a damaged file either equal the undamaged file's
or the read raises ``RecordingError`` naming the file - and it names the damaged episode(s);
``python -m arm26.replay --verify`` and ``python -m arm26.run --resume`` either recover the
intact prefix or refuse with a message (no traceback, the file left as it was).

Only public interfaces: ``RunWriter`` (through ``run_experiment``), ``read_run(path)``,
``run.episodes``, ``run.trajectory(i)`` and the command lines. The old reader
(``arm26/recording.py``) named the damaged chunk's byte offset, not the episode; the recording
package of issue 13 names it, and ``replay --verify`` reports a damaged episode and goes on
with the intact ones after it.
"""

from __future__ import annotations

import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
from _faultkit import env

from arm26.recording import RecordingError, RunWriter, read_run


@pytest.fixture(scope="module")
def recorded(tmp_path_factory, default_model):
    """A run of 8 episodes; its bytes, numbers, trajectories and the byte range of each
    episode (from the file size after each write_episode)."""
    from arm26.experiment import run_experiment

    where = tmp_path_factory.mktemp("undamaged")
    bounds: list[int] = []
    real = RunWriter.write_episode

    def write(self, index, traj, summary):
        out = real(self, index, traj, summary)
        bounds.append(sum(p.stat().st_size for p in where.glob("*.mcap")))
        return out

    RunWriter.write_episode = write
    try:
        res = run_experiment(default_model, iters=5, n_init=3, duration=0.3, out_dir=where,
                             constraint="penalty",
                             fsync=False)
    finally:
        RunWriter.write_episode = real
    run = read_run(res.path)
    return {"path": res.path, "bytes": res.path.read_bytes(), "bounds": bounds,
            "config": run.config, "xml": run.model_xml,
            "episodes": [dict(e) for e in run.episodes],
            "trajs": [run.trajectory(i) for i in range(len(run))]}


def _damaged(rec: dict, tmp_path: Path, spots: list[tuple[str, int]]) -> Path:
    data = bytearray(rec["bytes"])
    for kind, off in spots:
        if kind == "flip":
            data[off] ^= 0x04
        else:
            data[off:off + 32] = bytes(32)
    path = tmp_path / f"damaged_{'_'.join(f'{k}{o}' for k, o in spots)}.mcap"
    path.write_bytes(bytes(data))
    return path


def _middle_of(rec: dict, k: int) -> int:
    a, b = rec["bounds"][k - 1], rec["bounds"][k]
    return (a + b) // 2


def _read_all(path: Path):
    """Everything read_run gives: (config, xml, summaries, trajectories); raises on damage."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        run = read_run(path)
        return (run.config, run.model_xml, [dict(e) for e in run.episodes],
                [run.trajectory(i) for i in range(len(run))])


def _same(traj_a, traj_b) -> bool:
    return traj_a.max_abs_difference(traj_b) == 0.0 and traj_a.status == traj_b.status


@pytest.mark.parametrize("kind", ["flip", "zero"])
def test_damage_never_gives_wrong_numbers(recorded, tmp_path, kind):
    """One bit flipped (or 32 bytes zeroed) at 24 places spread over the file: each read either
    raises RecordingError naming the file, or returns exactly the undamaged numbers."""
    size = len(recorded["bytes"])
    silent, raised = [], 0
    for off in np.linspace(64, size - 40, 24).astype(int):
        path = _damaged(recorded, tmp_path, [(kind, int(off))])
        try:
            config, xml, eps, trajs = _read_all(path)
        except RecordingError as exc:
            assert path.name in str(exc), str(exc)
            raised += 1
            continue
        same = (config == recorded["config"] and xml == recorded["xml"]
                and eps == recorded["episodes"] and len(trajs) == len(recorded["trajs"])
                and all(_same(a, b) for a, b in zip(trajs, recorded["trajs"], strict=True)))
        if not same:
            silent.append(int(off))
    assert not silent, f"wrong numbers returned without an error after damage at {silent}"
    assert raised > 0


def test_intact_episodes_of_a_damaged_file_still_read(recorded, tmp_path):
    """Damage inside episode 4's bytes: either read_run refuses the file with a message, or the
    other episodes' trajectories read back exactly and episode 4's equals the original or
    raises."""
    path = _damaged(recorded, tmp_path, [("flip", _middle_of(recorded, 4))])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        try:
            run = read_run(path)
        except RecordingError as exc:     # refused whole (the damage hit an index record)
            assert path.name in str(exc)
            return
    for i in range(len(recorded["trajs"])):
        try:
            traj = run.trajectory(i)
        except RecordingError:
            assert i == 4
            continue
        assert _same(traj, recorded["trajs"][i]), i


@pytest.mark.parametrize("kind", ["flip", "zero"])
def test_the_damaged_episode_is_named(recorded, tmp_path, kind):
    path = _damaged(recorded, tmp_path, [(kind, _middle_of(recorded, 4))])
    with pytest.raises(RecordingError, match="episode 4"):
        _read_all(path)


def test_every_damaged_episode_is_named(recorded, tmp_path):
    path = _damaged(recorded, tmp_path, [("flip", _middle_of(recorded, 2)),
                                         ("zero", _middle_of(recorded, 6))])
    with pytest.raises(RecordingError) as err:
        read_run(path, validate=True)
    assert "episode 2" in str(err.value) and "episode 6" in str(err.value)


def _cli(module: str, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", module, *args], env=env(),
                          capture_output=True, text=True, timeout=300)


def test_replay_verify_of_a_damaged_file_refuses_with_a_message(recorded, tmp_path):
    path = _damaged(recorded, tmp_path, [("flip", _middle_of(recorded, 4))])
    proc = _cli("arm26.replay", str(path), "--verify")
    assert proc.returncode != 0
    assert "Traceback" not in proc.stderr and path.name in proc.stderr
    assert "error:" in proc.stderr or "FAILED" in proc.stdout
    # every episode it reports on is either intact and "ok", or the damaged one (never "ok")
    for ln in proc.stdout.splitlines():
        if ln.startswith("episode"):
            assert ln.endswith("ok") != ln.startswith("episode     4"), ln


def test_replay_verify_names_the_damaged_episode_and_checks_the_rest(recorded, tmp_path):
    path = _damaged(recorded, tmp_path, [("flip", _middle_of(recorded, 4))])
    proc = _cli("arm26.replay", str(path), "--verify")
    assert proc.returncode != 0 and "episode 4: damaged" in proc.stderr
    assert "episode     4: DAMAGED" in proc.stdout
    for i in (0, 1, 2, 3, 5, 6, 7):
        assert f"episode {i:>5}: max |difference| = 0" in proc.stdout
    assert "FAILED" in proc.stdout and "damaged, not verified: episode(s) 4" in proc.stdout


@pytest.mark.parametrize("where", ["episode", "summary section"])
def test_resume_of_a_damaged_file_recovers_or_refuses(recorded, tmp_path, where):
    """--resume with a larger budget on a file damaged inside episode 4 or near its end
    (summary section): either it refuses with a message naming the file and leaves the file
    as it was, or it keeps an exact prefix and continues."""
    off = _middle_of(recorded, 4) if where == "episode" else len(recorded["bytes"]) - 60
    path = _damaged(recorded, tmp_path, [("zero", off)])
    before = path.read_bytes()
    proc = _cli("arm26.run", "--resume", str(path), "--iters", "7", "--quiet", "--no-figures")
    assert "Traceback" not in proc.stderr
    if proc.returncode != 0:
        assert path.name in proc.stderr, proc.stderr
        assert path.read_bytes() == before, "a refused resume changed the file"
        return
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        run = read_run(path)
    assert len(run) == 10
    kept = [dict(e) for e in run.episodes[:8]]
    for a, b in zip(kept, recorded["episodes"], strict=True):
        assert (a["u"], a["J_total"]) == (b["u"], b["J_total"])
