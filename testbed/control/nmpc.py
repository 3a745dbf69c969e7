"""The NMPC's settings (:class:`NMPCConfig`) and what a control step returns
(:class:`ControlResult`).

The controller is :class:`~testbed.control.corridor.CorridorNMPC` (the map enters the solver as
1-D corridor profiles; see :mod:`testbed.control.corridor`).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from testbed.config import param, validate_fields
from testbed.errors import ConfigError


@dataclasses.dataclass(frozen=True)
class NMPCConfig:
    """NMPC settings (paper values by default; speeds and steering default to the robot's).

    Horizon: 30 steps of 0.1 s = 3 s, i.e. 4.5 m at v_max. The kinematic model stops at once,
    so the horizon is set by the avoidance manoeuvre instead: at |delta| <= 11 deg and L = 0.9 m
    the turning radius is 4.6 m and a 1 m lateral shift takes about 4.2 m (2.8 s at v_max);
    30 steps see it through, within the map's 10 m half-width and the lidar's ground range.
    Solve time grows linearly with the number of steps.
    """

    dt_s: float = param(0.1, gt=0.0, doc="control period and model step [s]")
    horizon_steps: int = param(30, ge=3, le=200, doc="prediction steps N_p")
    q_diag: tuple[float, float, float] = param((0.05, 0.05, 0.05), ge=0.0, doc="Q of Z1")
    qn_diag: tuple[float, float, float] = param((1.0, 1.0, 1.0), ge=0.0, doc="Q_N of Z2")
    w_v: float = param(0.1, ge=0.0, doc="w_v of Z3 (v_k - v_max)^2")
    w_dv: float = param(0.0, ge=0.0, doc="optional speed-rate weight (not in the paper)")
    w_ddelta: float = param(0.0, ge=0.0, doc="optional steering-rate weight (not in the paper)")
    v_max_mps: float | None = param(None, gt=0.0, doc="speed bound; default robot.max_speed_mps")
    steer_max_rad: float | None = param(None, gt=0.0, lt=math.pi / 2, doc="|delta| bound")
    max_iter: int = param(60, ge=1, doc="IPOPT stops a first-guess solve after twice this")
    time_budget_ms: float = param(80.0, gt=0.0, doc="a step's solves must finish within this")
    risk_margin: float = param(0.05, ge=0.0, lt=1.0, doc="solver threshold = (1 - margin) thr")
    zero_threshold_j: float = param(1e-6, ge=0.0, doc="thr <= this: lambda > 0 cells blocked")
    wheel_width_m: float | None = param(None, gt=0.0, doc="footprint: track + this width")

    def __post_init__(self) -> None:
        validate_fields(self)
        if self.v_max_mps is not None and self.v_max_mps * self.dt_s > 0.5:
            raise ConfigError("", "v_max_mps", "moves more than 0.5 m per step", self.v_max_mps)


@dataclasses.dataclass(frozen=True, eq=False)
class ControlResult:
    """What one control step returns (world frame, SI units).

    Attributes:
        speed_mps, steer_rad: the control to apply now (the plan's first; 0 without a plan).
        plan_xy_yaw: ``(N+1, 3)`` the verified plan's poses (rear axle), the first = current
            state; None when no solve gave a verified plan.
        plan_speeds, plan_steers: ``(N,)`` its per-interval speeds and steering angles.
        exact_risk_j: exact ``E[r]`` of the plan (discrete model; NaN without a plan).
        solve_ms: wall time of the whole step (solves + verification) [ms].
        status: solver status of the plan or of the last attempt, and map notes.
        no_plan: None when the plan is verified, else why no solve gave one (the shield around
            the controller then falls back).
        guess: route policy and initial guess of the plan ("reference/warm", ...).
        cost: Z of the plan (NaN without one).
        candidates: one line per solve attempt: guess, status, verdict.
        solver_ms: time spent inside the NLP solver [ms].
        iterations: solver iterations summed over attempts.
        reference_xy_yaw: ``(N+1, 3)`` reference states used.
    """

    speed_mps: float
    steer_rad: float
    plan_xy_yaw: np.ndarray | None
    plan_speeds: np.ndarray | None
    plan_steers: np.ndarray | None
    exact_risk_j: float
    solve_ms: float
    status: str
    no_plan: str | None
    guess: str = ""
    cost: float = float("nan")
    candidates: tuple[str, ...] = ()
    solver_ms: float = 0.0
    iterations: int = 0
    reference_xy_yaw: np.ndarray | None = None
