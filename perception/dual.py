"""Dual-branch evidence (paper §4.12): an RGB branch and a depth branch, each discounted by its
own α, then fused per pixel by Dempster's rule.

``DualBranchSegmenter`` takes the ``rgbd`` input ``(B, 4, H, W)`` and returns the evidence of each
branch; ``DualAlphaNet`` (``perception.alpha_net``) gives ``(α_rgb, α_depth)``; ``fuse_dual``
discounts each branch and combines them. With ``α_depth = 0`` the depth branch is vacuous and the
result is the discounted RGB BPA (and vice versa).
"""

from __future__ import annotations

import torch
from evmap.mapping import ds
from torch import nn

from .segmenter import EvidentialSegmenter, FastFCN


class DualBranchSegmenter(nn.Module):
    """Two evidential FastFCNs: RGB (3 channels) and depth (depth + validity, 2 channels)."""

    input_kind = "rgbd"

    def __init__(self, num_classes: int, width: int = 16, evidence: str = "softplus") -> None:
        super().__init__()
        self.num_classes, self.evidence = num_classes, evidence
        self.rgb = EvidentialSegmenter(FastFCN(3, num_classes, width), num_classes, evidence, "rgb")
        self.depth = EvidentialSegmenter(
            FastFCN(2, num_classes, width), num_classes, evidence, "rgbd"
        )

    @staticmethod
    def split(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``rgbd (B, 4, H, W)`` → ``(rgb (B, 3, H, W), depth + validity (B, 2, H, W))``."""
        d = x[:, 3:4]
        return x[:, :3], torch.cat([d, (d > 0).to(d.dtype)], 1)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Evidence of the RGB and the depth branch, each ``(B, K, H, W)``."""
        rgb, depth = self.split(x)
        return self.rgb(rgb), self.depth(depth)


def fuse_dual(
    e_rgb: torch.Tensor,
    e_depth: torch.Tensor,
    alpha_rgb: torch.Tensor | None,
    alpha_depth: torch.Tensor | None,
    mode: str = "scale",
) -> tuple[torch.Tensor, torch.Tensor]:
    """Discount each branch, then Dempster-combine per pixel.

    Args:
        e_rgb, e_depth: evidence ``(B, K, H, W)``.
        alpha_rgb, alpha_depth: trust ``(B, H, W)`` (None = 1).
        mode: discount formula.

    Returns:
        ``(bpa (B, H, W, K+1), conflict (B, H, W))`` — differentiable.
    """

    def branch(e, a):
        e = e.movedim(1, -1)
        if a is not None:
            e = ds.discount(e, a, mode, validate=False)
        return ds.evidence_to_bpa(e, validate=False)

    return ds.dempster_combine(branch(e_rgb, alpha_rgb), branch(e_depth, alpha_depth))
