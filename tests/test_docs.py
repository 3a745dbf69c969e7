"""The README's tables are the ones generated from docs/results/ (``testbed report``)."""

from __future__ import annotations

from testbed import docs


def test_the_readme_holds_the_generated_tables() -> None:
    text = docs.README.read_text(encoding="utf-8")
    names = {m.group("name") for m in docs._BLOCK.finditer(text)}
    assert names == set(docs.RENDERERS)  # every table is there, generated
    assert docs.check() == [], "run: testbed report render"


def _run(outcome: str, speeds: list[float], measured: list[float], risk: float) -> dict:
    return {"outcome": outcome, "sim_time_s": 24.81, "max_predicted_risk_j": risk,
            "impacts": [{"obstacle": "speed_bump", "speed_mps": v, "measured_j": e}
                        for v, e in zip(speeds, measured, strict=True)]}


def test_a_table_shows_the_numbers_of_its_runs() -> None:
    data = {"measured_at": "2026-12-21 17:00 UTC",
            "machine": {"cpu": "CPU X", "cores": 2, "python": "3.11.7", "system": "Linux 6"},
            "runs": [{"label": "3 J", **_run("goal", [0.449, 0.4512], [0.39, 0.2], 2.8502)},
                     {"label": "0 J", **_run("stopped", [], [], 0.0)}]}
    table = docs.paper_table(data)
    assert "| 3 J | goal in 24.8 s | tyres meet it at 0.45 m/s | 2.85 J | 0.39 J |" in table
    assert "| 0 J | stopped | never touched | 0.00 J | 0 J (no impact) |" in table
    assert "on 2026-12-21 on a 2-core CPU X" in table
    assert docs._series([3.0, 1.0, 2.0, 10.0]) == "2.50 (1.00-10.00)"


def test_report_offers_every_suite_the_readme_shows() -> None:
    """``testbed report measure --suite`` names the suites without importing the docs module
    (the command line stays light): the two lists must agree."""
    import argparse

    from testbed.cli.commands import report

    parser = argparse.ArgumentParser()
    report.register(parser.add_subparsers())
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    suite = next(a for a in sub.choices["report"]._actions if a.dest == "suite")
    assert tuple(suite.choices) == docs.SUITES
