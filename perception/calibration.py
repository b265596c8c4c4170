"""Temperature calibration of (discounted) evidence, fitted by NLL on held-out data.

The temperature divides the discounted evidence: ``ê_T = ê / T``, so the calibrated probability is
``p_T = (ê/T + 1) / (Σ ê/T + K)``. ``T > 1`` weakens overconfident evidence, ``T < 1`` strengthens
timid evidence. One scalar, fitted once on a held-out split and stored with the checkpoint; the
perceiver applies it to the per-pixel probabilities it reports (the fused BPAs keep their strength).
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
from scipy.optimize import minimize_scalar

T_BOUNDS = (1e-4, 1e4)


def apply_temperature(evidence: npt.ArrayLike, temperature: float) -> np.ndarray:
    """``ê / T`` for evidence ``(..., K)`` (numpy or torch)."""
    if not (np.isfinite(temperature) and temperature > 0):
        raise ValueError(f"temperature must be a positive number, got {temperature}")
    return evidence / temperature


def _nll(evidence: np.ndarray, labels: np.ndarray, t: float) -> float:
    e = evidence / t
    s = e.sum(1) + e.shape[1]
    p = (e[np.arange(len(labels)), labels] + 1) / s
    return float(-np.log(np.maximum(p, 1e-12)).mean())


def fit_temperature(
    evidence: npt.ArrayLike,
    labels: npt.ArrayLike,
    ignore_index: tuple[int, ...] = (-1, 255),
    max_samples: int = 2_000_000,
    seed: int = 0,
) -> float:
    """The temperature ``T`` minimising the NLL of ``p_T`` on held-out ``(evidence (..., K), labels (...))``.

    Searches ``log T`` within :data:`T_BOUNDS` (bounded Brent); uses at most ``max_samples``
    randomly chosen samples.
    """
    e = np.asarray(evidence, dtype=np.float64)
    e = e.reshape(-1, e.shape[-1])
    y = np.asarray(labels).reshape(-1).astype(np.int64)
    keep = ~np.isin(y, ignore_index)
    e, y = e[keep], y[keep]
    if len(y) == 0:
        raise ValueError("no labelled samples to fit a temperature on")
    if len(y) > max_samples:
        idx = np.random.default_rng(seed).choice(len(y), max_samples, replace=False)
        e, y = e[idx], y[idx]
    res = minimize_scalar(
        lambda log_t: _nll(e, y, float(np.exp(log_t))),
        bounds=tuple(np.log(T_BOUNDS)),
        method="bounded",
        options={"xatol": 1e-5},
    )
    return float(np.exp(res.x))
