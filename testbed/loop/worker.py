"""The loop's worker process: the recorder and the perception, beside the loop.

:class:`LoopWorker` has the methods of an :class:`~testbed.loop.recorder.InlineRecorder` and of
an :class:`~testbed.loop.perception.InlinePerception`, and does their work in a second process
(the machine's second core): the loop's process keeps only the physics, the planner and the
raw measurements. Every call goes into one ordered stream, so the worker sees the calls in the
order the loop made them, and writes the same messages as the inline classes would.

- Calls return at once: they are appended to a batch, pickled into the pipe to the worker every
  ``batch_items`` calls, at each scan (:meth:`LoopWorker.submit`), and at
  :meth:`~LoopWorker.summary` / :meth:`~LoopWorker.close`. The pipes' buffers are enlarged
  (1 MiB) so that a send returns at once while the worker keeps up, and blocks (back-pressure,
  nothing dropped) when it does not.
- The worker answers on a second pipe with small messages only (so it never blocks on them):
  where the map of each scan is (the maps themselves go through shared memory,
  :class:`MapSlots`), the answers to requests, its impact count, and a failure (raised as
  :class:`~testbed.errors.LogError` by the next call that sends).
- The worker is a fresh ``python -c`` interpreter (:func:`testbed.startup.spawn_worker`): unlike
  ``multiprocessing``'s spawn it never re-runs the caller's ``__main__`` script, and unlike a
  fork it does not copy a process that holds solver and compiler threads. The command line
  starts it before it imports the stack (:func:`testbed.startup.prestart_worker`), so its first
  message is its log's path.
- The worker runs in a session of its own and ignores SIGINT and SIGTERM: the loop's process
  handles them and closes the worker, which finishes the file. If the loop's process dies, the
  worker sees its pipe close and finishes the file itself.
"""

from __future__ import annotations

import contextlib
import math
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

import numpy as np

from testbed import startup
from testbed.errors import LogError
from testbed.logs.live import LiveAddress, parse_live_address
from testbed.logs.writer import check_writable
from testbed.loop.perception import MapLatency, Perception, PerceptionSpec
from testbed.loop.recorder import InlineRecorder, RecorderSummary, pack_contacts
from testbed.mapping import MapSnapshot

#: Recorder calls forwarded to the worker's :class:`InlineRecorder` as they are.
_FORWARDED = frozenset({
    "log_json", "log_transform", "log_point_cloud", "log_grid", "log_plan", "log_route",
    "log_scene",
    "add_metadata", "start_contacts", "vehicle_speed", "event", "flush", "log_car",
})


class MapSlots:
    """Maps handed from the worker to the loop through shared memory: ``count`` slots of one
    snapshot each in a file under /dev/shm (or the temp directory), so that a 1.6 MB map is
    copied once, instead of pickled through a pipe.

    A slot's header holds the step of its map twice, written before and after the arrays. The
    worker announces a map through the pipe only once it is written (the pipe orders the two
    processes); a reader copies the arrays and checks that both stamps still name the step it
    expects, so a map overwritten while it is copied would be an error, never a silent mix.
    The loop needs at most the maps of ``latency + scans per control period`` scans at once,
    and the slots are used in turn, so a slot is never rewritten while it can still be read (see
    :meth:`LoopWorker.start_perception`).
    """

    _HEADER = 6  # int64: step (begin), scan_count, step (end); float64: origin x, y; spare
    _FIELDS = (("lambda_", np.float64), ("height_diff_m", np.float64),
               ("elevation_m", np.float64), ("safe_count", np.int64),
               ("hazard_count", np.int64), ("known", np.bool_), ("grade_x", np.float64),
               ("grade_y", np.float64), ("forbidden", np.bool_))

    def __init__(self, path: str, shape: tuple[int, int], count: int, resolution_m: float,
                 create: bool) -> None:
        self.path, self.shape, self.count, self.resolution_m = path, shape, count, resolution_m
        self._offsets, self.slot_bytes = self._layout(shape)
        size = self.slot_bytes * count
        if create:
            with open(path, "wb") as fh:
                try:  # the pages now: a full tmpfs is an error here, not a SIGBUS mid-run
                    os.posix_fallocate(fh.fileno(), 0, size)
                except OSError as exc:
                    raise LogError(f"cannot allocate {size / 1e6:.1f} MB of map slots in "
                                   f"{path}: {exc.strerror}") from None
                except AttributeError:  # pragma: no cover - no posix_fallocate here
                    fh.truncate(size)
        self._buf = np.memmap(path, dtype=np.uint8, mode="r+", shape=(size,))

    @classmethod
    def _layout(cls, shape: tuple[int, int]) -> tuple[list[int], int]:
        """Byte offsets of the arrays in a slot (8-byte aligned) and the slot's size."""
        cells = shape[0] * shape[1]
        offsets, offset = [], 8 * cls._HEADER
        for _name, dtype in cls._FIELDS:
            offsets.append(offset)
            offset += -(-cells * np.dtype(dtype).itemsize // 8) * 8
        return offsets, offset

    @classmethod
    def create(cls, shape: tuple[int, int], count: int, resolution_m: float) -> MapSlots:
        """Slots in a new file: under /dev/shm when it has room to spare (containers often
        give it 64 MB), else in the temp directory (the page cache serves it as well)."""
        size = count * cls._layout(shape)[1]
        directory = None
        with contextlib.suppress(OSError):
            if shutil.disk_usage("/dev/shm").free > 8 * size:
                directory = "/dev/shm"
        fd, path = tempfile.mkstemp(prefix="testbed-maps-", dir=directory)
        os.close(fd)
        try:
            return cls(path, shape, count, resolution_m, create=True)
        except BaseException:
            with contextlib.suppress(OSError):
                os.unlink(path)
            raise

    def _views(self, slot: int) -> tuple[np.ndarray, np.ndarray, list[np.ndarray]]:
        base = slot * self.slot_bytes
        ints = self._buf[base:base + 8 * self._HEADER].view(np.int64)
        floats = self._buf[base:base + 8 * self._HEADER].view(np.float64)
        cells = self.shape[0] * self.shape[1]
        arrays = []
        for (_name, dtype), off in zip(self._FIELDS, self._offsets, strict=True):
            n = cells * np.dtype(dtype).itemsize
            arrays.append(self._buf[base + off:base + off + n].view(dtype).reshape(self.shape))
        return ints, floats, arrays

    def write(self, slot: int, step: int, snapshot: MapSnapshot, forbidden: np.ndarray) -> None:
        """Store ``snapshot`` (the map of the scan at ``step``) and the forbidden cells of its
        window in ``slot``."""
        if snapshot.shape != self.shape:
            raise LogError(f"map of shape {snapshot.shape}, slots hold {self.shape}")
        ints, floats, arrays = self._views(slot)
        ints[0] = step
        for (name, _dtype), dst in zip(self._FIELDS, arrays, strict=True):
            dst[...] = forbidden if name == "forbidden" else getattr(snapshot, name)
        ints[1] = snapshot.scan_count
        floats[3], floats[4] = snapshot.origin_xy
        ints[2] = step

    def read(self, slot: int, step: int) -> tuple[MapSnapshot, np.ndarray]:
        """The map of the scan at ``step`` from ``slot`` and its forbidden cells (copies;
        raises LogError if the slot does not hold that map from start to end of the copy)."""
        ints, floats, arrays = self._views(slot)
        if not ints[0] == ints[2] == step:
            raise LogError(f"map slot {slot} holds step {ints[2]}, not {step}")
        fields = {name: arr for (name, _dtype), arr in zip(self._FIELDS, arrays, strict=True)}
        forbidden = fields.pop("forbidden").copy()
        snapshot = MapSnapshot(
            origin_xy=(float(floats[3]), float(floats[4])), resolution_m=self.resolution_m,
            **fields, scan_count=int(ints[1]),
        )  # the constructor copies every array
        if not ints[0] == ints[2] == step:
            raise LogError(f"map slot {slot} was overwritten while it was read (step {step})")
        return snapshot, forbidden

    def close(self, unlink: bool) -> None:
        self._buf = None  # type: ignore[assignment]
        if unlink:
            with contextlib.suppress(OSError):
                os.unlink(self.path)


class LoopWorker:
    """The recorder and the perception in a worker process (see the module docstring).

    Args:
        path: the MCAP file; checked to be writable here (:class:`LogError` otherwise).
        batch_items: calls per batch.
        live: also stream the log to the Foxglove app from the worker (it writes the log):
            a :class:`~testbed.logs.live.LiveAddress`, or None. A server that cannot start
            is a :class:`LogError` at the first call that waits for the worker.
    """

    def __init__(self, path: str | Path, *, batch_items: int = 2048,
                 live: LiveAddress | None = None) -> None:
        self.path = Path(path)
        check_writable(self.path)
        try:  # started before the imports by the command line (testbed.startup), else now
            started = startup.worker_process()
        except OSError as exc:
            raise LogError(f"cannot start the worker process ({sys.executable}): {exc}") from None
        self._proc = started.proc
        to_worker_w, from_worker_r = started.to_worker, started.from_worker
        self._to_worker = Connection(to_worker_w, readable=False)
        self._from_worker = Connection(from_worker_r, writable=False)
        try:  # what it waits for: its log and live address (see _worker_entry)
            self._to_worker.send((str(self.path), None if live is None else str(live)))
        except OSError as exc:
            raise LogError(f"the worker process is gone: {exc}") from None
        self._batch: list[tuple[str, tuple]] = []
        self._batch_items = batch_items
        self._contacts: list[bytes] = []  # packed steps not yet in the batch
        self._closed = False
        self._ready = False
        self._summary: RecorderSummary | None = None
        self._failure: str | None = None
        self._impact_count = 0
        self._latency: MapLatency | None = None
        self._slots: MapSlots | None = None
        self._maps: dict[int, int] = {}  # step of a scan -> the slot its map is in
        self._perception_ready = False
        self.perception_wait_s = 0.0  # time the loop waited for a map

    # -- recorder calls ---------------------------------------------------------------------
    def __getattr__(self, name: str) -> Any:
        if name not in _FORWARDED:
            raise AttributeError(name)

        def forward(*args: Any) -> None:
            self._append(name, args)
            if len(self._batch) >= self._batch_items:
                self._hand_off()

        return forward

    def contacts(self, step: int, points: tuple, states: tuple | None) -> None:
        """As :meth:`InlineRecorder.contacts`; packed (:func:`pack_contacts`): it is called
        every physics step, and pickling the raw tuples would cost more than decoding them."""
        self._contacts.append(pack_contacts(step, points, states))
        if len(self._contacts) + len(self._batch) >= self._batch_items:
            self._close_contacts()
            self._hand_off()

    @property
    def impact_count(self) -> int:
        """Impacts the worker had found at its last report (it lags the loop by a batch)."""
        self._drain(wait_for=None)
        return self._impact_count

    # -- perception calls -------------------------------------------------------------------
    def start_perception(self, spec: PerceptionSpec, latency: MapLatency,
                         scans_per_control: int = 1) -> None:
        """Build the worker's :class:`Perception` (its lidar scene and mapper).

        ``scans_per_control``: lidar periods per control period (rounded up); with the latency
        it sizes the :class:`MapSlots` (the maps the loop may still need, plus two).
        """
        self._latency = latency
        count = latency.latency_scans + scans_per_control + 2
        shape = (spec.mapper.size_y_cells, spec.mapper.size_x_cells)
        self._slots = MapSlots.create(shape, count, spec.mapper.resolution_m)
        self._append("start_perception", (spec, self._slots.path, shape, count))
        self._hand_off()

    def wait_perception(self, timeout_s: float = 300.0) -> None:
        """Block until the worker has built its perception (lidar scene, mapper): the loop
        calls it before its clock starts, so that the first map is not waited for."""
        while not self._perception_ready:
            self._check(self._drain(wait_for="perception", timeout_s=timeout_s))

    def submit(self, step: int, lidar_position: Any, lidar_quat: Any,
               robot_xy: tuple[float, float], cloud: Any = None) -> None:
        """Take the scan at ``step`` (see :meth:`Perception.perceive`); its map comes back
        while the loop goes on."""
        if self._latency is None:
            raise LogError("submit() before start_perception()")
        self._append("perceive", (step, tuple(float(v) for v in lidar_position),
                                  tuple(float(v) for v in lidar_quat),
                                  (float(robot_xy[0]), float(robot_xy[1])), cloud))
        self._latency.taken(step)
        self._hand_off()

    def map_for(self, step: int) -> tuple[MapSnapshot, np.ndarray]:
        """The map the planner uses at physics step ``step`` (see :class:`MapLatency`) and the
        forbidden cells of its window; waits for the worker if it is not there yet."""
        if self._latency is None:
            raise LogError("map_for() before start_perception()")
        chosen = self._latency.scan_for(step)
        t0 = time.perf_counter()
        while chosen not in self._maps:
            self._check(self._drain(wait_for="map"))
        self.perception_wait_s += time.perf_counter() - t0
        for s in [s for s in self._maps if s < chosen]:
            del self._maps[s]
        assert self._slots is not None
        return self._slots.read(self._maps[chosen], chosen)

    # -- plumbing ---------------------------------------------------------------------------
    def _append(self, name: str, args: tuple) -> None:
        if self._closed:
            raise LogError(f"log {self.path} is already closed")
        if self._contacts:  # keep the calls in order
            self._close_contacts()
        self._batch.append((name, args))

    def _close_contacts(self) -> None:
        self._batch.append(("packed_contacts", (self._contacts,)))
        self._contacts = []

    def _drain(self, wait_for: str | None, timeout_s: float = 300.0) -> tuple[str, Any]:
        """Handle the worker's messages; with ``wait_for`` until one that answers (a map, an
        answer or an error), else only those already there. Returns the answer's (kind, value)
        (("none", None) when not waiting). The worker's messages are all small (maps go
        through :class:`MapSlots`), so it never blocks on them and they can wait here."""
        deadline = time.monotonic() + timeout_s
        conn = self._from_worker
        while True:
            if wait_for is None:
                if not conn.poll():
                    return ("none", None)
            elif not conn.poll(max(deadline - time.monotonic(), 0.0)):
                raise LogError(f"the worker process did not answer ({wait_for}) in "
                               f"{timeout_s:g} s")
            try:
                kind, value = conn.recv()
            except (EOFError, OSError):
                try:
                    code: int | None = self._proc.wait(timeout=5.0)
                except subprocess.TimeoutExpired:
                    code = None
                kind, value = "gone", f"the worker process ended unexpectedly (exit code {code})"
            if kind == "impacts":
                self._impact_count = value
            elif kind == "map":
                step, slot = value
                self._maps[step] = slot
                if wait_for == "map":
                    return (kind, None)
            elif kind == "perception_ready":
                self._perception_ready = True
                if wait_for == "perception":
                    return (kind, None)
            elif kind == "failed":
                self._failure = value
                return (kind, value)
            else:  # "ready", "ok", "error", "gone"
                if kind == "gone":
                    self._failure = self._failure or value
                return (kind, value)

    @staticmethod
    def _check(answer: tuple[str, Any]) -> Any:
        kind, value = answer
        if kind in ("error", "failed", "gone"):
            raise LogError(value)
        return value

    def wait_ready(self, timeout_s: float = 120.0) -> None:
        """Block until the worker has opened the log (raises :class:`LogError` otherwise)."""
        if not self._ready:
            self._check(self._drain(wait_for="ready", timeout_s=timeout_s))
            self._ready = True

    def _hand_off(self) -> None:
        self.wait_ready()
        if self._failure is None:
            self._check(self._drain(wait_for=None))
        elif self._failure:
            raise LogError(self._failure)
        self._send_batch()

    def _send_batch(self) -> None:
        if self._batch:
            batch, self._batch = self._batch, []
            try:
                self._to_worker.send(batch)
            except (OSError, ValueError) as exc:
                raise LogError(f"the worker process is gone: {exc}") from None

    def _request(self, name: str, timeout_s: float = 300.0) -> Any:
        self._append(name, ())
        with contextlib.suppress(LogError):  # a failure is reported, the request still runs
            self._hand_off()
        self._send_batch()  # when the hand-off raised before sending
        while True:
            kind, value = self._drain(wait_for=name, timeout_s=timeout_s)
            if kind in ("ok", "error", "gone"):
                return self._check((kind, value))

    # -- end --------------------------------------------------------------------------------
    def summary(self) -> RecorderSummary:
        """Wait until the worker has processed every call so far; what it recorded. Never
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
            if self._slots is not None:
                self._slots.close(unlink=True)

    @property
    def closed(self) -> bool:
        return self._closed


def _worker_entry(inbox_fd: int, outbox_fd: int) -> None:
    """``python -c`` entry of the worker: imports the stack, then waits for the first message,
    the log path and the live address (``host:port`` or None), so that it can be started
    before the loop's process knows them (:func:`testbed.startup.prestart_worker`)."""
    inbox = Connection(inbox_fd, writable=False)
    try:
        path, live = inbox.recv()
    except (EOFError, OSError):  # started for a run that never came
        startup.exit_now(0)
    _worker_main(path, inbox, Connection(outbox_fd, readable=False),
                 parse_live_address(live) if live else None)
    # The log is finished and its map slots are gone: skip the interpreter's teardown (the
    # loop's process waits for this one to exit, and unloading numba's and Embree's state
    # took ~0.8 s).
    startup.exit_now(0)


def _worker_main(path: str, inbox: Connection, outbox: Connection,
                 live: LiveAddress | None = None) -> None:
    """The worker process: an :class:`InlineRecorder` (and, once started, a
    :class:`Perception`) fed by the batches in ``inbox``."""
    # The loop's process decides when the run ends: a signal sent to the worker itself (its
    # session keeps a terminal's Ctrl-C away) does not end it early either.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    try:
        recorder = InlineRecorder(path, live=live)
    except LogError as exc:
        outbox.send(("error", str(exc)))
        return
    outbox.send(("ready", None))
    perception: Perception | None = None
    slots: MapSlots | None = None
    scans = 0
    error: str | None = None
    impacts = 0
    try:
        while True:
            try:
                batch = inbox.recv()
            except (EOFError, OSError):  # the loop's process is gone: finish the file
                break
            t0 = time.perf_counter()
            perception_s = 0.0
            # The loop waits for maps, not for the log: the batch's scans go first. Each role's
            # calls keep their order, so every topic's messages do too.
            batch.sort(key=_perception_first)
            for name, args in batch:
                if name == "summary":
                    summary = recorder.summary()
                    summary.error = error
                    if perception is not None:
                        summary.perception_timings = dict(perception.timings)
                    outbox.send(("ok", summary))
                    continue
                if name == "close":
                    recorder.close()
                    outbox.send(("error", error) if error else ("ok", None))
                    return
                if error is not None:
                    continue  # after a failure only the file's end matters
                try:
                    if name == "start_perception":
                        spec, path, shape, count = args
                        slots = MapSlots(path, shape, count, spec.mapper.resolution_m,
                                         create=False)
                        perception = Perception(spec, recorder)
                        outbox.send(("perception_ready", None))
                    elif name == "perceive":
                        if perception is None or slots is None:
                            raise LogError("perceive before start_perception")
                        t1 = time.perf_counter()
                        snapshot = perception.perceive(*args)
                        slot = scans % slots.count  # in turn: see MapSlots
                        slots.write(slot, args[0], snapshot, perception.forbidden(snapshot))
                        scans += 1
                        outbox.send(("map", (args[0], slot)))
                        perception.log_scan()
                        perception_s += time.perf_counter() - t1
                    else:
                        getattr(recorder, name)(*args)
                except Exception as exc:
                    error = f"worker {name}: {type(exc).__name__}: {exc}"
                    outbox.send(("failed", error))
                    with contextlib.suppress(Exception):
                        recorder.event(_first_time(args), "error", error)
            if recorder.impact_count != impacts:
                impacts = recorder.impact_count
                outbox.send(("impacts", impacts))
            recorder.busy_s += time.perf_counter() - t0 - perception_s
    finally:
        recorder.close()
        if slots is not None:  # the loop's process may be gone: do not leave the file behind
            slots.close(unlink=True)


def _perception_first(call: tuple[str, tuple]) -> int:
    return 0 if call[0] in ("start_perception", "perceive") else 1


def _first_time(args: tuple) -> float:
    for a in args:
        if isinstance(a, float) and math.isfinite(a) and a >= 0:
            return a
    return 0.0
