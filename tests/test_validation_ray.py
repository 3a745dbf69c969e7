"""`--executor ray` on a private local Ray instance gives the same rows as the local executor."""

from __future__ import annotations

import csv

import pytest

from testbed.validation.cases import ValidationCase
from testbed.validation.executor import ray_available
from testbed.validation.sweep import ValidateOptions, validate

pytestmark = pytest.mark.skipif(
    not ray_available(), reason="ray is not installed (optional extra: pip install -e '.[ray]')")

CASES = (ValidationCase("curb_step", 0.08, 1.0, 0.0), ValidationCase("bump_block", 0.06, 1.2, 20.0))


def _rows(path) -> list[dict]:
    with path.open(newline="") as fh:
        return sorted(csv.DictReader(fh), key=lambda r: (r["case_id"], r["wheel"], r["time_s"]))


def test_ray_executor_matches_local(tmp_path) -> None:
    common = {"cases": CASES, "closed_loop": False, "progress": False}
    f_ray = validate(ValidateOptions(out_dir=tmp_path / "ray", executor="ray", jobs=2, **common))
    f_loc = validate(ValidateOptions(out_dir=tmp_path / "local", jobs=1, **common))
    assert f_ray["computed_cases"] == f_loc["computed_cases"] == 2
    assert f_ray["impacts"] == f_loc["impacts"] >= 6
    assert _rows(tmp_path / "ray" / "impacts.csv") == _rows(tmp_path / "local" / "impacts.csv")
