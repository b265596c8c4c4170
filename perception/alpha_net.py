"""α-Nets: lightweight networks predicting a per-pixel trust α in [0, 1] (paper §3.2, Table 3).

Every variant maps an image ``(B, C, H, W)`` (RGB in ``[0, 1]``, optionally more channels) to
``α (B, H, W)``:

- ``logistic`` — paper eq. 7, ``α = σ(wᵀ·rgb + b)``: exactly 4 parameters (a 1x1 convolution).
- ``cnn`` — three dilated 3x3 convolutions (local blur / noise / exposure statistics) and a 1x1
  head; ≈ 1.4k parameters.
- ``attn`` — the ``cnn`` features gated by channel attention (squeeze-excitation) and a spatial
  attention map; ≈ 2k parameters.

``DualAlphaNet`` holds one α-Net for the RGB branch and one for the depth branch (paper §4.12).
"""

from __future__ import annotations

from typing import Final

import torch
from torch import nn

ALPHA_VARIANTS: Final[tuple[str, ...]] = ("logistic", "cnn", "attn")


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


def make_alpha_net(variant: str, in_channels: int = 3) -> nn.Module:
    """An α-Net of the given variant (see :data:`ALPHA_VARIANTS`)."""
    if variant == "logistic":
        return LogisticAlphaNet(in_channels)
    if variant == "cnn":
        return CnnAlphaNet(in_channels)
    if variant == "attn":
        return AttnAlphaNet(in_channels)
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


def count_parameters(module: nn.Module) -> int:
    """Number of trainable parameters."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad)
