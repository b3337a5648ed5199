"""MuJoCo's C entry points for the compiled episode loops of sim.py.

numba calls them as external symbols (``EXTERNAL``: the addresses are registered with LLVM
under an ``arm26_`` name at import, which also lets the cached code link), so one compiled call
runs a whole episode, or a chunk of one, without the Python interpreter: per evaluation
MuJoCo's position/velocity stages, the muscle kernel and MuJoCo's acceleration stage. (Passed
as ctypes-function arguments instead, they cost ~0.6 ms a kernel call, because numba types such
arguments in Python every time.) The library is the very ``libmujoco`` that the ``mujoco``
Python package loaded (same process, same handle), and ``MjModel._address`` /
``MjData._address`` are the raw struct pointers of the bindings' objects.
"""

from __future__ import annotations

import ctypes
import functools
import glob
import os

import llvmlite.binding as _llvm
import mujoco
from numba import types as _nt


@functools.lru_cache(maxsize=1)
def _library() -> ctypes.CDLL:
    folder = os.path.dirname(mujoco.__file__)
    candidates = sorted(glob.glob(os.path.join(folder, "libmujoco.so*")) +
                        glob.glob(os.path.join(folder, "libmujoco*.dylib")) +
                        glob.glob(os.path.join(folder, "mujoco*.dll")))
    if not candidates:
        raise RuntimeError(f"cannot find the MuJoCo shared library next to {mujoco.__file__}")
    # RTLD_NOLOAD-like behaviour: the bindings already loaded it, so this returns that handle
    return ctypes.CDLL(candidates[0])


def _external(name: str, n_int: int = 0):
    """name as an external function of compiled code: void f(mjModel*, mjData*, int...)."""
    _llvm.add_symbol("arm26_" + name, ctypes.cast(getattr(_library(), name), ctypes.c_void_p).value)
    return _nt.ExternalFunction("arm26_" + name,
                                _nt.void(_nt.intp, _nt.intp, *([_nt.intc] * n_int)))


#: mj_fwdPosition, mj_fwdVelocity, mj_sensorPos, mj_sensorVel, mj_forwardSkip as numba
#: external functions (pointers as intp).
EXTERNAL = (_external("mj_fwdPosition"), _external("mj_fwdVelocity"),
            _external("mj_sensorPos"), _external("mj_sensorVel"),
            _external("mj_forwardSkip", 2))
