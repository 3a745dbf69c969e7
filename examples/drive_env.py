"""Drive the closed loop by hand with ``testbed.Env``: straight down the lane at 1 m/s, over the
speed bump, with the shield watching every command at 40 J, and print what the wheels met.

    python examples/drive_env.py [--duration S]
"""

import argparse

import testbed

parser = argparse.ArgumentParser()
parser.add_argument("--duration", type=float, default=35.0, help="simulated seconds")
parser.add_argument("--out", default="logs/drive_env.mcap", help="MCAP log")
args = parser.parse_args()

with testbed.Env("worlds/speed_bump.toml", risk_threshold_j=40.0, duration_s=args.duration,
                 out_path=args.out) as env:
    obs, info = env.reset(seed=0)
    while obs is not None:
        obs, info = env.step(testbed.Command(1.0, 0.0))
        for impact in info["impacts"]:
            print(f"t={impact['time_s']:.2f} s {impact['wheel']} hit {impact['obstacle']}: "
                  f"{impact['measured_j']:.2f} J measured, {impact['predicted_j']:.2f} J predicted")
        if info["shield"]["verdict"] == "fallback":
            print(f"t={info['time_s']:.1f} s shield: {info['shield']['fallback']}")
    result = env.close()
print(f"outcome: {result.outcome}, max measured tyre energy {result.max_wheel_energy_j:.2f} J")
