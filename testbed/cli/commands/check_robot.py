"""``testbed check-robot [ROBOT]``: the tyre calibration of a robot file, measured in the simulator.

Prints: the per-point contact stiffness that makes the measured radial stiffness k_r (and the
configured value), the car's static load per wheel (normal force, compression, force /
compression) and their sum against m g, the drop-rig energy and compression ratios at 0.5, 1.0
and 1.5 m/s, and the angled-impact Psi and compression for the issue's step heights.
Exit code 1 if a check fails its tolerance (the same as the tests').
"""

from __future__ import annotations

import argparse
import math


def _run(args: argparse.Namespace) -> int:
    from testbed.robot import load_robot
    from testbed.sim.physics import PhysicsConfig
    from testbed.sim.rigs import (
        angled_impact,
        calibrate_point_stiffness,
        drop_test,
        measure_static_stiffness,
        static_car,
    )

    robot = load_robot(args.robot) if args.robot else load_robot()
    physics = PhysicsConfig() if args.timestep is None else PhysicsConfig(timestep_s=args.timestep)
    ok = True
    k_r = robot.tyre_stiffness_n_per_m
    print(f"robot {robot.name} ({robot.source_path})")
    omega = robot.omega_rad_per_s
    print(f"physics step {physics.timestep_s * 1e3:.3f} ms ({physics.rate_hz:.0f} Hz); tyre = "
          f"sphere R = {robot.wheel_radius_m} m; omega = sqrt(k_r/m) = {omega:.2f} rad/s, "
          f"omega*dt = {omega * physics.timestep_s:.4f}")
    meas = measure_static_stiffness(robot, physics)
    k_cal, k_meas_cal = calibrate_point_stiffness(robot, physics)
    print("\nradial stiffness (one wheel, static load m g / 4):")
    print(f"  target k_r                 {k_r:12.1f} N/m")
    print(f"  configured k per point     {robot.contact_stiffness_per_point_n_per_m:12.1f} N/m"
          f"  -> measured k_r {meas.stiffness_n_per_m:12.1f} N/m ({meas.n_points} contact point)")
    print(f"  calibrated k per point     {k_cal:12.1f} N/m  -> measured k_r {k_meas_cal:12.1f} N/m")
    if abs(meas.stiffness_n_per_m / k_r - 1) > 0.005:
        print("  FAIL: configured per-point stiffness off by more than 0.5 %; put the calibrated "
              "value in the TOML and regenerate the URDF (testbed urdf)")
        ok = False
    sc = static_car(robot, physics)
    print("\nstatic load, whole car on flat ground after 1 s:")
    for name, f, c in zip(sc.wheel_names, sc.normal_force_n, sc.compression_m, strict=True):
        err = (c - f / k_r) / (f / k_r)
        ok &= abs(err) <= 0.02
        print(f"  {name:18s} F = {f:8.3f} N  compression = {c * 1e3:7.4f} mm  F/compression = "
              f"{f / c:10.1f} N/m  (compression vs F/k_r {err * 100:+.3f} %)")
    total = sum(sc.normal_force_n)
    ok &= abs(total / sc.weight_n - 1) <= 0.005
    rel = (total / sc.weight_n - 1) * 100
    print(f"  sum F = {total:.3f} N vs m g = {sc.weight_n:.3f} N ({rel:+.4f} %)")
    print(f"\ndrop rig (m = {robot.mass_kg} kg on one tyre, no gravity; tol 3 % / 5 %):")
    for v in (0.5, 1.0, 1.5):
        d = drop_test(robot, physics, speed_mps=v)
        ok &= abs(d.compression_ratio - 1) <= 0.03 and abs(d.energy_ratio - 1) <= 0.05
        print(f"  v = {v:3.1f} m/s  peak compression {d.peak_compression_m * 1e3:7.3f} mm vs "
              f"v/omega "
              f"{d.expected_compression_m * 1e3:7.3f} mm (ratio {d.compression_ratio:.4f}); energy "
              f"{d.peak_energy_j:7.3f} J vs 1/2 m v^2 {d.expected_energy_j:7.3f} J "
              f"(ratio {d.energy_ratio:.4f}); rebound {d.rebound_speed_mps:.3f} m/s")
    print("\nangled impact (loaded wheel, no gravity, v = 0.5 m/s):")
    for h in (0.03, 0.06, 0.10, 0.15):
        a = angled_impact(robot, physics, speed_mps=0.5, height_m=h)
        print(f"  H = {h * 100:4.1f} cm  Psi measured {math.degrees(a.psi_rad):6.2f} deg vs paper "
              f"{math.degrees(a.paper_psi_rad):6.2f} deg; peak compression "
              f"{a.peak_compression_m * 1e3:6.3f} mm vs l_m {a.paper_l_m * 1e3:6.3f} mm "
              f"(ratio {a.compression_ratio:.3f})")
    print("\nOK" if ok else "\nFAILED")
    return 0 if ok else 1


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("check-robot", help="print the tyre calibration of a robot")
    parser.add_argument("robot", nargs="?", default=None,
                        help="robot TOML (default robots/ackermann_car.toml)")
    parser.add_argument("--timestep", type=float, default=None,
                        help="physics step in s (default: the PhysicsConfig default)")
    parser.set_defaults(handler=_run)
