"""How the project compiles its numeric code (the model, the kernel, the supervisor, the
ray casting): numba's `njit`, cached on disk, with numpy's error model.

Under numba's default (Python's) error model every division first tests its divisor for
zero, to raise ZeroDivisionError; numpy's gives inf or nan instead (an integer division:
0), as numpy does.  The results are bit for bit the same wherever no divisor is zero
(the code never divides by one: low speeds take the kinematic model, parameters that
would are refused where they are read), and the model step is a third faster without
the tests.
"""

from __future__ import annotations

import numba


def jit(fn=None, **options):
    """`numba.njit(cache=True, error_model="numpy", **options)`, bare (`@jit`) or with
    options (`@jit(parallel=True)`)."""
    options = {"cache": True, "error_model": "numpy", **options}
    return numba.njit(**options) if fn is None else numba.njit(fn, **options)


def direct(dispatcher, args):
    """`dispatcher`'s compiled function for the types of `args`, to call without numba's
    dispatch (which types every argument at every call: a microsecond for thirty of
    them).  Only for arguments whose types never change between calls."""
    if not hasattr(dispatcher, "compile"):          # NUMBA_DISABLE_JIT=1: a plain function
        return dispatcher
    return dispatcher.compile(tuple(map(dispatcher.typeof_pyval, args)))
