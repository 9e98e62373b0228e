"""Compiled step kernels: numba's ``njit`` with the project's settings.

The arithmetic of one side's step (kinematics, nominal model, observer,
controller) is written once, in plain Python on floats, and compiled by numba:
at 3 x 3 the interpreter's per-operation cost is most of a step, and the
lockstep target (20x real time) is out of reach without compiling it.

- ``cache=True``: compiled once per machine, into ``__pycache__``; later
  processes load it in milliseconds.
- no ``fastmath``: IEEE arithmetic, the same results as the same code run as
  Python (``tests/test_jit.py`` compares both).
- ``BILATERAL_NO_JIT=1`` (or numba's own ``NUMBA_DISABLE_JIT=1``) runs the
  kernels as the plain Python they are, for a debugger or a profiler.
"""
from __future__ import annotations

import os

if os.environ.get("BILATERAL_NO_JIT", "") not in ("", "0"):
    os.environ["NUMBA_DISABLE_JIT"] = "1"

import numba  # noqa: E402

JIT_ENABLED = not numba.config.DISABLE_JIT


# (source file with "/" separators, name) of every kernel, for the bench's profile
KERNELS: set[tuple[str, str]] = set()


# every kernel's numba dispatcher (its ``signatures`` are the versions compiled so far)
DISPATCHERS: list = []


def kernel(fn):
    """A step kernel: compiled with numba (cached on disk), or plain Python when JIT is off."""
    KERNELS.add((fn.__code__.co_filename.replace("\\", "/"), fn.__name__))
    compiled = numba.njit(cache=True)(fn)
    DISPATCHERS.append(compiled)
    return compiled
