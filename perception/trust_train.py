"""Training an α-Net on a frozen segmenter, with or without labels (``map-train --mode alpha_only
--target …``).

Targets (what α is taught to be, per pixel of a training sample):

- ``consistency`` — no labels needed: the sample is a freshly corrupted copy of a frame, and the
  target is 1 where the segmenter's label on it equals its label on the clean frame, 0 where the
  corruption changed it (optionally weighted by the clean prediction's confidence);
- ``mask`` — no labels needed: 0 exactly where the corruption altered the image (the paper's
  synthetic protocol, applied to real images);
- ``correctness`` — needs labels: 1 where the segmenter is right on the sample (paper §3.4 L_reg).

Every sample draws its own corruption (kind, severity, full frame or patches, coverage) or stays
clean (``1 − corruption_probability`` of them), so α also learns to stay high on clean images.
Camera frames give RGB samples; LiDAR scans give range-image samples (the 5-channel input of a
range segmenter, 64 × 2048, with the exact pixels of altered points and pixels without a point
weighted 0), for a range-image α-Net (``ContextAlphaNet(range_input=True)``).
The segmenter runs once per sample while the samples are made (for a slow network such as
ESPNet that is the cost of training); the α-Net then trains for ``epochs`` passes over random
windows of them with a class-balanced binary cross-entropy. A held-out tail of the frames gives the figures stored with
the checkpoint: AUROC of ``1 − α`` for corrupted pixels and for pixels whose label the corruption
changed, and the mean α on clean frames.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from dataclasses import fields as dataclasses_fields
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from .alpha_net import (
    EvidenceAlphaNet,
    WorkingScale,
    count_parameters,
    evidence_features,
    make_alpha_net,
)
from .checkpoint import save_alpha_checkpoint
from .segmenter import make_input

TARGETS = ("consistency", "mask", "correctness")
IMAGE_CORRUPTIONS = ("gaussian_noise", "motion_blur", "fog", "dark", "overexposure")


@dataclass
class AlphaTrainConfig:
    """Everything an α training run depends on (saved in the α checkpoint)."""

    sequences: list[str]
    """Sequences to train on (folders or ``synthetic://…``), labelled or not."""
    frames: str | None = None
    """``START:STOP`` frames of each sequence (None = all)."""
    target: str = "consistency"
    alpha_variant: str = "context"
    evidence_input: bool = True
    """Give the α-Net the segmenter's doubt (``1 − max p``, normalised entropy) as input."""
    confidence_weight: bool = False
    """consistency: weight each pixel by the clean prediction's max probability."""
    corruptions: list[str] = field(default_factory=lambda: list(IMAGE_CORRUPTIONS))
    severities: list[int] = field(default_factory=lambda: [1, 2, 3, 4, 5])
    corruption_probability: float = 0.75
    full_frame_probability: float = 0.25
    coverage: tuple[float, float] = (0.15, 0.5)
    samples_per_frame: int = 2
    epochs: int = 30
    batch_size: int = 8
    crop: int | None = 192
    """Train on random ``crop × crop`` windows of the samples (the net is fully convolutional)."""
    lr: float = 3e-3
    balance: bool = False
    """Weigh both target values equally (else by their frequency: α is then the probability
    that the pixel is trustworthy, and stays high on clean images)."""
    val_fraction: float = 0.1
    augment: bool = False
    """Mirror training windows and scale their brightness (see :func:`_batch`), so that mild
    exposure changes and new views are not taken for corruption; with ``work_size`` also show
    each frame as a camera of random resolution records it (see :func:`camera_frame`)."""
    val_gap: int = 0
    """Frames left out between the training frames and the held-out tail of each sequence, so
    that the held-out frames are not near-copies of the last training views (a hand-held camera
    at 30 Hz moves millimetres per frame)."""
    ignore_faint: float = 0.0
    """``mask`` target on images: corrupted pixels whose appearance the corruption hardly moved
    (5x5 mean absolute grey-level change below this many levels of 255, e.g. motion blur on a
    flat wall) get no weight, since no image statistic tells them from clean pixels (0: off)."""
    work_size: int | None = None
    """Train at one working scale: every frame larger than it is first shrunk so that its shorter
    side is this many pixels (with ``augment``: to a random camera between half of it and it,
    :func:`camera_frame`), then corrupted; the saved α-Net shrinks every larger image to this scale
    (:class:`~evmap.perception.alpha_net.WorkingScale`; None = each frame's own size)."""
    zoom: float = 1.0
    """With ``augment`` and ``zoom > 1``: each frame is shown as a camera of another resolution
    would record the same view, its sides scaled by a factor drawn log-uniformly from
    ``[1/zoom, zoom]`` (not below a ``crop`` window; :func:`zoom_frame`: shrunk by area
    averaging, enlarged bilinearly, as a finer sensor behind the same optics records it), then
    corrupted on that camera's grid. Surfaces then cover more or fewer pixels, so isotropic
    softness and fine detail per pixel are clean at every scale, while a corruption is one on
    every grid. Not with ``work_size``."""
    seed: int = 0


@dataclass
class Sample:
    """One training sample: the (corrupted) image, the segmenter's doubt on it, and what every
    target needs (so one set of samples trains α-Nets for several targets)."""

    rgb: np.ndarray  # (H, W, 3) uint8
    doubt: np.ndarray  # (2, H, W) float16, evidence_features of the segmenter's output
    noise: np.ndarray  # (H, W) bool: the corruption altered the pixel
    changed: np.ndarray  # (H, W) bool: the segmenter's label differs from the clean frame's
    clean_conf: np.ndarray  # (H, W) float16: max expected probability on the clean frame
    correct: np.ndarray | None  # (H, W) bool where labels exist: the label is right
    labelled: np.ndarray | None  # (H, W) bool: a ground-truth label exists
    corrupted: bool
    inputs: np.ndarray | None = None  # (5, H, W) float32 range-image input of a LiDAR sample
    valid: np.ndarray | None = None  # (H, W) bool: the pixel holds a point (LiDAR samples)
    faint: np.ndarray | None = None  # (H, W) bool: corrupted but hardly changed (ignore_faint)


def sample_target(
    s: Sample, target: str, confidence_weight: bool = False
) -> tuple[np.ndarray, np.ndarray]:
    """``(target (H, W) float32 in {0, 1}, weight (H, W) float32)`` of α for one sample."""
    weight = np.ones(s.noise.shape, np.float32) if s.valid is None else s.valid.astype(np.float32)
    if target == "mask":
        if s.faint is not None:
            weight = weight * ~s.faint
        return (~s.noise).astype(np.float32), weight
    if target == "consistency":
        if confidence_weight:
            weight = weight * s.clean_conf.astype(np.float32)
        return (~s.changed).astype(np.float32), weight
    if target == "correctness":
        if s.correct is None:
            raise ValueError("target 'correctness' needs labelled frames")
        return s.correct.astype(np.float32), weight * s.labelled.astype(np.float32)
    raise ValueError(f"unknown alpha target {target!r}, expected one of {TARGETS}")


def _evidence(segmenter: nn.Module, rgb: np.ndarray) -> torch.Tensor:
    x = make_input(torch.as_tensor(np.ascontiguousarray(rgb).copy())[None], None, "rgb")
    with torch.inference_mode():
        return segmenter(x).float()  # (1, K, H, W)


RANGE_WIDTH = 2048  # range-image width of LiDAR samples (map-build's)


def _range_view(frame) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(inputs (5, H, W) float32, valid (H, W) bool, noise (H, W) bool)`` of a LiDAR frame: its
    range image as the range segmenter sees it, where it holds a point, and where that point was
    altered (``noise_mask``)."""
    from evmap.datasets.range_image import spherical_projection

    from .segmenter import scan_input

    proj = spherical_projection(frame.points, width=RANGE_WIDTH)
    ch = scan_input(frame, proj)[0]
    valid = proj.index >= 0
    noise = np.zeros(valid.shape, bool)
    if frame.noise_mask is not None:
        noise[valid] = np.asarray(frame.noise_mask)[proj.index[valid]]
    return ch.numpy(), valid, noise


def _range_evidence(segmenter: nn.Module, inputs: np.ndarray) -> torch.Tensor:
    with torch.inference_mode():
        return segmenter(torch.as_tensor(inputs)[None]).float()


def faint_change(clean_rgb: np.ndarray, rgb: np.ndarray) -> np.ndarray:
    """``(H, W)`` mean absolute grey-level change (0–255) between two ``(H, W, 3)`` images,
    averaged over 5x5 pixels (the statistic of ``ignore_faint`` and of ``map-eval trust-bounds``)."""
    from scipy import ndimage

    delta = np.abs(rgb.astype(np.float64) - clean_rgb.astype(np.float64)).mean(-1)
    return ndimage.uniform_filter(delta, 5, mode="nearest")


def make_samples(
    segmenter: nn.Module,
    frames: list,
    cfg: AlphaTrainConfig,
    salt: int,
    progress: Callable[[int, int], None] | None = None,
) -> list[Sample]:
    """``samples_per_frame`` samples of every frame (each with its own corruption draw)."""
    from evmap.datasets import corrupt

    out: list[Sample] = []
    total = len(frames) * cfg.samples_per_frame
    for fi, frame in enumerate(frames):
        lidar = frame.rgb is None and frame.points is not None
        if frame.rgb is None and not lidar:
            raise ValueError(
                f"frame {frame.index}: alpha training needs RGB images or LiDAR points"
            )
        if cfg.target == "correctness" and (frame.labels is None or lidar):
            raise ValueError(f"frame {frame.index}: target 'correctness' needs labelled camera frames "
                             "(scans: use mask or consistency)")  # fmt: skip
        if cfg.work_size and not lidar:  # the view of a camera at (or below) the working scale
            camera = np.random.default_rng([cfg.seed, salt, fi, 1 << 20]) if cfg.augment else None
            frame = camera_frame(frame, cfg.work_size, camera)
        elif cfg.augment and cfg.zoom > 1 and not lidar:
            camera = np.random.default_rng([cfg.seed, salt, fi, 1 << 21])
            # never below the training window: a frame must still fill a crop
            low = max(
                -np.log(cfg.zoom),
                np.log(cfg.crop / min(frame.rgb.shape[:2])) if cfg.crop else -np.inf,
            )
            frame = zoom_frame(
                frame, float(np.exp(camera.uniform(min(low, 0.0), np.log(cfg.zoom))))
            )
        if lidar:
            x_clean, valid_clean, _ = _range_view(frame)
            e_clean = _range_evidence(segmenter, x_clean)
        else:
            x_clean, valid_clean = None, None
            e_clean = _evidence(segmenter, frame.rgb)
        clean_labels = e_clean.argmax(1)[0].numpy()
        k = e_clean.shape[1]
        doubt_clean = evidence_features(e_clean)[0].numpy()
        clean_conf = 1 - doubt_clean[0]  # max expected probability
        for s in range(cfg.samples_per_frame):
            rng = np.random.default_rng([cfg.seed, salt, fi, s])
            corrupted = rng.uniform() < cfg.corruption_probability
            f = frame
            if corrupted:
                kind = cfg.corruptions[rng.integers(len(cfg.corruptions))]
                severity = cfg.severities[rng.integers(len(cfg.severities))]
                region = "full" if rng.uniform() < cfg.full_frame_probability else "patches"
                f = corrupt(frame, kind, severity, region, float(rng.uniform(*cfg.coverage)), rng)
            if lidar:
                x, valid, noise = (
                    _range_view(f)
                    if corrupted
                    else (x_clean, valid_clean, np.zeros(valid_clean.shape, bool))
                )
                e = _range_evidence(segmenter, x) if corrupted else e_clean
            else:
                x, valid = None, None
                noise = f.noise_mask if corrupted else np.zeros(frame.rgb.shape[:2], bool)
                e = _evidence(segmenter, f.rgb) if corrupted else e_clean
            if e.shape[-2:] != noise.shape:
                raise ValueError(
                    f"frame {frame.index}: the segmenter's output grid differs from the image"
                )
            labels = e.argmax(1)[0].numpy()
            correct = labelled = None
            if frame.labels is not None and not lidar:
                y = np.asarray(frame.labels)
                labelled = (y >= 0) & (y < k)
                correct = labels == y
            doubt = evidence_features(e)[0].numpy() if corrupted else doubt_clean
            changed = labels != clean_labels
            if lidar:  # a pixel that lost or gained its point has no label to compare
                changed &= valid & valid_clean
            faint = None
            if corrupted and not lidar and cfg.ignore_faint > 0:
                faint = noise & (faint_change(frame.rgb, f.rgb) < cfg.ignore_faint)
            out.append(Sample(None if lidar else f.rgb, doubt.astype(np.float16), noise, changed,
                              clean_conf.astype(np.float16), correct, labelled, corrupted, x, valid,
                              faint))  # fmt: skip
            if progress is not None:
                progress(len(out), total)
    return out


def camera_frame(frame, short_side: int, rng: np.random.Generator | None = None):
    """``frame`` as a camera whose shorter side is ``short_side`` pixels would record it (the
    working scale, :func:`~evmap.perception.alpha_net.working_size`): the image area-averaged
    (as :class:`WorkingScale` shrinks it), depth and labels taken at the nearest pixel, the
    intrinsics scaled; a frame already that small is returned as it is.

    With ``rng`` the camera's shorter side is drawn uniformly between half the working scale and
    the working scale (not above the frame's own): the same view then reaches the α-Net at every
    resolution a camera may have below the working scale, and must read as clean at all of them.
    Corruptions are applied afterwards, on the camera's own pixel grid, as a sensor's are."""
    from .alpha_net import working_size

    shape = frame.rgb.shape[:2]
    side = short_side if rng is None else int(rng.integers(short_side // 2, short_side + 1))
    size = working_size(shape, side)
    return frame if size == shape else _resampled(frame, size)


def zoom_frame(frame, factor: float):
    """``frame`` as a camera with ``factor`` times as many pixels along each side would record
    the same view through the same optics: shrunk by area averaging (``factor < 1``) or enlarged
    by bilinear interpolation (``factor > 1``; a finer sensor does not sharpen the lens); depth,
    labels and noise mask taken at the nearest pixel, the intrinsics scaled."""
    if factor <= 0 or not np.isfinite(factor):
        raise ValueError(f"zoom factor must be a positive number, got {factor}")
    h, w = frame.rgb.shape[:2]
    size = (max(1, round(h * factor)), max(1, round(w * factor)))
    return frame if size == (h, w) else _resampled(frame, size)


def _resampled(frame, size: tuple[int, int]):
    """``frame`` on a pixel grid of ``size (h, w)`` spanning the same view (see :func:`zoom_frame`)."""
    import torch.nn.functional as F

    from .alpha_net import shrink
    from .perceiver import center_sample

    shape = frame.rgb.shape[:2]
    t = torch.tensor(np.moveaxis(frame.rgb, -1, 0), dtype=torch.float32)[None]
    if size[0] <= shape[0] and size[1] <= shape[1]:
        t = shrink(t, size)
    else:
        t = F.interpolate(t, size=size, mode="bilinear", align_corners=False)
    rgb = np.moveaxis(torch.round(t[0]).clamp(0, 255).numpy().astype(np.uint8), 0, -1)
    rows, cols = center_sample(shape, size)  # the nearest pixel of each camera pixel

    def nearest(a):
        return None if a is None else np.ascontiguousarray(np.asarray(a)[np.ix_(rows, cols)])

    k = None
    if frame.K is not None:  # pixel centres: u' = (u + 0.5) · s − 0.5
        sx, sy = size[1] / shape[1], size[0] / shape[0]
        k = np.diag([sx, sy, 1.0]) @ np.asarray(frame.K, np.float64)
        k[0, 2] += 0.5 * sx - 0.5
        k[1, 2] += 0.5 * sy - 0.5
    return frame.with_(rgb=np.ascontiguousarray(rgb), depth_m=nearest(frame.depth_m), labels=nearest(frame.labels),
                       noise_mask=nearest(frame.noise_mask), K=k)  # fmt: skip


def _batch(
    samples: list[Sample],
    target: str,
    confidence_weight: bool = False,
    crop: int | None = None,
    rng: np.random.Generator | None = None,
    augment: bool = False,
) -> tuple[torch.Tensor, ...]:
    """Stacked ``(x, doubt, target, weight)`` of samples, each cut to a random ``crop × crop``
    window when given; ``augment`` (RGB samples): each one mirrored left-right with its targets
    (probability 1/2) and its image scaled by a gain drawn log-uniformly in [0.8, 1.25]."""
    xs, doubts, targets, weights = [], [], [], []
    rgb = samples[0].inputs is None
    for s in samples:
        t, w = sample_target(s, target, confidence_weight)
        h, wd = t.shape
        cut = (slice(None), slice(None))
        if crop is not None and (h > crop or wd > crop):
            top, left = (
                int(rng.integers(0, max(h - crop, 0) + 1)),
                int(rng.integers(0, max(wd - crop, 0) + 1)),
            )
            cut = (slice(top, top + crop), slice(left, left + crop))
        parts = [s.rgb[cut] if rgb else s.inputs[(slice(None), *cut)], s.doubt[(slice(None), *cut)],
                 t[cut], w[cut]]  # fmt: skip
        if augment and rgb and rng.uniform() < 0.5:  # the image's columns are axis 1, the rest's -1
            parts = [parts[0][:, ::-1], *(a[..., ::-1] for a in parts[1:])]
        for store, a in zip((xs, doubts, targets, weights), parts, strict=True):
            store.append(np.ascontiguousarray(a))
    x = torch.as_tensor(np.stack(xs))
    x = make_input(x, None, "rgb") if rgb else x.float()
    if augment and rgb:
        gain = np.exp(rng.uniform(np.log(0.8), np.log(1.25), len(samples)))
        x = (x * torch.as_tensor(gain, dtype=x.dtype)[:, None, None, None]).clamp(0, 1)
    return (
        x,
        torch.as_tensor(np.stack(doubts)).float(),
        torch.as_tensor(np.stack(targets)),
        torch.as_tensor(np.stack(weights)),
    )


def _alpha(net: nn.Module, x: torch.Tensor, doubt: torch.Tensor) -> torch.Tensor:
    if isinstance(net, EvidenceAlphaNet):
        return net.from_features(x, doubt)
    return net(x)


def alpha_figures(
    net: nn.Module, samples: list[Sample], target: str = "mask", max_pixels: int = 400_000
) -> dict:
    """AUROC of ``1 − α`` for corrupted pixels and for changed labels (over the pixels of the
    corrupted samples), mean α on clean samples and on corrupted pixels, and the α BCE."""
    from evmap.mapping.metrics import auroc

    rng = np.random.default_rng(0)
    scores, noise, changed, clean_alpha, bce = [], [], [], [], []
    with torch.inference_mode():
        for s in samples:
            x, doubt, t, _ = _batch([s], target)
            a = _alpha(net, x, doubt)[0]
            bce.append(float(F.binary_cross_entropy(a.clamp(1e-6, 1 - 1e-6), t[0])))
            a = a.numpy().reshape(-1)
            where = np.arange(a.size) if s.valid is None else np.flatnonzero(s.valid.reshape(-1))
            if not s.corrupted:
                clean_alpha.append(float(a[where].mean()))
                continue
            pick = rng.choice(
                where, min(where.size, max_pixels // max(len(samples), 1)), replace=False
            )
            scores.append(1 - a[pick])
            noise.append(s.noise.reshape(-1)[pick])
            changed.append(s.changed.reshape(-1)[pick])
    out = {"bce": float(np.mean(bce)) if bce else float("nan"),
           "mean_alpha_clean_frames": float(np.mean(clean_alpha)) if clean_alpha else float("nan")}  # fmt: skip
    if scores:
        sc, nz, ch = np.concatenate(scores), np.concatenate(noise), np.concatenate(changed)
        out.update(
            auroc_corrupted=auroc(sc, nz),
            auroc_label_changed=auroc(sc, ch),
            mean_alpha_corrupted_pixels=float(1 - sc[nz].mean()) if nz.any() else float("nan"),
        )
    return out


def split_frames(cfg: AlphaTrainConfig) -> tuple[list, list]:
    """Training and held-out frames: ``cfg.frames`` of each sequence, the last ``val_fraction``
    of each held out and the ``val_gap`` frames before those in neither."""
    from evmap.datasets import FrameRange, open_sequence, parse_frame_range

    if cfg.val_gap < 0:
        raise ValueError(f"val_gap must be 0 or more frames, got {cfg.val_gap}")
    train_frames, val_frames = [], []
    start, stop = parse_frame_range(cfg.frames)
    for path in cfg.sequences:
        seq = open_sequence(path)
        if cfg.frames:  # the range is cut to each sequence's length
            seq = FrameRange(seq, min(start, len(seq) - 1), min(stop or len(seq), len(seq)))
        frames = [seq[i] for i in range(len(seq))]
        n_val = (
            max(1, int(round(cfg.val_fraction * len(frames))))
            if len(frames) > 1 and cfg.val_fraction > 0
            else 0
        )
        gap = cfg.val_gap if n_val else 0
        if len(frames) - n_val - gap < 1:
            raise ValueError(f"{path}: {len(frames)} frames leave none to train on after "
                             f"{n_val} held out and a gap of {gap}")  # fmt: skip
        train_frames += frames[: len(frames) - n_val - gap]
        val_frames += frames[len(frames) - n_val :]
    return train_frames, val_frames


def train_alpha(
    cfg: AlphaTrainConfig,
    segmenter: nn.Module,
    out_path: str | Path,
    segmenter_id: str,
    progress: Callable[[str, int, int, dict], None] | None = None,
    frames: tuple[list, list] | None = None,
    samples: tuple[list[Sample], list[Sample]] | None = None,
) -> dict:
    """Train an α-Net for the frozen ``segmenter`` as ``cfg`` says and save it to ``out_path``.

    ``frames`` = (training frames, held-out frames) replaces ``cfg.sequences`` when given;
    ``samples`` = (training, held-out) samples of an earlier run (another target) skip making them.
    Returns the held-out figures (see :func:`alpha_figures`), the history, the run time and the
    samples (``"samples"``, for reuse).
    """
    if cfg.target not in TARGETS:
        raise ValueError(f"unknown alpha target {cfg.target!r}, expected one of {TARGETS}")
    if frames is None and not cfg.sequences:
        raise ValueError("alpha training needs at least one sequence")
    if cfg.augment and cfg.zoom > 1 and cfg.crop is None:
        raise ValueError("zoomed training frames differ in size: zoom needs crop windows")
    t0 = time.perf_counter()
    torch.manual_seed(cfg.seed)
    segmenter = segmenter.eval()
    if samples is None:
        train_frames, val_frames = frames if frames is not None else split_frames(cfg)
        report = (
            (lambda what: lambda i, n: progress(what, i, n, {})) if progress else (lambda w: None)
        )  # noqa: E731
        train_samples = make_samples(segmenter, train_frames, cfg, 0, report("samples"))
        val = (
            make_samples(segmenter, val_frames, cfg, 1, report("validation samples"))
            if val_frames
            else []
        )
    else:
        train_samples, val = samples
    n_train_frames = len(train_samples) // max(cfg.samples_per_frame, 1)
    n_val_frames = len(val) // max(cfg.samples_per_frame, 1)
    samples_used = train_samples

    ranged = samples_used[0].inputs is not None if samples_used else False
    channels = samples_used[0].inputs.shape[0] if ranged else 3
    net = (
        EvidenceAlphaNet(cfg.alpha_variant, channels, ranged)
        if cfg.evidence_input
        else make_alpha_net(cfg.alpha_variant, channels, ranged)
    )
    # optional class balance over the whole training set: both target values weigh half
    tw = [sample_target(s, cfg.target, cfg.confidence_weight) for s in samples_used]
    w_sum = sum(float((w * t).sum()) for t, w in tw)
    w_all = sum(float(w.sum()) for _, w in tw)
    del tw
    pos = w_sum / max(w_all, 1e-9)
    w_pos, w_neg = (0.5 / max(pos, 1e-3), 0.5 / max(1 - pos, 1e-3)) if cfg.balance else (1.0, 1.0)
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=max(cfg.epochs, 1))
    rng = np.random.default_rng(cfg.seed)
    history = []
    for epoch in range(cfg.epochs):
        net.train()
        order = rng.permutation(len(samples_used))
        total, count = 0.0, 0
        for b in range(0, len(order), cfg.batch_size):
            x, doubt, target, weight = _batch([samples_used[int(i)] for i in order[b : b + cfg.batch_size]],
                                              cfg.target, cfg.confidence_weight, cfg.crop, rng,
                                              cfg.augment)  # fmt: skip
            a = _alpha(net, x, doubt).clamp(1e-6, 1 - 1e-6)
            w = weight * torch.where(target > 0.5, w_pos, w_neg)
            loss = (
                F.binary_cross_entropy(a, target, reduction="none") * w
            ).sum() / w.sum().clamp_min(1e-9)
            opt.zero_grad()
            loss.backward()
            opt.step()
            total, count = total + float(loss.detach()) * len(x), count + len(x)
        sched.step()
        record = {"epoch": epoch + 1, "loss": total / max(count, 1)}
        history.append(record)
        if progress is not None:
            progress("epoch", epoch + 1, cfg.epochs, record)
    net.eval()
    figures = {"train": alpha_figures(net, samples_used, cfg.target),
               "val": alpha_figures(net, val, cfg.target) if val else {}}  # fmt: skip
    seconds = time.perf_counter() - t0
    extra = {
        "segmenter": segmenter_id,
        "train_config": asdict(cfg),
        "figures": figures,
        "history": history,
        "train_frames": n_train_frames,
        "val_frames": n_val_frames,
        "samples": len(samples_used),
        "seconds": seconds,
        "parameters": count_parameters(net),
    }
    saved = WorkingScale(net, cfg.work_size) if cfg.work_size and not ranged else net
    save_alpha_checkpoint(out_path, saved, cfg.alpha_variant, channels, extra)
    return {"figures": figures, "history": history, "seconds": seconds, "path": str(out_path),
            "parameters": count_parameters(net), "samples": (samples_used, val)}  # fmt: skip


def fit_operating_point(
    clean_alpha: np.ndarray,
    corrupted_alpha: np.ndarray,
    clean_target: float = 0.95,
    scales: np.ndarray | None = None,
) -> dict:
    """The monotone re-map ``α' = σ(scale · logit α + shift)`` that keeps the mean α' of clean
    pixels at ``clean_target`` and, among the ``scales`` tried, gives corrupted pixels the least
    mean α'.

    Args:
        clean_alpha: α of pixels of clean frames, any shape.
        corrupted_alpha: α of corrupted pixels, any shape.
        clean_target: mean α' wanted on clean pixels, in (0, 1).
        scales: slopes to try (default 15 values from 0.5 to 4, geometric).

    Returns:
        ``{"scale", "shift", "clean_target", "mean_alpha_clean", "mean_alpha_corrupted",
        "before": {"mean_alpha_clean", "mean_alpha_corrupted"}}``.
    """
    if not 0 < clean_target < 1:
        raise ValueError(f"clean_target must lie in (0, 1), got {clean_target}")
    clean = np.asarray(clean_alpha, np.float64).reshape(-1)
    bad = np.asarray(corrupted_alpha, np.float64).reshape(-1)
    if clean.size == 0 or bad.size == 0:
        raise ValueError("fitting an operating point needs clean and corrupted pixels")
    from scipy.special import expit, logit

    lc, lb = logit(np.clip(clean, 1e-6, 1 - 1e-6)), logit(np.clip(bad, 1e-6, 1 - 1e-6))

    def mean_sigmoid(z: np.ndarray) -> float:
        return float(np.mean(expit(z)))

    best = None
    for scale in np.geomspace(0.5, 4.0, 15) if scales is None else scales:
        # mean σ(scale·lc + shift) rises with shift
        shift = _bisect_increasing(
            lambda b, scale=scale: mean_sigmoid(scale * lc + b), clean_target, 60
        )
        corrupted = mean_sigmoid(scale * lb + shift)
        if best is None or corrupted < best[2]:
            best = (float(scale), float(shift), corrupted)
    scale, shift, corrupted = best
    return {"scale": scale, "shift": shift, "clean_target": float(clean_target),
            "mean_alpha_clean": mean_sigmoid(scale * lc + shift), "mean_alpha_corrupted": corrupted,
            "before": {"mean_alpha_clean": float(clean.mean()), "mean_alpha_corrupted": float(bad.mean())}}  # fmt: skip


def operating_point_samples(
    net: nn.Module, segmenter: nn.Module, frames: list, cfg: AlphaTrainConfig, salt: int = 2
) -> list[tuple[np.ndarray, Sample]]:
    """``(α (H, W), sample)`` of every frame once clean and ``cfg.samples_per_frame`` times
    corrupted as ``cfg`` draws it (clean samples first)."""
    import dataclasses

    clean_cfg = dataclasses.replace(cfg, corruption_probability=0.0, samples_per_frame=1)
    bad_cfg = dataclasses.replace(cfg, corruption_probability=1.0)
    out = []
    with torch.inference_mode():
        for s in make_samples(segmenter, frames, clean_cfg, salt) + make_samples(
            segmenter, frames, bad_cfg, salt + 1
        ):
            x, doubt, _, _ = _batch([s], "mask")
            out.append((_alpha(net, x, doubt)[0].numpy(), s))
    return out


def operating_point_pixels(
    net: nn.Module, segmenter: nn.Module, frames: list, cfg: AlphaTrainConfig, salt: int = 2
) -> tuple[np.ndarray, np.ndarray]:
    """``(α of the pixels of the clean frames, α of the corrupted pixels of corrupted copies)``
    of :func:`operating_point_samples`."""
    return _split_pixels(operating_point_samples(net, segmenter, frames, cfg, salt))


def _split_pixels(rows: list[tuple[np.ndarray, Sample]]) -> tuple[np.ndarray, np.ndarray]:
    """``(α of the pixels of the clean rows, α of the corrupted pixels of the corrupted rows)``;
    of a LiDAR row only the pixels that hold a point count (as in :func:`alpha_figures` and the
    training loss), so a scan's empty pixels do not pull the clean mean."""
    clean = [a.reshape(-1) if s.valid is None else a[s.valid] for a, s in rows if not s.corrupted]
    bad = [a[s.noise] for a, s in rows if s.corrupted]
    return np.concatenate(clean), np.concatenate(bad) if bad else np.zeros(0)


def _bisect_increasing(
    mean_at, target: float, steps: int, lo: float = -30.0, hi: float = 30.0
) -> float:
    """The ``x`` in ``[lo, hi]`` where the increasing ``mean_at(x)`` reaches ``target`` (bisection)."""
    for _ in range(steps):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if mean_at(mid) < target else (lo, mid)
    return 0.5 * (lo + hi)


FRAME_WEIGHTS = (0.0, 0.5, 1.0, 2.0, 4.0, 8.0, 16.0, 32.0)
FRAME_CENTERS = tuple(np.round(np.arange(0.05, 0.951, 0.05), 2))


def fit_frame_context(
    rows: list[tuple[np.ndarray, Sample]],
    clean_target: float,
    weights: tuple[float, ...] = FRAME_WEIGHTS,
    centers: tuple[float, ...] = FRAME_CENTERS,
    slope: float = 40.0,
    stride: int = 4,
) -> dict:
    """The :class:`~evmap.perception.alpha_net.FrameContext` that best finds both the corrupted
    pixels and the pixels whose label the corruption changed, keeping clean frames at
    ``clean_target``.

    Args:
        rows: ``(α' (H, W), sample)`` with α' already through the operating point (clean and
            corrupted samples of the same frames, :func:`operating_point_samples`).
        clean_target: mean α wanted over the pixels of the clean rows (each candidate's ``lift``
            is bisected to it).
        weights, centers: the grid searched (``weight = 0`` is no frame context).
        slope: fixed steepness of the frame-level step.
        stride: pixel subsampling for the AUROCs.

    Returns:
        ``{"weight", "center", "slope", "lift", "score", "auroc_corrupted", "auroc_changed",
        "before": {"auroc_corrupted", "auroc_changed"}}``; score = the sum of the two AUROCs of
        ``1 − α`` over all pixels of all rows.
    """
    from evmap.mapping.metrics import auroc
    from scipy.special import expit, logit

    if not any(s.corrupted for _, s in rows) or all(s.corrupted for _, s in rows):
        raise ValueError("fitting a frame context needs clean and corrupted samples")
    z = [logit(np.clip(a[::stride, ::stride].astype(np.float64), 1e-6, 1 - 1e-6)) for a, _ in rows]
    share = np.array([1 - float(np.mean(a)) for a, _ in rows])  # c of each row, full resolution
    clean = np.array([not s.corrupted for _, s in rows])
    noise = np.concatenate([s.noise[::stride, ::stride].ravel() for _, s in rows])
    changed = np.concatenate([s.changed[::stride, ::stride].ravel() for _, s in rows])

    def alphas(step: np.ndarray, lift: float, only: np.ndarray | None = None) -> list:
        pick = range(len(rows)) if only is None else np.flatnonzero(only)
        return [expit(z[i] + lift - step[i]) for i in pick]

    def figures(step: np.ndarray, lift: float) -> tuple[float, float]:
        score = 1 - np.concatenate([a.ravel() for a in alphas(step, lift)])
        return auroc(score, noise), auroc(score, changed)

    best = None
    for weight in weights:
        for center in centers if weight > 0 else centers[:1]:
            step = weight * expit(slope * (share - center))

            def clean_mean(lift: float, step=step) -> float:  # rises with the lift
                return float(np.concatenate([a.ravel() for a in alphas(step, lift, clean)]).mean())

            lift = _bisect_increasing(clean_mean, clean_target, 40) if weight > 0 else 0.0
            corrupted, flipped = figures(step, lift)
            if best is None or corrupted + flipped > best[0] + 1e-9:
                best = (corrupted + flipped, weight, center, lift, corrupted, flipped)
    score, weight, center, lift, corrupted, flipped = best
    before = figures(np.zeros(len(rows)), 0.0)
    return {"weight": float(weight), "center": float(center), "slope": float(slope), "lift": float(lift),
            "score": float(score), "auroc_corrupted": corrupted, "auroc_changed": flipped,
            "before": {"auroc_corrupted": before[0], "auroc_changed": before[1]}}  # fmt: skip


def calibrate_alpha_checkpoint(
    path: str | Path,
    out: str | Path,
    segmenter: nn.Module,
    segmenter_id: str,
    frames: list | None = None,
    clean_target: float = 0.95,
    samples_per_frame: int | None = None,
    frame_context: bool = False,
    work_size: int | None = None,
) -> dict:
    """Fit an operating point (:func:`fit_operating_point`) for the α-Net of ``path`` and write
    it with the net to ``out``; with ``frame_context`` also its
    :class:`~evmap.perception.alpha_net.FrameContext` for ``segmenter``
    (:func:`fit_frame_context`: the pixels whose label the segmenter changes are this
    segmenter's). ``work_size``: run the net at that working scale (:class:`WorkingScale`; default:
    the checkpoint's own, if any), its operating point fitted on frames at that scale.

    ``frames`` default to the checkpoint's own held-out frames (the last ``val_fraction`` of the
    sequences of its ``train_config``), corrupted as it was trained. Returns the fit (see
    :func:`fit_operating_point`) plus ``frames``, ``path`` and ``frame`` (the frame-context fit
    or None).
    """
    from .alpha_net import FrameContext, OperatingPoint, apply_operating_point
    from .checkpoint import load_alpha_net

    net, meta = load_alpha_net(path)
    scaled = net.short_side if isinstance(net, WorkingScale) else None
    net = net.inner if scaled else net
    scaled = work_size or scaled
    inner = net.inner if isinstance(net, OperatingPoint) else net
    known = {f.name for f in dataclasses_fields(AlphaTrainConfig)}
    trained = {k: v for k, v in (meta.get("train_config") or {}).items() if k in known}
    if isinstance(trained.get("coverage"), list):
        trained["coverage"] = tuple(trained["coverage"])
    cfg = AlphaTrainConfig(**{"sequences": [], **trained})
    if samples_per_frame is not None:
        cfg.samples_per_frame = samples_per_frame
    cfg.zoom = 1.0  # the operating point is the camera's own: its frames as they were recorded
    if scaled:  # the net runs at its working scale: fit on samples at that scale
        cfg.work_size = scaled
    if frames is None:
        if not cfg.sequences:
            raise ValueError(f"{path}: no training sequences recorded; give the frames to fit on")
        frames = split_frames(cfg)[1]
    if not frames:
        raise ValueError("fitting an operating point needs at least one frame")
    rows = operating_point_samples(inner, segmenter.eval(), frames, cfg)
    fit = fit_operating_point(*_split_pixels(rows), clean_target)
    frame = None
    if frame_context:

        def mapped(a: np.ndarray) -> np.ndarray:
            t = torch.as_tensor(a, dtype=torch.float64)
            return apply_operating_point(t, fit["scale"], fit["shift"]).numpy()

        frame = fit_frame_context([(mapped(a), s) for a, s in rows], clean_target)
    extra = {
        k: v
        for k, v in meta.items()
        if k not in ("alpha_variant", "operating_point", "image_channels", "work_size")
    }
    extra["operating_point_fit"] = {
        **fit,
        "segmenter": segmenter_id,
        "frames": len(frames),
        "frame": frame,
    }
    from .checkpoint import save_alpha_checkpoint

    context = (
        None
        if frame is None
        else FrameContext(frame["weight"], frame["center"], frame["slope"], frame["lift"])
    )
    point = OperatingPoint(inner, fit["scale"], fit["shift"], context)
    save_alpha_checkpoint(out, WorkingScale(point, scaled) if scaled else point,
                          meta["alpha_variant"], meta.get("image_channels", 3), extra)  # fmt: skip
    return {**fit, "frames": len(frames), "path": str(out), "frame": frame}
