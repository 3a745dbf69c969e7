"""``testbed.Env`` and the Gymnasium wrapper: the loop driven by the caller's code."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

import testbed
from testbed.logs.reader import read_log

WORLDS = Path(__file__).resolve().parents[1] / "worlds"


def _drive(env: testbed.Env, seed: int, steps: int) -> list:
    obs, _ = env.reset(seed=seed)
    seen = [(obs.pose_xy_yaw, obs.map.lambda_.copy(), obs.map.known.copy())]
    for _ in range(steps):
        obs, _ = env.step((1.0, 0.02))
        seen.append((obs.pose_xy_yaw, obs.map.lambda_.copy(), obs.map.known.copy()))
    return seen


def test_the_same_seed_gives_the_same_observations(tmp_path) -> None:
    env = testbed.Env(WORLDS / "speed_bump.toml", out_path=tmp_path / "env.mcap")
    a, b = _drive(env, 3, 12), _drive(env, 3, 12)
    c = _drive(env, 4, 12)
    env.close()
    for (pa, la, ka), (pb, lb, kb) in zip(a, b, strict=True):
        assert pa == pb and np.array_equal(la, lb) and np.array_equal(ka, kb)
    # another seed: other lidar noise, so other maps (the car drives the same commands)
    assert any(not np.array_equal(la, lc) for (_, la, _), (_, lc, _) in zip(a, c, strict=True))
    # one log per run, each finished and readable
    assert read_log(tmp_path / "env-0.mcap").metadata_json("run")["seed"] == 3
    assert read_log(tmp_path / "env-2.mcap").metadata_json("result")["outcome"] == "interrupted"


def test_a_step_holds_the_shields_command_for_one_period_and_reports_the_impacts(tmp_path
                                                                                 ) -> None:
    # bare, 1.2 m/s straight into the bump: the impacts come back in the steps' info
    with testbed.Env(WORLDS / "speed_bump.toml", risk_threshold_j=3.0, shield=False,
                     out_path=tmp_path / "bare.mcap", duration_s=12.0) as env:
        obs, info = env.reset(seed=0)
        assert info["dt_s"] == 0.1 and info["outcome"] is None
        t0, impacts, energy, n = obs.time_s, [], 0.0, 0
        while obs is not None and n < 90:
            obs, info = env.step(testbed.Command(1.2, 0.0))
            n += 1
            assert info["shield"]["verdict"] in ("bare", "passed")
            impacts += info["impacts"]
            energy = max([energy, *info["wheel_energy_j"].values()])
            if obs is not None:
                assert obs.time_s == pytest.approx(t0 + 0.1 * n, abs=1e-9)
        result = env.close()
    assert {i["obstacle"] for i in impacts} >= {"speed_bump"}
    assert impacts == result.impacts[: len(impacts)]
    assert energy == pytest.approx(result.max_wheel_energy_j, rel=1e-12)
    with pytest.raises(RuntimeError, match="reset"):
        env.step((0.0, 0.0))


def test_the_shield_guards_a_step_too(tmp_path) -> None:
    with testbed.Env(WORLDS / "speed_bump.toml", risk_threshold_j=0.0,
                     out_path=tmp_path / "shield.mcap") as env:
        obs, _ = env.reset(seed=0)
        verdicts, last = [], obs
        while obs is not None and len(verdicts) < 120:
            obs, info = env.step((1.5, 0.0))
            verdicts.append(info["shield"]["verdict"])
            assert all(i["obstacle"] != "speed_bump" for i in info["impacts"])
            last = obs or last
        assert "fallback" in verdicts and info["outcome"] in (None, "stopped")
        x = last.pose_xy_yaw[0]
        assert x + last.robot.wheelbase_m + last.robot.wheel_radius_m < 10.13  # short of it


gymnasium = pytest.importorskip("gymnasium", reason="optional extra: pip install -e '.[gym]'")


def test_the_gymnasium_environment_passes_the_env_checker(tmp_path) -> None:
    from gymnasium.utils.env_checker import check_env

    from testbed.gym_env import RiskNavEnv

    env = RiskNavEnv(WORLDS / "speed_bump.toml", risk_threshold_j=3.0,
                     out_path=tmp_path / "gym.mcap", duration_s=3.0)
    check_env(env, skip_render_check=True)
    obs, _ = env.reset(seed=1)
    assert env.observation_space.contains(obs)
    total, cost = 0.0, 0.0
    for _ in range(10):
        obs, reward, terminated, truncated, info = env.step(np.array([1.0, 0.0], np.float32))
        total += reward
        cost += info["cost"]
    assert total == pytest.approx(1.0, abs=0.25)  # ~1 s at 1 m/s along the reference
    assert cost == 0.0 and not terminated and not truncated
    # the map patch: known road ahead is flat, H = 0; the goal lies ahead (forward > 0)
    assert obs["state"][2] > 0 and math.isclose(obs["state"][5], 1.0, abs_tol=0.05)
    env.close()
