"""Resumable result files of a sweep: ``cases.csv`` (one row per finished case) and
``impacts.csv`` (one row per wheel impact, keyed by ``case_id``).

A case counts as done when its row is in ``cases.csv``; its impact rows are appended to
``impacts.csv`` *before* the case row, so a crash in between leaves impact rows of an unfinished
case, which :meth:`SweepStore.open` drops (the case is then recomputed). The report rewrites
``impacts.csv`` with derived columns (:data:`DERIVED_COLUMNS`); loading keeps only the raw
columns, so derived values are always recomputed from the current robot file.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import Any

from testbed.validation.runner import ROW_COLUMNS, CaseResult

CASE_COLUMNS: tuple[str, ...] = ("case_id", "outcome", "impacts", "sim_time_s", "scans",
                                 "collision")
#: Columns the report adds to impacts.csv (recomputed on every report).
DERIVED_COLUMNS: tuple[str, ...] = ("ratio", "fitted_j", "fitted_from_map_j", "impact_order")


def _fmt(v: Any) -> Any:
    if isinstance(v, float):
        return "" if math.isnan(v) else repr(v)
    return "" if v is None else v


def _read(path: Path) -> list[dict[str, str]]:
    if not path.is_file():
        return []
    with path.open(newline="", encoding="utf-8") as fh:
        return list(csv.DictReader(fh))


class SweepStore:
    """The two CSV files of one output directory (created on demand)."""

    def __init__(self, out_dir: str | Path) -> None:
        self.dir = Path(out_dir)
        self.impacts_path = self.dir / "impacts.csv"
        self.cases_path = self.dir / "cases.csv"
        self.cases: dict[str, dict[str, str]] = {}
        self.rows: list[dict[str, str]] = []

    def open(self) -> SweepStore:
        """Load what exists; drop impact rows of cases without a case row (rewrites the file)."""
        self.dir.mkdir(parents=True, exist_ok=True)
        self.cases = {r["case_id"]: r for r in _read(self.cases_path)}
        raw = _read(self.impacts_path)
        rows = [{k: r.get(k, "") for k in ROW_COLUMNS} for r in raw
                if r.get("case_id") in self.cases]
        if len(rows) != len(raw) or (raw and set(raw[0]) != set(ROW_COLUMNS)):
            self._write_impacts(rows, ROW_COLUMNS)
        self.rows = rows
        return self

    def done(self, case_id: str) -> bool:
        return case_id in self.cases

    def add(self, result: CaseResult) -> None:
        """Append one finished case (impact rows first, then the case row)."""
        new = [{k: _fmt(r.get(k)) for k in ROW_COLUMNS} for r in result.rows]
        self._append(self.impacts_path, ROW_COLUMNS, new)
        case_row = {"case_id": result.case_id, "outcome": result.outcome,
                    "impacts": len(result.rows), "sim_time_s": repr(result.sim_time_s),
                    "scans": result.scans, "collision": result.collision or ""}
        self._append(self.cases_path, CASE_COLUMNS, [case_row])
        self.rows.extend({k: str(v) for k, v in r.items()} for r in new)
        self.cases[result.case_id] = {k: str(v) for k, v in case_row.items()}

    def write_derived(self, derived: list[dict[str, Any]]) -> None:
        """Rewrite impacts.csv with the raw columns plus ``derived`` (one dict per row)."""
        if len(derived) != len(self.rows):
            raise ValueError("one derived dict per impact row")
        merged = [{**r, **{k: _fmt(d.get(k)) for k in DERIVED_COLUMNS}}
                  for r, d in zip(self.rows, derived, strict=True)]
        self._write_impacts(merged, (*ROW_COLUMNS, *DERIVED_COLUMNS))

    def _write_impacts(self, rows: list[dict[str, Any]], columns: tuple[str, ...]) -> None:
        tmp = self.impacts_path.with_suffix(".csv.tmp")
        with tmp.open("w", newline="", encoding="utf-8") as fh:
            w = csv.DictWriter(fh, fieldnames=list(columns), extrasaction="ignore")
            w.writeheader()
            w.writerows(rows)
        tmp.replace(self.impacts_path)

    @staticmethod
    def _append(path: Path, columns: tuple[str, ...], rows: list[dict[str, Any]]) -> None:
        header_cols = None
        if path.is_file() and path.stat().st_size > 0:
            with path.open(newline="", encoding="utf-8") as fh:
                header_cols = next(csv.reader(fh), None)
        if header_cols is not None and tuple(header_cols) != columns:
            # A file with derived columns (written by the report): keep its layout.
            columns = tuple(header_cols)
        with path.open("a", newline="", encoding="utf-8") as fh:
            w = csv.DictWriter(fh, fieldnames=list(columns), extrasaction="ignore")
            if header_cols is None:
                w.writeheader()
            w.writerows(rows)
            fh.flush()
