"""The exact-risk shield: every command is verified with the exact discrete ``E[r]`` before the
car executes it, whatever controller produced it.

The rule (also in :mod:`testbed.control.api`):

1. The command's controls are rolled out with the paper's kinematic model
   (:func:`testbed.control.kinematics.rollout`) from the observed pose: the command's
   :class:`~testbed.control.api.Plan` when it has one, else the command held for
   ``horizon_steps`` periods (the controller's later commands are unknown, so the shield
   assumes it keeps doing what it does now).
2. The rollout is checked by :func:`testbed.control.verify.verify_plan`: its exact ``E[r]``
   (:func:`testbed.risk.path_risk`, each swept cell counted once) within the threshold, and no
   unknown, off-map or forbidden cell under the footprint (the cells under the car now are
   exempt: a roof lidar cannot see them). The map is the planner's view of it
   (:mod:`testbed.control.map_view`: short occlusion gaps and isolated holes filled with the
   worst of their observed bounds), filled on a window that covers every candidate.
3. A rejected command is cut to its longest verified prefix followed by a stop (the command
   is executed now, and the plan the shield holds stops before what made it fail: the least
   intervention that keeps the controller's intent). When not even one period of it verifies,
   and for a controller fault (an exception, a non-finite command) or
   :meth:`~testbed.control.api.Command.none`, the first of these that verifies is executed:
   the last executed plan shifted by one period, that plan stopping after ``k`` periods for
   ``k = N-2 .. 1``, or stopping now (always returned: the car is commanded to rest). What is
   executed becomes the plan the next fallback shifts, so a run of faults walks along one plan
   to its stop.

The shield's own stops are braking at ``brake_decel_mps2`` (2 m/s^2 by default), not the
kinematic model's instant stop: a cut plan that stopped at once right before a hazard would
have the car, which needs 0.34 m (0.45 s) to stop from 1.5 m/s, roll into it, and once the
tyres stand on it those cells are the car's own (exempt). A controller's own plan is verified
as it is (the paper's model). The footprint's rows sit at the tyres' contact points,
``contact_lead_m`` ahead of each axle.

Bare mode (``enabled=False``, ``testbed run --no-shield``) verifies the same way but executes
the controller's command anyway (a fault or a non-finite command is a stop: nothing else can be
sent to the car), so that what the shield prevents can be measured: the decision's
``exact_risk_j`` is the exact risk of what was executed either way.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import time
from collections.abc import Iterator
from typing import Any

import numpy as np

from testbed.config import param, validate_fields
from testbed.control import kinematics, map_view
from testbed.control.api import Command, Observation, Plan
from testbed.control.verify import Verdict, plan_footprint, sanitize, start_risk, verify_plan
from testbed.mapping.config import MapperConfig
from testbed.mapping.snapshot import MapSnapshot
from testbed.risk.energy import WheelModel

STOP = "stop here"


@dataclasses.dataclass(frozen=True)
class ShieldConfig:
    """Settings of the shield (the defaults are the NMPC's own verification's).

    Attributes:
        enabled: False runs the controller bare (verified and logged, never overridden).
        horizon_steps: periods a command without a plan is held for in its check.
        dt_s: model step of that rollout and of the fallback's stop [s].
        contact_lead_m: the footprint's rows sit this far ahead of each axle, where the tyres
            meet a border (R = 0.25 m meets a 9 cm border 0.19 m ahead of the axle).
        occlusion_gap_m: unobserved runs up to this long between observed cells are filled
            conservatively (:func:`~testbed.control.map_view.fill_occlusion_gaps`).
        wheel_width_m: footprint width = track + this; None: the robot's ``wheel_width_m``.
        brake_decel_mps2: the deceleration the shield's own stops are planned with [m/s^2]
            (commanded to rest from 1.5 m/s the car stops in 0.34 m, 3.4 m/s^2 on average;
            a gentler plan sweeps at least the ground the car really covers).
    """

    enabled: bool = True
    horizon_steps: int = param(30, ge=1, le=1000)
    dt_s: float = param(0.1, gt=0.0)
    contact_lead_m: float = param(0.2, ge=0.0)
    occlusion_gap_m: float = param(0.6, ge=0.0)
    wheel_width_m: float | None = param(None, gt=0.0)
    brake_decel_mps2: float = param(2.0, gt=0.0)

    def __post_init__(self) -> None:
        validate_fields(self)


@dataclasses.dataclass(frozen=True, eq=False)
class ShieldDecision:
    """What the shield sent to the car at one control step.

    Attributes:
        speed_mps, steer_rad: the executed command.
        executed: the executed plan, rolled out from the observed pose.
        exact_risk_j: its exact ``E[r]`` [J] (NaN where it could not be computed).
        verdict: ``"passed"`` (the controller's command), ``"fallback"`` (the shield's), or,
            bare, ``"bare"`` (the controller's command, whatever its check said).
        reason: why the controller's command was rejected (bare: why it would have been), or
            None.
        fallback: which fallback was executed, or None.
        fault: the controller's fault (exception, non-finite command), or None.
        plan_deviation_m: largest distance between the plan's own poses and their rollout
            (None without poses).
        checks: exact verifications made.
        shield_ms: wall time of the decision [ms].
    """

    speed_mps: float
    steer_rad: float
    executed: Plan
    exact_risk_j: float
    verdict: str
    reason: str | None
    fallback: str | None
    fault: str | None
    plan_deviation_m: float | None
    checks: int
    shield_ms: float


class Shield:
    """Verifies commands and falls back (see the module docstring). One per run.

    Args:
        robot: the robot's parameters (wheelbase, track, risk model).
        config: :class:`ShieldConfig`.
    """

    def __init__(self, robot: Any, config: ShieldConfig | None = None) -> None:
        self.config = config or ShieldConfig()
        self.robot = robot
        self.wheel = WheelModel.from_robot(robot)
        self.wheelbase_m = float(robot.wheelbase_m)
        self.footprint = plan_footprint(robot, self.config.contact_lead_m,
                                        self.config.wheel_width_m)
        mapping = MapperConfig.for_robot(robot)
        self._fill_rule = {"max_gap_m": self.config.occlusion_gap_m,
                           "h_safe_m": mapping.h_safe_m,
                           "wheel_radius_m": self.wheel.wheel_radius_m,
                           "lambda_max_per_m2": mapping.lambda_max_per_m2}
        # how far the footprint reaches from a pose (m): the front row and half the width
        self._reach_m = math.hypot(max(self.footprint.row_offsets_m) + self.wheel.wheel_radius_m,
                                   0.5 * self.footprint.width_m)
        self._last: Plan | None = None

    def reset(self) -> None:
        """Forget the last executed plan (a new run)."""
        self._last = None

    # -- the decision ---------------------------------------------------------------------
    def decide(self, observation: Observation, command: Any, fault: str | None = None
               ) -> ShieldDecision:
        """The command to execute for ``command`` (what the controller returned; ignored when
        ``fault`` says the controller failed)."""
        t0 = time.perf_counter()
        st = np.asarray(observation.pose_xy_yaw, float)
        thr = float(observation.risk_threshold_j)
        if fault is None and not isinstance(command, Command):
            fault = f"step returned {type(command).__name__}, not a Command"
        if fault is None:
            fault = command.problem()
        none_reason = None if fault is not None else command.none_reason
        proposal: Plan | None = None
        deviation = None
        if fault is None and none_reason is None:
            proposal = self._proposal(st, command)
            if command.plan is not None and command.plan.poses_xy_yaw is not None:
                deviation = float(np.max(np.linalg.norm(
                    command.plan.poses_xy_yaw[:, :2] - proposal.poses_xy_yaw[:, :2], axis=1)))
        fallbacks = self._fallback_plans(st, float(observation.speed_mps))
        first_fallback = next(fallbacks)
        view, exempt = self._view(observation.map, st,
                                  [p for p in (proposal, first_fallback[1]) if p is not None])
        forbidden = observation.forbidden
        checks = 0

        def check(plan: Plan) -> Verdict:
            nonlocal checks
            checks += 1
            return verify_plan(view, plan.poses_xy_yaw, plan.speeds_mps, thr, self.wheel,
                               self.footprint, forbidden, exempt)

        reason = fault or (f"no command: {none_reason}" if none_reason is not None else None)
        if proposal is not None:
            verdict = check(proposal)
            if verdict.ok or not self.config.enabled:
                self._last = proposal
                return ShieldDecision(
                    command.speed_mps, command.steer_rad, proposal, verdict.exact_risk_j,
                    "passed" if verdict.ok else "bare", None if verdict.ok else verdict.reason,
                    None, None, deviation, checks, (time.perf_counter() - t0) * 1e3)
            reason = verdict.reason  # rejected, and the shield is on (bare returned above)
            prefix = self._verified_prefix(st, proposal, check)
            if prefix is not None:
                keep, plan, verdict = prefix
                self._last = plan
                return ShieldDecision(
                    command.speed_mps, command.steer_rad, plan, verdict.exact_risk_j,
                    "fallback", reason, f"command, stopping after {keep} steps", None,
                    deviation, checks, (time.perf_counter() - t0) * 1e3)
        if not self.config.enabled:  # bare: a fault or no command can only be a stop
            name, stop = STOP, self._rolled(st, self._braking(
                np.zeros((1, 2)), 0, self.config.dt_s, max(observation.speed_mps, 0.0)),
                self.config.dt_s)
            self._last = stop
            verdict = check(stop)
            return ShieldDecision(0.0, float(stop.steers_rad[0]), stop, verdict.exact_risk_j,
                                  "bare", reason, name,
                                  fault, deviation, checks, (time.perf_counter() - t0) * 1e3)
        for name, plan in itertools.chain([first_fallback], fallbacks):
            verdict = check(plan)
            if verdict.ok or name == STOP:
                self._last = plan
                # a stop commands 0 (the motors brake as hard as they can); its plan is the
                # gentler braking it was verified with
                speed = 0.0 if name == STOP else float(plan.speeds_mps[0])
                return ShieldDecision(
                    speed, float(plan.steers_rad[0]), plan,
                    verdict.exact_risk_j, "fallback", reason, name, fault, deviation, checks,
                    (time.perf_counter() - t0) * 1e3)
        raise AssertionError("unreachable: stopping is always returned")

    def _verified_prefix(self, st: np.ndarray, proposal: Plan, check: Any
                         ) -> tuple[int, Plan, Verdict] | None:
        """The proposal's longest verified prefix followed by a stop: ``(k, plan, verdict)``
        for the largest ``k`` whose plan verifies, None when not even one period does.
        The stop is braking at ``brake_decel_mps2``. A prefix sweeps a subset of the longer
        one's cells at the same speeds (the cells under the stopped car count at v = 0), so its
        E[r] and its unknown or forbidden cells grow with ``k``: a bisection finds the
        largest."""
        controls = proposal.controls
        if controls.shape[0] < 2 or controls[0, 0] == 0.0:
            return None
        best: tuple[int, Plan, Verdict] | None = None
        lo, hi = 1, controls.shape[0] - 1  # k = N is the proposal itself, rejected
        while lo <= hi:
            keep = (lo + hi) // 2
            plan = self._rolled(st, self._braking(controls, keep, proposal.dt_s), proposal.dt_s)
            verdict = check(plan)
            if verdict.ok:
                best, lo = (keep, plan, verdict), keep + 1
            else:
                hi = keep - 1
        return best

    def _proposal(self, st: np.ndarray, command: Command) -> Plan:
        if command.plan is not None:
            plan = command.plan
            controls, dt = plan.controls, plan.dt_s
        else:
            controls = np.tile([command.speed_mps, command.steer_rad],
                               (self.config.horizon_steps, 1))
            dt = self.config.dt_s
        return self._rolled(st, controls, dt)

    def _rolled(self, st: np.ndarray, controls: np.ndarray, dt_s: float) -> Plan:
        poses = kinematics.rollout(st, controls, dt_s, self.wheelbase_m)
        return Plan(controls[:, 0], controls[:, 1], dt_s, poses)

    def _braking(self, controls: np.ndarray, keep: int, dt_s: float,
                 from_mps: float | None = None) -> np.ndarray:
        """``controls[:keep]`` then braking at ``brake_decel_mps2`` to rest, steering held:
        from ``from_mps`` or the last kept speed (the tail is as long as the stop takes)."""
        v0 = float(from_mps if from_mps is not None else
                   (controls[keep - 1, 0] if keep > 0 else 0.0))
        dv = self.config.brake_decel_mps2 * dt_s
        steps = max(math.ceil(max(v0, 0.0) / dv - 1e-9), 1)
        tail = np.empty((steps, 2))
        tail[:, 0] = np.maximum(v0 - dv * np.arange(1, steps + 1), 0.0)
        tail[:, 1] = controls[keep - 1, 1] if keep > 0 else controls[0, 1]
        return np.vstack([controls[:keep], tail])

    def _fallback_plans(self, st: np.ndarray, speed_mps: float) -> Iterator[tuple[str, Plan]]:
        """The fallbacks in order, rolled out from ``st`` as they are asked for; the last is
        the stop (``name == STOP``): braking from the measured ``speed_mps``, steering held."""
        dt = self.config.dt_s
        held = np.zeros((1, 2))
        if self._last is not None:
            controls = self._last.controls
            dt = self._last.dt_s
            n = controls.shape[0]
            held[0, 1] = controls[0, 1]
            if n > 1:
                yield "last plan shifted", self._rolled(st, self._braking(controls[1:], n - 1,
                                                                          dt), dt)
                for keep in range(n - 2, 0, -1):
                    yield (f"last plan, stopping after {keep} steps",
                           self._rolled(st, self._braking(controls[1:], keep, dt), dt))
        yield STOP, self._rolled(st, self._braking(held, 0, dt, max(speed_mps, 0.0)), dt)

    def _view(self, snapshot: MapSnapshot, st: np.ndarray, plans: list[Plan]
              ) -> tuple[MapSnapshot, np.ndarray]:
        """The planner's view of the map (gaps and holes filled) on a window covering the
        footprints of ``plans`` and of the current pose, widened by the farthest a fill can
        reach, so that every cell a check reads is filled as on the whole map; and the keys
        of the cells under the footprint now (exempt)."""
        xy = np.vstack([st[None, :2]] + [p.poses_xy_yaw[:, :2] for p in plans])
        pad = self._reach_m + snapshot.resolution_m
        window = map_view.covering_window(
            snapshot, np.array([xy[:, 0].min() - pad, xy[:, 0].max() + pad]),
            np.array([xy[:, 1].min() - pad, xy[:, 1].max() + pad]),
            self.config.occlusion_gap_m)
        if window is not None:
            # non-finite cells (a broken mapper) are unknown; only the window is ever read
            with np.errstate(over="ignore", invalid="ignore"):
                finite = (math.isfinite(float(snapshot.lambda_[window].sum()))
                          and math.isfinite(float(snapshot.height_diff_m[window].sum())))
            if not finite:
                snapshot, _ = sanitize(snapshot)
            snapshot = map_view.fill_window(snapshot, window, **self._fill_rule)
        exempt, _ = start_risk(snapshot, st, self.footprint)
        return snapshot, exempt
