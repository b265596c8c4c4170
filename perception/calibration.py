"""Temperature calibration of the reported probabilities (Guo et al. 2017; paper §4.3.5).

Temperature scaling divides the *logits* of a prediction by ``T``. An evidential prediction's
logits are taken as ``log p̂`` of its expected probabilities ``p̂ = (ê + 1) / (Σ ê + K)`` (ê the
discounted evidence), so the calibrated probability is

    p_T = softmax(log p̂ / T)

``T > 1`` softens over-confident predictions, ``T < 1`` sharpens timid ones, ``T = 1`` is the
identity. One scalar, fitted once by NLL on held-out data and stored with the checkpoint; the
perceiver applies it to the per-pixel probabilities it reports. The fused BPAs are not tempered,
so the map's ignorance and conflict keep their evidential meaning.

(Dividing the evidence instead, ``ê / T``, is not temperature scaling: on the paper's §4.1
protocol it has no interior optimum and drives T to the search bound.)
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
from scipy.optimize import minimize_scalar

T_BOUNDS = (1e-3, 1e3)


def _check(temperature: float) -> float:
    if not (np.isfinite(temperature) and temperature > 0):
        raise ValueError(f"temperature must be a positive number, got {temperature}")
    return float(temperature)


def tempered_probability(evidence, temperature: float):
    """``softmax(log p̂ / T)`` for evidence ``(..., K)`` (numpy or torch, same type out)."""
    t = _check(temperature)
    try:
        import torch

        if isinstance(evidence, torch.Tensor):
            k = evidence.shape[-1]
            log_p = torch.log(evidence + 1) - torch.log(evidence.sum(-1, keepdim=True) + k)
            return torch.softmax(log_p / t, -1)
    except ImportError:  # pragma: no cover - torch is a dependency
        pass
    e = np.asarray(evidence, dtype=np.float64)
    k = e.shape[-1]
    z = (np.log1p(e) - np.log(e.sum(-1, keepdims=True) + k)) / t
    z -= z.max(-1, keepdims=True)
    p = np.exp(z)
    return (p / p.sum(-1, keepdims=True)).astype(np.result_type(evidence, np.float32))


def _log_p(evidence: np.ndarray) -> np.ndarray:
    return np.log1p(evidence) - np.log(evidence.sum(1, keepdims=True) + evidence.shape[1])


def _nll(log_p: np.ndarray, labels: np.ndarray, t: float) -> float:
    z = log_p / t
    m = z.max(1, keepdims=True)
    lse = m[:, 0] + np.log(np.exp(z - m).sum(1))
    return float((lse - z[np.arange(len(labels)), labels]).mean())


def fit_temperature(
    evidence: npt.ArrayLike,
    labels: npt.ArrayLike,
    ignore_index: tuple[int, ...] = (-1, 255),
    max_samples: int = 2_000_000,
    seed: int = 0,
) -> float:
    """The ``T`` minimising the NLL of ``softmax(log p̂ / T)`` on held-out ``(evidence (..., K), labels (...))``.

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
    log_p = _log_p(e)
    res = minimize_scalar(
        lambda log_t: _nll(log_p, y, float(np.exp(log_t))),
        bounds=tuple(np.log(T_BOUNDS)),
        method="bounded",
        options={"xatol": 1e-5},
    )
    return float(np.exp(res.x))
