"""α-Nets: lightweight networks predicting a per-pixel trust α in [0, 1] (paper §3.2, Table 3).

Every variant maps an image ``(B, C, H, W)`` (RGB in ``[0, 1]``, optionally more channels) to
``α (B, H, W)``:

- ``logistic`` — paper eq. 7, ``α = σ(wᵀ·rgb + b)``: exactly 4 parameters (a 1x1 convolution).
- ``cnn`` — three dilated 3x3 convolutions (local blur / noise / exposure statistics) and a 1x1
  head; ≈ 1.4k parameters.
- ``attn`` — the ``cnn`` features gated by channel attention (squeeze-excitation) and a spatial
  attention map; ≈ 2k parameters.
- ``context`` — fixed local statistics at full resolution (high-pass energy, local contrast),
  then dilated convolutions at 1/4 resolution (receptive field ≈ 130 px) so that a fogged, dark
  or over-exposed *region* is told from a dark or bright *object*; ≈ 23k parameters.
- ``context_dir`` — ``context`` that also sees the gradient energy in four directions and their
  anisotropy: motion blur removes the gradients along its direction only, a smooth surface has
  none in any direction.
- ``context_chroma`` — ``context`` that also sees the high-pass energy of the two colour-opponent
  channels (:func:`chroma_energy`): sensor noise and the ``gaussian_noise`` and ``dark``
  corruptions put independent noise into each colour channel, while the fine texture of a
  photographed surface (stone, foliage, fabric) varies mostly in brightness, and a camera's
  demosaicing and compression smooth its colour further.
- ``context_chroma_dir`` — both: the colour statistic and the directional gradient energies.
- ``context_refine`` — ``context`` whose upsampled logit is corrected at full resolution from the
  full-resolution statistics (two small convolutions), so that α can follow the border of a
  corrupted region more sharply than the 1/2-resolution head allows.

``EvidenceAlphaNet`` wraps any variant so that it also sees the segmenter's own confidence
(``1 − max p`` and the normalised entropy of the expected probabilities, independent of K):
``forward(x, evidence (B, K, H, W))``; its ``uses_evidence`` attribute tells callers to pass it.

``DualAlphaNet`` holds one α-Net for the RGB branch and one for the depth branch (paper §4.12).

``WorkingScale`` runs any α-Net at one working scale (the image shrunk by area averaging to a
fixed shorter side, α resized back), so that trust does not depend on the camera's resolution.

``OperatingPoint`` re-maps a trained α monotonically, ``α' = σ(scale · logit α + shift)``, to the
trust a deployment wants on clean frames (fitted by :func:`evmap.perception.trust_train.fit_operating_point`);
a monotone map leaves every ranking figure (AUROC) unchanged. Its optional :class:`FrameContext`
then lowers α over a whole frame whose share of distrusted pixels is high: a segmenter that pools
context over the image changes its labels outside a corrupted region too (fitted per segmenter by
:func:`evmap.perception.trust_train.fit_frame_context`).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Final

import torch
import torch.nn.functional as F
from torch import nn

ALPHA_VARIANTS: Final[tuple[str, ...]] = (
    "logistic",
    "cnn",
    "attn",
    "context",
    "context_dir",
    "context_wide",
    "context_refine",
    "context_chroma",
    "context_chroma_dir",
)
EVIDENCE_FEATURES: Final[int] = 2
"""Channels :func:`evidence_features` adds: ``1 − max p`` and ``H(p) / log K``."""


class LogisticAlphaNet(nn.Module):
    """``α = σ(wᵀ x + b)`` per pixel (4 parameters for RGB)."""

    def __init__(self, in_channels: int = 3) -> None:
        super().__init__()
        self.linear = nn.Conv2d(in_channels, 1, 1)

    @property
    def w(self) -> torch.Tensor:
        """Weights ``(C,)``."""
        return self.linear.weight.detach().reshape(-1)

    @property
    def b(self) -> float:
        """Bias."""
        return float(self.linear.bias.detach())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(self.linear(x))[:, 0]


class _Features(nn.Sequential):
    def __init__(self, cin: int, hidden: int) -> None:
        super().__init__(
            nn.Conv2d(cin, hidden, 3, padding=1), nn.ReLU(inplace=True),
            nn.Conv2d(hidden, hidden, 3, padding=2, dilation=2), nn.ReLU(inplace=True),
            nn.Conv2d(hidden, hidden, 3, padding=4, dilation=4), nn.ReLU(inplace=True),
        )  # fmt: skip


class CnnAlphaNet(nn.Module):
    """Small dilated CNN α-Net."""

    def __init__(self, in_channels: int = 3, hidden: int = 8) -> None:
        super().__init__()
        self.features = _Features(in_channels + 1, hidden)
        self.head = nn.Conv2d(hidden, 1, 1)
        # The extra input channel: local contrast |x − blur(x)|, which exposes blur and noise.
        self.blur = nn.AvgPool2d(3, 1, 1, count_include_pad=False)

    def _inputs(self, x: torch.Tensor) -> torch.Tensor:
        gray = x[:, :3].mean(1, keepdim=True)
        return torch.cat([x, 4 * (gray - self.blur(gray)).abs()], 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(self.head(self.features(self._inputs(x))))[:, 0]


class AttnAlphaNet(CnnAlphaNet):
    """CNN α-Net with channel (squeeze-excitation) and spatial attention."""

    def __init__(self, in_channels: int = 3, hidden: int = 12) -> None:
        super().__init__(in_channels, hidden)
        self.channel = nn.Sequential(nn.AdaptiveAvgPool2d(1), nn.Conv2d(hidden, hidden // 4, 1), nn.ReLU(inplace=True),
                                     nn.Conv2d(hidden // 4, hidden, 1), nn.Sigmoid())  # fmt: skip
        self.spatial = nn.Sequential(nn.Conv2d(hidden, 1, 7, padding=3), nn.Sigmoid())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        f = self.features(self._inputs(x))
        f = f * self.channel(f)
        f = f * self.spatial(f)
        return torch.sigmoid(self.head(f))[:, 0]


class ContextAlphaNet(nn.Module):
    """α from local image statistics in a wide context.

    Full resolution: the input, ``|g − box3(g)|`` (high-pass energy: noise raises it, blur lowers
    it) and the 5x5 local standard deviation of the grey level ``g`` (contrast: fog and darkness
    lower it). Then 2x2 average pooling, a 3x3 convolution, 2x2 pooling again and four dilated
    3x3 convolutions (dilation 1, 2, 4, 8) at 1/4 resolution; upsampled to 1/2, joined with the
    1/2-resolution features, a 1x1 head, and bilinear upsampling of the logit to the input size.
    ``chroma`` (``context_chroma``): the full-resolution statistics also hold
    :func:`chroma_energy`, the high-pass energy of the image's colour.
    Works at any input size (padded to a multiple of 4 internally). ``hidden`` channels: 24
    (variant ``context``, 23k parameters) or 32 (``context_wide``, 41k). ``refine``
    (``context_refine``): the full-size logit plus a correction from two convolutions (8 channels,
    3x3 and 3x3 at dilation 2) over the full-resolution statistics and that logit; the correction
    starts at 0, so the untrained refinement is the ``context`` net.

    ``range_input``: the input is a LiDAR range image (``range / RANGE_NORM_M``, x, y, z,
    remission; :func:`evmap.perception.segmenter.range_input`), and the two statistics are those of
    the log range along each ring instead: the second difference to the left and right neighbours
    (range jitter raises it, a smooth surface keeps it near 0; 0 next to empty pixels) and its
    mean over 7 neighbours.
    """

    def __init__(
        self,
        in_channels: int = 3,
        hidden: int = 24,
        directional: bool = False,
        range_input: bool = False,
        refine: bool = False,
        chroma: bool = False,
    ) -> None:
        super().__init__()
        if range_input and (directional or chroma):
            raise ValueError(
                "the directional and chroma statistics are for images, not range images"
            )
        self.directional, self.range_input, self.hidden = directional, range_input, hidden
        self.refine, self.chroma = refine, chroma
        c0 = in_channels + 2 + (DIRECTIONAL_FEATURES if directional else 0) + int(chroma)
        self.local = nn.Sequential(nn.Conv2d(c0, hidden, 3, padding=1), nn.ReLU(inplace=True))
        self.context = nn.Sequential(*[
            layer for d in (1, 2, 4, 8)
            for layer in (nn.Conv2d(hidden, hidden, 3, padding=d, dilation=d), nn.ReLU(inplace=True))
        ])  # fmt: skip
        self.head = nn.Sequential(
            nn.Conv2d(2 * hidden, hidden, 1), nn.ReLU(inplace=True), nn.Conv2d(hidden, 1, 1)
        )
        if refine:
            self.refiner = nn.Sequential(
                nn.Conv2d(c0 + 1, 8, 3, padding=1), nn.ReLU(inplace=True),
                nn.Conv2d(8, 8, 3, padding=2, dilation=2), nn.ReLU(inplace=True), nn.Conv2d(8, 1, 1),
            )  # fmt: skip
            nn.init.zeros_(self.refiner[-1].weight)
            nn.init.zeros_(self.refiner[-1].bias)

    def extra_repr(self) -> str:
        return (f"hidden={self.hidden}, directional={self.directional}, range_input={self.range_input}, "
                f"refine={self.refine}, chroma={self.chroma}")  # fmt: skip

    @staticmethod
    def statistics(
        x: torch.Tensor, directional: bool = False, range_input: bool = False, chroma: bool = False
    ) -> torch.Tensor:
        """The input with its high-pass energy and local contrast ``(B, C + 2, H, W)``; with
        ``directional`` also :func:`directional_energy` (5 more channels), with ``chroma``
        :func:`chroma_energy` (1 more, last); with ``range_input`` the ring roughness of the
        range instead (see the class)."""
        if range_input:
            return torch.cat([x, *ring_roughness(x[:, :1])], 1)
        g = x[:, :3].mean(1, keepdim=True)
        high = 4 * _high_pass(g)
        parts = [x, high, 4 * local_std(g, 2)] + ([directional_energy(g)] if directional else [])
        return torch.cat(parts + ([chroma_energy(x[:, :3])] if chroma else []), 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h, w = x.shape[-2:]
        f = self.padded_statistics(x)
        if self.refine:
            logit = self._logit(F.avg_pool2d(f, 2))
            logit = logit + self.refiner(torch.cat([f, logit], 1))
            return torch.sigmoid(logit[..., :h, :w])[:, 0]
        return self.from_pooled(F.avg_pool2d(f, 2), (int(h), int(w)))

    def padded_statistics(self, x: torch.Tensor) -> torch.Tensor:
        """:meth:`statistics` of ``x (B, C, H, W)``, padded (replicate) at the bottom and right to
        multiples of 4; the net's first step is their 2x2 average
        (:func:`evmap.perception.alpha_features.pooled_statistics` computes that directly)."""
        return pad_to_four(self.statistics(x, self.directional, self.range_input, self.chroma))

    def _logit(self, pooled: torch.Tensor) -> torch.Tensor:
        """The logit ``(B, 1, 2h, 2w)`` from the 2x2-pooled statistics ``(B, c0, h, w)``."""
        half = self.local(pooled)
        ctx = self.context(F.avg_pool2d(half, 2))
        # head[0] on [half, up(ctx)] as two 1x1 convolutions, the context's before the bilinear
        # upsampling (which it commutes with: both linear, the weights sum to 1), so the joined
        # (B, 2·hidden) array is never built
        first, n = self.head[0], half.shape[1]
        z = F.interpolate(F.conv2d(ctx, first.weight[:, n:]), size=half.shape[-2:], mode="bilinear",
                          align_corners=False)  # fmt: skip
        logit = self.head[1:](F.conv2d(half, first.weight[:, :n], first.bias) + z)
        size = (2 * pooled.shape[-2], 2 * pooled.shape[-1])
        return F.interpolate(logit, size=size, mode="bilinear", align_corners=False)

    def from_pooled(self, pooled: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
        """α ``(B, H, W)`` of an image of ``size = (H, W)`` from its 2x2-pooled padded statistics
        ``(B, c0, ⌈H/4⌉·2, ⌈W/4⌉·2)`` (everything after the first pooling; not for ``refine``)."""
        return torch.sigmoid(self.logit_from_pooled(pooled, size))

    def logit_from_pooled(self, pooled: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
        """The logit ``(B, H, W)`` of :meth:`from_pooled`, before its sigmoid."""
        if self.refine:
            raise ValueError("a refining context alpha-net reads the full-resolution statistics")
        h, w = size
        return self._logit(pooled)[:, 0, :h, :w]


DIRECTIONAL_FEATURES: Final[int] = 5


def pad_to_four(f: torch.Tensor) -> torch.Tensor:
    """``f (B, C, H, W)`` padded (replicate) at the bottom and right to multiples of 4."""
    ph, pw = (-f.shape[-2]) % 4, (-f.shape[-1]) % 4
    return F.pad(f, (0, pw, 0, ph), mode="replicate") if ph or pw else f


def _high_pass(g: torch.Tensor) -> torch.Tensor:
    """``|g − box3(g)|`` of ``(B, C, H, W)`` channels, the box cut at the image border."""
    return (g - F.avg_pool2d(g, 3, 1, 1, count_include_pad=False)).abs()


def chroma_energy(rgb: torch.Tensor) -> torch.Tensor:
    """``(B, 1, H, W)`` high-pass energy of an image's colour: ``4 · (|o₁ − box3(o₁)| +
    |o₂ − box3(o₂)|)`` of the opponent channels ``o₁ = R − G`` and ``o₂ = (R + G)/2 − B`` of
    ``rgb (B, 3, H, W)`` in [0, 1]. Independent noise in each channel raises it (more than the
    grey-level high-pass energy, which averages the noise of the channels); brightness texture
    leaves it at 0."""
    r, g, b = rgb[:, 0:1], rgb[:, 1:2], rgb[:, 2:3]
    return 4 * _high_pass(torch.cat([r - g, 0.5 * (r + g) - b], 1)).sum(1, keepdim=True)


def local_std(g: torch.Tensor, r: int) -> torch.Tensor:
    """Standard deviation of ``g (B, 1, H, W)`` over the ``(2r + 1)²`` window of every pixel,
    the window cut at the image border; ``(B, 1, H, W)``.

    From the differences to the window's centre pixel, ``var = mean(d²) − mean(d)²``: the same
    value as ``E[g²] − E[g]²`` but without its cancellation, which in float32 leaves errors of
    ~1e-7 in the variance of flat regions — ~1e-3 after the square root, enough for torch and
    onnxruntime (different summation orders) to disagree on α by 0.01.
    """
    h, w = g.shape[-2:]
    k = 2 * r + 1
    gp = F.pad(g, (r, r, r, r))
    mp = F.pad(torch.ones_like(g), (r, r, r, r))
    s2 = torch.zeros_like(g)
    for dy in range(k):
        for dx in range(k):
            d = gp[..., dy : dy + h, dx : dx + w] - g
            s2 = s2 + d * d * mp[..., dy : dy + h, dx : dx + w]
    n = F.avg_pool2d(mp, k, 1, 0) * (k * k)  # pixels in each cut window
    m1 = F.avg_pool2d(g, k, 1, r, count_include_pad=False) - g  # mean(d): small, squared below
    return (s2 / n - m1 * m1).clamp_min(0).sqrt()


def ring_roughness(scaled_range: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(B, 1, H, W)`` twice, of a range channel ``range / RANGE_NORM_M`` (0 = no return):
    ``20 · |g − (g_left + g_right) / 2|`` with ``g = log(1 + range in m)`` (a relative second
    difference along the ring; 0 where a neighbour is empty), and its mean over 1×7 pixels."""
    from .segmenter import RANGE_NORM_M

    r = scaled_range * RANGE_NORM_M
    g = torch.log1p(r.clamp_min(0))
    valid = (r > 0).to(g.dtype)
    gp, vp = F.pad(g, (1, 1, 0, 0), mode="replicate"), F.pad(valid, (1, 1, 0, 0), mode="replicate")
    ok = valid * vp[..., :-2] * vp[..., 2:]
    second = 20 * (g - 0.5 * (gp[..., :-2] + gp[..., 2:])).abs() * ok
    return second, F.avg_pool2d(second, (1, 7), 1, (0, 3), count_include_pad=False)


def directional_energy(g: torch.Tensor) -> torch.Tensor:
    """``(B, 5, H, W)`` of a grey image ``g (B, 1, H, W)``: the mean absolute difference to the
    neighbour at 0°, 45°, 90° and 135° over 5x5 windows (×4), and their anisotropy
    ``(max − min) / (max + min + 0.01)`` in [0, 1) — high where one direction has lost its detail."""
    p = F.pad(g, (1, 1, 1, 1), mode="replicate")
    h, w = g.shape[-2:]
    c = p[..., 1 : h + 1, 1 : w + 1]
    diffs = [(c - p[..., 1 : h + 1, 2 : w + 2]).abs(), (c - p[..., 2 : h + 2, 2 : w + 2]).abs(),
             (c - p[..., 2 : h + 2, 1 : w + 1]).abs(), (c - p[..., 2 : h + 2, 0:w]).abs()]  # fmt: skip
    e = 4 * F.avg_pool2d(torch.cat(diffs, 1), 5, 1, 2, count_include_pad=False)
    hi, lo = e.amax(1, keepdim=True), e.amin(1, keepdim=True)
    return torch.cat([e, (hi - lo) / (hi + lo + 0.01)], 1)


def evidence_features(evidence: torch.Tensor) -> torch.Tensor:
    """``(B, 2, H, W)``: ``1 − max p`` and ``H(p) / log K`` of ``p = (e + 1) / S`` for evidence
    ``(B, K, H, W)`` — the segmenter's own doubt, in [0, 1] for any K."""
    k = evidence.shape[1]
    p = (evidence + 1) / (evidence.sum(1, keepdim=True) + k)
    entropy = -(p * p.clamp_min(1e-12).log()).sum(1, keepdim=True) / math.log(max(k, 2))
    return torch.cat([1 - p.amax(1, keepdim=True), entropy], 1)


class EvidenceAlphaNet(nn.Module):
    """An α-Net that sees the image and the segmenter's doubt: ``forward(x, evidence)``.

    Args:
        variant: the inner α-Net (any of :data:`ALPHA_VARIANTS`).
        in_channels: image channels of ``x``.
        range_input: ``x`` is a LiDAR range image (see :class:`ContextAlphaNet`).
    """

    uses_evidence: Final[bool] = True

    def __init__(
        self, variant: str = "context", in_channels: int = 3, range_input: bool = False
    ) -> None:
        super().__init__()
        self.image_channels, self.range_input = in_channels, range_input
        self.inner = make_alpha_net(variant, in_channels + EVIDENCE_FEATURES, range_input)

    def forward(self, x: torch.Tensor, evidence: torch.Tensor) -> torch.Tensor:
        if evidence.shape[-2:] != x.shape[-2:]:
            raise ValueError(
                f"evidence grid {tuple(evidence.shape[-2:])} differs from the image {tuple(x.shape[-2:])}"
            )
        return self.from_features(x, evidence_features(evidence.float()))

    def from_features(self, x: torch.Tensor, features: torch.Tensor) -> torch.Tensor:
        """α from the image and already computed :func:`evidence_features` ``(B, 2, H, W)``."""
        return self.inner(torch.cat([x, features], 1))


def predict_alpha(alpha_net: nn.Module, x: torch.Tensor, evidence: torch.Tensor) -> torch.Tensor:
    """α ``(B, H, W)`` of any α-Net: ``evidence (B, K, H, W)`` is passed to those that use it."""
    if getattr(alpha_net, "uses_evidence", False):
        return alpha_net(x, evidence)
    return alpha_net(x)


def alpha_on_image(alpha_net: nn.Module, x: torch.Tensor, evidence: torch.Tensor) -> torch.Tensor:
    """α ``(B, H, W)`` of the image ``x (B, C, H, W)`` with ``evidence (B, K, h, w)`` on any grid:
    an α-Net that reads the evidence gets its :func:`evidence_features` resized to the image
    (bilinear), so no ``(B, K, H, W)`` array is built."""
    if not getattr(alpha_net, "uses_evidence", False):
        return alpha_net(x)
    if isinstance(alpha_net, WorkingScale):  # resizes the evidence to its own scale
        return alpha_net(x, evidence)
    if evidence.shape[-2:] == x.shape[-2:] or not hasattr(alpha_net, "from_features"):
        if evidence.shape[-2:] != x.shape[-2:]:  # an α-Net that only takes the evidence itself
            evidence = F.interpolate(evidence.float(), size=tuple(x.shape[-2:]), mode="bilinear",
                                     align_corners=False)  # fmt: skip
        return alpha_net(x, evidence)
    feats = F.interpolate(evidence_features(evidence.float()), size=tuple(x.shape[-2:]),
                          mode="bilinear", align_corners=False)  # fmt: skip
    return alpha_net.from_features(x, feats)


def make_alpha_net(variant: str, in_channels: int = 3, range_input: bool = False) -> nn.Module:
    """An α-Net of the given variant (see :data:`ALPHA_VARIANTS`); ``range_input``: for LiDAR
    range images (``context`` only)."""
    if range_input and variant != "context":
        raise ValueError(f"alpha-net variant {variant!r} has no range-image form; use 'context'")
    if range_input:
        return ContextAlphaNet(in_channels, range_input=True)
    if variant == "logistic":
        return LogisticAlphaNet(in_channels)
    if variant == "cnn":
        return CnnAlphaNet(in_channels)
    if variant == "attn":
        return AttnAlphaNet(in_channels)
    if variant == "context":
        return ContextAlphaNet(in_channels)
    if variant == "context_dir":
        return ContextAlphaNet(in_channels, directional=True)
    if variant == "context_wide":
        return ContextAlphaNet(in_channels, hidden=32)
    if variant == "context_refine":
        return ContextAlphaNet(in_channels, refine=True)
    if variant == "context_chroma":
        return ContextAlphaNet(in_channels, chroma=True)
    if variant == "context_chroma_dir":
        return ContextAlphaNet(in_channels, directional=True, chroma=True)
    raise ValueError(f"unknown alpha-net variant {variant!r}, expected one of {ALPHA_VARIANTS}")


class DualAlphaNet(nn.Module):
    """Separate trust for an RGB branch and a depth branch (paper §4.12).

    ``forward(rgb (B, 3, H, W), depth (B, 1, H, W))`` → ``(α_rgb, α_depth)``, each ``(B, H, W)``.
    The depth branch also sees the validity mask of the depth.
    """

    def __init__(self, variant: str = "cnn") -> None:
        super().__init__()
        self.rgb = make_alpha_net(variant, 3)
        self.depth = make_alpha_net(variant, 2)

    def forward(self, rgb: torch.Tensor, depth: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        valid = (depth > 0).float()
        return self.rgb(rgb), self.depth(torch.cat([depth, valid], 1))


@dataclass(frozen=True)
class FrameContext:
    """Frame-level trust: with ``c = 1 − mean α'`` over a frame's pixels (``α'`` after the
    operating point), every logit of the frame moves by ``lift − weight · σ(slope · (c − center))``.

    ``weight = 0`` is the identity (``lift`` is then 0 too). ``lift`` re-centres clean frames on
    the operating point's clean target; ``center`` is the distrusted share at which half the
    ``weight`` applies.
    """

    weight: float = 0.0
    center: float = 0.0
    slope: float = 40.0
    lift: float = 0.0

    def __post_init__(self) -> None:
        values = (self.weight, self.center, self.slope, self.lift)
        if not all(math.isfinite(v) for v in values) or self.weight < 0 or self.slope <= 0:
            raise ValueError(
                f"frame context needs finite values, weight >= 0, slope > 0; got {values}"
            )

    def offset(self, distrusted: torch.Tensor) -> torch.Tensor:
        """The logit offset for frames whose distrusted share is ``distrusted`` (any shape)."""
        return self.lift - self.weight * torch.sigmoid(self.slope * (distrusted - self.center))


class OperatingPoint(nn.Module):
    """``α' = σ(scale · logit(α) + shift)`` of an inner α-Net (same call signature as the inner
    net), then the optional :class:`FrameContext`.

    Args:
        inner: any α-Net (``uses_evidence`` is passed through).
        scale: slope on the logit; > 1 sharpens, < 1 softens (must be > 0: the map stays monotone).
        shift: offset on the logit; > 0 raises every α.
        frame: frame-level trust (None: none, so the map is monotone per pixel).
    """

    def __init__(
        self, inner: nn.Module, scale: float, shift: float, frame: FrameContext | None = None
    ) -> None:
        super().__init__()
        if not (math.isfinite(scale) and math.isfinite(shift) and scale > 0):
            raise ValueError(
                f"operating point needs a finite scale > 0 and a finite shift, got {scale}, {shift}"
            )
        self.inner = inner
        self.uses_evidence = bool(getattr(inner, "uses_evidence", False))
        self.scale, self.shift = float(scale), float(shift)
        self.frame = frame if frame is not None and frame.weight > 0 else None

    def forward(self, x: torch.Tensor, evidence: torch.Tensor | None = None) -> torch.Tensor:
        a = self.inner(x, evidence) if self.uses_evidence else self.inner(x)
        return apply_operating_point(a, self.scale, self.shift, self.frame)

    def extra_repr(self) -> str:
        return f"scale={self.scale!r}, shift={self.shift!r}, frame={self.frame!r}"

    def state(self) -> dict:
        """What a checkpoint stores: ``{scale, shift}`` plus ``frame`` when there is one."""
        point = {"scale": self.scale, "shift": self.shift}
        if self.frame is not None:
            point["frame"] = asdict(self.frame)
        return point


ALPHA_EPS: Final[float] = 1e-6
"""How close to 0 or 1 an α is taken before :func:`apply_operating_point` takes its logit."""


def apply_operating_point(
    alpha: torch.Tensor, scale: float, shift: float, frame: FrameContext | None = None
) -> torch.Tensor:
    """``σ(scale · logit(α) + shift)`` elementwise, with α clamped to ``[1e-6, 1 − 1e-6]``; with
    ``frame``, each frame of ``alpha (B, H, W)`` then gets its :meth:`FrameContext.offset`."""
    z = scale * torch.logit(alpha.clamp(ALPHA_EPS, 1 - ALPHA_EPS)) + shift
    if frame is not None and frame.weight > 0:
        distrusted = 1 - torch.sigmoid(z).mean(dim=(-2, -1), keepdim=True)
        z = z + frame.offset(distrusted)
    return torch.sigmoid(z)


def working_size(shape: tuple[int, int], short_side: int) -> tuple[int, int]:
    """``(h, w)`` of an image ``shape = (H, W)`` scaled so that its shorter side is
    ``short_side`` pixels (aspect kept); the image's own size when it is already that small."""
    h, w = int(shape[0]), int(shape[1])
    if min(h, w) <= short_side:
        return h, w
    f = short_side / min(h, w)
    return max(1, round(h * f)), max(1, round(w * f))


def shrink(x: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """``x (B, C, H, W)`` shrunk to ``size`` by area averaging (each output pixel the mean of the
    input pixels it covers, as a camera of that resolution would record them); ``x`` itself at
    its own size."""
    if tuple(x.shape[-2:]) == tuple(size):
        return x
    return F.adaptive_avg_pool2d(x, size)


def resize_alpha(alpha: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """``alpha (B, h, w)`` resized to ``size = (H, W)`` (bilinear, kept in [0, 1]); ``alpha``
    itself at its own size."""
    if tuple(alpha.shape[-2:]) == tuple(size):
        return alpha
    up = F.interpolate(alpha[:, None], size=size, mode="bilinear", align_corners=False)
    return up[:, 0].clamp(0, 1)


class WorkingScale(nn.Module):
    """An α-Net that always sees images at one scale: the input is shrunk so that its shorter
    side is ``short_side`` pixels, α is computed there and resized back (bilinear) to the input.

    Image statistics such as noise energy and blur depend on how many pixels an object covers,
    so an α-Net run at every camera's own resolution gives the same scene different trust at
    different sizes. Run at one working scale (and trained at it, ``AlphaTrainConfig.work_size``),
    α of the same view at 1280×960, 640×480 or 320×240 comes from the same 320×240 image, and the
    net costs the same on every camera. Images already smaller are used as they are (not
    enlarged). Same call signature as the inner net (``uses_evidence`` passed through); the
    evidence of a net that reads it may lie on any grid.
    """

    def __init__(self, inner: nn.Module, short_side: int) -> None:
        super().__init__()
        if int(short_side) < 16:
            raise ValueError(
                f"working scale needs a short side of at least 16 pixels, got {short_side}"
            )
        self.inner, self.short_side = inner, int(short_side)
        self.uses_evidence = bool(getattr(inner, "uses_evidence", False))

    def extra_repr(self) -> str:
        return f"short_side={self.short_side}"

    def forward(self, x: torch.Tensor, evidence: torch.Tensor | None = None) -> torch.Tensor:
        """α ``(B, H, W)`` of ``x (B, C, H, W)``; ``evidence (B, K, h, w)`` on any grid for an
        inner net that reads it (resized to the working scale)."""
        size = tuple(x.shape[-2:])
        small = working_size(size, self.short_side)
        if not self.uses_evidence:
            return resize_alpha(self.inner(shrink(x, small)), size)
        if evidence is None:
            raise ValueError("this alpha-net reads the segmenter's evidence; none was given")
        e = evidence.float()
        if e.shape[-2] > small[0] and e.shape[-1] > small[1]:
            e = shrink(e, small)
        elif tuple(e.shape[-2:]) != small:  # a coarser network grid
            e = F.interpolate(e, size=small, mode="bilinear", align_corners=False)
        return resize_alpha(self.inner(shrink(x, small), e), size)


class RelativeScale(nn.Module):
    """An α-Net that sees its input shrunk by ``factor`` (area averaging, as a camera with
    ``factor`` times as many pixels along each side records it), α resized back (bilinear).

    Unlike :class:`WorkingScale`, the scale follows the input: an image and its half-size copy
    are seen at ``factor`` of their own size. As a part of a :class:`MaxAlpha` with the same net
    at full size (``map-train --mode alpha_max --alpha-scale 1 --alpha-scale 0.5``), a pixel is
    distrusted only where the net distrusts it at both scales. Images whose shorter side would
    fall under 16 pixels are seen at their own size. Image-only α-Nets only.
    """

    uses_evidence: Final[bool] = False

    def __init__(self, inner: nn.Module, factor: float) -> None:
        super().__init__()
        if not (math.isfinite(factor) and 0 < factor < 1):
            raise ValueError(f"a relative scale needs a factor in (0, 1), got {factor}")
        if getattr(inner, "uses_evidence", False):
            raise ValueError("a relative scale takes an image-only alpha-net")
        self.inner, self.factor = inner, float(factor)

    def extra_repr(self) -> str:
        return f"factor={self.factor!r}"

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """α ``(B, H, W)`` of ``x (B, C, H, W)``."""
        h, w = int(x.shape[-2]), int(x.shape[-1])
        small = (max(1, round(h * self.factor)), max(1, round(w * self.factor)))
        if min(small) < 16:
            return self.inner(x)
        return resize_alpha(self.inner(shrink(x, small)), (h, w))


class MaxAlpha(nn.Module):
    """The largest α of several image-only α-Nets, per pixel: a pixel is distrusted only where
    every part distrusts it. Parts that see different things (the shipped grey-level net, the
    colour-noise net ``context_chroma``) then each keep the trust the other withdraws for
    something it knows to be clean — fine texture, dark and flat surfaces — while a corruption
    both of them see stays distrusted.

    Args:
        parts: α-Nets (each as loaded: with its operating point and working scale) that read
            the image only; a part that is itself a ``MaxAlpha`` adds its own parts.
        variants: each part's variant name, as its checkpoint records it.
    """

    uses_evidence: Final[bool] = False

    def __init__(self, parts: list[nn.Module], variants: list[str]) -> None:
        super().__init__()
        if len(parts) < 2 or len(parts) != len(variants):
            raise ValueError("an alpha max needs two or more parts, each with its variant")
        if any(getattr(p, "uses_evidence", False) for p in parts):
            raise ValueError("an alpha max combines image-only alpha-nets; a part reads evidence")
        flat, names = [], []
        for p, v in zip(parts, variants, strict=True):  # the max of maxima is one max
            flat += list(p.parts) if isinstance(p, MaxAlpha) else [p]
            names += p.variants if isinstance(p, MaxAlpha) else [v]
        self.parts = nn.ModuleList(flat)
        self.variants = names

    def extra_repr(self) -> str:
        return f"variants={self.variants}"

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """α ``(B, H, W)`` of ``x (B, C, H, W)``: the per-pixel maximum of the parts' α."""
        out = self.parts[0](x)
        for part in self.parts[1:]:
            out = torch.maximum(out, part(x))
        return out


def at_scale(net: nn.Module, factor: float) -> nn.Module:
    """An image-only α-Net ``net`` seen at ``factor`` (in (0, 1)) of the image's size
    (:class:`RelativeScale`); each part of a :class:`MaxAlpha` on its own, and a part already
    seen smaller at the product of the factors."""
    if isinstance(net, MaxAlpha):
        return MaxAlpha([at_scale(p, factor) for p in net.parts], net.variants)
    if isinstance(net, RelativeScale):
        return RelativeScale(net.inner, net.factor * factor)
    return RelativeScale(net, factor)


def count_parameters(module: nn.Module) -> int:
    """Number of trainable parameters."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad)
