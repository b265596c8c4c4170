"""The recursive update of paper §3.5 and its empirical convergence (Figure 2 in kind).

``m_{t+1} = α_t · m_t + (1 − α_t) · DS_t`` with ``DS_t = m_t ⊕ o_t`` (Dempster's rule of the
state with the new observation). Unlike the additive Dempster map this update depends on the
order of the observations; it is offered for the experiment, not as the map's fusion rule.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
from scipy.optimize import curve_fit

from . import ds


def recursive_update(
    m: npt.ArrayLike, obs: npt.ArrayLike, alpha: npt.ArrayLike | float
) -> np.ndarray:
    """One step of §3.5 for BPAs ``(..., K+1)``; ``alpha`` ``(...)`` or a scalar in ``[0, 1]``."""
    m = np.asarray(m, dtype=np.float64)
    fused, _ = ds.dempster_combine(m, np.asarray(obs, dtype=np.float64))
    a = np.asarray(alpha, dtype=np.float64)
    a = a[..., None] if a.ndim else a
    return a * m + (1 - a) * fused


def convergence_curve(
    n_voxels: int = 2000,
    steps: int = 40,
    num_classes: int = 4,
    alpha: float = 0.5,
    noise_fraction: float = 0.3,
    seed: int = 0,
) -> dict:
    """Calibration error ``E_t = ‖m_t − p‖²`` of the recursive update against ``t``, with the fitted
    bound ``C · exp(−γ t)``.

    Each voxel has a true class; ``p`` is its one-hot distribution (with zero ignorance). Every step
    brings one observation: with probability ``1 − noise_fraction`` evidence for the true class,
    otherwise for a random wrong one (the paper's §4.1 evidence ranges). The state starts vacuous.
    """
    rng = np.random.default_rng(seed)
    k = num_classes
    truth = rng.integers(0, k, n_voxels)
    p = np.zeros((n_voxels, k + 1))
    p[np.arange(n_voxels), truth] = 1.0
    m = np.zeros((n_voxels, k + 1))
    m[:, k] = 1.0
    errors = [float(((m - p) ** 2).sum(1).mean())]
    for _ in range(steps):
        e = rng.uniform(0.5, 1.5, (n_voxels, k))
        noisy = rng.uniform(size=n_voxels) < noise_fraction
        wrong = (truth + rng.integers(1, k, n_voxels)) % k
        hit = np.where(noisy, wrong, truth)
        e[np.arange(n_voxels), hit] = np.where(
            noisy, rng.uniform(3, 5, n_voxels), rng.uniform(4, 6, n_voxels)
        )
        m = recursive_update(m, ds.evidence_to_bpa(e), alpha)
        errors.append(float(((m - p) ** 2).sum(1).mean()))
    t = np.arange(len(errors), dtype=np.float64)
    err = np.asarray(errors)
    (c, gamma, floor), _ = curve_fit(lambda x, c, g, f: c * np.exp(-g * x) + f, t, err, p0=(err[0], 0.1, err[-1]),
                                     maxfev=20_000)  # fmt: skip
    return {"t": t.tolist(), "error": errors, "C": float(c), "gamma": float(gamma), "floor": float(floor),
            "alpha": alpha, "monotone": bool(np.all(np.diff(err) <= 1e-12))}  # fmt: skip
