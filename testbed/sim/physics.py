"""Physics-engine settings of a :class:`~testbed.sim.simulation.Simulation`.

Default step 1/2000 s, chosen from the tyre calibration (``testbed check-robot``):

- The soft contact is integrated implicitly and loses energy per impact roughly in proportion
  to omega * dt. For the paper's spring (k_r = 150 kN/m, m = 50 kg, omega = 54.8 rad/s) the drop
  rig keeps 91.6 % of the energy at 1 kHz, 95.6 % at 2 kHz, 97.7 % at 4 kHz (peak compression
  95.8 / 97.9 / 98.9 % of v/omega). 2 kHz is the slowest rate that passes the issue's drop-rig
  tolerances (3 % compression, 5 % energy).
- In a car the wheel's effective impact mass is a fraction of 50 kg: 9-22 kg for H = 3-15 cm,
  inferred from the full-car step impacts as k_r (l_dyn / (v cos Psi))^2. So omega_eff * dt is
  0.04-0.065 at 2 kHz: a further few % of numerical loss, reported, not hidden
  (``testbed bench physics``).
- 4 kHz would halve that loss but doubles the cost (the bench target is <= 0.1 s per simulated
  second on this 2-core machine).
Control and sensor periods must be integer multiples of the step
(:meth:`Simulation.steps_per_period`): 0.1 s = 200 steps, 0.05 s = 100 steps.
"""

from __future__ import annotations

import dataclasses

from testbed.config import param, validate_fields
from testbed.errors import ConfigError


@dataclasses.dataclass(frozen=True)
class PhysicsConfig:
    """Bullet settings. ``timestep_s`` is the explicit physics step (no sub-steps, ever)."""

    timestep_s: float = param(1.0 / 2000.0, gt=0.0, le=1.0 / 1000.0, doc="physics step (s)")
    solver_iterations: int = param(50, ge=1, doc="sequential-impulse iterations per step")
    gravity_mps2: float = param(9.81, ge=0.0, doc="gravity magnitude, along -z (m/s^2)")
    contact_slop_m: float = param(
        0.0, ge=0.0, doc="Bullet's allowed penetration; 0 makes F = k * penetration exact"
    )
    static_friction: float = param(
        1.0, gt=0.0, doc="friction of static objects (Bullet multiplies it with the tyre's)"
    )
    ground_margin_m: float = param(
        0.5, gt=0.0, doc="ground box extends this far beyond the world bounds (m)"
    )

    def __post_init__(self) -> None:
        validate_fields(self)
        if self.timestep_s < 1e-5:
            raise ConfigError("", "timestep_s", "unreasonably small (< 10 us)", self.timestep_s)

    @property
    def rate_hz(self) -> float:
        return 1.0 / self.timestep_s
