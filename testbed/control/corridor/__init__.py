"""The closed loop's risk-constrained NMPC: the map enters the solver as 1-D corridor profiles.

The paper's NMPC (Ackermann kinematics at the rear axle, cost Z1 + Z2 + Z3, bounds on v and
delta, hard constraint E[r] <= r_threshold) with the map reduced, before each solve, to smooth
functions of the arc length s along a straight frame laid on the reference path at the robot
(s ahead, d to the left). The design, part by part:

- :mod:`~testbed.control.corridor.profiles`: the frame (on a 0.2 m lattice along the path, so
  that the profiles of an unchanged map do not move from one step to the next), the map as the
  planner sees it, sampled on a station x lateral grid, and a corridor's profiles as uniform
  cubic B-splines whose control points are the NLP's parameters (dilated: conservative).
- :mod:`~testbed.control.corridor.route`: **the discrete choice, outside the NLP**. For each
  route policy ("reference", "left", "right": which free run to keep where the band forks) the
  band of free footprint positions from the robot and a kinematically feasible route in it
  (pure pursuit), the band the NLP may use around the route and where the corridor ends.
  Corridors are ranked: not closed by a known obstacle first, then the route being driven (no
  dithering between sides), then the reference, then the longest reach.
- :mod:`~testbed.control.corridor.nlp`: **the NLP**, built once, stage by stage
  (:mod:`testbed.control.staged_nlp`): the rear axle within ``route_tolerance_m`` of the route,
  both axles in the band, the front tyres short of the corridor's end, the paper's surrogate
  risk sum over the front tyres' stations plus each stage's own collision terms (front and
  rear tyres) bounded by the threshold; the model's step is
  :func:`testbed.control.kinematics.advance_symbolic`.
- :mod:`~testbed.control.corridor.solve`: IPOPT's options, the three solvers (native library
  or expression graphs), the initial guesses, warm starts with shifted duals.
- :mod:`~testbed.control.corridor.controller`: :class:`CorridorNMPC`, one control step:
  the corridors best first, the solves of each until a plan passes, and **verification**: every
  plan is re-rolled on the exact discrete model (:func:`testbed.control.kinematics.rollout`)
  and checked by :func:`testbed.control.verify.verify_plan`, with the footprint rows at the
  tyres' contact points (``contact_lead_m`` ahead of each axle); a rejected plan is never
  executed (fallback: the last executed plan shifted, its longest verified prefix followed by a
  stop, or stopping here).
- :mod:`~testbed.control.corridor.reference_nlp`: the tested reference, the same NLP as one
  SX graph of the whole horizon (the same constraints bit for bit, derivatives within 5e-13
  relative), and the textbook spline sums of ``testbed bench nmpc``'s baseline.

The loops of the discrete choice have compiled twins (:mod:`testbed.control.corridor_kernels`,
the same results).
"""

from testbed.control.corridor.controller import CorridorNMPC, prebuilt_native

__all__ = ["CorridorNMPC", "prebuilt_native"]
