"""Python's ``math.hypot`` in a compiled kernel, to the bit: ``python_hypot``.

The residual env's gate (``agents.residual``) opens on ``math.hypot`` of the base's CoM error.
Its compiled period must compute the same number, and numba's ``math.hypot`` is the C
library's, which differs from Python's in the last bit for 0.6 % of CoM-sized arguments
(11,555 of 2,000,000 pairs drawn with a 5 cm spread, measured on CPython 3.11.7). CPython 3.10
and 3.11 compute ``hypot(x, y)`` (``vector_norm`` in ``Modules/mathmodule.c``) as

    m = max(|x|, |y|),  s = 2^-e  with m = f 2^e, 0.5 <= f < 1   (a lossless scaling)
    h = sqrt(sum (s x_i)^2)   accumulated exactly: each s x_i split into hi + lo (Veltkamp,
                              2^27 + 1), hi^2, 2 hi lo and lo^2 summed with their rounding
                              errors carried in three compensation terms
    h = h + r / (2 h)         one Newton correction, r = the exactly accumulated sum - h^2
    hypot = h / s

(and, for a larger magnitude below 2^-1024, where the scaling would overflow, the plain sum of
the squares of x_i / m with one compensation term, times m). ``python_hypot`` is that
computation with the same operations in the same order, special values included (an infinite
argument gives inf, else a NaN gives NaN). CPython 3.12 changed the algorithm (its products
and sums are accumulated otherwise), so the kernel reproduces ``math.hypot`` only on the
versions of ``REPRODUCED_VERSIONS``; ``REPRODUCES_MATH_HYPOT`` says whether this interpreter is
one, and the residual env's compiled period uses the kernel only then
(``tests/test_residual_period.py`` checks it against ``math.hypot`` on a million pairs of every
magnitude, subnormal ones and the special values).
"""

from __future__ import annotations

import math
import sys

from viscobal_env.jit import kernel

#: CPython minor versions whose ``math.hypot`` ``python_hypot`` reproduces (the 3.10-3.11 algorithm).
REPRODUCED_VERSIONS = ((3, 10), (3, 11))
#: Whether this interpreter's ``math.hypot`` is the one ``python_hypot`` reproduces.
REPRODUCES_MATH_HYPOT = sys.version_info[:2] in REPRODUCED_VERSIONS

#: Veltkamp's splitter for doubles, 2^27 + 1.
_SPLITTER = 134217729.0


@kernel
def python_hypot(x, y):
    """``math.hypot(x, y)`` of CPython 3.10-3.11, bit for bit (module docstring)."""
    ax = abs(x)
    ay = abs(y)
    largest = 0.0
    if ax > largest:
        largest = ax
    if ay > largest:
        largest = ay
    if largest == math.inf:
        return largest
    if math.isnan(ax) or math.isnan(ay):
        return math.nan
    if largest == 0.0:
        return largest
    exponent = math.frexp(largest)[1]
    csum = 1.0
    frac1 = 0.0
    if exponent < -1023:  # 2^-exponent would overflow: divide by the larger magnitude instead
        for value in (ax, ay):
            v = value / largest
            v = v * v
            old = csum
            csum += v
            frac1 += (old - csum) + v
        return largest * math.sqrt(csum - 1.0 + frac1)
    scale = math.ldexp(1.0, -exponent)
    frac2 = 0.0
    frac3 = 0.0
    for value in (ax, ay):
        v = value * scale
        t = v * _SPLITTER
        hi = t - (t - v)
        lo = v - hi
        v = hi * hi
        old = csum
        csum += v
        frac1 += (old - csum) + v
        v = 2.0 * hi * lo
        old = csum
        csum += v
        frac2 += (old - csum) + v
        frac3 += lo * lo
    h = math.sqrt(csum - 1.0 + (frac1 + frac2 + frac3))
    t = h * _SPLITTER
    hi = t - (t - h)
    lo = h - hi
    v = -hi * hi
    old = csum
    csum += v
    frac1 += (old - csum) + v
    v = -2.0 * hi * lo
    old = csum
    csum += v
    frac2 += (old - csum) + v
    v = -lo * lo
    old = csum
    csum += v
    frac3 += (old - csum) + v
    v = csum - 1.0 + (frac1 + frac2 + frac3)
    return (h + v / (2.0 * h)) / scale
