"""Statistics and model fits over measured wheel impacts (pure numpy).

Definitions (per impact i, from the CSV columns):

- ratio_i = measured_j / predicted_j (the paper's r with the true H and the measured contact
  speed); the paper's model is *conservative* for impact i when ratio_i <= 1.
- effective mass m_i = measured_j / (1/2 v_i^2 cos^2 Psi_i), Psi the paper's angle for the true
  H: the mass that, put on the spring in the paper's formula, reproduces the measurement
  (the paper puts the whole 50 kg there, so ratio_i = m_i / 50 kg).
- **Fitted model** (selectable, :func:`fit_effective_mass`): the paper's formula with one
  effective mass ``m_fit`` = the ``quantile`` (default 95 %) of the m_i over all impacts, so
  the model stays conservative for that share of the impacts while being much less pessimistic
  than the whole mass. Its *stated error* ``e`` = the 99th percentile of
  (measured / fitted) - 1, floored at 0: 99 % of the impacts measure at most (1 + e) times the
  fitted prediction. The same definition gives the paper's model its error.
- **Descriptive model** (:func:`fit_cos2_mass`): per axle, m_i = a + b cos^2 Psi by least
  squares (the effective mass grows with the horizontal share of the impact direction; a car
  meeting a wall square on puts about half its mass on each front wheel).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np

#: Quantile of the effective masses used as the fitted model's mass.
FIT_QUANTILE = 0.95
#: Quantile of measured / fitted used as a model's stated error.
ERROR_QUANTILE = 0.99


def column(rows: Iterable[Mapping[str, Any]], name: str) -> np.ndarray:
    """Float column (NaN for empty / missing / unparsable cells) of CSV-like rows."""
    out = []
    for r in rows:
        v = r.get(name, "")
        try:
            out.append(float(v))
        except (TypeError, ValueError):
            out.append(math.nan)
    return np.asarray(out, dtype=float)


def cos2_psi(height_m: np.ndarray, wheel_radius_m: float) -> np.ndarray:
    """cos^2 of the paper's Psi = arcsin((R - min(H, R)) / R), H clipped at 0."""
    h = np.clip(np.asarray(height_m, float), 0.0, wheel_radius_m)
    s = (wheel_radius_m - h) / wheel_radius_m
    return 1.0 - s * s


def effective_mass_kg(measured_j: np.ndarray, speed_mps: np.ndarray, height_m: np.ndarray,
                      wheel_radius_m: float) -> np.ndarray:
    """m_i = measured / (1/2 v^2 cos^2 Psi) (kg); NaN where the denominator is 0."""
    den = 0.5 * np.asarray(speed_mps, float) ** 2 * cos2_psi(height_m, wheel_radius_m)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(den > 0, np.asarray(measured_j, float) / den, np.nan)


@dataclasses.dataclass(frozen=True)
class RatioStats:
    """Distribution of measured / predicted over the impacts with a positive prediction."""

    n: int
    median: float
    p5: float
    p95: float
    max: float
    conservative_share: float  # share with measured <= predicted

    def as_dict(self) -> dict[str, float]:
        return dataclasses.asdict(self)


def ratio_stats(measured_j: np.ndarray, predicted_j: np.ndarray) -> RatioStats:
    """:class:`RatioStats` of measured / predicted (impacts with predicted <= 0 or NaN values
    are left out; all NaN when none remain)."""
    m = np.asarray(measured_j, float)
    p = np.asarray(predicted_j, float)
    ok = np.isfinite(m) & np.isfinite(p) & (p > 0)
    if not ok.any():
        return RatioStats(0, math.nan, math.nan, math.nan, math.nan, math.nan)
    r = m[ok] / p[ok]
    return RatioStats(int(ok.sum()), float(np.median(r)), float(np.percentile(r, 5)),
                      float(np.percentile(r, 95)), float(r.max()), float(np.mean(r <= 1.0)))


def stated_error(measured_j: np.ndarray, predicted_j: np.ndarray,
                 quantile: float = ERROR_QUANTILE) -> float:
    """A model's stated error: quantile of measured / predicted minus 1, floored at 0."""
    m = np.asarray(measured_j, float)
    p = np.asarray(predicted_j, float)
    ok = np.isfinite(m) & np.isfinite(p) & (p > 0)
    if not ok.any():
        return math.nan
    return max(0.0, float(np.quantile(m[ok] / p[ok], quantile)) - 1.0)


@dataclasses.dataclass(frozen=True)
class MassFit:
    """The fitted single-effective-mass model (see the module docstring)."""

    mass_kg: float
    error: float
    quantile: float
    n: int
    conservative_share: float
    median_mass_kg: float
    per_axle_median_kg: dict[str, float]
    per_axle_quantile_kg: dict[str, float]

    def as_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def fit_effective_mass(rows: list[Mapping[str, Any]], wheel_radius_m: float,
                       quantile: float = FIT_QUANTILE) -> MassFit:
    """Fit :class:`MassFit` to impact rows (columns measured_j, speed_mps, height_m, axle).

    Raises:
        ValueError: no impact with a positive paper prediction.
    """
    m = effective_mass_kg(column(rows, "measured_j"), column(rows, "speed_mps"),
                          column(rows, "height_m"), wheel_radius_m)
    ok = np.isfinite(m)
    if not ok.any():
        raise ValueError("no impacts with a positive prediction to fit")
    mass = float(np.quantile(m[ok], quantile))
    axles = np.array([str(r.get("axle", "")) for r in rows])
    med, qua = {}, {}
    for axle in ("front", "rear"):
        sel = ok & (axles == axle)
        if sel.any():
            med[axle] = float(np.median(m[sel]))
            qua[axle] = float(np.quantile(m[sel], quantile))
    ratio = m[ok] / mass
    err = max(0.0, float(np.quantile(ratio, ERROR_QUANTILE)) - 1.0)
    return MassFit(mass, err, quantile, int(ok.sum()), float(np.mean(ratio <= 1.0)),
                   float(np.median(m[ok])), med, qua)


def fitted_energy_j(speed_mps: np.ndarray, height_m: np.ndarray, mass_kg: float,
                    wheel_radius_m: float) -> np.ndarray:
    """The fitted model's r = 1/2 m_fit v^2 cos^2 Psi (J)."""
    return 0.5 * mass_kg * np.asarray(speed_mps, float) ** 2 * cos2_psi(height_m, wheel_radius_m)


@dataclasses.dataclass(frozen=True)
class Cos2Fit:
    """Per-axle least-squares m_eff = a + b cos^2 Psi, with the RMS relative error of the
    energies it predicts."""

    a_kg: float
    b_kg: float
    n: int
    rms_relative_error: float


def fit_cos2_mass(rows: list[Mapping[str, Any]], wheel_radius_m: float,
                  axle: str) -> Cos2Fit | None:
    """:class:`Cos2Fit` for one axle over the rows of that axle (None with fewer than 3)."""
    sel_rows = [r for r in rows if str(r.get("axle", "")) == axle]
    h = column(sel_rows, "height_m")
    m = effective_mass_kg(column(sel_rows, "measured_j"), column(sel_rows, "speed_mps"), h,
                          wheel_radius_m)
    c = cos2_psi(h, wheel_radius_m)
    ok = np.isfinite(m) & (m > 0)
    if ok.sum() < 3:
        return None
    design = np.column_stack([np.ones(ok.sum()), c[ok]])
    (a, b), *_ = np.linalg.lstsq(design, m[ok], rcond=None)
    pred = a + b * c[ok]
    rel = (m[ok] - pred) / np.maximum(pred, 1e-9)
    return Cos2Fit(float(a), float(b), int(ok.sum()), float(np.sqrt(np.mean(rel * rel))))


def wheel_order(rows: list[Mapping[str, Any]]) -> list[str]:
    """Per row: ``first`` if its wheel was the first of its axle to hit the face in its case,
    ``second`` for the other wheel of the axle, ``repeat`` for a wheel's later impacts (a car
    bouncing back from a step it cannot climb). Ties (straight approach) count as first."""
    first_t: dict[tuple[str, str], float] = {}
    for r in rows:
        key = (str(r["case_id"]), str(r["axle"]))
        first_t[key] = min(first_t.get(key, math.inf), float(r["time_s"]))
    order = [""] * len(rows)
    seen_wheel: set[tuple[str, str]] = set()
    for i in sorted(range(len(rows)), key=lambda i: float(rows[i]["time_s"])):
        r = rows[i]
        wkey = (str(r["case_id"]), str(r["wheel"]))
        if wkey in seen_wheel:
            order[i] = "repeat"
            continue
        seen_wheel.add(wkey)
        key = (str(r["case_id"]), str(r["axle"]))
        order[i] = "first" if float(r["time_s"]) - first_t[key] < 0.005 else "second"
    return order
