"""``map-build --mesh`` end to end: mesh.ply, the recording's meshes, ``map-export mesh``, resume
and merge equal to one uninterrupted run, and the one-line answers to bad input."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from evmap.mapping.map_files import load_npz
from evmap.tools.cli import build_app
from evmap.tools.cli.export import export_app
from evmap.tools.cli.merge import merge_app
from tiny_scenes import rrd_entities
from typer.testing import CliRunner

runner = CliRunner()
ROOM = "synthetic://room?n_frames=6&width=96&height=72&seed=4"


def _write_frames(folder: Path, frames, K) -> Path:
    """Frames as a 7-Scenes folder (PNG colour, 16-bit mm depth), numbered from 0."""
    from PIL import Image

    folder.mkdir(parents=True)
    for n, f in enumerate(frames):
        stem = folder / f"frame-{n:06d}"
        Image.fromarray(f.rgb).save(f"{stem}.color.png")
        Image.fromarray(np.round(f.depth_m * 1000).astype(np.uint16)).save(f"{stem}.depth.png")
        np.savetxt(f"{stem}.pose.txt", f.world_from_sensor)
    np.savetxt(folder / "camera-intrinsics.txt", K)
    return folder


@pytest.fixture(scope="module")
def recordings(tmp_path_factory):
    """Eight rendered room frames: all of them, the first four and the last four (one world)."""
    from evmap.datasets.synthetic_room import RoomDataset

    root = tmp_path_factory.mktemp("rec")
    seq = RoomDataset(n_frames=8, width=96, height=72, seed=5)
    frames = [seq[i] for i in range(8)]
    return {name: _write_frames(root / name, part, seq.K)
            for name, part in (("all", frames), ("first", frames[:4]), ("last", frames[4:]))}  # fmt: skip


def _build(seq, out: Path, *extra: str):
    return runner.invoke(build_app, [str(seq), "--out", str(out), "-q", "--segmenter", "evmap", *extra])


def test_mesh_build_recording_and_export(tmp_path):
    import open3d as o3d

    out = tmp_path / "run"
    res = runner.invoke(build_app, [ROOM, "--out", str(out), "-q", "--mesh", "--rrd", str(out / "run.rrd"),
                                    "--mesh-every", "3", "--mesh-with-probs"])  # fmt: skip
    assert res.exit_code == 0, res.output
    metrics = json.loads((out / "metrics.json").read_text())
    mesh = metrics["mesh"]
    assert mesh["triangles"] > 1000 and mesh["observed_vertices"] > 0.99
    assert mesh["integrate_ms_per_frame"] > 0 and mesh["extractions"] == 2  # frame 3's, then frame 6's (the end's too)
    assert f"mesh {mesh['vertices']} vertices, {mesh['triangles']} triangles" in res.output
    legacy = o3d.io.read_triangle_mesh(str(out / "mesh.ply"))
    assert len(legacy.triangles) == mesh["triangles"] and len(legacy.vertices) == mesh["vertices"]
    props = o3d.t.io.read_point_cloud(str(out / "mesh.ply")).point
    assert "prob_5" in props and "prob_6" not in props
    probs = np.concatenate([props[f"prob_{k}"].numpy() for k in range(6)], axis=1)
    labels = props["label"].numpy().reshape(-1)
    ok = labels >= 0  # the label is a most probable class (ties in float32: any of the tied ones)
    np.testing.assert_array_equal(probs[np.arange(len(labels)), np.maximum(labels, 0)][ok], probs.max(1)[ok])
    # each vertex shows a voxel of map.ply: its label, belief and ignorance are that voxel's
    from evmap.mapping.voxel_map import VoxelMap

    vm = VoxelMap.load(out / "map.npz")
    found, view = vm.query(np.asarray(legacy.vertices))
    assert found.mean() > 0.5  # 96×72 frames leave 5 cm voxels between their pixels empty
    np.testing.assert_array_equal(labels[found], view.labels)
    np.testing.assert_array_equal(props["ignorance"].numpy().reshape(-1)[found], view.ignorance)
    np.testing.assert_array_equal(props["confidence"].numpy().reshape(-1)[found], view.confidence)
    # the recording holds the mesh by class (refreshed), by confidence, ignorance and conflict; no voxel points
    ents = rrd_entities(out / "run.rrd")
    for layer in ("class", "confidence", "ignorance", "conflict"):
        assert {"Mesh3D:vertex_positions", "Mesh3D:triangle_indices", "Mesh3D:vertex_colors"} <= ents[f"/world/mesh/{layer}"]
    assert "/world/map/class" not in ents
    # map-export mesh rebuilds the same file (without probabilities: as asked)
    res = runner.invoke(export_app, ["mesh", str(out / "map.npz"), "--out", str(tmp_path / "again.ply"),
                                     "--with-probs"])  # fmt: skip
    assert res.exit_code == 0, res.output
    assert (tmp_path / "again.ply").read_bytes() == (out / "mesh.ply").read_bytes()
    res = runner.invoke(export_app, ["mesh", str(out / "map.npz"), "--out", str(tmp_path / "img.ply"), "--colors", "image"])
    assert res.exit_code == 0 and "vertices" in res.output
    image = o3d.io.read_triangle_mesh(str(tmp_path / "img.ply"))
    assert not np.allclose(np.asarray(image.vertex_colors), np.asarray(legacy.vertex_colors))


def test_resume_and_merge_equal_one_uninterrupted_run(tmp_path, recordings):
    """A run interrupted after 4 of 8 frames and resumed writes the TSDF and mesh of the run that
    was never stopped; the runs of the first and the last four frames merge (map-merge) into its
    TSDF: weights exactly, distances to float rounding."""
    from evmap.tools.config import load_config
    from evmap.tools.pipeline import Interrupted, MapBuildPipeline

    def cfg(seq, out, **output):
        return load_config(None, {"data": {"sequence": str(seq)}, "perception": {"segmenter": "evmap"},
                                  "mesh": {"mesh": True}, "output": {"out_dir": str(out), **output}})  # fmt: skip

    full = tmp_path / "full"
    MapBuildPipeline(cfg(recordings["all"], full)).run()

    def stop(done, total, rate, mb):
        if done == 4:
            raise Interrupted

    with pytest.raises(Interrupted):
        MapBuildPipeline(cfg(recordings["all"], tmp_path / "cut"), progress=stop).run()
    assert "tsdf/keys" in load_npz(tmp_path / "cut" / "checkpoint" / "checkpoint.npz")
    MapBuildPipeline(cfg(recordings["all"], tmp_path / "cut", resume=True), resume=True).run()
    a, b = load_npz(full / "tsdf.npz"), load_npz(tmp_path / "cut" / "tsdf.npz")
    for name in ("keys", "tsdf", "weight", "color"):
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)
    assert (full / "mesh.ply").read_bytes() == (tmp_path / "cut" / "mesh.ply").read_bytes()
    # merged halves
    for half in ("first", "last"):
        assert _build(recordings[half], tmp_path / half, "--mesh").exit_code == 0
    res = runner.invoke(merge_app, [str(tmp_path / "first" / "map.npz"), str(tmp_path / "last" / "map.npz"),
                                    "--out", str(tmp_path / "merged")])  # fmt: skip
    assert res.exit_code == 0, res.output
    assert "TSDFs merged" in res.output and (tmp_path / "merged" / "mesh.ply").is_file()
    m = load_npz(tmp_path / "merged" / "tsdf.npz")
    np.testing.assert_array_equal(m["keys"], a["keys"])
    np.testing.assert_array_equal(m["weight"], a["weight"])
    seen = a["weight"] > 0
    np.testing.assert_allclose(m["tsdf"][seen], a["tsdf"][seen], atol=2e-6)
    report = json.loads((tmp_path / "merged" / "merge.json").read_text())
    assert report["mesh"]["merged"] and report["mesh"]["triangles"] > 1000
    # a map without a TSDF beside it: merged all the same, the mesh not, and it says why
    (tmp_path / "last" / "tsdf.npz").unlink()
    res = runner.invoke(merge_app, [str(tmp_path / "first" / "map.npz"), str(tmp_path / "last" / "map.npz"),
                                    "--out", str(tmp_path / "m2")])  # fmt: skip
    assert res.exit_code == 0 and "no mesh: only 1 of the 2 maps have a tsdf.npz" in res.output
    assert not (tmp_path / "m2" / "mesh.ply").exists()


def test_mesh_bad_input_one_line_and_the_map_written(tmp_path, recordings):
    # a TSDF voxel larger than its truncation
    res = runner.invoke(build_app, [ROOM, "--out", str(tmp_path / "v"), "-q", "--mesh", "--mesh-voxel-size-m", "0.1",
                                    "--mesh-truncation-m", "0.05"])  # fmt: skip
    assert res.exit_code == 2 and "Traceback" not in res.output
    assert "mesh.mesh_voxel_size_m (0.1 m) is larger than mesh.mesh_truncation_m (0.05 m)" in res.output
    # no valid depth: the map (empty) is written, the mesh is not, one warning says so
    res = _build(recordings["first"], tmp_path / "e", "--mesh", "--min-depth-m", "50", "--max-depth-m", "60")
    assert res.exit_code == 0, res.output
    assert "--mesh: the TSDF holds no surface (4 frames integrated" in res.output
    assert (tmp_path / "e" / "map.npz").is_file() and not (tmp_path / "e" / "mesh.ply").exists()
    assert json.loads((tmp_path / "e" / "metrics.json").read_text())["mesh"]["triangles"] == 0
    # LiDAR-only input: a warning, the voxel map
    res = runner.invoke(build_app, ["synthetic://drive-lidar?n_frames=2", "--out", str(tmp_path / "l"), "-q", "--mesh"])
    assert res.exit_code == 0, res.output
    assert "--mesh needs depth images: this recording is LiDAR-only" in res.output
    assert (tmp_path / "l" / "map.npz").is_file() and not (tmp_path / "l" / "tsdf.npz").exists()
    assert json.loads((tmp_path / "l" / "metrics.json").read_text())["mesh"] is None
    # resuming with --mesh a checkpoint written without it
    out = tmp_path / "r"
    assert _build(recordings["first"], out, "--checkpoint-every", "2").exit_code == 0
    res = _build(recordings["first"], out, "--mesh", "--resume")
    assert res.exit_code == 2 and "holds no TSDF (it was written without --mesh)" in res.output
    # map-export mesh of a run without a TSDF
    res = runner.invoke(export_app, ["mesh", str(out / "map.npz")])
    assert res.exit_code == 2 and "tsdf.npz: no TSDF beside the map (build it with map-build --mesh)" in res.output
