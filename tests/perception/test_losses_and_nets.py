"""Losses with hand-computed values; alpha-nets; segmenter wrapper; temperature recovery."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from evmap.mapping import ds
from evmap.perception.alpha_net import DualAlphaNet, count_parameters, make_alpha_net
from evmap.perception.calibration import fit_temperature, tempered_probability
from evmap.perception.losses import (
    alpha_regulariser,
    conflict_loss,
    cross_entropy_loss,
    edl_loss,
    total_variation,
)
from evmap.perception.segmenter import EvidentialSegmenter, logits_to_evidence, make_segmenter


def _ev(values):  # (K,) → (1, K, 1, 1)
    return torch.tensor(values, dtype=torch.float64).reshape(1, -1, 1, 1)


def test_edl_loss_known_values():
    y = torch.zeros((1, 1, 1), dtype=torch.long)
    # e = (1, 0): concentration (2, 1), S = 3; log form ψ(3) − ψ(2) = 1/2
    assert edl_loss(_ev([1.0, 0.0]), y, 0.0, "log").item() == pytest.approx(0.5)
    # mse form: p = (2/3, 1/3): (1/3)² + (1/3)² + Σ p(1−p)/(S+1) = 2/9 + 1/9
    assert edl_loss(_ev([1.0, 0.0]), y, 0.0, "mse").item() == pytest.approx(1 / 3)
    # KL term: e = (0, 3), y = 0 → α̃ = (1, 4): KL(Dir(1,4) || Dir(1,1)) = log 4 − 3/4
    with_kl = edl_loss(_ev([0.0, 3.0]), y, 1.0, "log").item()
    without = edl_loss(_ev([0.0, 3.0]), y, 0.0, "log").item()
    assert with_kl - without == pytest.approx(math.log(4) - 0.75)
    # the KL term vanishes when all evidence is on the true class
    assert edl_loss(_ev([5.0, 0.0]), y, 1.0) == pytest.approx(edl_loss(_ev([5.0, 0.0]), y, 0.0))


def test_cross_entropy_tv_reg_known_values():
    probs = torch.tensor([[0.7, 0.3], [0.2, 0.8]], dtype=torch.float64).T.reshape(1, 2, 1, 2)
    labels = torch.tensor([[[0, -1]]])
    assert cross_entropy_loss(probs, labels).item() == pytest.approx(-math.log(0.7))
    alpha = torch.tensor([[[0.0, 1.0], [1.0, 1.0]]])
    assert total_variation(alpha).item() == pytest.approx(0.5)
    a = torch.tensor([[[0.8, 0.6]]], dtype=torch.float64)
    # pixel 0 correct (argmax 0 = label 0) → −log 0.8; pixel 1 wrong (argmax 1, label 0) → −log 0.4
    labels2 = torch.tensor([[[0, 0]]])
    assert alpha_regulariser(a, probs, labels2).item() == pytest.approx(
        -(math.log(0.8) + math.log(0.4)) / 2
    )


def test_conflict_loss_lowers_alpha_where_frames_disagree():
    """Two frames see the same 20 pixels; on half of them their evidence disagrees."""
    k, n = 3, 20
    e_a = torch.zeros(n, k, dtype=torch.float64)
    e_b = torch.zeros(n, k, dtype=torch.float64)
    e_a[:, 0] = 8.0
    e_b[:10, 0] = 8.0  # agree
    e_b[10:, 1] = 8.0  # disagree
    logits = torch.zeros(
        2, n, dtype=torch.float64, requires_grad=True
    )  # free per-pixel α for each frame
    opt = torch.optim.SGD([logits], lr=5.0)
    for _ in range(100):
        alpha = torch.sigmoid(logits)
        bpa_a = ds.evidence_to_bpa(
            ds.discount(e_a, alpha[0], "scale", validate=False), validate=False
        )
        bpa_b = ds.evidence_to_bpa(
            ds.discount(e_b, alpha[1], "scale", validate=False), validate=False
        )
        loss = conflict_loss(bpa_a, bpa_b)
        opt.zero_grad()
        loss.backward()
        opt.step()
    alpha = torch.sigmoid(logits).detach()
    assert (alpha[:, 10:] < 0.3).all()  # discounted where the frames conflict
    assert torch.allclose(
        alpha[:, :10], torch.full((2, 10), 0.5, dtype=torch.float64)
    )  # no gradient where they agree


def test_alpha_net_sizes_and_ranges():
    assert count_parameters(make_alpha_net("logistic")) == 4
    for variant in ("cnn", "attn"):
        assert 100 < count_parameters(make_alpha_net(variant)) < 10_000
    x = torch.rand(2, 3, 24, 32)
    for variant in ("logistic", "cnn", "attn"):
        a = make_alpha_net(variant)(x)
        assert a.shape == (2, 24, 32) and (a > 0).all() and (a < 1).all()
    net = make_alpha_net("logistic")
    with torch.no_grad():
        net.linear.weight[:] = torch.tensor([1.0, 2.0, 3.0]).reshape(1, 3, 1, 1)
        net.linear.bias[:] = -3.0
    px = torch.tensor([0.5, 0.25, 0.5]).reshape(1, 3, 1, 1)
    assert net(px).item() == pytest.approx(1 / (1 + math.exp(-(0.5 + 0.5 + 1.5 - 3.0))))
    ar, ad = DualAlphaNet("cnn")(x, torch.rand(2, 1, 24, 32))
    assert ar.shape == ad.shape == (2, 24, 32)


def test_directional_energy_known_answers(tmp_path):
    from evmap.perception.alpha_net import directional_energy
    from evmap.perception.checkpoint import load_alpha_net, save_alpha_checkpoint

    # horizontal stripes of period 2: every neighbour but the one at 0° differs by 1
    g = torch.zeros(1, 1, 20, 20)
    g[..., ::2, :] = 1
    e = directional_energy(g)[0, :, 10, 10]
    torch.testing.assert_close(e[:4], torch.tensor([0.0, 4.0, 4.0, 4.0]))
    assert e[4].item() == pytest.approx(4 / 4.01)
    # a flat image has no gradient and no anisotropy; a checkerboard is isotropic along the axes
    assert directional_energy(torch.full((1, 1, 8, 8), 0.3)).abs().max().item() == 0.0
    board = (torch.arange(12)[:, None] + torch.arange(12)[None]) % 2
    e = directional_energy(board.float()[None, None])[0, :, 6, 6]
    torch.testing.assert_close(e[:4], torch.tensor([4.0, 0.0, 4.0, 0.0]))
    # the variant sees 5 more channels, keeps its size in and out, and round-trips as a checkpoint
    net = make_alpha_net("context_dir").eval()
    assert count_parameters(net) - count_parameters(make_alpha_net("context")) == 5 * 9 * 24
    save_alpha_checkpoint(tmp_path / "d.pt", net, "context_dir")
    again, meta = load_alpha_net(tmp_path / "d.pt")
    x = torch.rand(1, 3, 30, 42)
    with torch.inference_mode():
        torch.testing.assert_close(again(x), net(x))
    assert meta["alpha_variant"] == "context_dir" and again(x).shape == (1, 30, 42)
    # context_wide: the same net with 32 channels instead of 24 (local 5·32·9+32, four dilated
    # 32·32·9+32, head 64·32+32 and 32+1), round-tripped with its width
    wide = make_alpha_net("context_wide").eval()
    assert count_parameters(wide) == 1472 + 4 * 9248 + 2080 + 33 == 40577
    save_alpha_checkpoint(tmp_path / "w.pt", wide, "context_wide")
    again, meta = load_alpha_net(tmp_path / "w.pt")
    with torch.inference_mode():
        torch.testing.assert_close(again(x), wide(x))
    assert meta["alpha_variant"] == "context_wide" and again.hidden == 32
    # context_refine: context plus a full-resolution correction (6·8·9+8, 8·8·9+8, 8+1 parameters)
    # that starts at 0, so untrained it is the context net with the same weights
    refine = make_alpha_net("context_refine").eval()
    base = make_alpha_net("context").eval()
    assert count_parameters(refine) - count_parameters(base) == 440 + 584 + 9
    base.load_state_dict(
        {k: v for k, v in refine.state_dict().items() if not k.startswith("refiner")}
    )
    with torch.inference_mode():
        torch.testing.assert_close(refine(x), base(x))
        torch.nn.init.normal_(refine.refiner[-1].weight)  # a trained correction moves alpha
        assert (refine(x) - base(x)).abs().max() > 1e-3
    save_alpha_checkpoint(tmp_path / "r.pt", refine, "context_refine")
    again, meta = load_alpha_net(tmp_path / "r.pt")
    with torch.inference_mode():
        torch.testing.assert_close(again(x), refine(x))
    assert meta["alpha_variant"] == "context_refine" and again.refine


def test_chroma_energy_known_answers(tmp_path):
    from evmap.perception.alpha_net import chroma_energy
    from evmap.perception.checkpoint import load_alpha_net, save_alpha_checkpoint

    # grey texture (R = G = B) has no colour energy, however strong it is
    grey = torch.rand(1, 1, 40, 40).expand(1, 3, 40, 40)
    assert chroma_energy(grey).abs().max().item() == 0.0
    # independent noise of std s in each channel: o1 = R - G has std s·√2, o2 = (R+G)/2 - B
    # s·√1.5; away from the border c - box3(c) keeps 8/9 of a white channel's variance, and
    # E|N(0, v)| = √(2v/π): E = 4·√(2/π)·√(8/9)·(√2 + √1.5)·s
    s = 0.05
    noise = torch.randn(1, 3, 300, 300, generator=torch.Generator().manual_seed(0)) * s
    expected = 4 * math.sqrt(2 / math.pi) * math.sqrt(8 / 9) * (math.sqrt(2) + math.sqrt(1.5)) * s
    inner = chroma_energy(0.5 + noise)[0, 0, 1:-1, 1:-1]
    assert inner.mean().item() == pytest.approx(expected, rel=0.01)
    # the variant sees one more channel, and round-trips as a checkpoint
    net = make_alpha_net("context_chroma").eval()
    assert count_parameters(net) - count_parameters(make_alpha_net("context")) == 9 * 24
    save_alpha_checkpoint(tmp_path / "c.pt", net, "context_chroma")
    again, meta = load_alpha_net(tmp_path / "c.pt")
    x = torch.rand(1, 3, 30, 42)
    with torch.inference_mode():
        torch.testing.assert_close(again(x), net(x))
    assert meta["alpha_variant"] == "context_chroma" and again.chroma
    # both statistics: 5 directional channels before the colour one, which stays last
    both = make_alpha_net("context_chroma_dir").eval()
    assert count_parameters(both) - count_parameters(make_alpha_net("context")) == 6 * 9 * 24
    f = both.statistics(x, directional=True, chroma=True)
    torch.testing.assert_close(f[:, -1:], chroma_energy(x))
    save_alpha_checkpoint(tmp_path / "cd.pt", both, "context_chroma_dir")
    again, meta = load_alpha_net(tmp_path / "cd.pt")
    with torch.inference_mode():
        torch.testing.assert_close(again(x), both(x))
    assert again.chroma and again.directional


def test_chroma_alpha_trusts_brightness_texture_not_colour_noise():
    """The same noise, std 0.05 on a mid-grey image (the grey high-pass energy of the
    ``gaussian_noise`` corruption at severity 1), once shared by the three channels (a fine
    brightness texture: stone, foliage, a sensor's luminance grain) and once independent in each
    (the corruption): the bundled chroma α-Net trusts the first and distrusts the second; the
    default α-Net, which sees the grey level only, distrusts both."""
    from evmap.perception.checkpoint import load_alpha_net
    from evmap.tools.config import DEFAULT_ALPHA

    g = torch.Generator().manual_seed(0)
    texture = (0.5 + 0.05 * torch.randn(1, 1, 240, 320, generator=g)).expand(1, 3, 240, 320)
    noise = 0.5 + 0.05 * torch.randn(1, 3, 240, 320, generator=g)
    chroma = load_alpha_net(DEFAULT_ALPHA["evmap"].with_name("alpha_rgb_chroma.pt"))[0].eval()
    grey = load_alpha_net(DEFAULT_ALPHA["evmap"])[0].eval()
    with torch.inference_mode():
        assert chroma(texture.clamp(0, 1)).mean() > 0.9
        assert chroma(noise.clamp(0, 1)).mean() < 0.1
        assert grey(texture.clamp(0, 1)).mean() < 0.1


def _assert_onnx_gives_alpha(net, x, onnx_path, source: str) -> None:
    """The α-Net ``net`` exported to ONNX at the size of ``x (1, 3, H, W)`` gives its α on ``x``
    under onnxruntime (to 1e-5)."""
    import onnxruntime as ort
    from evmap.perception.onnx_export import export_alpha_net

    h, w = x.shape[-2:]
    onnx = export_alpha_net(net, onnx_path, (h, w), 6, 3, source)
    sess = ort.InferenceSession(str(onnx), providers=["CPUExecutionProvider"])
    got = sess.run(None, {sess.get_inputs()[0].name: x.numpy()})[0]
    with torch.inference_mode():
        np.testing.assert_allclose(got.reshape(1, h, w), net(x).numpy(), atol=1e-5)


def test_alpha_max_is_the_larger_alpha_and_round_trips(tmp_path):
    """``map-train --mode alpha_max`` of the default and the chroma α-Net: α is their per-pixel
    maximum (exactly), the checkpoint reloads with both operating points, and the combination
    keeps what each trusts: grey-level texture (the chroma net's 0.9998 where the default gives
    0.0002) is trusted, colour noise that both distrust stays distrusted. Bad parts are refused
    with one line naming the file."""
    from evmap.mapping.map_files import MapFileError
    from evmap.perception.alpha_net import MaxAlpha
    from evmap.perception.checkpoint import load_alpha_net, save_alpha_checkpoint
    from evmap.tools.cli import train_app
    from evmap.tools.config import DEFAULT_ALPHA
    from typer.testing import CliRunner

    grey_path = DEFAULT_ALPHA["evmap"]
    chroma_path = grey_path.with_name("alpha_rgb_chroma.pt")
    out = tmp_path / "max.pt"
    res = CliRunner().invoke(train_app, ["--out", str(out), "--mode", "alpha_max",
                                         "--alpha-part", str(grey_path), "--alpha-part", str(chroma_path)])  # fmt: skip
    assert res.exit_code == 0, res.output
    both, meta = load_alpha_net(out)
    assert isinstance(both, MaxAlpha) and meta["alpha_variant"] == "max"
    assert [m["alpha_variant"] for m in meta["parts"]] == ["context", "context_chroma"]
    assert all("operating_point" in m for m in meta["parts"])
    grey, chroma = load_alpha_net(grey_path)[0], load_alpha_net(chroma_path)[0]
    g = torch.Generator().manual_seed(0)
    texture = (0.5 + 0.05 * torch.randn(1, 1, 240, 320, generator=g)).expand(1, 3, 240, 320)
    noise = 0.5 + 0.05 * torch.randn(1, 3, 240, 320, generator=g)
    photo = torch.rand(1, 3, 120, 160, generator=g)
    with torch.inference_mode():
        for x in (texture.clamp(0, 1), noise.clamp(0, 1), photo):
            assert torch.equal(both(x), torch.maximum(grey(x), chroma(x)))
        assert both(texture.clamp(0, 1)).mean() > 0.9  # the chroma net vouches for it
        assert both(noise.clamp(0, 1)).mean() < 0.1  # both distrust colour noise
    # the checkpoint written again from the loaded net is the same net; ONNX gives its α
    save_alpha_checkpoint(tmp_path / "again.pt", both, "max")
    with torch.inference_mode():
        assert torch.equal(load_alpha_net(tmp_path / "again.pt")[0](photo), both(photo))
    _assert_onnx_gives_alpha(both, photo, tmp_path / "max.onnx", str(out))
    # a max of a max and a third net is one max of three parts, and round-trips
    third = tmp_path / "three.pt"
    res = CliRunner().invoke(train_app, ["--out", str(third), "--mode", "alpha_max",
                                         "--alpha-part", str(out), "--alpha-part", str(grey_path)])  # fmt: skip
    assert res.exit_code == 0, res.output
    three, meta3 = load_alpha_net(third)
    assert [m["alpha_variant"] for m in meta3["parts"]] == ["context", "context_chroma", "context"]
    with torch.inference_mode():
        assert torch.equal(three(photo), both(photo))
    # one part, or a part that is not an alpha checkpoint: one line, exit 2
    res = CliRunner().invoke(train_app, ["--out", str(tmp_path / "x.pt"), "--mode", "alpha_max",
                                         "--alpha-part", str(grey_path)])  # fmt: skip
    assert res.exit_code == 2 and "two or more --alpha-part" in res.output
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint")
    res = CliRunner().invoke(train_app, ["--out", str(tmp_path / "x.pt"), "--mode", "alpha_max",
                                         "--alpha-part", str(grey_path), "--alpha-part", str(junk)])  # fmt: skip
    assert res.exit_code != 0 and "junk.pt" in res.output and "Traceback" not in res.output
    # a stored alpha max whose parts are missing names the file
    torch.save({"format": "evmap-alpha", "version": 1, "alpha_variant": "max", "parts": []},
               tmp_path / "empty.pt")  # fmt: skip
    with pytest.raises(MapFileError, match="empty.pt: an alpha max needs two or more parts"):
        load_alpha_net(tmp_path / "empty.pt")


def test_local_std_known_answers_and_float32_stability():
    import copy

    from evmap.datasets import open_sequence
    from evmap.perception.alpha_net import local_std
    from evmap.perception.checkpoint import load_alpha_net
    from evmap.tools.config import DEFAULT_ALPHA

    # a 0/1 checkerboard: 13 of one value in a full 5x5 window, 5 of 9 in the corner's cut window
    board = ((torch.arange(9)[:, None] + torch.arange(11)[None]) % 2).double()[None, None]
    std = local_std(board, 2)[0, 0]
    assert std[4, 5].item() == pytest.approx(math.sqrt(13 / 25 * 12 / 25))
    assert std[0, 0].item() == pytest.approx(math.sqrt(5 / 9 * 4 / 9))
    assert std[0, 5].item() == pytest.approx(math.sqrt(8 / 15 * 7 / 15))  # 3 rows x 5 columns
    # a bright flat region with a faint texture: in float32, E[g²] − E[g]² loses ~1e-3 of the
    # standard deviation (8e-4 here); the differences to the window's centre keep it to 1e-6
    torch.manual_seed(0)
    g = 0.9 + 1e-4 * torch.rand(1, 1, 120, 160, dtype=torch.float64)
    assert (local_std(g.float(), 2).double() - local_std(g, 2)).abs().max().item() < 1e-5
    # so the shipped α-Net in float32 equals itself in float64 on a frame with flat walls
    # (it differed by 0.008 with the cancelling formula)
    net = load_alpha_net(DEFAULT_ALPHA["evmap"])[0].eval()
    rgb = open_sequence("synthetic://room?n_frames=1&width=320&height=240&seed=11")[0].rgb
    x = torch.as_tensor(rgb).permute(2, 0, 1)[None].float() / 255
    with torch.inference_mode():
        a32, a64 = net(x), copy.deepcopy(net).double()(x.double())
    assert (a32.double() - a64).abs().max().item() < 1e-4


def test_evidential_wrapper_and_segmenter():
    class Const(torch.nn.Module):
        def forward(self, x):
            return torch.stack([x[:, 0] * 0 + 2.0, x[:, 0] * 0 - 1.0], 1)

    seg = EvidentialSegmenter(Const(), 2, "softplus")
    e = seg(torch.zeros(1, 3, 4, 5))
    np.testing.assert_allclose(e[0, :, 0, 0].numpy(), np.log1p(np.exp([2.0, -1.0])), rtol=1e-6)
    assert logits_to_evidence(torch.tensor([100.0]), "exp").item() == pytest.approx(math.exp(10.0))
    with pytest.raises(ValueError, match="expected"):
        EvidentialSegmenter(Const(), 3)(torch.zeros(1, 3, 4, 5))
    fcn = make_segmenter("rgbd", 6).eval()
    out = fcn(torch.rand(1, 4, 48, 64))
    assert out.shape == (1, 6, 48, 64) and (out >= 0).all()


def test_temperature_recovers_known_value():
    rng = np.random.default_rng(0)
    e = rng.gamma(1.0, 4.0, (40_000, 5))
    t_true = 2.5
    # labels drawn from softmax(log p̂ / T): temperature scaling of the logits log p̂
    p = tempered_probability(e, t_true)
    labels = (rng.uniform(size=(len(p), 1)) > p.cumsum(1)).sum(1)
    assert fit_temperature(e, labels) == pytest.approx(t_true, rel=0.05)


def test_tempered_probability_known_values():
    e = np.array([[3.0, 1.0, 0.0]])  # p̂ = (4, 2, 1) / 7
    for t in (0.5, 1.0, 2.0):
        w = np.array([4.0, 2.0, 1.0]) ** (1 / t)
        np.testing.assert_allclose(tempered_probability(e, t), w[None] / w.sum(), rtol=1e-12)
        torch_p = tempered_probability(torch.tensor(e), t)
        np.testing.assert_allclose(torch_p.numpy(), w[None] / w.sum(), rtol=1e-9)
    np.testing.assert_allclose(tempered_probability(e, 1.0), ds.expected_probability(e), rtol=1e-12)
    with pytest.raises(ValueError, match="positive"):
        tempered_probability(e, 0.0)
    with pytest.raises(ValueError, match="no labelled"):
        fit_temperature(np.ones((3, 5)), np.full(3, -1))


def test_alpha_max_over_scales_sees_the_image_smaller_too(tmp_path):
    """``map-train --mode alpha_max --part-scale 1 --part-scale 0.5``: α is the per-pixel
    maximum of the net on the image and on the image shrunk to half by 2×2 area averaging (α
    brought back bilinearly), by hand; the checkpoint reloads to the same α, ONNX gives it; a
    factor outside (0, 1] or a single part at a single scale is refused in one line."""
    import torch.nn.functional as F
    from evmap.perception.alpha_net import MaxAlpha, RelativeScale
    from evmap.perception.checkpoint import load_alpha_net, save_alpha_checkpoint
    from evmap.tools.cli import train_app
    from evmap.tools.config import DEFAULT_ALPHA
    from typer.testing import CliRunner

    grey_path = DEFAULT_ALPHA["evmap"]
    out = tmp_path / "scales.pt"
    res = CliRunner().invoke(train_app, ["--out", str(out), "--mode", "alpha_max", "--alpha-part",
                                         str(grey_path), "--part-scale", "1", "--part-scale", "0.5"])  # fmt: skip
    assert res.exit_code == 0, res.output
    assert "at 1, 0.5 of the image's size" in res.output and "warning" not in res.output
    both, meta = load_alpha_net(out)
    assert isinstance(both, MaxAlpha) and isinstance(both.parts[1], RelativeScale)
    assert [m.get("relative_scale") for m in meta["parts"]] == [None, 0.5]
    grey = load_alpha_net(grey_path)[0]
    g = torch.Generator().manual_seed(1)
    x = torch.rand(1, 3, 96, 128, generator=g)
    with torch.inference_mode():
        half = x.reshape(1, 3, 48, 2, 64, 2).mean(dim=(3, 5))  # 2×2 area averaging by hand
        back = F.interpolate(grey(half)[:, None], size=(96, 128), mode="bilinear",
                             align_corners=False)[:, 0]  # fmt: skip
        np.testing.assert_allclose(both(x).numpy(), torch.maximum(grey(x), back).numpy(), atol=1e-6)
        # an image too small to shrink (short side under 32) is seen at its own size
        tiny = torch.rand(1, 3, 24, 40, generator=g)
        assert torch.equal(both(tiny), grey(tiny))
    save_alpha_checkpoint(tmp_path / "again.pt", both, "max")
    with torch.inference_mode():
        assert torch.equal(load_alpha_net(tmp_path / "again.pt")[0](x), both(x))
    _assert_onnx_gives_alpha(both, x, tmp_path / "scales.onnx", str(out))
    # the old spelling still works, with a note that tells it from map-build --alpha-scales
    old = CliRunner().invoke(train_app, ["--out", str(tmp_path / "old.pt"), "--mode", "alpha_max", "--alpha-part",
                                         str(grey_path), "--alpha-scale", "1", "--alpha-scale", "0.5"])  # fmt: skip
    assert old.exit_code == 0 and "--alpha-scale is now --part-scale" in old.output
    with torch.inference_mode():
        assert torch.equal(load_alpha_net(tmp_path / "old.pt")[0](x), both(x))
    for bad, why in ((["--part-scale", "1.5"], "distinct fractions"), ([], "two or more")):
        res = CliRunner().invoke(train_app, ["--out", str(tmp_path / "x.pt"), "--mode", "alpha_max",
                                             "--alpha-part", str(grey_path), *bad])  # fmt: skip
        assert res.exit_code == 2 and why in res.output and "Traceback" not in res.output
