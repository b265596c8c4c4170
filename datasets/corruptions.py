"""Sensor corruptions in the style of KITTI-C / ImageNet-C, 5 severities each, with exact noise masks.

Each corruption applies to the whole frame (``region="full"``) or to random contiguous regions
(``region="patches"``, covering about ``coverage`` of the frame) and returns the frame with
``noise_mask`` set to True exactly where it changed the data (OR-ed with any earlier mask).

Camera: ``gaussian_noise``, ``motion_blur``, ``fog`` (depth-dependent when depth exists), ``dark``,
``overexposure`` (abnormal illumination), ``depth_holes``, ``depth_noise``.
LiDAR: ``beam_dropout`` (whole beams removed; their points leave the frame, the mask marks nothing
since no remaining point is altered), ``lidar_noise`` (range jitter).
"""

from __future__ import annotations

from collections.abc import Sequence as Seq

import numpy as np
import numpy.typing as npt
from scipy.ndimage import gaussian_filter
from scipy.signal import fftconvolve

from .frame import BaseSequence, DatasetError, Frame, Sequence

RGB_CORRUPTIONS: tuple[str, ...] = ("gaussian_noise", "motion_blur", "fog", "dark", "overexposure")
DEPTH_CORRUPTIONS: tuple[str, ...] = ("depth_holes", "depth_noise")
LIDAR_CORRUPTIONS: tuple[str, ...] = ("beam_dropout", "lidar_noise")
CORRUPTIONS: tuple[str, ...] = RGB_CORRUPTIONS + DEPTH_CORRUPTIONS + LIDAR_CORRUPTIONS

# Severity tables (index = severity − 1)
_NOISE_SIGMA = (0.08, 0.12, 0.18, 0.26, 0.38)  # fraction of the 0..1 range (ImageNet-C)
_BLUR_LENGTH = (0.015, 0.025, 0.04, 0.06, 0.08)  # fraction of the image width
_FOG_BETA = (0.15, 0.3, 0.5, 0.75, 1.1)  # extinction per metre
_FOG_TRANSMISSION = (0.8, 0.65, 0.5, 0.38, 0.25)  # without depth
_DARK_GAIN = (0.55, 0.4, 0.28, 0.18, 0.1)
_OVER_GAIN = (1.6, 2.0, 2.6, 3.3, 4.2)
_HOLE_FRACTION = (0.1, 0.2, 0.35, 0.5, 0.7)  # of the region
_DEPTH_SIGMA = (0.003, 0.006, 0.012, 0.024, 0.048)  # × depth² (metres)
_BEAM_DROP = (0.1, 0.2, 0.35, 0.5, 0.7)
_LIDAR_SIGMA = (0.02, 0.04, 0.07, 0.1, 0.15)  # metres


def blob_mask(
    shape: tuple[int, ...], fraction: float, rng: np.random.Generator, sigma: float
) -> npt.NDArray[np.bool_]:
    """Contiguous random blobs covering exactly ``round(fraction · size)`` cells of ``shape``.

    A smoothed Gaussian random field (sigma in cells) thresholded at its quantile.
    """
    field = gaussian_filter(rng.standard_normal(shape), sigma, mode="wrap")
    n = int(round(fraction * field.size))
    mask = np.zeros(field.size, dtype=bool)
    mask[np.argsort(-field, axis=None, kind="stable")[:n]] = True
    return mask.reshape(shape)


def _check(kind: str, severity: int, region: str) -> int:
    if kind not in CORRUPTIONS:
        raise DatasetError(f"unknown corruption {kind!r} (known: {', '.join(CORRUPTIONS)})")
    if not 1 <= int(severity) <= 5:
        raise DatasetError(f"corruption severity must be 1..5, got {severity}")
    if region not in ("full", "patches"):
        raise DatasetError(f"corruption region must be 'full' or 'patches', got {region!r}")
    return int(severity) - 1


def _region(
    shape: tuple[int, ...], region: str, coverage: float, rng: np.random.Generator
) -> np.ndarray:
    if region == "full":
        return np.ones(shape, dtype=bool)
    return blob_mask(shape, coverage, rng, sigma=max(shape) / 12)


def _area(shape, region: str, coverage: float, rng: np.random.Generator, given) -> np.ndarray:
    if given is None or region == "full":
        return _region(shape, region, coverage, rng)
    given = np.asarray(given, dtype=bool)
    if given.shape != tuple(shape):
        raise DatasetError(f"corruption area {given.shape} does not match the frame {tuple(shape)}")
    return given


def _merge_mask(frame: Frame, changed: np.ndarray) -> np.ndarray:
    return changed if frame.noise_mask is None else (frame.noise_mask | changed)


def _motion_kernel(length: int, angle: float) -> np.ndarray:
    k = np.zeros((length, length))
    c = (length - 1) / 2
    for t in np.linspace(-c, c, 4 * length):
        k[int(round(c + t * np.sin(angle))), int(round(c + t * np.cos(angle)))] = 1
    return k / k.sum()


def _rgb_corruption(frame: Frame, kind: str, s: int, rng: np.random.Generator) -> np.ndarray:
    img = frame.rgb.astype(np.float64) / 255.0
    if kind == "gaussian_noise":
        out = img + rng.normal(0, _NOISE_SIGMA[s], img.shape)
    elif kind == "motion_blur":
        length = max(3, int(round(_BLUR_LENGTH[s] * img.shape[1])) | 1)
        kernel = _motion_kernel(length, rng.uniform(0, np.pi))
        # = scipy.ndimage.convolve(mode="nearest"), by FFT (the kernel is up to 51x51 at 640x480)
        r = length // 2
        padded = np.pad(img, ((r, r), (r, r), (0, 0)), mode="edge")
        out = fftconvolve(padded, kernel[..., None], mode="valid", axes=(0, 1))
    elif kind == "fog":
        depth = frame.depth_m
        if depth is not None:
            d = np.where(
                np.isfinite(depth) & (depth > 0), depth, depth[np.isfinite(depth)].max(initial=10.0)
            )
            trans = np.exp(-_FOG_BETA[s] * d)[..., None]
        else:
            trans = _FOG_TRANSMISSION[s]
        out = img * trans + 0.8 * (1 - trans)
    elif kind == "dark":
        out = (img * _DARK_GAIN[s]) ** 1.2 + rng.normal(0, 0.01, img.shape)
    else:  # overexposure
        out = img * _OVER_GAIN[s] + 0.1 * s
    return np.clip(np.round(np.clip(out, 0, 1) * 255), 0, 255).astype(np.uint8)


def corrupt(
    frame: Frame,
    kind: str,
    severity: int = 3,
    region: str = "full",
    coverage: float = 0.3,
    seed: int | np.random.Generator = 0,
    area: np.ndarray | None = None,
) -> Frame:
    """Apply one corruption to a frame.

    Args:
        frame: a camera frame (rgb and/or depth) or a LiDAR frame (points).
        kind: one of :data:`CORRUPTIONS`.
        severity: 1 (mild) … 5 (severe).
        region: ``"full"`` or ``"patches"`` (random contiguous regions).
        coverage: fraction of the frame the patches cover.
        seed: random seed or generator.
        area: for ``region="patches"`` on images, the patch mask ``(H, W)`` to use instead of
            drawing one (a corruption that stays in one image region over several frames).

    Returns:
        the corrupted frame; ``noise_mask`` is True where data was altered; ``meta["corruption"]``
        records what was applied.
    """
    s = _check(kind, severity, region)
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    meta = {**frame.meta, "corruption": f"{kind}:{severity}:{region}"}
    where = f"frame {frame.index}"

    if kind in RGB_CORRUPTIONS:
        if frame.rgb is None:
            raise DatasetError(f"{where}: corruption {kind!r} needs an RGB image")
        mask = _area(frame.rgb.shape[:2], region, coverage, rng, area)
        rgb = np.where(mask[..., None], _rgb_corruption(frame, kind, s, rng), frame.rgb)
        return frame.with_(rgb=rgb, noise_mask=_merge_mask(frame, mask), meta=meta)

    if kind in DEPTH_CORRUPTIONS:
        if frame.depth_m is None:
            raise DatasetError(f"{where}: corruption {kind!r} needs a depth image")
        depth = frame.depth_m.copy()
        valid = np.isfinite(depth) & (depth > 0)
        area = _area(depth.shape, region, coverage, rng, area)
        if kind == "depth_holes":
            holes = (
                area
                & blob_mask(depth.shape, _HOLE_FRACTION[s], rng, sigma=max(depth.shape) / 60)
                & valid
            )
            depth[holes] = 0.0
            changed = holes
        else:
            changed = area & valid
            noise = rng.normal(0, 1, depth.shape) * _DEPTH_SIGMA[s] * depth.astype(np.float64) ** 2
            depth[changed] = np.maximum(depth[changed] + noise[changed], 1e-3).astype(np.float32)
        return frame.with_(depth_m=depth, noise_mask=_merge_mask(frame, changed), meta=meta)

    if frame.points is None:
        raise DatasetError(f"{where}: corruption {kind!r} needs LiDAR points")
    p = frame.points
    if kind == "beam_dropout":
        from .range_image import spherical_projection

        rows = spherical_projection(p, height=64, width=16).rows
        dropped_beams = rng.uniform(size=64) < _BEAM_DROP[s]
        sector = _lidar_sector(p, region, coverage, rng)
        keep = ~(dropped_beams[rows] & sector)
        pick = lambda a: None if a is None else a[keep]  # noqa: E731
        mask = (
            pick(frame.noise_mask)
            if frame.noise_mask is not None
            else np.zeros(int(keep.sum()), bool)
        )
        return frame.with_(points=p[keep], intensity=pick(frame.intensity), labels=pick(frame.labels),
                           evidence=pick(frame.evidence), noise_mask=mask, meta=meta)  # fmt: skip
    changed = _lidar_sector(p, region, coverage, rng)
    r = np.linalg.norm(p, axis=1, keepdims=True)
    jitter = rng.normal(0, _LIDAR_SIGMA[s], (len(p), 1))
    scale = np.where(changed[:, None], np.maximum(r + jitter, 1e-3) / np.maximum(r, 1e-9), 1.0)
    return frame.with_(
        points=(p * scale).astype(np.float32), noise_mask=_merge_mask(frame, changed), meta=meta
    )


def _lidar_sector(
    points: np.ndarray, region: str, coverage: float, rng: np.random.Generator
) -> np.ndarray:
    if region == "full":
        return np.ones(len(points), dtype=bool)
    yaw = np.arctan2(points[:, 1], points[:, 0])
    start = rng.uniform(-np.pi, np.pi)
    return np.mod(yaw - start, 2 * np.pi) < 2 * np.pi * coverage


class CorruptedSequence(BaseSequence):
    """Corruptions applied on the fly, deterministically per ``(seed, frame index)``.

    Args:
        base: the sequence to corrupt.
        kinds: corruptions to draw from (one per corrupted frame).
        severities: severities to draw from (1..5).
        probability: chance that a frame is corrupted at all.
        region: ``"full"`` or ``"patches"``.
        coverage: patch coverage.
        seed: base seed.
    """

    def __init__(
        self,
        base: Sequence,
        kinds: Seq[str] = RGB_CORRUPTIONS,
        severities: Seq[int] = (1, 2, 3, 4, 5),
        probability: float = 1.0,
        region: str = "patches",
        coverage: float = 0.3,
        seed: int = 0,
    ) -> None:
        for kind in kinds:
            _check(kind, 1, region)
        for sev in severities:
            _check(kinds[0] if kinds else "dark", sev, region)
        if not kinds:
            raise DatasetError("CorruptedSequence needs at least one corruption kind")
        self.base, self.kinds, self.severities = base, tuple(kinds), tuple(severities)
        self.probability, self.region, self.coverage, self.seed = (
            probability,
            region,
            coverage,
            seed,
        )
        self.name = f"{base.name}-corrupted"
        self.class_names = base.class_names

    def __len__(self) -> int:
        return len(self.base)

    def _load(self, i: int) -> Frame:
        frame = self.base[i]
        rng = np.random.default_rng([self.seed, i, 7919])
        if rng.uniform() >= self.probability:
            empty = np.zeros(frame.shape, dtype=bool) if frame.shape is not None else None
            return frame if frame.noise_mask is not None else frame.with_(noise_mask=empty)
        kind = self.kinds[rng.integers(len(self.kinds))]
        severity = self.severities[rng.integers(len(self.severities))]
        return corrupt(frame, kind, severity, self.region, self.coverage, rng)


class BurstCorruptedSequence(BaseSequence):
    """Corruption in bursts: runs of ``burst_len`` consecutive corrupted frames, one corruption
    event (kind, severity, region) per burst — the schedule that can hurt a map, since one
    event covers every view of a surface seen during it.

    ``round(corrupted_fraction · n)`` frames are corrupted, in bursts of ``burst_len`` (the last
    one shorter when the count does not divide); the sequence is cut into one equal segment per
    burst and each burst sits at a random offset in its segment, so bursts do not overlap. Patch positions are
    drawn once per burst and kept for all its frames (a smudge, glare or a failing sensor region
    stays where it is in the image while the camera moves, so the surfaces seen through it are
    seen corrupted again and again); the noise itself is drawn per frame. Frames outside bursts
    are returned unchanged with an all-False mask.

    Args:
        base: the sequence to corrupt.
        kinds: corruptions drawn per burst (see :data:`CORRUPTIONS`).
        severities: severities drawn per burst (1..5).
        corrupted_fraction: share of the frames inside bursts (0..1).
        burst_len: frames per burst (≥ 1).
        region: ``"patches"``, ``"full"`` or ``"mixed"`` (each burst draws one of the two).
        coverage: patch coverage.
        seed: seed of the schedule and of the corruptions.

    Attributes:
        schedule: per frame ``(kind, severity, region)`` or ``None`` for a clean frame.
    """

    def __init__(
        self,
        base: Sequence,
        kinds: Seq[str] = RGB_CORRUPTIONS,
        severities: Seq[int] = (3, 4, 5),
        corrupted_fraction: float = 0.3,
        burst_len: int = 10,
        region: str = "patches",
        coverage: float = 0.3,
        seed: int = 0,
    ) -> None:
        if not kinds:
            raise DatasetError("a burst schedule needs at least one corruption kind")
        if region not in ("patches", "full", "mixed"):
            raise DatasetError(f"burst region must be patches, full or mixed, got {region!r}")
        for kind in kinds:
            _check(kind, 1, "full")
        for sev in severities:
            _check(kinds[0], sev, "full")
        if not 0.0 <= corrupted_fraction <= 1.0:
            raise DatasetError(f"corrupted fraction must be in [0, 1], got {corrupted_fraction}")
        if burst_len < 1:
            raise DatasetError(f"burst length must be >= 1, got {burst_len}")
        self.base, self.coverage, self.seed = base, coverage, seed
        self.name, self.class_names = f"{base.name}-bursts", base.class_names
        n = len(base)
        rng = np.random.default_rng([seed, 104729])
        total = int(round(corrupted_fraction * n))
        lengths = [burst_len] * (total // burst_len) + (
            [total % burst_len] if total % burst_len else []
        )
        self.schedule: list[tuple[str, int, str] | None] = [None] * n
        self.burst_of: list[int] = [-1] * n
        segment = n / max(len(lengths), 1)
        for b, length in enumerate(lengths):
            # one burst per segment, with a clean gap before the next segment when there is room
            lo, hi = int(round(b * segment)), int(round((b + 1) * segment))
            room = hi - lo - length - (1 if b < len(lengths) - 1 else 0)
            start = lo + int(rng.integers(0, max(room, 0) + 1))
            event = (
                str(kinds[rng.integers(len(kinds))]),
                int(severities[rng.integers(len(severities))]),
                region if region != "mixed" else ("patches", "full")[rng.integers(2)],
            )
            for i in range(start, min(start + length, n)):
                self.schedule[i] = event
                self.burst_of[i] = b

    def __len__(self) -> int:
        return len(self.base)

    @property
    def corrupted(self) -> npt.NDArray[np.bool_]:
        """``(n,)`` True for the frames inside a burst."""
        return np.array([e is not None for e in self.schedule], dtype=bool)

    def _load(self, i: int) -> Frame:
        return self.corrupt_frame(i, self.base[i])

    def corrupt_frame(self, i: int, frame: Frame) -> Frame:
        """Frame ``i`` of the base sequence, already loaded, as the schedule corrupts it (for
        callers that need the clean and the corrupted frame without reading it twice)."""
        event = self.schedule[i]
        if event is None:
            empty = np.zeros(frame.shape, dtype=bool) if frame.shape is not None else None
            return frame.with_(noise_mask=empty)
        kind, severity, region = event
        area = None
        if region == "patches" and frame.points is None:
            burst = self.burst_of[i]
            area = _region(
                frame.shape,
                region,
                self.coverage,
                np.random.default_rng([self.seed, burst, 32452843]),
            )
        rng = np.random.default_rng([self.seed, i, 15485863])
        return corrupt(frame, kind, severity, region, self.coverage, rng, area)


class FrameRange(BaseSequence):
    """Frames ``start:stop`` of another sequence (a held-out split of any reader's frames)."""

    def __init__(self, base: Sequence, start: int = 0, stop: int | None = None) -> None:
        n = len(base)
        stop = n if stop is None else stop
        if not 0 <= start < stop <= n:
            raise DatasetError(f"{base.name}: frame range {start}:{stop} outside 0:{n}")
        self.base, self.start, self.stop = base, start, stop
        self.name, self.class_names = f"{base.name}[{start}:{stop}]", base.class_names

    def __len__(self) -> int:
        return self.stop - self.start

    def _load(self, i: int) -> Frame:
        return self.base[self.start + i]


def parse_frame_range(text: str | None) -> tuple[int, int | None]:
    """``"100:150"`` → ``(100, 150)``; ``"100:"`` → ``(100, None)``; None → ``(0, None)``."""
    if not text:
        return 0, None
    lo, sep, hi = str(text).partition(":")
    try:
        start = int(lo or 0)
        if not sep:
            return start, start + 1
        return start, int(hi) if hi else None
    except ValueError:
        raise DatasetError(f"frame range must be START:STOP, got {text!r}") from None
