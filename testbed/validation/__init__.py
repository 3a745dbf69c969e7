"""Physics validation of the Joule risk (``testbed validate``).

- :mod:`~testbed.validation.cases`: :class:`ValidationCase` (obstacle type, H, v, angle) built
  into worlds/scenarios in code; the full and quick sweeps.
- :mod:`~testbed.validation.runner`: :func:`run_case` (car at a fixed command, lidar + mapper,
  impact detector) -> impact rows.
- :mod:`~testbed.validation.executor`: :func:`execute` serially, in local processes or on Ray.
- :mod:`~testbed.validation.store`: resumable ``cases.csv`` / ``impacts.csv``.
- :mod:`~testbed.validation.fit`: ratio statistics, the fitted effective-mass model (pure numpy).
- :mod:`~testbed.validation.closed_loop`: cached closed-loop runs and their threshold check.
- :mod:`~testbed.validation.report` / :mod:`~testbed.validation.sweep`: findings, plots,
  ``summary.md``; :func:`~testbed.validation.sweep.validate` ties it together.
"""
