"""The synthetic road both NMPC test modules drive on: the paper's robot on an 8 m x 40 m map,
a hazardous 2-cell border across the road (or only across the car's lane)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from testbed.control import NMPCConfig
from testbed.control.api import Observation
from testbed.control.kinematics import rollout
from testbed.control.shield import Shield
from testbed.controllers.nmpc import command_from_result
from testbed.mapping.snapshot import MapSnapshot
from testbed.risk import Footprint, path_risk


@dataclasses.dataclass(frozen=True)
class Car:
    """The paper's robot (R, m, k_r) with the testbed car's geometry (RobotConfig fields)."""

    wheel_radius_m: float = 0.25
    mass_kg: float = 50.0
    tyre_stiffness_n_per_m: float = 150_000.0
    wheelbase_m: float = 0.9
    track_m: float = 0.6
    wheel_width_m: float = 0.10
    max_speed_mps: float = 1.5
    max_steer_rad: float = math.radians(11.0)


CAR = Car()
BUMP_X = (15.0, 15.2)  # a 2-cell hazardous border across the road
H_BORDER = 0.07
LAMBDA_BORDER = 1941.0  # h = s = 1 and p = H / R: (1/e) ln 2 * 0.28
REF = np.array([[0.0, 4.0], [40.0, 4.0]])


def road_map(hazard: bool = True, lane_only: bool = False) -> MapSnapshot:
    """An 8 m x 40 m map, all known; the border spans the width, or only y in [3, 5) m."""
    ny, nx = 80, 400
    lam = np.zeros((ny, nx))
    hgt = np.zeros((ny, nx))
    if hazard:
        i0, i1 = round(BUMP_X[0] / 0.1), round(BUMP_X[1] / 0.1)
        rows = slice(30, 50) if lane_only else slice(None)
        lam[rows, i0:i1] = LAMBDA_BORDER
        hgt[rows, i0:i1] = H_BORDER
    return MapSnapshot.synthetic(lam, hgt, resolution_m=0.1)


def config(**kw) -> NMPCConfig:
    """Generous time budget: results do not depend on this machine's load."""
    return NMPCConfig(**{"time_budget_ms": 5000.0, **kw})


def shielded(ctl, result, state, snap: MapSnapshot, thr: float, shield=None, forbidden=None,
             ref=REF):
    """What the closed loop executes for the NMPC's ``result`` at ``state``: the shield's
    decision (:class:`~testbed.control.shield.ShieldDecision`); when it fell back, the NMPC
    adopts the executed plan, as the loop's ``nmpc`` controller does."""
    shield = shield or Shield(CAR)
    obs = Observation(
        time_s=0.0, step=0, pose_xy_yaw=tuple(float(v) for v in state), speed_mps=0.0,
        steer_rad=0.0, map=snap, forbidden=forbidden, reference_xy=ref, goal_xy=tuple(ref[-1]),
        goal_tolerance_m=0.5, risk_threshold_j=thr, robot=CAR)
    decision = shield.decide(obs, command_from_result(result, ctl.config.dt_s))
    if decision.verdict == "fallback":
        ctl.adopt_plan(decision.executed.poses_xy_yaw, decision.executed.controls)
    return decision


def drive(ctl, snap: MapSnapshot, start, thr: float, steps: int, forbidden=None, ref=REF):
    """Close the loop on the kinematic model as the closed loop does (the NMPC's command through
    the shield): ``steps`` control steps from ``start``, each applying the executed command.
    Returns ([(state, result)], last state)."""
    ctl.reset()
    shield = Shield(CAR)
    st = np.asarray(start, float)
    out = []
    for _ in range(steps):
        r = ctl.step(st, snap, ref, thr, forbidden)
        d = shielded(ctl, r, st, snap, thr, shield, forbidden, ref)
        out.append((st.copy(), r))
        st = rollout(st, np.array([[d.speed_mps, d.steer_rad]]), 0.1, CAR.wheelbase_m)[1]
    return out, st


def touches_hazard(snap: MapSnapshot, pose, footprint: Footprint) -> bool:
    """Whether the footprint standing at ``pose`` covers a cell with lambda > 0."""
    pr = path_risk(snap, np.asarray(pose).reshape(1, 3), [0.0], CAR, footprint)
    return bool(np.any(pr.lambdas > 0))


def plan_crossing_speed(result, snap: MapSnapshot, footprint: Footprint) -> float:
    """The largest planned speed on a plan segment whose footprint sweeps a cell with
    lambda > 0 (exact model); 0 when the plan avoids the hazards or stops before them."""
    v = 0.0
    for k in range(len(result.plan_speeds)):
        seg = result.plan_xy_yaw[k : k + 2]
        pr = path_risk(snap, seg, [result.plan_speeds[k]], CAR, footprint)
        if np.any(pr.lambdas > 0):
            v = max(v, float(result.plan_speeds[k]))
    return v


def closed_lane(snap: MapSnapshot) -> np.ndarray:
    """Forbidden mask of the closed-lane case: the other lane (y >= 4.7 m) is closed and
    y < 3.3 m is off the road, so only the car's own lane is left."""
    forbidden = np.zeros(snap.shape, bool)
    forbidden[47:, :] = True
    forbidden[:33, :] = True
    return forbidden


def plan_is_safe(result, snap: MapSnapshot, thr: float, footprint: Footprint) -> bool:
    """The plan's exact E[r] is within ``thr`` and its first command is finite."""
    pr = path_risk(snap, result.plan_xy_yaw, result.plan_speeds, CAR, footprint)
    return pr.expected_j <= thr + 1e-9 and math.isfinite(result.speed_mps)
