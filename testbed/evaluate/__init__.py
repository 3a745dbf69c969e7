"""Evaluation suites (``testbed evaluate SUITE``): many closed-loop runs, their metrics, the
aggregates and the reports.

- :mod:`~testbed.evaluate.suite`: the suite file (TOML) as validated frozen dataclasses.
- :mod:`~testbed.evaluate.matrix`: the suite expanded into :class:`RunSpec` rows (one run each).
- :mod:`~testbed.evaluate.executors`: the runs in long-lived job processes (local pool or Ray);
  each job builds a controller once per (name, options) and reuses it.
- :mod:`~testbed.evaluate.metrics`: one run's metrics from its result and its MCAP log.
- :mod:`~testbed.evaluate.store`: the per-run records in ``DIR/runs/`` (what ``--resume`` reads).
- :mod:`~testbed.evaluate.aggregate`: rates with Wilson intervals, scores, paired comparisons
  with an exact sign test, the suite's criteria.
- :mod:`~testbed.evaluate.report`: ``runs.csv`` (``runs.parquet``), ``summary.json``,
  ``summary.md``, plots, ``junit.xml``, ``--compare``.
- :mod:`~testbed.evaluate.evaluation`: ties it together
  (:func:`~testbed.evaluate.evaluation.evaluate`).

Importing this package imports nothing heavy: the modules import numpy, the simulator or
matplotlib only where they need them.
"""
