"""``nmpc``: the paper's risk-constrained NMPC (:class:`~testbed.control.corridor.CorridorNMPC`)
as a closed-loop controller.

Each step it solves the NMPC with ``E[r] <= threshold`` as a hard constraint on the observed
map and returns the plan it verified with the exact model; when no solve gives a verified plan
it returns :meth:`Command.none <testbed.control.api.Command.none>` and the shield falls back.
When the shield executed something else than its plan (a fallback), the next solve starts from
what was executed, as the NMPC's own warm start would have.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Literal

import numpy as np

from testbed.compiled import NativeMode
from testbed.config import param, validate_fields
from testbed.control.api import Command, Observation, Plan, RunContext


@dataclasses.dataclass(frozen=True)
class NMPCOptions:
    """Options of the ``nmpc`` controller (``--controller-option KEY=VALUE``).

    Attributes:
        native: the NLP's functions as native code: ``"cached"`` when ``testbed compile`` built
            them, ``"build"`` compiles them first when missing (about 10 s, once), ``"off"``.
        lateral_margin_m: clearance kept between the footprint and blocked cells.
        contact_lead_m: how far ahead of an axle the tyres meet a border.
        route_tolerance_m: half-width of the band around the route the rear axle keeps to.
        occlusion_gap_m: unobserved runs up to this long are filled conservatively.
        route_search: search the map for the way (:mod:`testbed.planning`: a hybrid A* over
            the Lambda-Field, replanned as the map grows) and track that route; off, the NMPC
            tracks the scenario's reference and chooses only between its lanes.
    """

    native: Literal["off", "cached", "build"] = "cached"
    lateral_margin_m: float = param(0.1, ge=0.0)
    contact_lead_m: float = param(0.2, ge=0.0)
    route_tolerance_m: float = param(0.3, gt=0.0)
    occlusion_gap_m: float = param(0.6, ge=0.0)
    route_search: bool = True

    def __post_init__(self) -> None:
        validate_fields(self)


class NMPCController:
    """The corridor NMPC under the controller API (see the module docstring)."""

    config_class = NMPCOptions
    version = "1"

    def __init__(self, config: NMPCOptions | None = None) -> None:
        self.config = config or NMPCOptions()
        self._nmpc: Any = None
        self._last_controls: np.ndarray | None = None
        self._routes: Any = None

    def reset(self, context: RunContext) -> None:
        from testbed.control import NMPCConfig
        from testbed.control.corridor import CorridorNMPC

        c = self.config
        native: NativeMode = c.native
        # the solver is built once per robot and time budget: later runs of the same robot in
        # one process (an evaluation's job) reuse it
        if (self._nmpc is None or self._nmpc.robot != context.robot
                or self._nmpc.config.time_budget_ms != context.time_budget_ms):
            self._nmpc = CorridorNMPC(
                NMPCConfig(time_budget_ms=context.time_budget_ms), context.robot,
                lateral_margin_m=c.lateral_margin_m, contact_lead_m=c.contact_lead_m,
                route_tolerance_m=c.route_tolerance_m, occlusion_gap_m=c.occlusion_gap_m,
                native=native, on_native_build=context.on_note)
        self._nmpc.ensure_built()  # the solver, before the run's clock starts
        self._nmpc.reset()
        self._last_controls = None
        if c.route_search:
            from testbed.planning.route_layer import RouteLayer, RouteLayerConfig
            from testbed.planning.route_search import RouteSearchConfig

            if self._routes is None or self._routes.search.robot != context.robot:
                # the route closes hazards at the thresholds the NMPC does
                self._routes = RouteLayer(
                    context.robot, RouteLayerConfig(occlusion_gap_m=c.occlusion_gap_m),
                    RouteSearchConfig(zero_threshold_j=self._nmpc.config.zero_threshold_j))
            self._routes.warm_up()
            self._routes.reset()
        else:
            self._routes = None

    def describe(self) -> dict[str, Any]:
        nmpc = self._nmpc
        return {"functions": "" if nmpc is None else nmpc.native_note,
                **dataclasses.asdict(self.config)}

    @property
    def nmpc(self) -> Any:
        """The :class:`~testbed.control.corridor.CorridorNMPC` (after :meth:`reset`)."""
        return self._nmpc

    def step(self, observation: Observation) -> Command:
        nmpc = self._nmpc
        executed = observation.executed
        if executed is not None and (self._last_controls is None
                                     or not np.array_equal(executed.controls,
                                                           self._last_controls)):
            nmpc.adopt_plan(executed.poses_xy_yaw, executed.controls)
        reference = observation.reference_xy
        route_info: dict[str, Any] = {}
        route_xy = None
        if self._routes is not None:
            update = self._routes.update(
                observation.time_s, observation.pose_xy_yaw, observation.map,
                observation.forbidden, reference, observation.goal_xy,
                observation.goal_tolerance_m, observation.risk_threshold_j)
            reference = route_xy = update.reference_xy
            route_info = {f"route_{k}": v for k, v in update.info.items()}
            if update.no_route is not None:
                route_info["no_route"] = update.no_route
        r = nmpc.step(observation.pose_xy_yaw, observation.map, reference,
                      observation.risk_threshold_j, forbidden=observation.forbidden)
        command = command_from_result(r, nmpc.config.dt_s, route_xy)
        command.diagnostics.update(route_info)
        self._last_controls = None if command.plan is None else command.plan.controls
        return command


def command_from_result(r: Any, dt_s: float, route_xy: np.ndarray | None = None) -> Command:
    """The :class:`~testbed.control.api.Command` of one
    :class:`~testbed.control.nmpc.ControlResult` (plan intervals of ``dt_s``), following
    ``route_xy``."""
    diagnostics = {"solver_ms": r.solver_ms, "iterations": r.iterations, "guess": r.guess,
                   "attempts": "; ".join(r.candidates), "status": r.status}
    if r.no_plan is not None:
        return dataclasses.replace(Command.none(r.no_plan, diagnostics), route_xy=route_xy)
    return Command(float(r.speed_mps), float(r.steer_rad),
                   Plan(r.plan_speeds, r.plan_steers, dt_s, r.plan_xy_yaw),
                   predicted_risk_j=float(r.exact_risk_j), diagnostics=diagnostics,
                   route_xy=route_xy)

