"""The typed TOML loader rejects bad input with one line naming file, field and value."""

from __future__ import annotations

import dataclasses
from typing import Literal

import pytest

from testbed.config import from_mapping, load_toml, param, to_mapping, validate_fields
from testbed.errors import ConfigError


@dataclasses.dataclass(frozen=True)
class Inner:
    height_m: float = param(ge=0.0)
    kind: Literal["a", "b"] = "a"


@dataclasses.dataclass(frozen=True)
class Outer:
    name: str
    count: int = param(1, ge=1)
    items: tuple[Inner, ...] = ()
    pose: tuple[float, float] = (0.0, 0.0)
    maybe_s: float | None = None

    def __post_init__(self) -> None:
        validate_fields(self)
        if self.count > 10 and not self.items:
            raise ConfigError("", "count", "needs items when > 10", self.count)


def test_valid_mapping_roundtrips() -> None:
    data = {"name": "x", "count": 2, "items": [{"height_m": 1}], "pose": [1, 2.5]}
    obj = from_mapping(Outer, data, source="f.toml")
    assert obj.items[0].height_m == 1.0 and isinstance(obj.items[0].height_m, float)
    assert obj.pose == (1.0, 2.5)
    assert from_mapping(Outer, to_mapping(obj)) == obj


@pytest.mark.parametrize(
    ("data", "field", "fragment"),
    [
        ({"name": "x", "bogus": 1}, "bogus", "unknown key"),
        ({}, "name", "missing required key"),
        ({"name": 3}, "name", "must be a string"),
        ({"name": "x", "count": True}, "count", "must be an integer"),
        ({"name": "x", "count": 0}, "count", "must be >= 1"),
        ({"name": "x", "items": [{"height_m": -0.1}]}, "items[0].height_m", "must be >= 0"),
        ({"name": "x", "items": [{"height_m": float("nan")}]}, "items[0].height_m", "finite"),
        ({"name": "x", "items": [{"height_m": 1, "kind": "c"}]}, "items[0].kind", "one of"),
        ({"name": "x", "pose": [1.0]}, "pose", "exactly 2"),
        ({"name": "x", "count": 11}, "count", "needs items"),
    ],
)
def test_bad_values_name_file_field_and_value(data: dict, field: str, fragment: str) -> None:
    with pytest.raises(ConfigError) as info:
        from_mapping(Outer, data, source="scn.toml")
    err = info.value
    assert err.source == "scn.toml"
    assert err.field == field
    assert fragment in str(err)
    assert "\n" not in str(err)


def test_unparsable_and_missing_toml(tmp_path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("a = [1, \n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_toml(bad)
    with pytest.raises(ConfigError, match="file not found"):
        load_toml(tmp_path / "nope.toml")
