"""The live path's small pure parts at their edges (found by mutmut, benchmarks/mutation.md), each against a value
written out by hand."""

from __future__ import annotations

import numpy as np

from maghand.live.plausibility import finite_list


def test_finite_list_rounds_to_the_decimals_asked_for():
    assert finite_list(np.array([0.1234567, -2.71828, np.nan]), 3) == [0.123, -2.718, None]
    assert finite_list(np.array([1.25, 1.35]), 1) == [1.2, 1.4]  # numpy rounds half to even, on the stored double
