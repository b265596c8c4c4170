"""``map-eval temporal`` (Table 5 in kind) on a corrupted labelled RGB-D sequence.

Tracks: pixels of every ``track_every``-th frame on a ``track_stride`` grid (valid depth, labelled)
are back-projected to world points; a track sees its point in frame ``t`` when the point projects
inside the image and the frame's depth there agrees within ``depth_tol`` (relative), i.e. the
surface is not occluded. Along tracks we read α, the probabilities and the label of that pixel, and
the label of the point's voxel in the map being built (after fusing frame ``t``).

Reported per variant of the temporal α fusion (``none``, ``ema``, ``gru``):

- ``tECE``: mean over frames of the ECE of the tracked pixels' expected probabilities of the
  discounted evidence (``m_k + u/K``, no temperature: the checkpoint's temperature sharpens the
  evidence a thousandfold and would hide what α does);
- ``alpha_var``: mean over tracks of the variance of α along the track;
- ``jit_pixel``: flip rate of the per-frame predicted label along tracks (discounting by a
  per-pixel α never changes the argmax, so this is the same for every variant);
- ``jit_map``: flip rate of the map's label at the track's voxel from frame to frame;
- ``miou_pixel`` over the tracked observations, and the final map's voxel mIoU / ECE;
- what α predicts about the segmenter: ``alpha_bce`` (binary cross-entropy of α against the
  pixel being right, the GRU's training loss) and ``alpha_auroc_wrong`` (AUROC of ``1 − α`` for
  detecting wrong pixels).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt

VARIANTS = ("none", "ema", "gru")
DEFAULT_SEQUENCE = "synthetic://room?n_frames=40&width=320&height=240&seed=21"
DEFAULT_CORRUPTIONS = ("gaussian_noise", "motion_blur", "fog", "dark", "overexposure")


@dataclass
class Tracks:
    """World points ``(P, 3)`` followed through the sequence, with their ground-truth labels."""

    points: npt.NDArray[np.float64]
    labels: npt.NDArray[np.int64]


def make_tracks(frames, stride: int = 8, every: int = 10) -> Tracks:
    """Seed points from every ``every``-th frame, one per ``stride × stride`` pixels."""
    pts, labs = [], []
    for f in frames[::every]:
        h, w = f.depth_m.shape
        v, u = np.mgrid[stride // 2 : h : stride, stride // 2 : w : stride]
        z = f.depth_m[v, u].astype(np.float64)
        y = f.labels[v, u]
        ok = np.isfinite(z) & (z > 0) & (y >= 0)
        u, v, z, y = u[ok], v[ok], z[ok], y[ok]
        cam = np.stack([(u - f.K[0, 2]) * z / f.K[0, 0], (v - f.K[1, 2]) * z / f.K[1, 1], z], 1)
        T = f.world_from_sensor
        pts.append(cam @ T[:3, :3].T + T[:3, 3])
        labs.append(y.astype(np.int64))
    return Tracks(np.concatenate(pts), np.concatenate(labs))


def observe_tracks(
    points: npt.NDArray, frame, depth_tol: float = 0.02
) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.bool_]]:
    """Flat pixel index ``(P,)`` of each point in ``frame`` and whether it is visible there."""
    from evmap.mapping.backproject import project_visible

    return project_visible(points, frame.depth_m, frame.K, frame.world_from_sensor, depth_tol)


def load_frames(sequence: str, corruptions, probability: float, seed: int, max_frames: int | None):
    """The corrupted frames, materialised (the variants revisit them)."""
    from evmap.datasets import open_sequence
    from evmap.datasets.corruptions import CorruptedSequence

    base = open_sequence(sequence)
    seq = CorruptedSequence(base, tuple(corruptions), probability=probability, seed=seed)
    n = len(seq) if max_frames is None else min(max_frames, len(seq))
    frames = []
    for i in range(n):
        f = seq[i]
        if f.depth_m is None or f.labels is None or f.world_from_sensor is None:
            raise ValueError(f"frame {f.index}: temporal evaluation needs depth, labels and a pose")
        frames.append(f)
    return frames, tuple(seq.class_names)


def perceiver_for(checkpoint: str | None, num_classes: int):
    from evmap.perception.checkpoint import load_checkpoint
    from evmap.perception.perceiver import Perceiver

    from ..config import DEFAULT_CHECKPOINT

    ck = load_checkpoint(checkpoint or DEFAULT_CHECKPOINT, num_classes)
    if ck.alpha_net is None:
        raise ValueError(f"{checkpoint}: the checkpoint has no alpha-net")
    return Perceiver(ck.segmenter, ck.alpha_net, "scale")


def _filter(variant: str, gru_checkpoint: str | None, ema_decay: float):
    if variant == "none":
        return None
    if variant == "ema":
        from evmap.perception.temporal import AlphaEMA

        return AlphaEMA(ema_decay)
    from evmap.perception.temporal_gru import AlphaGRUFilter, load_alpha_gru

    from ..config import DEFAULT_ALPHA_GRU

    return AlphaGRUFilter(load_alpha_gru(gru_checkpoint or DEFAULT_ALPHA_GRU))


def expected_probs(bpa: npt.NDArray) -> npt.NDArray[np.float32]:
    """``m_k + u / K`` of BPAs ``(..., K+1)``: the Dirichlet's expected probabilities."""
    k = bpa.shape[-1] - 1
    return (bpa[..., :k] + bpa[..., k:] / k).astype(np.float32)


@dataclass
class SequenceGeometry:
    """What every variant shares: each frame's back-projection and where the tracks are seen in
    it, and the voxel ground truth of the whole sequence."""

    backprojections: list
    track_views: list[tuple[npt.NDArray[np.int64], npt.NDArray[np.bool_]]]
    ground_truth: object


def sequence_geometry(
    frames, tracks: Tracks, num_classes: int, voxel_size_m: float = 0.05
) -> SequenceGeometry:
    from evmap.mapping.backproject import backproject_depth
    from evmap.mapping.evaluation import VoxelGroundTruth

    gt = VoxelGroundTruth(voxel_size_m, num_classes)
    bps, views = [], []
    for f in frames:
        bp = backproject_depth(
            f.depth_m, f.K, f.world_from_sensor, min_depth_m=0.1, max_depth_m=8.0
        )
        gt.add(bp.points_world, f.labels.reshape(-1)[bp.pixel_index])
        bps.append(bp)
        views.append(observe_tracks(tracks.points, f))
    return SequenceGeometry(bps, views, gt)


def run_variant(frames, observations, perceiver, tracks: Tracks, geometry: SequenceGeometry, variant: str,
                num_classes: int, gru_checkpoint=None, ema_decay: float = 0.6, voxel_size_m: float = 0.05) -> dict:  # fmt: skip
    """Track arrays of one temporal variant and its map (see the module docstring)."""
    from evmap.mapping import metrics
    from evmap.mapping.evaluation import evaluate_map
    from evmap.mapping.temporal import alpha_variance, jitter_index, temporal_ece
    from evmap.mapping.voxel_map import VoxelMap

    filt = _filter(variant, gru_checkpoint, ema_decay)
    p_n, t_n, k = len(tracks.points), len(frames), num_classes
    A = np.full((p_n, t_n), np.nan, np.float32)
    P = np.full((p_n, t_n, k), np.nan, np.float32)
    L = np.full((p_n, t_n), -1, np.int64)
    ML = np.full((p_n, t_n), -1, np.int64)
    vm = VoxelMap(voxel_size_m, k)
    for t, (f, o, bp, (idx, vis)) in enumerate(
        zip(frames, observations, geometry.backprojections, geometry.track_views)
    ):
        if filt is not None:
            o = perceiver.observe(
                o.evidence, f.noise_mask, filt.update(o.alpha, f.depth_m, f.K, f.world_from_sensor)
            )
        flat = idx[vis]
        A[vis, t] = o.alpha.reshape(-1)[flat]
        P[vis, t] = expected_probs(o.bpa).reshape(-1, k)[flat]
        L[vis, t] = o.labels.reshape(-1)[flat]
        vm.integrate(bp.points_world, o.bpa.reshape(-1, k + 1)[bp.pixel_index])
        found, view = vm.query(tracks.points)
        ML[found, t] = view.labels
    seen = L >= 0
    y_obs = np.broadcast_to(tracks.labels[:, None], L.shape)[seen]
    correct = L[seen] == y_obs
    a_obs = np.clip(A[seen].astype(np.float64), 1e-6, 1 - 1e-6)
    res = {
        "tECE": temporal_ece(P, tracks.labels),
        "alpha_var": alpha_variance(A),
        "jit_pixel": jitter_index(L),
        "jit_map": jitter_index(ML),
        "miou_pixel": metrics.mean_iou(L[seen], y_obs, k)[0],
        # what α itself predicts: BCE against the segmenter being right, AUROC of 1 − α for wrong pixels
        "alpha_bce": float(-np.mean(np.where(correct, np.log(a_obs), np.log1p(-a_obs)))),
        "alpha_auroc_wrong": metrics.auroc(1 - a_obs, ~correct),
        "mean_alpha": float(np.nanmean(A)),
        "tracks": int(p_n),
        "observations": int(seen.sum()),
    }
    res.update({f"map_{n}": v for n, v in evaluate_map(vm.decode(), geometry.ground_truth).items()
                if n in ("voxel_miou", "voxel_ece")})  # fmt: skip
    return res


def run(out_dir: str | Path, sequence: str = DEFAULT_SEQUENCE, checkpoint: str | None = None,
        gru_checkpoint: str | None = None, corruptions=DEFAULT_CORRUPTIONS, probability: float = 0.8,
        seed: int = 0, max_frames: int | None = None, ema_decay: float = 0.6) -> dict:  # fmt: skip
    """All variants on one sequence; writes ``results.json`` and ``table.md``."""
    frames, names = load_frames(sequence, corruptions, probability, seed, max_frames)
    perceiver = perceiver_for(checkpoint, len(names))
    observations = [perceiver.perceive(f) for f in frames]
    tracks = make_tracks(frames)
    geometry = sequence_geometry(frames, tracks, len(names))
    rows = {v: run_variant(frames, observations, perceiver, tracks, geometry, v, len(names), gru_checkpoint, ema_decay)
            for v in VARIANTS}  # fmt: skip
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    result = {
        "sequence": sequence,
        "seed": seed,
        "corruptions": list(corruptions),
        "variants": rows,
    }
    (out / "results.json").write_text(json.dumps(result, indent=2))
    (out / "table.md").write_text(table(rows))
    return result


def table(rows: dict[str, dict]) -> str:
    cols = (
        "tECE",
        "alpha_var",
        "jit_pixel",
        "jit_map",
        "miou_pixel",
        "alpha_bce",
        "alpha_auroc_wrong",
        "map_voxel_miou",
        "map_voxel_ece",
    )
    lines = ["| alpha temporal | " + " | ".join(cols) + " |", "|---" * (len(cols) + 1) + "|"]
    for name, r in rows.items():
        lines.append(
            f"| {name} | " + " | ".join(f"{r.get(c, float('nan')):.4f}" for c in cols) + " |"
        )
    return "\n".join(lines) + "\n"
