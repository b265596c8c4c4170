"""``map-train --mode map_calibrate``: fit a map calibration on labelled frames.

map-build's own pipeline maps the labelled frames (``cfg``'s sequence and frame range) while the
fusion stage's inputs of every frame are kept; each voxel's label is scored against the majority
of the label images' classes that fell in it (the evaluation classes of ``map-eval semantic``).
The features the calibration reads are chosen by 2-fold cross-validation over the frames (first
half against second half and back, each half mapped on its own), by the mean held-out negative
log-likelihood, among the subsets of up to two of
:data:`~evmap.mapping.confidence.CANDIDATE_FEATURES` (and ``source_conflict`` where the map tracks
it: an ensemble, ``--auditor flip``); then the calibration is fitted on the map of
all the frames and written as JSON with what it was fitted on.
"""

from __future__ import annotations

import itertools
import json
import tempfile
from pathlib import Path

import numpy as np

from ..config import BuildConfig
from .eval_semantic import LabelFolder, _EvalPipeline


class _RecordingPipeline(_EvalPipeline):
    """map-eval semantic's pipeline that keeps each frame's fusion inputs and evaluation labels."""

    def __init__(self, *a, **kw) -> None:
        super().__init__(*a, **kw)
        self.frames_kept: list[dict] = []

    def _open(self) -> None:
        super()._open()
        fuse = self.fusion.fuse

        def keep(voxel_map, gt, frame, bp, table, rows, alpha, stats, source_conflict=None):
            sc = None if source_conflict is None else source_conflict.reshape(-1)[bp.pixel_index].copy()
            self.frames_kept.append({"points": np.array(bp.points_world, np.float32), "table": np.array(table, np.float32),
                                     "rows": None if rows is None else np.array(rows),
                                     "alpha": None if alpha is None else np.array(alpha, np.float32),
                                     "source_conflict": sc})  # fmt: skip
            fuse(voxel_map, gt, frame, bp, table, rows, alpha, stats, source_conflict)

        self.fusion.fuse = keep


def _scored(pipe: _RecordingPipeline, frames: list[dict]):
    """``(view of the labelled voxels, correct)`` of the map of ``frames`` fused anew."""
    vm = pipe.fusion.new_map()
    for f in frames:
        vm.integrate(f["points"], f["table"], f["alpha"], None, f["rows"], source_conflict=f["source_conflict"])
    view = vm.decode()
    sc = pipe.scorer
    y = sc.gt.labels_for(view.keys)
    valid = (y >= 0) & (y < sc.e)
    import dataclasses

    sub = {}
    for fld in dataclasses.fields(view):
        v = getattr(view, fld.name)
        sub[fld.name] = v[valid] if isinstance(v, np.ndarray) and len(v) == len(view.keys) else v
    sub_view = dataclasses.replace(view, **sub)
    return sub_view, sc.pred_eval(sub_view.labels) == y[valid]


def _held_out_nll(cal, view, correct) -> float:
    c = np.clip(cal.confidence(view).astype(np.float64), 1e-3, 1 - 1e-3)
    return float(-np.mean(np.where(correct, np.log(c), np.log1p(-c))))


def choose_features(halves, candidates, per_class: bool, max_features: int = 2):
    """The feature subset with the lowest 2-fold held-out NLL, and the table of every subset
    (``halves``: two ``(view, correct)`` pairs)."""
    from evmap.mapping.confidence import fit_calibration

    table = []
    for r in range(0, max_features + 1):
        for fs in itertools.combinations(candidates, r):
            if not fs and not per_class:
                continue
            nll = []
            for (tv, tc), (hv, hc) in ((halves[0], halves[1]), (halves[1], halves[0])):
                nll.append(_held_out_nll(fit_calibration(tv, tc, fs, per_class=per_class), hv, hc))
            table.append({"features": list(fs), "held_out_nll": float(np.mean(nll))})
    table.sort(key=lambda row: row["held_out_nll"])
    return tuple(table[0]["features"]), table


def run(cfg: BuildConfig, out: str | Path, features: tuple[str, ...] | None = None,
        per_class: bool = True, labels: str | Path | None = None, progress=None) -> dict:  # fmt: skip
    """Fit and write the calibration to ``out`` (JSON); returns what was fitted and how well
    (on the fitting frames: it is not a held-out score)."""
    from evmap.mapping import metrics
    from evmap.mapping.confidence import CANDIDATE_FEATURES, fit_calibration

    out = Path(out)
    seq = Path(cfg.data.sequence)
    folder = LabelFolder(labels or seq / "labels")
    cfg.mapping.map_calibration = "off"  # fitted on the raw fused quantities
    with tempfile.TemporaryDirectory(prefix="evmap-calibrate-") as work:  # the map itself is not kept
        cfg.output.out_dir = work
        pipe = _RecordingPipeline(cfg, folder, None, progress=progress)
        pipe.run()
    kept = pipe.frames_kept
    if len(kept) < 4:
        raise ValueError(f"{seq}: {len(kept)} frames fused; a map calibration needs at least 4 labelled frames")
    half = len(kept) // 2
    cv = None
    if features is None:
        halves = [_scored(pipe, kept[:half]), _scored(pipe, kept[half:])]
        tracked = halves[0][0].mean_source_conflict is not None  # an ensemble's, or the auditor's
        candidates = CANDIDATE_FEATURES + (("source_conflict",) if tracked else ())
        features, cv = choose_features(halves, candidates, per_class)
    view, correct = _scored(pipe, kept)
    fitted_with = {"segmenter": pipe.perception.kind, "sequence": seq.name, "frames": cfg.data.frames or "all",
                   "n_frames": len(kept), "fusion": cfg.mapping.fusion, "policy": cfg.mapping.policy,
                   "voxel_size_m": cfg.mapping.voxel_size_m, "geometry": cfg.perception.geometry,
                   "auditor": cfg.perception.auditor,
                   "per_class": per_class, "labelled_by": pipe.labelled_by}  # fmt: skip
    cal = fit_calibration(view, correct, tuple(features), per_class=per_class, fitted_with=fitted_with)
    cal.save(out)
    conf = cal.confidence(view)
    rep = metrics.uncertainty_report(conf, correct, {"1-confidence": 1 - conf, "1-belief": 1 - view.belief})
    res = {"out": str(out), "features": list(features), "per_class": per_class, "fitted_with": fitted_with,
           "cross_validation": cv, "on_fitting_frames": rep,
           "line": metrics.report_line(rep)}  # fmt: skip
    out.with_suffix(".report.json").write_text(json.dumps(res, indent=2, default=float))
    return res
