"""Per-frame perception: evidence → trust α → discounted BPA, packaged as an ``Observation``."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Final

import numpy as np
import numpy.typing as npt
import torch
from evmap.mapping import ds
from torch import nn

from .alpha_net import predict_alpha
from .calibration import tempered_probability
from .segmenter import make_input, scan_input

DISCOUNTS: Final[tuple[str, ...]] = ("none", "global", "mask", "scale", "shafer", "linear")


@dataclass(frozen=True)
class Observation:
    """What perception says about one frame (grid ``(H, W)`` for images, ``(N,)`` for scans).

    Attributes:
        bpa: discounted BPA ``grid + (K+1,)`` float32.
        alpha: trust α ``grid`` float32 in ``[0, 1]``.
        probs: calibrated probabilities ``grid + (K,)``: ``softmax(log p̂ / T)`` of the expected
            probability ``p̂`` of the discounted evidence (the BPA itself is not tempered).
        labels: ``argmax probs`` ``grid`` int32.
        evidence: raw evidence before discounting ``grid + (K,)`` float32, or None.
    """

    bpa: npt.NDArray[np.float32]
    alpha: npt.NDArray[np.float32]
    probs: npt.NDArray[np.float32]
    labels: npt.NDArray[np.int32]
    evidence: npt.NDArray[np.float32] | None = None

    @property
    def uncertainty(self) -> npt.NDArray[np.float32]:
        """Ignorance ``u`` per pixel / point."""
        return self.bpa[..., -1]


class Perceiver:
    """Runs the evidential segmenter and the α-Net on a frame and discounts the evidence.

    Args:
        segmenter: an ``EvidentialSegmenter`` (or None to use ``frame.evidence``).
        alpha_net: an α-Net (needed by ``scale``/``shafer``/``linear``).
        discount: one of :data:`DISCOUNTS`; ``none`` (V1), ``global`` (V2), ``mask`` (V3, α from
            the frame's noise mask), or a formula applied with the learned α (V4).
        temperature: divides the logits ``log p̂`` for the calibrated ``probs`` (1 = off); the BPA
            that is fused keeps its evidential strength, so ignorance stays meaningful.
        global_alpha: α of ``global``.
        alpha_noisy, alpha_clean: α of ``mask``.
        device: torch device.
        alpha_input_kind: the α-Net's input kind when there is no segmenter (precomputed
            evidence): ``rgb`` or ``range``.
    """

    def __init__(
        self,
        segmenter: nn.Module | None,
        alpha_net: nn.Module | None = None,
        discount: str = "scale",
        temperature: float = 1.0,
        global_alpha: float = 0.5,
        alpha_noisy: float = 0.1,
        alpha_clean: float = 0.9,
        device: str = "cpu",
        alpha_input_kind: str = "rgb",
    ) -> None:
        if discount not in DISCOUNTS:
            raise ValueError(f"unknown discount {discount!r}, expected one of {DISCOUNTS}")
        if discount in ("scale", "shafer", "linear") and alpha_net is None:
            raise ValueError(
                f"discount {discount!r} needs an alpha-net (use 'none', 'global' or 'mask' without one)"
            )
        self.device = torch.device(device)
        self.segmenter = segmenter.to(self.device).eval() if segmenter is not None else None
        self.alpha_net = alpha_net.to(self.device).eval() if alpha_net is not None else None
        self.discount, self.temperature = discount, float(temperature)
        self.alpha_input_kind = alpha_input_kind
        from .dual import DualBranchSegmenter

        self.dual = isinstance(segmenter, DualBranchSegmenter)
        self.global_alpha, self.alpha_noisy, self.alpha_clean = (
            global_alpha,
            alpha_noisy,
            alpha_clean,
        )

    @property
    def input_kind(self) -> str:
        """What the networks read: the segmenter's input kind, else ``alpha_input_kind``."""
        if self.segmenter is not None:
            return getattr(self.segmenter, "input_kind", "rgb")
        return self.alpha_input_kind

    @torch.inference_mode()
    def perceive(self, frame, range_projection=None) -> Observation:
        """Observation of one ``Frame``; LiDAR frames need their ``RangeProjection``.

        Without a segmenter the frame's ``evidence`` is used (precomputed predictions); a frame's
        ``trust`` replaces the α-Net's α.
        """
        learned_mode = self.discount in ("scale", "shafer", "linear")
        needs_net = self.segmenter is not None or (
            learned_mode and frame.trust is None and self.alpha_net is not None
        )
        x = self._input(frame, range_projection) if needs_net else None
        if self.dual:
            return self._perceive_dual(x, frame)
        on_image = self.segmenter is not None  # evidence on the range image, not per point
        if self.segmenter is not None:
            evidence = self.segmenter(x)[0].movedim(0, -1)  # (H, W, K)
        elif frame.evidence is not None:
            evidence = torch.as_tensor(frame.evidence, device=self.device)
        else:
            raise ValueError(f"frame {frame.index}: no segmenter and no evidence in the frame")
        learned = None
        if learned_mode and frame.trust is not None:
            learned = torch.as_tensor(frame.trust, device=self.device)
        elif learned_mode and self.alpha_net is not None:
            ev = evidence
            if range_projection is not None and not on_image:  # per-point evidence onto the image
                ev = self._points_to_image(evidence, range_projection)
            learned = predict_alpha(self.alpha_net, x, ev.movedim(-1, 0)[None])[0]
            if range_projection is not None:
                learned = learned[self._rows_cols(range_projection)]
        if range_projection is not None and on_image:
            evidence = evidence[self._rows_cols(range_projection)]
        return self.observe(
            evidence.float().cpu(),
            frame.noise_mask,
            None if learned is None else learned.float().cpu(),
        )

    def _rows_cols(self, proj) -> tuple[torch.Tensor, torch.Tensor]:
        return (
            torch.as_tensor(proj.rows, device=self.device),
            torch.as_tensor(proj.cols, device=self.device),
        )

    def _points_to_image(self, evidence: torch.Tensor, proj) -> torch.Tensor:
        """Per-point evidence ``(N, K)`` on the range image ``(H, W, K)`` (0 where no point)."""
        img = torch.zeros(
            (*proj.index.shape, evidence.shape[-1]), dtype=evidence.dtype, device=self.device
        )
        img[self._rows_cols(proj)] = evidence
        return img

    def _perceive_dual(self, x: torch.Tensor, frame) -> Observation:
        """Two branches, each discounted (learned α per branch, or the global / mask α for both),
        combined by Dempster's rule (paper §4.12)."""
        from .dual import fuse_dual

        e_rgb, e_d = self.segmenter(x)
        grid = e_rgb.shape[-2:]
        if self.discount == "none":
            a_rgb = a_d = None
        elif self.discount == "global":
            a_rgb = a_d = torch.full((1, *grid), self.global_alpha)
        elif self.discount == "mask":
            mask = (
                torch.zeros((1, *grid), dtype=torch.bool)
                if frame.noise_mask is None
                else torch.as_tensor(frame.noise_mask)[None]
            )
            a_rgb = a_d = torch.where(mask, self.alpha_noisy, self.alpha_clean).float()
        else:
            a_rgb, a_d = self.alpha_net(x[:, :3], x[:, 3:4])
        mode = self.discount if self.discount in ("scale", "shafer", "linear") else "scale"
        bpa, _ = fuse_dual(e_rgb, e_d, a_rgb, a_d, mode)
        bpa = bpa[0].float().cpu().numpy()
        if not np.isfinite(bpa).all():
            raise ValueError("the segmenter produced NaN or inf evidence")
        e_hat = ds.bpa_to_evidence(bpa)
        probs = (
            tempered_probability(e_hat, self.temperature)
            if self.temperature != 1.0
            else ds.expected_probability(e_hat)
        ).astype(np.float32)
        alpha = (
            np.ones(bpa.shape[:2], np.float32) if a_rgb is None else a_rgb[0].float().cpu().numpy()
        )
        return Observation(
            bpa.astype(np.float32), alpha, probs, probs.argmax(-1).astype(np.int32), None
        )

    def observe(self, evidence, noise_mask, learned_alpha) -> Observation:
        """Discount raw evidence ``grid + (K,)`` into an :class:`Observation`.

        Inputs may be numpy arrays or torch tensors; the arithmetic runs in torch (multi-threaded)
        and the observation holds numpy arrays.
        """
        e = torch.as_tensor(
            evidence, dtype=torch.float32
        ).contiguous()  # (H, W, K) views are slow to scan
        grid = e.shape[:-1]
        if not bool(torch.isfinite(e).all()) or (e.numel() and float(e.min()) < 0):
            raise ValueError("the segmenter produced NaN, inf or negative evidence")
        mode = self.discount
        if mode == "none":
            alpha, e_hat = torch.ones(grid), e
        elif mode == "global":
            alpha = torch.full(grid, float(self.global_alpha))
            e_hat = e * self.global_alpha
        elif mode == "mask":
            mask = (
                torch.zeros(grid, dtype=torch.bool)
                if noise_mask is None
                else torch.as_tensor(np.asarray(noise_mask, bool))
            )
            alpha = torch.where(
                mask, torch.tensor(float(self.alpha_noisy)), torch.tensor(float(self.alpha_clean))
            )
            e_hat = e * alpha[..., None]
        else:
            a = (
                None
                if learned_alpha is None
                else torch.as_tensor(learned_alpha, dtype=torch.float32)
            )
            if a is None or not bool(torch.isfinite(a).all()):
                raise ValueError("the alpha-net produced no or non-finite trust values")
            alpha = a.clamp(0, 1)
            e_hat = ds.discount(e, alpha, mode, validate=False)
        bpa = ds.evidence_to_bpa(e_hat, validate=False)
        probs = (
            tempered_probability(e_hat, self.temperature)
            if self.temperature != 1.0
            else ds.expected_probability(e_hat, validate=False)
        )
        labels = e_hat.argmax(-1).to(torch.int32)  # softmax(log p̂ / T) keeps the argmax of ê
        return Observation(
            bpa.numpy(), alpha.float().numpy(), probs.numpy(), labels.numpy(), e.numpy()
        )

    def _input(self, frame, range_projection) -> torch.Tensor:
        if self.input_kind == "range":
            if range_projection is None or frame.points is None:
                raise ValueError(
                    f"frame {frame.index}: a range segmenter needs LiDAR points and their projection"
                )
            return scan_input(frame, range_projection, self.device)
        if frame.rgb is None:
            raise ValueError(f"frame {frame.index}: the segmenter needs an RGB image")
        rgb = torch.tensor(frame.rgb, device=self.device)[None]
        depth = (
            torch.as_tensor(frame.depth_m, device=self.device)[None]
            if frame.depth_m is not None
            else None
        )
        return make_input(rgb, depth, self.input_kind)
