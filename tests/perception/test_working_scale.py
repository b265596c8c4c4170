"""α at one working scale: the same view at two camera resolutions reaches the α-Net as the same
image; training samples shrink with their masks; checkpoints keep the scale; the ONNX runtime
runs the inner net at that scale; the clean-trust evaluation's bookkeeping."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from evmap.datasets import Frame
from evmap.perception.alpha_net import (
    ContextAlphaNet,
    EvidenceAlphaNet,
    LogisticAlphaNet,
    OperatingPoint,
    WorkingScale,
    alpha_on_image,
    working_size,
)
from evmap.perception.checkpoint import load_alpha_net, save_alpha_checkpoint
from evmap.perception.trust_train import AlphaTrainConfig, camera_frame, train_alpha, zoom_frame


def test_working_size_known_values():
    assert working_size((480, 640), 240) == (240, 320)
    assert working_size((1024, 2048), 240) == (240, 480)
    assert working_size((680, 1200), 240) == (240, 424)  # 1200 · 240 / 680 = 423.5 → 424
    assert working_size((512, 512), 240) == (240, 240)
    assert working_size((240, 320), 240) == (240, 320)  # already at the scale
    assert working_size((120, 160), 240) == (120, 160)  # smaller images are not enlarged


def test_the_same_view_at_two_resolutions_gets_the_same_alpha():
    torch.manual_seed(0)
    net = WorkingScale(ContextAlphaNet().eval(), 240)
    # a smooth view at 640×480 and the half-size camera's image of it (2×2 pixel means)
    y, x = torch.meshgrid(torch.linspace(0, 1, 480), torch.linspace(0, 1, 640), indexing="ij")
    full = torch.stack([0.5 + 0.4 * torch.sin(7 * x + 3 * y), 0.5 + 0.3 * torch.cos(5 * y),
                        0.4 + 0.2 * x])[None]  # fmt: skip
    half = F.avg_pool2d(full, 2)
    with torch.inference_mode():
        a_full, a_half = net(full), net(half)
        inner_half = net.inner(half)
    assert a_full.shape == (1, 480, 640) and a_half.shape == (1, 240, 320)
    # the half-size image is at the working scale: the inner net's own α, untouched
    torch.testing.assert_close(a_half, inner_half, atol=0, rtol=0)
    # the full-size image is shrunk to that very image (2×2 means), α resized back
    want = F.interpolate(inner_half[:, None], size=(480, 640), mode="bilinear", align_corners=False)
    torch.testing.assert_close(a_full, want[:, 0], atol=1e-6, rtol=0)


def test_evidence_on_any_grid_is_brought_to_the_working_scale():
    torch.manual_seed(1)
    inner = EvidenceAlphaNet("context").eval()
    net = WorkingScale(inner, 32)
    x = torch.rand(1, 3, 64, 96)
    evidence = torch.rand(1, 5, 16, 24) * 4  # a coarse network grid
    with torch.inference_mode():
        a = alpha_on_image(net, x, evidence)
        small = F.avg_pool2d(x, 2)
        e = F.interpolate(evidence, size=(32, 48), mode="bilinear", align_corners=False)
        want = F.interpolate(inner(small, e)[:, None], size=(64, 96), mode="bilinear",
                             align_corners=False)[:, 0]  # fmt: skip
    torch.testing.assert_close(a, want.clamp(0, 1), atol=1e-6, rtol=0)
    with pytest.raises(ValueError, match="evidence"):
        net(x)


def test_checkpoint_keeps_the_working_scale_and_the_operating_point(tmp_path):
    torch.manual_seed(2)
    net = WorkingScale(OperatingPoint(ContextAlphaNet().eval(), 2.0, 0.5), 48)
    save_alpha_checkpoint(tmp_path / "ws.pt", net, "context", 3)
    back, meta = load_alpha_net(tmp_path / "ws.pt")
    assert isinstance(back, WorkingScale) and back.short_side == 48 and meta["work_size"] == 48
    assert isinstance(back.inner, OperatingPoint) and back.inner.scale == 2.0
    x = torch.rand(1, 3, 96, 128)
    with torch.inference_mode():
        torch.testing.assert_close(back(x), net(x), atol=1e-6, rtol=0)


def test_camera_frame_known_values():
    rgb = np.zeros((4, 6, 3), np.uint8)
    rgb[:2, :2] = 200  # one bright 2×2 block
    depth = np.arange(24, dtype=np.float32).reshape(4, 6)
    labels = np.arange(24, dtype=np.int32).reshape(4, 6)
    K = np.array([[10.0, 0, 2.5], [0, 10.0, 1.5], [0, 0, 1]])
    f = Frame(index=3, timestamp_s=0.0, rgb=rgb, depth_m=depth, labels=labels, K=K)
    small = camera_frame(f, 2)
    assert small.rgb.shape == (2, 3, 3) and small.index == 3
    np.testing.assert_array_equal(small.rgb[..., 0], [[200, 0, 0], [0, 0, 0]])  # 2×2 means
    np.testing.assert_array_equal(small.depth_m, depth[1::2, 1::2])  # nearest pixel centres
    np.testing.assert_array_equal(small.labels, labels[1::2, 1::2])
    # the principal point stays on the same ray: (2.5 + 0.5) / 2 − 0.5 = 1.0
    np.testing.assert_allclose(small.K, [[5.0, 0, 1.0], [0, 5.0, 0.5], [0, 0, 1]])
    assert camera_frame(small, 2) is small  # already at the scale
    # a random camera between half the working scale and it
    sides = {min(camera_frame(f, 4, np.random.default_rng(s)).rgb.shape[:2]) for s in range(20)}
    assert sides == {2, 3, 4}


def test_zoom_frame_known_values():
    rgb = np.zeros((2, 3, 3), np.uint8)
    rgb[:, 1:] = 100  # a step between columns 0 and 1
    depth = np.arange(6, dtype=np.float32).reshape(2, 3)
    K = np.array([[10.0, 0, 1.0], [0, 10.0, 0.5], [0, 0, 1]])
    f = Frame(index=7, timestamp_s=0.0, rgb=rgb, depth_m=depth, labels=None, K=K)
    big = zoom_frame(f, 2.0)
    assert big.rgb.shape == (4, 6, 3) and big.index == 7 and big.labels is None
    # bilinear, pixel centres aligned: the step's two pixels either side blend 1/4 and 3/4
    np.testing.assert_array_equal(big.rgb[0, :, 0], [0, 25, 75, 100, 100, 100])
    np.testing.assert_array_equal(big.depth_m, np.repeat(np.repeat(depth, 2, 0), 2, 1))
    # the principal point stays on the same ray: (1.0 + 0.5) · 2 − 0.5 = 2.5
    np.testing.assert_allclose(big.K, [[20.0, 0, 2.5], [0, 20.0, 1.5], [0, 0, 1]])
    back = zoom_frame(big, 0.5)  # area means undo the enlargement of a constant row
    np.testing.assert_array_equal(back.rgb[..., 0], [[12, 88, 100], [12, 88, 100]])
    np.testing.assert_allclose(back.K, K)
    assert zoom_frame(f, 1.0) is f
    with pytest.raises(ValueError, match="zoom factor"):
        zoom_frame(f, 0.0)


def test_alpha_trained_at_a_working_scale_runs_at_it(tmp_path):
    from tests.perception.test_trust_train import DarkFlipSegmenter, _frames

    cfg = AlphaTrainConfig(sequences=[], target="mask", alpha_variant="context", evidence_input=False,
                           corruptions=["dark"], severities=[4], corruption_probability=0.8,
                           samples_per_frame=1, epochs=1, crop=None, work_size=24)  # fmt: skip
    r = train_alpha(cfg, DarkFlipSegmenter(), tmp_path / "a.pt", "toy",
                    frames=(_frames(3, 0), _frames(1, 1)))  # fmt: skip
    train_samples, _ = r["samples"]  # the 48×64 frames seen by a 24×32 camera, then corrupted
    assert all(s.rgb.shape == (24, 32, 3) and s.noise.shape == (24, 32) for s in train_samples)
    net, meta = load_alpha_net(tmp_path / "a.pt")
    assert isinstance(net, WorkingScale) and net.short_side == 24
    assert meta["train_config"]["work_size"] == 24


def test_zoomed_training_frames_span_the_zoom_and_fill_a_window(tmp_path):
    from tests.perception.test_trust_train import DarkFlipSegmenter, _frames

    cfg = AlphaTrainConfig(sequences=[], target="mask", alpha_variant="context", evidence_input=False,
                           corruptions=["dark"], severities=[4], corruption_probability=0.8,
                           samples_per_frame=1, epochs=1, crop=32, augment=True, zoom=2.0)  # fmt: skip
    r = train_alpha(cfg, DarkFlipSegmenter(), tmp_path / "z.pt", "toy",
                    frames=(_frames(8, 0), _frames(1, 1)))  # fmt: skip
    rows = {s.rgb.shape[0] for s in r["samples"][0]}  # 48×64 frames, each at its own zoom
    assert len(rows) > 2 and min(rows) >= 32 and max(rows) <= 96  # never below the window
    assert all(s.noise.shape == s.rgb.shape[:2] == s.doubt.shape[1:] for s in r["samples"][0])
    assert load_alpha_net(tmp_path / "z.pt")[1]["train_config"]["zoom"] == 2.0
    cfg.crop = None
    with pytest.raises(ValueError, match="crop"):
        train_alpha(cfg, DarkFlipSegmenter(), tmp_path / "y.pt", "toy",
                    frames=(_frames(2, 0), _frames(1, 1)))  # fmt: skip


def test_onnx_runtime_runs_the_inner_net_at_the_working_scale(tmp_path, monkeypatch):
    pytest.importorskip("onnxruntime")
    from evmap.perception.onnx_runtime import OnnxAccelerated
    from evmap.tools.perception_loader import load_perception

    monkeypatch.setenv("EVMAP_CACHE_DIR", str(tmp_path / "cache"))
    torch.manual_seed(3)
    save_alpha_checkpoint(
        tmp_path / "ws.pt", WorkingScale(ContextAlphaNet().eval(), 60), "context", 3
    )
    loaded = load_perception("evmap", None, tmp_path / "ws.pt")
    alpha = loaded.alpha_net
    assert isinstance(alpha, WorkingScale) and isinstance(alpha.inner, OnnxAccelerated)
    x = torch.rand(1, 3, 120, 160)
    with torch.inference_mode():
        reference = WorkingScale(alpha.inner.net, alpha.short_side)(x)  # the torch net
        torch.testing.assert_close(alpha(x), reference, atol=1e-4, rtol=0)
    # exported once, at the working scale (a context net: its pooled tail, after the compiled statistics)
    assert list(alpha.inner.sessions) == [] and list(alpha.inner.pooled_sessions) == [(60, 80)]
    assert alpha.inner.pooled_sessions[(60, 80)] is not None, alpha.inner.notes


def test_clean_trust_bookkeeping_with_a_constant_alpha():
    from evmap.perception.perceiver import Perceiver
    from evmap.tools.lab.eval_selectivity import _ImageOnly, score_sets

    net = LogisticAlphaNet()
    with torch.no_grad():
        net.linear.weight.zero_()
        net.linear.bias.fill_(math.log(0.8 / 0.2))  # α = 0.8 everywhere
    rng = np.random.default_rng(0)
    sets = {"a": [("one", rng.integers(0, 255, (40, 60, 3), dtype=np.uint8)),
                  ("two", rng.integers(0, 255, (30, 30, 3), dtype=np.uint8))]}  # fmt: skip
    r = score_sets(_ImageOnly(net), sets)["a"]
    assert r["mean_alpha"] == pytest.approx(0.8, abs=1e-6)
    assert r["mean_alpha_half_size"] == pytest.approx(0.8, abs=1e-6)
    assert r["size_change"] == pytest.approx(0.0, abs=1e-6)
    assert r["images"][0]["size"] == [60, 40]
    assert not r["meets_clean_target"] and r["meets_resolution_target"]
    assert isinstance(_ImageOnly(net)._p, Perceiver)
    frame = Frame(index=0, timestamp_s=0.0, rgb=sets["a"][0][1])
    assert _ImageOnly(net).perceive(frame).alpha.shape == (40, 60)


def test_map_eval_selectivity_end_to_end(shared_data, tmp_path):
    """The CLI on the real image sets: a net at a 240-row working scale gives the kitchen's
    640×480 frames and their 320×240 copies the same trust (the half-size camera's image is the
    2×2 means, 8-bit rounded); the shipped net scored alongside."""
    import json

    from evmap.tools.cli import eval_app
    from evmap.tools.config import DEFAULT_ALPHA
    from typer.testing import CliRunner

    net, meta = load_alpha_net(DEFAULT_ALPHA["evmap"])
    save_alpha_checkpoint(tmp_path / "ws.pt", WorkingScale(net, 240), "context", 3)
    out = tmp_path / "sel.json"
    res = CliRunner().invoke(eval_app, ["selectivity", "--json", str(out), "--shared", str(shared_data.parent),
                                        "--alpha-checkpoint", str(tmp_path / "ws.pt")])  # fmt: skip
    assert res.exit_code == 0, res.output
    r = json.loads(out.read_text())["results"][str(tmp_path / "ws.pt")]
    assert set(r) == {"kitchen-test", "ade20k 1-5", "ade20k 6-10", "cityscapes", "replica", "room-dark"}
    assert len(r["kitchen-test"]["images"]) == 10 and r["kitchen-test"]["images"][0]["size"] == [
        640,
        480,
    ]
    for name in ("kitchen-test", "room-dark"):  # 640×480: both sizes reach the net as 320×240
        change = max(abs(i["alpha_x1"] - i["alpha_x0.5"]) for i in r[name]["images"])
        assert change < 0.005, r[name]  # (a quarter-size image is smaller than the working scale)
        assert r[name]["size_change"] >= abs(r[name]["mean_alpha"] - r[name]["mean_alpha_quarter_size"]) - 1e-12
    assert "kitchen-test: mean alpha" in res.output


def test_map_build_alpha_working_scale_runs_the_alpha_net_shrunk(tmp_path):
    """``--alpha-working-scale 24``: the run's mean α is the shipped α-Net's on each frame shrunk
    to a shorter side of 24 pixels and resized back (computed here by hand), and it is saved in
    the run's config; LiDAR scans keep their size, with a warning."""
    import json

    import yaml
    from evmap.datasets import open_sequence
    from evmap.perception.perceiver import Perceiver
    from evmap.tools.cli import build_app
    from evmap.tools.perception_loader import load_perception
    from typer.testing import CliRunner

    room = "synthetic://room?n_frames=3&width=64&height=48&seed=3"
    res = CliRunner().invoke(build_app, [room, "--out", str(tmp_path / "ws"), "--alpha-working-scale", "24",
                                         "--backend", "torch", "-q"])  # fmt: skip
    assert res.exit_code == 0, res.output
    m = json.loads((tmp_path / "ws" / "metrics.json").read_text())
    assert yaml.safe_load((tmp_path / "ws" / "config.yaml").read_text())["perception"]["alpha_working_scale"] == 24
    loaded = load_perception("evmap", None, None)
    p = Perceiver(loaded.segmenter, WorkingScale(loaded.alpha_net, 24), "scale", grid="network")
    with torch.inference_mode():
        alphas = [p.perceive(f).alpha for f in open_sequence(room)]
    assert m["mean_alpha"] == pytest.approx(float(np.mean([a.mean() for a in alphas])), abs=1e-6)
    res = CliRunner().invoke(build_app, ["synthetic://street-lidar?n_frames=1&azimuth_steps=128", "--out",
                                         str(tmp_path / "l"), "--alpha-working-scale", "24", "-q"])  # fmt: skip
    assert res.exit_code == 0, res.output
    assert any("LiDAR scans keep their size" in w for w in json.loads((tmp_path / "l" / "metrics.json").read_text())["warnings"])
