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

import numpy as np
import torch
from evmap.mapping import metrics

from .alpha_net import count_parameters, make_alpha_net
from .calibration import fit_temperature
from .checkpoint import load_checkpoint, save_checkpoint
from .losses import LossWeights, discounted_probability, total_loss
from .segmenter import INPUT_CHANNELS, make_input, make_segmenter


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
    from evmap.mapping.backproject import backproject_depth

    bp = backproject_depth(
        frame_a.depth_m, frame_a.K, frame_a.world_from_sensor, min_depth_m=0.05, max_depth_m=100
    )
    T = frame_b.world_from_sensor
    cam = (bp.points_world.astype(np.float64) - T[:3, 3]) @ T[:3, :3]
    z = cam[:, 2]
    h, w = frame_b.depth_m.shape
    with np.errstate(divide="ignore", invalid="ignore"):
        u = np.round(frame_b.K[0, 0] * cam[:, 0] / z + frame_b.K[0, 2])
        v = np.round(frame_b.K[1, 1] * cam[:, 1] / z + frame_b.K[1, 2])
    ok = (z > 0.05) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
    ui, vi = u[ok].astype(np.int64), v[ok].astype(np.int64)
    db = frame_b.depth_m[vi, ui]
    vis = np.abs(db - z[ok]) < 0.02 * z[ok]
    ia, ib = bp.pixel_index[ok][vis], (vi * w + ui)[vis]
    if len(ia) > max_pairs:
        pick = rng.choice(len(ia), max_pairs, replace=False)
        ia, ib = ia[pick], ib[pick]
    return ia, ib


def _tensors(frames, kind: str) -> tuple[torch.Tensor, torch.Tensor]:
    rgb = torch.as_tensor(np.stack([f.rgb for f in frames]))
    depth = torch.as_tensor(np.stack([f.depth_m for f in frames])) if kind == "rgbd" else None
    labels = torch.as_tensor(np.stack([f.labels for f in frames]).astype(np.int64))
    labels[labels == 255] = -1
    return make_input(rgb, depth, kind), labels


def evaluate_frames(
    segmenter, alpha_net, frames, kind: str, temperature: float = 1.0
) -> dict[str, float]:
    """mIoU, accuracy, ECE, Brier, NLL and α-noise IoU of discounted probabilities on ``frames``."""
    probs, labels, alphas, masks = [], [], [], []
    with torch.inference_mode():
        for i in range(0, len(frames), 8):
            x, y = _tensors(frames[i : i + 8], kind)
            e = segmenter(x) / temperature
            a = alpha_net(x) if alpha_net is not None else None
            probs.append(discounted_probability(e, a).movedim(1, -1).numpy())
            labels.append(y.numpy())
            if a is not None:
                alphas.append(a.numpy())
            masks.append(np.stack([f.noise_mask if f.noise_mask is not None else np.zeros(f.labels.shape, bool)
                                   for f in frames[i : i + 8]]))  # fmt: skip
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
    cfg: TrainConfig, out_path: str | Path, progress: Callable[[int, int, dict], None] | None = None
) -> TrainResult:
    """Train, calibrate and save a checkpoint to ``out_path``."""
    from evmap.datasets import CorruptedSequence, open_sequence

    t0 = time.perf_counter()
    torch.manual_seed(cfg.seed)
    if cfg.mode not in ("joint", "alpha_only", "segmenter"):
        raise ValueError(f"unknown training mode {cfg.mode!r}")
    base = open_sequence(cfg.sequence, **cfg.sequence_options)
    clean = [base[i] for i in range(len(base))]
    if any(f.labels is None or f.rgb is None for f in clean):
        raise ValueError(f"{cfg.sequence}: training needs RGB frames with labels")
    class_names = tuple(base.class_names)
    k = len(class_names)
    n = len(clean)
    n_val = max(1, int(round(cfg.val_fraction * n)))
    n_cal = max(1, int(round(cfg.calib_fraction * n)))
    train_idx = list(range(0, n - n_val - n_cal))
    cal_idx = list(range(n - n_val - n_cal, n - n_val))
    val_idx = list(range(n - n_val, n))

    # Models
    if cfg.mode == "alpha_only":
        if not cfg.init_checkpoint:
            raise ValueError("mode 'alpha_only' needs init_checkpoint (the frozen segmenter)")
        seg = load_checkpoint(cfg.init_checkpoint, num_classes=k).segmenter
        for p in seg.parameters():
            p.requires_grad_(False)
    else:
        seg = make_segmenter(cfg.input_kind, k, cfg.width, cfg.evidence)
    alpha_net = (
        make_alpha_net(cfg.alpha_variant, INPUT_CHANNELS[seg.input_kind])
        if cfg.alpha_variant and cfg.mode != "segmenter"
        else None
    )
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
        seg.train(cfg.mode != "alpha_only")
        if alpha_net is not None:
            alpha_net.train()
        frames = corrupted(epoch, train_idx)
        order = rng.permutation(len(frames))
        kl_w = min(1.0, epoch / max(cfg.kl_anneal_epochs, 1))
        sums: dict[str, float] = {}
        for start in range(0, len(order), cfg.batch_size):
            batch = [int(i) for i in order[start : start + cfg.batch_size]]
            partners = [min(i + cfg.pair_gap, len(frames) - 1) for i in batch]
            use_pairs = has_geometry and alpha_net is not None and cfg.weights.conflict > 0
            ids = batch + (partners if use_pairs else [])
            x, y = _tensors([frames[i] for i in ids], seg.input_kind)
            e = seg(x)
            a = alpha_net(x) if alpha_net is not None else None
            pairs = None
            if use_pairs:
                pairs = _pair_bpas(
                    e, a, batch, partners, clean, train_idx, cfg.pairs_per_frame, rng
                )
            terms = total_loss(
                e, a, y, cfg.weights, kl_w, pairs, train_segmenter=cfg.mode != "alpha_only"
            )
            opt.zero_grad()
            terms["total"].backward()
            opt.step()
            for name, v in terms.items():
                sums[name] = sums.get(name, 0.0) + float(v.detach()) * len(batch)
        sched.step()
        record = {"epoch": epoch + 1, **{f"loss_{k2}": v / len(order) for k2, v in sums.items()}}
        if (epoch + 1) % cfg.val_every == 0 or epoch + 1 == cfg.epochs:
            seg.eval()
            if alpha_net is not None:
                alpha_net.eval()
            record.update(
                {
                    f"val_{k2}": v
                    for k2, v in evaluate_frames(seg, alpha_net, val_frames, seg.input_kind).items()
                }
            )
        history.append(record)
        if progress is not None:
            progress(epoch + 1, cfg.epochs, record)

    # Temperature on the held-out calibration split
    seg.eval()
    if alpha_net is not None:
        alpha_net.eval()
    cal_frames = corrupted(20_000, cal_idx)
    with torch.inference_mode():
        x, y = _tensors(cal_frames, seg.input_kind)
        e = seg(x)
        a = alpha_net(x) if alpha_net is not None else None
        e_hat = e if a is None else e * a[:, None]
    temperature = fit_temperature(e_hat.movedim(1, -1).numpy(), y.numpy())
    val = evaluate_frames(seg, alpha_net, val_frames, seg.input_kind, temperature)
    n_params = {"segmenter": count_parameters(seg) if cfg.mode != "alpha_only" else sum(p.numel() for p in seg.parameters()),
                "alpha_net": count_parameters(alpha_net) if alpha_net else 0}  # fmt: skip
    extra = {
        "train_config": _jsonable(asdict(cfg)),
        "val": val,
        "history": history,
        "parameters": n_params,
    }
    save_checkpoint(out_path, seg, alpha_net, class_names, cfg.alpha_variant if alpha_net else None, cfg.width if cfg.mode != "alpha_only" else _width_of(seg),
                    temperature, extra)  # fmt: skip
    return TrainResult(str(out_path), temperature, val, history, time.perf_counter() - t0, n_params)


def _width_of(seg) -> int:
    return int(seg.net.downsample[0][0].out_channels)


def _pair_bpas(e, a, batch, partners, clean, train_idx, max_pairs, rng):
    """Discounted BPAs at corresponding pixels of each (frame, partner) in the batch."""
    from evmap.mapping import ds

    nb = len(batch)
    k = e.shape[1]
    ea, eb = [], []
    for j, (i, pi) in enumerate(zip(batch, partners)):
        if i == pi:
            continue
        ia, ib = pixel_correspondences(clean[train_idx[i]], clean[train_idx[pi]], max_pairs, rng)
        if len(ia) == 0:
            continue
        fa = (e[j] * a[j][None]).reshape(k, -1)[:, torch.as_tensor(ia)].T
        fb = (e[nb + j] * a[nb + j][None]).reshape(k, -1)[:, torch.as_tensor(ib)].T
        ea.append(fa)
        eb.append(fb)
    if not ea:
        return None
    to_bpa = lambda x: ds.evidence_to_bpa(torch.cat(x), validate=False)  # noqa: E731
    return to_bpa(ea), to_bpa(eb)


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
