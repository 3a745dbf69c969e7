"""The simulated Ackermann car: commands, state, link poses and per-wheel tyre measurements."""

from __future__ import annotations

import dataclasses
import math
from typing import Any, NamedTuple

import numpy as np

from testbed.errors import SimulationError
from testbed.robot.ackermann import wheel_speeds, wheel_steer_angles
from testbed.robot.config import RobotConfig
from testbed.robot.urdf import (
    BASE_LINK,
    LIDAR_LINK,
    STEER_JOINT_NAMES,
    WHEEL_JOINT_NAMES,
    WHEEL_NAMES,
)


@dataclasses.dataclass(frozen=True, slots=True)
class VehicleState:
    """Ground truth of the car at ``time_s``: rear-axle centre (x_m, y_m, z_m) in the world,
    chassis yaw/roll/pitch (rad), signed forward speed of the rear-axle centre (m/s) and the
    bicycle-equivalent steering angle measured from the two steering joints (rad)."""

    time_s: float
    x_m: float
    y_m: float
    yaw_rad: float
    speed_mps: float
    steer_rad: float
    z_m: float
    roll_rad: float
    pitch_rad: float

    @property
    def pose(self) -> np.ndarray:
        """(x_m, y_m, yaw_rad) as a (3,) array."""
        return np.array([self.x_m, self.y_m, self.yaw_rad])


class ObjectContact(NamedTuple):
    """One wheel's contact with one body during one physics step.

    ``compression_m`` is the deepest penetration, ``normal`` the unit contact normal (world,
    pointing from the object to the wheel) and ``point`` the contact point on the object at that
    deepest point; ``energy_j`` = sum over the points of 1/2 k_point penetration^2.
    """

    name: str
    body_id: int
    normal_force_n: float
    compression_m: float
    energy_j: float
    normal: tuple[float, float, float]
    point: tuple[float, float, float]
    n_points: int


class WheelContact(NamedTuple):
    """A wheel's tyre measurement for one step.

    - ``normal_force_n``: sum of the normal forces of all its penetrating contact points (N).
    - ``compression_m``: deepest penetration over its contact points (m). With the spherical
      tyre each touched surface gives one point whose penetration is the radial compression.
    - ``energy_j``: energy stored in the tyre spring, sum over the points of 1/2 k_point pen^2.
      This is the potential of the springs the simulator actually integrates (each point is an
      independent spring of stiffness k_point along its own normal); it equals F^2 / (2 k_r)
      when one point carries the load, and stays correct when the wheel touches two surfaces.
    - ``touching``: name of the object carrying the largest force ("" when airborne);
      ``objects``: per-object detail.
    - ``center_position_m`` / ``center_velocity_mps``: wheel-centre position and velocity (world),
      or None when they were not requested (see :meth:`Car.wheel_contacts`).
    """

    name: str
    normal_force_n: float
    compression_m: float
    energy_j: float
    touching: str
    objects: tuple[ObjectContact, ...]
    center_position_m: tuple[float, float, float] | None
    center_velocity_mps: tuple[float, float, float] | None


@dataclasses.dataclass(frozen=True, slots=True)
class WheelContacts:
    """All four wheels at ``time_s`` (order: front_left, front_right, rear_left, rear_right)."""

    time_s: float
    wheels: tuple[WheelContact, ...]

    def __getitem__(self, name: str) -> WheelContact:
        for w in self.wheels:
            if w.name == name:
                return w
        raise KeyError(name)

    @property
    def total_normal_force_n(self) -> float:
        return sum(w.normal_force_n for w in self.wheels)


class Car:
    """The car body in a Bullet client (created by :class:`~testbed.sim.simulation.Simulation`).

    Steering: true Ackermann on the two front knuckles (position control, rate-limited); drive:
    the two rear wheels are velocity-controlled with the differential of
    :func:`testbed.robot.ackermann.wheel_speeds`; the front wheels roll freely.
    """

    def __init__(
        self, client: Any, body_id: int, robot: RobotConfig, names: dict[int, str],
        clock: Any,
    ) -> None:
        import pybullet as p

        self._p = p
        self.client = client
        self.body_id = body_id
        self.robot = robot
        self._names = names  # body id -> object name, shared with the simulation
        self.ground_body_ids: frozenset[int] = frozenset()  # set by the simulation
        # the tyres' terrain contact proxies (testbed.sim.terrain_contact), set by the
        # simulation on a terrain ground; empty on flat ground
        self.terrain_body_ids: frozenset[int] = frozenset()
        self._regions: dict[int, int] = {}  # wheel link -> its proxy contacts at the last call
        self._clock = clock  # callable returning the simulation time
        self._joint: dict[str, int] = {}
        self._link: dict[str, int] = {BASE_LINK: -1}
        for j in range(client.getNumJoints(body_id)):
            info = client.getJointInfo(body_id, j)
            self._joint[info[1].decode()] = j
            self._link[info[12].decode()] = j
        self.wheel_links = tuple(self._link[n] for n in WHEEL_NAMES)
        self._wheel_list = list(self.wheel_links)
        self._steer = tuple(self._joint[n] for n in STEER_JOINT_NAMES)
        self._spin = tuple(self._joint[n] for n in WHEEL_JOINT_NAMES)
        self._steer_list = list(self._steer)
        dyn = client.getDynamicsInfo(body_id, -1)
        self._com_local = np.asarray(dyn[3], dtype=float)  # base inertial frame in link frame
        self._k_point = robot.contact_stiffness_per_point_n_per_m
        # Bound once: BulletClient creates a functools.partial per attribute access.
        self._contact_fn = client.getContactPoints
        self._cached_points: tuple[float, tuple] = (-1.0, ())
        self._decoder: WheelContactDecoder | None = None
        self._link_states_fn = client.getLinkStates
        self._pose_fn = client.getBasePositionAndOrientation
        self._vel_fn = client.getBaseVelocity
        self._joint_states_fn = client.getJointStates
        self._com_local_t = tuple(float(v) for v in self._com_local)
        self.speed_cmd_mps = 0.0
        self.steer_cmd_rad = 0.0
        # Free-rolling front wheels: disable the default joint motors.
        for j in self._spin[:2]:
            client.setJointMotorControl2(body_id, j, p.VELOCITY_CONTROL, force=0.0)
        self.command(0.0, 0.0)

    # --- actuation --------------------------------------------------------------------------
    def command(self, speed_mps: float, steer_rad: float) -> None:
        """Set the rear-axle speed (m/s, clipped to +-max_speed) and the bicycle steering angle
        (rad, clipped to +-max_steer). Held until the next command. Raises SimulationError for a
        non-finite command."""
        if not (math.isfinite(speed_mps) and math.isfinite(steer_rad)):
            raise SimulationError(f"non-finite command speed={speed_mps!r} steer={steer_rad!r}")
        r = self.robot
        v = min(max(float(speed_mps), -r.max_speed_mps), r.max_speed_mps)
        d = min(max(float(steer_rad), -r.max_steer_rad), r.max_steer_rad)
        self.speed_cmd_mps, self.steer_cmd_rad = v, d
        p, c, b = self._p, self.client, self.body_id
        left, right = wheel_steer_angles(d, r.wheelbase_m, r.track_m)
        for j, a in zip(self._steer, (left, right), strict=True):
            c.setJointMotorControl2(
                b, j, p.POSITION_CONTROL, targetPosition=a, force=r.max_steer_torque_nm,
                maxVelocity=r.max_steer_rate_rad_per_s,
            )
        ws = wheel_speeds(v, d, r.wheelbase_m, r.track_m)
        for j in self._spin[:2]:
            c.setJointMotorControl2(b, j, p.VELOCITY_CONTROL, force=0.0)
        for j, s in zip(self._spin[2:], (ws.rear_left, ws.rear_right), strict=True):
            c.setJointMotorControl2(
                b, j, p.VELOCITY_CONTROL, targetVelocity=s / r.wheel_radius_m,
                force=r.max_wheel_torque_nm,
            )

    def brake(self) -> None:
        """Hold all four wheels at zero spin with ``max_wheel_torque_nm`` (steering unchanged)."""
        p, c, b = self._p, self.client, self.body_id
        self.speed_cmd_mps = 0.0
        for j in self._spin:
            c.setJointMotorControl2(
                b, j, p.VELOCITY_CONTROL, targetVelocity=0.0, force=self.robot.max_wheel_torque_nm
            )

    # --- state ------------------------------------------------------------------------------
    def state(self) -> VehicleState:
        """Ground-truth state (rear-axle centre, chassis attitude, signed speed, steer angle).

        Pure-Python arithmetic on bound client calls: cheap enough (~6 us) to call every step.
        """
        body = self.body_id
        (px, py, pz), orn = self._pose_fn(body)
        (vx, vy, vz), (wx, wy, wz) = self._vel_fn(body)
        qx, qy, qz, qw = orn
        # Rotation matrix columns from the quaternion (x forward axis and the full matrix).
        r00 = 1 - 2 * (qy * qy + qz * qz)
        r01 = 2 * (qx * qy - qz * qw)
        r02 = 2 * (qx * qz + qy * qw)
        r10 = 2 * (qx * qy + qz * qw)
        r11 = 1 - 2 * (qx * qx + qz * qz)
        r12 = 2 * (qy * qz - qx * qw)
        r20 = 2 * (qx * qz - qy * qw)
        r21 = 2 * (qy * qz + qx * qw)
        r22 = 1 - 2 * (qx * qx + qy * qy)
        cx, cy, cz = self._com_local_t
        ox = r00 * cx + r01 * cy + r02 * cz  # world offset rear axle -> centre of mass
        oy = r10 * cx + r11 * cy + r12 * cz
        oz = r20 * cx + r21 * cy + r22 * cz
        # Velocity of the rear-axle centre: v_com + w x (axle - com) = v_com - w x offset.
        ax = vx - (wy * oz - wz * oy)
        ay = vy - (wz * ox - wx * oz)
        az = vz - (wx * oy - wy * ox)
        roll, pitch, yaw = _euler_xyz(qx, qy, qz, qw)
        (left, *_), (right, *_) = self._joint_states_fn(body, self._steer_list)
        return VehicleState(
            self._clock(), px - ox, py - oy, yaw, ax * r00 + ay * r10 + az * r20,
            _bicycle_angle(left, right), pz - oz, roll, pitch,
        )

    def link_pose(self, link_name: str) -> tuple[np.ndarray, np.ndarray]:
        """World pose of a URDF link frame: position (3,) m and quaternion (4,) x, y, z, w."""
        try:
            idx = self._link[link_name]
        except KeyError:
            raise KeyError(f"no link {link_name!r}; links: {sorted(self._link)}") from None
        if idx == -1:
            pos_com, orn = self.client.getBasePositionAndOrientation(self.body_id)
            rot = np.asarray(self.client.getMatrixFromQuaternion(orn)).reshape(3, 3)
            return np.asarray(pos_com) - rot @ self._com_local, np.asarray(orn)
        ls = self.client.getLinkState(self.body_id, idx, computeForwardKinematics=1)
        return np.asarray(ls[4], dtype=float), np.asarray(ls[5], dtype=float)

    def lidar_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """World pose of ``lidar_link`` (the sensor's optical centre)."""
        return self.link_pose(LIDAR_LINK)

    def link_name(self, link_index: int) -> str:
        """URDF name of a link index (-1 = base_link)."""
        for name, idx in self._link.items():
            if idx == link_index:
                return name
        return f"link:{link_index}"

    @property
    def link_names(self) -> tuple[str, ...]:
        return tuple(self._link)

    # --- contacts -----------------------------------------------------------------------------
    def contact_points(self) -> tuple:
        """Raw Bullet contact points of the car this step (reuses the query made by
        :meth:`wheel_contacts` in the same step). Fields as ``getContactPoints``."""
        t, points = self._cached_points
        if t != self._clock():
            points = self._contact_fn(bodyA=self.body_id)
            self._cached_points = (self._clock(), points)
        return points

    # --- tyres ------------------------------------------------------------------------------
    def contact_decoder(self) -> WheelContactDecoder:
        """The pure-Python decoder of this car's raw contact points (picklable: a worker
        process can decode what :meth:`raw_contacts` measured)."""
        return WheelContactDecoder(
            self.wheel_links, WHEEL_NAMES, self.ground_body_ids, dict(self._names), self._k_point
        )

    def raw_contacts(self, kinematics: bool | None = None) -> tuple[tuple, tuple | None]:
        """This step's raw measurement: (contact points, wheel link states or None).

        The points are ``getContactPoints(bodyA=car)``; the link states (with velocities) are
        queried when ``kinematics`` is True, or when None (default) on steps where some wheel
        penetrates a body that is not the ground, or, on terrain, where some wheel touches the
        ground in two contact regions or in one after none at the last call (what the impact
        detector needs: a wheel meets a terrain feature as a new contact region, see
        :mod:`testbed.sim.impacts`).
        """
        points = self._contact_fn(bodyA=self.body_id)
        self._cached_points = (self._clock(), points)
        if kinematics is None:
            if self.terrain_body_ids:
                kinematics = self._terrain_needs_kinematics(points)
            else:
                ground = self.ground_body_ids
                kinematics = False
                for cp in points:
                    if cp[8] < 0.0 and cp[2] not in ground:
                        kinematics = True
                        break
        if kinematics:
            return points, self._link_states_fn(
                self.body_id, self._wheel_list, computeLinkVelocity=1
            )
        return points, None

    def _terrain_needs_kinematics(self, points: tuple) -> bool:
        """:meth:`raw_contacts`' rule on terrain. A single region rolling on is the local
        ground (a feature's first contact is a new region: beside the one the wheel rolls on,
        or after the wheel was in the air), and it is what most steps have: ~4 % of the steps
        of a car at 1 m/s on ``worlds/rough_field.toml`` need the kinematics."""
        ground, proxies = self.ground_body_ids, self.terrain_body_ids
        regions: dict[int, int] = {}
        needed = False
        for cp in points:
            if cp[8] < 0.0:
                body = cp[2]
                if body in proxies:
                    link = cp[3]
                    regions[link] = regions.get(link, 0) + 1
                elif body not in ground:
                    needed = True
        last, self._regions = self._regions, regions
        for link, n in regions.items():
            if n > 1 or link not in last:  # two regions, or one after none
                needed = True
        return needed

    def wheel_contacts(self, kinematics: bool | None = None) -> WheelContacts:
        """Per-wheel normal force, compression, stored energy and touched objects (this step).

        ``kinematics``: also fill the wheel-centre position/velocity fields. ``None`` (default)
        fills them only on steps where some wheel touches a body that is not the ground (what
        the impact detector needs), which saves a quarter of the measurement's cost.
        """
        if self._decoder is None or self._decoder.ground_body_ids != self.ground_body_ids:
            self._decoder = self.contact_decoder()
        points, states = self.raw_contacts(kinematics)
        return self._decoder.decode(self._clock(), points, states)


class WheelContactDecoder:
    """Raw Bullet contact points of the car -> :class:`WheelContacts` (pure Python).

    Args:
        wheel_links: link indices of the wheels, in the order of ``wheel_names``.
        wheel_names: their names.
        ground_body_ids: bodies that are the ground.
        body_names: body id -> object name.
        k_point_n_per_m: stiffness of one contact point's spring (N/m), for the stored energy.
    """

    def __init__(
        self, wheel_links: tuple[int, ...], wheel_names: tuple[str, ...],
        ground_body_ids: frozenset[int], body_names: dict[int, str], k_point_n_per_m: float,
    ) -> None:
        self.wheel_links = tuple(wheel_links)
        self.wheel_names = tuple(wheel_names)
        self.ground_body_ids = frozenset(ground_body_ids)
        self.body_names = dict(body_names)
        self.k_point_n_per_m = float(k_point_n_per_m)

    def decode(self, time_s: float, points: tuple, states: tuple | None) -> WheelContacts:
        """The wheels' measurement at ``time_s`` from ``getContactPoints`` tuples and (optional)
        ``getLinkStates(..., computeLinkVelocity=1)`` of the wheel links."""
        # Grouped by (wheel link, body); named tuples because this runs every physics step
        # (frozen dataclasses cost ~1 us per field).
        per: dict[int, dict[int, list]] = {link: {} for link in self.wheel_links}
        for cp in points:
            if cp[8] < 0.0:
                group = per.get(cp[3])
                if group is not None:
                    pts = group.get(cp[2])
                    if pts is None:
                        group[cp[2]] = [cp]
                    else:
                        pts.append(cp)
        if states is None:
            states = _NO_KINEMATICS
        half_k = 0.5 * self.k_point_n_per_m
        names = self.body_names
        wheels = []
        for link, wheel_name, ls in zip(self.wheel_links, self.wheel_names, states, strict=True):
            objs = []
            force = 0.0
            comp = 0.0
            energy = 0.0
            touching = ""
            best = -1.0
            for body, pts in per[link].items():
                if len(pts) == 1:
                    deepest = pts[0]
                    f = deepest[9]
                    e = half_k * deepest[8] * deepest[8]
                else:
                    deepest = min(pts, key=_distance)
                    f = sum(q[9] for q in pts)
                    e = half_k * sum(q[8] * q[8] for q in pts)
                name = names.get(body) or f"body:{body}"
                pen = -deepest[8]
                objs.append(ObjectContact(name, body, f, pen, e, deepest[7], deepest[6], len(pts)))
                force += f
                energy += e
                comp = max(comp, pen)
                if f > best:
                    best, touching = f, name
            wheels.append(
                WheelContact(wheel_name, force, comp, energy, touching, tuple(objs), ls[0], ls[6])
            )
        return WheelContacts(time_s=time_s, wheels=tuple(wheels))


_NO_KINEMATICS = ((None,) * 8,) * 4


def _euler_xyz(qx: float, qy: float, qz: float, qw: float) -> tuple[float, float, float]:
    """Roll, pitch, yaw (rad) of a quaternion, the convention of getEulerFromQuaternion."""
    roll = math.atan2(2 * (qw * qx + qy * qz), 1 - 2 * (qx * qx + qy * qy))
    sp = 2 * (qw * qy - qz * qx)
    pitch = math.copysign(math.pi / 2, sp) if abs(sp) >= 1 else math.asin(sp)
    yaw = math.atan2(2 * (qw * qz + qx * qy), 1 - 2 * (qy * qy + qz * qz))
    return roll, pitch, yaw


def _distance(cp: tuple) -> float:
    return cp[8]


def _bicycle_angle(left_rad: float, right_rad: float) -> float:
    """Bicycle angle from the two wheel angles: cot(delta) = (cot(left) + cot(right)) / 2."""
    if abs(left_rad) < 1e-9 and abs(right_rad) < 1e-9:
        return 0.0
    # Use tan to avoid cot singularities: tan(delta) = 2 tl tr / (tl + tr).
    tl, tr = math.tan(left_rad), math.tan(right_rad)
    if abs(tl + tr) < 1e-12:
        return 0.0
    return math.atan(2 * tl * tr / (tl + tr))
