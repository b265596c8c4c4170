"""Perceiver known answers: labels and ignorance of an observation, the dual-branch path (undiscounted
= Dempster of the two branches' BPAs), and the LiDAR range input with and without remission."""

from __future__ import annotations

import numpy as np
import torch
from evmap.datasets import open_sequence
from evmap.datasets.range_image import range_image_channels, spherical_projection
from evmap.mapping import ds
from evmap.perception.dual import DualBranchSegmenter
from evmap.perception.perceiver import Perceiver
from evmap.perception.segmenter import range_input


def test_observation_labels_and_ignorance_on_a_grid():
    e = np.array([[[4.0, 1.0, 0.0], [0.0, 0.5, 3.0], [1.0, 2.0, 0.0]],
                  [[0.0, 0.0, 0.0], [2.0, 0.0, 9.0], [0.0, 7.0, 1.0]]], np.float32)  # (2, 3, K)  # fmt: skip
    obs = Perceiver(None, None, "none").observe(e, None, None)
    np.testing.assert_array_equal(obs.labels, e.argmax(-1))
    np.testing.assert_allclose(obs.ignorance, 3 / (e.sum(-1) + 3), rtol=1e-6)
    np.testing.assert_allclose(obs.bpa, ds.evidence_to_bpa(e), rtol=1e-6)


def test_dual_branch_without_discount_is_dempster_of_the_branches():
    torch.manual_seed(0)
    seg = DualBranchSegmenter(3).eval()
    f = open_sequence("synthetic://room?n_frames=1&width=32&height=24")[0]
    obs = Perceiver(seg, None, "none").perceive(f)
    x = torch.cat([torch.tensor(f.rgb).permute(2, 0, 1)[None].float() / 255,
                   torch.tensor(f.depth_m)[None, None] / 5.0], 1)  # fmt: skip
    with torch.inference_mode():
        e_rgb, e_d = seg(x)
    m1 = ds.evidence_to_bpa(e_rgb[0].movedim(0, -1).numpy())
    m2 = ds.evidence_to_bpa(e_d[0].movedim(0, -1).numpy())
    m12, _ = ds.dempster_combine(m1, m2)
    assert obs.bpa.shape == (24, 32, 4) and obs.alpha.shape == (24, 32) and (obs.alpha == 1).all()
    np.testing.assert_allclose(obs.bpa, m12, atol=1e-5)
    np.testing.assert_array_equal(obs.labels, obs.probs.argmax(-1))


class _RecordInput(torch.nn.Module):
    """A 'segmenter' that keeps its input and returns uniform evidence."""

    input_kind = "range"

    def forward(self, x):
        self.x = x.clone()
        return torch.ones(1, 2, *x.shape[-2:])


def test_range_input_uses_the_remission_and_zeros_without_it():
    f = open_sequence("synthetic://street-lidar?n_frames=1&azimuth_steps=256")[0]
    proj = spherical_projection(f.points, width=256)
    seg = _RecordInput()
    Perceiver(seg, None, "none").perceive(f, proj)
    expected = range_input(torch.as_tensor(range_image_channels(f.points, f.intensity, proj))[None])
    torch.testing.assert_close(seg.x, expected)
    Perceiver(seg, None, "none").perceive(f.with_(intensity=None), proj)
    assert float(seg.x[0, 4].abs().max()) == 0.0 and torch.equal(seg.x[0, :4], expected[0, :4])


def test_dual_branch_global_and_mask_discounts_apply_to_both_branches():
    torch.manual_seed(1)
    seg = DualBranchSegmenter(3).eval()
    f = open_sequence("synthetic://room?n_frames=1&width=32&height=24")[0]
    mask = np.zeros((24, 32), bool)
    mask[:, :10] = True
    f = f.with_(noise_mask=mask)
    x = torch.cat([torch.tensor(f.rgb).permute(2, 0, 1)[None].float() / 255,
                   torch.tensor(f.depth_m)[None, None] / 5.0], 1)  # fmt: skip
    with torch.inference_mode():
        e_rgb, e_d = (e[0].movedim(0, -1).numpy() for e in seg(x))
    g = Perceiver(seg, None, "global", global_alpha=0.5).perceive(f)
    expected, _ = ds.dempster_combine(
        ds.evidence_to_bpa(0.5 * e_rgb), ds.evidence_to_bpa(0.5 * e_d)
    )
    np.testing.assert_allclose(g.bpa, expected, atol=1e-5)
    p = Perceiver(seg, None, "mask", alpha_noisy=0.2, alpha_clean=1.0).perceive(f)
    a = np.where(mask, 0.2, 1.0)[..., None]
    expected, _ = ds.dempster_combine(ds.evidence_to_bpa(a * e_rgb), ds.evidence_to_bpa(a * e_d))
    np.testing.assert_allclose(p.bpa, expected, atol=1e-5)
    clean = Perceiver(seg, None, "mask", alpha_noisy=0.2, alpha_clean=1.0).perceive(
        f.with_(noise_mask=None)
    )
    np.testing.assert_allclose(clean.bpa, Perceiver(seg, None, "none").perceive(f).bpa, atol=1e-6)


def test_mask_defaults_and_range_input_errors():
    import pytest

    p = Perceiver(None, None, "mask")
    assert (p.alpha_noisy, p.alpha_clean) == (0.1, 0.9)  # the paper's V3 values
    f = open_sequence("synthetic://street-lidar?n_frames=1&azimuth_steps=64")[0]
    with pytest.raises(ValueError, match="needs LiDAR points and their projection"):
        Perceiver(_RecordInput(), None, "none").perceive(f, None)
