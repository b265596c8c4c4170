"""The eyes choose the scale (``map-build --alpha-scales eyes``): a frame that looks like the
recording's normal is also seen at ½ and ¼ of its size; any other frame keeps the α of its own.

Detail an α-Net reads as a corruption at full size is averaged away when the image is seen
smaller: natural texture, dark flat furniture, another camera's noise. So the largest α over the
image at 1, ½ and ¼ of its size keeps clean frames of unseen scenes and cameras trusted — but it
trusts a corrupted patch's noise, blur and overexposure too. A patch is what only the per-pixel α
finds; a frame that looks worse than the recording's normal as a whole, the map and the eyes of
:class:`~evmap.perception.map_trust.MapTrust` find. Per frame:

1. the α-Net's α at the frame's own size, and its distrust ``d = 1 − mean α``;
2. against the recording's normal (:class:`~evmap.perception.map_trust.RecordingNormal`: the
   25th percentile of the last 20 frames' ``d``, as the eyes of ``--alpha-map on`` judge): a
   frame with ``d`` at most ``margin`` above it takes ``max(α, α at ½, α at ¼)`` per pixel; any
   frame above it keeps ``α``, and so does every frame until a whole window of 20 has been seen.

Every frame's ``d`` (of its own-size α) joins the history, so the choice follows the recording.
The whole window is what keeps a burst that *starts* the recording from becoming its normal: with
the eyes' 3 frames of warm-up the noisy first frames of a recording were the normal, and were
seen smaller (the benchmark's seed 6; docs/guide/trust.md). Now a burst is taken smaller only
once it fills three quarters of the window (15 frames), or, at the start, lasts past frame 20. A
frame with a corrupted patch large enough to raise its distrust by the margin keeps the strict α;
a smaller one may be seen smaller and trusted, and is then left to the map. The figures, and
what this misses, are in docs/guide/trust.md (*The eyes choose the scale*).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import nn

from .alpha_net import at_scale
from .map_trust import RecordingNormal

#: The fractions of the image's size a normal-looking frame is also seen at.
FACTORS = (0.5, 0.25)


@dataclass
class ScaleChoice:
    """The state of one recording's scale choice (see the module docstring).

    Args:
        net: the image-only α-Net whose α every frame takes at its own size (torch module).
        factors: the fractions (in (0, 1)) of the image's size a normal frame is also seen at.
        margin: distrust above the recording's normal that keeps a frame at its own size (the
            eyes' margin of ``--alpha-map on``).
        quantile, history: the recording's normal (:class:`RecordingNormal`).
        warmup: frames of the recording seen before any is seen smaller (a whole window).
    """

    net: nn.Module
    factors: tuple[float, ...] = FACTORS
    margin: float = 0.05
    quantile: float = 0.25
    history: int = 20
    warmup: int = 20
    frames: int = 0
    """Frames judged so far."""
    chosen: int = 0
    """Frames of those that were also seen smaller."""
    _smaller: list = field(init=False, repr=False)
    _normal: RecordingNormal = field(init=False, repr=False)

    def __post_init__(self) -> None:
        if not isinstance(self.net, nn.Module) or getattr(self.net, "uses_evidence", False):
            raise ValueError("the scale choice needs an image-only torch alpha-net (this one reads "
                             "the segmenter's evidence or runs in another runtime)")  # fmt: skip
        self._smaller = [at_scale(self.net, f) for f in self.factors]
        self._normal = RecordingNormal(self.quantile, self.history, self.warmup)

    def choose(self, x: torch.Tensor, alpha: torch.Tensor) -> tuple[torch.Tensor, float, bool]:
        """``(α', d, seen_smaller)`` of the next frame of the recording: ``x (1, C, H, W)`` is
        the α-Net's input and ``alpha (H, W)`` its α at the frame's own size; ``d`` is the
        distrust of ``alpha`` (what the eyes of map trust judge), ``α' (H, W)`` the α the frame
        takes."""
        distrust = 1.0 - float(alpha.float().mean())
        above = self._normal.excess(distrust)
        self.frames += 1
        if above is None or above > self.margin:
            return alpha, distrust, False
        self.chosen += 1
        out = alpha
        for net in self._smaller:
            out = torch.maximum(out, net(x)[0].to(out.dtype))
        return out, distrust, True
