"""Training of the evidential segmenter and the α-Net (``map-train``), seeded and reproducible.

Modes: ``joint`` (segmenter and α-Net together on the full loss of §3.4 plus the EDL term),
``alpha_only`` (α-Net on a frozen segmenter loaded from ``init_checkpoint``) and ``segmenter``
(no α-Net). Frames come from any ``Sequence``; corruptions are drawn afresh every epoch. The
conflict term pairs pixels of frames ``i`` and ``i + pair_gap`` that see the same surface
(reprojected with the clean depth and the poses). After training a temperature is fitted on a
held-out split and stored with the checkpoint.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch
from evmap.mapping import ds, metrics

from .alpha_net import DualAlphaNet, count_parameters, make_alpha_net
from .calibration import fit_temperature, tempered_probability
from .checkpoint import load_checkpoint, save_checkpoint, with_temperature
from .dual import DualBranchSegmenter
from .losses import LossWeights, discounted_probability, total_loss
from .segmenter import INPUT_CHANNELS, make_input, make_segmenter, range_input

if TYPE_CHECKING:
    from evmap.datasets import Sequence


@dataclass
class TrainConfig:
    """Everything a training run depends on (saved in the checkpoint)."""

    sequence: str = "synthetic://room"
    sequence_options: dict = field(
        default_factory=lambda: {"n_frames": 60, "width": 160, "height": 120}
    )
    corruptions: list[str] = field(
        default_factory=lambda: ["gaussian_noise", "motion_blur", "fog", "dark", "overexposure"]
    )
    corruption_probability: float = 0.8
    severities: list[int] = field(default_factory=lambda: [1, 2, 3, 4, 5])
    corruption_region: str = "patches"
    corruption_coverage: float = 0.35
    input_kind: str = "rgb"
    """rgb | rgbd | dual (an RGB and a depth branch fused by Dempster's rule, §4.12) | range (LiDAR)."""
    range_width: int = 2048
    """Columns of the LiDAR range image (64 rows)."""
    width: int = 16
    evidence: str = "softplus"
    alpha_variant: str | None = "cnn"
    mode: str = "joint"
    init_checkpoint: str | None = None
    epochs: int = 40
    batch_size: int = 8
    lr: float = 3e-3
    weight_decay: float = 1e-4
    kl_anneal_epochs: int = 10
    weights: LossWeights = field(default_factory=LossWeights)
    pair_gap: int = 2
    pairs_per_frame: int = 2000
    val_fraction: float = 0.2
    calib_fraction: float = 0.1
    val_every: int = 5
    seed: int = 0


@dataclass
class TrainResult:
    """Final validation figures and the history."""

    checkpoint: str
    temperature: float
    val: dict[str, float]
    history: list[dict[str, float]]
    seconds: float
    parameters: dict[str, int]


def pixel_correspondences(
    frame_a, frame_b, max_pairs: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Flat pixel indices ``(P,)`` in ``a`` and ``b`` that see the same surface point.

    Pixels of ``a`` are back-projected with their depth and pose, projected into ``b`` and kept
    when ``b``'s depth agrees within 2 % (not occluded).
    """
    from evmap.mapping.backproject import backproject_depth, project_visible

    bp = backproject_depth(
        frame_a.depth_m, frame_a.K, frame_a.world_from_sensor, min_depth_m=0.05, max_depth_m=100
    )
    idx, vis = project_visible(bp.points_world, frame_b.depth_m, frame_b.K, frame_b.world_from_sensor,
                               depth_tol=0.02, min_depth_m=0.05)  # fmt: skip
    ia, ib = bp.pixel_index[vis], idx[vis]
    if len(ia) > max_pairs:
        pick = rng.choice(len(ia), max_pairs, replace=False)
        ia, ib = ia[pick], ib[pick]
    return ia, ib


def _range_grid(frame, width: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A LiDAR frame as range-image input ``(5, 64, W)``, labels ``(64, W)`` and noise mask ``(64, W)``."""
    from evmap.datasets.range_image import range_image_channels, spherical_projection

    proj = spherical_projection(frame.points, width=width)
    remission = (
        frame.intensity if frame.intensity is not None else np.zeros(len(frame.points), np.float32)
    )
    labels = proj.to_image(frame.labels.astype(np.int64), fill=-1)
    noise = (
        proj.to_image(frame.noise_mask, fill=False)
        if frame.noise_mask is not None
        else np.zeros(labels.shape, bool)
    )
    return range_image_channels(frame.points, remission, proj), labels, noise


def _noise_masks(frames, kind: str, range_width: int) -> np.ndarray:
    if kind == "range":
        return np.stack([_range_grid(f, range_width)[2] for f in frames])
    return np.stack(
        [
            f.noise_mask if f.noise_mask is not None else np.zeros(f.labels.shape, bool)
            for f in frames
        ]
    )


def _tensors(frames, kind: str, range_width: int = 2048) -> tuple[torch.Tensor, torch.Tensor]:
    if kind == "range":
        grids = [_range_grid(f, range_width) for f in frames]
        x = range_input(torch.as_tensor(np.stack([g[0] for g in grids])))
        return x, torch.as_tensor(np.stack([g[1] for g in grids]))
    rgb = torch.as_tensor(np.stack([f.rgb for f in frames]))
    depth = torch.as_tensor(np.stack([f.depth_m for f in frames])) if kind == "rgbd" else None
    labels = torch.as_tensor(np.stack([f.labels for f in frames]).astype(np.int64))
    labels[labels == 255] = -1
    return make_input(rgb, depth, kind), labels


class _Model:
    """Uniform access to a (segmenter, α-Net) pair: single-branch or dual-branch (§4.12)."""

    def __init__(self, seg, alpha_net) -> None:
        from .dual import DualBranchSegmenter

        self.seg, self.alpha_net = seg, alpha_net
        self.dual = isinstance(seg, DualBranchSegmenter)

    def outputs(self, x: torch.Tensor) -> dict:
        """Discounted BPA ``(B, H, W, K+1)`` and the (RGB) α ``(B, H, W)`` of a batch."""
        from evmap.mapping import ds

        from .dual import fuse_dual

        if self.dual:
            e_rgb, e_d = self.seg(x)
            a_rgb, a_d = (
                self.alpha_net(x[:, :3], x[:, 3:4]) if self.alpha_net is not None else (None, None)
            )
            bpa, _ = fuse_dual(e_rgb, e_d, a_rgb, a_d)
            return {"bpa": bpa, "alpha": a_rgb, "branches": ((e_rgb, a_rgb), (e_d, a_d))}
        e = self.seg(x)
        a = self.alpha_net(x) if self.alpha_net is not None else None
        e_hat = (
            e.movedim(1, -1)
            if a is None
            else ds.discount(e.movedim(1, -1), a, "scale", validate=False)
        )
        return {"bpa": ds.evidence_to_bpa(e_hat, validate=False), "alpha": a, "branches": ((e, a),)}

    def loss(
        self, out: dict, y, weights: LossWeights, kl_w: float, pairs, train_segmenter: bool
    ) -> dict:
        """§3.4 loss; for two branches, CE on the fused BPA plus EDL / L_reg / L_TV per branch."""
        from .losses import (
            alpha_regulariser,
            conflict_loss,
            cross_entropy_loss,
            edl_loss,
            total_variation,
        )

        if not self.dual:
            e, a = out["branches"][0]
            return total_loss(e, a, y, weights, kl_w, pairs, train_segmenter)
        k = out["bpa"].shape[-1] - 1
        probs = (out["bpa"][..., :k] + out["bpa"][..., k:] / k).movedim(-1, 1)
        terms = {"ce": cross_entropy_loss(probs, y)}
        for tag, (e, a) in zip(("rgb", "depth"), out["branches"]):
            if train_segmenter:
                terms[f"edl_{tag}"] = weights.edl * edl_loss(e, y, kl_w)
            if a is not None:
                terms[f"reg_{tag}"] = weights.reg * alpha_regulariser(
                    a, discounted_probability(e, a), y
                )
                terms[f"tv_{tag}"] = weights.tv * total_variation(a)
        if pairs is not None:
            terms["conflict"] = weights.conflict * conflict_loss(*pairs)
        terms["total"] = sum(terms.values())
        return terms


def evaluate_frames(
    segmenter, alpha_net, frames, kind: str, temperature: float = 1.0, range_width: int = 2048
) -> dict[str, float]:
    """mIoU, accuracy, ECE, Brier, NLL and α-noise IoU of discounted probabilities on ``frames``."""
    model = _Model(segmenter, alpha_net)
    probs, labels, alphas, masks = [], [], [], []
    with torch.inference_mode():
        for i in range(0, len(frames), 8):
            x, y = _tensors(frames[i : i + 8], kind, range_width)
            out = model.outputs(x)
            a = out["alpha"]
            probs.append(tempered_probability(ds.bpa_to_evidence(out["bpa"]), temperature).numpy())
            labels.append(y.numpy())
            if a is not None:
                alphas.append(a.numpy())
            masks.append(_noise_masks(frames[i : i + 8], kind, range_width))
    p, y = np.concatenate(probs), np.concatenate(labels)
    k = p.shape[-1]
    out = {
        "miou": metrics.mean_iou(p.argmax(-1), y, k)[0],
        "accuracy": metrics.accuracy(p.argmax(-1), y),
        "ece": metrics.expected_calibration_error(p, y),
        "brier": metrics.brier_score(p, y),
        "nll": metrics.negative_log_likelihood(p, y),
    }
    if alphas:
        out["alpha_noise_iou"] = metrics.alpha_noise_iou(
            np.concatenate(alphas), np.concatenate(masks)
        )
        out["mean_alpha"] = float(np.concatenate(alphas).mean())
    return out


def train(
    cfg: TrainConfig,
    out_path: str | Path,
    progress: Callable[[int, int, dict], None] | None = None,
    frames: Sequence | None = None,
) -> TrainResult:
    """Train, calibrate and save a checkpoint to ``out_path``.

    ``frames``: labelled frames to train on instead of ``cfg.sequence`` (a ``Sequence`` with
    ``class_names``; −1 labels are ignored). The last ``val_fraction`` of them validate and the
    ``calib_fraction`` before those fit the temperature. With ``init_checkpoint`` in mode
    ``joint`` or ``segmenter`` training starts from that checkpoint's weights (fine-tuning).
    """
    from evmap.datasets import CorruptedSequence, open_sequence

    t0 = time.perf_counter()
    torch.manual_seed(cfg.seed)
    if cfg.mode not in ("joint", "alpha_only", "segmenter"):
        raise ValueError(f"unknown training mode {cfg.mode!r}")
    base = frames if frames is not None else open_sequence(cfg.sequence, **cfg.sequence_options)
    clean = [base[i] for i in range(len(base))]
    lidar = cfg.input_kind == "range"
    if any(f.labels is None or (f.points is None if lidar else f.rgb is None) for f in clean):
        raise ValueError(
            f"{cfg.sequence}: training needs labelled {'LiDAR' if lidar else 'RGB'} frames"
        )
    class_names = tuple(base.class_names)
    k = len(class_names)
    n = len(clean)
    n_val = max(1, int(round(cfg.val_fraction * n)))
    n_cal = max(1, int(round(cfg.calib_fraction * n)))
    train_idx = list(range(0, n - n_val - n_cal))
    cal_idx = list(range(n - n_val - n_cal, n - n_val))
    val_idx = list(range(n - n_val, n))

    seg, alpha_net, alpha_variant = _models(cfg, k, class_names)
    model = _Model(seg, alpha_net)
    params = [p for p in seg.parameters() if p.requires_grad] + (
        list(alpha_net.parameters()) if alpha_net else []
    )
    opt = torch.optim.Adam(params, lr=cfg.lr, betas=(0.9, 0.999), weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=max(cfg.epochs, 1))
    has_geometry = all(
        f.depth_m is not None and f.world_from_sensor is not None and f.K is not None for f in clean
    )

    def corrupted(epoch: int, idx: list[int]):
        seq = _ListSequence([clean[i] for i in idx], class_names)
        cs = CorruptedSequence(seq, cfg.corruptions, cfg.severities, cfg.corruption_probability, cfg.corruption_region,
                               cfg.corruption_coverage, seed=cfg.seed * 1000 + epoch)  # fmt: skip
        return [cs[i] for i in range(len(cs))]

    rng = np.random.default_rng(cfg.seed)
    history: list[dict[str, float]] = []
    val_frames = corrupted(10_000, val_idx)
    for epoch in range(cfg.epochs):
        record = _epoch(cfg, epoch, model, opt, corrupted(epoch, train_idx), clean, train_idx, has_geometry, rng)
        sched.step()
        if (epoch + 1) % cfg.val_every == 0 or epoch + 1 == cfg.epochs:
            seg.eval()
            if alpha_net is not None:
                alpha_net.eval()
            val_now = evaluate_frames(seg, alpha_net, val_frames, seg.input_kind, 1.0, cfg.range_width)
            record.update({f"val_{k2}": v for k2, v in val_now.items()})
        history.append(record)
        if progress is not None:
            progress(epoch + 1, cfg.epochs, record)

    # Temperature on the held-out calibration split
    seg.eval()
    if alpha_net is not None:
        alpha_net.eval()
    cal_frames = corrupted(20_000, cal_idx)
    with torch.inference_mode():
        x, y = _tensors(cal_frames, seg.input_kind, cfg.range_width)
        e_hat = ds.bpa_to_evidence(model.outputs(x)["bpa"])
    temperature = fit_temperature(e_hat.numpy(), y.numpy())
    val = evaluate_frames(seg, alpha_net, val_frames, seg.input_kind, temperature, cfg.range_width)
    n_params = {"segmenter": count_parameters(seg) if cfg.mode != "alpha_only" else sum(p.numel() for p in seg.parameters()),
                "alpha_net": count_parameters(alpha_net) if alpha_net else 0}  # fmt: skip
    extra = {
        "train_config": _jsonable(asdict(cfg)),
        "val": val,
        "history": history,
        "parameters": n_params,
    }
    save_checkpoint(out_path, seg, alpha_net, class_names, alpha_variant if alpha_net else None, _width_of(seg) if cfg.mode == "alpha_only" or cfg.init_checkpoint else cfg.width,
                    temperature, extra)  # fmt: skip
    return TrainResult(str(out_path), temperature, val, history, time.perf_counter() - t0, n_params)


def _models(cfg: TrainConfig, k: int, class_names: tuple[str, ...]):
    """``(segmenter, α-Net or None, α variant)`` to train: new ones, a checkpoint's to fine-tune,
    or (``alpha_only``) a frozen checkpoint's segmenter with a new α-Net."""
    start = None
    if cfg.mode == "alpha_only":
        if not cfg.init_checkpoint:
            raise ValueError("mode 'alpha_only' needs init_checkpoint (the frozen segmenter)")
        seg = load_checkpoint(cfg.init_checkpoint, num_classes=k).segmenter
        for p in seg.parameters():
            p.requires_grad_(False)
    elif cfg.init_checkpoint:  # fine-tune a checkpoint (its α-Net too, in mode joint)
        start = load_checkpoint(cfg.init_checkpoint, num_classes=k)
        if start.class_names != class_names:
            raise ValueError(f"{cfg.init_checkpoint}: classes {start.class_names}, the frames have {class_names}")  # fmt: skip
        if start.input_kind != cfg.input_kind:
            raise ValueError(f"{cfg.init_checkpoint}: a {start.input_kind} checkpoint, training asks for {cfg.input_kind}")  # fmt: skip
        seg = start.segmenter
    elif cfg.input_kind == "dual":
        seg = DualBranchSegmenter(k, cfg.width, cfg.evidence)
    else:
        seg = make_segmenter(cfg.input_kind, k, cfg.width, cfg.evidence)
    dual = isinstance(seg, DualBranchSegmenter)
    alpha_variant = cfg.alpha_variant
    if not cfg.alpha_variant or cfg.mode == "segmenter":
        alpha_net = None
    elif cfg.mode == "joint" and cfg.init_checkpoint and start.alpha_net is not None:
        alpha_net, alpha_variant = start.alpha_net, start.alpha_variant
    else:
        alpha_net = (
            DualAlphaNet(cfg.alpha_variant)
            if dual
            else make_alpha_net(cfg.alpha_variant, INPUT_CHANNELS[seg.input_kind])
        )
    return seg, alpha_net, alpha_variant


def _epoch(cfg: TrainConfig, epoch: int, model, opt, frames: list, clean: list, train_idx: list[int],
           has_geometry: bool, rng: np.random.Generator) -> dict[str, float]:
    """One pass over the epoch's corrupted ``frames``; returns the mean loss terms."""
    seg, alpha_net = model.seg, model.alpha_net
    seg.train(cfg.mode != "alpha_only")
    if alpha_net is not None:
        alpha_net.train()
    order = rng.permutation(len(frames))
    kl_w = min(1.0, epoch / max(cfg.kl_anneal_epochs, 1))
    sums: dict[str, float] = {}
    # floor(n / batch) batches of at least batch_size frames (no batch of one: batch norm needs two)
    for chunk in np.array_split(order, max(1, len(order) // cfg.batch_size)):
        batch = [int(i) for i in chunk]
        partners = [min(i + cfg.pair_gap, len(frames) - 1) for i in batch]
        use_pairs = has_geometry and alpha_net is not None and cfg.weights.conflict > 0
        ids = batch + (partners if use_pairs else [])
        x, y = _tensors([frames[i] for i in ids], seg.input_kind, cfg.range_width)
        out = model.outputs(x)
        pairs = None
        if use_pairs:
            pairs = _pair_bpas(out["bpa"], batch, partners, clean, train_idx, cfg.pairs_per_frame, rng)
        terms = model.loss(out, y, cfg.weights, kl_w, pairs, train_segmenter=cfg.mode != "alpha_only")
        opt.zero_grad()
        terms["total"].backward()
        opt.step()
        for name, v in terms.items():
            sums[name] = sums.get(name, 0.0) + float(v.detach()) * len(batch)
    return {"epoch": epoch + 1, **{f"loss_{k2}": v / len(order) for k2, v in sums.items()}}


def _width_of(seg) -> int:
    net = seg.rgb.net if isinstance(seg, DualBranchSegmenter) else seg.net
    return int(net.downsample[0][0].out_channels)


def _pair_bpas(bpa, batch, partners, clean, train_idx, max_pairs, rng):
    """Discounted BPAs ``(P, K+1)`` at corresponding pixels of each (frame, partner) in the batch.

    ``bpa (2B, H, W, K+1)`` holds the batch frames first, then their partners.
    """
    nb = len(batch)
    k1 = bpa.shape[-1]
    pa, pb = [], []
    for j, (i, pi) in enumerate(zip(batch, partners)):
        if i == pi:
            continue
        ia, ib = pixel_correspondences(clean[train_idx[i]], clean[train_idx[pi]], max_pairs, rng)
        if len(ia) == 0:
            continue
        pa.append(bpa[j].reshape(-1, k1)[torch.as_tensor(ia)])
        pb.append(bpa[nb + j].reshape(-1, k1)[torch.as_tensor(ib)])
    if not pa:
        return None
    return torch.cat(pa), torch.cat(pb)


class _ListSequence:
    """A list of frames as a Sequence."""

    def __init__(self, frames, class_names):
        self._frames, self.class_names, self.name = frames, class_names, "frames"

    def __len__(self):
        return len(self._frames)

    def __getitem__(self, i):
        return self._frames[i]

    def __iter__(self):
        return iter(self._frames)


def _jsonable(obj):
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return str(obj)
    return obj


def recalibrate(
    checkpoint: str | Path,
    out_path: str | Path,
    sequence: str,
    sequence_options: dict,
    corruptions: list[str],
    probability: float,
    severities: list[int],
    seed: int = 0,
) -> dict:
    """Fit the checkpoint's temperature (logit scaling) anew on the labelled frames of
    ``sequence``, corrupted as given, and write the checkpoint with it to ``out_path``."""
    from evmap.datasets import CorruptedSequence, open_sequence

    ck = load_checkpoint(checkpoint)
    base = open_sequence(sequence, **sequence_options)
    seq = (
        CorruptedSequence(base, corruptions, severities, probability, seed=seed)
        if corruptions
        else base
    )
    frames = [seq[i] for i in range(len(seq))]
    if any(f.labels is None for f in frames):
        raise ValueError(f"{sequence}: calibration needs labelled frames")
    model = _Model(ck.segmenter, ck.alpha_net)
    evidence, labels = [], []
    with torch.inference_mode():
        for i in range(0, len(frames), 8):
            x, y = _tensors(frames[i : i + 8], ck.input_kind)
            evidence.append(ds.bpa_to_evidence(model.outputs(x)["bpa"]).numpy())
            labels.append(y.numpy())
    e, y = np.concatenate(evidence), np.concatenate(labels)
    t = fit_temperature(e, y)
    k = e.shape[-1]
    valid = (y >= 0) & (y < k)
    e, y = e[valid], y[valid]
    before = metrics.expected_calibration_error(ds.expected_probability(e), y)
    after = metrics.expected_calibration_error(tempered_probability(e, t), y)
    note = {"sequence": sequence, "sequence_options": sequence_options, "corruptions": list(corruptions),
            "probability": probability, "severities": list(severities), "seed": seed, "frames": len(frames),
            "ece_before": before, "ece_after": after}  # fmt: skip
    with_temperature(checkpoint, out_path, t, note)
    return {"temperature": t, **note}
