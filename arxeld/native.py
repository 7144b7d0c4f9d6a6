"""Loading arxeld's compiled helpers (C files built by ``pip install``) with ctypes.

Each helper has a numpy twin that gives the same result, only slower, so a machine
without a C compiler still installs and runs arxeld. ``ARXELD_KERNEL=0`` in the
environment leaves every helper unloaded: that is how the tests and the benchmarks
compare the two.
"""

from __future__ import annotations

import ctypes
import importlib.util
import os
import warnings

import numpy as np


def _array(dtype: type) -> type:
    """An argument type for a C-ordered numpy array of ``dtype``, passed as its address.
    numpy's own ``ndpointer`` passes arrays through a ctypes cast that leaves a reference
    cycle: every array handed to C then stays in memory until the garbage collector runs."""
    def from_param(cls, a):
        if not isinstance(a, np.ndarray) or a.dtype != dtype or not a.flags.c_contiguous:
            raise TypeError(f"a C-ordered {np.dtype(dtype)} array is needed, not {type(a).__name__}")
        return ctypes.c_void_p(a.ctypes.data)
    return type(f"{np.dtype(dtype)}_array", (), {"from_param": classmethod(from_param)})


F64, I64, U8 = _array(np.float64), _array(np.int64), _array(np.uint8)


def load(module: str, functions: dict[str, tuple[object, list]], what: str) -> ctypes.CDLL | None:
    """The built extension ``module`` with each of ``functions`` given its (restype,
    argtypes), or None: switched off, not built, or a stale build that lacks a function
    (then with a warning that says how to build it again)."""
    if os.environ.get("ARXELD_KERNEL", "1") == "0":
        return None
    spec = importlib.util.find_spec(module)
    if spec is None or spec.origin is None:
        return None
    try:
        lib = ctypes.CDLL(spec.origin)
        for name, (restype, argtypes) in functions.items():
            fn = getattr(lib, name)
            fn.restype, fn.argtypes = restype, argtypes
    except (OSError, AttributeError) as exc:
        warnings.warn(f"{spec.origin}: the compiled {what} cannot be loaded ({exc}); using numpy, several times "
                      "slower (fix: pip install -e . to build it again)", stacklevel=3)
        return None
    return lib
