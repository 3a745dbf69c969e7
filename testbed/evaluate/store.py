"""An evaluation's directory: the run records ``--resume`` reads.

Layout of ``DIR``::

    suite.json          the suite's name and path, and the run matrix (RunSpec rows)
    runs/<run_id>.json  one record per finished run, written (atomically) as it finishes:
                        {"spec", "result" (RunResult JSON), "metrics", "job"}
    logs/<run_id>.mcap  each run's MCAP log
    runs.csv, runs.parquet, summary.json, summary.md, junit.xml, *.png   the reports

A record is kept only for a run that finished (any outcome but ``"interrupted"`` and
``"error"``): ``--resume`` skips the runs with a record whose spec equals the matrix's, and makes
the others (the interrupted, the errored, the never started).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from testbed.errors import ConfigError

#: outcomes that are not a finished run: ``--resume`` makes such runs again
UNFINISHED = ("interrupted", "error")


def _write_atomic(path: Path, data: Any) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(data, indent=1, default=str), encoding="utf-8")
    os.replace(tmp, path)


class Store:
    """The records of one evaluation directory."""

    def __init__(self, out_dir: str | Path) -> None:
        self.dir = Path(out_dir)
        self.runs_dir = self.dir / "runs"

    def has_results(self) -> bool:
        return self.runs_dir.is_dir() and any(self.runs_dir.glob("*.json"))

    def prepare(self, suite_name: str, suite_path: str, specs: list[Any], resume: bool) -> None:
        """Create the directory; refuse one holding an earlier evaluation unless resuming."""
        if not resume and self.has_results():
            raise ConfigError("command line", "--out",
                              "holds the results of an earlier evaluation: pass --resume to "
                              "continue it, or choose another directory", str(self.dir))
        self.runs_dir.mkdir(parents=True, exist_ok=True)
        _write_atomic(self.dir / "suite.json", {
            "suite": suite_name, "suite_path": suite_path,
            "runs": [s.to_json() for s in specs]})

    def path_of(self, run_id: str) -> Path:
        return self.runs_dir / f"{run_id}.json"

    def save(self, record: dict[str, Any]) -> bool:
        """Write a finished run's record; False (nothing written) for an unfinished one."""
        if record["result"].get("outcome") in UNFINISHED:
            return False
        _write_atomic(self.path_of(record["spec"]["run_id"]), record)
        return True

    def load(self, run_id: str) -> dict[str, Any] | None:
        path = self.path_of(run_id)
        try:
            return json.loads(path.read_text(encoding="utf-8"))
        except (FileNotFoundError, json.JSONDecodeError):
            return None

    def finished(self, specs: list[Any]) -> dict[str, dict[str, Any]]:
        """run_id -> record, for the runs of ``specs`` recorded with the same spec."""
        out = {}
        for spec in specs:
            record = self.load(spec.run_id)
            if record is not None and record.get("spec") == spec.to_json():
                out[spec.run_id] = record
        return out

    def all_records(self) -> list[dict[str, Any]]:
        """Every record in the directory (for reports and ``--compare``), by run id."""
        records = []
        for path in sorted(self.runs_dir.glob("*.json")):
            try:
                records.append(json.loads(path.read_text(encoding="utf-8")))
            except json.JSONDecodeError:
                continue
        return records
