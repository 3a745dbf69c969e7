"""The loop's recorder: the MCAP log and the analysis of the wheel contacts.

Nothing here feeds back into the loop: the recorder decodes each physics step's raw contact
points into wheel measurements, keeps their peaks per ``/wheels/contact`` interval, detects the
impacts (``/impacts``) and writes every message of the run. So it can run beside the loop:
:class:`InlineRecorder` does the work in the calling process;
:class:`testbed.loop.worker.LoopWorker` has the same methods and runs an :class:`InlineRecorder`
in a worker process, fed with the raw contacts packed by :func:`pack_contacts`.
"""

from __future__ import annotations

import marshal
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

from testbed.errors import LogError
from testbed.logs.writer import McapLogger
from testbed.robot.config import RobotConfig
from testbed.sim.car import WheelContactDecoder, WheelContacts
from testbed.sim.impacts import Impact, ImpactDetector


class ObjectInfo(NamedTuple):
    """What the impact detector needs of a static object (no mesh: cheap to send)."""

    name: str
    kind: str
    height_m: float
    traversable: bool


@dataclass(frozen=True)
class ContactSpec:
    """Everything :class:`ContactMonitor` needs, picklable.

    Attributes:
        robot: for the impact model (R, k_r, m).
        world: the scenario's ``WorldConfig`` (true terrain heights), or None.
        objects: the loaded static objects.
        decoder: the car's :class:`~testbed.sim.car.WheelContactDecoder`.
        dt_s: physics step (s).
        steps_per_wheel_log: physics steps per ``/wheels/contact`` message.
    """

    robot: RobotConfig
    world: Any
    objects: tuple[ObjectInfo, ...]
    decoder: WheelContactDecoder
    dt_s: float
    steps_per_wheel_log: int


@dataclass
class RecorderSummary:
    """What the recorder measured over the run (for the run's result)."""

    impacts: list[dict[str, Any]] = field(default_factory=list)
    max_wheel_energy_j: float = 0.0
    obstacle_speeds_mps: dict[str, float] = field(default_factory=dict)
    busy_s: float = 0.0  # wall time spent inside the recorder's calls
    error: str | None = None
    # wall time of the worker's perception per part (lidar, mapping, logging), when it has one
    perception_timings: dict[str, float] = field(default_factory=dict)


def impact_record(impact: Impact) -> dict[str, Any]:
    """The ``/impacts`` payload (and the run result's row) of one impact."""
    return {
        "time_s": impact.time_s,
        "wheel": impact.wheel,
        "obstacle": impact.obstacle,
        "speed_mps": impact.speed_mps,
        "height_m": impact.height_m,
        "psi_rad": impact.psi_rad,
        "peak_compression_m": impact.peak_compression_m,
        "predicted_j": impact.predicted_j,
        "measured_j": impact.peak_energy_j,
        # where the wheel first touched the obstacle (world; the impact marker's position)
        "contact_xyz_m": (None if impact.contact_point_m is None
                          else [float(v) for v in impact.contact_point_m]),
    }


class ContactMonitor:
    """Per physics step: decode the contacts, detect impacts, keep the interval peaks, log.

    Args:
        spec: see :class:`ContactSpec`.
        logger: where ``/impacts`` (and each impact's marker on ``/impacts/markers``) and
            ``/wheels/contact`` go.
    """

    def __init__(self, spec: ContactSpec, logger: McapLogger) -> None:
        self.spec = spec
        self.logger = logger
        self.decoder = spec.decoder
        self.detector = ImpactDetector(spec.robot, spec.world, objects=spec.objects,
                                       dt_s=spec.dt_s)
        self._ground = {o.name for o in spec.objects if o.kind == "ground"}
        self._peaks: dict[str, dict[str, Any]] = {}
        self._last: WheelContacts | None = None
        self.impacts: list[dict[str, Any]] = []
        self.max_wheel_energy_j = 0.0
        self.obstacle_speeds_mps: dict[str, float] = {}
        self._period_energy: dict[str, float] = {}

    def step(self, step: int, points: tuple, states: tuple | None) -> None:
        """The raw measurement after physics step number ``step`` (time ``step * dt_s``)."""
        spec = self.spec
        time_s = step * spec.dt_s
        contacts = self.decoder.decode(time_s, points, states)
        for impact in self.detector.update(time_s, contacts):
            record = impact_record(impact)
            if record["contact_xyz_m"] is None:  # not recorded: the wheel's lowest point now
                record["contact_xyz_m"] = _wheel_bottom(contacts, impact.wheel,
                                                        spec.robot.wheel_radius_m)
            self.impacts.append(record)
            self.logger.log_json("/impacts", time_s, record)
            self.logger.log_impact_marker(time_s, record)
        peaks = self._peaks
        for w in contacts.wheels:
            peak = peaks.get(w.name)
            if peak is None or w.energy_j > peak["energy_j"]:
                peaks[w.name] = {
                    "normal_force_n": w.normal_force_n,
                    "compression_m": w.compression_m,
                    "energy_j": w.energy_j,
                    "touching": w.touching or "",
                }
            elif w.touching and not peak["touching"]:
                peak["touching"] = w.touching
            if w.energy_j > self.max_wheel_energy_j:
                self.max_wheel_energy_j = w.energy_j
            if w.energy_j > self._period_energy.get(w.name, 0.0):
                self._period_energy[w.name] = w.energy_j
        self._last = contacts
        if step % spec.steps_per_wheel_log == 0:
            self.logger.log_json("/wheels/contact", time_s, {
                "time_s": time_s, "interval_s": spec.steps_per_wheel_log * spec.dt_s,
                "wheels": peaks,
            })
            self._peaks = {}

    def take_period_energy(self) -> dict[str, float]:
        """Each wheel's largest tyre energy [J] since the last call (then forgotten)."""
        out, self._period_energy = self._period_energy, {}
        return out

    def last_contacts(self) -> dict[str, dict[str, Any]]:
        """Each wheel's contact after the last physics step: normal force [N], compression
        [m], energy [J] and what it touches."""
        if self._last is None:
            return {}
        return {w.name: {"normal_force_n": w.normal_force_n, "compression_m": w.compression_m,
                         "energy_j": w.energy_j, "touching": w.touching or ""}
                for w in self._last.wheels}

    def vehicle_speed(self, speed_mps: float) -> None:
        """The car's speed now: counted as the speed over each obstacle a wheel touched in the
        last step (the run summary's "speed over each obstacle")."""
        if self._last is None:
            return
        speeds = self.obstacle_speeds_mps
        for w in self._last.wheels:
            for obj in w.objects:
                if obj.name not in self._ground:
                    speeds[obj.name] = max(speeds.get(obj.name, 0.0), speed_mps)


def _wheel_bottom(contacts: WheelContacts, wheel: str, radius_m: float) -> list[float] | None:
    """The point a wheel radius below the wheel's centre (world), if the decoder had it."""
    for w in contacts.wheels:
        if w.name == wheel and w.center_position_m is not None:
            x, y, z = w.center_position_m
            return [float(x), float(y), float(z) - radius_m]
    return None


def pack_contacts(step: int, points: tuple, states: tuple | None) -> bytes:
    """One step's raw measurement as bytes (``marshal``: the tuples of Python floats and ints
    that ``getContactPoints`` and ``getLinkStates`` return, exactly, in ~2 us; pickling them
    costs more than decoding them). Both ends run the same interpreter, as marshal requires."""
    return marshal.dumps((step, points, states))


def unpack_contacts(packed: bytes) -> tuple[int, tuple, tuple | None]:
    """The ``(step, points, states)`` of :func:`pack_contacts`.

    Raises:
        LogError: if the ids were not Python ints (marshal stores numpy scalars as raw
            bytes, which the decoder would silently not match).
    """
    step, points, states = marshal.loads(packed)
    if type(step) is not int or any(type(cp[2]) is not int or type(cp[3]) is not int
                                    for cp in points):
        raise LogError("contact points must hold Python ints and floats, as PyBullet "
                       "returns them")
    return step, points, states


class InlineRecorder(McapLogger):
    """The MCAP logger plus the wheel-contact analysis, in this process.

    Args:
        path: the MCAP file (see :class:`McapLogger`).
        live: stream the log live to the Foxglove app as well: a
            :class:`~testbed.logs.live.LiveAddress` (see :class:`McapLogger`), or None.
    """

    def __init__(self, path: str | Path, live: Any = None) -> None:
        super().__init__(path, live=live)
        self.monitor: ContactMonitor | None = None
        self._car_logged = False
        self.busy_s = 0.0

    def start_contacts(self, spec: ContactSpec) -> None:
        """Start the contact analysis (once the simulation, and so the car, exists), and draw
        the car: its body and wheels on ``/scene`` in ``base_link`` (:meth:`McapLogger.log_car`
        with ``spec.robot``, at time 0), once per log."""
        self.monitor = ContactMonitor(spec, self)
        if not self._car_logged:
            self.log_car(spec.robot, 0.0)

    def log_car(self, robot: RobotConfig, time_s: float = 0.0) -> None:
        """See :meth:`McapLogger.log_car`; :meth:`start_contacts` already calls it."""
        super().log_car(robot, time_s)
        self._car_logged = True

    def contacts(self, step: int, points: tuple, states: tuple | None) -> None:
        """The raw measurement after physics step ``step`` (see :meth:`ContactMonitor.step`)."""
        if self.monitor is None:
            raise LogError("contacts recorded before start_contacts()")
        self.monitor.step(step, points, states)

    def packed_contacts(self, steps: list[bytes]) -> None:
        """Several steps' measurements packed by :func:`pack_contacts`, in order."""
        for packed in steps:
            self.contacts(*unpack_contacts(packed))

    def vehicle_speed(self, speed_mps: float) -> None:
        """See :meth:`ContactMonitor.vehicle_speed` (nothing before :meth:`start_contacts`)."""
        if self.monitor is not None:
            self.monitor.vehicle_speed(speed_mps)

    def event(self, time_s: float, kind: str, message: str) -> None:
        """A ``/run/events`` message."""
        self.log_json("/run/events", time_s, {"time_s": time_s, "kind": kind, "message": message})

    @property
    def impact_count(self) -> int:
        """Impacts detected so far."""
        return 0 if self.monitor is None else len(self.monitor.impacts)

    def summary(self) -> RecorderSummary:
        """What the contact analysis measured so far (copies)."""
        m = self.monitor
        if m is None:
            return RecorderSummary(busy_s=self.busy_s)
        return RecorderSummary(list(m.impacts), m.max_wheel_energy_j,
                               dict(m.obstacle_speeds_mps), self.busy_s)
