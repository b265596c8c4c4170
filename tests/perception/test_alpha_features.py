"""The context α-Nets' statistics, compiled: the kernel against the nets' own torch code on real
and skewed images, the pooled tail against the whole net, and onnxruntime running the tail."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from evmap.perception.alpha_features import (
    StatisticsPlan,
    pooled_statistics,
    pooled_statistics_reference,
    split_alpha,
)
from evmap.perception.alpha_net import (
    ContextAlphaNet,
    EvidenceAlphaNet,
    FrameContext,
    MaxAlpha,
    OperatingPoint,
)

PLANS = [StatisticsPlan(d, c) for d in (False, True) for c in (False, True)]


def _image(h: int, w: int, seed: int) -> torch.Tensor:
    """Noise with a flat band (where a sloppy variance formula cancels badly), a saturated
    corner and a hard edge, RGB in [0, 1] ``(1, 3, h, w)``, quantised to 8 bits like a frame."""
    rng = np.random.default_rng(seed)
    x = rng.random((3, h, w))
    x[:, : h // 3] = 0.5019608
    x[:, -h // 4 :, -w // 4 :] = 1.0
    x[1, :, : w // 5] = 0.0
    return torch.from_numpy(np.round(x * 255) / 255).float()[None]


@pytest.mark.parametrize("size", [(480, 640), (481, 643), (66, 70), (65, 1), (1, 9), (5, 6)])
def test_compiled_statistics_equal_the_torch_reference(size):
    """Every plan, sizes that need padding to multiples of 4, the two-band split (≥ 64 rows),
    one-pixel-wide and one-row images: equal to float rounding."""
    from evmap.perception import alpha_features as af

    if not af.HAVE_NUMBA:
        pytest.skip("numba is not installed")
    x = _image(*size, seed=sum(size))
    for plan in PLANS:
        got, want = pooled_statistics(x, plan), pooled_statistics_reference(x, plan)
        assert got.shape == want.shape == (1, plan.channels, (size[0] + (-size[0]) % 4) // 2,
                                           (size[1] + (-size[1]) % 4) // 2)  # fmt: skip
        torch.testing.assert_close(got, want, atol=2e-6, rtol=0)


def test_compiled_statistics_of_a_real_frame():
    from pathlib import Path

    from evmap.perception import alpha_features as af

    jpg = Path(__file__).resolve().parents[3] / "shared/data/7scenes-redkitchen-seq01/frame-000100.color.jpg"
    if not af.HAVE_NUMBA or not jpg.is_file():
        pytest.skip("numba or the kitchen frames are not here")
    from PIL import Image

    rgb = np.array(Image.open(jpg).convert("RGB"))
    x = torch.from_numpy(rgb).permute(2, 0, 1)[None].float() / 255
    plan = StatisticsPlan(True, True)
    # the anisotropy, a ratio of small energies, has the largest rounding differences
    torch.testing.assert_close(pooled_statistics(x, plan), pooled_statistics_reference(x, plan), atol=1e-5, rtol=0)


def _two_part_net(x: torch.Tensor, frame: FrameContext | None = None) -> MaxAlpha:
    """Three parts, two behind operating points as steep as the shipped ones (scale 4) that centre
    their α on ``x``."""
    torch.manual_seed(5)
    nets = [ContextAlphaNet(), ContextAlphaNet(directional=True, chroma=True), ContextAlphaNet(chroma=True)]
    parts = []
    with torch.inference_mode():
        for i, net in enumerate(nets):
            net.eval()
            median = float(torch.logit(net(x).clamp(1e-6, 1 - 1e-6)).median())
            parts.append(OperatingPoint(net, 4.0, -4.0 * median, frame if i == 1 else None))
    parts[2] = parts[2].inner  # a bare part: channels 0–4 and the last, not one slice
    return MaxAlpha(parts, ["context", "context_chroma_dir", "context_chroma"])


@pytest.mark.parametrize("frame", [None, FrameContext(weight=2.0, center=0.3, slope=20.0, lift=0.1)])
def test_pooled_tail_gives_the_whole_nets_alpha(frame):
    """The split net (statistics, then :class:`PooledAlpha`) against the :class:`MaxAlpha` it came
    from: operating points, a frame context and a part that reads a non-contiguous channel set."""
    x = _image(50, 70, seed=3)
    net = _two_part_net(x, frame)
    tail = split_alpha(net)
    assert tail is not None and tail.plan == StatisticsPlan(True, True)
    assert tail.channels[2] == [0, 1, 2, 3, 4, 10]
    with torch.inference_mode():
        want = net(x)
        got = tail(pooled_statistics_reference(x, tail.plan), (50, 70))
        winner = torch.stack([part(x) for part in net.parts]).argmax(0)
    if frame is None:  # (the frame context lowers its part everywhere)
        assert len(winner.unique()) >= 2  # the maximum takes more than one part somewhere
    torch.testing.assert_close(got, want, atol=2e-6, rtol=0)


def test_nets_the_split_does_not_take():
    assert split_alpha(ContextAlphaNet(refine=True)) is None
    assert split_alpha(ContextAlphaNet(5, range_input=True)) is None
    assert split_alpha(ContextAlphaNet(in_channels=4)) is None  # RGB-D statistics
    assert split_alpha(EvidenceAlphaNet("context")) is None
    assert split_alpha(ContextAlphaNet()) is not None


def test_onnxruntime_runs_the_pooled_tail(tmp_path, monkeypatch):
    """:class:`OnnxAccelerated` on the two-part net: the compiled statistics and the exported tail
    give the torch net's α, one export per image size, cached on disk under the tail's format."""
    pytest.importorskip("onnxruntime")
    from evmap.perception.onnx_runtime import POOLED_FORMAT, OnnxAccelerated

    monkeypatch.setenv("EVMAP_CACHE_DIR", str(tmp_path))
    x = _image(61, 83, seed=9)
    net = _two_part_net(x)
    fast = OnnxAccelerated(net, "alpha")
    with torch.inference_mode():
        torch.testing.assert_close(fast(x), net(x), atol=1e-4, rtol=0)
        fast(x)
    assert list(fast.pooled_sessions) == [(61, 83)] and fast.pooled_sessions[(61, 83)] is not None, fast.notes
    assert [p.name.split("-")[1] for p in tmp_path.glob("*.onnx")] == [f"pooled{POOLED_FORMAT}"]
