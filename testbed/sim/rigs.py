"""Calibration and validation rigs for the tyre model (used by tests and ``testbed check-robot``).

Each rig owns its own Bullet client. The wheel is the car's wheel link from
:func:`testbed.robot.urdf.wheel_link` (same sphere, stiffness, damping, friction), mounted under a
carriage (:func:`testbed.robot.urdf.rig_urdf`) and run against box primitives, exactly like the
ground in a :class:`~testbed.sim.simulation.Simulation`.

- :func:`measure_static_stiffness` / :func:`calibrate_point_stiffness`: one wheel loaded with
  its static share of the car's weight; radial stiffness = normal force / compression.
- :func:`drop_test`: a mass m on one tyre hits rigid ground at v (no gravity, as in the paper's
  spring model): peak compression vs v / omega, peak stored energy vs 1/2 m v^2.
- :func:`angled_impact`: a loaded wheel rolls at v into a step of height H (no gravity): first
  contact normal vs the paper's Psi, peak compression vs l_m = v cos(Psi) / omega.
- :func:`static_car`: the whole car at rest on flat ground.
- :func:`car_step_impacts`: the whole car driving into a step of height H at speed v.
"""

from __future__ import annotations

import dataclasses
import math
import os
import tempfile
from pathlib import Path

import numpy as np
import trimesh

from testbed.robot.config import GRAVITY_MPS2, RobotConfig
from testbed.robot.urdf import rig_urdf
from testbed.sim.impacts import Impact, paper_psi_rad
from testbed.sim.physics import PhysicsConfig
from testbed.sim.static_objects import load_static_objects


@dataclasses.dataclass(frozen=True)
class _Box:
    """A static box object (StaticObject interface) for rigs and tests."""

    name: str
    kind: str
    traversable: bool
    height_m: float
    mesh: trimesh.Trimesh


def box_object(name: str, kind: str, lo: tuple[float, float, float],
               hi: tuple[float, float, float]) -> _Box:
    """An axis-aligned static box from corner ``lo`` to corner ``hi`` (m); height = hi z."""
    lo_a, hi_a = np.asarray(lo, float), np.asarray(hi, float)
    mesh = trimesh.creation.box(extents=hi_a - lo_a)
    mesh.apply_translation((lo_a + hi_a) / 2)
    return _Box(name, kind, kind != "wall", float(hi_a[2]), mesh)


class WheelRig:
    """One car wheel under a carriage of total moving mass ``payload_kg`` (context manager).

    Joints: ``planar=False``: z only (index 0 = z, 1 = wheel spin); ``planar=True``: x, z, spin.
    ``step_height_m``: adds a step box whose near face is at x = ``step_x_m``.
    """

    def __init__(self, robot: RobotConfig, physics: PhysicsConfig | None = None, *,
                 payload_kg: float, planar: bool, gravity: bool,
                 step_height_m: float | None = None, step_x_m: float = 0.5,
                 wheel_collision: str = "sphere") -> None:
        from testbed.sim.simulation import connect, import_pybullet

        p = import_pybullet()
        ph = physics or PhysicsConfig()
        self.robot, self.physics, self.payload_kg = robot, ph, payload_kg
        self.dt_s = ph.timestep_s
        c = self.client = connect()
        c.setGravity(0.0, 0.0, -ph.gravity_mps2 if gravity else 0.0)
        c.setPhysicsEngineParameter(fixedTimeStep=ph.timestep_s, numSubSteps=0,
                                    numSolverIterations=ph.solver_iterations,
                                    contactSlop=ph.contact_slop_m)
        objs = [box_object("ground", "ground", (-20, -5, -0.1), (20, 5, 0.0))]
        if step_height_m is not None:
            objs.append(box_object("step", "curb", (step_x_m, -5, -0.05),
                                   (step_x_m + 5.0, 5, step_height_m)))
        self.objects = load_static_objects(c, objs, friction=ph.static_friction)
        self.ids = {o.name: b for b, o in self.objects.items()}
        fd, name = tempfile.mkstemp(suffix=".urdf", prefix="testbed_rig_")
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(rig_urdf(robot, payload_kg, planar=planar, wheel_collision=wheel_collision))
        flags = c.URDF_USE_INERTIA_FROM_FILE | c.URDF_USE_IMPLICIT_CYLINDER
        try:
            self.body = c.loadURDF(name, useFixedBase=True, flags=flags)
        finally:
            Path(name).unlink(missing_ok=True)
        self.planar = planar
        self.z_joint = 1 if planar else 0
        self.wheel_link = 2 if planar else 1
        for j in range(c.getNumJoints(self.body)):
            c.setJointMotorControl2(self.body, j, p.VELOCITY_CONTROL, force=0.0)

    def contacts(self, body_name: str) -> list[tuple]:
        """Penetrating contact points of the wheel with ``body_name``."""
        pts = self.client.getContactPoints(self.body, self.ids[body_name], self.wheel_link)
        return [cp for cp in pts if cp[8] < 0.0]

    def close(self) -> None:
        self.client.disconnect()

    def __enter__(self) -> WheelRig:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@dataclasses.dataclass(frozen=True)
class StiffnessResult:
    load_n: float
    compression_m: float
    n_points: int

    @property
    def stiffness_n_per_m(self) -> float:
        return self.load_n / self.compression_m


def measure_static_stiffness(robot: RobotConfig, physics: PhysicsConfig | None = None, *,
                             load_n: float | None = None, wheel_collision: str = "sphere"
                             ) -> StiffnessResult:
    """Rest one wheel under ``load_n`` (default its share of the car, m g / 4) on flat ground for
    0.5 s and measure normal force / compression."""
    load = robot.static_wheel_load_n if load_n is None else load_n
    with WheelRig(robot, physics, payload_kg=load / GRAVITY_MPS2, planar=False, gravity=True,
                  wheel_collision=wheel_collision) as rig:
        k = robot.contact_stiffness_per_point_n_per_m
        rig.client.resetJointState(rig.body, 0, robot.wheel_radius_m - load / k)
        for _ in range(round(0.5 / rig.dt_s)):
            rig.client.stepSimulation()
        pts = rig.contacts("ground")
        force = sum(cp[9] for cp in pts)
        pen = max(-cp[8] for cp in pts)
        return StiffnessResult(force, pen, len(pts))


def calibrate_point_stiffness(robot: RobotConfig, physics: PhysicsConfig | None = None,
                              iterations: int = 3) -> tuple[float, float]:
    """Per-point contact stiffness that makes the measured static radial stiffness k_r.

    Fixed-point iteration k_point <- k_point * k_r / k_measured starting from the configured
    value. Returns (calibrated k_point, k_r measured with it) in N/m.
    """
    k_point = robot.contact_stiffness_per_point_n_per_m
    measured = math.nan
    for _ in range(iterations):
        trial = dataclasses.replace(robot, contact_stiffness_per_point_n_per_m=k_point)
        measured = measure_static_stiffness(trial, physics).stiffness_n_per_m
        if abs(measured / robot.tyre_stiffness_n_per_m - 1.0) < 1e-6:
            break
        k_point *= robot.tyre_stiffness_n_per_m / measured
    return k_point, measured


@dataclasses.dataclass(frozen=True)
class DropResult:
    speed_mps: float
    mass_kg: float
    peak_compression_m: float
    peak_energy_j: float
    expected_compression_m: float
    expected_energy_j: float
    rebound_speed_mps: float

    @property
    def compression_ratio(self) -> float:
        return self.peak_compression_m / self.expected_compression_m

    @property
    def energy_ratio(self) -> float:
        return self.peak_energy_j / self.expected_energy_j


def drop_test(robot: RobotConfig, physics: PhysicsConfig | None = None, *, speed_mps: float,
              mass_kg: float | None = None) -> DropResult:
    """Mass m (default the robot's total) on one tyre hits rigid ground at ``speed_mps``.

    Without gravity, as in the paper's spring model m l'' = -k_r l. Expected: peak compression
    v / omega and peak stored energy 1/2 m v^2 with omega = sqrt(k_r / m). Stored energy is
    1/2 k_point pen^2 summed over the contact points.
    """
    m = robot.mass_kg if mass_kg is None else mass_kg
    with WheelRig(robot, physics, payload_kg=m, planar=False, gravity=False) as rig:
        c = rig.client
        c.resetJointState(rig.body, 0, robot.wheel_radius_m + 2e-4, -speed_mps)
        k = robot.contact_stiffness_per_point_n_per_m
        peak_pen = peak_e = 0.0
        omega = math.sqrt(robot.tyre_stiffness_n_per_m / m)
        for _ in range(round((math.pi / omega + 0.02) / rig.dt_s)):
            c.stepSimulation()
            pts = rig.contacts("ground")
            if pts:
                peak_pen = max(peak_pen, max(-cp[8] for cp in pts))
                peak_e = max(peak_e, sum(0.5 * k * cp[8] ** 2 for cp in pts))
        rebound = c.getJointState(rig.body, 0)[1]
    return DropResult(speed_mps, m, peak_pen, peak_e, speed_mps / omega, 0.5 * m * speed_mps**2,
                      rebound)


@dataclasses.dataclass(frozen=True)
class AngledResult:
    speed_mps: float
    height_m: float
    psi_rad: float  # measured at first penetrating contact
    psi_at_peak_rad: float
    paper_psi_rad: float
    peak_compression_m: float
    paper_l_m: float
    n_points: tuple[int, ...]

    @property
    def compression_ratio(self) -> float:
        return self.peak_compression_m / self.paper_l_m


def angled_impact(robot: RobotConfig, physics: PhysicsConfig | None = None, *, speed_mps: float,
                  height_m: float, mass_kg: float | None = None,
                  wheel_collision: str = "sphere") -> AngledResult:
    """A wheel carrying mass m (default the robot's total) rolls at v into a step of height H.

    No gravity (the paper's spring model has none): the wheel glides at centre height R with its
    spin matched to v and hits the step's edge. Measures the first contact normal's angle from
    horizontal and the peak compression against l_m = v cos(Psi) / omega.
    """
    m = robot.mass_kg if mass_kg is None else mass_kg
    R = robot.wheel_radius_m
    with WheelRig(robot, physics, payload_kg=m, planar=True, gravity=False,
                  step_height_m=height_m, step_x_m=0.5, wheel_collision=wheel_collision) as rig:
        c = rig.client
        reach = math.sqrt(R * R - (R - min(height_m, R)) ** 2)
        c.resetJointState(rig.body, 0, 0.5 - reach - 0.002, speed_mps)
        c.resetJointState(rig.body, 1, R + 1e-4, 0.0)
        c.resetJointState(rig.body, 2, 0.0, speed_mps / R)
        psi0 = psi_pk = math.nan
        peak = 0.0
        counts: set[int] = set()
        omega = math.sqrt(robot.tyre_stiffness_n_per_m / m)
        for _ in range(round((0.004 / speed_mps) / rig.dt_s + (math.pi / omega) / rig.dt_s)):
            c.stepSimulation()
            pts = rig.contacts("step")
            if not pts:
                continue
            counts.add(len(pts))
            deepest = min(pts, key=lambda cp: cp[8])
            n = deepest[7]
            ang = math.atan2(n[2], math.hypot(n[0], n[1]))
            if math.isnan(psi0):
                psi0 = ang
            if -deepest[8] > peak:
                peak, psi_pk = -deepest[8], ang
    psi_paper = paper_psi_rad(height_m, R)
    return AngledResult(speed_mps, height_m, psi0, psi_pk, psi_paper, peak,
                        speed_mps * math.cos(psi_paper) / omega, tuple(sorted(counts)))


@dataclasses.dataclass(frozen=True)
class StaticCarResult:
    wheel_names: tuple[str, ...]
    normal_force_n: tuple[float, ...]
    compression_m: tuple[float, ...]
    weight_n: float


def static_car(robot: RobotConfig, physics: PhysicsConfig | None = None,
               settle_s: float = 1.0) -> StaticCarResult:
    """The car at rest on flat ground for ``settle_s``: per-wheel normal force and compression."""
    from testbed.sim.simulation import Simulation

    with Simulation(None, robot, physics) as sim:
        sim.step(sim.steps_per_period(settle_s))
        wc = sim.car.wheel_contacts()
        g = sim.physics.gravity_mps2
    return StaticCarResult(tuple(w.name for w in wc.wheels),
                           tuple(w.normal_force_n for w in wc.wheels),
                           tuple(w.compression_m for w in wc.wheels), robot.mass_kg * g)


def car_step_impacts(robot: RobotConfig, physics: PhysicsConfig | None = None, *,
                     height_m: float, speed_mps: float, run_s: float = 1.2) -> list[Impact]:
    """The car drives at ``speed_mps`` on flat ground into a 5 m deep step of height H whose
    face is 1 m ahead of the front wheels' first contact. Returns the impacts of the first
    ``run_s`` after the front wheels reach the step (front wheels; rear ones if reached)."""
    from testbed.sim.simulation import Simulation

    R = robot.wheel_radius_m
    reach = math.sqrt(R * R - (R - min(height_m, R)) ** 2)
    face_x = robot.wheelbase_m + reach + 1.0
    step = box_object("step", "curb", (face_x, -5.0, -0.05), (face_x + 5.0, 5.0, height_m))
    with Simulation(None, robot, physics, extra_objects=[step]) as sim:
        det = sim.impact_detector()
        sim.car.command(speed_mps, 0.0)
        # Accelerate to speed (the motors reach it within ~0.3 s), then run into the step.
        t_end = 1.0 / speed_mps + 0.5 + run_s
        for _ in range(round(t_end / sim.dt_s)):
            sim.step()
            det.update(sim.time_s, sim.car.wheel_contacts())
        det.flush()
        return list(det.impacts)
