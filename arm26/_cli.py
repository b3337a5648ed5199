"""What every ``python -m arm26.X`` entry point does around its ``main``."""

from __future__ import annotations

import os
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import NoReturn


def unwritable_folder(path: str | Path) -> str | None:
    """None if ``path`` is a folder (created if missing) in which this process can create
    files; otherwise why not, naming it. Checked before any simulation starts."""
    p = Path(path)
    try:
        p.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=".arm26-write-test-", dir=p)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        return f"cannot write files in {p}: {exc.strerror or exc}"
    return None


def run(main: Callable[[], int]) -> NoReturn:
    """Exit with ``main()``'s code; headless matplotlib; a closed output pipe (``... | head``)
    ends the command quietly (exit 141, as a shell reports SIGPIPE) instead of a traceback."""
    os.environ.setdefault("MPLBACKEND", "Agg")
    try:
        code = main()
        sys.stdout.flush()
    except BrokenPipeError:
        # Python flushes stdout again at exit; point it at devnull so that this flush is quiet
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        code = 141
    sys.exit(code)
