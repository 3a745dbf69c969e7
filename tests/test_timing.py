"""The per-step time statistics the run result and the benchmarks report."""

from __future__ import annotations

import math

import pytest

from testbed.timing import step_stats


def test_step_stats_are_the_linear_percentiles_of_the_values() -> None:
    # 1, 2, 3, 4 ms, linear interpolation between ranks: p50 between the middle two
    s = step_stats([4.0, 1.0, 3.0, 2.0])
    assert s["p50"] == pytest.approx(2.5, abs=1e-12)
    assert s["p99"] == pytest.approx(3.97, abs=1e-12)  # rank 0.99 * 3 = 2.97: 3 + 0.97 * (4 - 3)
    assert (s["max"], s["mean"], s["n"]) == (4.0, 2.5, 4)


def test_step_stats_of_nothing_are_nan_with_a_zero_count() -> None:
    s = step_stats([])
    assert s["n"] == 0 and all(math.isnan(s[k]) for k in ("p50", "p99", "max", "mean"))
