"""Deterministic kill points for subprocess tests, without hooks in the product code.

* :func:`run_cli` starts ``python -m <module> ARGS`` in a subprocess, optionally
  - ``signal_after=(n, sig)``: the process sends itself ``sig`` right after its n-th
    ``RunWriter.write_episode`` call has returned (counted in this process), i.e. at a known
    point instead of a sleep racing the simulation;
  - ``fsize=N``: ``RLIMIT_FSIZE`` = N bytes from the start of the run (set just before the
    module's main runs, after the imports): the process dies by SIGXFSZ exactly when a file
    it writes would grow past byte N - inside ``write_episode``, between the chunk writes of
    one episode, wherever byte N falls;
  - ``fsize_ignore=True`` (with ``fsize``): SIGXFSZ ignored, so the write fails with EFBIG
    instead - a full disk as the writer sees it.
Only public interfaces are used: the CLIs and ``arm26.recording.RunWriter.write_episode``.
"""

from __future__ import annotations

import os
import subprocess
import sys
import warnings
from pathlib import Path

_BOOT = r"""
import os, resource, runpy, signal, sys
n, sig, fsize, ignore = (int(x) for x in sys.argv[1:5])
log, module, args = sys.argv[5], sys.argv[6], sys.argv[7:]
import glob
import arm26.recording as rec
real = rec.RunWriter.write_episode
count = [0]
def write_episode(self, index, traj, summary):
    out = real(self, index, traj, summary)
    count[0] += 1
    if log:   # "<index> <bytes of the run files>" once the episode's write has returned
        size = sum(os.path.getsize(f) for f in glob.glob("**/*.mcap", recursive=True))
        with open(log, "a") as f:
            f.write(f"{index} {size}\n")
    if count[0] == n:
        os.kill(os.getpid(), sig)
    return out
rec.RunWriter.write_episode = write_episode
resource.setrlimit(resource.RLIMIT_CORE, (0, 0))
# Python ignores SIGXFSZ from the start; restore the default (death) unless asked to ignore
signal.signal(signal.SIGXFSZ, signal.SIG_IGN if ignore else signal.SIG_DFL)
if fsize > 0:
    resource.setrlimit(resource.RLIMIT_FSIZE, (fsize, fsize))
sys.argv = [module] + args
runpy.run_module(module, run_name="__main__", alter_sys=True)
"""


def env() -> dict:
    """The test process's environment (PYTHONPATH included: a worktree run tests itself)."""
    e = dict(os.environ, MPLBACKEND="Agg")
    here = str(Path(__file__).resolve().parents[1])
    paths = [p for p in e.get("PYTHONPATH", "").split(os.pathsep) if p]
    if here not in paths:
        e["PYTHONPATH"] = os.pathsep.join([here, *paths])
    return e


def run_cli(module: str, args: list[str], cwd: Path, *, signal_after: tuple[int, int] | None = None,
            fsize: int = 0, fsize_ignore: bool = False, log: Path | None = None,
            timeout: float = 600) -> subprocess.CompletedProcess:
    """``log``: a file that gets a line "<episode index> <bytes of *.mcap under cwd>" after
    every returned write_episode (so a test knows which episodes were complete at a kill and
    where the episodes' bytes begin and end)."""
    n, sig = signal_after if signal_after is not None else (0, 0)
    argv = [sys.executable, "-c", _BOOT, str(n), str(int(sig)), str(int(fsize)),
            str(int(fsize_ignore)), str(log or ""), module, *args]
    return subprocess.run(argv, cwd=cwd, env=env(), capture_output=True, text=True,
                          timeout=timeout)


def episodes(path: Path) -> list[dict]:
    from arm26.recording import read_run

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return read_run(path).episodes


def sequence(path: Path) -> list[tuple]:
    """(u, J_total) of every episode, the numbers a resumed run must reproduce."""
    return [(tuple(e["u"]), e["J_total"]) for e in episodes(path)]


def logged(log: Path) -> list[tuple[int, int]]:
    """(episode index, run-file bytes) lines of a ``log`` (empty if none was written)."""
    if not log.exists():
        return []
    return [tuple(int(x) for x in ln.split()) for ln in log.read_text().splitlines()]
