"""Training losses (paper §3.4): ``L = L_CE + λ1·L_conflict + λ2·L_reg + λ3·L_TV`` plus the EDL loss.

Shapes: evidence ``(B, K, H, W)``, α ``(B, H, W)``, labels ``(B, H, W)`` int64 with ``ignore_index``
(default −1) for pixels without ground truth. All losses average over valid pixels.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from evmap.mapping import ds

IGNORE = -1


def _valid(labels: torch.Tensor, ignore_index: int) -> torch.Tensor:
    return (labels != ignore_index) & (labels != 255)


def discounted_probability(
    evidence: torch.Tensor, alpha: torch.Tensor | None, mode: str = "scale"
) -> torch.Tensor:
    """Expected probability ``(B, K, H, W)`` of the discounted evidence (paper eq. 9–12)."""
    e = evidence.movedim(1, -1)
    if alpha is not None:
        e = ds.discount(e, alpha, mode, validate=False)
    return ds.expected_probability(e, validate=False).movedim(-1, 1)


def cross_entropy_loss(
    probs: torch.Tensor, labels: torch.Tensor, ignore_index: int = IGNORE
) -> torch.Tensor:
    """``L_CE = −mean log p̃_y`` over valid pixels."""
    valid = _valid(labels, ignore_index)
    if not valid.any():
        return probs.sum() * 0
    p = probs.movedim(1, -1)[valid]
    y = labels[valid]
    return -torch.log(p.gather(1, y[:, None]).clamp_min(1e-12)).mean()


def edl_loss(
    evidence: torch.Tensor,
    labels: torch.Tensor,
    kl_weight: float,
    form: str = "log",
    ignore_index: int = IGNORE,
) -> torch.Tensor:
    """Evidential loss of Sensoy et al. (2018) with the KL term towards the uniform Dirichlet.

    ``form="log"``: expected cross-entropy under Dir(e+1), ``Σ_k y_k (ψ(S) − ψ(e_k + 1))``;
    ``form="mse"``: ``Σ_k (y_k − p_k)² + p_k (1 − p_k) / (S + 1)``. The KL term
    ``KL(Dir(α̃) ‖ Dir(1))`` with ``α̃ = y + (1 − y)(e + 1)`` is weighted by ``kl_weight`` (anneal it
    from 0 to 1 over the first epochs).
    """
    valid = _valid(labels, ignore_index)
    if not valid.any():
        return evidence.sum() * 0
    conc = evidence.movedim(1, -1)[valid] + 1  # (N, K)
    y = F.one_hot(labels[valid], conc.shape[1]).to(conc.dtype)
    s = conc.sum(1, keepdim=True)
    if form == "log":
        data = (y * (torch.digamma(s) - torch.digamma(conc))).sum(1)
    elif form == "mse":
        p = conc / s
        data = ((y - p) ** 2 + p * (1 - p) / (s + 1)).sum(1)
    else:
        raise ValueError(f"unknown EDL form {form!r}, expected 'log' or 'mse'")
    if kl_weight > 0:
        a = y + (1 - y) * conc
        sa = a.sum(1)
        k = a.shape[1]
        kl = (
            torch.lgamma(sa) - torch.lgamma(torch.tensor(float(k), dtype=a.dtype)) - torch.lgamma(a).sum(1)
            + ((a - 1) * (torch.digamma(a) - torch.digamma(sa)[:, None])).sum(1)
        )  # fmt: skip
        data = data + kl_weight * kl
    return data.mean()


def conflict_loss(bpa_a: torch.Tensor, bpa_b: torch.Tensor) -> torch.Tensor:
    """``L_conflict = mean K_v`` over corresponding observations ``(P, K+1)`` of the same voxels."""
    if bpa_a.shape[0] == 0:
        return bpa_a.sum() * 0
    k = bpa_a.shape[-1] - 1
    return ds.pairwise_conflict(bpa_a[..., :k], bpa_b[..., :k]).mean()


def alpha_regulariser(
    alpha: torch.Tensor, probs: torch.Tensor, labels: torch.Tensor, ignore_index: int = IGNORE
) -> torch.Tensor:
    """``L_reg``: BCE pushing α → 1 where the prediction is right and → 0 where it is wrong."""
    valid = _valid(labels, ignore_index)
    if not valid.any():
        return alpha.sum() * 0
    correct = (probs.argmax(1) == labels).to(alpha.dtype)
    a = alpha[valid].clamp(1e-6, 1 - 1e-6)
    return F.binary_cross_entropy(a, correct[valid].detach())


def total_variation(alpha: torch.Tensor) -> torch.Tensor:
    """``L_TV``: mean absolute difference of α between 4-neighbours ``(B, H, W)``."""
    dx = (alpha[:, :, 1:] - alpha[:, :, :-1]).abs()
    dy = (alpha[:, 1:, :] - alpha[:, :-1, :]).abs()
    return (dx.sum() + dy.sum()) / max(dx.numel() + dy.numel(), 1)


@dataclass(frozen=True)
class LossWeights:
    """λ weights of the total loss and the EDL term."""

    conflict: float = 0.1
    reg: float = 1.0
    tv: float = 0.01
    edl: float = 1.0


def total_loss(
    evidence: torch.Tensor,
    alpha: torch.Tensor | None,
    labels: torch.Tensor,
    weights: LossWeights,
    kl_weight: float = 0.0,
    pairs: tuple[torch.Tensor, torch.Tensor] | None = None,
    train_segmenter: bool = True,
) -> dict[str, torch.Tensor]:
    """All terms and their weighted sum (``"total"``).

    Args:
        evidence: ``(B, K, H, W)``.
        alpha: ``(B, H, W)`` or None (no α-Net).
        labels: ``(B, H, W)``.
        pairs: discounted BPAs ``(P, K+1)`` of corresponding pixels in two frames, for L_conflict.
        train_segmenter: add the EDL term (False when the segmenter is frozen).
    """
    probs = discounted_probability(evidence, alpha)
    terms = {"ce": cross_entropy_loss(probs, labels)}
    if train_segmenter and weights.edl > 0:
        terms["edl"] = edl_loss(evidence, labels, kl_weight)
    if alpha is not None:
        terms["reg"] = alpha_regulariser(alpha, probs, labels)
        terms["tv"] = total_variation(alpha)
    if pairs is not None:
        terms["conflict"] = conflict_loss(*pairs)
    scale = {
        "ce": 1.0,
        "edl": weights.edl,
        "reg": weights.reg,
        "tv": weights.tv,
        "conflict": weights.conflict,
    }
    terms["total"] = sum(scale[k] * v for k, v in terms.items())
    return terms
