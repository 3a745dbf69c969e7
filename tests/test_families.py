"""Scenario families: distributions in scenario files, `testbed generate`, `run --sample`."""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

import numpy as np
import pytest

from testbed.cli.main import main
from testbed.errors import ConfigError
from testbed.world import WORLDS_DIR, load_scenario
from testbed.world.families import FamilyError, load_family, to_toml

FAMILY = WORLDS_DIR / "families" / "speed_bump_random.toml"
BASE = (WORLDS_DIR / "speed_bump.toml").resolve()


def _family(tmp_path: Path, body: str, name: str = "fam") -> Path:
    p = tmp_path / f"{name}.toml"
    p.write_text(f'extends = "{BASE}"\n' + body, encoding="utf-8")
    return p


BUMP = """
[[world.speed_bumps]]
name = "speed_bump"
x_m = {x}
y_m = -1.5
height_m = {h}
"""


def _bump_family(tmp_path: Path, x: str = "10.5", h: str = "0.09", extra: str = "") -> Path:
    return _family(tmp_path, extra + BUMP.format(x=x, h=h))


def _error_line(capsys, argv: list[str], *needles: str) -> str:
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    assert err.startswith("testbed: error:"), err
    for needle in needles:
        assert needle in err, err
    return err


def test_shipped_family_first_20_samples_load():
    with pytest.raises(FamilyError, match="testbed generate"):
        load_scenario(FAMILY)
    fam = load_family(FAMILY)
    assert [d.field for d in fam.distributions] == [
        "world.speed_bumps[0].height_m", "world.speed_bumps[0].x_m", "world.speed_bumps[0].y_m"]
    lanes = set()
    for k in range(20):
        sc = fam.sample(k)
        assert sc.name == f"speed_bump_random-{k}"
        (bump,) = sc.world.speed_bumps
        assert 0.06 <= bump.height_m <= 0.15
        lanes.add(bump.y_m)
        for face in (bump.x_m - bump.depth_m / 2, bump.x_m + bump.depth_m / 2):
            off = round(face * 10 - math.floor(face * 10), 6)  # position inside its 0.1 m cell
            assert off in (0.3, 0.7), (k, face)
        assert {c.name for c in sc.world.cones} == {"cone_right_far", "cone_left_lane"}
    assert lanes == {-1.5, 1.59}


def test_the_rough_field_family_draws_terrains_that_differ_as_declared():
    fam = load_family(WORLDS_DIR / "families" / "rough_field_random.toml")
    assert {d.field for d in fam.distributions} == {
        "world.terrain.seed", "world.terrain.amplitude_m", "world.terrain.layers[0].depth_m",
        "world.terrain.layers[0].count", "world.terrain.layers[1].rock_height_mean_m",
        "world.terrain.layers[1].density_per_m2"}
    from testbed.world import terrain_height_m

    heights = []
    for k in range(4):
        terrain = fam.sample(k).world.terrain
        holes, rocks = terrain.layers
        assert 0.005 <= terrain.amplitude_m <= 0.03
        assert 0.03 <= holes.depth_m <= 0.10 and holes.count in (2, 4, 6, 8)
        assert 0.02 <= rocks.rock_height_mean_m <= 0.05 and 0.0 <= rocks.density_per_m2 <= 0.1
        x, y = np.meshgrid(np.arange(4.0, 30.0, 0.5), np.arange(-7.0, 7.0, 0.5))
        heights.append(terrain_height_m(fam.sample(k).world, x, y))
        # the holes go as deep as drawn (below the rough ground's own amplitude)
        assert heights[-1].min() >= -holes.depth_m - terrain.amplitude_m - 1e-9
    assert all(not np.array_equal(heights[0], h) for h in heights[1:])


def test_the_slope_road_family_puts_its_curbs_and_bump_on_the_drawn_hill():
    """Each sample's hill has the drawn grade and direction, and the road's curbs and the bump
    stand on it: their tops lie their drawn heights above the hill (closed form)."""
    from testbed.world import terrain_height_m

    fam = load_family(WORLDS_DIR / "families" / "slope_road_random.toml")
    assert {d.field for d in fam.distributions} == {
        "start.x_m", "world.terrain.grade_deg", "world.terrain.direction_rad",
        "world.road.curb_height_m", "world.speed_bumps[0].x_m", "world.speed_bumps[0].y_m",
        "world.speed_bumps[0].height_m"}
    directions = set()
    for k in range(6):
        sc = fam.sample(k)
        terrain, road, bump = sc.world.terrain, sc.world.road, sc.world.speed_bumps[0]
        assert 2.0 <= terrain.grade_deg <= 10.0 and -2.0 <= sc.start.x_m <= 1.0
        directions.add(terrain.direction_rad)
        g = math.tan(math.radians(terrain.grade_deg)) * math.cos(terrain.direction_rad)
        curb = next(o.spec for o in sc.world.object_specs() if o.kind == "curb")
        for x in (0.0, 10.0, 25.0):
            top = terrain_height_m(sc.world, np.array([x]), np.array([curb.y_m]))[0]
            assert top - g * x == pytest.approx(road.curb_height_m, abs=1e-9)
        crest = terrain_height_m(sc.world, np.array([bump.x_m]), np.array([bump.y_m]))[0]
        assert crest - g * bump.x_m == pytest.approx(bump.height_m, abs=1e-9)
    assert directions == {0.0, math.pi}


def test_generate_writes_loadable_files_distributed_as_declared(tmp_path):
    fam = _family(tmp_path, """
[start]
x_m = {uniform = [-1.0, 1.0]}
y_m = -1.5
yaw_rad = {normal = [0.0, 0.05]}

[run]
lidar_pattern = {choice = ["vlp16", "vlp16"]}
risk_threshold_j = {choice = [1.0, 2.0, 3.0]}
seed = {uniform = [0, 3]}
""")
    out = tmp_path / "out"
    assert main(["generate", str(fam), "--count", "200", "--seed", "7", "--out", str(out)]) == 0
    files = sorted(out.glob("*.toml"))
    assert len(files) == 200
    xs, yaws, risks, seeds = [], [], [], []
    for k in range(200):
        sc = load_scenario(out / f"fam-{k}.toml")
        assert sc.name == f"fam-{k}"
        xs.append(sc.start.x_m)
        yaws.append(sc.start.yaw_rad)
        risks.append(sc.run.risk_threshold_j)
        seeds.append(sc.run.seed)
    xs = np.array(xs)
    assert xs.min() >= -1.0 and xs.max() <= 1.0
    se = (2.0 / math.sqrt(12)) / math.sqrt(len(xs))
    assert abs(xs.mean() - 0.0) < 3 * se
    yaws = np.array(yaws)
    assert abs(yaws.mean()) < 3 * 0.05 / math.sqrt(200)
    assert 0.04 < yaws.std(ddof=1) < 0.06
    assert set(risks) == {1.0, 2.0, 3.0}
    assert set(seeds) == {0, 1, 2, 3} and all(isinstance(s, int) for s in seeds)


def test_same_seed_and_index_same_bytes_and_independent_of_count(tmp_path):
    fam = _bump_family(tmp_path, h="{uniform = [0.06, 0.12]}", x="{choice = [10.0, 10.5, 11.0]}")
    a, b, c = (tmp_path / n for n in "abc")
    assert main(["generate", str(fam), "--count", "3", "--seed", "5", "--out", str(a)]) == 0
    assert main(["generate", str(fam), "--count", "8", "--seed", "5", "--out", str(b)]) == 0
    assert main(["generate", str(fam), "--count", "3", "--seed", "6", "--out", str(c)]) == 0
    for k in range(3):
        assert (a / f"fam-{k}.toml").read_bytes() == (b / f"fam-{k}.toml").read_bytes()
    assert (a / "fam-0.toml").read_bytes() != (c / "fam-0.toml").read_bytes()
    text = (a / "fam-1.toml").read_text()
    assert text.startswith(f"# Sample 1 of the scenario family {fam.resolve()} (seed 5)")
    # the in-memory sample is the file's scenario
    sc = load_scenario(a / "fam-1.toml")
    assert sc.world.speed_bumps[0] == load_family(fam).sample(1, 5).world.speed_bumps[0]


def test_generated_files_resolve_paths_from_anywhere(tmp_path, monkeypatch):
    fam = _bump_family(tmp_path, h="{uniform = [0.06, 0.12]}")
    out = tmp_path / "deep" / "dir"
    assert main(["generate", str(fam), "--count", "1", "--out", str(out)]) == 0
    data = tomllib.loads((out / "fam-0.toml").read_text())
    assert Path(data["robot"]).is_absolute() and Path(data["robot"]).is_file()
    monkeypatch.chdir(tmp_path / "deep")
    assert load_scenario(Path("dir") / "fam-0.toml").robot_path.is_file()


@pytest.mark.parametrize(("x", "h", "needles"), [
    ("10.5", "{uniform = [0.2, 0.1]}",
     ("world.speed_bumps[0].height_m", "uniform low 0.2 > high 0.1")),
    ("{normal = [10.5, -0.1]}", "0.09", ("world.speed_bumps[0].x_m", "sigma -0.1 must be > 0")),
    ("{normal = [10.5, 0]}", "0.09", ("world.speed_bumps[0].x_m", "sigma 0 must be > 0")),
    ("{choice = []}", "0.09", ("world.speed_bumps[0].x_m", "choice needs at least one value")),
    ("10.5", "{uniform = [0.1]}", ("world.speed_bumps[0].height_m", "takes 2 numbers")),
    ("10.5", '{uniform = [0.05, "a"]}', ("world.speed_bumps[0].height_m", "must be a number")),
    ("10.5", "{gauss = [0.09, 0.01]}",
     ("world.speed_bumps[0].height_m", "unknown distribution 'gauss'")),
    ("10.5", "{uniform = [-0.05, 0.1]}",
     ("world.speed_bumps[0].height_m", "uniform low -0.05 outside the field's range")),
    ("10.5", "{choice = [0.09, -0.01]}",
     ("world.speed_bumps[0].height_m", "choice value [1] -0.01 outside the field's range")),
])
def test_bad_distributions_are_one_error_line(tmp_path, capsys, x, h, needles):
    fam = _bump_family(tmp_path, x=x, h=h)
    _error_line(capsys, ["generate", str(fam), "--out", str(tmp_path / "o")], str(fam), *needles)
    _error_line(capsys, ["run", str(fam), "--sample", "0"], str(fam), *needles)
    with pytest.raises(ConfigError, match=needles[0].replace("[", r"\[")):
        load_scenario(fam)
    assert not (tmp_path / "o").exists()


def test_a_drawn_negative_height_refuses_the_sample(tmp_path, capsys):
    # normal is never clipped: a draw out of the field's range refuses the sample
    fam = _bump_family(tmp_path, h="{normal = [0.0, 0.01]}\nedge_height_m = 1e-4\n"
                       "edge_run_m = 0.0")
    argv = ["generate", str(fam), "--count", "20", "--out", str(tmp_path / "o")]
    err = _error_line(capsys, argv, "world.speed_bumps[0].height_m",
                      "drawn from normal [0.0, 0.01]", "must be > 0")
    assert "sample " in err and "of seed 0" in err
    assert not (tmp_path / "o").exists()


def test_load_scenario_refuses_a_family_and_worlds_stay_loadable():
    with pytest.raises(FamilyError) as info:
        load_scenario(FAMILY)
    assert "--sample K" in str(info.value) and "\n" not in str(info.value)
    load_scenario(WORLDS_DIR / "speed_bump.toml")  # plain worlds load as before


def test_family_extending_a_family(tmp_path):
    base = _bump_family(tmp_path, h="{uniform = [0.06, 0.12]}")
    child = tmp_path / "child.toml"
    child.write_text(f'extends = "{base.name}"\n[start]\nx_m = {{uniform = [0.0, 0.5]}}\n'
                     'y_m = -1.5\n')
    fam = load_family(child)
    assert [d.field for d in fam.distributions] == ["start.x_m", "world.speed_bumps[0].height_m"]
    sc = fam.sample(2, 3)
    assert sc.name == "child-2" and 0.0 <= sc.start.x_m <= 0.5


def test_run_sample_on_a_plain_scenario_is_refused(capsys):
    _error_line(capsys, ["run", str(WORLDS_DIR / "flat.toml"), "--sample", "0"],
                "is not a scenario family")
    _error_line(capsys, ["run", str(FAMILY), "--sample", "-1"], "--sample", "must be >= 0")
    _error_line(capsys, ["generate", str(WORLDS_DIR / "flat.toml"), "--out", "/nonexistent/x"],
                "is not a scenario family")


def test_toml_writer_round_trips():
    data = {
        "name": 'a "quoted"\\ name\n\tü',
        "n": -3, "f": 0.1, "tiny": 1e-300, "big": 1.5e300, "neg0": -0.0, "t": True, "b": False,
        "empty": [], "nested": [[1, 2], [3.5, -4.0]], "strs": ["x", "y z"],
        "key with space": 1,
        "table": {"a": 1, "sub": {"b": [1, 2], "c": "d"}, "e": 2.0},
        "tables": [{"name": "p", "x": 1.0, "inner": {"q": 1}, "deep": [{"r": 1}, {"r": 2}]},
                   {"name": "q", "x": 2.0}],
        "mixed": [1, "a", {"inline": True}],
    }
    text = to_toml(data)
    assert tomllib.loads(text) == data
    assert to_toml(tomllib.loads(text)) == text
    raw = tomllib.loads(BASE.read_text())
    assert tomllib.loads(to_toml(raw)) == raw


def test_run_sample_runs_the_sample(tmp_path, capsys):
    # the one closed-loop run of this module: 2 s simulated, the light controller, no worker
    out = tmp_path / "run.mcap"
    argv = ["run", str(FAMILY), "--sample", "2", "--duration", "2", "--controller",
            "pure-pursuit", "--no-worker", "--log-points", "off", "--out", str(out), "--json"]
    assert main(argv) == 0
    import json

    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert result["scenario"] == "speed_bump_random-2"
    written = tmp_path / "run.scenario.toml"
    assert written.read_text() == load_family(FAMILY).sample_toml(2, 0)
    assert load_scenario(written).name == "speed_bump_random-2"
