"""Temporal metrics with constructed tracks, the paired statistics against scipy, the α EMA warp."""

from __future__ import annotations

import numpy as np
import pytest
from evmap.mapping.temporal import alpha_variance, jitter_index, paired_comparison, temporal_ece
from scipy import stats


def test_jitter_index_counts_flips():
    pred = np.array([[0, 0, 1, 1], [2, -1, 2, 3], [1, 1, 1, 1]])
    # track 0: 1 flip of 3 pairs; track 1: pairs (2,-1) and (-1,2) unseen, (2,3) a flip; track 2: none
    assert jitter_index(pred) == pytest.approx(2 / 7)
    assert np.isnan(jitter_index(np.full((2, 3), -1)))


def test_alpha_variance_known():
    a = np.array([[0.2, 0.4, np.nan], [0.5, 0.5, 0.5], [0.9, np.nan, np.nan]])
    # var(0.2, 0.4) = 0.01, var(0.5...) = 0, the single observation is left out
    assert alpha_variance(a) == pytest.approx(0.005)


def test_temporal_ece_per_frame_mean():
    probs = np.full((2, 2, 2), np.nan)
    probs[0, 0] = [0.9, 0.1]  # right, conf .9
    probs[1, 0] = [0.2, 0.8]  # wrong (label 0), conf .8
    probs[0, 1] = [0.6, 0.4]  # frame 1 sees only track 0: right at .6
    labels = np.array([0, 0])
    # frame 0 (15 bins): |1 − .9|/2 + |0 − .8|/2 = .45; frame 1: |1 − .6| = .4
    assert temporal_ece(probs, labels) == pytest.approx((0.45 + 0.4) / 2)


def test_paired_comparison_matches_scipy():
    rng = np.random.default_rng(0)
    base = rng.normal(0.1, 0.01, 5)
    meth = base - 0.03 + rng.normal(0, 0.005, 5)
    r = paired_comparison(base, meth)
    ref = stats.ttest_rel(meth, base)
    assert r["t"] == pytest.approx(ref.statistic) and r["p_value"] == pytest.approx(ref.pvalue)
    d = meth - base
    assert r["cohens_d"] == pytest.approx(d.mean() / d.std(ddof=1))
    assert r["std_baseline"] == pytest.approx(base.std(ddof=1))
    with pytest.raises(ValueError, match="paired"):
        paired_comparison([1.0], [2.0])


def test_alpha_ema_keeps_alpha_of_a_static_scene_under_pure_rotation():
    from evmap.datasets.synthetic_room import RoomDataset, look_at
    from evmap.perception.temporal import AlphaEMA

    class Rotating(RoomDataset):
        def pose(self, i):  # the camera turns in place
            eye = np.array([3.0, 1.0, 1.4])
            yaw = 0.08 * i
            return look_at(eye, eye + [np.sin(yaw), np.cos(yaw), -0.3])

    seq = Rotating(n_frames=4, width=96, height=72)
    ema = AlphaEMA(decay=0.7)
    for i in range(4):
        f = seq[i]
        alpha = ((f.labels + 1) / 10.0).astype(np.float32)  # a fixed trust per surface
        fused = ema.update(alpha, f.depth_m, f.K, f.world_from_sensor)
        same = np.isclose(fused, alpha, atol=1e-6)
        assert same.mean() > 0.97  # differences only where nearest-pixel warping crosses an edge
    # and the warp itself found correspondences for most pixels
    from evmap.perception.temporal import warp_previous

    f0, f1 = seq[0], seq[1]
    _, ok = warp_previous(
        np.zeros((72, 96)),
        f0.depth_m,
        f0.K,
        f0.world_from_sensor,
        f1.depth_m,
        f1.K,
        f1.world_from_sensor,
    )
    assert ok.mean() > 0.8


def test_alpha_ema_blends_the_warped_history_by_its_decay():
    """With α changing over time on a static camera, the EMA is λ·history + (1 − λ)·current per
    pixel: frame 0 α = a0, frame 1 α = a1 gives λ·a0 + (1 − λ)·a1, frame 2 gives λ·that + (1 − λ)·a2."""
    from evmap.datasets.synthetic_room import RoomDataset
    from evmap.perception.temporal import AlphaEMA

    f = RoomDataset(n_frames=1, width=64, height=48)[0]
    rng = np.random.default_rng(0)
    a = [rng.uniform(0, 1, f.depth_m.shape).astype(np.float32) for _ in range(3)]
    ema = AlphaEMA(decay=0.6)
    out = [ema.update(x, f.depth_m, f.K, f.world_from_sensor) for x in a]
    valid = f.depth_m > 0
    np.testing.assert_allclose(out[0], a[0])
    np.testing.assert_allclose(out[1][valid], (0.6 * a[0] + 0.4 * a[1])[valid], atol=1e-5)
    np.testing.assert_allclose(
        out[2][valid], (0.6 * (0.6 * a[0] + 0.4 * a[1]) + 0.4 * a[2])[valid], atol=1e-5
    )
    ema.reset()
    np.testing.assert_allclose(ema.update(a[2], f.depth_m, f.K, f.world_from_sensor), a[2])
