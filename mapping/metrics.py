"""Calibration, segmentation and α-trust metrics (numpy).

Inputs may carry any leading shape: ``probs (..., K)`` with ``labels (...)`` are flattened to
``(N, K)`` and ``(N,)``. Labels equal to ``ignore_index`` (an int or a sequence of ints; default
``(-1, 255)``) are dropped before anything is computed.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
import numpy.typing as npt

IGNORE_INDEX: tuple[int, ...] = (-1, 255)
Binning = Literal["uniform", "adaptive"]


@dataclass(frozen=True)
class ReliabilityDiagram:
    """Per-bin calibration data.

    Attributes:
        edges: bin edges ``(n_bins + 1,)`` in confidence (uniform: ``0, 1/n, …, 1``; adaptive: the
            confidence quantiles of the data).
        confidence: mean confidence per bin ``(n_bins,)`` (NaN for empty bins).
        accuracy: accuracy per bin ``(n_bins,)`` (NaN for empty bins).
        count: number of samples per bin ``(n_bins,)``.
    """

    edges: npt.NDArray[np.float64]
    confidence: npt.NDArray[np.float64]
    accuracy: npt.NDArray[np.float64]
    count: npt.NDArray[np.int64]

    @property
    def gaps(self) -> npt.NDArray[np.float64]:
        """``|accuracy − confidence|`` per bin ``(n_bins,)`` (NaN for empty bins)."""
        return np.abs(self.accuracy - self.confidence)


def _flatten(
    probs: npt.ArrayLike, labels: npt.ArrayLike, ignore_index: int | Sequence[int] | None
) -> tuple[np.ndarray, np.ndarray]:
    p = np.asarray(probs, dtype=np.float64)
    y = np.asarray(labels)
    if p.ndim < 1 or p.shape[:-1] != y.shape:
        raise ValueError(f"probs (..., K) and labels (...) disagree: {p.shape} vs {y.shape}")
    p = p.reshape(-1, p.shape[-1])
    y = y.reshape(-1).astype(np.int64)
    keep = _keep(y, ignore_index)
    p, y = p[keep], y[keep]
    if y.size and (y.min() < 0 or y.max() >= p.shape[1]):
        raise ValueError(
            f"labels must lie in [0, {p.shape[1]}) or be ignored, got {y.min()}..{y.max()}"
        )
    if not np.isfinite(p).all():
        raise ValueError("probs contain NaN or inf")
    return p, y


def _keep(y: np.ndarray, ignore_index: int | Sequence[int] | None) -> np.ndarray:
    if ignore_index is None:
        return np.ones(y.shape, dtype=bool)
    ignored = [ignore_index] if np.isscalar(ignore_index) else list(ignore_index)
    return ~np.isin(y, ignored)


def reliability_diagram(
    probs: npt.ArrayLike,
    labels: npt.ArrayLike,
    n_bins: int = 15,
    binning: Binning = "uniform",
    ignore_index: int | Sequence[int] | None = IGNORE_INDEX,
) -> ReliabilityDiagram:
    """Bin samples by confidence (max probability) and report accuracy and confidence per bin.

    Uniform bins are ``(i/n, (i+1)/n]`` (confidence 0 falls in the first). Adaptive bins hold equal
    counts: the samples sorted by confidence are split into ``n_bins`` consecutive groups whose sizes
    differ by at most one.

    Args:
        probs: class probabilities ``(..., K)``.
        labels: ground-truth class ids ``(...)``.
        n_bins: number of bins.
        binning: ``"uniform"`` or ``"adaptive"``.
        ignore_index: label value(s) to drop.
    """
    if n_bins < 1:
        raise ValueError(f"n_bins must be >= 1, got {n_bins}")
    p, y = _flatten(probs, labels, ignore_index)
    conf = p.max(axis=1) if p.size else np.zeros(0)
    correct = (p.argmax(axis=1) == y).astype(np.float64) if p.size else np.zeros(0)
    if binning == "uniform":
        edges = np.linspace(0.0, 1.0, n_bins + 1)
        idx = np.clip(np.ceil(conf * n_bins).astype(np.int64) - 1, 0, n_bins - 1)
    elif binning == "adaptive":
        order = np.argsort(conf, kind="stable")
        idx = np.empty(conf.size, dtype=np.int64)
        for b, chunk in enumerate(np.array_split(order, n_bins)):
            idx[chunk] = b
        sorted_conf = conf[order]
        bounds = [c[0] for c in np.array_split(sorted_conf, n_bins) if c.size]
        edges = np.array((bounds or [0.0]) + [sorted_conf[-1] if conf.size else 1.0])
        edges = np.pad(edges, (0, n_bins + 1 - edges.size), mode="edge")
    else:
        raise ValueError(f"binning must be 'uniform' or 'adaptive', got {binning!r}")
    count = np.bincount(idx, minlength=n_bins).astype(np.int64)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean_conf = np.bincount(idx, weights=conf, minlength=n_bins) / count
        mean_acc = np.bincount(idx, weights=correct, minlength=n_bins) / count
    return ReliabilityDiagram(edges, mean_conf, mean_acc, count)


def expected_calibration_error(
    probs: npt.ArrayLike,
    labels: npt.ArrayLike,
    n_bins: int = 15,
    binning: Binning = "uniform",
    ignore_index: int | Sequence[int] | None = IGNORE_INDEX,
) -> float:
    """ECE = ``Σ_b |B_b| / n · |acc(B_b) − conf(B_b)|`` (paper §4.2). 0.0 for no samples.

    Args: as :func:`reliability_diagram`.
    """
    d = reliability_diagram(probs, labels, n_bins, binning, ignore_index)
    n = d.count.sum()
    if n == 0:
        return 0.0
    full = d.count > 0
    return float((d.count[full] * d.gaps[full]).sum() / n)


def maximum_calibration_error(
    probs: npt.ArrayLike,
    labels: npt.ArrayLike,
    n_bins: int = 15,
    binning: Binning = "uniform",
    ignore_index: int | Sequence[int] | None = IGNORE_INDEX,
) -> float:
    """MCE = the largest ``|acc − conf|`` over non-empty bins. 0.0 for no samples."""
    d = reliability_diagram(probs, labels, n_bins, binning, ignore_index)
    full = d.count > 0
    return float(d.gaps[full].max()) if full.any() else 0.0


def brier_score(
    probs: npt.ArrayLike,
    labels: npt.ArrayLike,
    ignore_index: int | Sequence[int] | None = IGNORE_INDEX,
) -> float:
    """Multi-class Brier score: mean over samples of ``Σ_k (p_k − y_k)²`` (range ``[0, 2]``)."""
    p, y = _flatten(probs, labels, ignore_index)
    if y.size == 0:
        return 0.0
    sq = (p**2).sum(axis=1) - 2 * p[np.arange(y.size), y] + 1
    return float(sq.mean())


def negative_log_likelihood(
    probs: npt.ArrayLike,
    labels: npt.ArrayLike,
    ignore_index: int | Sequence[int] | None = IGNORE_INDEX,
    eps: float = 1e-12,
) -> float:
    """Mean ``−log p_y`` (natural log), with ``p_y`` clamped to ``>= eps``."""
    p, y = _flatten(probs, labels, ignore_index)
    if y.size == 0:
        return 0.0
    return float(-np.log(np.maximum(p[np.arange(y.size), y], eps)).mean())


def confusion_matrix(
    pred: npt.ArrayLike,
    labels: npt.ArrayLike,
    num_classes: int,
    ignore_index: int | Sequence[int] | None = IGNORE_INDEX,
) -> npt.NDArray[np.int64]:
    """Confusion counts ``(K, K)``, rows = ground truth, columns = prediction."""
    pr = np.asarray(pred).reshape(-1).astype(np.int64)
    y = np.asarray(labels).reshape(-1).astype(np.int64)
    if pr.shape != y.shape:
        raise ValueError(f"pred and labels disagree: {np.shape(pred)} vs {np.shape(labels)}")
    keep = _keep(y, ignore_index)
    pr, y = pr[keep], y[keep]
    bad = (pr < 0) | (pr >= num_classes) | (y < 0) | (y >= num_classes)
    if bad.any():
        raise ValueError(f"class ids must lie in [0, {num_classes}) (or be ignored in labels)")
    return np.bincount(y * num_classes + pr, minlength=num_classes**2).reshape(
        num_classes, num_classes
    )


def mean_iou(
    pred: npt.ArrayLike,
    labels: npt.ArrayLike,
    num_classes: int,
    ignore_index: int | Sequence[int] | None = IGNORE_INDEX,
    present: Literal["union", "gt"] = "union",
) -> tuple[float, npt.NDArray[np.float64]]:
    """Mean intersection over union ``TP / (TP + FP + FN)``.

    Absent classes: with ``present="union"`` (default) a class counts when it appears in the ground
    truth or in the prediction (otherwise its IoU is NaN and it is left out of the mean); with
    ``present="gt"`` only classes that appear in the ground truth count.

    Args:
        pred: predicted class ids ``(...)``.
        labels: ground-truth ids ``(...)``.
        num_classes: K.

    Returns:
        ``(miou, per_class_iou (K,))``; ``miou`` is NaN when no class counts.
    """
    cm = confusion_matrix(pred, labels, num_classes, ignore_index)
    tp = np.diag(cm).astype(np.float64)
    gt = cm.sum(axis=1)
    union = gt + cm.sum(axis=0) - tp
    counts = gt > 0 if present == "gt" else union > 0
    with np.errstate(invalid="ignore", divide="ignore"):
        iou = np.where(counts, tp / union, np.nan)
    return (float(np.nanmean(iou)) if counts.any() else float("nan")), iou


def accuracy(
    pred: npt.ArrayLike,
    labels: npt.ArrayLike,
    ignore_index: int | Sequence[int] | None = IGNORE_INDEX,
) -> float:
    """Fraction of non-ignored samples whose prediction equals the label (NaN for none)."""
    pr = np.asarray(pred).reshape(-1)
    y = np.asarray(labels).reshape(-1)
    keep = _keep(y, ignore_index)
    return float((pr[keep] == y[keep]).mean()) if keep.any() else float("nan")


def _alpha_and_mask(
    alpha: npt.ArrayLike, noise_mask: npt.ArrayLike
) -> tuple[np.ndarray, np.ndarray]:
    a = np.asarray(alpha, dtype=np.float64).reshape(-1)
    n = np.asarray(noise_mask).astype(bool).reshape(-1)
    if a.shape != n.shape:
        raise ValueError(
            f"alpha and noise_mask disagree: {np.shape(alpha)} vs {np.shape(noise_mask)}"
        )
    return a, n


def alpha_noise_iou(
    alpha: npt.ArrayLike, noise_mask: npt.ArrayLike, threshold: float = 0.5
) -> float:
    """IoU between the pixels α calls noisy (``α < threshold``) and the true noise mask.

    Returns 1.0 when neither α nor the mask marks any pixel noisy (perfect agreement).
    """
    a, n = _alpha_and_mask(alpha, noise_mask)
    low = a < threshold
    union = np.count_nonzero(low | n)
    return 1.0 if union == 0 else float(np.count_nonzero(low & n) / union)


def alpha_noise_correlation(alpha: npt.ArrayLike, noise_mask: npt.ArrayLike) -> float:
    """Pearson correlation of α with the noise indicator N (ideal selective α gives −1).

    NaN when α or the mask is constant.
    """
    a, n = _alpha_and_mask(alpha, noise_mask)
    nf = n.astype(np.float64)
    da, dn = a - a.mean(), nf - nf.mean()
    denom = np.sqrt((da**2).sum() * (dn**2).sum())
    return float((da * dn).sum() / denom) if denom > 0 else float("nan")


def selectivity(alpha: npt.ArrayLike, noise_mask: npt.ArrayLike) -> float:
    """Mean α on clean pixels minus mean α on noisy pixels (ideal: 1). NaN if a region is empty."""
    a, n = _alpha_and_mask(alpha, noise_mask)
    if n.all() or not n.any():
        return float("nan")
    return float(a[~n].mean() - a[n].mean())


def auroc(scores: npt.ArrayLike, positive: npt.ArrayLike) -> float:
    """Area under the ROC curve of ``scores`` for detecting ``positive`` samples (ties count half).

    Computed from ranks (the Mann–Whitney U statistic). NaN when either class is empty.
    """
    from scipy.stats import rankdata

    s = np.asarray(scores, dtype=np.float64).reshape(-1)
    pos = np.asarray(positive).astype(bool).reshape(-1)
    n_pos, n_neg = int(pos.sum()), int((~pos).sum())
    if n_pos == 0 or n_neg == 0:
        return float("nan")
    ranks = rankdata(s)
    return float((ranks[pos].sum() - n_pos * (n_pos + 1) / 2) / (n_pos * n_neg))


# Confidence of a decision against being right (voxel level) ------------------------------------


def binary_ece(confidence: npt.ArrayLike, correct: npt.ArrayLike, n_bins: int = 15) -> float:
    """ECE of a confidence in [0, 1] against being right: ``Σ_b |B_b|/n · |acc_b − conf_b|``,
    uniform bins ``(i/n, (i+1)/n]`` (0 falls in the first). NaN for no samples."""
    d = binary_reliability(confidence, correct, n_bins)
    n = d.count.sum()
    if n == 0:
        return float("nan")
    full = d.count > 0
    return float((d.count[full] * d.gaps[full]).sum() / n)


def binary_reliability(confidence: npt.ArrayLike, correct: npt.ArrayLike,
                       n_bins: int = 15) -> ReliabilityDiagram:  # fmt: skip
    """The reliability diagram of a confidence ``(N,)`` in [0, 1] against ``correct (N,)``
    (uniform bins as :func:`reliability_diagram`)."""
    c = np.clip(np.asarray(confidence, np.float64).reshape(-1), 0.0, 1.0)
    ok = np.asarray(correct, np.float64).reshape(-1)
    if c.shape != ok.shape:
        raise ValueError(f"confidence {c.shape} and correct {ok.shape} disagree")
    idx = np.clip(np.ceil(c * n_bins).astype(np.int64) - 1, 0, n_bins - 1)
    count = np.bincount(idx, minlength=n_bins).astype(np.int64)
    with np.errstate(invalid="ignore", divide="ignore"):
        conf = np.bincount(idx, c, n_bins) / count
        acc = np.bincount(idx, ok, n_bins) / count
    return ReliabilityDiagram(np.linspace(0.0, 1.0, n_bins + 1), conf, acc, count)


def aupr(scores: npt.ArrayLike, positive: npt.ArrayLike) -> float:
    """Area under the precision–recall curve of ``scores`` for ``positive`` samples, as average
    precision ``Σ_t (R_t − R_{t−1}) P_t`` over the distinct score thresholds (tied scores enter
    together). NaN when there is no positive sample."""
    s = np.asarray(scores, dtype=np.float64).reshape(-1)
    pos = np.asarray(positive).astype(bool).reshape(-1)
    n_pos = int(pos.sum())
    if n_pos == 0 or s.size == 0:
        return float("nan")
    order = np.argsort(-s, kind="stable")
    s, pos = s[order], pos[order]
    tp = np.cumsum(pos)
    last = np.r_[np.nonzero(np.diff(s))[0], s.size - 1]  # the end of each run of tied scores
    tp_t, n_t = tp[last].astype(np.float64), (last + 1).astype(np.float64)
    recall = tp_t / n_pos
    precision = tp_t / n_t
    return float(np.sum(np.diff(np.r_[0.0, recall]) * precision))


def risk_coverage(confidence: npt.ArrayLike, correct: npt.ArrayLike
                  ) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:  # fmt: skip
    """The risk–coverage curve: keep the ``j`` most confident samples (``j = 1 … N``); returns
    ``(coverage j/N (N,), accuracy of those j (N,))``. Ties in confidence are kept or dropped
    together: within a run of equal confidences the accuracy is that of the whole run."""
    c = np.asarray(confidence, np.float64).reshape(-1)
    ok = np.asarray(correct, np.float64).reshape(-1)
    if c.shape != ok.shape:
        raise ValueError(f"confidence {c.shape} and correct {ok.shape} disagree")
    n = c.size
    if n == 0:
        return np.zeros(0), np.zeros(0)
    order = np.argsort(-c, kind="stable")
    c, ok = c[order], ok[order]
    hits = np.cumsum(ok)
    last = np.r_[np.nonzero(np.diff(c))[0], n - 1]
    run = np.repeat(np.arange(len(last)), np.diff(np.r_[-1, last]))  # each sample's run
    start = np.r_[0, last[:-1] + 1][run]  # hits before the run, then spread evenly over it
    before = np.where(start > 0, hits[np.maximum(start - 1, 0)], 0.0)
    run_hits = hits[last][run] - before
    run_len = (last[run] - start + 1).astype(np.float64)
    j = np.arange(1, n + 1, dtype=np.float64)
    hits_tied = before + run_hits * (j - start) / run_len
    return j / n, hits_tied / j


def aurc(confidence: npt.ArrayLike, correct: npt.ArrayLike) -> float:
    """Area under the risk–coverage curve: the mean over ``j = 1 … N`` of the error rate of the
    ``j`` most confident samples (lower is better; a confidence that ranks every error last
    reaches its floor, ``E[risk]`` of a perfect ranking). NaN for no samples."""
    cov, acc = risk_coverage(confidence, correct)
    return float(np.mean(1.0 - acc)) if cov.size else float("nan")


def uncertainty_report(confidence: npt.ArrayLike, correct: npt.ArrayLike,
                       fields: dict[str, npt.ArrayLike], n_bins: int = 15) -> dict:  # fmt: skip
    """How well an exported confidence and each uncertainty field point at the wrong decisions.

    Args:
        confidence: the exported probability that each decision is right ``(N,)`` in [0, 1].
        correct: whether each decision is right ``(N,)`` bool.
        fields: name → score ``(N,)`` that should be *high* where the decision is wrong
            (``1 − confidence``, ignorance, conflict, …); NaN scores count as 0.

    Returns:
        ``accuracy``, ``mean_confidence``, ``ece``, ``aurc`` (and ``aurc_optimal``, the floor of a
        perfect ranking), and per field ``auroc`` / ``aupr`` for the wrong decisions.
    """
    conf = np.asarray(confidence, np.float64).reshape(-1)
    ok = np.asarray(correct, bool).reshape(-1)
    wrong = ~ok
    out: dict = {"n": int(ok.size), "accuracy": float(ok.mean()) if ok.size else float("nan"),
                 "mean_confidence": float(conf.mean()) if conf.size else float("nan"),
                 "ece": binary_ece(conf, ok, n_bins), "aurc": aurc(conf, ok),
                 "aurc_optimal": aurc(ok.astype(np.float64), ok), "fields": {}}  # fmt: skip
    for name, v in fields.items():
        s = np.nan_to_num(np.asarray(v, np.float64).reshape(-1), nan=0.0)
        out["fields"][name] = {"auroc": auroc(s, wrong), "aupr": aupr(s, wrong)}
    return out


def report_line(rep: dict, primary: str = "1-confidence") -> str:
    """One line of :func:`uncertainty_report`: accuracy, confidence, ECE, AURC, the primary
    field's AUROC and every field's AUROC."""
    f = rep["fields"]
    others = ", ".join(f"{k} {v['auroc']:.3f}" for k, v in f.items() if k != primary)
    head = (f"accuracy {rep['accuracy']:.3f}, mean confidence {rep['mean_confidence']:.3f}, "
            f"ECE {rep['ece']:.3f}, AURC {rep['aurc']:.3f} (floor {rep['aurc_optimal']:.3f})")  # fmt: skip
    if primary in f:
        head += f", AUROC {primary} → wrong {f[primary]['auroc']:.3f}"
    return head + (f" (AUROC {others})" if others else "")
