"""Faults tried on purpose (issue 12, item 3): killed runs and studies, a full disk, an
unwritable output folder, bad models.

Kill points are deterministic and need no hooks in the product code (tests/_faultkit.py): a
subprocess either sends itself SIGKILL right after its n-th ``write_episode``, or runs under
``RLIMIT_FSIZE`` = N and dies by SIGXFSZ exactly when the run file would pass byte N - inside
an episode's chunk writes, in the header, in the footer. With SIGXFSZ ignored the same limit is
a full disk (EFBIG). After every kill the file holds an exact prefix of the uninterrupted run,
losing at most the episode in flight, and ``--resume`` ends with the uninterrupted run's
numbers. The reduced forms run in the default suite; ``-m slow`` runs 20 kills.

Damaged run files (bit flips, zeroed ranges) are in tests/test_faults_recording.py.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from _faultkit import env, logged, run_cli, sequence

import arm26
from arm26.model import default_model_path, load_model_from_string

#: 3 + 9 episodes of 0.3 s: ~15 kB each in the run file (the paper's eq. 7 mode: the task mode's
#: rest-posture constraint makes each ask slower and is not what these tests are about)
ARGS = ["--iters", "9", "--init", "3", "--duration", "0.3", "--constraint", "penalty",
        "--quiet", "--no-figures"]
RESUME = ["--quiet", "--no-figures"]


def _reference(where: Path, args: list[str]) -> dict:
    """The uninterrupted run: its (u, J_total) sequence and the run-file size after each
    episode (episode k's bytes lie between bounds[k-1] and bounds[k])."""
    log = where / "log"
    proc = run_cli("arm26.run", [*args, "--out", "out"], where, log=log)
    assert proc.returncode == 0, proc.stderr
    [mcap] = sorted((where / "out").glob("*.mcap"))
    seq = sequence(mcap)
    bounds = [size for _, size in logged(log)]
    assert len(seq) == len(bounds)
    return {"seq": seq, "bounds": bounds, "size": mcap.stat().st_size, "args": args}


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    ref = _reference(tmp_path_factory.mktemp("reference"), ARGS)
    assert len(ref["seq"]) == 12
    return ref


def _inside_episode(ref: dict, k: int, rng: np.random.Generator) -> int:
    """A byte offset in the middle 80 % of episode k's bytes (k >= 1)."""
    a, b = ref["bounds"][k - 1], ref["bounds"][k]
    return int(a + (b - a) * rng.uniform(0.1, 0.9))


def _check_prefix(mcap: Path, ref: dict, complete: int, what: str) -> int:
    """The file holds an exact prefix of the reference with at least the ``complete``
    episodes whose write had returned, at most one more (the one in flight); returns its
    length."""
    got = sequence(mcap)
    assert got == ref["seq"][:len(got)], f"{what}: wrong numbers in the file"
    assert complete <= len(got) <= complete + 1, f"{what}: {len(got)} of {complete} kept"
    return len(got)


def _kill_chain(tmp_path: Path, ref: dict, kills: list[tuple[str, int]]) -> list[str]:
    """Run, kill, resume, kill, ... then resume to the end; returns the fault-matrix lines.

    ``kills``: ("bytes", N) dies by SIGXFSZ at byte N of the run file; ("kill", n) sends
    SIGKILL right after the n-th episode this process writes."""
    out = tmp_path / "cut"
    mcap: Path | None = None
    kept = 0
    lines = []
    for k, (kind, value) in enumerate(kills):
        log = tmp_path / f"log{k}"
        args = ([*ref["args"], "--out", str(out)] if mcap is None
                else ["--resume", str(mcap), *RESUME])
        if kind == "bytes":
            proc = run_cli("arm26.run", args, tmp_path, fsize=value, log=log)
            expect = -signal.SIGXFSZ
        else:
            proc = run_cli("arm26.run", args, tmp_path, signal_after=(value, signal.SIGKILL),
                           log=log)
            expect = -signal.SIGKILL
        mcaps = sorted(out.glob("*.mcap"))
        if mcap is None and mcaps:
            [mcap] = mcaps
        what = f"kill {k} ({kind} {value})"
        if proc.returncode == 0:   # the limit lay beyond what was left, or nothing was left
            assert kind == "bytes" or kept == len(ref["seq"]), what
        else:
            assert proc.returncode == expect, f"{what}: {proc.returncode} {proc.stderr}"
        done = logged(log)
        complete = done[-1][0] + 1 if done else kept
        if mcap is None:                         # died in the header: nothing recorded yet
            assert complete == 0, what
            lines.append(f"{what}: died before the header was complete; no file, 0 episodes")
            continue
        now = _check_prefix(mcap, ref, complete, what)
        assert now >= kept, f"{what}: lost episodes written before this process"
        lines.append(f"{what}: exit {proc.returncode}; {now} episodes readable "
                     f"({complete} complete at the kill, {kept} before)")
        kept = now
    proc = run_cli("arm26.run", ["--resume", str(mcap), *RESUME], tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert sequence(mcap) == ref["seq"]
    lines.append(f"final --resume: exit 0, {len(ref['seq'])} episodes equal to the "
                 "uninterrupted run")
    return lines


def test_killed_run_resumes_to_the_uninterrupted_numbers(tmp_path, reference):
    """Reduced form: SIGXFSZ inside episode 3's writes, SIGKILL after 3 more episodes,
    SIGXFSZ inside a later episode's writes, then --resume to the end."""
    rng = np.random.default_rng(12)
    kills = [("bytes", _inside_episode(reference, 3, rng)), ("kill", 3),
             ("bytes", _inside_episode(reference, 9, rng))]
    for line in _kill_chain(tmp_path, reference, kills):
        print(line)


@pytest.mark.slow
def test_twenty_random_kills(tmp_path):
    """Long form: 20 kills at random moments, 14 at random bytes of the whole file (header,
    episodes, footer; some below what is already written) and 6 SIGKILLs after 1-2 episodes."""
    ref = _reference(tmp_path, ["--iters", "37", *ARGS[2:]])     # 3 + 37 episodes
    rng = np.random.default_rng(2026)
    kinds = ["bytes"] * 14 + ["kill"] * 6
    rng.shuffle(kinds)
    kills = [(kind, int(rng.integers(1000, ref["size"] + 2000)) if kind == "bytes"
              else int(rng.integers(1, 3))) for kind in kinds]
    for line in _kill_chain(tmp_path, ref, kills):
        print(line)


# --------------------------------------------------------------------------- a full disk
def test_full_disk_stops_with_the_file_named_then_resumes(tmp_path, reference):
    """EFBIG (RLIMIT_FSIZE with SIGXFSZ ignored: what a full disk looks like to the writer)
    inside episode 5, again inside episode 9 of the resumed run, then space again."""
    rng = np.random.default_rng(5)
    out = tmp_path / "out"
    log = tmp_path / "log1"
    proc = run_cli("arm26.run", [*ARGS, "--out", str(out)], tmp_path,
                   fsize=_inside_episode(reference, 5, rng), fsize_ignore=True, log=log)
    assert proc.returncode == 1, proc.stderr
    [mcap] = sorted(out.glob("*.mcap"))
    assert "File too large" in proc.stderr and str(mcap.resolve()) in proc.stderr
    assert f"continue with: python -m arm26.run --resume {mcap.resolve()}" in proc.stderr
    assert "Traceback" not in proc.stderr
    n = _check_prefix(mcap, reference, logged(log)[-1][0] + 1, "disk full")
    log = tmp_path / "log2"
    proc = run_cli("arm26.run", ["--resume", str(mcap), *RESUME], tmp_path,
                   fsize=_inside_episode(reference, 9, rng), fsize_ignore=True, log=log)
    assert proc.returncode == 1 and "--resume" in proc.stderr, proc.stderr
    m = _check_prefix(mcap, reference, logged(log)[-1][0] + 1, "disk full again")
    assert m > n
    proc = run_cli("arm26.run", ["--resume", str(mcap), *RESUME], tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert sequence(mcap) == reference["seq"]


def test_full_disk_before_the_header_is_complete(tmp_path):
    out = tmp_path / "out"
    proc = run_cli("arm26.run", [*ARGS, "--out", str(out)], tmp_path, fsize=1500,
                   fsize_ignore=True)
    assert proc.returncode == 1, proc.stderr
    assert "File too large" in proc.stderr and "was not created" in proc.stderr
    assert not list(out.glob("*.mcap"))


# --------------------------------------------------------------------------- killed study
TINY = ["--iters", "2", "--init", "2", "--repeats", "2", "--compare", "2", "--time-cap", "0.3",
        "--fixed-duration", "0.3", "--quiet"]


def _numbers(out: Path) -> dict:
    """study.json without what legitimately differs between two makings (when, where)."""
    s = json.loads((out / "study.json").read_text())
    s.pop("environment", None)
    text = json.dumps(s, sort_keys=True).replace(str(out), "OUT")
    return json.loads(text)


@pytest.fixture(scope="module")
def tiny_study_numbers(tmp_path_factory):
    out = tmp_path_factory.mktemp("tiny") / "study"
    proc = subprocess.run([sys.executable, "-m", "arm26.paper", "--out", str(out), *TINY],
                          env=env(), capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    return _numbers(out)


@pytest.mark.slow
@pytest.mark.parametrize("kill", [("kill", 37), ("bytes", 30_000)], ids=["sigkill", "sigxfsz"])
def test_killed_study_then_the_same_command(tmp_path, tiny_study_numbers, kill):
    """Long form: SIGKILL after the 37th episode (run 10 of 22, mid-run), or SIGXFSZ at byte
    30000 of the first run file: the same command again gives the same study.json numbers."""
    out = tmp_path / "study"
    kind, value = kill
    args = ["--out", str(out), *TINY]
    if kind == "kill":
        proc = run_cli("arm26.paper", args, tmp_path, signal_after=(value, signal.SIGKILL))
        assert proc.returncode == -signal.SIGKILL, proc.stderr
    else:
        proc = run_cli("arm26.paper", args, tmp_path, fsize=value)
        assert proc.returncode == -signal.SIGXFSZ, proc.stderr
    assert not (out / "study.json").exists()
    proc = run_cli("arm26.paper", args, tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert _numbers(out) == tiny_study_numbers


def test_killed_study_shard_then_the_same_command(tmp_path):
    """Reduced form: a shard of 2 runs (4 episodes each) killed by SIGKILL after its 6th
    episode (inside the second run); the same command again gives the runs of an
    uninterrupted shard, and the killed run kept its first episode."""
    from arm26.paper import main
    from arm26.study import Settings, plan, run_path, shard

    args = [*TINY, "--shard", "0/11"]
    runs = shard(plan(Settings(iters=2, n_init=2, repeats=2, compare=2, time_cap=0.3,
                                fixed_duration=0.3)), 0, 11)
    assert len(runs) == 2
    out = tmp_path / "cut"
    proc = run_cli("arm26.paper", ["--out", str(out), *args], tmp_path,
                   signal_after=(6, signal.SIGKILL))
    assert proc.returncode == -signal.SIGKILL, proc.stderr
    assert len(sequence(run_path(out, runs[0]))) == 4
    assert len(sequence(run_path(out, runs[1]))) == 2
    assert main(["--out", str(out), *args]) == 0
    whole = tmp_path / "whole"
    assert main(["--out", str(whole), *args]) == 0
    for r in runs:
        assert sequence(run_path(out, r)) == sequence(run_path(whole, r))


# --------------------------------------------------------------------------- output folder
def _read_only_folder(tmp_path: Path) -> tuple[Path, list[str]]:
    """A read-only folder and the command prefix that sees it so: chmod for a normal user;
    root ignores permission bits, so then a read-only bind mount in a private mount
    namespace (unshare), or skip."""
    ro = tmp_path / "ro"
    ro.mkdir()
    if os.geteuid() != 0:
        ro.chmod(0o555)
        return ro, []
    unshare = shutil.which("unshare")
    if unshare is None:
        pytest.skip("running as root without unshare: no read-only folder to test")
    prefix = [unshare, "-m", "sh", "-c", f'mount --bind -o ro "{ro}" "{ro}" && exec "$0" "$@"']
    probe = subprocess.run([*prefix, "sh", "-c", f'touch "{ro}/x"'], capture_output=True)
    if probe.returncode == 0 or (ro / "x").exists():
        pytest.skip("cannot make a read-only folder here")
    return ro, prefix


@pytest.mark.parametrize("module", ["arm26.run", "arm26.paper"])
def test_read_only_out_is_refused_before_any_simulation(tmp_path, module):
    ro, prefix = _read_only_folder(tmp_path)
    args = (ARGS if module == "arm26.run" else TINY)
    for out in (ro, ro / "missing" / "sub"):
        proc = subprocess.run([*prefix, sys.executable, "-m", module, *args, "--out", str(out)],
                              env=env(), capture_output=True, text=True, timeout=120)
        assert proc.returncode == 2, proc.stderr
        assert "Traceback" not in proc.stderr
        assert re.search(r"--out: cannot write files in .*" + re.escape(out.name), proc.stderr)
        assert "episodes" not in proc.stderr and not list(tmp_path.rglob("*.mcap*"))


@pytest.mark.parametrize("module", ["run", "paper"])
def test_out_under_a_file_is_refused_before_any_simulation(tmp_path, module, capsys,
                                                           monkeypatch):
    import importlib

    from arm26 import experiment

    main = importlib.import_module(f"arm26.{module}").main
    monkeypatch.setattr(experiment, "_simulate", lambda *a: pytest.fail("simulated"))
    (tmp_path / "f").write_text("x")
    out = tmp_path / "f" / "sub"
    assert main([*(ARGS if module == "run" else TINY), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert f"--out: cannot write files in {out}" in err


def test_unwritable_resume_folder_is_refused(tmp_path, default_model):
    from arm26.experiment import run_experiment

    ro, prefix = _read_only_folder(tmp_path)
    if os.geteuid() != 0:
        ro.chmod(0o755)
    mcap = run_experiment(default_model, iters=1, n_init=1, duration=0.3, out_dir=ro,
                          constraint="penalty",
                          fsync=False).path
    if os.geteuid() != 0:
        ro.chmod(0o555)
    proc = subprocess.run([*prefix, sys.executable, "-m", "arm26.run", "--resume", str(mcap),
                           *RESUME], env=env(), capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "--resume: cannot write files in" in proc.stderr, proc.stderr
    assert len(sequence(mcap)) == 2


# --------------------------------------------------------------------------- bad models
XML = default_model_path().read_text()


def _drop_muscle(xml: str, name: str) -> str:
    xml = re.sub(rf'\s*<spatial name="{name}">.*?</spatial>', "", xml, flags=re.S)
    xml = re.sub(rf'\s*<motor name="{name}"[^>]*/>', "", xml)
    return re.sub(rf'\s*<numeric name="muscle:{name}:[^"]*"[^>]*/>', "", xml)


@pytest.mark.parametrize("edit,names", [
    (lambda x: re.sub(r'\s*<spatial name="BEE">.*?</spatial>', "", x, flags=re.S),
     ["BEE", "not found"]),                                          # missing tendon
    (lambda x: x.replace('<site name="MEF_insertion" pos="0.0000 0 -0.0267"/>', ""),
     ["MEF_insertion"]),                                             # missing site
    (lambda x: x.replace('name="hand"', 'name="palm"'), ["'hand'"]),  # no hand site
    (lambda x: x.replace('<numeric name="muscle:MEF:F_max" data="1422"/>',
                         '<numeric name="muscle:MEF:F_max" data="1422"/>'
                         '<numeric name="muscle:MEF:D_SE" data="0"/>'),
     ["'MEF'", "D_SE", "(0, 5]", "C2 = 0"]),                          # parameter out of range
    (lambda x: x.replace('data="0.092"', 'data="-0.092"'), ["'MEF'", "l_CEopt"]),
    (lambda x: x.replace('mass="1.65"', 'mass="-1.65"'), ["'forearm'", "mass"]),  # negative mass
    (lambda x: x.replace('range="0 2.618"', 'range="2.0 2.618"'),
     ["joint 'elbow'", "1.5708", "[2, 2.618]", "keyframe 'start'"]),  # start posture impossible
    (lambda x: x.replace('<key name="start" qpos="0 1.5707963267948966"/>',
                         '<key name="start" qpos="3 1.5707963267948966"/>'),
     ["joint 'shoulder'", "= 3 rad"]),
    (lambda x: re.sub(r'\s*<motor name="BEE"[^>]*/>', "", x), ["'BEE'", "no motor"]),
    (lambda x: re.sub(r'\s*<numeric name="muscle:SAV:l_SEE0"[^>]*/>', "", x),
     ["'SAV'", "muscle:SAV:l_SEE0"]),
], ids=["no-tendon", "no-site", "no-hand", "D_SE-0", "negative-l_CEopt", "negative-mass",
        "joint-range", "start-keyframe", "no-motor", "missing-numeric"])
def test_bad_models_name_the_element(edit, names):
    bad = edit(XML)
    assert bad != XML
    with pytest.raises(ValueError) as err:
        load_model_from_string(bad)
    msg = str(err.value)
    for name in names:
        assert name in msg, msg


def test_a_five_muscle_model_loads_and_simulates_with_five_stimulations():
    """The number of muscles is free (docs/model.md); a 6-vector then names the 5 muscles."""
    model = load_model_from_string(_drop_muscle(XML, "BEE"))
    assert model.muscle_names == ("SAV", "SRV", "MEF", "MEE", "BEF")
    tr = arm26.simulate(model, [0.2] * 5, duration=0.1)
    assert tr.ok and tr.f_mtu.shape[1] == 5
    with pytest.raises(ValueError, match="5 entries.*SAV, SRV, MEF, MEE, BEF"):
        arm26.simulate(model, [0.2] * 6, duration=0.1)
