"""Corruptions: exact noise masks, monotone severities, real and synthetic frames."""

from __future__ import annotations

import numpy as np
import pytest
from evmap.datasets import CORRUPTIONS, CorruptedSequence, DatasetError, corrupt, open_sequence
from evmap.datasets.corruptions import DEPTH_CORRUPTIONS, LIDAR_CORRUPTIONS, RGB_CORRUPTIONS


@pytest.fixture(scope="module")
def frame():
    return open_sequence("synthetic://room", n_frames=2, width=96, height=72)[1]


@pytest.mark.parametrize("kind", RGB_CORRUPTIONS + DEPTH_CORRUPTIONS)
def test_mask_is_exact_for_patches(frame, kind):
    out = corrupt(frame, kind, severity=4, region="patches", coverage=0.3, seed=1)
    assert out.noise_mask.dtype == bool and out.noise_mask.shape == (72, 96)
    field = "rgb" if kind in RGB_CORRUPTIONS else "depth_m"
    before, after = getattr(frame, field), getattr(out, field)
    changed = np.any(before != after, axis=-1) if field == "rgb" else before != after
    # nothing outside the mask changed, and the mask marks changed pixels (almost all of them)
    assert not changed[~out.noise_mask].any()
    assert changed[out.noise_mask].mean() > (0.5 if kind == "motion_blur" else 0.8)
    if kind != "depth_holes":
        assert abs(out.noise_mask.mean() - 0.3) < 0.01
    assert out.meta["corruption"] == f"{kind}:4:patches"


def test_full_frame_and_severity_order(frame):
    errs = []
    for s in range(1, 6):
        out = corrupt(frame, "gaussian_noise", s, "full", seed=0)
        assert out.noise_mask.all()
        errs.append(np.abs(out.rgb.astype(float) - frame.rgb).mean())
    assert all(a < b for a, b in zip(errs, errs[1:]))
    dark = [corrupt(frame, "dark", s).rgb.mean() for s in range(1, 6)]
    assert all(a > b for a, b in zip(dark, dark[1:])) and dark[0] < frame.rgb.mean()
    bright = [corrupt(frame, "overexposure", s).rgb.mean() for s in range(1, 6)]
    assert all(a < b for a, b in zip(bright, bright[1:]))
    fog = corrupt(frame, "fog", 5)
    far, near = (
        frame.depth_m > np.quantile(frame.depth_m, 0.9),
        frame.depth_m < np.quantile(frame.depth_m, 0.1),
    )
    # fog pulls far pixels towards the airlight more than near ones
    gap = np.abs(fog.rgb.astype(float) - 0.8 * 255).mean(-1)
    assert gap[far].mean() < gap[near].mean()


def test_masks_accumulate(frame):
    a = corrupt(frame, "dark", 2, "patches", seed=1)
    b = corrupt(a, "gaussian_noise", 2, "patches", seed=2)
    assert (b.noise_mask >= a.noise_mask).all() and b.noise_mask.sum() > a.noise_mask.sum()


def test_real_frame_corruption(shared_data):
    f = open_sequence(shared_data / "7scenes-redkitchen-seq01", frames=[0])[0]
    out = corrupt(f, "motion_blur", 3, "patches", seed=0)
    assert out.rgb.shape == f.rgb.shape and out.noise_mask.any() and not out.noise_mask.all()
    holes = corrupt(f, "depth_holes", 3, "full", seed=0)
    assert (holes.depth_m[holes.noise_mask] == 0).all()
    assert (holes.depth_m == 0).sum() > (f.depth_m == 0).sum()


def test_lidar_corruptions():
    f = open_sequence("synthetic://street-lidar", n_frames=1)[0]
    drop = corrupt(f, "beam_dropout", 3, "full", seed=0)
    assert len(drop.points) < len(f.points)
    assert len(drop.labels) == len(drop.intensity) == len(drop.noise_mask) == len(drop.points)
    assert not drop.noise_mask.any()
    kept = set(map(tuple, np.round(drop.points, 4)))
    assert len(kept & set(map(tuple, np.round(f.points, 4)))) == len(
        drop.points
    )  # a subset, unmoved
    jit = corrupt(f, "lidar_noise", 3, "patches", coverage=0.25, seed=0)
    moved = np.any(jit.points != f.points, axis=1)
    assert not moved[~jit.noise_mask].any() and moved[jit.noise_mask].mean() > 0.99
    assert abs(jit.noise_mask.mean() - 0.25) < 0.05


def test_corrupted_sequence_is_deterministic():
    base = open_sequence("synthetic://room", n_frames=4, width=48, height=36)
    a = CorruptedSequence(base, probability=0.5, seed=3)
    b = CorruptedSequence(base, probability=0.5, seed=3)
    for i in range(4):
        np.testing.assert_array_equal(a[i].rgb, b[i].rgb)
        np.testing.assert_array_equal(a[i].noise_mask, b[i].noise_mask)
        assert a[i].labels is not None


def test_bad_corruption_arguments(frame):
    with pytest.raises(DatasetError, match="severity"):
        corrupt(frame, "fog", 6)
    with pytest.raises(DatasetError, match="unknown corruption"):
        corrupt(frame, "rain", 1)
    with pytest.raises(DatasetError, match="needs LiDAR"):
        corrupt(frame, LIDAR_CORRUPTIONS[0], 1)
    assert len(CORRUPTIONS) == 9
