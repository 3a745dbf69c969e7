"""The footprint-aware discrete path model (the NMPC verifier's exact risk).

Hand-built snapshots with closed-form answers; tolerances stated per assertion (1e-9 relative
for closed forms, since the model is exact arithmetic on the same formulas).
"""

from __future__ import annotations

import math
import subprocess
import sys
import textwrap

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from testbed.mapping import MapSnapshot
from testbed.risk import Footprint, WheelModel, path_risk, wheel_energy_j

WHEEL = WheelModel(150_000.0, 50.0, 0.25)
STRONG = 6931.5  # h = s = 1, p = 1: da * lambda = 69, first such cell takes all probability
RES = 0.1


def grid(shape=(100, 100)) -> tuple[np.ndarray, np.ndarray]:
    return np.zeros(shape), np.zeros(shape)


def snap(lam, hgt, known=None) -> MapSnapshot:
    return MapSnapshot.synthetic(lam, hgt, resolution_m=RES, origin_xy=(0.0, 0.0), known=known)


def straight(x0: float, x1: float, y: float = 5.0, n: int = 31) -> np.ndarray:
    xs = np.linspace(x0, x1, n)
    return np.stack([xs, np.full(n, y), np.zeros(n)], axis=1)


def test_no_hazard_gives_zero() -> None:
    lam, hgt = grid()
    r = path_risk(snap(lam, hgt), straight(1, 8), np.full(31, 1.5), WHEEL, Footprint(1.0))
    assert r.expected_j == 0.0 and r.probability == 0.0 and not r.enters_unknown
    assert r.unknown_from_pose == -1
    assert np.all(r.k == 0.0)


def test_band_across_path_gives_closed_form_energy() -> None:
    lam, hgt = grid()
    lam[:, 60] = STRONG
    hgt[:, 60] = 0.07
    r = path_risk(snap(lam, hgt), straight(1, 8), np.full(31, 0.5), WHEEL, Footprint(1.0))
    assert r.expected_j == pytest.approx(3.01, abs=0.005)
    assert r.probability == pytest.approx(1.0, abs=1e-12)
    assert r.max_height_m == pytest.approx(0.07)
    # cells are unique and their count is the swept area: x 1..8 m, width 1.0 m
    assert len({tuple(c) for c in r.cells}) == len(r.cells)
    assert len(r.cells) == pytest.approx(71 * 11, abs=2 * 11)


def test_first_hazardous_cell_dominates_order_matters() -> None:
    lam, hgt = grid()
    lam[:, 30] = STRONG
    hgt[:, 30] = 0.07  # 3.01 J at 0.5 m/s
    lam[:, 60] = STRONG
    hgt[:, 60] = 0.20  # much more energetic
    v = np.full(31, 0.5)
    fwd = path_risk(snap(lam, hgt), straight(1, 8), v, WHEEL, Footprint(1.0))
    back = path_risk(snap(lam, hgt), straight(8, 1), v, WHEEL, Footprint(1.0))
    assert fwd.expected_j == pytest.approx(float(wheel_energy_j(0.5, 0.07, **_p())), rel=1e-9)
    assert back.expected_j == pytest.approx(float(wheel_energy_j(0.5, 0.20, **_p())), rel=1e-9)
    assert fwd.probability == back.probability


def _p() -> dict:
    return {"stiffness_n_per_m": 150_000.0, "mass_kg": 50.0, "wheel_radius_m": 0.25}


def test_weak_band_closed_form_over_footprint() -> None:
    lam, hgt = grid()
    lam[:, 60] = 5.0
    hgt[:, 60] = 0.1
    fp = Footprint(1.0)
    r = path_risk(snap(lam, hgt), straight(1, 8), np.full(31, 1.0), WHEEL, fp)
    n_band = int(np.sum(r.lambdas > 0))
    assert n_band == 11  # width 1.0 m sampled every 5 cm covers 11 cells of 0.1 m
    mu = RES * RES * 5.0
    assert r.probability == pytest.approx(1 - math.exp(-n_band * mu), rel=1e-12)
    assert r.expected_j == pytest.approx(r.probability * 16.0, rel=1e-9)


def test_height_is_max_across_width() -> None:
    lam, hgt = grid()
    lam[50, 60] = STRONG  # hazard on the centreline, low step
    hgt[50, 60] = 0.06
    hgt[54, 60] = 0.20  # higher step 0.4 m to the side: still within the 1.0 m width
    hgt[58, 60] = 0.25  # outside the footprint (0.8 m to the side)
    r = path_risk(snap(lam, hgt), straight(1, 8, y=5.05), np.full(31, 1.0), WHEEL, Footprint(1.0))
    assert r.max_height_m == pytest.approx(0.20)
    assert r.expected_j == pytest.approx(float(wheel_energy_j(1.0, 0.20, **_p())), rel=1e-9)


def test_lateral_hazard_outside_footprint_is_ignored() -> None:
    lam, hgt = grid()
    lam[60:, :] = STRONG  # everything from y = 6.0 m up
    hgt[60:, :] = 0.1
    r_in = path_risk(snap(lam, hgt), straight(1, 8, y=5.55), np.full(31, 1), WHEEL, Footprint(1.0))
    r_out = path_risk(snap(lam, hgt), straight(1, 8, y=5.45), np.full(31, 1), WHEEL, Footprint(0.8))
    assert r_in.expected_j == pytest.approx(16.0, rel=1e-9)
    assert r_out.expected_j == 0.0


def test_each_cell_counts_once_when_path_revisits() -> None:
    lam, hgt = grid()
    lam[:, 40:45] = 3.0
    hgt[:, 40:45] = 0.08
    there = straight(2, 6, n=21)
    back_again = np.concatenate([there, there[::-1][1:], there[1:]])
    v1 = np.full(len(there), 1.0)
    v3 = np.full(len(back_again), 1.0)
    a = path_risk(snap(lam, hgt), there, v1, WHEEL, Footprint(1.0))
    b = path_risk(snap(lam, hgt), back_again, v3, WHEEL, Footprint(1.0))
    assert b.probability == pytest.approx(a.probability, rel=1e-12)
    assert b.expected_j == pytest.approx(a.expected_j, rel=1e-12)
    assert len(b.cells) == len(a.cells)


def test_sparse_poses_are_densified() -> None:
    lam, hgt = grid()
    lam[:, 55] = STRONG
    hgt[:, 55] = 0.1
    poses = straight(1, 8, n=8)  # 1 m between poses, a 0.1 m band between two of them
    r = path_risk(snap(lam, hgt), poses, np.full(8, 1.0), WHEEL, Footprint(0.5))
    assert r.expected_j == pytest.approx(16.0, rel=1e-9)


def test_rotation_in_place_sweeps_cells() -> None:
    lam, hgt = grid()
    lam[55:, 50] = STRONG  # a hazard reached only by rotating the front row
    hgt[55:, 50] = 0.1
    fp = Footprint(0.2, row_offsets_m=(1.0,))
    poses = np.array([[5.0, 5.05, 0.0], [5.0, 5.05, math.pi / 2]])
    r = path_risk(snap(lam, hgt), poses, np.array([0.5, 0.5]), WHEEL, fp)
    assert r.probability == pytest.approx(1.0)
    still = path_risk(snap(lam, hgt), poses[:1], np.array([0.5]), WHEEL, fp)
    assert still.probability == 0.0


def test_speed_conventions() -> None:
    lam, hgt = grid()
    lam[:, 55] = STRONG  # band at x = 5.5 m, between poses 4 (x=5) and 5 (x=6)
    hgt[:, 55] = 0.1
    poses = straight(1, 8, n=8)
    per_pose = np.array([1.0, 1, 1, 1, 0.5, 1.5, 1, 1])
    r = path_risk(snap(lam, hgt), poses, per_pose, WHEEL, Footprint(0.3))
    assert r.expected_j == pytest.approx(float(wheel_energy_j(1.5, 0.1, **_p())), rel=1e-9)
    per_segment = np.array([1.0, 1, 1, 1, 0.5, 1.5, 1])  # segment 4 (x 5 -> 6) at 0.5 m/s
    r = path_risk(snap(lam, hgt), poses, per_segment, WHEEL, Footprint(0.3))
    assert r.expected_j == pytest.approx(float(wheel_energy_j(0.5, 0.1, **_p())), rel=1e-9)
    with pytest.raises(ValueError):
        path_risk(snap(lam, hgt), poses, np.ones(3), WHEEL, Footprint(0.3))


def test_front_row_counts_first() -> None:
    lam, hgt = grid()
    lam[:, 55] = STRONG
    hgt[:, 55] = 0.1
    fp = Footprint(0.6, row_offsets_m=(1.0, 0.0))
    poses = straight(4.0, 5.0, n=11)  # only the front axle (x + 1) reaches x = 5.5
    r = path_risk(snap(lam, hgt), poses, np.full(11, 1.0), WHEEL, fp)
    assert r.expected_j == pytest.approx(16.0, rel=1e-9)
    rear_only = path_risk(snap(lam, hgt), poses, np.full(11, 1.0), WHEEL, Footprint(0.6))
    assert rear_only.expected_j == 0.0


def test_unknown_cells_are_reported() -> None:
    lam, hgt = grid()
    known = np.ones((100, 100), bool)
    known[:, 70:] = False
    poses = straight(1, 8, n=8)  # poses at x = 1..8; footprint reaches x = 7.0 at pose 6
    r = path_risk(snap(lam, hgt, known), poses, np.ones(8), WHEEL, Footprint(0.4))
    assert r.enters_unknown and r.unknown_from_pose == 6
    assert r.expected_j == 0.0  # default: unknown contributes nothing, but is flagged
    cons = path_risk(
        snap(lam, hgt, known),
        poses,
        np.ones(8),
        WHEEL,
        Footprint(0.4),
        unknown_lambda_per_m2=STRONG,
        unknown_height_m=0.25,
    )
    assert cons.expected_j == pytest.approx(25.0, rel=1e-9)
    ok = path_risk(snap(lam, hgt, known), poses[:5], np.ones(5), WHEEL, Footprint(0.4))
    assert not ok.enters_unknown and ok.unknown_from_pose == -1
    off = path_risk(snap(lam, hgt), straight(8, 12, n=5), np.ones(5), WHEEL, Footprint(0.4))
    assert off.enters_unknown and off.unknown_from_pose == 2  # x = 10 m is the window edge


def test_deterministic_and_matches_reference_loop() -> None:
    rng = np.random.default_rng(7)
    lam = rng.exponential(50.0, (100, 100)) * (rng.random((100, 100)) < 0.2)
    hgt = rng.uniform(0.0, 0.3, (100, 100))
    t = np.linspace(0, 1, 25)
    poses = np.stack([2 + 5 * t, 5 + 2 * np.sin(3 * t), np.arctan2(6 * np.cos(3 * t), 5)], 1)
    v = rng.uniform(0.0, 1.5, 25)
    fp = Footprint(0.9, row_offsets_m=(0.8, 0.0))
    a = path_risk(snap(lam, hgt), poses, v, WHEEL, fp)
    b = path_risk(snap(lam, hgt), poses, v, WHEEL, fp)
    assert a.expected_j == b.expected_j and np.array_equal(a.cells, b.cells)
    ref_p, ref_e = _reference(lam, hgt, poses, v, fp, step=0.05)
    assert a.probability == pytest.approx(ref_p, rel=1e-9)
    assert a.expected_j == pytest.approx(ref_e, rel=1e-9)


def _reference(lam, hgt, poses, v, fp, step):
    """Straightforward loop version of the documented model (per-pose speeds)."""
    seen: set[tuple[int, int]] = set()
    lam_list, r_list = [], []
    samples = [(poses[0], v[0])]
    for k in range(len(poses) - 1):
        d = poses[k + 1] - poses[k]
        dyaw = (d[2] + math.pi) % (2 * math.pi) - math.pi
        reach = math.hypot(max(abs(o) for o in fp.row_offsets_m), fp.width_m / 2)
        n = max(1, math.ceil((math.hypot(d[0], d[1]) + abs(dyaw) * reach) / step))
        for j in range(1, n + 1):
            t = j / n
            pose = (poses[k][0] + t * d[0], poses[k][1] + t * d[1], poses[k][2] + t * dyaw)
            speed = v[k + 1] if j == n else max(v[k], v[k + 1])
            samples.append((pose, speed))
    n_lat = math.ceil(fp.width_m / step) + 1
    for pose, speed in samples:
        for off in fp.row_offsets_m:
            cells = []
            for i in range(n_lat):
                lat = -fp.width_m / 2 + i * fp.width_m / (n_lat - 1)
                x = pose[0] + off * math.cos(pose[2]) - lat * math.sin(pose[2])
                y = pose[1] + off * math.sin(pose[2]) + lat * math.cos(pose[2])
                cells.append((math.floor(y / RES), math.floor(x / RES)))
            h_row = max(hgt[c] for c in cells)
            r_row = float(wheel_energy_j(speed, h_row, **_p()))
            for c in cells:
                if c not in seen:
                    seen.add(c)
                    lam_list.append(lam[c])
                    r_list.append(r_row)
    mu = np.array(lam_list) * RES * RES
    k = np.exp(-(np.cumsum(mu) - mu)) * (1 - np.exp(-mu))
    return 1 - math.exp(-mu.sum()), float(np.dot(k, r_list))


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**31), st.floats(1.0, 20.0), st.floats(0.0, 1.5))
def test_property_bounds_and_monotone_in_lambda(seed: int, factor: float, speed: float) -> None:
    rng = np.random.default_rng(seed)
    lam = rng.exponential(30.0, (60, 60)) * (rng.random((60, 60)) < 0.3)
    hgt = np.full((60, 60), rng.uniform(0.0, 0.3))
    n = int(rng.integers(2, 20))
    xy = rng.uniform(1.5, 4.5, (n, 2))
    poses = np.column_stack([xy, rng.uniform(-math.pi, math.pi, n)])
    v = np.full(n, speed)
    fp = Footprint(float(rng.uniform(0.1, 1.2)), row_offsets_m=(0.5, 0.0))
    a = path_risk(snap(lam, hgt), poses, v, WHEEL, fp)
    assert 0.0 <= a.probability <= 1.0
    r_max = float(a.r_j.max()) if a.r_j.size else 0.0
    assert 0.0 <= a.expected_j <= r_max + 1e-9 and r_max <= a.max_energy_j + 1e-12
    assert a.expected_j - 1e-9 <= a.cvar_j(0.9) <= r_max + 1e-9
    b = path_risk(snap(lam * factor, hgt), poses, v, WHEEL, fp)
    assert b.expected_j >= a.expected_j - 1e-9
    assert b.probability >= a.probability - 1e-12


def test_the_compiled_cells_give_the_numpy_model_field_by_field() -> None:
    from testbed.risk import path as path_module

    if path_module._kernels is None:
        pytest.skip("numba not importable")
    rng = np.random.default_rng(2)
    fp = Footprint(width_m=1.1, row_offsets_m=(1.2, 0.0))
    fields = ("expected_j", "probability", "cells", "k", "r_j", "lambdas", "max_height_m",
              "max_energy_j", "enters_unknown", "unknown_from_pose", "pose_heights_m",
              "sample_count")
    seen = set()
    for trial in range(48):
        ny, nx = 60, 80
        lam = np.where(rng.random((ny, nx)) < 0.2, rng.uniform(0, 300, (ny, nx)), 0.0)
        hgt = np.where(rng.random((ny, nx)) < 0.2, rng.uniform(0, 0.3, (ny, nx)), 0.0)
        known = None if trial % 4 == 0 else rng.random((ny, nx)) > 0.1
        m = MapSnapshot.synthetic(lam, hgt, resolution_m=RES, origin_xy=(-1.0, -2.0),
                                  known=known)
        n = int(rng.integers(1, 25))
        start = rng.uniform([-2.0, -3.0, -np.pi], [6.0, 4.0, np.pi])  # some start off the map
        steps = rng.normal([0.25, 0.0, 0.0], [0.1, 0.15, 0.2], (n - 1, 3))
        poses = np.vstack([start, start + np.cumsum(steps, axis=0)])
        speeds = rng.uniform(0, 1.5, n if trial % 2 else max(n - 1, 1))
        if n == 1:
            speeds = speeds[:1]
        kw = {"sample_step_m": [None, 0.03, 0.08][trial % 3]}
        if trial % 3 == 2:
            kw.update(unknown_lambda_per_m2=50.0, unknown_height_m=0.1)
        ref = path_risk(m, poses, speeds, WHEEL, fp, use_numba=False, **kw)
        out = path_risk(m, poses, speeds, WHEEL, fp, use_numba=True, **kw)
        for name in fields:
            np.testing.assert_array_equal(getattr(out, name), getattr(ref, name), err_msg=name)
        off_window = ~m.inside(ref.cells[:, 0], ref.cells[:, 1])
        seen.update({("off window", bool(off_window.any())), ("unknown", ref.enters_unknown)})
    assert len(seen) == 4  # paths with and without off-window cells and unknown cells


def test_the_compiled_cells_of_a_path_off_the_window_are_the_numpy_cells() -> None:
    # Hundreds of off-window cells: the compiled set of their keys grows several times
    # (path_kernels._added, _doubled) and must still count each cell once, in path order.
    from testbed.risk import path as path_module

    if path_module._kernels is None:
        pytest.skip("numba not importable")
    fp = Footprint(width_m=1.1, row_offsets_m=(1.2, 0.0))
    m = MapSnapshot.synthetic(np.zeros((20, 20)), 0.0, resolution_m=RES)
    for y in (-3.0, 0.5):  # wholly beside the window; crossing into it and out again
        poses = np.column_stack([np.linspace(-4.0, 6.0, 30), np.full(30, y),
                                 np.linspace(0.0, 0.6, 30)])
        speeds = np.full(30, 1.0)
        ref = path_risk(m, poses, speeds, WHEEL, fp, use_numba=False)
        out = path_risk(m, poses, speeds, WHEEL, fp, use_numba=True)
        assert (~m.inside(ref.cells[:, 0], ref.cells[:, 1])).sum() > 200
        for name in ("cells", "k", "r_j", "lambdas", "expected_j", "enters_unknown"):
            np.testing.assert_array_equal(getattr(out, name), getattr(ref, name), err_msg=name)


@pytest.mark.parametrize("use_numba", [False, None])
def test_the_cells_under_one_pose_are_path_risks_of_that_pose(use_numba: bool | None) -> None:
    from testbed.risk.path import footprint_at

    rng = np.random.default_rng(7)
    fp = Footprint(width_m=1.1, row_offsets_m=(1.2, 0.0))
    seen = set()
    for trial in range(40):
        frac = 0.0 if trial % 4 == 1 else 0.3  # some maps without a hazard
        lam = np.where(rng.random((60, 80)) < frac, rng.uniform(0, 300, (60, 80)), 0.0)
        hgt = np.where(rng.random((60, 80)) < 0.3, rng.uniform(0, 0.3, (60, 80)), 0.0)
        known = None if trial % 3 == 0 else rng.random((60, 80)) > 0.2
        m = MapSnapshot.synthetic(lam, hgt, resolution_m=RES, origin_xy=(-1.0, -2.0),
                                  known=known)
        pose = rng.uniform([-2.5, -3.0, -np.pi], [7.0, 4.0, np.pi])  # some off the map
        kw = {"unknown_lambda_per_m2": 50.0, "unknown_height_m": 0.1} if trial % 2 else {}
        ref = path_risk(m, pose[None], [0.0], WHEEL, fp, use_numba=use_numba, **kw)
        out = footprint_at(m, pose, fp, use_numba=use_numba, **kw)
        np.testing.assert_array_equal(out.cells, ref.cells)
        np.testing.assert_array_equal(out.lambdas, ref.lambdas)
        assert out.max_height_m == ref.max_height_m
        seen.add((ref.enters_unknown, bool(ref.lambdas.any())))
    assert len(seen) == 4  # with and without unknown cells, with and without hazards
    with pytest.raises(ValueError, match="pose"):
        footprint_at(m, [1.0, np.nan, 0.0], fp)


def test_the_compiled_densification_gives_numpys_samples() -> None:
    from testbed.risk import path as path_module

    if path_module._kernels is None:
        pytest.skip("numba not importable")
    rng = np.random.default_rng(5)
    for trial in range(60):
        n = int(rng.integers(1, 40))
        poses = np.cumsum(rng.normal([0.2, 0.0, 0.0], [0.15, 0.15, 1.5], (n, 3)), axis=0)
        if trial % 5 == 0:  # yaw changes across the +-pi wrap, and exact multiples of pi
            poses[:, 2] = np.pi * rng.integers(-3, 4, n)
        v_pose = rng.uniform(0.0, 1.5, n)
        v_inside = rng.uniform(0.0, 1.5, max(n - 1, 0))
        step, reach = float(rng.choice([0.01, 0.05, 0.3])), float(rng.uniform(0.0, 1.5))
        ref = path_module._densify(poses, v_pose, v_inside, step, reach)
        out = path_module._kernels.densify(poses, v_pose, v_inside, step, reach)
        for name, a, b in zip(("sx", "sy", "syaw", "sv", "spose", "is_end"), out, ref,
                              strict=True):
            assert a.dtype == b.dtype, name
            np.testing.assert_array_equal(a, b, err_msg=name)


def test_warm_up_compiles_the_kernels_path_risk_calls() -> None:
    # a fresh interpreter: the warm-up compiles both kernels, and path_risk's calls (a plan,
    # a single pose, writable or read-only inputs) use no other signature
    from testbed.risk import path as path_module

    if path_module._kernels is None:
        pytest.skip("numba not importable")
    probe = textwrap.dedent("""
        import numpy as np
        from testbed.mapping import MapSnapshot
        from testbed.risk import Footprint, WheelModel, path_risk
        from testbed.risk import path as p
        p.warm_up()
        k = p._kernels
        print(len(k.densify.signatures), len(k.footprint_cells.signatures))
        snap = MapSnapshot.synthetic(np.zeros((40, 40)), 0.0)
        wheel = WheelModel(mass_kg=50.0, wheel_radius_m=0.25, stiffness_n_per_m=1.5e5)
        fp = Footprint(width_m=0.7, row_offsets_m=(1.1, 0.2))
        poses = np.column_stack((np.linspace(1, 3, 31), np.full(31, 2.0), np.zeros(31)))
        path_risk(snap, poses, np.ones(30), wheel, fp)
        frozen = poses.copy()
        frozen.flags.writeable = False
        path_risk(snap, frozen, np.ones(31), wheel, fp)
        path_risk(snap, poses[:1], [0.0], wheel, fp)
        p.footprint_at(snap, frozen[3], fp)
        print(len(k.densify.signatures), len(k.footprint_cells.signatures))
    """)
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True,
                         check=True).stdout.split()
    assert out == ["1"] * 4
