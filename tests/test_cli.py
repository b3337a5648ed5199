"""The entry points' common wrapper (arm26._cli): exit code of main, a closed output pipe ends
quietly."""

from __future__ import annotations

import subprocess
import sys


def _run(code: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=60)


def test_exit_code_of_main():
    assert _run("from arm26._cli import run; run(lambda: 3)").returncode == 3


def test_closed_pipe_is_quiet():
    p = _run("from arm26._cli import run\n"
             "def main():\n"
             "    print('x')\n"
             "    raise BrokenPipeError\n"
             "run(main)")
    assert p.returncode == 141
    assert "Traceback" not in p.stderr and p.stderr == ""


def test_a_real_pipe_into_head(tmp_path):
    """python -m arm26.paper --list | head -1: the first line, no traceback."""
    proc = subprocess.Popen([sys.executable, "-m", "arm26.paper", "--list", "--out",
                             str(tmp_path)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    first = proc.stdout.readline()
    proc.stdout.close()
    err = proc.stderr.read()
    proc.wait(timeout=60)
    assert first.startswith("51 runs")
    assert "Traceback" not in err and proc.returncode in (0, 141)
