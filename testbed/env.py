"""Drive the closed loop from your own code: ``testbed.Env``.

The same physics, lidar, mapper, shield and MCAP log as ``testbed run``, with the controller
replaced by the caller::

    import testbed

    env = testbed.Env("worlds/speed_bump.toml", risk_threshold_j=3.0)
    obs, info = env.reset(seed=0)
    while obs is not None:
        obs, info = env.step(testbed.Command(0.8, 0.0))   # or a (speed, steer) pair
        print(info["time_s"], info["impacts"], info["shield"]["verdict"])
    result = env.close()                                    # the run's RunResult

Contract (Gymnasium style):

- :meth:`Env.reset` ``(seed=None) -> (Observation, info)`` starts a new run (finishing the log
  of the previous one). The same seed gives the same observations: the lidar's noise is the
  only random draw, and the physics is deterministic. ``seed=None`` takes the scenario's.
- :meth:`Env.step` ``(command) -> (Observation | None, info)`` sends ``command`` through the
  shield (unless ``shield=False``), holds what it executed for one control period
  (``info["dt_s"]``, the scenario's ``run.control_period_s``) and returns the next observation,
  or None when the run ended (``info["outcome"]`` then says how: "goal", "stopped",
  "collision", "timeout"). Stepping an ended run raises ``RuntimeError``.
- ``info`` has: ``time_s``; ``outcome`` (None while running); ``impacts``: the wheel impacts of
  the period (``/impacts`` rows: wheel, obstacle, speed, H, predicted and measured Joule);
  ``wheel_energy_j``: each wheel's largest tyre energy in the period; ``wheel_contacts``: each
  wheel's contact at the period's end (normal force, compression, energy, what it touches);
  ``shield``: the shield's decision (verdict, executed speed and steer, the exact E[r] of the
  executed plan, why a command was rejected, which fallback); ``progress_m``: the rear axle's
  arc length along the reference.
- :meth:`Env.close` finishes the log and returns the run's :class:`~testbed.loop.result.RunResult`.

The log of run ``k`` is ``out_path`` with ``-k`` before its suffix (``k`` from 0).
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Any

from testbed.control.api import Command, Observation
from testbed.control.reference import project_onto_path

DEFAULT_SCENARIO = Path(__file__).resolve().parents[1] / "worlds" / "speed_bump.toml"


class Env:
    """One scenario's closed loop, stepped by the caller (see the module docstring).

    Args:
        scenario: scenario TOML file.
        risk_threshold_j: the run's threshold (None: the scenario's).
        out_path: MCAP log of the runs (default ``logs/env-<scenario>-<time>.mcap``).
        shield: verify every command and fall back (False: bare, verified and logged only).
        duration_s: simulated-time limit of a run (None: the scenario's).
        log_points_every: write every N-th scan's cloud to ``/lidar/points`` (0, the default:
            none; a cloud a scan is ~1.3 MB per simulated second).
        lidar_backend: ``"embree"`` or ``"pybullet"``.
    """

    def __init__(self, scenario: str | Path = DEFAULT_SCENARIO, *,
                 risk_threshold_j: float | None = None, out_path: str | Path | None = None,
                 shield: bool = True, duration_s: float | None = None,
                 log_points_every: int = 0, lidar_backend: str = "embree") -> None:
        from testbed.loop.config import RunOptions

        scenario = Path(scenario)
        if out_path is None:
            stamp = time.strftime("%Y%m%d-%H%M%S")
            out_path = Path("logs") / f"env-{scenario.stem}-{stamp}.mcap"
        self.out_path = Path(out_path)
        self._options = RunOptions(
            scenario_path=scenario, out_path=self.out_path, risk_threshold_j=risk_threshold_j,
            duration_s=duration_s, shield=shield, log_points_every=log_points_every,
            lidar_backend=lidar_backend,  # type: ignore[arg-type]
            worker="inline",  # the period's impacts and contacts are known when step returns
            controller="env")
        self._episode: Any = None
        self._observation: Observation | None = None
        self._runs = 0
        self.last_result: Any = None

    @property
    def scenario(self) -> Any:
        """The loaded scenario (after :meth:`reset`)."""
        return None if self._episode is None else self._episode.scenario

    @property
    def robot(self) -> Any:
        return None if self._episode is None else self._episode.robot

    @property
    def dt_s(self) -> float:
        """The control period: how long each command is held."""
        return float(self._episode.scenario.run.control_period_s)

    def reset(self, seed: int | None = None) -> tuple[Observation, dict[str, Any]]:
        """Start a new run (see the module docstring)."""
        from testbed.loop.runner import Episode

        self.close()
        out = self.out_path.with_name(f"{self.out_path.stem}-{self._runs}{self.out_path.suffix}")
        out.parent.mkdir(parents=True, exist_ok=True)
        self._runs += 1
        options = dataclasses.replace(self._options, out_path=out, seed=seed)
        episode = Episode(options, {"name": "env", "target": "testbed.env:Env",
                                    "source": "python", "version": "", "options": {}})
        self._episode = episode
        try:
            episode.start()
            self._observation = episode.first_observation()
        except BaseException:
            self.close()
            raise
        return self._observation, self._info(None)

    def step(self, command: Command | tuple[float, float]) -> tuple[Observation | None,
                                                                     dict[str, Any]]:
        """Execute ``command`` for one control period (see the module docstring)."""
        episode, obs = self._episode, self._observation
        if episode is None or obs is None or episode.done:
            raise RuntimeError("the run has ended (or never started): call reset()")
        if not isinstance(command, Command):
            speed, steer = command
            command = Command(float(speed), float(steer))
        try:
            obs, report = episode.advance(obs, command)
        except BaseException as exc:
            episode.fail("error", f"{type(exc).__name__}: {exc}")
            self.close()
            raise
        self._observation = obs
        return obs, self._info(report)

    def _info(self, report: Any) -> dict[str, Any]:
        episode = self._episode
        obs = self._observation
        info: dict[str, Any] = {"time_s": episode.time_s,
                                "dt_s": self.dt_s, "outcome": None, "impacts": [],
                                "wheel_energy_j": {}, "wheel_contacts": {}, "shield": None}
        if obs is not None:
            x, y, _ = obs.pose_xy_yaw
            info["progress_m"] = project_onto_path(obs.reference_xy, x, y)
        if report is not None:
            d = report.decision
            info.update(
                outcome=report.outcome, impacts=report.impacts,
                wheel_energy_j=report.wheel_energy_j, wheel_contacts=report.wheel_contacts,
                shield={"verdict": d.verdict, "speed_mps": d.speed_mps,
                        "steer_rad": d.steer_rad, "exact_risk_j": d.exact_risk_j,
                        "rejected": d.reason, "fallback": d.fallback, "fault": d.fault})
        return info

    def close(self) -> Any:
        """Finish the current run's log; its result (None when no run was started)."""
        if self._episode is None:
            return self.last_result
        episode, self._episode, self._observation = self._episode, None, None
        if not episode.done:
            episode.fail("interrupted", "closed by the caller before the run ended")
        self.last_result = episode.finish()
        return self.last_result

    def __enter__(self) -> Env:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
