"""Pose-less LiDAR: KISS-ICP recovers a known trajectory; map-build poses a real scan folder,
writes KITTI-format poses and reuses them."""

from __future__ import annotations

import json

import numpy as np
import pytest
from evmap.datasets import DatasetError, open_sequence
from evmap.datasets.odometry import kiss_icp_poses, read_kitti_poses, write_kitti_poses
from evmap.mapping.voxel_map import VoxelMap
from evmap.tools.cli import build_app
from typer.testing import CliRunner


def test_kiss_icp_recovers_the_synthetic_street_trajectory():
    seq = open_sequence("synthetic://street-lidar", n_frames=20, seed=3, azimuth_steps=1024)
    truth = [f.world_from_sensor for f in seq]
    est = kiss_icp_poses([f.points for f in seq], max_range_m=80.0)
    rel = [np.linalg.inv(truth[0]) @ t for t in truth]
    err = np.array([np.linalg.norm(e[:3, 3] - r[:3, 3]) for e, r in zip(est, rel)])
    travelled = sum(np.linalg.norm(rel[i + 1][:3, 3] - rel[i][:3, 3]) for i in range(len(rel) - 1))
    assert travelled == pytest.approx(19.0, abs=0.5)  # 1 m per scan
    assert err[-1] / travelled < 0.01 and err.max() < 0.3  # README: 0.11 m per 100 m on 40 scans


def test_kitti_pose_files_round_trip_and_reject_bad_lines(tmp_path):
    poses = [np.eye(4), np.eye(4)]
    poses[1][:3, 3] = [1.5, -2.0, 0.25]
    write_kitti_poses(tmp_path / "p.txt", poses)
    back = read_kitti_poses(tmp_path / "p.txt")
    np.testing.assert_allclose(back[1], poses[1])
    (tmp_path / "bad.txt").write_text("1 0 0 0 0 1 0 0 0 0 1\n")
    with pytest.raises(DatasetError, match=r"bad.txt:1: expected 12 numbers, got 11"):
        read_kitti_poses(tmp_path / "bad.txt")
    (tmp_path / "scaled.txt").write_text("2 0 0 0 0 1 0 0 0 0 1 0\n")
    with pytest.raises(DatasetError, match="scaled.txt:1"):
        read_kitti_poses(tmp_path / "scaled.txt")


def test_map_build_poses_real_scans_and_reuses_the_poses(shared_data, tmp_path):
    scans = str(shared_data / "kitti-raw-scans")
    runner = CliRunner()
    res = runner.invoke(build_app, [scans, "--out", str(tmp_path / "a"), "-q"])
    assert res.exit_code == 0, res.output
    poses = read_kitti_poses(tmp_path / "a" / "poses.txt")
    assert len(poses) == 6 and np.allclose(poses[0], np.eye(4))
    # the car drives forward ≈ 0.7 m per scan (data README: ICP gives 0.72 m for 0→1, 3.6 m for 0→5)
    assert (
        0.6 < np.linalg.norm(poses[1][:3, 3]) < 0.8 and 3.3 < np.linalg.norm(poses[5][:3, 3]) < 3.9
    )
    m = json.loads((tmp_path / "a" / "metrics.json").read_text())
    assert m["frames"] == 6 and any("KISS-ICP" in w for w in m["warnings"])
    res = runner.invoke(
        build_app,
        [scans, "--out", str(tmp_path / "b"), "--poses", str(tmp_path / "a" / "poses.txt"), "-q"],
    )
    assert res.exit_code == 0, res.output
    a, b = (
        VoxelMap.load(tmp_path / "a" / "map.npz").decode(),
        VoxelMap.load(tmp_path / "b" / "map.npz").decode(),
    )
    assert np.array_equal(a.keys, b.keys)
    np.testing.assert_allclose(a.probs, b.probs, atol=1e-6)
    res = runner.invoke(
        build_app,
        [scans, "--out", str(tmp_path / "c"), "--poses", str(tmp_path / "nope.txt"), "-q"],
    )
    assert res.exit_code == 2 and "nope.txt: pose file not found" in res.output


def test_pcd_and_ply_scan_folders_map_like_the_bin_folder(shared_data, tmp_path):
    import open3d as o3d

    scans = open_sequence(str(shared_data / "kitti-raw-scans"))
    for suffix in ("pcd", "ply"):
        folder = tmp_path / suffix
        folder.mkdir()
        for i in range(3):
            f = scans[i]
            pc = o3d.t.geometry.PointCloud(o3d.core.Tensor(f.points))
            pc.point["intensity"] = o3d.core.Tensor(f.intensity[:, None])
            o3d.t.io.write_point_cloud(str(folder / f"{i:06d}.{suffix}"), pc)
    runner = CliRunner()
    maps = {}
    for name, path in (
        ("bin", shared_data / "kitti-raw-scans"),
        ("pcd", tmp_path / "pcd"),
        ("ply", tmp_path / "ply"),
    ):
        res = runner.invoke(
            build_app, [str(path), "--out", str(tmp_path / f"out-{name}"), "-n", "3", "-q"]
        )
        assert res.exit_code == 0, res.output
        maps[name] = VoxelMap.load(tmp_path / f"out-{name}" / "map.npz").decode()
    for name in ("pcd", "ply"):
        assert np.array_equal(maps[name].keys, maps["bin"].keys)
        np.testing.assert_allclose(maps[name].probs, maps["bin"].probs, atol=1e-5)


def test_corrupted_poseless_scans_are_still_posed_from_the_clean_scans(shared_data, tmp_path):
    scans = str(shared_data / "kitti-raw-scans")
    runner = CliRunner()
    res = runner.invoke(build_app, [scans, "--out", str(tmp_path / "clean"), "-n", "3", "-q"])
    assert res.exit_code == 0, res.output
    res = runner.invoke(
        build_app,
        [scans, "--out", str(tmp_path / "noisy"), "-n", "3", "--corruptions", "lidar_noise", "-q"],
    )
    assert res.exit_code == 0, res.output
    a, b = (read_kitti_poses(tmp_path / d / "poses.txt") for d in ("clean", "noisy"))
    np.testing.assert_allclose(a, b)
