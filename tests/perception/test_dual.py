"""Dual RGB + depth branches (paper §4.12): fusion properties, training, checkpoint round trip."""

from __future__ import annotations

import numpy as np
import torch
from evmap.mapping import ds
from evmap.perception.dual import fuse_dual


def _rand(shape, seed):
    return torch.as_tensor(np.random.default_rng(seed).gamma(1.0, 3.0, shape))


def test_fuse_dual_known_properties():
    e_rgb, e_d = _rand((1, 4, 3, 5), 0), _rand((1, 4, 3, 5), 1)
    a_rgb = torch.as_tensor(np.random.default_rng(2).uniform(0, 1, (1, 3, 5)))
    # a vacuous depth branch (α = 0) leaves the discounted RGB BPA unchanged
    m, c = fuse_dual(e_rgb, e_d, a_rgb, torch.zeros(1, 3, 5))
    ref = ds.evidence_to_bpa(ds.discount(e_rgb.movedim(1, -1), a_rgb, "scale"))
    torch.testing.assert_close(m, ref)
    assert torch.all(c == 0)
    # symmetric in the two branches, equal to pairwise Dempster
    m_ab, _ = fuse_dual(e_rgb, e_d, None, None)
    m_ba, _ = fuse_dual(e_d, e_rgb, None, None)
    torch.testing.assert_close(m_ab, m_ba)
    ref, _ = ds.dempster_combine(
        ds.evidence_to_bpa(e_rgb.movedim(1, -1)), ds.evidence_to_bpa(e_d.movedim(1, -1))
    )
    torch.testing.assert_close(m_ab, ref)
    # gradients reach both trust maps
    a1 = torch.full((1, 3, 5), 0.7, dtype=torch.float64, requires_grad=True)
    a2 = torch.full((1, 3, 5), 0.4, dtype=torch.float64, requires_grad=True)
    m, c = fuse_dual(e_rgb, e_d, a1, a2)
    c.sum().backward()
    assert a1.grad.abs().sum() > 0 and a2.grad.abs().sum() > 0


def test_dual_training_checkpoint_and_perception(tmp_path):
    from evmap.datasets import open_sequence
    from evmap.perception.checkpoint import load_checkpoint
    from evmap.perception.dual import DualBranchSegmenter
    from evmap.perception.perceiver import Perceiver
    from evmap.perception.train import TrainConfig, train

    cfg = TrainConfig(
        sequence_options={"n_frames": 12, "width": 64, "height": 48},
        input_kind="dual",
        epochs=2,
        val_every=1,
    )
    res = train(cfg, tmp_path / "dual.pt")
    assert (
        "loss_reg_depth" in res.history[-1]
        and "loss_edl_rgb" in res.history[-1]
        and "val_miou" in res.history[-1]
    )
    ck = load_checkpoint(tmp_path / "dual.pt")
    assert isinstance(ck.segmenter, DualBranchSegmenter) and ck.input_kind == "rgbd"
    frame = open_sequence("synthetic://room", n_frames=2, width=64, height=48)[1]
    obs = Perceiver(ck.segmenter, ck.alpha_net, "scale", ck.temperature).perceive(frame)
    assert obs.bpa.shape == (48, 64, 7)
    np.testing.assert_allclose(obs.bpa.sum(-1), 1, atol=1e-5)
    ck2 = load_checkpoint(tmp_path / "dual.pt")
    obs2 = Perceiver(ck2.segmenter, ck2.alpha_net, "scale", ck2.temperature).perceive(frame)
    np.testing.assert_array_equal(obs.bpa, obs2.bpa)
    # with the depth branch's trust at 0 the fused BPA is the RGB branch alone
    with torch.inference_mode():
        x = torch.cat([torch.as_tensor(frame.rgb).permute(2, 0, 1)[None].float() / 255,
                       torch.as_tensor(frame.depth_m)[None, None] / 5.0], 1)  # fmt: skip
        e_rgb, e_d = ck.segmenter(x)
        a_rgb, _ = ck.alpha_net(x[:, :3], x[:, 3:4])
        m, _ = fuse_dual(e_rgb, e_d, a_rgb, torch.zeros_like(a_rgb))
        ref = ds.evidence_to_bpa(
            ds.discount(e_rgb.movedim(1, -1), a_rgb, "scale", validate=False), validate=False
        )
    torch.testing.assert_close(m, ref)


def test_lidar_range_segmenter_trains_and_maps(tmp_path):
    """A range-image segmenter trained on the LiDAR street, then map-build on the scans."""
    import json

    from evmap.perception.checkpoint import load_checkpoint
    from evmap.perception.train import TrainConfig, train
    from evmap.tools.cli import build_app
    from typer.testing import CliRunner

    cfg = TrainConfig(sequence="synthetic://street-lidar", sequence_options={"n_frames": 10, "azimuth_steps": 512},
                      input_kind="range", range_width=512, corruptions=["lidar_noise"], epochs=8, val_every=8,
                      batch_size=2, lr=1e-2)  # fmt: skip
    res = train(cfg, tmp_path / "lidar.pt")
    assert res.val["accuracy"] > 0.3  # 8 classes: clearly better than chance after 8 short epochs
    assert load_checkpoint(tmp_path / "lidar.pt").input_kind == "range"
    out = tmp_path / "map"
    r = CliRunner().invoke(build_app, ["synthetic://street-lidar?n_frames=3&azimuth_steps=512", "--checkpoint",
                                       str(tmp_path / "lidar.pt"), "--out", str(out), "--voxel-size-m", "0.2", "-q"])  # fmt: skip
    assert r.exit_code == 0, r.output
    m = json.loads((out / "metrics.json").read_text())
    assert (
        m["frames"] == 3
        and m["voxels"] > 1000
        and m["map_metrics"]["voxels_with_ground_truth"] > 1000
    )
