"""Python's ``math.hypot`` in a compiled kernel, to the bit: ``python_hypot``.

The residual env's gate (``agents.residual``) opens on ``math.hypot`` of the base's CoM error.
Its compiled period must compute the same number, and numba's ``math.hypot`` is the C
library's, which differs from Python's in the last bit for 0.6 % of CoM-sized arguments
(11,555 of 2,000,000 pairs drawn with a 5 cm spread, measured on CPython 3.11.7). CPython
computes ``hypot(x, y)`` (``vector_norm`` in ``Modules/mathmodule.c``) as

    m = max(|x|, |y|),  s = 2^-e  with m = f 2^e, 0.5 <= f < 1   (a lossless scaling)
    h = sqrt(sum (s x_i)^2)   with the sum accumulated exactly (below)
    h = h + r / (2 h)         one Newton correction, r = the exact sum - h^2
    hypot = h / s

and the versions differ in how they accumulate, which moves the last bit in ~0.4 % of pairs:

- 3.10 and 3.11: each s x_i split into hi + lo (Veltkamp, 2^27 + 1), hi^2, 2 hi lo and lo^2
  summed with their rounding errors carried in three compensation terms, r likewise from
  -h^2; for m below 2^-1024, where the scaling would overflow, the plain sum of (x_i / m)^2
  with one compensation term, times m;
- 3.12 and later: each (s x_i)^2 as an exact product pair (fma, or Dekker's product: the same
  pair) added with an exact two-sum, two compensation terms, r likewise from -h^2; for m
  below 2^-1024 the arguments divided by the smallest normal, the same computation, the
  result multiplied back.

``python_hypot`` is the running interpreter's variant with the same operations in the same
order, special values included (an infinite argument gives inf, else a NaN gives NaN); the
products' errors come from Dekker's product, which is exact where fma is. The variants were
checked in plain Python against ``math.hypot`` of CPython 3.10.13, 3.11.7, 3.12.1 and 3.13.0
on 600,128 pairs each (CoM errors, every magnitude, subnormal, special values; both orders), and
the compiled kernel on 1,500,064 pairs on each of them: no difference. ``REPRODUCES_MATH_HYPOT``
says whether this interpreter is one of ``REPRODUCED_VERSIONS``; the residual env's compiled
period uses the kernel only then (the loop elsewhere), and ``tests/test_residual_period.py``
checks the compiled kernel against this interpreter's ``math.hypot`` on 2M pairs.
"""

from __future__ import annotations

import math
import sys

from viscobal_env.jit import kernel

#: CPython minor versions whose ``math.hypot`` ``python_hypot`` reproduces (module docstring).
REPRODUCED_VERSIONS = ((3, 10), (3, 11), (3, 12), (3, 13))
#: Whether this interpreter's ``math.hypot`` is one that ``python_hypot`` reproduces.
REPRODUCES_MATH_HYPOT = sys.version_info[:2] in REPRODUCED_VERSIONS
#: Whether this interpreter has the 3.12 accumulation (a constant of the compiled kernel: numba
#: freezes it, and ``viscobal_env.jit`` keys the kernel cache on the Python version).
_EXACT_PRODUCTS = sys.version_info >= (3, 12)

#: Veltkamp's splitter for doubles, 2^27 + 1.
_SPLITTER = 134217729.0
#: The smallest normal double, 2^-1022.
_SMALLEST_NORMAL = 2.2250738585072014e-308


@kernel
def _split(a):
    """Veltkamp's split of a: (hi, lo) with hi + lo = a exactly, hi of at most 26 significant bits."""
    t = a * _SPLITTER
    hi = t - (t - a)
    return hi, a - hi


@kernel
def _two_product(a, b):
    """(a b rounded, its exact error): Dekker's product, the pair ``fma(a, b, -a b)`` gives."""
    p = a * b
    ah, al = _split(a)
    bh, bl = _split(b)
    return p, ((ah * bh - p) + ah * bl + al * bh) + al * bl


@kernel
def _norm_3_10(ax, ay, largest, exponent):
    """CPython 3.10-3.11's ``vector_norm`` for |x|, |y| > 0 finite, ``largest`` = their max = f 2^exponent."""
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
        hi, lo = _split(value * scale)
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
    hi, lo = _split(h)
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


@kernel
def _norm_3_12(ax, ay, largest, exponent):
    """CPython 3.12's ``vector_norm`` for |x|, |y| > 0 finite, ``largest`` = their max = f 2^exponent."""
    factor = 1.0
    if exponent < -1023:  # 2^-exponent would overflow: work on the arguments over the smallest normal
        ax = ax / _SMALLEST_NORMAL
        ay = ay / _SMALLEST_NORMAL
        exponent = math.frexp(largest / _SMALLEST_NORMAL)[1]
        factor = _SMALLEST_NORMAL
    scale = math.ldexp(1.0, -exponent)
    csum = 1.0
    frac1 = 0.0
    frac2 = 0.0
    for value in (ax, ay):
        v = value * scale
        hi, lo = _two_product(v, v)
        total = csum + hi
        frac2 += hi - (total - csum)  # the two-sum's error (|csum| >= |hi|)
        csum = total
        frac1 += lo
    h = math.sqrt(csum - 1.0 + (frac1 + frac2))
    hi, lo = _two_product(-h, h)
    total = csum + hi
    frac2 += hi - (total - csum)
    csum = total
    frac1 += lo
    v = csum - 1.0 + (frac1 + frac2)
    h += v / (2.0 * h)
    return factor * (h / scale)


@kernel
def python_hypot(x, y):
    """``math.hypot(x, y)`` of this interpreter (CPython 3.10-3.13), bit for bit (module docstring)."""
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
    if _EXACT_PRODUCTS:
        return _norm_3_12(ax, ay, largest, exponent)
    return _norm_3_10(ax, ay, largest, exponent)
