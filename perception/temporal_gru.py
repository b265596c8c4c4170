"""A small convolutional GRU that fuses the trust map α over consecutive frames (paper §4.9).

Per frame ``t`` the layer sees the α-Net's ``α_t`` and its own hidden state of the previous
frame, warped into the current frame by depth and relative pose (:func:`warp_indices`; zero where
a pixel has no correspondence). With ``x = [logit α_t, valid]``::

    r, z = σ(W_r * [x, h]), σ(W_z * [x, h])
    n    = tanh(W_n * [x, r ⊙ h])
    h_t  = (1 − z) ⊙ n + z ⊙ h
    α̃_t  = σ(logit α_t + W_o * h_t)

``W_o`` starts at zero, so an untrained layer passes α through unchanged. It is trained on clips of
consecutive frames, with the segmenter and α-Net frozen, to predict whether the segmenter is right
(binary cross-entropy, as the α-Net's own regulariser) plus a temporal smoothness term
``λ · |α̃_t − warp(α̃_{t−1})|`` on pixels with a correspondence.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt
import torch
import torch.nn.functional as F
from torch import nn

from .temporal import warp_indices

GRU_FORMAT = "evmap-alpha-gru"
GRU_VERSION = 1
_EPS = 1e-4


class AlphaGRU(nn.Module):
    """ConvGRU trust fusion; ``hidden`` channels of state, 3×3 gates.

    Args:
        hidden: channels of the hidden state ``C``.
    """

    def __init__(self, hidden: int = 8) -> None:
        super().__init__()
        self.hidden = hidden
        self.gates = nn.Conv2d(2 + hidden, 2 * hidden, 3, padding=1)
        self.cand = nn.Conv2d(2 + hidden, hidden, 3, padding=1)
        self.out = nn.Conv2d(hidden, 1, 1)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def forward(
        self, alpha: torch.Tensor, h_prev: torch.Tensor, valid: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """One step.

        Args:
            alpha: ``(B, 1, H, W)`` α-Net trust in ``[0, 1]``.
            h_prev: ``(B, C, H, W)`` warped previous hidden state (zeros where ``valid`` is 0).
            valid: ``(B, 1, H, W)`` 1 where the pixel has a correspondence in the previous frame.

        Returns:
            ``(fused α (B, 1, H, W), hidden state (B, C, H, W))``.
        """
        logit = torch.logit(alpha.clamp(_EPS, 1 - _EPS))
        x = torch.cat([logit, valid], 1)
        h = h_prev * valid
        r, z = torch.sigmoid(self.gates(torch.cat([x, h], 1))).chunk(2, 1)
        n = torch.tanh(self.cand(torch.cat([x, r * h], 1)))
        h_new = (1 - z) * n + z * h
        return torch.sigmoid(logit + self.out(h_new)), h_new


def warp_hidden(h: torch.Tensor, index: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Gather a previous hidden state ``(C, H', W')`` at ``index (H, W)`` (flat, into H'·W'),
    zero where not ``valid (H, W)``; returns ``(C, H, W)``."""
    c = h.shape[0]
    out = h.reshape(c, -1)[:, index.reshape(-1)].reshape(c, *index.shape)
    return out * valid.to(out.dtype)


@dataclass
class AlphaGRUFilter:
    """Runs a trained :class:`AlphaGRU` frame by frame (the ``--alpha-temporal gru`` of map-build)."""

    net: AlphaGRU
    depth_tol: float = 0.02
    _prev: tuple | None = None

    def __post_init__(self) -> None:
        self.net.eval()

    def reset(self) -> None:
        self._prev = None

    @torch.inference_mode()
    def update(
        self, alpha: npt.NDArray, depth: npt.NDArray, K: npt.NDArray, pose: npt.NDArray
    ) -> npt.NDArray[np.float32]:
        """Fuse the current α ``(H, W)`` with the history; returns the fused α ``(H, W)``."""
        a = torch.as_tensor(np.asarray(alpha, np.float32))
        hgt, wid = a.shape
        if self._prev is None:
            h = torch.zeros(self.net.hidden, hgt, wid)
            valid = torch.zeros(hgt, wid)
        else:
            prev_h, prev_depth, prev_K, prev_pose = self._prev
            idx, ok = warp_indices(prev_depth, prev_K, prev_pose, depth, K, pose, self.depth_tol)
            valid = torch.as_tensor(ok, dtype=torch.float32)
            h = warp_hidden(prev_h, torch.as_tensor(idx), valid)
        fused, h_new = self.net(a[None, None], h[None], valid[None, None])
        self._prev = (h_new[0], depth, K, pose)
        return fused[0, 0].numpy().astype(np.float32)


# Training -----------------------------------------------------------------------------------------


@dataclass
class GRUStep:
    """One frame of a training clip (all ``(H, W)``): α-Net trust, segmenter correctness and
    which pixels are labelled, and the correspondence into the clip's previous frame."""

    alpha: npt.NDArray[np.float32]
    correct: npt.NDArray[np.float32]
    labelled: npt.NDArray[np.bool_]
    index: npt.NDArray[np.int64]
    valid: npt.NDArray[np.bool_]


def make_clips(frames_obs, clip_len: int, depth_tol: float = 0.02) -> list[list[GRUStep]]:
    """Cut ``[(frame, observation), ...]`` of consecutive frames into clips of ``clip_len``."""
    clips, cur, prev = [], [], None
    for frame, obs in frames_obs:
        if frame.labels is None or frame.depth_m is None:
            raise ValueError(f"frame {frame.index}: GRU training needs labels and depth")
        if prev is None or len(cur) == clip_len:
            if len(cur) > 1:
                clips.append(cur)
            cur = []
            idx = np.zeros(frame.depth_m.shape, np.int64)
            ok = np.zeros(frame.depth_m.shape, bool)
        else:
            idx, ok = warp_indices(prev.depth_m, prev.K, prev.world_from_sensor, frame.depth_m,
                                   frame.K, frame.world_from_sensor, depth_tol)  # fmt: skip
        labelled = frame.labels >= 0
        cur.append(GRUStep(obs.alpha.astype(np.float32), (obs.labels == frame.labels).astype(np.float32),
                           labelled, idx, ok))  # fmt: skip
        prev = frame
    if len(cur) > 1:
        clips.append(cur)
    return clips


def clip_loss(net: AlphaGRU, clip: list[GRUStep], smooth_weight: float) -> torch.Tensor:
    """Mean over the clip's frames of BCE(α̃, correct) + ``smooth_weight`` · |α̃_t − warp α̃_{t−1}|."""
    h = None
    prev_a = None
    total = torch.zeros(())
    for step in clip:
        a = torch.as_tensor(step.alpha)[None, None]
        valid = torch.as_tensor(step.valid, dtype=torch.float32)
        idx = torch.as_tensor(step.index)
        if h is None:
            h = torch.zeros(net.hidden, *step.alpha.shape)
            valid = torch.zeros_like(valid)
        else:
            h = warp_hidden(h, idx, valid)
        fused, h_new = net(a, h[None], valid[None, None])
        lab = torch.as_tensor(step.labelled)
        fused2 = fused[0, 0]
        if lab.any():
            total = total + F.binary_cross_entropy(fused2[lab], torch.as_tensor(step.correct)[lab])
        if prev_a is not None and smooth_weight > 0 and bool(valid.any()):
            warped = warp_hidden(prev_a[None], idx, valid)[0]
            ok = valid > 0
            total = total + smooth_weight * (fused2[ok] - warped[ok]).abs().mean()
        h, prev_a = h_new[0], fused2
    return total / len(clip)


def ema_clip_loss(decay: float, clip: list[GRUStep], smooth_weight: float) -> float:
    """:func:`clip_loss` with the EMA ``α̃_t = λ·warp α̃_{t−1} + (1 − λ)·α_t`` in place of the GRU."""
    total, prev = 0.0, None
    eps = 1e-6
    for step in clip:
        a = step.alpha.astype(np.float64)
        if prev is not None:
            warped = prev.reshape(-1)[step.index]
            fused = np.where(step.valid, decay * warped + (1 - decay) * a, a)
        else:
            fused = a
        lab = step.labelled
        if lab.any():
            f = np.clip(fused[lab], eps, 1 - eps)
            c = step.correct[lab]
            total += float(-np.mean(c * np.log(f) + (1 - c) * np.log1p(-f)))
        if prev is not None and smooth_weight > 0 and step.valid.any():
            total += smooth_weight * float(np.abs(fused - warped)[step.valid].mean())
        prev = fused
    return total / len(clip)


def fit_ema_decay(
    clips: list[list[GRUStep]], smooth_weight: float = 0.5, grid: tuple[float, ...] | None = None
) -> tuple[float, dict[float, float]]:
    """The EMA decay λ (on a grid in ``[0, 0.95]``) with the lowest mean :func:`ema_clip_loss`;
    returns ``(λ, {λ: loss})``. The EMA's counterpart of :func:`train_alpha_gru`."""
    if not clips:
        raise ValueError(
            "no training clips: clips need at least 2 frames (clip length >= 2, and a sequence that long)"
        )
    grid = grid or tuple(round(0.05 * i, 2) for i in range(20))
    losses = {
        lam: float(np.mean([ema_clip_loss(lam, c, smooth_weight) for c in clips])) for lam in grid
    }
    return min(losses, key=losses.get), losses


def train_alpha_gru(
    clips: list[list[GRUStep]],
    hidden: int = 8,
    epochs: int = 20,
    lr: float = 1e-2,
    smooth_weight: float = 0.5,
    seed: int = 0,
    progress: Callable[[int, int, float], None] | None = None,
) -> AlphaGRU:
    """Fit an :class:`AlphaGRU` on clips (Adam, one clip per step, shuffled each epoch)."""
    if not clips:
        raise ValueError(
            "no training clips: clips need at least 2 frames (clip length >= 2, and a sequence that long)"
        )
    if hidden < 1 or epochs < 1 or not lr > 0:
        raise ValueError(
            f"GRU training needs hidden >= 1, epochs >= 1 and lr > 0 (got {hidden}, {epochs}, {lr})"
        )
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    net = AlphaGRU(hidden)
    opt = torch.optim.Adam(net.parameters(), lr=lr)
    for epoch in range(1, epochs + 1):
        losses = []
        for c in rng.permutation(len(clips)):
            loss = clip_loss(net, clips[c], smooth_weight)
            opt.zero_grad()
            loss.backward()
            opt.step()
            losses.append(float(loss.detach()))
        if progress is not None:
            progress(epoch, epochs, float(np.mean(losses)))
    return net.eval()


# Files --------------------------------------------------------------------------------------------


def save_alpha_gru(path: str | Path, net: AlphaGRU, meta: dict | None = None) -> None:
    """Write the layer's weights and metadata atomically (plain tensors, no pickled code)."""
    import io

    from evmap.base.files import atomic_write

    blob = {"format": GRU_FORMAT, "version": GRU_VERSION, "hidden": net.hidden,
            "state_dict": net.state_dict(), "meta": meta or {}}  # fmt: skip
    buf = io.BytesIO()
    torch.save(blob, buf)
    with atomic_write(path) as fh:
        fh.write(buf.getvalue())


def load_alpha_gru(path: str | Path) -> AlphaGRU:
    """Read a layer written by :func:`save_alpha_gru` (``MapFileError`` when it is not one)."""
    from evmap.mapping.map_files import MapFileError

    from .checkpoint import read_torch_file

    path = Path(path)
    blob = read_torch_file(path, "alpha-GRU file")
    if not isinstance(blob, dict) or blob.get("format") != GRU_FORMAT:
        raise MapFileError(f"{path}: not an evmap alpha-GRU file")
    if blob.get("version") != GRU_VERSION:
        raise MapFileError(
            f"{path}: alpha-GRU version {blob.get('version')}, this evmap reads {GRU_VERSION}"
        )
    net = AlphaGRU(int(blob["hidden"]))
    try:
        net.load_state_dict(blob["state_dict"])
    except (RuntimeError, KeyError) as exc:
        raise MapFileError(
            f"{path}: alpha-GRU weights do not fit ({str(exc).splitlines()[0]})"
        ) from None
    return net.eval()


def training_clips(
    checkpoint: str | Path,
    sequence: str,
    sequence_options: dict | None,
    corruptions: tuple[str, ...],
    probability: float,
    severities: tuple[int, ...],
    seed: int,
    clip_len: int,
) -> list[list[GRUStep]]:
    """Clips of a corrupted labelled RGB-D sequence seen by the checkpoint's frozen segmenter and
    α-Net (the training data of :func:`train_alpha_gru` and :func:`fit_ema_decay`)."""
    from evmap.datasets import open_sequence
    from evmap.datasets.corruptions import CorruptedSequence

    from .checkpoint import load_checkpoint
    from .perceiver import Perceiver

    ck = load_checkpoint(checkpoint)
    if ck.alpha_net is None:
        raise ValueError(f"{checkpoint}: the checkpoint has no alpha-net to fuse over time")
    base = open_sequence(sequence, **(sequence_options or {}))
    seq = CorruptedSequence(base, corruptions, severities, probability, seed=seed)
    perceiver = Perceiver(ck.segmenter, ck.alpha_net, "scale")
    return make_clips(((f, perceiver.perceive(f)) for f in seq), clip_len)


def fit_on_sequence(
    checkpoint: str | Path,
    sequence: str,
    sequence_options: dict | None = None,
    corruptions: tuple[str, ...] = ("gaussian_noise", "motion_blur", "fog", "dark", "overexposure"),
    probability: float = 0.8,
    severities: tuple[int, ...] = (1, 2, 3, 4, 5),
    seed: int = 0,
    clip_len: int = 6,
    epochs: int = 20,
    lr: float = 1e-2,
    smooth_weight: float = 0.5,
    hidden: int = 8,
    progress: Callable[[int, int, float], None] | None = None,
) -> tuple[AlphaGRU, dict]:
    """Train the layer on a corrupted labelled RGB-D sequence with the checkpoint's segmenter and
    α-Net frozen; returns the layer and its metadata (what it was trained on)."""
    clips = training_clips(checkpoint, sequence, sequence_options, corruptions, probability, severities,
                           seed, clip_len)  # fmt: skip
    net = train_alpha_gru(clips, hidden, epochs, lr, smooth_weight, seed, progress)
    meta = {"checkpoint": str(checkpoint), "sequence": sequence, "sequence_options": sequence_options or {},
            "corruptions": list(corruptions), "probability": probability, "severities": list(severities),
            "seed": seed, "clip_len": clip_len, "epochs": epochs, "lr": lr, "smooth_weight": smooth_weight,
            "frames": int(sum(len(c) for c in clips))}  # fmt: skip
    return net, meta
