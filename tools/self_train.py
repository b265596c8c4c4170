"""``map-train --mode self_train``: a range network taught by its own maps, without labels.

One round: map the recording with the current network (``map-build``'s pipeline; KISS-ICP poses
the scans when the recording has none, once, and later rounds reuse them), keep the voxels the
map is sure of (:class:`PseudoLabelRule`), label every point of every scan that falls in one of them
with the voxel's class, and fine-tune the network on those scans together with freshly drawn
synthetic ones (so that the classes a recording lacks are not forgotten and the temperature is
fitted on true labels). Repeat with the new network.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import numpy.typing as npt


@dataclass(frozen=True)
class PseudoLabelRule:
    """Which fused voxels become labels (fixed before any real evaluation scan was looked at).

    Attributes:
        min_belief: the label's mass at least this.
        max_ignorance: ignorance ``u`` at most this.
        max_conflict: mean conflict per fusion at most this.
        min_scans: fused from at least this many scans (``n_obs`` under ``frame_mean``).
    """

    min_belief: float = 0.6
    max_ignorance: float = 0.2
    max_conflict: float = 0.25
    min_scans: int = 3


def confident(view, rule: PseudoLabelRule) -> npt.NDArray[np.bool_]:
    """Mask ``(M,)`` of the voxels of a ``MapView`` that pass ``rule``."""
    conflict = np.nan_to_num(np.asarray(view.conflict, np.float64), nan=0.0)
    ignorance = np.nan_to_num(np.asarray(view.ignorance, np.float64), nan=1.0)
    return (
        (np.asarray(view.belief) >= rule.min_belief)
        & (ignorance <= rule.max_ignorance)
        & (conflict <= rule.max_conflict)
        & (np.asarray(view.n_obs) >= rule.min_scans)
    )


def pseudo_labels(voxel_map, points_world: npt.ArrayLike, rule: PseudoLabelRule) -> npt.NDArray[np.int32]:  # fmt: skip
    """Class ``(N,)`` of the confident voxel under each world point ``(N, 3)``; −1 elsewhere."""
    found, view = voxel_map.query(points_world)
    out = np.full(len(found), -1, np.int32)
    ok = confident(view, rule)
    out[np.flatnonzero(found)[ok]] = view.labels[ok]
    return out


def balance_classes(labels: list[npt.NDArray[np.int32]], factor: float, rng: np.random.Generator) -> list[npt.NDArray[np.int32]]:  # fmt: skip
    """Thin out the pseudo-labels of the classes that dominate them.

    A class with ``n_c`` labelled points keeps each with probability ``min(1, factor · median / n_c)``
    (the median over the labelled classes); the rest become −1. Without it a map's sure voxels,
    mostly road and terrain, teach the network that scans are mostly road and terrain.
    """
    flat = np.concatenate(labels) if labels else np.zeros(0, np.int32)
    counts = np.bincount(flat[flat >= 0])
    present = counts[counts > 0]
    if len(present) == 0:
        return labels
    keep_p = np.minimum(1.0, factor * np.median(present) / np.maximum(counts, 1))
    out = []
    for y in labels:
        y = y.copy()
        lab = y >= 0
        drop = lab & (rng.random(len(y)) >= keep_p[np.where(lab, y, 0)])
        y[drop] = -1
        out.append(y)
    return out


@dataclass
class SelfTrainConfig:
    """A self-training run.

    Attributes:
        recording: LiDAR sequence to learn from (folder or URI); its labels, if any, are never read.
        checkpoint: range checkpoint to start from.
        rounds: map → label → fine-tune rounds.
        epochs: fine-tuning epochs per round.
        synthetic: labelled synthetic sequence mixed in (its ``seed`` changes every round).
        n_synthetic: synthetic scans per round.
        voxel_size_m: map voxel size.
        lr: fine-tuning learning rate.
        balance: :func:`balance_classes` factor (0 = keep every pseudo-label).
    """

    recording: str
    checkpoint: str
    rounds: int = 2
    epochs: int = 8
    synthetic: str = "synthetic://drive-lidar"
    n_synthetic: int = 24
    voxel_size_m: float = 0.2
    lr: float = 3e-4
    balance: float = 2.0
    rule: PseudoLabelRule = field(default_factory=PseudoLabelRule)
    corruptions: tuple[str, ...] = ("beam_dropout", "lidar_noise")
    seed: int = 0


def _map_recording(cfg: SelfTrainConfig, checkpoint: str, out: Path, poses: str) -> Path:
    """Build the round's map in ``out``; returns the KISS-ICP pose file that placed the scans, or
    None when the recording has poses of its own (or ``poses`` names a file)."""
    from .config import DEFAULT_ALPHA_RANGE, BuildConfig
    from .pipeline import MapBuildPipeline

    b = BuildConfig()
    b.data.sequence, b.data.poses = cfg.recording, poses or "auto"
    b.perception.checkpoint = checkpoint
    b.perception.alpha_checkpoint = str(DEFAULT_ALPHA_RANGE) if DEFAULT_ALPHA_RANGE.is_file() else None  # fmt: skip
    b.mapping.voxel_size_m = cfg.voxel_size_m
    b.output.out_dir = str(out)
    pipe = MapBuildPipeline(b)
    pipe.run()
    return pipe.source.poses_file


def _labelled_scans(cfg: SelfTrainConfig, map_dir: Path, poses_file: Path | None, names) -> tuple[list, dict]:  # fmt: skip
    """The recording's scans with pseudo-labels, and what was selected."""
    from evmap.datasets import open_sequence
    from evmap.datasets.odometry import read_kitti_poses
    from evmap.mapping.backproject import transform_points
    from evmap.mapping.voxel_map import VoxelMap

    from .stages.fuse import label_lookup
    from .stages.fuse import mapped as _mapped

    vm = VoxelMap.load(map_dir / "map.npz")
    seq = open_sequence(cfg.recording)
    poses = read_kitti_poses(poses_file) if poses_file else None
    # a recording with labels (a synthetic drive or street) says how right the pseudo-labels
    # are (before thinning), over the classes it shares with the network by name; they are
    # reported, never trained on
    lut = label_lookup(tuple(seq.class_names or ()), tuple(names))  # None: no comparable truth
    scored = 0
    scans, labelled, counts, right = [], 0, np.zeros(len(names), np.int64), 0
    total = 0
    for i in range(len(seq)):
        f = seq[i]
        T = poses[i] if poses is not None else f.world_from_sensor
        # the points as map-build placed them (same float32 world points, so the same voxels)
        bp = transform_points(f.points, T)
        y = np.full(len(f.points), -1, np.int32)
        y[bp.pixel_index] = pseudo_labels(vm, bp.points_world, cfg.rule)
        labelled += int((y >= 0).sum())
        total += len(y)
        counts += np.bincount(y[y >= 0], minlength=len(names))
        if lut is not None and f.labels is not None:
            t = _mapped(lut, f.labels)
            both = (y >= 0) & (t >= 0)
            right += int((y[both] == t[both]).sum())
            scored += int(both.sum())
        scans.append(replace(f, labels=y, noise_mask=None))
    if cfg.balance > 0:
        kept = balance_classes(
            [f.labels for f in scans], cfg.balance, np.random.default_rng(cfg.seed)
        )
        scans = [replace(f, labels=y) for f, y in zip(scans, kept)]
    view = vm.decode()
    info = {
        "voxels": len(view.keys),
        "confident_voxels": int(confident(view, cfg.rule).sum()),
        "points_labelled": labelled / max(total, 1),
        "label_share": {n: float(c / max(counts.sum(), 1)) for n, c in zip(names, counts)},
    }
    if lut is not None:
        info["pseudo_label_accuracy"] = right / max(scored, 1)
    return scans, info


def self_train(cfg: SelfTrainConfig, out: str | Path, progress=None) -> dict:
    """Run ``cfg.rounds`` rounds; writes ``out`` (the last round's checkpoint), ``out``'s folder
    ``<stem>.rounds/`` (each round's map, checkpoint and figures) and returns the figures."""
    import shutil

    from evmap.datasets import open_sequence
    from evmap.perception.checkpoint import load_checkpoint
    from evmap.perception.train import TrainConfig, _ListSequence, train

    out = Path(out)
    work = out.parent / f"{out.stem}.rounds"
    work.mkdir(parents=True, exist_ok=True)
    start = load_checkpoint(cfg.checkpoint)
    if start.input_kind != "range":
        raise ValueError(f"{cfg.checkpoint}: self-training needs a range (LiDAR) checkpoint")
    names = start.class_names
    current, poses, rounds = str(cfg.checkpoint), "", []
    for r in range(cfg.rounds):
        t0 = time.perf_counter()
        rdir = work / f"round{r + 1}"
        written = _map_recording(cfg, current, rdir / "map", poses)
        poses = str(written) if written else poses
        scans, info = _labelled_scans(cfg, rdir / "map", Path(poses) if poses else None, names)
        synth = open_sequence(
            cfg.synthetic, n_frames=cfg.n_synthetic, seed=1000 * (cfg.seed + 1) + r
        )
        if tuple(synth.class_names) != tuple(names):
            raise ValueError(f"{cfg.synthetic}: classes {synth.class_names}, the checkpoint has {names}")  # fmt: skip
        scans = [f for f in scans if (f.labels >= 0).any()]
        if not scans:
            raise ValueError(
                f"{cfg.recording}: no voxel of round {r + 1}'s map passed {cfg.rule} (the network "
                f"is too unsure of this recording: see {rdir / 'map'})"
            )
        frames = scans + [synth[i] for i in range(len(synth))]
        # the synthetic scans come last: the last 20 % and the 10 % before them of their number
        # (true labels) validate and fit the temperature
        n = len(frames)
        tc = TrainConfig(sequence=f"self_train:{cfg.recording}", sequence_options={}, corruptions=list(cfg.corruptions),
                         input_kind="range", alpha_variant=start.alpha_variant, mode="joint", init_checkpoint=current,
                         epochs=cfg.epochs, lr=cfg.lr, kl_anneal_epochs=1, val_fraction=0.2 * len(synth) / n,
                         calib_fraction=0.1 * len(synth) / n, val_every=cfg.epochs, seed=cfg.seed + r)  # fmt: skip
        ck = rdir / "checkpoint.pt"
        res = train(tc, ck, frames=_ListSequence(frames, names))
        info.update(round=r + 1, seconds=time.perf_counter() - t0, checkpoint=str(ck),
                    synthetic_val=res.val, temperature=res.temperature)  # fmt: skip
        rounds.append(info)
        (work / "rounds.json").write_text(json.dumps(rounds, indent=2))
        if progress is not None:
            progress(info)
        current = str(ck)
    shutil.copyfile(current, out)
    return {"checkpoint": str(out), "work_dir": str(work), "rounds": rounds, "poses": poses}
