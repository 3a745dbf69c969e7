"""Figures like the paper's, drawn from a run's MCAP log alone.

- ``path_lambda.png`` (paper Fig. 3 / top of Fig. 2): the driven path and the reference path over
  the Lambda-Field (a mosaic of every ``/map/lambda`` grid in the log, latest value per cell),
  with the static obstacles of ``/scene`` outlined and the routes the controller followed
  (``/route``, when it logged its own: a searched route each time it changed).
- ``timeseries.png`` (bottom of Fig. 2): speed (measured and commanded), predicted risk of the
  executed plan (the shield's fallbacks marked) and measured wheel energy over time, with the
  time any wheel spends on each obstacle shaded.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # headless: never needs a display
import matplotlib.pyplot as plt
import numpy as np
from scipy.spatial import ConvexHull, QhullError

from testbed.errors import LogError
from testbed.logs.reader import LogContents, read_log

GROUND_NAMES = ("", "ground")


def lambda_mosaic(log: LogContents, topic: str = "/map/lambda"):
    """Stitch every grid message of ``topic`` into one world-aligned array.

    Returns ``(values (ny, nx) with NaN where never mapped, origin_xy, resolution_m)`` or None
    when the log has no grid. Later messages overwrite earlier ones cell by cell.
    """
    grids = log.topic(topic)
    if not grids:
        return None
    res = grids[0].data.cell_size.x
    boxes = []
    for m in grids:
        g = m.data
        ny = len(g.data) // g.row_stride
        boxes.append((g.pose.position.x, g.pose.position.y, g.column_count, ny))
    x0 = min(b[0] for b in boxes)
    y0 = min(b[1] for b in boxes)
    x1 = max(b[0] + b[2] * res for b in boxes)
    y1 = max(b[1] + b[3] * res for b in boxes)
    nx = round((x1 - x0) / res)
    ny = round((y1 - y0) / res)
    mosaic = np.full((ny, nx), np.nan, dtype=np.float32)
    for m, (gx, gy, gnx, gny) in zip(grids, boxes, strict=True):
        vals = np.frombuffer(m.data.data, dtype=np.float32).reshape(gny, gnx)
        ix = round((gx - x0) / res)
        iy = round((gy - y0) / res)
        mosaic[iy : iy + gny, ix : ix + gnx] = vals
    return mosaic, (x0, y0), res


def _obstacle_outlines(log: LogContents):
    outlines = []
    for msg in log.topic("/scene"):
        for entity in msg.data.entities:
            for tri in entity.triangles:
                pts = np.array([(p.x, p.y) for p in tri.points])
                if entity.id == "ground" or len(pts) < 3:
                    continue
                try:
                    hull = ConvexHull(pts)
                except QhullError:
                    continue
                outlines.append((entity.id, pts[hull.vertices]))
    return outlines


def obstacle_intervals(log: LogContents) -> dict[str, list[tuple[float, float]]]:
    """Time intervals during which at least one wheel touches each non-ground object."""
    spans: dict[str, list[tuple[float, float]]] = {}
    open_since: dict[str, float] = {}
    last_t = 0.0
    for msg in log.topic("/wheels/contact"):
        t = msg.time_s
        touching = {w["touching"] for w in msg.data["wheels"].values()} - set(GROUND_NAMES)
        for name in touching:
            open_since.setdefault(name, t)
        for name in list(open_since):
            if name not in touching:
                spans.setdefault(name, []).append((open_since.pop(name), t))
        last_t = t
    for name, t0 in open_since.items():
        spans.setdefault(name, []).append((t0, last_t))
    return spans


def plot_log(log_path: str | Path, out_dir: str | Path) -> list[Path]:
    """Write the figures of one log into ``out_dir``; returns the PNG paths.

    Raises:
        LogError: unreadable log, or a log without vehicle states.
    """
    log = read_log(log_path)
    states = log.topic("/vehicle/state")
    if not states:
        raise LogError(f"{log_path}: no /vehicle/state messages to plot")
    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise LogError(f"cannot create output directory {out}: {exc.strerror}") from None
    stem = Path(log_path).stem
    meta = log.metadata_json("run")
    title = f"{meta.get('scenario', stem)}  threshold {meta.get('risk_threshold_j', '?')} J"
    xy = np.array([(m.data["x_m"], m.data["y_m"]) for m in states])
    written = []

    fig, ax = plt.subplots(figsize=(11, 5.5))
    mosaic = lambda_mosaic(log)
    if mosaic is not None:
        values, (x0, y0), res = mosaic
        shown = np.ma.masked_invalid(np.log10(1.0 + values))
        ny, nx = values.shape
        im = ax.imshow(shown, origin="lower", extent=(x0, x0 + nx * res, y0, y0 + ny * res),
                       cmap="magma", interpolation="nearest")
        fig.colorbar(im, ax=ax, label="log10(1 + lambda [1/m^2])", shrink=0.8)
    for name, poly in _obstacle_outlines(log):
        closed = np.vstack([poly, poly[:1]])
        ax.plot(closed[:, 0], closed[:, 1], color="tab:cyan", lw=0.8, ls="--")
        del name
    ref = meta.get("reference_path_xy")
    if ref:
        ref = np.asarray(ref, dtype=float)
        ax.plot(ref[:, 0], ref[:, 1], color="tab:green", ls="--", lw=1.5, label="reference")
    routes = [np.array([(p.position.x, p.position.y) for p in m.data.poses])
              for m in log.topic("/route")[1:]]  # the first is the scenario's reference
    for k, route in enumerate(routes):
        ax.plot(route[:, 0], route[:, 1], color="tab:orange", lw=0.8, alpha=0.35,
                label="searched routes (each change)" if k == 0 else None)
    ax.plot(xy[:, 0], xy[:, 1], color="tab:blue", lw=2.0, label="driven path (rear axle)")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_aspect("equal")
    ax.set_title(title)
    ax.legend(loc="upper left")
    path = out / f"{stem}-path_lambda.png"
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)
    written.append(path)

    fig, axes = plt.subplots(3, 1, figsize=(10, 7.5), sharex=True)
    t_state = np.array([m.time_s for m in states])
    axes[0].plot(t_state, [m.data["speed_mps"] for m in states], color="tab:purple",
                 label="measured")
    axes[0].set_ylabel("speed [m/s]")
    controls = log.topic("/control")
    if controls:
        t_ctl = [m.time_s for m in controls]
        axes[0].step(t_ctl, [m.data["speed_cmd_mps"] for m in controls], where="post",
                     color="tab:blue", lw=0.8, label="commanded")
        axes[0].legend(loc="upper right")
        risk = [m.data.get("predicted_risk_j") or 0.0 for m in controls]
        axes[1].step(t_ctl, risk, where="post", color="tab:red",
                     label="predicted E[r] of executed plan")
        # the shield's fallbacks ("shield": "fallback", "fallback": "name: reason")
        fell = [(t, r) for t, r, m in zip(t_ctl, risk, controls, strict=True)
                if m.data.get("shield") == "fallback" or m.data.get("fallback")]
        if fell:
            axes[1].plot(*zip(*fell, strict=True), "x", color="tab:orange", ms=5,
                         label=f"shield fallback ({len(fell)})")
        thr = controls[0].data["risk_threshold_j"]
        axes[1].axhline(thr, color="k", ls=":", lw=1, label=f"threshold {thr:g} J")
        axes[1].legend(loc="upper right")
    axes[1].set_ylabel("risk [J]")
    wheels = log.topic("/wheels/contact")
    if wheels:
        t_w = np.array([m.time_s for m in wheels])
        names = sorted(wheels[0].data["wheels"])
        for name in names:
            axes[2].plot(t_w, [m.data["wheels"][name]["energy_j"] for m in wheels], lw=0.8,
                         label=name)
        axes[2].legend(loc="upper right", ncol=len(names))
    axes[2].set_ylabel("tyre energy [J]")
    axes[2].set_xlabel("simulation time [s]")
    for spans in obstacle_intervals(log).values():
        for t0, t1 in spans:
            for a in axes:
                a.axvspan(t0, t1, color="0.6", alpha=0.3, lw=0)
    axes[0].set_title(title + "  (grey: a wheel on an obstacle)")
    path = out / f"{stem}-timeseries.png"
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)
    written.append(path)
    return written
