"""The loop's recorder: packed contacts decode as the raw ones, and the worker process reports
its failures and finishes the log whatever happens to the loop's process."""

from __future__ import annotations

import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from testbed.errors import LogError
from testbed.logs.reader import read_log
from testbed.loop.recorder import pack_contacts, unpack_contacts
from testbed.loop.worker import LoopWorker
from testbed.robot.config import load_robot
from testbed.sim.car import WheelContactDecoder
from testbed.sim.simulation import Simulation
from testbed.world import load_scenario

WORLDS = Path(__file__).resolve().parents[1] / "worlds"
WHEEL_LINKS = (1, 3, 5, 6)
WHEELS = ("front_left_wheel", "front_right_wheel", "rear_left_wheel", "rear_right_wheel")


def _decoder() -> WheelContactDecoder:
    return WheelContactDecoder(WHEEL_LINKS, WHEELS, frozenset({0}),
                               {0: "ground", 1: "speed_bump", 2: "cone"}, 75_000.0)


def _random_point(rng: np.random.Generator) -> tuple:
    """A getContactPoints tuple with random values (the decoder reads 2, 3 and 6-9), of
    Python ints and floats as PyBullet returns them."""
    return (
        0, 99, int(rng.integers(0, 4)), int(rng.choice([-1, 0, *WHEEL_LINKS])), -1,
        *(tuple(rng.normal(size=3).tolist()) for _ in range(3)),
        float(rng.normal(scale=0.01)), float(rng.uniform(0, 500)), 0.1, (1.0, 0.0, 0.0),
        0.2, (0.0, 1.0, 0.0),
    )


def test_packed_random_contacts_decode_exactly_as_the_raw_ones() -> None:
    rng = np.random.default_rng(3)
    decoder = _decoder()
    steps = []
    for step in range(1, 60):
        points = tuple(_random_point(rng) for _ in range(int(rng.integers(0, 9))))
        states = None
        if step % 3 == 0:
            states = tuple((tuple(rng.normal(size=3).tolist()), (0, 0, 0, 1), None, None, None,
                            None, tuple(rng.normal(size=3).tolist()), (0.0, 0.0, 0.0))
                           for _ in WHEELS)
        steps.append((step, points, states))
    unpacked = [unpack_contacts(pack_contacts(*step)) for step in steps]
    assert [s for s, _, _ in unpacked] == [s for s, _, _ in steps]
    for (step, points, states), (_, points2, states2) in zip(steps, unpacked, strict=True):
        assert decoder.decode(step * 5e-4, points, states) == decoder.decode(
            step * 5e-4, points2, states2)
    # the random draws did exercise several points per wheel and the kinematics
    assert any(len(p) > 4 for _, p, _ in steps)
    # numpy ids would be stored as raw bytes by marshal: refused, not silently unmatched
    numpy_ids = tuple((*p[:3], np.int64(p[3]), *p[4:]) for p in steps[5][1])
    with pytest.raises(LogError, match="Python ints"):
        unpack_contacts(pack_contacts(1, numpy_ids, None))


def test_packed_contacts_of_a_car_on_a_speed_bump_decode_as_the_car_measures() -> None:
    scenario = load_scenario(WORLDS / "speed_bump.toml")
    robot = load_robot(scenario.robot_path)
    bump = scenario.world.speed_bumps[0]
    # the front wheels 0.2 m before the bump's near border: they hit it after 0.4 s
    start = (bump.x_m - bump.depth_m / 2 - 0.2 - robot.wheelbase_m, bump.y_m, 0.0)
    with Simulation(scenario, robot, start=start) as sim:
        car = sim.car
        car.command(0.5, 0.0)
        decoder = car.contact_decoder()
        checked_off_ground = 0
        for _ in range(1500):
            sim.step()
            points, states = car.raw_contacts()
            step, points2, states2 = unpack_contacts(pack_contacts(sim.steps, points, states))
            assert step == sim.steps
            assert decoder.decode(sim.time_s, points2, states2) == car.wheel_contacts()
            checked_off_ground += states is not None
    assert checked_off_ground > 50  # steps with a wheel on the bump (with kinematics)


def test_a_failure_in_the_worker_is_reported_and_the_log_still_finished(tmp_path) -> None:
    out = tmp_path / "fail.mcap"
    recorder = LoopWorker(out)
    recorder.log_json("/run/events", 0.5, {"time_s": 0.5, "kind": "note", "message": "before"})
    recorder.log_json("/run/events", -1.0, {"time_s": -1.0, "kind": "note", "message": "bad"})
    summary = recorder.summary()
    assert summary.error is not None and "non-negative" in summary.error
    with pytest.raises(LogError, match="non-negative"):
        recorder.close()
    log = read_log(out)
    assert log.finished
    kinds = [m.data["kind"] for m in log.topic("/run/events")]
    assert kinds == ["note", "error"]


def test_an_unwritable_log_path_is_a_log_error_at_once(tmp_path) -> None:
    with pytest.raises(LogError, match="cannot write log file"):
        LoopWorker(tmp_path / "missing" / "x.mcap")


@pytest.mark.parametrize("how", ["sigkill", "exit"])
def test_the_worker_finishes_the_log_when_the_loop_process_dies(tmp_path, how) -> None:
    out = tmp_path / f"{how}.mcap"
    script = textwrap.dedent(f"""
        import os, signal
        from testbed.loop.worker import LoopWorker
        rec = LoopWorker({str(out)!r})
        for k in range(40):
            t = k * 0.02
            rec.log_json("/run/events", t, {{"time_s": t, "kind": "note", "message": str(k)}})
        rec.summary()  # everything so far is with the worker
        rec.log_json("/run/events", 1.0, {{"time_s": 1.0, "kind": "note", "message": "lost"}})
        if {how!r} == "sigkill":
            os.kill(os.getpid(), signal.SIGKILL)
        os._exit(3)
    """)
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == (-signal.SIGKILL if how == "sigkill" else 3), proc.stderr
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:  # the orphaned worker sees the pipe close
        log = read_log(out)
        if log.finished:
            break
        time.sleep(0.2)
    assert log.finished and log.error is None
    messages = [m.data["message"] for m in log.topic("/run/events")]
    assert messages == [str(k) for k in range(40)]  # the unsent batch is all that is lost


def test_a_killed_worker_is_a_log_error_at_the_next_hand_off(tmp_path) -> None:
    worker = LoopWorker(tmp_path / "killed.mcap", batch_items=4)
    worker.wait_ready()
    worker._proc.kill()
    worker._proc.wait(timeout=30)
    with pytest.raises(LogError, match="worker process"):
        for k in range(50):  # a hand-off every 4 calls
            worker.log_json("/run/events", 0.1 * k, {"time_s": 0.1 * k, "kind": "note",
                                                    "message": str(k)})
    assert "worker process" in (worker.summary().error or "")
    with pytest.raises(LogError):
        worker.close()
