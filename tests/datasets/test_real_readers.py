"""Readers on the real data in ../shared/data and on generated fixtures in the published layouts."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from evmap.datasets import DatasetError, guess_format, open_sequence
from evmap.datasets.frame_files import quaternion_to_rotation
from evmap.datasets.semantickitti import CLASS_NAMES, LEARNING_MAP, map_labels
from PIL import Image

SEVEN = "7scenes-redkitchen-seq01"


def _is_rigid(T):
    R = T[:3, :3]
    return np.allclose(R.T @ R, np.eye(3), atol=1e-9) and np.isclose(np.linalg.det(R), 1.0)


# 7-Scenes ------------------------------------------------------------------------------------


def test_sevenscenes_real_frames(shared_data):
    seq = open_sequence(shared_data / SEVEN)
    assert guess_format(shared_data / SEVEN) == "7scenes"
    assert len(seq) == 150
    f = seq[0]
    assert f.rgb.shape == (480, 640, 3) and f.rgb.dtype == np.uint8
    assert f.depth_m.shape == (480, 640) and f.depth_m.dtype == np.float32
    np.testing.assert_allclose(f.K, [[585, 0, 320], [0, 585, 240], [0, 0, 1]])
    assert _is_rigid(f.world_from_sensor)
    raw = np.asarray(Image.open(shared_data / SEVEN / "frame-000000.depth.png"))
    np.testing.assert_allclose(f.depth_m, raw / 1000.0, rtol=1e-6)  # millimetres → metres
    assert 0.05 < (f.depth_m == 0).mean() < 0.2  # the README's ~11 % holes
    raw_pose = np.loadtxt(shared_data / SEVEN / "frame-000000.pose.txt")
    np.testing.assert_allclose(f.world_from_sensor, raw_pose, atol=1e-3)


def test_sevenscenes_subsets_and_strides(shared_data):
    seq = open_sequence(shared_data / SEVEN, start=10, stop=40, stride=10)
    assert len(seq) == 3
    assert [Path(seq[i].meta["source"]).name for i in range(3)] == [
        "frame-000010", "frame-000020", "frame-000030"
    ]  # fmt: skip
    picked = open_sequence(shared_data / SEVEN, frames=[5, 149])
    assert Path(picked[1].meta["source"]).name == "frame-000149"
    assert picked[-1].index == 1
    with pytest.raises(IndexError):
        picked[2]


def _copy_frames(src: Path, dst: Path, numbers):
    dst.mkdir(parents=True)
    for n in numbers:
        for suffix in ("color.jpg", "depth.png", "pose.txt"):
            shutil.copy(src / f"frame-{n:06d}.{suffix}", dst / f"frame-{n:06d}.{suffix}")


def test_sevenscenes_seq_subfolders_3dmatch_layout(shared_data, tmp_path):
    scene = tmp_path / "redkitchen"
    _copy_frames(shared_data / SEVEN, scene / "seq-01", [0, 1])
    _copy_frames(shared_data / SEVEN, scene / "seq-02", [2])
    K = np.array([[500.0, 0, 310], [0, 501, 230], [0, 0, 1]])
    np.savetxt(scene / "camera-intrinsics.txt", K)  # 3DMatch: at scene level
    seq = open_sequence(scene)
    assert len(seq) == 3
    np.testing.assert_allclose(seq[2].K, K)
    assert "seq-02" in seq[2].meta["source"]
    assert len(open_sequence(scene, seq="seq-02")) == 1


def test_sevenscenes_bad_files(shared_data, tmp_path):
    d = tmp_path / "seq"
    _copy_frames(shared_data / SEVEN, d, [0, 1, 2])
    (d / "frame-000000.depth.png").unlink()
    (d / "frame-000001.color.jpg").write_bytes(b"\xff\xd8\xff not a jpeg")
    Image.fromarray(np.zeros((10, 10), np.uint16)).save(d / "frame-000002.depth.png")
    seq = open_sequence(d)
    for i, what in [
        (0, "file not found"),
        (1, "unreadable or truncated image"),
        (2, "expected 640x480"),
    ]:
        with pytest.raises(DatasetError) as err:
            seq[i]
        msg = str(err.value)
        assert what in msg and "frame-00000" in msg and "\n" not in msg
    with pytest.raises(DatasetError, match="no such file"):
        open_sequence(tmp_path / "missing")


def test_non_rigid_pose_is_rejected(shared_data, tmp_path):
    d = tmp_path / "seq"
    _copy_frames(shared_data / SEVEN, d, [0])
    np.savetxt(d / "frame-000000.pose.txt", np.diag([2.0, 1, 1, 1]))
    with pytest.raises(DatasetError, match="not rigid.*pose.txt|pose.txt.*not rigid"):
        open_sequence(d)[0]
    T = np.eye(4)
    T[0, 3] = np.nan
    np.savetxt(d / "frame-000000.pose.txt", T)
    with pytest.raises(DatasetError, match="NaN"):
        open_sequence(d)[0]


# TUM RGB-D -----------------------------------------------------------------------------------


def _write_tum(root: Path, n=4):
    (root / "rgb").mkdir(parents=True)
    (root / "depth").mkdir()
    rng = np.random.default_rng(0)
    rgb_lines, depth_lines, gt_lines = (
        ["# color images"],
        ["# depth maps"],
        ["# timestamp tx ty tz qx qy qz qw"],
    )
    for i in range(n):
        t = 1305031102.0 + i / 30
        Image.fromarray(rng.integers(0, 255, (48, 64, 3), dtype=np.uint8)).save(
            root / "rgb" / f"{t:.6f}.png"
        )
        Image.fromarray(np.full((48, 64), 5000 * (i + 1), np.uint16)).save(
            root / "depth" / f"{t + 0.004:.6f}.png"
        )
        rgb_lines.append(f"{t:.6f} rgb/{t:.6f}.png")
        depth_lines.append(f"{t + 0.004:.6f} depth/{t + 0.004:.6f}.png")
    for j in range(200):  # ground truth at 100 Hz, rotation of 90° about z
        t = 1305031102.0 - 0.5 + j / 100
        gt_lines.append(
            f"{t:.4f} {j * 0.01:.4f} 2.0 3.0 0 0 {np.sin(np.pi / 4):.9f} {np.cos(np.pi / 4):.9f}"
        )
    rgb_lines.append(f"{1305031102.0 + 50:.6f} rgb/unmatched.png")  # no depth/pose near it: skipped
    (root / "rgb.txt").write_text("\n".join(rgb_lines) + "\n")
    (root / "depth.txt").write_text("\n".join(depth_lines) + "\n")
    (root / "groundtruth.txt").write_text("\n".join(gt_lines) + "\n")


def test_tum_association_depth_scale_and_poses(tmp_path):
    root = tmp_path / "rgbd_dataset_freiburg1_xyz"
    _write_tum(root)
    assert guess_format(root) == "tum"
    seq = open_sequence(root)
    assert len(seq) == 4  # the unmatched RGB image is skipped
    f = seq[2]
    np.testing.assert_allclose(f.depth_m, 3.0)  # 15000 / 5000
    np.testing.assert_allclose(f.K[[0, 1, 0, 1], [0, 1, 2, 2]], [517.3, 516.5, 318.6, 255.3])
    np.testing.assert_allclose(
        f.world_from_sensor[:3, :3], [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-9
    )
    # nearest ground-truth sample to t0 + 2/30 s is j = 57 (t0 - 0.5 + 0.57)
    np.testing.assert_allclose(f.world_from_sensor[:3, 3], [0.57, 2.0, 3.0])
    seq2 = open_sequence(root, K=np.diag([100.0, 100.0, 1.0]))
    assert seq2[0].K[0, 0] == 100.0


def test_tum_bad_lines(tmp_path):
    root = tmp_path / "rgbd_dataset_freiburg2_desk"
    _write_tum(root)
    (root / "groundtruth.txt").write_text("1305031102.0 1 2 3\n")
    with pytest.raises(DatasetError, match=r"groundtruth.txt:1: expected 8 fields"):
        open_sequence(root)


def test_quaternion_known_rotations():
    np.testing.assert_allclose(quaternion_to_rotation(0, 0, 0, 1), np.eye(3))
    s = np.sin(np.pi / 4)
    np.testing.assert_allclose(
        quaternion_to_rotation(s, 0, 0, s), [[1, 0, 0], [0, 0, -1], [0, 1, 0]], atol=1e-12
    )


# Replica (NICE-SLAM layout) --------------------------------------------------------------------


def test_replica_frames_present_and_parent_cam_params(tmp_path):
    root = tmp_path / "Replica" / "room0"
    (root / "results").mkdir(parents=True)
    cam = {
        "camera": {
            "w": 40,
            "h": 30,
            "fx": 60.0,
            "fy": 61.0,
            "cx": 19.5,
            "cy": 14.5,
            "scale": 6553.5,
        }
    }
    (tmp_path / "Replica" / "cam_params.json").write_text(json.dumps(cam))
    poses = []
    for i in range(5):
        T = np.eye(4)
        T[:3, 3] = (i, 0, 0)
        poses.append(" ".join(f"{v:.6f}" for v in T.ravel()))
    (root / "traj.txt").write_text("\n".join(poses) + "\n")
    for i in (0, 2, 4):  # fewer images than poses
        Image.fromarray(np.full((30, 40, 3), 10 * i, np.uint8)).save(
            root / "results" / f"frame{i:06d}.jpg"
        )
        Image.fromarray(np.full((30, 40), 6553 * (i + 1), np.uint16)).save(
            root / "results" / f"depth{i:06d}.png"
        )
    assert guess_format(root) == "replica"
    seq = open_sequence(root)
    assert len(seq) == 3
    f = seq[1]
    np.testing.assert_allclose(f.world_from_sensor[:3, 3], [2, 0, 0])
    np.testing.assert_allclose(f.depth_m, 6553 * 3 / 6553.5, rtol=1e-6)
    np.testing.assert_allclose(f.K, [[60, 0, 19.5], [0, 61, 14.5], [0, 0, 1]])
    (root / "results" / "frame000009.jpg").write_bytes(b"")
    with pytest.raises(DatasetError, match="frame 9 has no pose"):
        open_sequence(root)


# SemanticKITTI --------------------------------------------------------------------------------


def test_semantickitti_real_scan(shared_data):
    d = shared_data / "semantickitti-scan"
    assert guess_format(d) == "semantickitti"
    seq = open_sequence(d)
    f = seq[0]
    raw = np.fromfile(d / "000000.bin", np.float32).reshape(-1, 4)
    assert f.points.shape == (123389, 3)
    np.testing.assert_array_equal(f.points, raw[:, :3])
    np.testing.assert_array_equal(f.intensity, raw[:, 3])
    sem = np.fromfile(d / "000000.label", np.uint32) & 0xFFFF
    assert (f.labels == CLASS_NAMES.index("road")).sum() == np.isin(sem, [40, 60]).sum()
    assert (f.labels == CLASS_NAMES.index("car")).sum() == np.isin(sem, [10, 252]).sum()
    assert (f.labels == -1).sum() == np.isin(sem, [0, 1, 52, 99]).sum() + (
        ~np.isin(sem, list(LEARNING_MAP))
    ).sum()
    np.testing.assert_array_equal(f.world_from_sensor, np.eye(4))


def test_learning_map_known_ids():
    raw = np.array(
        [0, 10, 40, 44, 48, 50, 70, 71, 72, 80, 81, 252, 99, 7, (5 << 16) | 10], np.uint32
    )
    expected = [-1, 0, 8, 9, 10, 12, 14, 15, 16, 17, 18, 0, -1, -1, 0]
    np.testing.assert_array_equal(map_labels(raw), expected)


def _write_kitti(root: Path, n=3):
    seq = root / "sequences" / "05"
    (seq / "velodyne").mkdir(parents=True)
    (seq / "labels").mkdir()
    rng = np.random.default_rng(1)
    for i in range(n):
        pts = rng.uniform(-20, 20, (100 + i, 4)).astype(np.float32)
        pts.tofile(seq / "velodyne" / f"{i:06d}.bin")
        np.full(100 + i, 40, np.uint32).tofile(seq / "labels" / f"{i:06d}.label")
    # Tr: velodyne → camera (x_cam = -y_velo, y_cam = -z_velo, z_cam = x_velo) plus an offset
    tr = np.array([[0, -1, 0, 0.1], [0, 0, -1, -0.2], [1, 0, 0, 0.3]], float)
    (seq / "calib.txt").write_text(
        "P0: " + " ".join(["0"] * 12) + "\nTr: " + " ".join(map(str, tr.ravel())) + "\n"
    )
    lines = []
    for i in range(n):  # camera moves forward along its z by i metres
        P = np.eye(4)[:3]
        P[2, 3] = float(i)
        lines.append(" ".join(map(str, P.ravel())))
    (seq / "poses.txt").write_text("\n".join(lines) + "\n")
    return seq, np.vstack([tr, [0, 0, 0, 1]])


def test_semantickitti_sequence_poses_in_lidar_frame(tmp_path):
    _write_kitti(tmp_path)
    seq = open_sequence(tmp_path, format="semantickitti", sequence=5)
    assert len(seq) == 3 and seq.class_names[8] == "road"
    f = seq[2]
    assert (f.labels == 8).all()
    # camera forward (z_cam) = velodyne x: the LiDAR moved 2 m along its own x
    expected = np.eye(4)
    expected[0, 3] = 2.0
    np.testing.assert_allclose(f.world_from_sensor, expected, atol=1e-12)


def test_semantickitti_truncated_and_mismatched(tmp_path):
    seq_dir, _ = _write_kitti(tmp_path)
    with open(seq_dir / "velodyne" / "000001.bin", "ab") as fh:
        fh.write(b"\x00\x01\x02")
    np.zeros(7, np.uint32).tofile(seq_dir / "labels" / "000002.label")
    seq = open_sequence(seq_dir)
    with pytest.raises(DatasetError, match=r"000001.bin: truncated scan"):
        seq[1]
    with pytest.raises(DatasetError, match=r"000002.label: 7 labels for a scan of 102 points"):
        seq[2]


def test_image_folder_reads_photos_alone(tmp_path):
    from evmap.datasets.image_folder import ImageFolder

    rng = np.random.default_rng(0)
    images = [rng.integers(0, 255, (6, 8, 3), dtype=np.uint8) for _ in range(3)]
    for i, a in enumerate(images):
        Image.fromarray(a).save(tmp_path / f"p{i}.png")
    seq = open_sequence(tmp_path)
    assert isinstance(seq, ImageFolder) and len(seq) == 3
    np.testing.assert_array_equal(seq[2].rgb, images[2])  # PNG: lossless, in name order
    assert seq[0].depth_m is None and seq[0].world_from_sensor is None
    assert seq[1].meta["source"] == "p1.png"
    part = open_sequence(f"{tmp_path}?start=1&stop=3")  # options after "?" on a folder
    assert len(part) == 2 and part[0].meta["source"] == "p1.png"
    (tmp_path / "p1.png").write_bytes(b"not a png")
    with pytest.raises(DatasetError, match="p1.png"):
        seq[1]


def test_image_folder_does_not_claim_other_layouts(shared_data, tmp_path):
    from evmap.datasets.image_folder import ImageFolder

    assert not ImageFolder.can_read(shared_data / "7scenes-redkitchen-seq01")  # depth and poses
    (tmp_path / "a.jpg").write_bytes(b"")
    (tmp_path / "notes.txt").write_text("x")
    assert not ImageFolder.can_read(tmp_path)
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetError, match="no .jpg"):
        ImageFolder(tmp_path / "empty")


def test_jpeg_decoding_is_pillows_pixels_and_names_bad_files(shared_data, tmp_path):
    from evmap.datasets.frame_files import read_rgb

    jpg = shared_data / "7scenes-redkitchen-seq01" / "frame-000003.color.jpg"
    with Image.open(jpg) as im:
        np.testing.assert_array_equal(read_rgb(jpg), np.asarray(im.convert("RGB")))
    cut = tmp_path / "cut.jpg"
    cut.write_bytes(jpg.read_bytes()[:4000])
    with pytest.raises(DatasetError, match="cut.jpg: unreadable or truncated"):
        read_rgb(cut)
    with pytest.raises(DatasetError, match="missing.jpg: file not found"):
        read_rgb(tmp_path / "missing.jpg")


def test_depth_png_values_exactly_and_invalid_values_zero(tmp_path):
    from evmap.datasets.frame_files import read_depth_png

    raw = np.array([[0, 1, 1234], [65535, 40000, 7]], np.uint16)
    Image.fromarray(raw).save(tmp_path / "d.png")
    depth = read_depth_png(tmp_path / "d.png", 1000.0, (2, 3), (0, 65535))
    want = raw.astype(np.float32) / np.float32(1000.0)
    want[(raw == 0) | (raw == 65535)] = 0
    np.testing.assert_array_equal(depth.view(np.uint32), want.view(np.uint32))  # to the bit
    depth[0, 0] = 5.0  # the caller's own array, not the cached table
    again = read_depth_png(tmp_path / "d.png", 1000.0, (2, 3), (0, 65535))
    assert again[0, 0] == 0.0 and depth.dtype == np.float32
    tum = read_depth_png(tmp_path / "d.png", 5000.0)  # another scale, only 0 invalid
    assert tum[1, 0] == np.float32(65535) / np.float32(5000.0) and tum[0, 0] == 0.0
