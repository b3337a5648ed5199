"""What every ``python -m arm26.X`` entry point does around its ``main``."""

from __future__ import annotations

import os
import sys
from collections.abc import Callable
from typing import NoReturn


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
