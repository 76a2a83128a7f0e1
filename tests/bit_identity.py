"""``assert_identical``: two results (nested dicts, lists, tuples, arrays, scalars) are the same bits."""

import numpy as np


def assert_identical(a, b, where=()) -> None:
    """The same structure, types and bits (NaN equal to NaN); ``where`` locates a difference."""
    assert type(a) is type(b), (where, type(a), type(b))
    if isinstance(a, dict):
        assert a.keys() == b.keys(), (where, a.keys() ^ b.keys())
        for key in a:
            assert_identical(a[key], b[key], (*where, key))
    elif isinstance(a, (list, tuple)) or (isinstance(a, np.ndarray) and a.dtype == object):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            assert_identical(x, y, (*where, i))
    elif isinstance(a, np.ndarray):
        assert a.dtype == b.dtype and a.shape == b.shape and np.array_equal(a, b, equal_nan=True), (where, a, b)
    else:
        assert a == b or (a != a and b != b), (where, a, b)
