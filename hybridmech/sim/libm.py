"""sin, cos and pow of arrays by the C library, the same bits on every CPU.

numpy's own loops for these pick SIMD kernels by CPU at run time (its AVX-512 ones differ from the
others in the last bit), and what enters the simulation is carried by the loop into every logged
channel. MuJoCo calls the C library's functions; so does this module: through the compiled
library's loops where it is built, else through Python's ``math`` (the very same calls, slower).
"""

from __future__ import annotations

import math

import numpy as np


def _apply(name: str, scalar, special, x, *args) -> np.ndarray:
    from hybridmech.sim.native import fieldbus

    x = np.ascontiguousarray(x, dtype=float)
    out = np.empty_like(x)
    lib = fieldbus.library()
    if lib is None:

        def one(v):
            try:
                return scalar(v, *args)
            except (ValueError, OverflowError):  # where C returns NaN or ±inf, math raises: numpy's are C's
                with np.errstate(all="ignore"):
                    return float(special(v, *args))

        out.reshape(-1)[:] = [one(v) for v in x.reshape(-1).tolist()]
    else:
        getattr(lib, name)(x.ctypes.data, *args, out.ctypes.data, x.size)
    return out


def sin(x) -> np.ndarray:
    return _apply("hm_sin", math.sin, np.sin, x)


def cos(x) -> np.ndarray:
    return _apply("hm_cos", math.cos, np.cos, x)


def power(x, exponent: float) -> np.ndarray:
    """x ** exponent elementwise (an integer power of 2 or less numpy computes exactly anyway)."""
    return _apply("hm_pow", math.pow, np.power, x, float(exponent))
