"""JSON Schemas of the testbed's own JSON channels (Foxglove plots their numeric fields).

Topics and their payloads (all times in the MCAP log time, simulation nanoseconds):

- ``/vehicle/state``   rear-axle pose and motion of the car (>= 50 Hz);
- ``/control``         what the NMPC commanded at each control step and why;
- ``/wheels/contact``  per wheel contact force, tyre compression and stored energy, each message
  carrying the PEAK of its interval so that no impact peak is lost between messages;
- ``/impacts``         one message per detected wheel impact event;
- ``/run/events``      fallbacks, errors and other discrete events of the run.
"""

from __future__ import annotations

from typing import Any

_NUM = {"type": "number"}
_STR = {"type": "string"}
_NUM_OR_NULL = {"type": ["number", "null"]}
_STR_OR_NULL = {"type": ["string", "null"]}


def _obj(props: dict[str, Any], required: list[str] | None = None, title: str = "") -> dict:
    schema: dict[str, Any] = {"type": "object", "properties": props}
    if title:
        schema["title"] = title
    schema["required"] = sorted(props) if required is None else required
    return schema


VEHICLE_STATE = _obj(
    {
        "time_s": _NUM,
        "x_m": _NUM,
        "y_m": _NUM,
        "z_m": _NUM,
        "yaw_rad": _NUM,
        "roll_rad": _NUM,
        "pitch_rad": _NUM,
        "speed_mps": _NUM,
        "steer_rad": _NUM,
    },
    title="testbed.VehicleState (rear-axle centre, world frame)",
)

CONTROL = _obj(
    {
        "time_s": _NUM,
        "speed_cmd_mps": _NUM,
        "steer_cmd_rad": _NUM,
        "controller_speed_mps": _NUM_OR_NULL,
        "controller_steer_rad": _NUM_OR_NULL,
        "solve_ms": _NUM,
        "shield_ms": _NUM,
        "shield": {"type": "string", "enum": ["passed", "fallback", "bare"]},
        "rejected": _STR_OR_NULL,
        "fallback": _STR_OR_NULL,
        "fault": _STR_OR_NULL,
        "predicted_risk_j": _NUM_OR_NULL,
        "controller_risk_j": _NUM_OR_NULL,
        "plan_deviation_m": _NUM_OR_NULL,
        "risk_threshold_j": _NUM,
        "diagnostics": {"type": "object"},
    },
    title="testbed.Control (one control step: the controller's proposal, the shield's verdict "
    "and the executed command; fallback is \"name: reason\")",
)

_WHEEL = _obj(
    {
        "normal_force_n": _NUM,
        "compression_m": _NUM,
        "energy_j": _NUM,
        "touching": _STR,
    }
)

WHEELS_CONTACT = _obj(
    {
        "time_s": _NUM,
        "interval_s": _NUM,
        "wheels": {"type": "object", "additionalProperties": _WHEEL},
    },
    title="testbed.WheelsContact (peak over the interval ending at time_s)",
)

IMPACT = _obj(
    {
        "time_s": _NUM,
        "wheel": _STR,
        "obstacle": _STR,
        "speed_mps": _NUM,
        "height_m": _NUM,
        "psi_rad": _NUM,
        "peak_compression_m": _NUM,
        "predicted_j": _NUM,
        "measured_j": _NUM,
        "contact_xyz_m": {
            "type": ["array", "null"],
            "items": _NUM,
            "minItems": 3,
            "maxItems": 3,
            "description": "world (x, y, z) of the first contact point on the obstacle",
        },
    },
    title="testbed.Impact (one wheel impact event)",
)

RUN_EVENT = _obj(
    {"time_s": _NUM, "kind": _STR, "message": _STR},
    title="testbed.RunEvent",
)

JSON_TOPICS: dict[str, dict[str, Any]] = {
    "/vehicle/state": VEHICLE_STATE,
    "/control": CONTROL,
    "/wheels/contact": WHEELS_CONTACT,
    "/impacts": IMPACT,
    "/run/events": RUN_EVENT,
}
