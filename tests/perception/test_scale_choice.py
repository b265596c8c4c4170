"""The eyes choose the scale (``--alpha-scales eyes``): which frames are also seen smaller, and
the α they then take, against hand-computed answers."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from evmap.datasets.frame import Frame
from evmap.perception.map_trust import RecordingNormal
from evmap.perception.perceiver import Perceiver
from evmap.perception.scale_choice import ScaleChoice
from torch import nn


class Detail(nn.Module):
    """α = 1 − the mean over channels of |x − its 3×3 mean|: fine detail is distrusted. A
    one-pixel checkerboard has no detail left once 2×2 blocks are averaged (α 1 there)."""

    uses_evidence = False

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        m = F.avg_pool2d(x, 3, 1, 1, count_include_pad=False)
        return (1 - (x - m).abs().mean(1)).clamp(0, 1)


def checker(amplitude: int, h: int = 64, w: int = 64) -> np.ndarray:
    """A grey ``h×w`` RGB image, ``128 ± amplitude`` in a one-pixel checkerboard."""
    sign = np.where((np.add.outer(np.arange(h), np.arange(w)) % 2) == 0, 1, -1)
    return np.repeat((128 + amplitude * sign).astype(np.uint8)[..., None], 3, -1)


def test_recording_normal_is_the_quantile_of_the_frames_before():
    normal = RecordingNormal(quantile=0.25, history=4, warmup=3)
    assert normal.excess(0.1) is None and normal.excess(0.3) is None and normal.excess(0.2) is None
    # [0.1, 0.3, 0.2]: the 25th percentile is 0.15
    assert normal.excess(0.5) == pytest.approx(0.35)
    # the last 4: [0.3, 0.2, 0.5, 0.4] after this one; before it [0.1, 0.3, 0.2, 0.5]: 0.175
    assert normal.excess(0.4) == pytest.approx(0.225)
    assert normal.excess(0.2) == pytest.approx(0.2 - 0.275)  # [0.3, 0.2, 0.5, 0.4]: 0.275


def _taken_smaller(perceiver, plain, amplitudes) -> list[bool]:
    """Which frames of checkerboards of these ``amplitudes`` the perceiver took smaller (α 1
    everywhere: a one-pixel checkerboard has no detail at half size); the others must carry the
    α-Net's own α, and every frame the distrust of that own α."""
    taken = []
    for i, amplitude in enumerate(amplitudes):
        rgb = checker(amplitude)
        frame = Frame(index=i, timestamp_s=0.0, rgb=rgb, evidence=np.ones((64, 64, 2), np.float32))
        obs, own = perceiver.perceive(frame), plain.perceive(frame)
        assert own.alpha.mean() < 0.9  # the texture is distrusted at full size
        assert obs.eyes_distrust == pytest.approx(1 - float(own.alpha.mean()), abs=1e-6)
        smaller = bool(np.allclose(obs.alpha, 1.0))
        if not smaller:  # kept at its own size: the α-Net's α, untouched
            np.testing.assert_array_equal(obs.alpha, own.alpha)
        taken.append(smaller)
    return taken


def test_normal_frames_are_also_seen_smaller_and_take_the_largest_alpha():
    """With a warm-up of 3 frames: frames 0–3 and 5 show the same texture, frame 4 three times
    as much. Frames 0–2 build the normal; frame 3 is at it (taken smaller); frame 4 lies far above
    it (kept at its own size); frame 5 is back at the normal (the 25th percentile of
    [d0 × 4, d4] is d0)."""
    net = Detail()
    choice = ScaleChoice(net, warmup=3)
    perceiver, plain = (
        Perceiver(None, net, "scale", scale_choice=choice),
        Perceiver(None, net, "scale"),
    )
    assert _taken_smaller(perceiver, plain, (40, 40, 40, 40, 120, 40)) == [False] * 3 + [
        True,
        False,
        True,
    ]
    assert (choice.frames, choice.chosen) == (6, 2)


def test_a_burst_that_starts_the_recording_is_not_its_normal():
    """The default waits for a whole window (20 frames): a recording that starts with 10 frames
    of heavy texture (a burst) and goes on with light texture. None of the first 20 is taken
    smaller — with a warm-up of 3 the burst's frames 3–9 would have been its normal. From frame
    20 the light frames are at the normal (the 25th percentile of 10 heavy and 10 light frames
    is a light one's) and are taken smaller; a second burst at frames 24–25 is not."""
    net = Detail()
    amplitudes = [120] * 10 + [40] * 14 + [120] * 2 + [40]
    plain = Perceiver(None, net, "scale")
    taken = _taken_smaller(
        Perceiver(None, net, "scale", scale_choice=ScaleChoice(net)), plain, amplitudes
    )
    assert taken == [False] * 20 + [True] * 4 + [False] * 2 + [True]
    early = _taken_smaller(Perceiver(None, net, "scale", scale_choice=ScaleChoice(net, warmup=3)),
                           plain, amplitudes[:10])  # fmt: skip
    assert early == [False] * 3 + [True] * 7


def test_scale_choice_needs_an_image_only_torch_alpha_net():
    class ReadsEvidence(Detail):
        uses_evidence = True

    with pytest.raises(ValueError, match="image-only torch alpha-net"):
        ScaleChoice(ReadsEvidence())
    with pytest.raises(ValueError, match="image-only torch alpha-net"):
        ScaleChoice(lambda x: x)  # an ONNX or LiteRT session is no torch module


def test_clean_trust_as_the_eyes_choose_scores_recordings_in_order():
    """``map-eval selectivity --alpha-scales eyes``: a recording of 28 equal textured frames, its
    set every 7th of them, and a photo. At full size frames 0, 7 and 14 (the first window of 20)
    keep their own α, 21 is taken smaller (α 1: a one-pixel checkerboard has no detail at half
    size); at half size every frame's own α is already 1. The photo alone keeps its own α."""
    from evmap.tools.lab.eval_selectivity import score_sets_choosing_scales

    net = Detail()
    frames = [(f"frame {i}", checker(40)) for i in range(28)]
    photo = checker(40, 48, 80)
    sets = {"rec": frames[::7], "photo": [("photo", photo)]}
    r = score_sets_choosing_scales(net, sets, {"rec": (frames, 7)})
    own = float(net(torch.tensor(checker(40)).permute(2, 0, 1)[None].float() / 255).mean())
    assert own < 0.9
    rec = r["rec"]
    assert [i["alpha_x1"] for i in rec["images"]] == pytest.approx([own] * 3 + [1.0], abs=1e-5)
    assert [i["alpha_x0.5"] for i in rec["images"]] == pytest.approx([1.0] * 4, abs=1e-6)
    assert (rec["seen_smaller_x1"], rec["seen_smaller_x0.5"]) == (1, 1)
    assert rec["mean_alpha"] == pytest.approx((3 * own + 1) / 4, abs=1e-5)
    p = r["photo"]
    assert p["images"][0]["alpha_x1"] < 0.9 and p["seen_smaller_x1"] == 0
