"""Lambda-Field path statistics over an ordered list of cells (pure numpy).

The cells ``c_0 .. c_{n-1}`` are those a path crosses, in the order it first enters them, with
intensities ``lambda_i`` [1/m^2] and cell area ``da`` [m^2]. Hazardous events are a Poisson
process of density ``lambda`` over the swept area, so (paper, eq:P_coll_Discrete, eq:Ki,
eq:E_risk):

- ``P(coll) = 1 - exp(-da sum_i lambda_i)``;
- ``K_i = exp(-da sum_{j<i} lambda_j) (1 - exp(-da lambda_i))``, the probability that the FIRST
  hazardous event happens in cell ``i`` (``sum_i K_i = P(coll)``);
- ``E[r] = sum_i K_i r_i``, the expected energy of the first event (no event: energy 0).

CVaR (the paper's future work), defined here precisely: let ``X`` be the wheel energy of the first
hazardous event along the path, the discrete random variable that takes the value ``r_i`` with
probability ``K_i`` and the value 0 ("no event") with probability ``1 - sum_i K_i``. Then
``CVaR_alpha(X)`` is the mean of the worst ``(1 - alpha)`` fraction of its distribution (upper
tail, Rockafellar-Uryasev): ``CVaR_alpha = min_t t + E[(X - t)^+] / (1 - alpha)``, computed by
sorting the atoms by energy, highest first, and averaging the top probability mass
``1 - alpha`` (the last atom taken fractionally). ``alpha = 0`` gives ``E[X] = E[r]``; as
``alpha -> 1`` it tends to the largest energy with positive probability. It always satisfies
``E[r] <= CVaR_alpha <= max_i r_i``.
"""

from __future__ import annotations

from typing import Any

import numpy as np


def _lambdas(lambdas: Any) -> np.ndarray:
    lam = np.asarray(lambdas, dtype=float).reshape(-1)
    if lam.size and (not np.all(np.isfinite(lam)) or np.any(lam < 0)):
        raise ValueError("lambdas must be finite and >= 0")
    return lam


def collision_probability(lambdas: Any, cell_area_m2: float) -> float:
    """``P = 1 - exp(-da sum lambda)`` over the given cells (any order); in [0, 1].

    Raises:
        ValueError: on negative or non-finite intensities, or ``cell_area_m2 <= 0``.
    """
    if not cell_area_m2 > 0:
        raise ValueError("cell_area_m2 must be > 0")
    lam = _lambdas(lambdas)
    return float(-np.expm1(-cell_area_m2 * lam.sum()))


def k_weights(lambdas_ordered: Any, cell_area_m2: float) -> np.ndarray:
    """``K_i`` (first-event probabilities) for cells in path order; shape ``(n,)``.

    Raises:
        ValueError: on negative or non-finite intensities, or ``cell_area_m2 <= 0``.
    """
    if not cell_area_m2 > 0:
        raise ValueError("cell_area_m2 must be > 0")
    lam = _lambdas(lambdas_ordered)
    mu = cell_area_m2 * lam
    before = np.cumsum(mu) - mu  # sum_{j<i}
    return np.exp(-before) * -np.expm1(-mu)


def expected_risk_j(lambdas_ordered: Any, risks_j: Any, cell_area_m2: float) -> float:
    """``E[r] = sum_i K_i r_i`` [J]; ``risks_j`` has one energy per cell (same order, >= 0).

    Raises:
        ValueError: on mismatched lengths, negative / non-finite risks or intensities.
    """
    k = k_weights(lambdas_ordered, cell_area_m2)
    r = _risks(risks_j, k.size)
    return float(np.dot(k, r))


def _risks(risks_j: Any, n: int) -> np.ndarray:
    r = np.asarray(risks_j, dtype=float).reshape(-1)
    if r.size != n:
        raise ValueError(f"risks_j has {r.size} values for {n} cells")
    if r.size and (not np.all(np.isfinite(r)) or np.any(r < 0)):
        raise ValueError("risks_j must be finite and >= 0")
    return r


def cvar_of_atoms(values: Any, probabilities: Any, alpha: float) -> float:
    """Upper-tail CVaR_alpha of a discrete distribution given by its atoms.

    Args:
        values: atom values (any real numbers), shape ``(n,)``.
        probabilities: their probabilities (>= 0, summing to <= 1); the missing mass
            ``1 - sum`` is an atom at value 0 (the "no event" outcome).
        alpha: confidence level in [0, 1).

    Returns:
        the mean of the top ``1 - alpha`` probability mass.

    Raises:
        ValueError: on ``alpha`` outside [0, 1), mismatched shapes or bad probabilities.
    """
    if not 0.0 <= alpha < 1.0:
        raise ValueError(f"alpha must be in [0, 1), got {alpha!r}")
    x = np.asarray(values, dtype=float).reshape(-1)
    p = np.asarray(probabilities, dtype=float).reshape(-1)
    if x.size != p.size:
        raise ValueError("values and probabilities differ in length")
    if p.size and (np.any(p < 0) or not np.all(np.isfinite(p)) or p.sum() > 1.0 + 1e-9):
        raise ValueError("probabilities must be >= 0 and sum to <= 1")
    rest = max(0.0, 1.0 - float(p.sum()))
    x = np.append(x, 0.0)
    p = np.append(p, rest)
    order = np.argsort(-x, kind="stable")
    x, p = x[order], p[order]
    tail = 1.0 - alpha
    cum = np.minimum(np.cumsum(p), tail)
    taken = np.diff(cum, prepend=0.0)
    return float(np.dot(taken, x) / tail)


def cvar_j(lambdas_ordered: Any, risks_j: Any, cell_area_m2: float, alpha: float) -> float:
    """CVaR_alpha [J] of the first-event wheel energy along a path (see the module docstring).

    Raises:
        ValueError: as :func:`expected_risk_j` and :func:`cvar_of_atoms`.
    """
    k = k_weights(lambdas_ordered, cell_area_m2)
    r = _risks(risks_j, k.size)
    return cvar_of_atoms(r, k, alpha)
