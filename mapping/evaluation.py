"""Evaluation of a fused map against ground-truth point labels.

Voxel ground truth is the majority of the ground-truth labels of all points that fell in a voxel
(ties → the lowest class id), accumulated with the map's own engine (a ``vote`` map fed one-hot
labels). Only voxels that have both a fused state and ground truth are scored.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from . import metrics
from .voxel_map import MapView, VoxelMap


class VoxelGroundTruth:
    """Per-voxel label counts of ground-truth points."""

    def __init__(self, voxel_size_m: float, num_classes: int) -> None:
        self.num_classes = num_classes
        self.counts = VoxelMap(voxel_size_m, num_classes, fusion="vote", policy="per_point")

    def add(self, points_world: npt.ArrayLike, labels: npt.ArrayLike) -> None:
        """Count ``labels (N,)`` (−1/255 ignored) of ``points_world (N, 3)``."""
        p = np.asarray(points_world)
        y = np.asarray(labels).reshape(-1)
        keep = (y >= 0) & (y < self.num_classes)
        if not keep.any():
            return
        onehot = np.zeros((int(keep.sum()), self.num_classes + 1), np.float32)
        onehot[np.arange(len(onehot)), y[keep]] = 1.0
        self.counts.integrate(p[keep], onehot)

    def labels_for(self, keys: npt.NDArray[np.int64]) -> npt.NDArray[np.int32]:
        """Majority label for each key ``(M,)`` (−1 where no ground truth fell)."""
        found, view = self.counts.query_keys(keys)  # decodes only the voxels asked for
        labels = np.full(len(found), -1, np.int32)
        labels[found] = view.labels
        return labels


def evaluate_map(view: MapView, gt: VoxelGroundTruth, n_bins: int = 15) -> dict[str, float]:
    """Voxel mIoU, accuracy, ECE/Brier/NLL of decoded probabilities, conflict/ignorance by correctness."""
    y = gt.labels_for(view.keys)
    has = y >= 0
    out: dict[str, float] = {"voxels_with_ground_truth": int(has.sum())}
    if not has.any():
        return out
    pred, probs = view.labels[has], view.probs[has]
    yy = y[has]
    correct = pred == yy
    out.update(
        voxel_miou=metrics.mean_iou(pred, yy, gt.num_classes)[0],
        voxel_accuracy=float(correct.mean()),
        voxel_ece=metrics.expected_calibration_error(probs, yy, n_bins),
        voxel_brier=metrics.brier_score(probs, yy),
        voxel_nll=metrics.negative_log_likelihood(probs, yy),
    )
    for name, values in (("conflict", view.conflict[has]), ("ignorance", view.ignorance[has])):
        for tag, sel in (("correct", correct), ("wrong", ~correct)):
            v = values[sel]
            out[f"mean_{name}_{tag}"] = (
                float(np.nanmean(v)) if v.size and np.isfinite(v).any() else float("nan")
            )
    return out


def summary_sums(view: MapView) -> dict[str, float]:
    """Additive sums behind map-build's summary figures of a decoded map ``view``, so that the
    sums of a map's tiles (a sharded build) give the figures of the whole map
    (:func:`summary_from_sums`): ``ignorance`` / ``ignorance_n`` over the voxels with a finite
    ignorance, ``conflict`` / ``conflict_n`` over those seen more than once with a finite conflict,
    ``confidence`` / ``confidence_n`` over those with a finite confidence."""
    u = np.asarray(view.ignorance, np.float64)
    c = np.asarray(view.conflict, np.float64)[np.asarray(view.n_obs) > 1]
    q = np.asarray(view.confidence, np.float64)
    fu, fc, fq = np.isfinite(u), np.isfinite(c), np.isfinite(q)
    return {"ignorance": float(u[fu].sum()), "ignorance_n": int(fu.sum()),
            "conflict": float(c[fc].sum()), "conflict_n": int(fc.sum()),
            "confidence": float(q[fq].sum()), "confidence_n": int(fq.sum())}  # fmt: skip


def summary_from_sums(sums: dict[str, float]) -> dict[str, float]:
    """``{"mean_ignorance" (NaN for no voxel), "mean_conflict" (0 when no voxel was seen twice),
    "mean_confidence" (NaN for no voxel),
    "mean_uncertainty" (the deprecated name of ``mean_ignorance``, kept in metrics.json for one
    release)}`` of :func:`summary_sums` (or of the key-wise sum of several)."""
    nu, nc, nq = sums.get("ignorance_n", 0), sums.get("conflict_n", 0), sums.get("confidence_n", 0)
    mean_u = sums.get("ignorance", 0.0) / nu if nu else float("nan")
    return {"mean_ignorance": mean_u, "mean_conflict": sums.get("conflict", 0.0) / nc if nc else 0.0,
            "mean_confidence": sums.get("confidence", 0.0) / nq if nq else float("nan"),
            "mean_uncertainty": mean_u}  # fmt: skip
