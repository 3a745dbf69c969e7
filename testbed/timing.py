"""Percentiles of per-step wall times, in the one form the run result and the benchmarks
report them (``p50``, ``p99``, ``max``, ``mean`` and the count ``n``)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


def step_stats(values: Sequence[float]) -> dict[str, float]:
    """``{"p50", "p99", "max", "mean", "n"}`` of ``values`` (NaN statistics and ``n`` 0 for
    none)."""
    a = np.asarray(values, float)
    if a.size == 0:
        return {"p50": float("nan"), "p99": float("nan"), "max": float("nan"),
                "mean": float("nan"), "n": 0}
    return {
        "p50": float(np.percentile(a, 50)),
        "p99": float(np.percentile(a, 99)),
        "max": float(a.max()),
        "mean": float(a.mean()),
        "n": int(a.size),
    }
