"""Temporal consistency metrics (paper §4.9, Table 5) and the statistics of repeated runs (Table 4).

Temporal metrics work on *tracks*: the same surface point observed in T consecutive frames,
``(P, T)`` arrays (NaN / −1 where a point is not visible in a frame), built by reprojecting
correspondences with depth and poses.

- ``temporal_ece``: the ECE of the per-frame confidences against per-frame correctness, averaged
  over frames (each frame's ECE over the tracked points), i.e. calibration measured along time.
- ``alpha_variance``: mean over tracks of the variance of α along the track (a stable trust map
  gives the same surface the same α from frame to frame).
- ``jitter_index``: the fraction of consecutive visible pairs along tracks whose predicted label
  changes (a flip rate).
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from .metrics import expected_calibration_error


def temporal_ece(probs: npt.ArrayLike, labels: npt.ArrayLike, n_bins: int = 15) -> float:
    """Mean over frames of the ECE of tracked points: ``probs (P, T, K)`` (NaN rows = unseen),
    ``labels (P,)`` ground truth of each track."""
    p = np.asarray(probs, dtype=np.float64)
    y = np.asarray(labels)
    eces = []
    for t in range(p.shape[1]):
        seen = np.isfinite(p[:, t]).all(axis=1)
        if seen.any():
            eces.append(expected_calibration_error(p[seen, t], y[seen], n_bins))
    return float(np.mean(eces)) if eces else float("nan")


def alpha_variance(alpha: npt.ArrayLike) -> float:
    """Mean over tracks with ≥ 2 observations of the (population) variance of α ``(P, T)``."""
    a = np.asarray(alpha, dtype=np.float64)
    n = np.isfinite(a).sum(axis=1)
    keep = n >= 2
    if not keep.any():
        return float("nan")
    return float(np.nanvar(a[keep], axis=1).mean())


def jitter_index(pred: npt.ArrayLike) -> float:
    """Fraction of consecutive visible observations whose label differs: ``pred (P, T)`` (−1 unseen)."""
    y = np.asarray(pred)
    a, b = y[:, :-1], y[:, 1:]
    both = (a >= 0) & (b >= 0)
    return float((a[both] != b[both]).mean()) if both.any() else float("nan")


def paired_comparison(baseline: npt.ArrayLike, method: npt.ArrayLike) -> dict[str, float]:
    """Mean ± std of each, the paired t-test and Cohen's d (of the paired differences) over seeds.

    Args:
        baseline, method: one value per seed ``(S,)``, paired by seed.

    Returns:
        ``mean_*``, ``std_*`` (sample std, ddof = 1), ``t``, ``p_value`` (two-sided, scipy),
        ``cohens_d = mean(diff) / std(diff)``.
    """
    from scipy import stats

    a, b = np.asarray(baseline, dtype=np.float64), np.asarray(method, dtype=np.float64)
    if a.shape != b.shape or a.ndim != 1 or len(a) < 2:
        raise ValueError(
            f"need two paired 1-D samples of at least 2 seeds, got {a.shape} and {b.shape}"
        )
    diff = b - a
    res = stats.ttest_rel(b, a)
    sd = diff.std(ddof=1)
    return {
        "mean_baseline": float(a.mean()), "std_baseline": float(a.std(ddof=1)),
        "mean_method": float(b.mean()), "std_method": float(b.std(ddof=1)),
        "t": float(res.statistic), "p_value": float(res.pvalue),
        "cohens_d": float(diff.mean() / sd) if sd > 0 else float("nan"),
    }  # fmt: skip
