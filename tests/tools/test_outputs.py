"""What a person gets: files that honour the umask, a warning when 7-Scenes intrinsics are
assumed, --resume that starts fresh when nothing was checkpointed, a self-describing PLY, and
map-info."""

from __future__ import annotations

import json
import os
import shutil

import numpy as np
from evmap.base.files import atomic_write
from evmap.mapping.voxel_map import VoxelMap, palette_for, voc_palette
from evmap.tools.cli import build_app
from evmap.tools.cli.info import info_app
from typer.testing import CliRunner

runner = CliRunner()
ROOM = "synthetic://room?n_frames=3&width=64&height=48&seed=1"


def test_atomic_writes_honour_the_umask(tmp_path):
    old = os.umask(0o027)
    try:
        with atomic_write(tmp_path / "a.txt", "w") as fh:
            fh.write("x")
        assert (tmp_path / "a.txt").stat().st_mode & 0o777 == 0o640
        os.umask(0o022)
        res = runner.invoke(build_app, [ROOM, "--out", str(tmp_path / "run"), "-q"])
        assert res.exit_code == 0, res.output
        for name in ("map.npz", "map.ply", "config.yaml", "metrics.json"):
            assert (tmp_path / "run" / name).stat().st_mode & 0o777 == 0o644, name
    finally:
        os.umask(old)


def test_atomic_write_into_a_pipe_keeps_the_pipe(tmp_path):
    import stat
    import threading

    fifo = tmp_path / "out.fifo"
    os.mkfifo(fifo)
    got = []
    reader = threading.Thread(target=lambda: got.append(fifo.read_bytes()))
    reader.start()
    with atomic_write(fifo) as fh:  # a rename over it would replace the pipe by a regular file
        fh.write(b"map bytes")
    reader.join(10)
    assert got == [b"map bytes"] and stat.S_ISFIFO(fifo.stat().st_mode)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.fifo"]  # no temporary left


def test_seven_scenes_without_intrinsics_warns(shared_data, tmp_path):
    src = shared_data / "7scenes-redkitchen-seq01"
    d = tmp_path / "seq"
    d.mkdir()
    for suffix in ("color.jpg", "depth.png", "pose.txt"):
        shutil.copy(src / f"frame-000000.{suffix}", d / f"frame-000000.{suffix}")
    res = runner.invoke(build_app, [str(d), "--out", str(tmp_path / "a"), "-q"])
    assert (
        res.exit_code == 0
        and "no camera-intrinsics.txt; using the 7-Scenes Kinect intrinsics" in res.output
    )
    shutil.copy(src / "camera-intrinsics.txt", d / "camera-intrinsics.txt")
    res = runner.invoke(build_app, [str(d), "--out", str(tmp_path / "b"), "-q"])
    assert res.exit_code == 0 and "intrinsics" not in res.output


def test_resume_with_nothing_to_resume_starts_fresh(tmp_path):
    fresh, resumed = tmp_path / "fresh", tmp_path / "resumed"
    assert runner.invoke(build_app, [ROOM, "--out", str(fresh), "-q"]).exit_code == 0
    res = runner.invoke(build_app, [ROOM, "--out", str(resumed), "--resume", "-q"])
    assert (
        res.exit_code == 0
        and "no checkpoint" in res.output
        and "started from the first frame" in res.output
    )
    a, b = VoxelMap.load(fresh / "map.npz").decode(), VoxelMap.load(resumed / "map.npz").decode()
    assert np.array_equal(a.keys, b.keys) and np.allclose(a.probs, b.probs)
    assert json.loads((resumed / "metrics.json").read_text())["frames"] == 3


def test_ply_header_names_classes_and_units_and_holds_mean_alpha(tmp_path):
    vm = VoxelMap(0.1, 3, class_names=("floor", "wall", "chair"), track_alpha=True)
    vm.integrate(np.array([[0.05, 0.05, 0.05], [-1.0, 2.0, 0.3]]), np.array([[0.5, 0.2, 0.1, 0.2]] * 2),
                 alpha=np.array([0.25, 0.75]))  # fmt: skip
    vm.to_ply(tmp_path / "m.ply")
    raw = (tmp_path / "m.ply").read_bytes()
    header = raw[: raw.index(b"end_header")].decode()
    assert "comment evmap classes 3 0:floor 1:wall 2:chair" in header
    assert "comment evmap voxel_size_m 0.1" in header and "comment evmap fusion dempster" in header
    assert "property float ignorance" in header and "property float mean_alpha" in header
    import open3d as o3d

    pc = o3d.t.io.read_point_cloud(str(tmp_path / "m.ply"))
    assert sorted(pc.point["mean_alpha"].numpy().ravel().tolist()) == [0.25, 0.75]


def test_palettes_per_class_set():
    assert voc_palette(3).tolist() == [[0, 0, 0], [128, 0, 0], [0, 128, 0]]  # VOC's published map
    pal = palette_for(("road", "car", "chair", "unknown-thing"))
    assert pal[0].tolist() == [128, 64, 128] and pal[1].tolist() == [0, 0, 142]
    assert (
        len(
            {
                tuple(c)
                for c in palette_for(("floor", "wall", "ceiling", "table", "chair", "object"))
            }
        )
        == 6
    )


def test_map_info(tmp_path):
    assert runner.invoke(build_app, [ROOM, "--out", str(tmp_path), "-q"]).exit_code == 0
    res = runner.invoke(info_app, [str(tmp_path / "map.npz")])
    assert res.exit_code == 0, res.output
    v = VoxelMap.load(tmp_path / "map.npz").decode()
    assert f"{len(v)} voxels of 0.05 m" in res.output and "fusion dempster" in res.output
    top = VoxelMap.load(tmp_path / "map.npz").class_names[np.bincount(v.labels).argmax()]
    assert top in res.output and f"mean ignorance {np.nanmean(v.ignorance):.3f}" in res.output
    assert "built with (config.yaml)" in res.output and "synthetic://room" in res.output
    res = runner.invoke(info_app, [str(tmp_path / "nope.npz")])
    assert res.exit_code == 2 and "nope.npz" in res.output


CITYSCAPES = {  # the published Cityscapes colours (cityscapesScripts labels.py), train ids 0–18
    "road": (128, 64, 128), "sidewalk": (244, 35, 232), "building": (70, 70, 70), "wall": (102, 102, 156),
    "fence": (190, 153, 153), "pole": (153, 153, 153), "traffic light": (250, 170, 30),
    "traffic sign": (220, 220, 0), "vegetation": (107, 142, 35), "terrain": (152, 251, 152),
    "sky": (70, 130, 180), "person": (220, 20, 60), "rider": (255, 0, 0), "car": (0, 0, 142),
    "truck": (0, 0, 70), "bus": (0, 60, 100), "train": (0, 80, 100), "motorcycle": (0, 0, 230),
    "bicycle": (119, 11, 32),
}  # fmt: skip


def test_palettes_match_the_published_colour_maps():
    from evmap.mapping.voxel_map import NAMED_COLOURS, VOC_NAMES, class_palette

    assert class_palette(19).tolist() == [list(c) for c in CITYSCAPES.values()]
    driving = [n for n in CITYSCAPES if n != "wall"]  # "wall" is an indoor class here
    assert palette_for(driving).tolist() == [list(CITYSCAPES[n]) for n in driving]
    voc = voc_palette()
    assert len(voc) == 21 and palette_for(VOC_NAMES).tolist() == voc.tolist()
    # PASCAL VOC: aeroplane, boat (blue bit), person, tvmonitor
    assert voc[1].tolist() == [128, 0, 0] and voc[4].tolist() == [0, 0, 128]
    assert voc[15].tolist() == [192, 128, 128] and voc[20].tolist() == [0, 64, 128]
    every = palette_for(tuple(NAMED_COLOURS))  # every named colour is a valid RGB triple
    assert every.tolist() == [list(c) for c in NAMED_COLOURS.values()]


def test_map_files_with_mismatched_arrays_are_refused(tmp_path):
    from evmap.mapping.map_files import MapFileError

    vm = VoxelMap(0.1, 2)
    vm.integrate(
        np.array([[0.05, 0.05, 0.05], [1.0, 1.0, 1.0]]), np.tile([0.5, 0.25, 0.25], (2, 1))
    )
    arrays = vm.to_arrays()
    arrays["n_obs"] = np.concatenate([arrays["n_obs"], [1]]).astype(arrays["n_obs"].dtype)
    import pytest

    with pytest.raises(MapFileError):
        VoxelMap.from_arrays(arrays, "bad")
