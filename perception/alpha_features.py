"""The image α-Nets' first step, compiled: the full-resolution statistics of a
:class:`~evmap.perception.alpha_net.ContextAlphaNet` and their 2x2 average in one pass.

A context α-Net spends most of its time not in its convolutions but in the statistics it
computes at full resolution (a 5x5 local standard deviation from 25 shifted differences, 3x3
high-pass energies, 5x5 directional energies) and in the copies between them: on a 640×480 frame
onnxruntime takes ≈ 38 of the shipped two-net α's 54 ms there. :func:`pooled_statistics` computes
them with one numba kernel straight into the half-resolution grid the net's first convolution
reads; the rest of the net (:class:`PooledAlpha`) runs where it ran before (onnxruntime or torch).

The kernel repeats :meth:`ContextAlphaNet.statistics` term by term (same windows, same border
rules, the local standard deviation from differences to the centre pixel, as there) in float32;
it agrees with the torch reference to float rounding (≤ 1e-5, tested), so α does not move. Where
numba is missing the torch reference runs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from evmap.base.compiled import HAVE_NUMBA, compiled_on_first_use
from torch import nn

from .alpha_net import (ALPHA_EPS, DIRECTIONAL_FEATURES, ContextAlphaNet, MaxAlpha, OperatingPoint, apply_operating_point,
                        pad_to_four)


@dataclass(frozen=True)
class StatisticsPlan:
    """Which statistics an image α-Net reads: the 3 colour channels, high-pass energy and local
    contrast always, then the directional energies (5) and the colour energy (1) when any part
    reads them — in that order, so each part reads a subset (:attr:`PooledAlpha.channels`)."""

    directional: bool
    chroma: bool

    @property
    def channels(self) -> int:
        return 5 + DIRECTIONAL_FEATURES * self.directional + int(self.chroma)


def _parts(net: nn.Module) -> list[tuple[OperatingPoint | None, ContextAlphaNet]] | None:
    """``[(operating point or None, context net)]`` of an image α-Net built from context nets
    (a bare one, one behind an operating point, or a :class:`MaxAlpha` of such); None otherwise."""
    parts = list(net.parts) if isinstance(net, MaxAlpha) else [net]
    out = []
    for p in parts:
        op = p if isinstance(p, OperatingPoint) else None
        inner = p.inner if op is not None else p
        if type(inner) is not ContextAlphaNet or inner.refine or inner.range_input:
            return None
        if inner.local[0].in_channels != 3 + 2 + DIRECTIONAL_FEATURES * inner.directional + int(inner.chroma):
            return None  # statistics of an input with more than the three colour channels
        out.append((op, inner))
    return out


class PooledAlpha(nn.Module):
    """Everything of an image α-Net after its pooled statistics: ``forward(pooled, size)`` →
    α ``(B, H, W)``, the same α as the net on the image (its parts' operating points and maximum
    included). Built by :func:`split_alpha`."""

    uses_evidence = False

    def __init__(self, parts: list[tuple[OperatingPoint | None, ContextAlphaNet]], plan: StatisticsPlan) -> None:
        super().__init__()
        self.plan = plan
        self.nets = nn.ModuleList([net for _, net in parts])
        self.points = [None if op is None else (op.scale, op.shift, op.frame) for op, _ in parts]
        self.channels = [self._channels(net) for net in self.nets]

    def _channels(self, net: ContextAlphaNet) -> list[int]:
        idx = list(range(5))
        if net.directional:
            idx += list(range(5, 5 + DIRECTIONAL_FEATURES))
        if net.chroma:
            idx.append(self.plan.channels - 1)
        return idx

    def forward(self, pooled: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
        if any(p is not None and p[2] is not None for p in self.points):  # a frame context
            out = None
            for net, point, idx in zip(self.nets, self.points, self.channels, strict=True):
                a = net.from_pooled(_select(pooled, idx), size)
                a = a if point is None else apply_operating_point(a, *point)
                out = a if out is None else torch.maximum(out, a)
            return out
        # σ is monotone and logit(σ(z)) = z: the parts' operating points and their maximum act
        # on the logits, and one sigmoid follows (the same α to float rounding)
        top = None
        bound = math.log((1 - ALPHA_EPS) / ALPHA_EPS)
        for net, point, idx in zip(self.nets, self.points, self.channels, strict=True):
            z = net.logit_from_pooled(_select(pooled, idx), size)
            if point is not None:
                z = point[0] * z.clamp(-bound, bound) + point[1]
            top = z if top is None else torch.maximum(top, z)
        return torch.sigmoid(top)


def _select(pooled: torch.Tensor, idx: list[int]) -> torch.Tensor:
    """The channels ``idx`` of ``pooled (B, C, h, w)`` (a slice where they are consecutive)."""
    if idx == list(range(idx[0], idx[-1] + 1)):
        return pooled if len(idx) == pooled.shape[1] else pooled[:, idx[0] : idx[-1] + 1]
    return pooled[:, idx]


def split_alpha(net: nn.Module) -> PooledAlpha | None:
    """The :class:`PooledAlpha` of an image α-Net made of context nets (see :func:`_parts`), or
    None for any other α-Net (it then runs whole)."""
    parts = _parts(net)
    if not parts:
        return None
    plan = StatisticsPlan(any(n.directional for _, n in parts), any(n.chroma for _, n in parts))
    return PooledAlpha(parts, plan)


def pooled_statistics(x: torch.Tensor, plan: StatisticsPlan) -> torch.Tensor:
    """The 2x2 average ``(B, C, ⌈H/4⌉·2, ⌈W/4⌉·2)`` of the padded statistics of ``x (B, 3, H, W)``
    (RGB in [0, 1]) that ``plan`` names (:meth:`ContextAlphaNet.padded_statistics`), compiled
    where numba is (:func:`pooled_statistics_reference` otherwise)."""
    if not HAVE_NUMBA or x.device.type != "cpu":
        return pooled_statistics_reference(x, plan)
    rgb = x.detach().float().contiguous().numpy()
    h, w = rgb.shape[-2:]
    out = np.empty((rgb.shape[0], plan.channels, (h + (-h) % 4) // 2, (w + (-w) % 4) // 2), np.float32)
    for b in range(rgb.shape[0]):
        _run_pooled(rgb[b], plan, out[b])
    return torch.from_numpy(out)


def pooled_statistics_reference(x: torch.Tensor, plan: StatisticsPlan) -> torch.Tensor:
    """:func:`pooled_statistics` by the α-Net's own torch code (the reference)."""
    f = ContextAlphaNet.statistics(x.float(), plan.directional, False, plan.chroma)
    return torch.nn.functional.avg_pool2d(pad_to_four(f), 2)


def _run_pooled(rgb: np.ndarray, plan: StatisticsPlan, out: np.ndarray) -> None:
    """Fill ``out (C, h2, w2)`` from ``rgb (3, H, W)``: the grey level once, then the statistics
    and their pooling in two bands of rows, one per thread (the kernels release the GIL)."""
    grey, band, pool = (get() for get in _KERNELS)
    h = rgb.shape[1]
    gp, mp = grey(rgb)
    feat = np.empty((out.shape[0] - 3, h, rgb.shape[2]), np.float32)
    h2 = out.shape[1]
    cut = h2 // 2 if h >= 64 else h2  # rows of the first band, in pooled rows

    def work(i0: int, i1: int) -> None:
        r0, r1 = min(2 * i0, h - 1), min(2 * i1 - 1, h - 1) + 1
        band(rgb, gp, mp, plan.directional, plan.chroma, feat, r0, r1)
        pool(rgb, feat, out, i0, i1)

    if cut == h2:
        work(0, h2)
        return
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(max_workers=1) as pool_:
        other = pool_.submit(work, cut, h2)
        work(0, cut)
        other.result()


def _grey(rgb):  # pragma: no cover - compiled
    """The grey level of ``rgb (3, H, W)``, zero-padded by 2, and its in-image mask."""
    _, h, w = rgb.shape
    gp = np.zeros((h + 4, w + 4), np.float32)
    mp = np.zeros((h + 4, w + 4), np.float32)
    for r in range(h):
        for c in range(w):
            gp[r + 2, c + 2] = (rgb[0, r, c] + rgb[1, r, c] + rgb[2, r, c]) / np.float32(3.0)
            mp[r + 2, c + 2] = 1.0
    return gp, mp


def _band(rgb, gp, mp, directional, chroma, feat, r0, r1):  # pragma: no cover - compiled
    """The statistics ``feat (C − 3, H, W)`` of rows ``[r0, r1)`` (inner loops along a row, so
    that they vectorise; windows cut at the image border as the torch reference's)."""
    _, h, w = rgb.shape
    f32 = np.float32
    s1 = np.empty(w, np.float32)
    s2 = np.empty(w, np.float32)
    s3 = np.empty(w, np.float32)
    n3 = np.empty(w, np.float32)
    n5 = np.empty(w, np.float32)
    # high-pass energy 4·|g − box3(g)| and local contrast 4·std5(g) from differences to the centre
    for r in range(r0, r1):
        s1[:] = 0.0
        s2[:] = 0.0
        s3[:] = 0.0
        n3[:] = 0.0
        n5[:] = 0.0
        gr = gp[r + 2, 2 : w + 2]
        for dy in range(5):
            for dx in range(5):
                grow = gp[r + dy, dx : dx + w]
                mrow = mp[r + dy, dx : dx + w]
                for c in range(w):
                    d = (grow[c] - gr[c]) * mrow[c]
                    s1[c] += grow[c]
                    s2[c] += d * d
                    n5[c] += mrow[c]
                if 1 <= dy <= 3 and 1 <= dx <= 3:
                    for c in range(w):
                        s3[c] += grow[c]
                        n3[c] += mrow[c]
        for c in range(w):
            feat[0, r, c] = f32(4.0) * abs(gr[c] - s3[c] / n3[c])
            m1 = s1[c] / n5[c] - gr[c]
            feat[1, r, c] = f32(4.0) * np.sqrt(max(s2[c] / n5[c] - m1 * m1, f32(0.0)))
    k = 2
    if directional:
        # |g − neighbour| at 0°, 45°, 90°, 135° (replicate border) on rows r0 − 2 … r1 + 1
        # (local row q = r − r0 + 2; zero outside the image), then their 5x5 mean (cut)
        nq = r1 - r0 + 4
        diff = np.zeros((4, nq, w + 4), np.float32)
        for q in range(nq):
            r = r0 - 2 + q
            if r < 0 or r >= h:
                continue
            g0 = gp[r + 2, 2 : w + 2]
            g1 = gp[min(r + 1, h - 1) + 2, 2 : w + 2]
            for c in range(w - 1):
                diff[0, q, c + 2] = abs(g0[c] - g0[c + 1])
                diff[1, q, c + 2] = abs(g0[c] - g1[c + 1])
            diff[1, q, w + 1] = abs(g0[w - 1] - g1[w - 1])
            for c in range(w):
                diff[2, q, c + 2] = abs(g0[c] - g1[c])
            diff[3, q, 2] = abs(g0[0] - g1[0])
            for c in range(1, w):
                diff[3, q, c + 2] = abs(g0[c] - g1[c - 1])
        hs = np.zeros((4, nq, w), np.float32)  # 5-wide sums along the rows
        for j in range(4):
            for q in range(nq):
                for dx in range(5):
                    src = diff[j, q, dx : dx + w]
                    for c in range(w):
                        hs[j, q, c] += src[c]
        e = np.empty((4, w), np.float32)
        for r in range(r0, r1):
            n5[:] = 0.0
            for dy in range(5):
                for dx in range(5):
                    mrow = mp[r + dy, dx : dx + w]
                    for c in range(w):
                        n5[c] += mrow[c]
            q = r - r0 + 2
            for j in range(4):
                e[j, :] = 0.0
                for dy in range(-2, 3):
                    src = hs[j, q + dy]
                    for c in range(w):
                        e[j, c] += src[c]
                for c in range(w):
                    e[j, c] = f32(4.0) * e[j, c] / n5[c]
                    feat[k + j, r, c] = e[j, c]
            for c in range(w):
                hi = max(max(e[0, c], e[1, c]), max(e[2, c], e[3, c]))
                lo = min(min(e[0, c], e[1, c]), min(e[2, c], e[3, c]))
                feat[k + 4, r, c] = (hi - lo) / (hi + lo + f32(0.01))
        k += 5
    if chroma:
        # 4·(|o₁ − box3(o₁)| + |o₂ − box3(o₂)|), o₁ = R − G, o₂ = (R + G)/2 − B, on rows
        # r0 − 1 … r1 (local row q = r − r0 + 1; zero outside the image)
        nq = r1 - r0 + 2
        o1 = np.zeros((nq, w + 2), np.float32)
        o2 = np.zeros((nq, w + 2), np.float32)
        for q in range(nq):
            r = r0 - 1 + q
            if r < 0 or r >= h:
                continue
            for c in range(w):
                o1[q, c + 1] = rgb[0, r, c] - rgb[1, r, c]
                o2[q, c + 1] = f32(0.5) * (rgb[0, r, c] + rgb[1, r, c]) - rgb[2, r, c]
        for r in range(r0, r1):
            s1[:] = 0.0
            s2[:] = 0.0
            n3[:] = 0.0
            q = r - r0
            for dy in range(3):
                for dx in range(3):
                    a, b = o1[q + dy, dx : dx + w], o2[q + dy, dx : dx + w]
                    mrow = mp[r + dy + 1, dx + 1 : dx + 1 + w]
                    for c in range(w):
                        s1[c] += a[c]
                        s2[c] += b[c]
                        n3[c] += mrow[c]
            a, b = o1[q + 1, 1 : w + 1], o2[q + 1, 1 : w + 1]
            for c in range(w):
                feat[k, r, c] = f32(4.0) * (abs(a[c] - s1[c] / n3[c]) + abs(b[c] - s2[c] / n3[c]))


def _pool(rgb, feat, out, i0, i1):  # pragma: no cover - compiled
    """Rows ``[i0, i1)`` of ``out``: the 2x2 average of the image and its statistics, padded
    (replicate) to multiples of 4."""
    _, h, w = rgb.shape
    nf, w2 = feat.shape[0], out.shape[2]
    q = np.float32(0.25)
    for i in range(i0, i1):
        ra, rb = min(2 * i, h - 1), min(2 * i + 1, h - 1)
        for j in range(w2):
            ca, cb = min(2 * j, w - 1), min(2 * j + 1, w - 1)
            for ch in range(3):
                out[ch, i, j] = q * (rgb[ch, ra, ca] + rgb[ch, ra, cb] + rgb[ch, rb, ca] + rgb[ch, rb, cb])
            for ch in range(nf):
                out[ch + 3, i, j] = q * (feat[ch, ra, ca] + feat[ch, ra, cb] + feat[ch, rb, ca] + feat[ch, rb, cb])


_KERNELS = tuple(compiled_on_first_use(f, nogil=True, fastmath=True) for f in (_grey, _band, _pool))
"""The compiled ``(_grey, _band, _pool)`` kernels, each built on first use."""
