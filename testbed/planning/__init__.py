"""Route planning over the Lambda-Field map: the search (:mod:`.route_search`) and the layer
that keeps, replaces and hands a route to the NMPC (:mod:`.route_layer`). No pybullet."""
