"""The recording's own normal (``map-build --alpha-reference recording``): the image α-Net reads
this camera's statistics as the training camera's.

An image α-Net (:class:`~evmap.perception.alpha_net.ContextAlphaNet` and the maxima of them)
judges a pixel by local statistics — high-pass energy, local contrast, gradient energy per
direction — whose levels are a property of the camera as much as of the frame: a rendered camera
(Replica) has no sensor noise and smooth flat walls, a downsized image more detail per pixel, a
compressed photo less. Read in the training camera's absolute terms (the 7-Scenes kitchen), a
clean frame of another camera looks blurred or foggy, and is distrusted (clean α 0.48 on Replica).

Test-time adaptation of the net's input: each energy channel of the 2×2-pooled statistics is
mapped, monotonically, from the recording's distribution to the training camera's (quantile
matching on :data:`QUANTILES`; beyond the outer quantiles multiplicatively, so 0 stays 0 and an
energy twice the recording's highest stays twice the training camera's highest). Only the part of
the difference beyond the training camera's own spread is mapped: each quantile's log ratio is
shrunk towards 0 by the channel's *band* — the farthest any single training frame lies from the
training camera's pooled quantiles (:func:`fit_training_statistics`; ≈ 0.25, a factor 1.3, on the
kitchen). A recording that differs from the training camera no more than the training camera's
own frames do keeps the α as trained; a rendered camera with 4–5× less texture energy is lifted
by the rest. The colour channels, the anisotropy and the colour-noise energy are not mapped:
exposure is physics, not a camera's style, and noise in the colour channels is what the colour
part detects. A frame that
looks like the recording's normal then looks like a clean training frame; a departure from it —
blur, noise, fog, a dark or bright frame — is still one, now measured from this camera's normal.

The recording's distribution (:class:`RecordingReference`) is read off the recording itself,
label-free, before fusing: the quantile functions of frames sampled evenly over it, and for each
frame the element-wise median of the samples within ``window`` frames of it. Guards:

- *a burst (at the start or anywhere)*: a median over samples spread over the recording; a sample
  more than a factor of 2 (:data:`DEPARTURE`) away from the median of its window is a departure,
  left out, and the median taken again — so a burst covering fewer than half of a window's
  samples never becomes the normal;
- *a slow change of lighting*: the window (:data:`WINDOW` frames) moves with the frame, so the
  normal follows a change slower than the window;
- *a recording corrupted throughout*: it is its own normal — a camera cannot be told from a
  corruption that never ends — and the run says so: the fixed α-Net's mean α over the samples is
  reported (``metrics.json → references.alpha_reference``) and a warning is given when it is below
  :data:`DISTRUSTED_NORMAL` (build such a recording with ``--alpha-reference fixed``).

:class:`ReferencedAlpha` runs an α-Net on a frame with its window's map: the compiled statistics,
the map (compiled, in place: ≈ 3–6 ms at 640×480 on 2 cores) and the same pooled tail as the
fixed α (≈ 45 ms there).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Final

import numpy as np
import torch
from evmap.base.compiled import HAVE_NUMBA, compiled_on_first_use
from torch import nn

QUANTILES: Final[np.ndarray] = np.linspace(0.02, 0.98, 25)
"""The probabilities a statistic's distribution is matched at."""

CHANNELS: Final[tuple[str, ...]] = (
    "red", "green", "blue", "high_pass", "contrast", "dir_0", "dir_45", "dir_90", "dir_135",
    "anisotropy", "chroma",
)  # fmt: skip
"""The names of the statistics of the fullest :class:`~evmap.perception.alpha_features.StatisticsPlan`,
in its order (a plan without the directional energies lacks ``dir_*`` and ``anisotropy``)."""

MAPPED: Final[tuple[str, ...]] = ("high_pass", "contrast", "dir_0", "dir_45", "dir_90", "dir_135")
"""The energy channels the reference maps (see the module docstring)."""

WINDOW: Final[int] = 150
"""Frames either side of a frame whose samples make its reference."""

DEPARTURE: Final[float] = math.log(2.0)
"""A sample whose quantiles lie more than this (natural log of a ratio) from its window's median
in some channel is a departure (the median over the quantiles of the absolute log ratio)."""

DISTRUSTED_NORMAL: Final[float] = 0.5
"""Below this mean fixed α over the samples, the run warns that its normal is one the fixed α-Net
distrusts (a recording corrupted throughout would look so)."""

MAX_SAMPLES_SPACING: Final[int] = 10
"""Samples are taken at most this many frames apart (and at least 16 over a shorter recording)."""

MAX_SAMPLES: Final[int] = 256
"""At most this many samples (a longer recording's are spaced further apart)."""

MEASURED_SAMPLES: Final[int] = 8
"""Samples whose fixed and referenced α :meth:`ReferencedAlpha.build` measures (evenly chosen)."""

_KNOTS: Final[int] = 32  # the compiled map's padded knot count (≥ len(QUANTILES) + 1, a power of 2)
_EPS: Final[float] = 1e-4  # energies are ≈ 1e-3 … 1: the log ratio's floor
_STRIDE: Final[int] = 3  # every 3rd pooled value enters a frame's quantiles


def plan_channels(plan) -> list[str]:
    """The channel names of a :class:`~evmap.perception.alpha_features.StatisticsPlan`, in order."""
    names = list(CHANNELS[:5])
    if plan.directional:
        names += list(CHANNELS[5:10])
    if plan.chroma:
        names.append("chroma")
    return names


def frame_quantiles(pooled: torch.Tensor | np.ndarray, plan, names=MAPPED) -> np.ndarray:
    """``(len(names'), len(QUANTILES))`` float64: the quantiles of the channels ``names`` (those
    ``plan`` has) of one frame's pooled statistics ``(1, C, h, w)``."""
    order = plan_channels(plan)
    values = np.asarray(pooled, dtype=np.float32)[0]
    rows = [values[order.index(n)].reshape(-1)[::_STRIDE] for n in names if n in order]
    return np.quantile(np.stack(rows).astype(np.float64), QUANTILES, axis=1).T


def sample_positions(n: int) -> list[int]:
    """Positions (into a run's ``n`` frames) of the frames sampled for its reference: evenly
    spaced, at most :data:`MAX_SAMPLES_SPACING` apart, 16 or more where there are that many,
    the first and last frame included."""
    if n <= 0:
        return []
    spacing = max(1, min(MAX_SAMPLES_SPACING, (n - 1) // 15), math.ceil(n / (MAX_SAMPLES - 1)))
    out = list(range(0, n, spacing))
    return out if out[-1] == n - 1 else [*out, n - 1]


class StatisticsMap:
    """The monotone per-channel map of pooled statistics from a recording's quantiles to the
    training camera's (see the module docstring).

    Args:
        recording, training: ``(M, len(QUANTILES))`` quantiles of the mapped channels, in the
            order of ``channels``.
        channels: the indices of those channels in the pooled statistics.
    """

    def __init__(self, recording: np.ndarray, training: np.ndarray, channels: list[int]) -> None:
        r = np.maximum.accumulate(np.asarray(recording, np.float64), axis=-1)
        self.recording = r = r + 1e-9 * np.arange(r.shape[-1])  # strictly increasing for np.interp
        self.training = t = np.asarray(training, np.float64)
        self.channels = list(channels)
        if r.shape != t.shape or len(self.channels) != len(t):
            raise ValueError("recording and training quantiles must have one row per mapped channel")
        # the tails' gains, and the knots as the compiled map reads them (padded, with slopes)
        self.lo, self.hi = t[:, 0] / np.maximum(r[:, 0], _EPS), t[:, -1] / np.maximum(r[:, -1], _EPS)
        q = r.shape[1]
        self._xs, self._ys = np.full((len(r), _KNOTS), np.inf), np.zeros((len(r), _KNOTS))
        self._xs[:, :q], self._ys[:, :q] = r, t
        self._slopes = np.zeros((len(r), _KNOTS))
        self._slopes[:, : q - 1] = np.diff(t, axis=1) / np.diff(r, axis=1)

    def map_values(self, row: int, v: np.ndarray) -> np.ndarray:
        """Mapped values (float32) of channel row ``row`` for values ``v``."""
        r, t = self.recording[row], self.training[row]
        out = np.interp(v, r, t)
        lo, hi = v < r[0], v > r[-1]
        out[lo] = v[lo] * self.lo[row]
        out[hi] = t[-1] + (v[hi] - r[-1]) * self.hi[row]
        return out.astype(np.float32)

    def apply(self, pooled: torch.Tensor, in_place: bool = False) -> torch.Tensor:
        """``pooled (B, C, h, w)`` float32 with its mapped channels mapped: a new tensor, or
        ``pooled`` itself with ``in_place`` (compiled where numba is, :meth:`map_values` otherwise)."""
        out = pooled.detach().float().cpu().numpy()
        if not in_place or not out.flags.writeable or not out.flags.c_contiguous:
            out = np.ascontiguousarray(out).copy()
        if HAVE_NUMBA:
            _map_compiled()(out, np.asarray(self.channels, np.int64), self._xs, self._ys, self._slopes,
                            self.lo, self.hi)  # fmt: skip
        else:
            for row, c in enumerate(self.channels):
                out[:, c] = self.map_values(row, out[:, c])
        return torch.from_numpy(out)


def _map_loop(values, channels, xs, ys, slopes, lo, hi):  # pragma: no cover - compiled
    """In place: ``values (B, C, h, w)`` float32, channel ``channels[m]`` through the piecewise
    linear map of knots ``xs[m] → ys[m]`` with ``slopes[m]`` between them (``np.interp``; ``xs``
    padded with +inf to 32 knots),
    ``v·lo[m]`` below and ``ys[m, -1] + (v − last)·hi[m]`` above them. The knot is found by a
    branch-free binary search (a data-dependent branch per halving costs more than the rest)."""
    nb, _, h, w = values.shape
    q = xs.shape[1]
    for m in range(len(channels)):
        c = channels[m]
        n = 0
        while n + 1 < q and np.isfinite(xs[m, n + 1]):
            n += 1  # the last real knot
        first, last = xs[m, 0], xs[m, n]
        for b in range(nb):
            for i in range(h):
                for j in range(w):
                    v = values[b, c, i, j]
                    a = 0
                    half = 16
                    while half > 0:
                        a += half * (xs[m, a + half] <= v)
                        half //= 2
                    a = min(a, n - 1)
                    out = ys[m, a] + (v - xs[m, a]) * slopes[m, a]
                    if v < first:
                        out = v * lo[m]
                    elif v > last:
                        out = ys[m, n] + (v - last) * hi[m]
                    values[b, c, i, j] = out


_map_compiled = compiled_on_first_use(_map_loop, nogil=True)


def load_training_statistics(path: str | Path) -> dict[str, np.ndarray]:
    """``{channel: quantiles (len(QUANTILES),)}`` of a training camera's statistics file (written
    by :func:`fit_training_statistics`), and ``{"band:" + channel: (1,)}`` its bands (0 where the
    file has none).

    Raises:
        ValueError: the file is unreadable or its quantiles are not those of :data:`QUANTILES`.
    """
    p = Path(path)
    try:
        doc = json.loads(p.read_text())
        q = np.asarray(doc["quantiles"], np.float64)
        stats = {k: np.asarray(v, np.float64) for k, v in doc["channels"].items()}
        bands = {f"band:{k}": np.array([float(v)]) for k, v in doc.get("bands", {}).items()}
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
        raise ValueError(f"{p}: not a training statistics file ({type(exc).__name__}: {exc})") from None
    if q.shape != QUANTILES.shape or not np.allclose(q, QUANTILES):
        raise ValueError(f"{p}: quantiles {q.tolist()[:3]}… are not evmap's {QUANTILES.tolist()[:3]}…")
    if any(v.shape != QUANTILES.shape or not np.all(np.isfinite(v)) for v in stats.values()):
        raise ValueError(f"{p}: each channel needs {len(QUANTILES)} finite quantiles")
    if any(not (np.isfinite(v[0]) and v[0] >= 0) for v in bands.values()):
        raise ValueError(f"{p}: bands must be finite and >= 0")
    return {**stats, **bands}


def banded(recording: np.ndarray, training: np.ndarray, band: float) -> np.ndarray:
    """The quantiles a channel is mapped to: ``training`` (Q,) where it lies beyond ``band``
    (natural log) of ``recording`` (Q,), brought ``band`` closer to it; ``recording`` itself
    within the band (kept increasing)."""
    g = np.log((training + _EPS) / (recording + _EPS))
    g = np.sign(g) * np.maximum(np.abs(g) - band, 0.0)
    return np.maximum.accumulate(np.maximum((recording + _EPS) * np.exp(g) - _EPS, 0.0))


@dataclass
class RecordingReference:
    """A recording's normal: the mapped channels' quantiles of its sampled frames.

    Attributes:
        frames: ``(S,)`` sequence indices of the samples.
        quantiles: ``(S, M, len(QUANTILES))`` each sample's :func:`frame_quantiles`.
        channels: the M channel names.
        window: frames either side of a frame whose samples make its reference.
        alpha_fixed, alpha_referenced: mean α of the samples under the fixed and the referenced
            α (None when not measured).
    """

    frames: np.ndarray
    quantiles: np.ndarray
    channels: tuple[str, ...]
    window: int = WINDOW
    alpha_fixed: float | None = None
    alpha_referenced: float | None = None
    _cache: dict = field(default_factory=dict, init=False, repr=False)

    def __post_init__(self) -> None:
        self.frames = np.asarray(self.frames, np.int64)
        self.quantiles = np.asarray(self.quantiles, np.float64)
        s = len(self.frames)
        if s == 0 or self.quantiles.shape != (s, len(self.channels), len(QUANTILES)):
            raise ValueError(f"a reference needs one ({len(self.channels)}, {len(QUANTILES)}) quantile "
                             f"array per sampled frame, got {self.quantiles.shape} for {s} frames")  # fmt: skip
        if not np.all(np.isfinite(self.quantiles)):
            raise ValueError("the reference's quantiles must be finite")

    def window_of(self, index: int) -> np.ndarray:
        """The samples (their positions) whose frames lie within ``window`` of ``index``; the
        nearest one where none does."""
        d = np.abs(self.frames - int(index))
        sel = np.flatnonzero(d <= self.window)
        return sel if len(sel) else np.array([int(np.argmin(d))])

    def normal(self, index: int) -> tuple[np.ndarray, np.ndarray]:
        """``(quantiles (M, len(QUANTILES)), departed)`` at frame ``index``: the median of its
        window's samples without the departures (``departed``: their positions)."""
        sel = self.window_of(index)
        med = np.median(self.quantiles[sel], axis=0)
        dist = departure(self.quantiles[sel], med)
        kept = sel[dist <= DEPARTURE]
        if 0 < len(kept) < len(sel):
            med = np.median(self.quantiles[kept], axis=0)
        return med, sel[dist > DEPARTURE]

    def departed(self) -> list[int]:
        """Sequence indices of the samples that are a departure in their own frame's window."""
        return [int(f) for j, f in enumerate(self.frames) if j in set(self.normal(int(f))[1].tolist())]

    def map_at(self, index: int, training: dict[str, np.ndarray], order: list[str]) -> StatisticsMap:
        """The :class:`StatisticsMap` of frame ``index`` for pooled statistics whose channels are
        named ``order``, to the training camera's ``training`` quantiles."""
        sel = tuple(self.window_of(index).tolist())
        key = (sel, tuple(order))
        if key not in self._cache:
            med, _ = self.normal(index)
            rows = [j for j, n in enumerate(self.channels) if n in order and n in training]
            target = [banded(med[j], training[self.channels[j]], float(training.get(f"band:{self.channels[j]}", [0.0])[0]))
                      for j in rows]  # fmt: skip
            self._cache[key] = StatisticsMap(med[rows], np.stack(target), [order.index(self.channels[j]) for j in rows])
        return self._cache[key]

    def to_json(self) -> dict:
        """The reference as saved in ``map.npz`` and ``metrics.json`` (``references.alpha_reference``)."""
        out = {"frames": self.frames.tolist(), "channels": list(self.channels), "window": int(self.window),
               "quantiles": self.quantiles.tolist(), "departed_samples": self.departed()}  # fmt: skip
        if self.alpha_fixed is not None:
            out["mean_alpha_fixed"] = round(float(self.alpha_fixed), 4)
        if self.alpha_referenced is not None:
            out["mean_alpha_referenced"] = round(float(self.alpha_referenced), 4)
        return out

    @classmethod
    def from_json(cls, doc: dict) -> RecordingReference:
        """The reference of :meth:`to_json`.

        Raises:
            ValueError: ``doc`` is not one (missing keys, wrong shapes, unknown channels).
        """
        try:
            channels = tuple(str(c) for c in doc["channels"])
            ref = cls(np.asarray(doc["frames"]), np.asarray(doc["quantiles"], np.float64), channels,
                      int(doc.get("window", WINDOW)), doc.get("mean_alpha_fixed"),
                      doc.get("mean_alpha_referenced"))  # fmt: skip
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"not an alpha reference ({type(exc).__name__}: {exc})") from None
        if not set(channels) <= set(MAPPED) or ref.window < 0:
            raise ValueError(f"not an alpha reference (channels {list(channels)}, window {ref.window})")
        return ref


def departure(samples: np.ndarray, median: np.ndarray, per_channel: bool = False) -> np.ndarray:
    """``(S,)``: per sample ``(S, M, Q)``, the largest over channels of the median over quantiles of
    ``|log((s + ε) / (median + ε))|`` (``per_channel``: ``(S, M)``, each channel's)."""
    ratio = np.median(np.abs(np.log((samples + _EPS) / (median[None] + _EPS))), axis=-1)
    return ratio if per_channel else ratio.max(axis=-1)


class ReferencedAlpha:
    """An image α-Net run with a recording's reference.

    Args:
        alpha_net: an α-Net made of context nets (:func:`evmap.perception.alpha_features.split_alpha`),
            bare or in :class:`~evmap.perception.onnx_runtime.OnnxAccelerated`.
        training: the training camera's quantiles (:func:`load_training_statistics`).

    Raises:
        ValueError: ``alpha_net`` is not one, or reads no mapped channel.
    """

    def __init__(self, alpha_net: nn.Module, training: dict[str, np.ndarray]) -> None:
        from .alpha_features import split_alpha
        from .onnx_runtime import OnnxAccelerated

        self.accelerated = alpha_net if isinstance(alpha_net, OnnxAccelerated) and alpha_net.pooled is not None else None
        self.tail = self.accelerated.pooled if self.accelerated is not None else split_alpha(alpha_net)
        if self.tail is None:
            raise ValueError("the recording reference needs an image alpha-net of context nets "
                             "(this one reads the evidence, a range image or other statistics)")  # fmt: skip
        self.plan, self.training = self.tail.plan, training
        self.order = plan_channels(self.plan)
        self.channels = tuple(n for n in MAPPED if n in self.order and n in training)
        if not self.channels:
            raise ValueError("the training statistics name none of the channels this alpha-net reads")
        self.reference: RecordingReference | None = None

    def statistics(self, x: torch.Tensor) -> torch.Tensor:
        """The pooled statistics ``(1, C, h, w)`` of the α-Net's input ``x (1, 3, H, W)``."""
        from .alpha_features import pooled_statistics

        if x.shape[1] != 3:
            raise ValueError(f"the recording reference reads RGB images, got {x.shape[1]} channels")
        return pooled_statistics(x.cpu(), self.plan)

    def from_pooled(self, pooled: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
        """α ``(1, H, W)`` from pooled statistics (onnxruntime's tail where it runs)."""
        if self.accelerated is not None:
            return self.accelerated.alpha_from_pooled(pooled, size)
        return self.tail(pooled, size).clamp(0, 1)

    @torch.inference_mode()
    def build(self, frames, count: int, window: int = WINDOW) -> RecordingReference:
        """The :class:`RecordingReference` of ``count`` sampled frames: ``frames`` yields
        ``(sequence index, x (1, 3, H, W))`` in the recording's order. Also measures the mean
        fixed and referenced α of :data:`MEASURED_SAMPLES` of them (the pooled statistics of
        those only are kept meanwhile)."""
        idx, qs, kept = [], [], []
        every = max(1, math.ceil(count / MEASURED_SAMPLES))
        for j, (i, x) in enumerate(frames):
            pooled = self.statistics(x)
            idx.append(int(i))
            qs.append(frame_quantiles(pooled, self.plan, self.channels))
            if j % every == 0:
                kept.append((int(i), pooled, (int(x.shape[-2]), int(x.shape[-1]))))
        if not idx:
            raise ValueError("no frame to read a reference off")
        # rounded as saved, so a run handed this reference (--references) maps bit for bit alike
        ref = RecordingReference(np.array(idx), np.round(np.stack(qs), 7), self.channels, window)
        self.reference = ref
        fixed = [float(self.from_pooled(p, s).mean()) for _, p, s in kept]
        referenced = [float(self.from_pooled(self._map(i).apply(p), s).mean()) for i, p, s in kept]
        ref.alpha_fixed, ref.alpha_referenced = float(np.mean(fixed)), float(np.mean(referenced))
        return ref

    def _map(self, index: int) -> StatisticsMap:
        if self.reference is None:
            raise ValueError("no recording reference: build or set one first")
        return self.reference.map_at(index, self.training, self.order)

    def __call__(self, x: torch.Tensor, index: int) -> torch.Tensor:
        """α ``(1, H, W)`` of frame ``index`` of the recording, input ``x (1, 3, H, W)``."""
        pooled = self.statistics(x)  # a fresh array: mapped in place
        return self.from_pooled(self._map(index).apply(pooled, in_place=True), (int(x.shape[-2]), int(x.shape[-1])))


def fit_training_statistics(sequence: str, frames: str, out: str | Path) -> dict:
    """Write the training camera's statistics file: the quantiles of every statistic of the
    fullest plan over the frames ``frames`` (a ``START:STOP:STEP`` range) of ``sequence``, pooled
    over those frames. Returns the document."""
    from evmap.datasets import open_sequence

    from .alpha_features import StatisticsPlan, pooled_statistics
    from .segmenter import make_input

    plan = StatisticsPlan(True, True)
    seq = open_sequence(sequence)
    start, stop, step = (int(v) if v else None for v in (frames.split(":") + ["", ""])[:3])
    used = range(start or 0, min(stop or len(seq), len(seq)), step or 1)
    rows: list[list[np.ndarray]] = [[] for _ in CHANNELS]
    per_frame = []
    for i in used:
        pooled = pooled_statistics(make_input(torch.tensor(seq[i].rgb)[None]), plan)
        per_frame.append(frame_quantiles(pooled, plan))
        for c in range(len(CHANNELS)):
            rows[c].append(pooled.numpy()[0, c].reshape(-1)[::_STRIDE])
    pooled_q = {n: np.round(np.quantile(np.concatenate(r).astype(np.float64), QUANTILES), 7)
                for n, r in zip(CHANNELS, rows, strict=True)}  # fmt: skip
    # a channel's band: the farthest one training frame lies from the pooled quantiles
    frames_q = np.stack(per_frame)  # (F, len(MAPPED), Q)
    spread = departure(frames_q, np.stack([pooled_q[n] for n in MAPPED]), per_channel=True)
    doc = {"camera": f"{sequence} frames {frames} ({len(used)} frames)", "quantiles": QUANTILES.tolist(),
           "channels": {n: q.tolist() for n, q in pooled_q.items()},
           "bands": {n: round(float(spread[:, j].max()), 4) for j, n in enumerate(MAPPED)}}  # fmt: skip
    Path(out).write_text(json.dumps(doc, indent=1) + "\n")
    return doc


if __name__ == "__main__":  # pragma: no cover - the shipped file's recipe
    import argparse

    ap = argparse.ArgumentParser(description="Fit a training camera's alpha statistics file.")
    ap.add_argument("sequence")
    ap.add_argument("--frames", default="0:100:5")
    ap.add_argument("--out", required=True)
    a = ap.parse_args()
    print(fit_training_statistics(a.sequence, a.frames, a.out)["camera"])
