"""Findings of a validation sweep: numbers (:func:`analyse`), PNG plots (:func:`write_plots`)
and ``summary.md`` (:func:`write_summary`).

Mapped-H accuracy is reported over *border impacts*: each wheel's first impact of a case (its
first contact with the face; later impacts of a car bouncing off a step it cannot climb are
``repeat``). :data:`MAPPED_H_TOLERANCE_M` is the tolerance the summary (and the CI test) uses.

The overall numbers and the fits are those of the object cases (bumps, curb steps); the terrain
cases (:data:`~testbed.validation.cases.TERRAIN_OBSTACLES`) are reported per feature
(:func:`terrain_findings`): their impacts against the paper's r with the impact's H, with the
feature's H (a pothole's depth, a rock's height) and with the mapped H, and their ``wheel`` rows
(each tyre's largest dynamic energy over the terrain, see :mod:`testbed.validation.runner`).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from testbed.robot.config import RobotConfig
from testbed.sim.impacts import paper_energy_j
from testbed.validation import fit
from testbed.validation.cases import TERRAIN_OBSTACLES
from testbed.validation.closed_loop import check_runs

#: |mapped H - true H| tolerance for border impacts (m): two 1 cm noise sigmas plus the rise of a
#: rubber bump's ramp within one 10 cm cell (1.5 cm at 9 cm).
MAPPED_H_TOLERANCE_M = 0.03

#: Height bins (m) of the effective-mass table.
H_BINS_M = ((0.0, 0.03), (0.03, 0.05), (0.05, 0.08), (0.08, 0.12), (0.12, 0.2), (0.2, 1.0))

PLOTS = {
    "predicted_vs_measured.png": "measured impact energy against the paper's prediction "
                                 "(and the fitted model's), log-log, with y = x",
    "ratio_vs_height.png": "measured / predicted against the true H",
    "ratio_vs_speed.png": "measured / predicted against the contact speed",
    "mapped_vs_true_height.png": "the mapper's H at the impact point against the true H",
    "predicted_vs_measured_terrain.png": "per terrain feature: measured against predicted "
                                         "energy of its impacts and of each wheel over it",
}
#: Terrain features whose nominal H is the paper's H of the feature (a depth, a height).
FEATURE_H_OBSTACLES = ("pothole", "pothole_narrow", "rock")


def is_terrain_row(row: Mapping[str, Any]) -> bool:
    return str(row.get("obstacle", "")) in TERRAIN_OBSTACLES


def _is_wheel_row(row: Mapping[str, Any]) -> bool:
    return str(row.get("row_kind", "")) == "wheel"


def derived_columns(rows: list[Mapping[str, Any]], robot: RobotConfig) -> list[dict[str, Any]]:
    """Per row: ratio (measured / paper), fitted_j and fitted_from_map_j (the robot file's
    fitted effective mass), impact_order (first / second / repeat)."""
    R = robot.wheel_radius_m
    meas = fit.column(rows, "measured_j")
    pred = fit.column(rows, "predicted_j")
    v = fit.column(rows, "speed_mps")
    fitted = fit.fitted_energy_j(v, fit.column(rows, "height_m"), robot.risk_fitted_mass_kg, R)
    mh = fit.column(rows, "mapped_height_m")
    fitted_map = np.where(np.isfinite(mh),
                          fit.fitted_energy_j(v, np.nan_to_num(mh), robot.risk_fitted_mass_kg, R),
                          np.nan)
    impact_idx = [i for i, r in enumerate(rows) if not _is_wheel_row(r)]
    order = ["wheel"] * len(rows)  # a terrain case's wheel rows are not impacts
    for i, o in zip(impact_idx, fit.wheel_order([rows[i] for i in impact_idx]), strict=True):
        order[i] = o
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(pred > 0, meas / pred, np.nan)
    return [{"ratio": float(ratio[i]), "fitted_j": float(fitted[i]),
             "fitted_from_map_j": float(fitted_map[i]), "impact_order": order[i]}
            for i in range(len(rows))]


def analyse(rows: list[Mapping[str, Any]], cases: Mapping[str, Mapping[str, str]],
            robot: RobotConfig, closed_loop_results: list[dict[str, Any]] | None = None
            ) -> dict[str, Any]:
    """All the numbers of the summary as one JSON-able dict (see :func:`write_summary`).

    ``closed_loop_results``: the runner's result dicts; each run is checked against its
    threshold with the selected model's stated error (the robot file's ``risk_fitted_error``
    for ``risk_model = "fitted"``, else the paper model's error measured by this sweep).
    """
    R = robot.wheel_radius_m
    terrain_rows = [r for r in rows if is_terrain_row(r)]
    rows = [r for r in rows if not is_terrain_row(r)]
    cases = {k: c for k, c in cases.items()
             if k.split("-", 1)[0] not in TERRAIN_OBSTACLES}
    derived = derived_columns(rows, robot)
    meas = fit.column(rows, "measured_j")
    pred = fit.column(rows, "predicted_j")
    pred_map = fit.column(rows, "predicted_from_map_j")
    fitted = np.array([d["fitted_j"] for d in derived], float)
    h = fit.column(rows, "height_m")
    mh = fit.column(rows, "mapped_height_m")
    order = np.array([d["impact_order"] for d in derived])
    out: dict[str, Any] = {"impacts": len(rows), "cases": len(cases)}
    outcomes: dict[str, int] = {}
    for c in cases.values():
        outcomes[c["outcome"]] = outcomes.get(c["outcome"], 0) + 1
    out["outcomes"] = outcomes
    border = order != "repeat"
    border_rows = [r for r, b in zip(rows, border, strict=True) if b]
    out["border_impacts"] = int(border.sum())
    out["paper"] = fit.ratio_stats(meas, pred).as_dict()
    out["paper_border"] = fit.ratio_stats(meas[border], pred[border]).as_dict()
    out["paper_error"] = fit.stated_error(meas[border], pred[border])
    out["paper_from_map"] = fit.ratio_stats(meas, pred_map).as_dict()
    out["stored_fit"] = {"mass_kg": robot.risk_fitted_mass_kg, "error": robot.risk_fitted_error,
                         "selected_model": robot.risk_model}
    out["fitted_stored"] = fit.ratio_stats(meas, fitted).as_dict()
    out["fitted_stored_border"] = fit.ratio_stats(meas[border], fitted[border]).as_dict()
    groups: dict[str, dict[str, Any]] = {}
    for col in ("axle", "obstacle", "angle_deg", "commanded_speed_mps"):
        vals = np.array([str(r.get(col, "")) for r in rows])
        groups[col] = {k: fit.ratio_stats(meas[vals == k], pred[vals == k]).as_dict()
                       for k in sorted(set(vals), key=lambda s: (len(s), s))}
    groups["impact_order"] = {k: fit.ratio_stats(meas[order == k], pred[order == k]).as_dict()
                              for k in ("first", "second", "repeat") if (order == k).any()}
    out["by"] = groups
    with np.errstate(divide="ignore", invalid="ignore"):
        over = border & (pred > 0) & (meas > pred)
    out["non_conservative_border"] = {
        "n": int(over.sum()),
        **{col: sorted({str(r.get(col, "")) for r, o in zip(rows, over, strict=True) if o})
           for col in ("commanded_speed_mps", "obstacle", "angle_deg", "axle")},
    }
    try:
        fresh = fit.fit_effective_mass(border_rows, R)
        out["fresh_fit"] = fresh.as_dict()
        stored = robot.risk_fitted_mass_kg
        out["fit_drift"] = {"mass_rel": (fresh.mass_kg - stored) / stored,
                            "error_abs": fresh.error - robot.risk_fitted_error}
        fresh_j = fit.fitted_energy_j(fit.column(rows, "speed_mps"), h, fresh.mass_kg, R)
        out["fitted_fresh"] = fit.ratio_stats(meas, fresh_j).as_dict()
        out["fitted_fresh_border"] = fit.ratio_stats(meas[border], fresh_j[border]).as_dict()
    except ValueError:
        out["fresh_fit"] = None
    cos2 = {}
    for axle in ("front", "rear"):
        f = fit.fit_cos2_mass(border_rows, R, axle)
        if f is not None:
            cos2[axle] = {"a_kg": f.a_kg, "b_kg": f.b_kg, "n": f.n,
                          "rms_relative_error": f.rms_relative_error}
    out["cos2_fit"] = cos2
    m_eff = fit.effective_mass_kg(meas, fit.column(rows, "speed_mps"), h, R)
    bins = []
    for lo, hi in H_BINS_M:
        sel = border & np.isfinite(m_eff) & (h >= lo) & (h < hi)
        if sel.any():
            bins.append({"h_lo_m": lo, "h_hi_m": hi, "n": int(sel.sum()),
                         "median_kg": float(np.median(m_eff[sel])),
                         "q95_kg": float(np.quantile(m_eff[sel], fit.FIT_QUANTILE))})
    out["effective_mass_by_height"] = bins
    ok = border & np.isfinite(mh)
    err = mh[ok] - h[ok]
    out["mapped_height"] = {
        "border_impacts": int(border.sum()), "with_map": int(ok.sum()),
        "unknown": int((border & ~np.isfinite(mh)).sum()),
        "median_error_m": float(np.median(err)) if err.size else math.nan,
        "p95_abs_error_m": float(np.percentile(np.abs(err), 95)) if err.size else math.nan,
        "max_abs_error_m": float(np.max(np.abs(err))) if err.size else math.nan,
        "tolerance_m": MAPPED_H_TOLERANCE_M,
        "share_within_tolerance": float(np.mean(np.abs(err) <= MAPPED_H_TOLERANCE_M))
        if err.size else math.nan,
    }
    out["terrain"] = terrain_findings(terrain_rows, robot)
    if closed_loop_results is not None:
        paper_err = 0.0 if math.isnan(out["paper_error"]) else out["paper_error"]
        error = robot.risk_fitted_error if robot.risk_model == "fitted" else paper_err
        checks = check_runs(closed_loop_results, error)
        out["closed_loop"] = {
            "selected_model": robot.risk_model, "error": error,
            "runs": [dataclasses.asdict(c) for c in checks],
            "violations": [c.key for c in checks if c.exceeds],
        }
    return out


def _ratios(measured: np.ndarray, predicted: np.ndarray) -> dict[str, float]:
    """:func:`fit.ratio_stats` with the smallest ratio too."""
    out: dict[str, float] = fit.ratio_stats(measured, predicted).as_dict()
    ok = np.isfinite(measured) & np.isfinite(predicted) & (predicted > 0)
    out["min"] = float(np.min(measured[ok] / predicted[ok])) if ok.any() else math.nan
    return out


def terrain_findings(rows: list[Mapping[str, Any]], robot: RobotConfig) -> dict[str, Any]:
    """Per terrain feature (obstacle type): its impacts' measured / predicted with the impact's
    H (``impact_h``), with the feature's H (``feature_h``: potholes and rocks; the far rim's H
    in the paper is the depth) and with the mapped H (``mapped_h``); its wheel rows' against
    their predictions (``wheels``: the feature's H, or the largest true H along the track on a
    slope and rough ground; ``wheels_mapped_h``); the impacts' H (median, range), the largest
    dynamic wheel energy, and the wheels' mean speed over the terrain / the commanded speed
    (smallest)."""
    out: dict[str, Any] = {}
    for feature in TERRAIN_OBSTACLES:
        sel = [r for r in rows if str(r.get("obstacle")) == feature]
        if not sel:
            continue
        imp = [r for r in sel if not _is_wheel_row(r)]
        whl = [r for r in sel if _is_wheel_row(r)]
        meas, v = fit.column(imp, "measured_j"), fit.column(imp, "speed_mps")
        nominal = fit.column(imp, "nominal_height_m")
        h = fit.column(imp, "height_m")
        f: dict[str, Any] = {
            "cases": len({str(r["case_id"]) for r in sel}), "impacts": len(imp),
            "impact_h": _ratios(meas, fit.column(imp, "predicted_j")),
            "mapped_h": _ratios(meas, fit.column(imp, "predicted_from_map_j")),
            "impact_height_m": ({"median": float(np.median(h)), "min": float(h.min()),
                                 "max": float(h.max())} if len(imp) else None),
        }
        if feature in FEATURE_H_OBSTACLES:
            feat = np.array([paper_energy_j(float(s), float(n), robot)
                             for s, n in zip(v, nominal, strict=True)])
            f["feature_h"] = _ratios(meas, feat)
        wm = fit.column(whl, "measured_j")
        f["wheels"] = _ratios(wm, fit.column(whl, "predicted_j"))
        f["wheels_mapped_h"] = _ratios(wm, fit.column(whl, "predicted_from_map_j"))
        f["max_wheel_j"] = float(np.max(wm)) if len(whl) else math.nan
        speed = fit.column(whl, "speed_mps") / fit.column(whl, "commanded_speed_mps")
        f["min_speed_ratio"] = float(np.min(speed)) if len(whl) else math.nan
        out[feature] = f
    return out


def write_plots(rows: list[Mapping[str, Any]], robot: RobotConfig, out_dir: Path) -> list[Path]:
    """The four PNGs of :data:`PLOTS` in ``out_dir``; returns their paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    terrain_rows = [r for r in rows if is_terrain_row(r)]
    rows = [r for r in rows if not is_terrain_row(r)]
    derived = derived_columns(rows, robot)
    meas = fit.column(rows, "measured_j")
    pred = fit.column(rows, "predicted_j")
    fitted = np.array([d["fitted_j"] for d in derived], float)
    ratio = np.array([d["ratio"] for d in derived], float)
    h = fit.column(rows, "height_m")
    v = fit.column(rows, "speed_mps")
    mh = fit.column(rows, "mapped_height_m")
    obstacle = np.array([str(r["obstacle"]) for r in rows])
    axle = np.array([str(r["axle"]) for r in rows])
    colours = {"bump_rubber": "tab:orange", "bump_block": "tab:green", "curb_step": "tab:blue"}
    paths = []

    def _save(fig: Any, name: str) -> None:
        p = out_dir / name
        fig.tight_layout()
        fig.savefig(p, dpi=110)
        plt.close(fig)
        paths.append(p)

    fig, ax = plt.subplots(figsize=(6, 5.5))
    pos = (pred > 0) & (meas > 0)
    for ob, col in colours.items():
        s = pos & (obstacle == ob)
        ax.scatter(pred[s], meas[s], s=14, c=col, label=f"paper model, {ob}", alpha=0.8)
    sf = (fitted > 0) & (meas > 0)
    if robot.risk_fitted_mass_kg != robot.mass_kg and sf.any():
        ax.scatter(fitted[sf], meas[sf], s=10, marker="x", c="0.4", alpha=0.6,
                   label=f"fitted model (m = {robot.risk_fitted_mass_kg:.1f} kg)")
    lo = max(1e-3, float(np.nanmin(meas[pos]))) if pos.any() else 1e-2
    hi = float(np.nanmax(np.r_[pred[pos], meas[pos], 1.0]))
    ax.plot([lo, hi], [lo, hi], "k-", lw=1, label="y = x")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("predicted energy (J)")
    ax.set_ylabel("measured dynamic impact energy (J)")
    ax.set_title(f"{len(rows)} wheel impacts")
    ax.legend(fontsize=7)
    _save(fig, "predicted_vs_measured.png")

    for name, x, xlabel in (("ratio_vs_height.png", h, "true H at the impact (m)"),
                            ("ratio_vs_speed.png", v, "speed at first contact (m/s)")):
        fig, ax = plt.subplots(figsize=(6.5, 4.2))
        repeat = np.array([d["impact_order"] == "repeat" for d in derived], dtype=bool)
        for ax_name, marker in (("front", "o"), ("rear", "^")):
            for ob, col in colours.items():
                s = (axle == ax_name) & (obstacle == ob) & np.isfinite(ratio)
                if (s & ~repeat).any():
                    ax.scatter(x[s & ~repeat], ratio[s & ~repeat], s=14, c=col, marker=marker,
                               label=f"{ax_name}, {ob}", alpha=0.8)
                if (s & repeat).any():  # hollow: a wheel's later impacts in its case
                    ax.scatter(x[s & repeat], ratio[s & repeat], s=16, marker=marker,
                               facecolors="none", edgecolors=col, alpha=0.8)
        ax.scatter([], [], s=16, marker="o", facecolors="none", edgecolors="k",
                   label="hollow: repeat impacts")
        ax.axhline(1.0, color="k", lw=1)
        if name == "ratio_vs_height.png":
            ax.axvline(robot.wheel_radius_m, color="0.5", ls="--", lw=1, label="R")
        ax.set_xlabel(xlabel)
        ax.set_ylabel("measured / predicted (paper)")
        ax.legend(fontsize=7, ncol=2)
        _save(fig, name)

    fig, ax = plt.subplots(figsize=(5.5, 5))
    ok = np.isfinite(mh)
    for ob, col in colours.items():
        s = ok & (obstacle == ob)
        ax.scatter(h[s], mh[s], s=14, c=col, label=ob, alpha=0.8)
    top = float(np.nanmax(np.r_[h, mh[ok], 0.05]))
    xs = np.array([0.0, top])
    ax.plot(xs, xs, "k-", lw=1, label="y = x")
    tol = MAPPED_H_TOLERANCE_M
    ax.fill_between(xs, xs - tol, xs + tol, color="0.88", zorder=0,
                    label=f"+-{tol * 100:.0f} cm")
    ax.axvline(robot.wheel_radius_m, color="0.5", ls="--", lw=1, label="R")
    ax.set_xlabel("true H (m)")
    ax.set_ylabel("mapped H at the impact point (m)")
    ax.set_title(f"{int(ok.sum())} impacts with a mapped H")
    ax.legend(fontsize=7)
    _save(fig, "mapped_vs_true_height.png")
    if terrain_rows:
        _save(_terrain_figure(plt, terrain_rows, robot), "predicted_vs_measured_terrain.png")
    return paths


def _terrain_figure(plt: Any, rows: list[Mapping[str, Any]], robot: RobotConfig) -> Any:
    """One log-log panel per terrain feature: measured against predicted energy, y = x."""
    features = [f for f in TERRAIN_OBSTACLES if any(r["obstacle"] == f for r in rows)]
    from matplotlib.ticker import NullFormatter

    fig, axes = plt.subplots(1, len(features), figsize=(3.6 * len(features), 3.9),
                             squeeze=False)
    for ax, feature in zip(axes[0], features, strict=True):
        sel = [r for r in rows if r["obstacle"] == feature]
        imp = [r for r in sel if not _is_wheel_row(r)]
        whl = [r for r in sel if _is_wheel_row(r)]
        series = [(whl, "predicted_j", dict(marker="s", facecolors="none", edgecolors="0.45"),
                   "each wheel over it"),
                  (imp, "predicted_j", dict(marker="o", c="tab:red"), "impacts, impact's H")]
        if feature in FEATURE_H_OBSTACLES and imp:
            feat = [{**r, "feature_j": paper_energy_j(float(r["speed_mps"]),
                                                      float(r["nominal_height_m"]), robot)}
                    for r in imp]
            series.append((feat, "feature_j", dict(marker="x", c="tab:blue"),
                           "impacts, feature's H"))
        values = []
        for part, col, style, label in series:
            x, y = fit.column(part, col), fit.column(part, "measured_j")
            ok = (x > 0) & (y > 0)
            if ok.any():
                ax.scatter(x[ok], y[ok], s=16, alpha=0.8, label=label, **style)
                values += [*x[ok], *y[ok]]
        lo, hi = (min(values) / 1.5, max(values) * 1.5) if values else (1e-3, 1.0)
        ax.plot([lo, hi], [lo, hi], "k-", lw=1, label="y = x")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlim(lo, hi)
        ax.set_ylim(lo, hi)
        for axis in (ax.xaxis, ax.yaxis):  # decades only: minor labels overlap on short spans
            axis.set_minor_formatter(NullFormatter())
        ax.set_title(f"{feature} ({len({r['case_id'] for r in sel})} cases)", fontsize=9)
        ax.set_xlabel("predicted (paper) energy (J)")
        ax.set_ylabel("measured dynamic energy (J)")
        ax.legend(fontsize=6)
    return fig


def _stats_line(name: str, s: Mapping[str, float]) -> str:
    if not s or not s.get("n"):
        return f"| {name} | 0 | | | | | |"
    return (f"| {name} | {s['n']} | {s['median']:.3f} | {s['p5']:.3f} | {s['p95']:.3f} | "
            f"{s['max']:.3f} | {100 * s['conservative_share']:.1f} % |")


def write_summary(findings: Mapping[str, Any], out_path: Path, *, title: str) -> None:
    """``summary.md``: the findings of :func:`analyse` as Markdown tables."""
    f = findings
    head = "| impacts | N | median | p5 | p95 | max | conservative |\n|---|---|---|---|---|---|---|"
    lines = [f"# {title}", "",
             f"{f['impacts']} wheel impacts from {f['cases']} open-loop cases "
             f"(outcomes: {', '.join(f'{k} {v}' for k, v in sorted(f['outcomes'].items()))}).",
             ""]
    p, pb, nc = f["paper"], f["paper_border"], f["non_conservative_border"]
    if p["n"]:
        lines += [
            "## findings", "",
            f"- The paper's model (whole mass on one tyre) is conservative for "
            f"{100 * p['conservative_share']:.1f} % of all {p['n']} impacts and "
            f"{100 * pb['conservative_share']:.1f} % of the {pb['n']} border impacts; "
            f"measured / predicted: median {p['median']:.3f} (a factor "
            f"{1 / p['median']:.1f} conservative), p5 {p['p5']:.3f}, p95 {p['p95']:.3f}, "
            f"max {p['max']:.3f}.",
            f"- Border impacts above the paper's prediction: {nc['n']}"
            + (f" (commanded speeds {', '.join(nc['commanded_speed_mps'])} m/s; angles "
               f"{', '.join(nc['angle_deg'])} deg; {', '.join(nc['obstacle'])})."
               if nc["n"] else "."),
        ]
        ff = f.get("fresh_fit")
        if ff:
            lines.append(f"- Fitted effective mass {ff['mass_kg']:.2f} kg (conservative for "
                         f"{100 * ff['conservative_share']:.1f} % of the border impacts, stated "
                         f"error {ff['error']:.3f}); stored: {f['stored_fit']['mass_kg']:.2f} kg.")
        m = f["mapped_height"]
        if m["with_map"]:
            lines.append(f"- Mapped H at border impacts: median error "
                         f"{1000 * m['median_error_m']:.1f} mm, "
                         f"{100 * m['share_within_tolerance']:.1f} % within "
                         f"{1000 * m['tolerance_m']:.0f} mm, {m['unknown']} unknown.")
        lines.append("")
    lines += ["## measured / predicted (the paper's model, whole 50 kg on one tyre)", "",
             head, _stats_line("all, true H", f["paper"]),
             _stats_line("border impacts, true H", f["paper_border"]),
             _stats_line("all, mapped H", f["paper_from_map"])]
    for group, stats in f["by"].items():
        for k, s in stats.items():
            lines.append(_stats_line(f"{group} = {k}", s))
    lines += ["", "Border impacts: each wheel's first contact with the face in a case "
              "(impact_order "
              "first / second: the first / the other wheel of its axle); repeat: a wheel's "
              "later impacts (bouncing back from a step it cannot climb with the motors "
              "pushing, or landing on a bump's ramp after being thrown up), which the paper's "
              "model (a wheel rolling into a step at v) does not describe.", "",
              f"Stated error of the paper's model (99th percentile of measured / predicted "
              f"over the border impacts, minus 1, floored at 0): {f['paper_error']:.3f}.", ""]
    ff = f.get("fresh_fit")
    st = f["stored_fit"]
    lines += ["## fitted model (effective mass on the tyre spring)", ""]
    if ff:
        lines += [
            f"- fresh fit: m_fit = {ff['mass_kg']:.2f} kg (the {ff['quantile']:.0%} quantile of "
            f"the effective masses of the border impacts, median {ff['median_mass_kg']:.2f} kg;"
            f" N = {ff['n']}), conservative for {100 * ff['conservative_share']:.1f} % of them,"
            f" stated error {ff['error']:.3f} (99 % of them measure at most "
            f"{1 + ff['error']:.2f} x its prediction).",
            "- per axle: " + ", ".join(
                f"{a} median {ff['per_axle_median_kg'][a]:.2f} kg / "
                f"{ff['quantile']:.0%} {ff['per_axle_quantile_kg'][a]:.2f} kg"
                for a in ff["per_axle_median_kg"]),
            f"- stored in the robot file: m_fit = {st['mass_kg']:.2f} kg, error "
            f"{st['error']:.3f} (selected model: {st['selected_model']}); the fresh fit is "
            f"{100 * f['fit_drift']['mass_rel']:+.1f} % in mass and "
            f"{f['fit_drift']['error_abs']:+.3f} in error from it.",
        ]
    lines += ["", head, _stats_line("stored fitted model, all", f["fitted_stored"]),
              _stats_line("stored fitted model, border", f["fitted_stored_border"])]
    if f.get("fitted_fresh"):
        lines += [_stats_line("fresh fitted model, all", f["fitted_fresh"]),
                  _stats_line("fresh fitted model, border", f["fitted_fresh_border"])]
    if f["cos2_fit"]:
        lines += ["", "Descriptive per-axle least-squares fit over the border impacts, "
                  "m_eff = a + b cos^2(Psi) (not selectable; the planner's formula has one mass):"]
        for a, c in f["cos2_fit"].items():
            lines.append(f"- {a}: a = {c['a_kg']:.2f} kg, b = {c['b_kg']:.2f} kg (N = {c['n']}, "
                         f"RMS relative error {c['rms_relative_error']:.2f})")
    if f.get("effective_mass_by_height"):
        lines += ["", "Effective mass of the border impacts by true H (kg):", "",
                  "| H (m) | N | median | 95 % |", "|---|---|---|---|"]
        for b in f["effective_mass_by_height"]:
            lines.append(f"| {b['h_lo_m']:.2f}-{b['h_hi_m']:.2f} | {b['n']} | "
                         f"{b['median_kg']:.1f} | {b['q95_kg']:.1f} |")
    m = f["mapped_height"]
    lines += ["", "## mapped H at the impact point (border impacts)", "",
              f"{m['with_map']} of {m['border_impacts']} border impacts had a mapped H "
              f"({m['unknown']} unknown); mapped - true: median {1000 * m['median_error_m']:.1f}"
              f" mm, 95th percentile of |error| {1000 * m['p95_abs_error_m']:.1f} mm, max "
              f"{1000 * m['max_abs_error_m']:.1f} mm; {100 * m['share_within_tolerance']:.1f} % "
              f"within {1000 * m['tolerance_m']:.0f} mm."]
    cl = f.get("closed_loop")
    if cl is not None:
        lines += ["", "## closed-loop safety", "",
                  f"Selected model: {cl['selected_model']} (stated error {cl['error']:.3f}). "
                  "measured = largest dynamic impact energy of the run; raw = largest energy "
                  "ever stored in a tyre (static load included).", "",
                  "| run | outcome | threshold (J) | measured (J) | raw (J) | impacts | "
                  "exceeds |", "|---|---|---|---|---|---|---|"]
        for r in cl["runs"]:
            lines.append(f"| {r['key']} | {r['outcome']} | {r['threshold_j']:g} | "
                         f"{r['measured_j']:.3f} | {r['max_wheel_energy_j']:.3f} | "
                         f"{r['impacts']} | {'YES' if r['exceeds'] else 'no'} |")
        lines += ["", "Runs exceeding threshold x (1 + error): "
                  + (", ".join(cl["violations"]) if cl["violations"] else "none") + "."]
    lines += _terrain_summary(f.get("terrain") or {})
    lines += ["", "## plots", ""] + [f"- `{k}`: {v}" for k, v in PLOTS.items()]
    out_path.write_text("\n".join(lines) + "\n", encoding="utf-8")


def _terrain_line(name: str, s: Mapping[str, float]) -> str:
    if not s or not s.get("n"):
        return f"| {name} | 0 | | | | | | |"
    return (f"| {name} | {s['n']} | {s['median']:.3f} | {s['min']:.3f} | {s['p5']:.3f} | "
            f"{s['p95']:.3f} | {s['max']:.3f} | {100 * s['conservative_share']:.1f} % |")


def _terrain_summary(terrain: Mapping[str, Any]) -> list[str]:
    """The summary's terrain section: one table of measured / predicted per feature."""
    if not terrain:
        return []
    lines = ["", "## terrain features (measured / predicted, the paper's model)", "",
             "Impacts: the detector's terrain impacts (a pothole's far rim, a rock's flank), "
             "against r with the impact's H (its height above the wheel's lowest point), the "
             "feature's H (a pothole's depth, a rock's height) and the mapped H. Wheels: each "
             "tyre's largest dynamic energy over the terrain against r with the feature's H "
             "(a slope, rough ground: the largest true H along its track) and the mapped H.",
             "", "| feature, rows | N | median | min | p5 | p95 | max | conservative |",
             "|---|---|---|---|---|---|---|---|"]
    for feature, f in terrain.items():
        lines.append(_terrain_line(f"{feature}, impacts, impact's H", f["impact_h"]))
        if "feature_h" in f:
            lines.append(_terrain_line(f"{feature}, impacts, feature's H", f["feature_h"]))
        lines.append(_terrain_line(f"{feature}, impacts, mapped H", f["mapped_h"]))
        lines.append(_terrain_line(f"{feature}, wheels", f["wheels"]))
        lines.append(_terrain_line(f"{feature}, wheels, mapped H", f["wheels_mapped_h"]))
    lines += ["", "| feature | cases | impacts | impact H (m): median [min, max] | largest "
              "wheel energy (J) | lowest speed / commanded |", "|---|---|---|---|---|---|"]
    for feature, f in terrain.items():
        ih = f["impact_height_m"]
        h = f"{ih['median']:.3f} [{ih['min']:.3f}, {ih['max']:.3f}]" if ih else "-"
        lines.append(f"| {feature} | {f['cases']} | {f['impacts']} | {h} | "
                     f"{f['max_wheel_j']:.3f} | {f['min_speed_ratio']:.3f} |")
    return lines
