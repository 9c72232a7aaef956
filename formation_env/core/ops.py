"""The shared building blocks of the step's formulas, for both backends.

Every per-element formula of a step (robot.py, control.py, formation.py, zones.py,
measures.py) is one plain Python function marked :func:`elementwise`: it uses only ``+ - * /``,
comparisons, ``np.minimum``, ``np.maximum`` and the elementary functions below (``sqrt``,
``sin``, ``cos``, ``mod``, ``select``, ``clip``: numpy's, compiled as libm's scalar calls).
The numpy backend calls it on whole ``(B, N)`` arrays; the numba backend (kernels.py) compiles
that very function and calls it on one element inside its loops.  So one source line defines
both backends' numbers, in the same order of operations, and they agree bit for bit: numba
compiles without fastmath (IEEE, no reassociation, no fused multiply-add), and numpy's float64
``sqrt``, ``sin``, ``cos`` and ``mod`` give libm's bits here (``tests/test_kernels.py``).
Numpy's vectorised ``tanh``, ``exp``, ``arctan2`` and ``power`` do not, so no compiled formula
uses them (``x * x``, not ``x**2``).  One more difference: ``np.maximum``/``np.minimum`` of two
zeros of opposite signs may give either zero in numpy, so no formula compares with a bound that
can be zero.

Sums over robots are sequential, left to right (:func:`sequential_sum`; the kernels loop in the
same order), so they do not depend on numpy's pairwise summation or on memory layout.
"""

from __future__ import annotations

import math

import numpy as np

# Elementary functions: numpy's to Python; compiled, the scalar libm calls (numba's numpy ufuncs
# of scalars are slower: np.where builds arrays, and np.sin beside np.cos is not fused into one
# sincos call).  The same bits: tests/test_kernels.py.


def sqrt(x):
    return np.sqrt(x)


def sin(x):
    return np.sin(x)


def cos(x):
    return np.cos(x)


def mod(x, y):
    """``np.mod``; compiled, ``x`` itself where ``0 < x < y`` (what ``np.mod`` returns there:
    the remainder of a number below the divisor), skipping a slow call."""
    return np.mod(x, y)


def select(condition, a, b):
    """``a`` where ``condition`` holds, else ``b`` (``np.where``)."""
    return np.where(condition, a, b)


def clip(x, low, high):
    """``x`` clipped into ``[low, high]``; NaN stays NaN.  Compiled, as comparisons (the same
    result for bounds that are not zero, see above)."""
    return np.minimum(np.maximum(x, low), high)


try:  # a plain function to Python, compiled into any numba kernel that calls it
    from numba.extending import overload, register_jitable
except ModuleNotFoundError as exc:  # numba is optional (the ``fast`` extra)
    if exc.name.partition(".")[0] not in ("numba", "llvmlite"):
        raise

    def elementwise(fn=None, *, inline=True):
        """Mark ``fn`` as a per-element formula (without numba: nothing to register)."""
        return (lambda f: f) if fn is None else fn
else:
    def elementwise(fn=None, *, inline=True):
        """Mark ``fn`` as a per-element formula: compiled into any numba function that calls it
        (and inlined there: calls with many arguments cost), and a plain function to Python.
        ``inline=False`` for a function with a branch called several times in one formula
        (numba's inliner warns about its variables)."""
        if fn is None:
            return lambda f: elementwise(f, inline=inline)
        return register_jitable(inline="always" if inline else "never")(fn)

    overload(sqrt)(lambda x: lambda x: math.sqrt(x))
    overload(sin)(lambda x: lambda x: math.sin(x))
    overload(cos)(lambda x: lambda x: math.cos(x))
    overload(mod)(lambda x, y: lambda x, y: x if 0.0 < x < y else np.mod(x, y))
    overload(select)(lambda condition, a, b: lambda condition, a, b: a if condition else b)
    overload(clip)(lambda x, low, high: lambda x, low, high: (
        high if x > high else (low if x < low else x)))


def sequential_sum(a, axis=-1):
    """Sum of ``a`` along ``axis``, strictly left to right from its first term (0 for none):
    ``np.add.accumulate`` adds in order whatever the memory layout, unlike ``np.sum``'s pairwise
    blocks.  The kernels' loops add in the same order (``kernels._sequential_sum``)."""
    a = np.asarray(a)
    if a.shape[axis] == 0:
        return np.zeros(np.delete(a.shape, axis if axis >= 0 else a.ndim + axis))
    return np.take(np.add.accumulate(a, axis), -1, axis)
