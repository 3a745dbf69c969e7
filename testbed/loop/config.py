"""Settings of one closed-loop run (what ``testbed run`` resolves from flags and the scenario)."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, Literal

from testbed.config import param, validate_fields
from testbed.errors import ConfigError


@dataclasses.dataclass(frozen=True)
class LogRates:
    """Logging periods; each must be an integer multiple of the physics step. (The NMPC and
    lidar periods are the scenario's ``run.control_period_s`` and ``run.lidar_period_s``.)

    Attributes:
        state_log_period_s: ``/vehicle/state`` and ``/tf`` period (>= 50 Hz).
        wheel_log_period_s: ``/wheels/contact`` period (>= 200 Hz; each message carries the peak
            of its interval).
        grid_log_period_s: ``/map/lambda`` and ``/map/elevation`` period (>= 2 Hz).
    """

    state_log_period_s: float = param(0.02, gt=0.0, le=0.02)
    wheel_log_period_s: float = param(0.005, gt=0.0, le=0.005)
    grid_log_period_s: float = param(0.5, gt=0.0, le=0.5)

    def __post_init__(self) -> None:
        validate_fields(self)


@dataclasses.dataclass(frozen=True)
class RunOptions:
    """One run. ``None`` means "the scenario's default".

    Attributes:
        scenario_path: scenario TOML file.
        risk_threshold_j: NMPC risk threshold r_threshold (Joule, >= 0).
        seed: seed of the run's only random generator (lidar noise); recorded in the log.
        duration_s: simulated-time limit (outcome "timeout" when reached).
        out_path: MCAP log file to write.
        lidar_backend: ``"embree"`` (static world, fast) or ``"pybullet"`` (sees every body).
        stop_patience_s: the car is "stopped for good" after this long at rest with a zero
            speed command short of the goal.
        gui: open the PyBullet GUI (needs a display).
        live: ``"[host:]port"``: also stream every topic to the Foxglove app over its
            WebSocket protocol while the run goes (:mod:`testbed.logs.live`, the extra
            ``live``), or None.
        log_points_every: which scans' clouds go to ``/lidar/points`` (most of a log's size,
            ~1.3 MB per simulated second): 1 (default) every scan, N every N-th scan (the
            run's first scan, then every N-th after it), 0 none. The map grids are logged the
            same either way.
        nmpc_time_budget_ms: wall-clock budget of one controller step (the NMPC's deadline:
            a plan from a later solve is not executed). The simulation waits for the
            controller, so by default the budget is generous and runs are reproducible
            whatever the machine's load; the solve times are logged in ``/control`` either
            way. Pass 80 (ms) to emulate the real-time deadline of the 100 ms control period.
        controller: which controller drives (:mod:`testbed.controllers`): a shipped name
            (``"nmpc"``, the default; ``"pure-pursuit"``, ``"speed-cap"``), an installed
            entry point of the group ``testbed.controllers``, or ``package.module:Class``.
        controller_options: the controller's options (its ``config_class`` fields).
        shield: verify every command with the exact risk model and fall back when it fails
            (:mod:`testbed.control.shield`); False runs the controller bare (still verified
            and logged).
        worker: where the recorder (log writing, wheel-contact analysis) and the perception
            (lidar, mapper) run: ``"process"`` (default) in a worker process beside the loop
            (:mod:`testbed.loop.worker`), ``"inline"`` in the loop's process. Same messages
            either way.
        map_latency_scans: the planner at time t plans on the map of the scan taken this many
            lidar periods before t (:class:`~testbed.loop.perception.MapLatency`). 1 (default):
            the mapper runs beside the planner, as on a robot, and the worker process can do it
            while the planner solves; 0: on the map of the scan taken at t (the mapper and the
            planner take turns).
    """

    scenario_path: Path
    out_path: Path
    risk_threshold_j: float | None = param(None, ge=0.0)
    seed: int | None = None
    duration_s: float | None = param(None, gt=0.0)
    lidar_backend: Literal["embree", "pybullet"] = "embree"
    stop_patience_s: float = param(3.0, gt=0.0)
    gui: bool = False
    live: str | None = None
    log_points_every: int = param(1, ge=0)
    nmpc_time_budget_ms: float = param(5000.0, gt=0.0)
    controller: str = "nmpc"
    controller_options: dict[str, Any] = dataclasses.field(default_factory=dict)
    shield: bool = True
    worker: Literal["process", "inline"] = "process"
    map_latency_scans: int = param(1, ge=0)
    rates: LogRates = dataclasses.field(default_factory=LogRates)

    def __post_init__(self) -> None:
        n = self.log_points_every
        if isinstance(n, bool) or not isinstance(n, int):
            raise ConfigError("", "log_points_every", "must be an integer >= 0 (0: off)", n)
        validate_fields(self)
        if self.seed is not None and self.seed < 0:
            raise ConfigError("", "seed", "must be >= 0", self.seed)
