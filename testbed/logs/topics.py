"""Names shared by the log writer, the live sink and the Foxglove layout: frames and topics."""

from __future__ import annotations

#: The fixed frame (z up); grids, clouds, plans, the static scene and impact markers.
WORLD_FRAME = "world"
#: The car's chassis frame: rear-axle centre at wheel-centre height, x forward, y left, z up.
BASE_FRAME = "base_link"
#: The lidar's optical centre.
LIDAR_FRAME = "lidar"

TF_TOPIC = "/tf"
POINTS_TOPIC = "/lidar/points"
LAMBDA_TOPIC = "/map/lambda"
ELEVATION_TOPIC = "/map/elevation"
PLAN_TOPIC = "/plan"
#: The path the controller follows beyond its plan (a searched route; else the reference),
#: logged when it changes.
ROUTE_TOPIC = "/route"
#: The static world meshes (once) and the car's body and wheels (once, in ``base_link``).
SCENE_TOPIC = "/scene"
#: One sphere + text per detected impact, at its contact point (world frame).
IMPACT_MARKERS_TOPIC = "/impacts/markers"
VEHICLE_STATE_TOPIC = "/vehicle/state"
CONTROL_TOPIC = "/control"
WHEELS_TOPIC = "/wheels/contact"
IMPACTS_TOPIC = "/impacts"
EVENTS_TOPIC = "/run/events"

#: Metadata record holding the Foxglove layout (``{"layout": <layout JSON text>}``).
LAYOUT_METADATA_NAME = "foxglove.layout"
