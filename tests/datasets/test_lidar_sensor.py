"""The HDL-64E model against KITTI's real scans, and the KITTI-like synthetic drives."""

from __future__ import annotations

import numpy as np
import pytest
from evmap.datasets import open_sequence
from evmap.datasets.lidar_sensor import (
    HDL64E_ELEVATIONS_DEG,
    Hdl64e,
    kitti_rings,
    ring_elevations_deg,
    ring_roughness_m,
)
from evmap.datasets.scene import LabelledScene
from evmap.datasets.semantickitti import CLASS_NAMES as SEMANTICKITTI
from evmap.datasets.semantickitti import read_scan
from evmap.datasets.synthetic_drive import CLASS_NAMES as DRIVE

TABLE = np.asarray(HDL64E_ELEVATIONS_DEG)


def test_beam_table_matches_every_real_kitti_scan(shared_data):
    scans = sorted((shared_data / "kitti-raw-scans").glob("*.bin"))
    assert len(scans) == 6
    for path in scans:
        measured = ring_elevations_deg(read_scan(path))
        assert len(measured) == 64, path  # 64 lasers recovered from KITTI's storage order
        assert np.abs(measured - TABLE).max() < 0.08, path
    # a scan the table was not measured on (SemanticKITTI, another drive)
    other = ring_elevations_deg(read_scan(shared_data / "semantickitti-scan" / "000000.bin"))
    assert len(other) == 64
    assert np.abs(other - TABLE).mean() < 0.1 and np.abs(other - TABLE).max() < 0.25


def test_beam_table_has_the_hdl64e_two_blocks():
    gaps = -np.diff(TABLE)
    assert np.all(gaps > 0)  # strictly top to bottom
    upper, lower = gaps[:31].mean(), gaps[32:].mean()
    assert 0.30 < upper < 0.36 and 0.45 < lower < 0.53  # 1/3 degree and 1/2 degree blocks
    assert 2.0 < TABLE[0] < 3.0 and -24.8 < TABLE[-1] < -23.0


def _wall_scene(distance_m: float) -> LabelledScene:
    s = LabelledScene()
    s.add_box((distance_m, -200, -50), (distance_m + 1, 200, 50), 0)  # a wall ahead
    return s


def test_simulated_scan_is_kitti_ordered_with_the_table_elevations():
    sensor = Hdl64e(azimuth_steps=512, range_noise_m=0.0)
    scan = sensor.scan(_wall_scene(10.0), np.eye(4), np.array([0.5]), np.random.default_rng(0))
    assert len(scan.points) > 0
    np.testing.assert_array_equal(kitti_rings(scan.points), scan.ring)  # the storage order
    el = np.degrees(np.arcsin(scan.points[:, 2] / np.linalg.norm(scan.points, axis=1)))
    np.testing.assert_allclose(el, TABLE[scan.ring], atol=1e-3)
    # a flat wall at 10 m: every return lies on its face
    np.testing.assert_allclose(scan.points[:, 0], 10.0, atol=1e-3)


def test_weak_echoes_are_lost_strong_ones_kept():
    sensor = Hdl64e(azimuth_steps=256)
    rng = np.random.default_rng(0)
    near = sensor.scan(_wall_scene(8.0), np.eye(4), np.array([0.5]), rng)
    far_dark = sensor.scan(_wall_scene(100.0), np.eye(4), np.array([0.03]), rng)
    # the wall covers ±45-odd degrees of azimuth at 8 m: nearly every beam that meets it returns
    facing = 64 * 256 * np.degrees(2 * np.arctan(200 / 8.0)) / 360
    assert len(near.points) > 0.95 * facing
    assert len(far_dark.points) == 0
    # remission falls with range for the same surface
    mid = sensor.scan(_wall_scene(60.0), np.eye(4), np.array([0.5]), rng)
    assert np.median(mid.intensity) < 0.6 * np.median(near.intensity)


def test_drive_classes_are_semantickitti_names():
    assert set(DRIVE) <= set(SEMANTICKITTI)


@pytest.mark.parametrize("style", ["urban", "rural"])
def test_drive_layouts_differ_by_style(style):
    seq = open_sequence(
        f"synthetic://drive-lidar?n_frames=2&style={style}&azimuth_steps=512&seed=3"
    )
    counts = np.zeros(len(DRIVE))
    for i in range(2):
        f = seq[i]
        assert f.labels.min() >= 0 and f.labels.max() < len(DRIVE)
        assert len(f.points) == len(f.intensity) == len(f.labels)
        assert 0 <= f.intensity.min() and f.intensity.max() <= 1
        counts += np.bincount(f.labels, minlength=len(DRIVE))
    share = dict(zip(DRIVE, counts / counts.sum()))
    if style == "rural":
        assert share["sidewalk"] == 0 and share["terrain"] + share["vegetation"] > 0.3
    else:
        assert share["sidewalk"] > 0.02 and share["building"] > 0.02


def test_layout_frame_draws_a_new_scene_each_scan_and_drive_keeps_one():
    frames = open_sequence("synthetic://drive-lidar?n_frames=2&azimuth_steps=256&seed=1")
    a, b = frames[0], frames[1]
    assert len(a.points) != len(b.points) or not np.allclose(a.points, b.points)
    drive = open_sequence(
        "synthetic://drive-lidar?n_frames=3&layout=drive&azimuth_steps=256&seed=1"
    )
    steps = [drive[i].world_from_sensor[0, 3] for i in range(3)]
    assert np.all(np.diff(steps) > 0.69) and np.all(np.diff(steps) < 1.01)  # 0.7-1.0 m a scan
    again = open_sequence(
        "synthetic://drive-lidar?n_frames=3&layout=drive&azimuth_steps=256&seed=1"
    )
    np.testing.assert_array_equal(again[2].points, drive[2].points)  # deterministic per seed


def test_range_noise_shows_as_kitti_scans_show_it(shared_data):
    real = [ring_roughness_m(read_scan(p)) for p in sorted((shared_data / "kitti-raw-scans").glob("*.bin"))[:3]]  # fmt: skip
    assert all(0.012 < r < 0.022 for r in real)
    seq = open_sequence("synthetic://drive-lidar?n_frames=2&seed=7")
    synthetic = [ring_roughness_m(seq[i].points) for i in range(2)]
    assert all(abs(s - np.mean(real)) < 0.003 for s in synthetic), (real, synthetic)
