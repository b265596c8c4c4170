"""Evidential segmenters: a small Fast-SCNN-style FCN, and a wrapper for any logit network.

Input kinds and their channels (``(B, C, H, W)`` float32):

- ``rgb``: 3 channels, RGB in ``[0, 1]``;
- ``rgbd``: 4 channels, RGB in ``[0, 1]`` and depth / ``DEPTH_NORM_M`` (0 = no measurement);
- ``range``: 5 channels of a LiDAR range image: range / ``RANGE_NORM_M``, x, y, z (same scale) and
  remission.

Logits become evidence by ``softplus`` (default) or ``exp`` of logits clamped to
``[-EXP_CLAMP, EXP_CLAMP]`` (documented because exp evidence overflows without it).
"""

from __future__ import annotations

from typing import Final

import torch
import torch.nn.functional as F
from torch import nn

INPUT_CHANNELS: Final[dict[str, int]] = {"rgb": 3, "rgbd": 4, "range": 5}
DEPTH_NORM_M: Final[float] = 5.0
RANGE_NORM_M: Final[float] = 50.0
EXP_CLAMP: Final[float] = 10.0
EVIDENCE_FUNCTIONS: Final[tuple[str, ...]] = ("softplus", "exp")


def logits_to_evidence(logits: torch.Tensor, kind: str = "softplus") -> torch.Tensor:
    """Non-negative evidence from logits: ``softplus(l)`` or ``exp(clamp(l, ±EXP_CLAMP))``."""
    if kind == "softplus":
        return F.softplus(logits)
    if kind == "exp":
        return torch.exp(logits.clamp(-EXP_CLAMP, EXP_CLAMP))
    raise ValueError(f"unknown evidence function {kind!r}, expected one of {EVIDENCE_FUNCTIONS}")


def _cbr(cin: int, cout: int, k: int = 3, stride: int = 1, groups: int = 1) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(cin, cout, k, stride, k // 2, groups=groups, bias=False),
        nn.BatchNorm2d(cout),
        nn.ReLU(inplace=True),
    )


class _DSConv(nn.Sequential):
    """Depthwise-separable conv: 3x3 depthwise then 1x1 pointwise, each with BN + ReLU."""

    def __init__(self, cin: int, cout: int, stride: int = 1) -> None:
        super().__init__(_cbr(cin, cin, 3, stride, groups=cin), _cbr(cin, cout, 1))


class _InvertedResidual(nn.Module):
    def __init__(self, cin: int, cout: int, stride: int, expand: int = 4) -> None:
        super().__init__()
        mid = cin * expand
        self.block = nn.Sequential(
            _cbr(cin, mid, 1), _cbr(mid, mid, 3, stride, groups=mid),
            nn.Conv2d(mid, cout, 1, bias=False), nn.BatchNorm2d(cout),
        )  # fmt: skip
        self.residual = stride == 1 and cin == cout

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.block(x)
        return x + y if self.residual else y


class _PyramidPooling(nn.Module):
    def __init__(self, channels: int, bins: tuple[int, ...] = (1, 2, 4)) -> None:
        super().__init__()
        self.bins = bins
        self.reduce = nn.ModuleList(_cbr(channels, channels // 4, 1) for _ in bins)
        self.out = _cbr(channels + len(bins) * (channels // 4), channels, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        size = x.shape[-2:]
        feats = [x] + [
            F.interpolate(
                r(F.adaptive_avg_pool2d(x, b)), size=size, mode="bilinear", align_corners=False
            )
            for b, r in zip(self.bins, self.reduce)
        ]
        return self.out(torch.cat(feats, 1))


class FastFCN(nn.Module):
    """A small Fast-SCNN-style FCN producing logits ``(B, K, H, W)`` at the input resolution.

    Learning-to-downsample (1/8) → global feature extractor (1/16, inverted residuals + pyramid
    pooling) → feature fusion at 1/8 → classifier → bilinear upsampling.

    Args:
        in_channels: input channels (see :data:`INPUT_CHANNELS`).
        num_classes: K.
        width: base channel width (16 gives ≈ 60k parameters).
    """

    def __init__(self, in_channels: int, num_classes: int, width: int = 16) -> None:
        super().__init__()
        w = width
        self.downsample = nn.Sequential(
            _cbr(in_channels, w, 3, 2), _DSConv(w, int(1.5 * w), 2), _DSConv(int(1.5 * w), 2 * w, 2)
        )
        self.global_features = nn.Sequential(
            _InvertedResidual(2 * w, 3 * w, 2), _InvertedResidual(3 * w, 3 * w, 1),
            _InvertedResidual(3 * w, 4 * w, 1), _PyramidPooling(4 * w),
        )  # fmt: skip
        self.fuse_low = nn.Sequential(
            nn.Conv2d(4 * w, 4 * w, 3, 1, 1, groups=4 * w, bias=False), nn.BatchNorm2d(4 * w)
        )
        self.fuse_high = nn.Sequential(
            nn.Conv2d(2 * w, 4 * w, 1, bias=False), nn.BatchNorm2d(4 * w)
        )
        self.classifier = nn.Sequential(
            _DSConv(4 * w, 4 * w), nn.Dropout(0.1), nn.Conv2d(4 * w, num_classes, 1)
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        size = x.shape[-2:]
        high = self.downsample(x)
        low = self.global_features(high)
        low = F.interpolate(low, size=high.shape[-2:], mode="bilinear", align_corners=False)
        fused = F.relu(self.fuse_low(low) + self.fuse_high(high))
        return F.interpolate(
            self.classifier(fused), size=size, mode="bilinear", align_corners=False
        )


class EvidentialSegmenter(nn.Module):
    """Turns any logit network ``(B, C, H, W) → (B, K, H, W)`` into an evidence predictor.

    Args:
        net: the logit network.
        num_classes: K (checked against the network output).
        evidence: ``softplus`` or ``exp``.
        input_kind: ``rgb``, ``rgbd``, ``range`` (recorded; see :func:`make_input`).
    """

    def __init__(
        self, net: nn.Module, num_classes: int, evidence: str = "softplus", input_kind: str = "rgb"
    ) -> None:
        super().__init__()
        if evidence not in EVIDENCE_FUNCTIONS:
            raise ValueError(
                f"unknown evidence function {evidence!r}, expected one of {EVIDENCE_FUNCTIONS}"
            )
        if input_kind not in INPUT_CHANNELS:
            raise ValueError(
                f"unknown input kind {input_kind!r}, expected one of {tuple(INPUT_CHANNELS)}"
            )
        self.net, self.num_classes, self.evidence, self.input_kind = (
            net,
            num_classes,
            evidence,
            input_kind,
        )
        self.evidence_map = None
        """An :class:`evmap.perception.evidence_calibration.EvidenceMap` that replaces the
        ``evidence`` rule (a softmax network's fitted ``confidence`` rule), or None."""

    def logits(self, x: torch.Tensor) -> torch.Tensor:
        out = self.net(x)
        if out.ndim != 4 or out.shape[1] != self.num_classes:
            raise ValueError(
                f"logit network returned {tuple(out.shape)}, expected (B, {self.num_classes}, H, W)"
            )
        return out

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Evidence ``(B, K, H, W)``, ``>= 0``."""
        return self._evidence(self.logits(x))

    def coarse_evidence(self, x: torch.Tensor, pixels=None) -> torch.Tensor:
        """Evidence ``(B, K, h, w)`` on the grid the network computes its scores on (networks
        with a ``scores`` method, e.g. TFLite models; the image's ``(H, W)`` for the others).
        ``pixels``: the ``(B, H, W, 3)`` uint8 RGB ``x`` was made from, for a network that reads
        8-bit pixels (``reads_pixels``), which then skips turning ``x`` back into them."""
        if not hasattr(self.net, "scores"):
            return self(x)
        if pixels is not None and getattr(self.net, "reads_pixels", False):
            out = self.net.scores(x, pixels)
        else:
            out = self.net.scores(x)
        if out.ndim != 4 or out.shape[1] != self.num_classes:
            raise ValueError(
                f"logit network returned {tuple(out.shape)}, expected (B, {self.num_classes}, h, w)"
            )
        if out.shape[-2] > x.shape[-2] or out.shape[-1] > x.shape[-1]:  # finer than the image
            out = F.interpolate(out, size=x.shape[-2:], mode="bilinear", align_corners=False)
        return self._evidence(out)

    def _evidence(self, logits: torch.Tensor) -> torch.Tensor:
        if self.evidence_map is not None:
            return self.evidence_map.torch_evidence(logits, 1)
        return logits_to_evidence(logits, self.evidence)


def make_segmenter(
    input_kind: str, num_classes: int, width: int = 16, evidence: str = "softplus"
) -> EvidentialSegmenter:
    """The default segmenter: :class:`FastFCN` for ``input_kind``, wrapped as evidential."""
    if input_kind not in INPUT_CHANNELS:
        raise ValueError(
            f"unknown input kind {input_kind!r}, expected one of {tuple(INPUT_CHANNELS)}"
        )
    return EvidentialSegmenter(
        FastFCN(INPUT_CHANNELS[input_kind], num_classes, width), num_classes, evidence, input_kind
    )


def make_input(
    rgb: torch.Tensor | None, depth_m: torch.Tensor | None = None, kind: str = "rgb"
) -> torch.Tensor:
    """Network input ``(B, C, H, W)`` from ``rgb (B, H, W, 3) uint8`` and ``depth_m (B, H, W)``."""
    if kind == "range":
        raise ValueError("range inputs are built by range_input()")
    x = rgb.permute(0, 3, 1, 2).float() / 255.0
    if kind == "rgbd":
        if depth_m is None:
            raise ValueError("input kind 'rgbd' needs depth")
        d = (
            torch.nan_to_num(depth_m.float(), nan=0.0, posinf=0.0, neginf=0.0).clamp_min(0)
            / DEPTH_NORM_M
        )
        x = torch.cat([x, d[:, None]], 1)
    return x


def scan_input(frame, projection, device: str = "cpu") -> torch.Tensor:
    """The range network input ``(1, 5, H, W)`` of a LiDAR ``frame`` (points, optional intensity)
    on its ``projection`` (:func:`evmap.datasets.range_image.spherical_projection`): range,
    x, y, z and remission (0 without intensities), scaled by :func:`range_input`."""
    import numpy as np
    from evmap.datasets.range_image import range_image_channels

    remission = (
        frame.intensity if frame.intensity is not None else np.zeros(len(frame.points), np.float32)
    )
    ch = range_image_channels(frame.points, remission, projection)
    return range_input(torch.as_tensor(ch, device=device)[None])


def range_input(channels: torch.Tensor) -> torch.Tensor:
    """Scale a ``(B, 5, H, W)`` range image (range, x, y, z in metres; remission) for the network."""
    x = channels.float().clone()
    x[:, :4] /= RANGE_NORM_M
    return x
