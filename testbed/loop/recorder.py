"""The loop's recorder: the MCAP log and the analysis of the wheel contacts.

Nothing here feeds back into the loop: the recorder decodes each physics step's raw contact
points into wheel measurements, keeps their peaks per ``/wheels/contact`` interval, detects the
impacts (``/impacts``) and writes every message of the run. So it can run beside the loop:

- :class:`InlineRecorder` does the work in the calling process (a :class:`McapLogger` plus the
  :class:`ContactMonitor`);
- :class:`ProcessRecorder` has the same methods and runs an :class:`InlineRecorder` in a worker
  process (the second core). Calls are queued in order and sent in batches, so the worker sees
  the same calls in the same order as an inline recorder would, and writes the same messages.

The worker ignores SIGINT and SIGTERM (the loop's process handles them and closes the recorder,
which finishes the file); if the loop's process dies, the worker sees its pipe close and
finishes the file itself. An error inside the worker is reported by the next call that sends a
batch (as :class:`~testbed.errors.LogError`) and by :meth:`ProcessRecorder.summary`.
"""

from __future__ import annotations

import contextlib
import fcntl
import math
import os
import signal
import subprocess
import sys
import time
from array import array
from dataclasses import dataclass, field
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any, NamedTuple

from testbed.errors import LogError
from testbed.logs.writer import McapLogger, check_writable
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
    }


class ContactMonitor:
    """Per physics step: decode the contacts, detect impacts, keep the interval peaks, log.

    Args:
        spec: see :class:`ContactSpec`.
        logger: where ``/impacts`` and ``/wheels/contact`` go.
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

    def step(self, step: int, points: tuple, states: tuple | None) -> None:
        """The raw measurement after physics step number ``step`` (time ``step * dt_s``)."""
        spec = self.spec
        time_s = step * spec.dt_s
        contacts = self.decoder.decode(time_s, points, states)
        for impact in self.detector.update(time_s, contacts):
            self.impacts.append(impact_record(impact))
            self.logger.log_json("/impacts", time_s, self.impacts[-1])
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
        self._last = contacts
        if step % spec.steps_per_wheel_log == 0:
            self.logger.log_json("/wheels/contact", time_s, {
                "time_s": time_s, "interval_s": spec.steps_per_wheel_log * spec.dt_s,
                "wheels": peaks,
            })
            self._peaks = {}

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


def pack_contacts(buffer: array, step: int, points: tuple, states: tuple | None) -> None:
    """Append one step's raw measurement to ``buffer`` as doubles (cheap to pickle, and no
    Python objects kept alive): ``step, n_points, has_states``, then per point ``body, link,
    distance, normal force, normal (3), position on the body (3)``, then with states per wheel
    ``position (3), velocity (3)``. Only the fields :class:`WheelContactDecoder` reads."""
    ext = buffer.extend
    ext((step, len(points), 0.0 if states is None else 1.0))
    for cp in points:
        ext((cp[2], cp[3], cp[8], cp[9], *cp[7], *cp[6]))
    if states is not None:
        for ls in states:
            ext(ls[0])
            ext(ls[6])


def unpack_contacts(buffer: array) -> list[tuple[int, tuple, tuple | None]]:
    """The ``(step, points, states)`` of :func:`pack_contacts`; the points and states are
    tuples with the fields the decoder reads at their ``getContactPoints`` / ``getLinkStates``
    indices (the others None)."""
    out = []
    i, n = 0, len(buffer)
    while i < n:
        step, n_points, has_states = int(buffer[i]), int(buffer[i + 1]), buffer[i + 2]
        i += 3
        points = []
        for _ in range(n_points):
            b, link, dist, force, nx, ny, nz, px, py, pz = buffer[i:i + 10]
            points.append((None, None, int(b), int(link), None, None, (px, py, pz),
                           (nx, ny, nz), dist, force))
            i += 10
        states = None
        if has_states:
            states = []
            for _ in range(4):
                x, y, z, vx, vy, vz = buffer[i:i + 6]
                states.append(((x, y, z), None, None, None, None, None, (vx, vy, vz)))
                i += 6
            states = tuple(states)
        out.append((step, tuple(points), states))
    return out


class InlineRecorder(McapLogger):
    """The MCAP logger plus the wheel-contact analysis, in this process.

    Args:
        path: the MCAP file (see :class:`McapLogger`).
    """

    def __init__(self, path: str | Path) -> None:
        super().__init__(path)
        self.monitor: ContactMonitor | None = None
        self.busy_s = 0.0

    def start_contacts(self, spec: ContactSpec) -> None:
        """Start the contact analysis (once the simulation, and so the car, exists)."""
        self.monitor = ContactMonitor(spec, self)

    def contacts(self, step: int, points: tuple, states: tuple | None) -> None:
        """The raw measurement after physics step ``step`` (see :meth:`ContactMonitor.step`)."""
        if self.monitor is None:
            raise LogError("contacts recorded before start_contacts()")
        self.monitor.step(step, points, states)

    def packed_contacts(self, buffer: array) -> None:
        """Several steps' measurements packed by :func:`pack_contacts`, in order."""
        for step, points, states in unpack_contacts(buffer):
            self.contacts(step, points, states)

    def vehicle_speed(self, speed_mps: float) -> None:
        if self.monitor is not None:
            self.monitor.vehicle_speed(speed_mps)

    def event(self, time_s: float, kind: str, message: str) -> None:
        """A ``/run/events`` message."""
        self.log_json("/run/events", time_s, {"time_s": time_s, "kind": kind, "message": message})

    @property
    def impact_count(self) -> int:
        return 0 if self.monitor is None else len(self.monitor.impacts)

    def summary(self) -> RecorderSummary:
        m = self.monitor
        if m is None:
            return RecorderSummary(busy_s=self.busy_s)
        m_impacts = list(m.impacts)
        return RecorderSummary(m_impacts, m.max_wheel_energy_j, dict(m.obstacle_speeds_mps),
                               self.busy_s)


_F_SETPIPE_SZ = 1031  # fcntl.F_SETPIPE_SZ (Python >= 3.10 on Linux has the name too)
_PIPE_BYTES = 1 << 20  # the default /proc/sys/fs/pipe-max-size

#: Calls a :class:`ProcessRecorder` forwards to its worker's :class:`InlineRecorder`.
_FORWARDED = frozenset({
    "log_json", "log_transform", "log_point_cloud", "log_grid", "log_plan", "log_scene",
    "add_metadata", "start_contacts", "vehicle_speed", "event", "flush",
})


class ProcessRecorder:
    """An :class:`InlineRecorder` in a worker process, with the same methods.

    Calls return at once: they are appended to a batch, and a batch is pickled into the pipe to
    the worker every ``batch_items`` calls (or at :meth:`summary` / :meth:`close`). The pipe's
    buffer is enlarged (1 MiB) so that a send returns at once while the worker keeps up, and
    blocks (back-pressure, nothing is dropped) when it does not. The worker answers only
    requests, and otherwise reports its failure (raised as :class:`LogError` by the next
    hand-off) and its impact count.

    The worker is a fresh ``python -c`` interpreter talking over two pipes: unlike
    ``multiprocessing``'s spawn it never re-runs the caller's ``__main__`` script, and unlike a
    fork it does not copy a process that holds solver and compiler threads.

    Args:
        path: the MCAP file; checked to be writable here (:class:`LogError` otherwise).
        batch_items: calls per batch.
    """

    def __init__(self, path: str | Path, *, batch_items: int = 512) -> None:
        self.path = Path(path)
        check_writable(self.path)
        to_worker_r, to_worker_w = os.pipe()
        from_worker_r, from_worker_w = os.pipe()
        package_root = str(Path(__file__).resolve().parents[2])
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join(
            [package_root, *([env["PYTHONPATH"]] if env.get("PYTHONPATH") else [])]
        )
        try:
            self._proc = subprocess.Popen(
                [sys.executable, "-c", "from testbed.loop.recorder import _worker_entry; "
                 f"_worker_entry({to_worker_r}, {from_worker_w})", str(self.path)],
                pass_fds=(to_worker_r, from_worker_w), stdin=subprocess.DEVNULL, env=env,
            )
        finally:
            # Only the worker may hold these ends: its reads see EOF when this process dies.
            os.close(to_worker_r)
            os.close(from_worker_w)
        with contextlib.suppress(OSError):  # Linux only; elsewhere the default buffer
            fcntl.fcntl(to_worker_w, _F_SETPIPE_SZ, _PIPE_BYTES)
        self._to_worker = Connection(to_worker_w, readable=False)
        self._from_worker = Connection(from_worker_r, writable=False)
        self._batch: list[tuple[str, tuple]] = []
        self._batch_items = batch_items
        self._closed = False
        self._ready = False
        self._summary: RecorderSummary | None = None
        self._failure: str | None = None
        self._impact_count = 0
        self._contacts = array("d")  # packed steps not yet in the batch
        self._contact_steps = 0

    # -- the calls ------------------------------------------------------------------------
    def __getattr__(self, name: str) -> Any:
        if name not in _FORWARDED:
            raise AttributeError(name)

        def forward(*args: Any) -> None:
            if self._closed:
                raise LogError(f"log {self.path} is already closed")
            if self._contact_steps:  # keep the calls in order
                self._close_contacts()
            self._batch.append((name, args))
            if len(self._batch) >= self._batch_items:
                self._hand_off()

        return forward

    def contacts(self, step: int, points: tuple, states: tuple | None) -> None:
        """As :meth:`InlineRecorder.contacts`; packed (:func:`pack_contacts`): it is called
        every physics step, and pickling the raw tuples would cost more than decoding them."""
        pack_contacts(self._contacts, step, points, states)
        self._contact_steps += 1
        if self._contact_steps + len(self._batch) >= self._batch_items:
            if self._closed:
                raise LogError(f"log {self.path} is already closed")
            self._close_contacts()
            self._hand_off()

    def _close_contacts(self) -> None:
        self._batch.append(("packed_contacts", (self._contacts,)))
        self._contacts = array("d")
        self._contact_steps = 0

    @property
    def impact_count(self) -> int:
        """Impacts the worker had found at the last hand-off (it lags the loop by a batch)."""
        return self._impact_count

    def wait_ready(self, timeout_s: float = 120.0) -> None:
        """Block until the worker has opened the log (raises :class:`LogError` otherwise)."""
        if not self._ready:
            self._check_reply(self._receive("ready", timeout_s))
            self._ready = True

    # -- plumbing -------------------------------------------------------------------------
    def _receive(self, what: str, timeout_s: float | None) -> tuple[str, Any]:
        """The next answer, after the unprompted reports (failure, impact count) before it;
        with ``timeout_s=None`` only those reports that are already there (then None)."""
        while True:
            if not self._from_worker.poll(0.0 if timeout_s is None else timeout_s):
                if timeout_s is None:
                    return ("none", None)
                raise LogError(f"the recorder process did not answer {what!r} in {timeout_s:g} s")
            try:
                kind, value = self._from_worker.recv()
            except (EOFError, OSError):
                code = self._proc.poll()
                return ("error", f"the recorder process ended unexpectedly (exit code {code})")
            if kind == "impacts":
                self._impact_count = value
            elif kind == "failed":
                self._failure = value
                if timeout_s is None:
                    return (kind, value)
            else:
                return (kind, value)

    @staticmethod
    def _check_reply(reply: tuple[str, Any]) -> Any:
        kind, value = reply
        if kind in ("error", "failed"):
            raise LogError(value)
        return value

    def _hand_off(self) -> None:
        self.wait_ready()
        if self._failure is None:
            self._check_reply(self._receive("reports", None))
        if self._batch:
            batch, self._batch = self._batch, []
            self._send(batch)

    def _send(self, batch: list) -> None:
        try:
            self._to_worker.send(batch)
        except (OSError, ValueError) as exc:
            raise LogError(f"the recorder process is gone: {exc}") from None

    def _request(self, name: str, timeout_s: float = 300.0) -> Any:
        if self._contact_steps:
            self._close_contacts()
        self._batch.append((name, ()))
        with contextlib.suppress(LogError):  # a failure is reported, the request still runs
            self._hand_off()
        if self._batch:  # the hand-off raised before sending
            batch, self._batch = self._batch, []
            self._send(batch)
        return self._check_reply(self._receive(name, timeout_s))

    # -- end ------------------------------------------------------------------------------
    def summary(self) -> RecorderSummary:
        """Wait until the worker has processed every call so far; what it measured. Never
        raises: a failed worker gives a summary whose ``error`` says why."""
        if self._summary is None:
            try:
                self._summary = self._request("summary")
            except LogError as exc:  # the worker is gone: nothing it measured is known
                return RecorderSummary(error=str(exc))
        return self._summary

    def close(self) -> None:
        """Finish the log (summary and index) and stop the worker; idempotent."""
        if self._closed:
            return
        try:
            self._request("close")
        finally:
            self._closed = True
            self._to_worker.close()
            try:
                self._proc.wait(timeout=30.0)
            except subprocess.TimeoutExpired:  # pragma: no cover - a wedged worker
                self._proc.kill()
            self._from_worker.close()

    @property
    def closed(self) -> bool:
        return self._closed


def _worker_entry(inbox_fd: int, outbox_fd: int) -> None:
    """``python -c`` entry of the worker: the log path is ``sys.argv[1]``."""
    _worker_main(sys.argv[1], Connection(inbox_fd, writable=False),
                 Connection(outbox_fd, readable=False))


def _worker_main(path: str, inbox: Connection, outbox: Connection) -> None:
    """The worker process: an :class:`InlineRecorder` fed by the batches in ``inbox``."""
    # The loop's process decides when the run ends; Ctrl-C in a terminal signals the whole group.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    try:
        recorder = InlineRecorder(path)
    except LogError as exc:
        outbox.send(("error", str(exc)))
        return
    outbox.send(("ready", None))
    error: str | None = None
    impacts = 0
    try:
        while True:
            try:
                batch = inbox.recv()
            except (EOFError, OSError):  # the loop's process is gone: finish the file
                break
            t0 = time.perf_counter()
            for name, args in batch:
                if name == "summary":
                    summary = recorder.summary()
                    summary.error = error
                    outbox.send(("ok", summary))
                    continue
                if name == "close":
                    recorder.close()
                    outbox.send(("error", error) if error else ("ok", None))
                    return
                if error is not None:
                    continue  # after a failure only the file's end matters
                try:
                    getattr(recorder, name)(*args)
                except Exception as exc:
                    error = f"recorder {name}: {type(exc).__name__}: {exc}"
                    outbox.send(("failed", error))
                    with contextlib.suppress(Exception):
                        recorder.event(_last_time(args), "error", error)
            if recorder.impact_count != impacts:
                impacts = recorder.impact_count
                outbox.send(("impacts", impacts))
            recorder.busy_s += time.perf_counter() - t0
    finally:
        recorder.close()


def _last_time(args: tuple) -> float:
    for a in args:
        if isinstance(a, float) and math.isfinite(a) and a >= 0:
            return a
    return 0.0
