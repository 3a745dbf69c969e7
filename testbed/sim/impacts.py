"""Wheel-impact detection: one :class:`Impact` per wheel hitting an obstacle.

An *obstacle* is any static object that is not the ground (a speed bump, curb, sidewalk, cone,
pole, wall, ...). An impact opens when a wheel starts penetrating an obstacle it has not touched
during the last ``rearm_s`` with a contact normal tilted at least ``min_tilt_rad`` from vertical
(so rolling from a curb onto the sidewalk behind it at the same height is not an impact). It
closes ``window_s`` (at least; longer for a slow wheel: until its centre has passed above the
first contact point, R cos(psi) / v, at most 2 s) after the first contact or when the contact
is lost, and is then returned by
:meth:`ImpactDetector.update` (or :meth:`ImpactDetector.flush`).

What is reported (see :class:`Impact`):

- ``psi_rad``: angle of the contact normal from horizontal at the first penetrating step (the
  simulator's Psi; the paper's is arcsin((R - min(H, R)) / R)); for an object standing on
  terrain, from the plane it stands on (:mod:`testbed.world.placement`), and so is its H.
- ``peak_compression_m``: largest penetration of that obstacle's contact during the window (raw,
  includes the share of the static load the wheel transfers onto the obstacle).
- ``static_compression_m``: W sin(psi) / k_r, the compression the wheel's static load W (its
  normal force averaged over the 20 ms before contact) causes along the impact normal.
- ``peak_energy_j``: the *dynamic* impact energy 1/2 k_r (peak - static)^2, the simulator's
  counterpart of the paper's r (whose spring model has no gravity). ``raw_peak_energy_j`` is the
  peak of the energy stored in the obstacle contact, 1/2 k_point sum pen^2, without subtraction.
- ``predicted_j``: the paper's r = 1/2 k_r l_m^2, l_m = v cos(Psi) / omega, omega = sqrt(k_r / m),
  m the robot's total mass, with the true H of the obstacle and the wheel-centre speed v at
  first contact (horizontal; from the contacts' kinematics, else ``state.speed_mps``, else the
  last known).
- ``contact_point_m``: world (x, y, z) of the deepest contact point at the first penetrating
  step (on the obstacle's face), e.g. to look up the mapped H there; None if not recorded.

**Terrain features.** On a world with ``[world.terrain]`` the wheels touch the ground through
one contact per contact region (:mod:`testbed.sim.terrain_contact`), all named like the ground.
A ground contact is a wheel hitting a terrain feature when, at its first penetrating step:

- its normal is tilted at least ``min_tilt_rad`` from the normal of the *base surface* (the
  terrain without its potholes, rocks and curb steps,
  :meth:`~testbed.world.terrain.Terrain.base_normal`) at the contact point: a slope, a ramp or
  rough ground is the local ground, not an obstacle;
- and it opposes the wheel's motion along that surface (normal . v_t < 0, v_t the wheel
  centre's velocity without its component along the base normal): the far rim of a pothole,
  not the near rim the wheel rolls down over.

Its obstacle is the feature there (``pothole_3``, ``rock_12``, ``step_2``,
:meth:`~testbed.world.terrain.Terrain.feature_at`) or ``terrain`` where there is none; its H is
the contact point's height above the wheel's lowest point along the base normal,
dot(contact - (centre - R n), n): for a pothole's far rim the depth the wheel dropped (the
hole's depth when it reached the bottom), for a rock of height h first met on its flank
R h / (R + h) (the step height with the same angle of attack); ``psi_rad`` is measured from
the base plane. The event then follows that contact (the ground contact nearest to where it
was, within :data:`TRACK_RADIUS_M`) as it follows an object's. The wheel-centre kinematics
this needs are measured on the steps where a wheel gains a contact region
(:meth:`testbed.sim.car.Car.raw_contacts`).
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

from testbed.robot.config import RobotConfig
from testbed.sim.car import ObjectContact, VehicleState, WheelContact, WheelContacts

#: A terrain event follows the ground contact nearest to its last point within this distance
#: (m): a rim's contact stays on the rim's edge, the floor's moves with the wheel, 15-25 cm
#: away; a wheel moves at most 0.75 mm per 2 kHz step at 1.5 m/s.
TRACK_RADIUS_M = 0.02
_UP = (0.0, 0.0, 1.0)
#: The obstacle name of a terrain impact where no discrete feature is.
TERRAIN_OBSTACLE = "terrain"


def paper_psi_rad(height_m: float, wheel_radius_m: float) -> float:
    """The paper's angle of attack Psi = arcsin((R - min(H, R)) / R) (rad), H clipped at 0."""
    h = min(max(height_m, 0.0), wheel_radius_m)
    return math.asin((wheel_radius_m - h) / wheel_radius_m)


def paper_energy_j(speed_mps: float, height_m: float, robot: RobotConfig) -> float:
    """The paper's r = 1/2 k_r l_m^2 with l_m = v cos(Psi) / sqrt(k_r / m) (J)."""
    psi = paper_psi_rad(height_m, robot.wheel_radius_m)
    l_m = abs(speed_mps) * math.cos(psi) / robot.omega_rad_per_s
    return 0.5 * robot.tyre_stiffness_n_per_m * l_m * l_m


@dataclass(frozen=True)
class Impact:
    """One wheel hitting one obstacle (see the module docstring for every field's meaning)."""

    wheel: str
    obstacle: str
    time_s: float
    speed_mps: float
    height_m: float
    psi_rad: float
    peak_compression_m: float
    peak_energy_j: float
    predicted_j: float
    static_compression_m: float = 0.0
    raw_peak_energy_j: float = 0.0
    paper_psi_rad: float = 0.0
    static_load_n: float = 0.0
    duration_s: float = 0.0
    contact_point_m: tuple[float, float, float] | None = None

    @property
    def energy_ratio(self) -> float:
        """Measured dynamic energy / paper's prediction (nan when the prediction is 0)."""
        return self.peak_energy_j / self.predicted_j if self.predicted_j > 0 else math.nan


@dataclass
class _Open:
    wheel: str
    obstacle: str
    time_s: float
    speed_mps: float
    height_m: float
    psi_rad: float
    static_load_n: float
    window_s: float = 0.25
    peak_pen: float = 0.0
    peak_raw_energy: float = 0.0
    last_contact_s: float = 0.0
    point: tuple[float, float, float] | None = None
    # a terrain feature's event: where its contact was at the last step it was seen
    track: tuple[float, float, float] | None = None


@dataclass
class _WheelMemory:
    loads: deque
    last_speed: float = 0.0
    last_touch_s: dict[str, float] = field(default_factory=dict)


class ImpactDetector:
    """Turns per-step :class:`~testbed.sim.car.WheelContacts` into :class:`Impact` events.

    Args:
        robot: for R, k_r and m.
        world: a :class:`testbed.world.WorldConfig`; its :func:`build_static_objects` give
            each object's kind and nominal height, and :func:`terrain_height_m` the true H of
            traversable terrain at the contact. Or pass ``objects`` directly (nominal H).
        objects: static objects (``name``, ``kind``, ``height_m``), e.g.
            ``Simulation.static_objects.values()``; extends/overrides the world's.
        window_s: how long after first contact the peak is searched (s).
        rearm_s: a wheel must be off an obstacle this long before it can hit it again (s).
        min_tilt_rad: minimal tilt of the first contact normal from vertical.
        dt_s: physics step, to size the 20 ms static-load average.
    """

    def __init__(
        self,
        robot: RobotConfig,
        world: Any | None = None,
        *,
        objects: Iterable[Any] = (),
        window_s: float = 0.25,
        rearm_s: float = 0.3,
        min_tilt_rad: float = math.radians(5.0),
        dt_s: float = 1.0 / 2000.0,
    ) -> None:
        self.robot = robot
        self._heights: dict[str, float] = {}
        self._traversable: set[str] = set()
        self._ground: set[str] = set()
        self._terrain: Any | None = None  # the ground's Terrain, when it has one
        self.world = world
        objs = list(objects)
        # objects standing on terrain: their base plane (testbed.world.placement) and its normal
        self._planes: dict[str, Any] = {}
        self._plane_normals: dict[str, tuple[float, float, float]] = {}
        if world is not None:
            from testbed.world import build_static_objects
            from testbed.world.placement import base_planes

            objs = [*build_static_objects(world), *objs]
            self._planes = base_planes(world)
            self._plane_normals = {name: plane.normal for name, plane in self._planes.items()}
        for o in objs:
            self._heights[o.name] = float(o.height_m)
            if o.traversable:
                self._traversable.add(o.name)
            if o.kind == "ground":
                self._ground.add(o.name)
                if self._terrain is None:
                    self._terrain = getattr(o, "terrain", None)
        self.window_s = window_s
        self.rearm_s = rearm_s
        self._max_sin = math.cos(min_tilt_rad)  # sin(psi) must stay below cos(tilt)
        self._base_normal = getattr(self._terrain, "base_normal", None)
        self._terrain_open = 0  # open terrain events (none: a wheel without kinematics is done)
        self._radius_m = robot.wheel_radius_m
        self._n_avg = max(1, round(0.02 / dt_s))
        self._mem: dict[str, _WheelMemory] = {}
        self._open: dict[tuple[str, str], _Open] = {}
        self.impacts: list[Impact] = []

    def _true_height(self, name: str, point: tuple[float, float, float]) -> float:
        """True H: for traversable terrain with a world, the highest terrain within 1 cm of the
        first contact point (a bump's border, not its crest, is what the wheel hits) above the
        plane the object stands on (z = 0 off terrain); otherwise the object's nominal
        height."""
        nominal = self._heights.get(name, math.nan)
        if self.world is None or name not in self._traversable:
            return nominal
        import numpy as np

        from testbed.world import terrain_height_m

        ang = np.linspace(0.0, 2 * np.pi, 16, endpoint=False)
        xs = np.concatenate([[point[0]], point[0] + 0.01 * np.cos(ang)])
        ys = np.concatenate([[point[1]], point[1] + 0.01 * np.sin(ang)])
        h = float(np.max(terrain_height_m(self.world, xs, ys)))
        plane = self._planes.get(name)
        if plane is not None:
            h -= float(plane.height_m(point[0], point[1]))
        return min(h, nominal) if math.isfinite(nominal) else h

    def _is_obstacle(self, name: str) -> bool:
        return name not in self._ground

    def update(self, time_s: float, contacts: WheelContacts, state: VehicleState | None = None
               ) -> list[Impact]:
        """Feed one physics step; returns the impacts that closed during this step."""
        closed: list[Impact] = []
        for w in contacts.wheels:
            mem = self._mem.get(w.name)
            if mem is None:
                mem = self._mem[w.name] = _WheelMemory(deque(maxlen=self._n_avg))
            touching_now: set[str] = set()
            if self._terrain is not None and (self._terrain_open
                                              or w.center_velocity_mps is not None):
                self._terrain_contacts(time_s, w, mem, touching_now)
            for oc in w.objects:
                if not self._is_obstacle(oc.name):
                    continue
                touching_now.add(oc.name)
                key = (w.name, oc.name)
                ev = self._open.get(key)
                if ev is None:
                    last = mem.last_touch_s.get(oc.name, -math.inf)
                    n = oc.normal
                    up = self._plane_normals.get(oc.name, _UP)  # the ground the object is on
                    sin_psi = (n[0] * up[0] + n[1] * up[1] + n[2] * up[2]) / math.sqrt(
                        n[0] * n[0] + n[1] * n[1] + n[2] * n[2])
                    if time_s - last > self.rearm_s and sin_psi < self._max_sin:
                        load = (sum(mem.loads) / len(mem.loads)) if mem.loads else 0.0
                        v = w.center_velocity_mps
                        if v is not None:  # this step's wheel-centre speed (force still ~0)
                            speed = math.hypot(v[0], v[1])
                        elif state is not None:
                            speed = abs(state.speed_mps)
                        else:
                            speed = mem.last_speed
                        ev = _Open(
                            w.name, oc.name, time_s, speed,
                            self._true_height(oc.name, oc.point),
                            math.asin(max(-1.0, min(1.0, sin_psi))), load,
                            point=(float(oc.point[0]), float(oc.point[1]), float(oc.point[2])),
                        )
                        # Slow wheels take longer to climb the edge: keep the window open
                        # until the centre has passed above it (R cos(psi) / v), max 2 s.
                        climb = self.robot.wheel_radius_m * math.cos(ev.psi_rad)
                        ev.window_s = max(self.window_s, min(2.0, climb / max(speed, 0.05)))
                        self._open[key] = ev
                mem.last_touch_s[oc.name] = time_s
                if ev is not None:
                    ev.last_contact_s = time_s
                    ev.peak_pen = max(ev.peak_pen, oc.compression_m)
                    ev.peak_raw_energy = max(ev.peak_raw_energy, oc.energy_j)
            # Close this wheel's events whose window ended or whose contact was lost.
            for key in [k for k in self._open if k[0] == w.name]:
                ev = self._open[key]
                lost = key[1] not in touching_now and time_s - ev.last_contact_s > 0.02
                if lost or time_s - ev.time_s >= ev.window_s:
                    closed.append(self._close(self._open.pop(key)))
            # Memory for the next step: pre-impact load and speed.
            if not any(k[0] == w.name for k in self._open):
                mem.loads.append(w.normal_force_n)
            v = w.center_velocity_mps
            if v is not None:
                mem.last_speed = math.hypot(v[0], v[1])
        self.impacts.extend(closed)
        return closed

    def _terrain_contacts(self, time_s: float, w: WheelContact, mem: _WheelMemory,
                          touching_now: set[str]) -> None:
        """One wheel's ground contacts on terrain: follow its open feature events, open new
        ones (see the module docstring). Adds the features it touches to ``touching_now``."""
        ground = [oc for oc in w.objects if oc.name in self._ground]
        if not ground:
            return
        claimed: set[int] = set()
        for key, ev in self._open.items():
            if ev.track is None or key[0] != w.name:
                continue
            tx, ty, tz = ev.track
            best, best_d2 = -1, TRACK_RADIUS_M * TRACK_RADIUS_M
            for i, oc in enumerate(ground):
                px, py, pz = oc.point
                d2 = (px - tx) ** 2 + (py - ty) ** 2 + (pz - tz) ** 2
                if d2 <= best_d2:
                    best, best_d2 = i, d2
            if best < 0:
                continue
            oc = ground[best]
            claimed.add(best)
            ev.track = (float(oc.point[0]), float(oc.point[1]), float(oc.point[2]))
            ev.last_contact_s = time_s
            ev.peak_pen = max(ev.peak_pen, oc.compression_m)
            ev.peak_raw_energy = max(ev.peak_raw_energy, oc.energy_j)
            touching_now.add(key[1])
            mem.last_touch_s[key[1]] = time_s
        v, c = w.center_velocity_mps, w.center_position_m
        if v is None or c is None:
            return  # no kinematics this step: no contact region appeared (Car.raw_contacts)
        for i, oc in enumerate(ground):
            if i not in claimed:
                self._terrain_candidate(time_s, w, oc, v, c, mem, touching_now)

    def _terrain_candidate(self, time_s: float, w: WheelContact, oc: ObjectContact,
                           v: tuple[float, float, float], c: tuple[float, float, float],
                           mem: _WheelMemory, touching_now: set[str]) -> None:
        """Open a feature event for ground contact ``oc`` if it is one (module docstring)."""
        px, py, pz = oc.point
        bx, by, bz = self._base_normal(px, py)
        nx, ny, nz = oc.normal
        sin_psi = (nx * bx + ny * by + nz * bz) / math.sqrt(nx * nx + ny * ny + nz * nz)
        if sin_psi >= self._max_sin:
            return  # along the base surface: the local ground
        vn = v[0] * bx + v[1] * by + v[2] * bz
        if (nx * (v[0] - vn * bx) + ny * (v[1] - vn * by) + nz * (v[2] - vn * bz)) >= 0.0:
            return  # the wheel rolls away from it (a pothole's near rim)
        feature = self._terrain.feature_at(px, py)
        name = feature.name if feature is not None else TERRAIN_OBSTACLE
        last = mem.last_touch_s.get(name, -math.inf)
        mem.last_touch_s[name] = time_s
        touching_now.add(name)
        key = (w.name, name)
        if key in self._open or time_s - last <= self.rearm_s:
            return
        r = self._radius_m
        height = (px - c[0]) * bx + (py - c[1]) * by + (pz - c[2]) * bz + r
        speed = math.hypot(v[0], v[1])
        load = (sum(mem.loads) / len(mem.loads)) if mem.loads else 0.0
        point = (float(px), float(py), float(pz))
        ev = _Open(w.name, name, time_s, speed, height,
                   math.asin(max(-1.0, min(1.0, sin_psi))), load, point=point, track=point,
                   last_contact_s=time_s, peak_pen=oc.compression_m,
                   peak_raw_energy=oc.energy_j)
        climb = r * math.cos(ev.psi_rad)  # as for objects: until the centre is above it
        ev.window_s = max(self.window_s, min(2.0, climb / max(speed, 0.05)))
        self._open[key] = ev
        self._terrain_open += 1

    def flush(self) -> list[Impact]:
        """Close and return every open impact (call at the end of a run)."""
        closed = [self._close(ev) for ev in self._open.values()]
        self._open.clear()
        self.impacts.extend(closed)
        return closed

    def _close(self, ev: _Open) -> Impact:
        if ev.track is not None:
            self._terrain_open -= 1
        r = self.robot
        k = r.tyre_stiffness_n_per_m
        static = max(ev.static_load_n, 0.0) * math.sin(max(ev.psi_rad, 0.0)) / k
        dyn = max(ev.peak_pen - static, 0.0)
        h = ev.height_m
        predicted = paper_energy_j(ev.speed_mps, h, r) if math.isfinite(h) else math.nan
        return Impact(
            wheel=ev.wheel, obstacle=ev.obstacle, time_s=ev.time_s, speed_mps=ev.speed_mps,
            height_m=h, psi_rad=ev.psi_rad, peak_compression_m=ev.peak_pen,
            peak_energy_j=0.5 * k * dyn * dyn, predicted_j=predicted,
            static_compression_m=static, raw_peak_energy_j=ev.peak_raw_energy,
            paper_psi_rad=paper_psi_rad(h, r.wheel_radius_m) if math.isfinite(h) else math.nan,
            static_load_n=ev.static_load_n, duration_s=ev.last_contact_s - ev.time_s,
            contact_point_m=ev.point,
        )
