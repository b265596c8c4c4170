"""Distributed map-build on Ray's local cluster: the map equals the one-process map (voxels,
n_obs, probabilities to 1e-5, ground-truth metrics), a worker killed mid-chunk is retried without
changing it, --resume reuses the finished chunks, several sequences make the merge of their maps,
and order-dependent settings are refused. Plus map-merge of separate maps."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from evmap.mapping.voxel_map import VoxelMap
from evmap.tools.cli import build_app
from typer.testing import CliRunner

ray = pytest.importorskip("ray")

runner = CliRunner()
ROOM = "synthetic://room?n_frames=8&width=64&height=48&seed=3"
OTHER = "synthetic://room?n_frames=4&width=64&height=48&seed=4"


@pytest.fixture(scope="module", autouse=True)
def local_cluster():
    import logging

    ray.init(num_cpus=2, include_dashboard=False, logging_level=logging.ERROR, log_to_driver=False)
    yield
    ray.shutdown()


def _build(out, *args):
    res = runner.invoke(build_app, [*args, "--out", str(out), "-q"])
    assert res.exit_code == 0, res.output
    return json.loads((out / "metrics.json").read_text())


def _same_map(a: VoxelMap, b: VoxelMap) -> None:
    za, zb = a.to_arrays(), b.to_arrays()
    np.testing.assert_array_equal(za["keys"], zb["keys"])
    np.testing.assert_array_equal(za["n_obs"], zb["n_obs"])
    va, vb = a.decode(), b.decode()
    np.testing.assert_allclose(va.probs, vb.probs, atol=1e-5)
    np.testing.assert_allclose(va.conflict, vb.conflict, atol=1e-5)
    np.testing.assert_allclose(za["alpha_sum"], zb["alpha_sum"], rtol=1e-5, atol=1e-5)
    assert a.n_integrations == b.n_integrations


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    out = tmp_path_factory.mktemp("one") / "run"
    return out, _build(out, ROOM)


def test_workers_give_the_one_process_map(tmp_path, reference):
    one, m1 = reference
    m2 = _build(tmp_path / "w2", ROOM, "--workers", "2", "--chunk-frames", "3")
    _same_map(VoxelMap.load(one / "map.npz"), VoxelMap.load(tmp_path / "w2" / "map.npz"))
    d = m2["distributed"]
    assert (d["workers"], d["chunks"], d["chunks_fused"], d["chunks_reused"]) == (2, 3, 3, 0)
    assert m2["frames"] == m1["frames"] == 8 and m2["points"] == m1["points"]
    for key, value in m1["map_metrics"].items():  # same ground-truth counts, same metrics
        assert m2["map_metrics"][key] == pytest.approx(value, abs=1e-6), key
    assert m2["mean_alpha"] == pytest.approx(m1["mean_alpha"], abs=1e-6)
    assert sorted(p.name for p in (tmp_path / "w2" / "chunks").iterdir()) == [
        f"chunk-0000{i}.npz" for i in range(3)
    ]


def test_killed_worker_is_retried_and_the_map_is_unchanged(tmp_path, reference, monkeypatch):
    from evmap.tools.distributed import KILL_ONCE_ENV

    marker = tmp_path / "killed"
    monkeypatch.setenv(KILL_ONCE_ENV, str(marker))
    m = _build(tmp_path / "k", ROOM, "--workers", "2", "--chunk-frames", "4")
    assert marker.is_file() and int(marker.read_text()) > 0  # a worker process did die (by PID)
    assert m["distributed"]["chunks_fused"] == 2 and m["frames"] == 8
    _same_map(VoxelMap.load(reference[0] / "map.npz"), VoxelMap.load(tmp_path / "k" / "map.npz"))


def test_resume_reuses_finished_chunks(tmp_path, reference):
    out = tmp_path / "r"
    _build(out, ROOM, "--workers", "2", "--chunk-frames", "2")
    # the driver "died" after two of the four chunks: the others and the outputs are gone
    for name in ("chunk-00001.npz", "chunk-00003.npz"):
        (out / "chunks" / name).unlink()
    (out / "map.npz").unlink()
    m = _build(out, ROOM, "--workers", "2", "--chunk-frames", "2", "--resume")
    assert (m["distributed"]["chunks_reused"], m["distributed"]["chunks_fused"]) == (2, 2)
    _same_map(VoxelMap.load(reference[0] / "map.npz"), VoxelMap.load(out / "map.npz"))
    # chunks made with other settings are not reused
    m = _build(
        out, ROOM, "--workers", "2", "--chunk-frames", "2", "--resume", "--voxel-size-m", "0.1"
    )
    assert m["distributed"]["chunks_reused"] == 0


def test_several_sequences_make_the_merge_of_their_maps(tmp_path, reference):
    _build(tmp_path / "b", OTHER)
    m = _build(tmp_path / "ab", ROOM, OTHER, "--workers", "2")
    assert m["sequences"] == [ROOM, OTHER] and m["frames"] == 12
    expected = VoxelMap.load(reference[0] / "map.npz")
    expected.merge(VoxelMap.load(tmp_path / "b" / "map.npz"))
    _same_map(expected, VoxelMap.load(tmp_path / "ab" / "map.npz"))


def test_temporal_alpha_warm_up(tmp_path):
    one = _build(tmp_path / "one", ROOM, "--alpha-temporal", "ema")
    # a warm-up that reaches back to the first frame rebuilds the filter's whole history: same map
    _build(tmp_path / "full", ROOM, "--alpha-temporal", "ema", "--workers", "2", "--chunk-frames", "3",
           "--warmup-frames", "8")  # fmt: skip
    _same_map(
        VoxelMap.load(tmp_path / "one" / "map.npz"), VoxelMap.load(tmp_path / "full" / "map.npz")
    )
    # without one each chunk's first frame has no history: α differs there
    cold = _build(tmp_path / "cold", ROOM, "--alpha-temporal", "ema", "--workers", "2", "--chunk-frames", "3",
                  "--warmup-frames", "0")  # fmt: skip
    assert cold["distributed"]["warmup_frames"] == 0
    assert abs(cold["mean_alpha"] - one["mean_alpha"]) > 1e-4


def test_refusals_are_one_line(tmp_path):
    for args, message in (
        ([ROOM, "--workers", "2", "--fusion", "recursive"], "order of the frames"),
        ([ROOM, OTHER], "needs --workers N"),
        ([ROOM, "--workers", "0"], "distributed.workers must be >= 1"),
    ):
        res = runner.invoke(build_app, [*args, "--out", str(tmp_path / "x"), "-q"])
        assert res.exit_code == 2, res.output
        assert message in res.output and "Traceback" not in res.output


def test_a_bad_frame_keeps_the_finished_chunks(tmp_path, shared_data):
    seq = tmp_path / "seq"
    seq.mkdir()
    for i in range(6):
        for suffix in ("color.jpg", "depth.png", "pose.txt"):
            name = f"frame-{i:06d}.{suffix}"
            shutil.copy(shared_data / "7scenes-redkitchen-seq01" / name, seq / name)
    (seq / "frame-000005.depth.png").unlink()
    res = runner.invoke(build_app, [str(seq), "--workers", "2", "--chunk-frames", "2", "--stride", "1",
                                    "--out", str(tmp_path / "o"), "-q"])  # fmt: skip
    assert res.exit_code == 2, res.output
    assert (
        "frame-000005.depth.png: file not found" in res.output
        and "chunks finished before it" in res.output
    )
    m = json.loads((tmp_path / "o" / "metrics.json").read_text())
    assert m["distributed"]["chunks_missing"] == 1 and m["frames"] == 4
    assert VoxelMap.load(tmp_path / "o" / "map.npz").n_integrations == 4


def test_map_merge_exact_and_transformed(tmp_path, reference):
    from evmap.mapping.merge import merge_maps, rebinned
    from evmap.tools.cli.merge import merge_app

    one = reference[0] / "map.npz"
    _build(tmp_path / "b", OTHER)
    res = runner.invoke(
        merge_app, [str(one), str(tmp_path / "b" / "map.npz"), "--out", str(tmp_path / "m")]
    )
    assert res.exit_code == 0, res.output
    expected = VoxelMap.load(one)
    expected.merge(VoxelMap.load(tmp_path / "b" / "map.npz"))
    _same_map(expected, VoxelMap.load(tmp_path / "m" / "map.npz"))
    # a translation by whole voxels moves every voxel exactly: keys shift, states are kept
    a = VoxelMap.load(one)
    T = np.eye(4)
    T[:3, 3] = [3 * a.voxel_size_m, -2 * a.voxel_size_m, 0.0]
    moved = rebinned(a, T)
    np.testing.assert_allclose(moved.decode().centers, a.decode().centers + T[:3, 3], atol=1e-9)
    np.testing.assert_array_equal(moved.to_arrays()["state"], a.to_arrays()["state"])
    # half a voxel: voxels land together and their states add up (evidence is kept in total)
    T[:3, 3] = [a.voxel_size_m / 2, 0, 0]
    half = merge_maps([a], ["a"], {0: T})
    np.testing.assert_allclose(
        half.to_arrays()["state"].sum(0), a.to_arrays()["state"].sum(0), rtol=1e-5
    )
    assert half.to_arrays()["n_obs"].sum() == a.to_arrays()["n_obs"].sum()
    # different settings: one line naming the map
    other = VoxelMap(a.voxel_size_m * 2, a.num_classes, a.fusion, a.policy, a.class_names)
    other.save(tmp_path / "coarse.npz")
    res = runner.invoke(
        merge_app, [str(one), str(tmp_path / "coarse.npz"), "--out", str(tmp_path / "bad")]
    )
    assert res.exit_code == 2 and "coarse.npz: voxel size" in res.output


def test_kitchen_workers_2_equals_workers_1(tmp_path, shared_data):
    from evmap.tools.cli.info import compare_maps

    kitchen = str(shared_data / "7scenes-redkitchen-seq01")
    for w in ("1", "2"):
        _build(tmp_path / f"w{w}", kitchen, "-n", "6", "--workers", w, "--chunk-frames", "2")
    c = compare_maps(tmp_path / "w1" / "map.npz", tmp_path / "w2" / "map.npz")
    assert c["same_voxels"] and c["same_n_obs"] and c["voxels"][0] > 1000
    assert c["max_abs_diff_probs"] <= 1e-5 and c["same_labels"] == 1.0


def test_sharded_build_with_tiny_tiles_equals_the_unsharded_map(tmp_path, reference):
    from evmap.mapping.tiles import iter_tiles, read_index

    out = tmp_path / "s"
    m = _build(out, ROOM, "--workers", "2", "--chunk-frames", "3", "--shards", "2", "--tile-size-m", "0.2",
               "--max-voxels-per-shard", "300")  # fmt: skip
    t = m["tiles"]
    assert (
        t["tile_voxels"] == 4 and t["shards"] == 2 and min(t["shard_spills"]) > 0
    )  # the bound made them spill
    folder, index = read_index(out / "tiles")
    assert index["voxels"] == m["voxels"] == len(VoxelMap.load(reference[0] / "map.npz"))
    assert not (out / "map.npz").exists()  # the map never met one process
    # every tile holds exactly the voxels of its cube, and tiles do not overlap
    seen = 0
    for entry, vm in zip(index["tiles"], iter_tiles(out / "tiles")):
        ijk = np.floor(vm.decode().centers / vm.voxel_size_m).astype(int)
        assert (np.floor_divide(ijk, 4) == entry["tile"]).all() and len(vm) == entry["voxels"]
        seen += len(vm)
    assert seen == index["voxels"]
    # loaded as one map it is the one-process map, and the streamed PLY holds every voxel
    _same_map(VoxelMap.load(reference[0] / "map.npz"), VoxelMap.load(out / "tiles"))
    import open3d as o3d

    cloud = o3d.io.read_point_cloud(str(out / "map.ply"))
    assert len(cloud.points) == index["voxels"]
    ref = VoxelMap.load(reference[0] / "map.npz").decode().centers
    np.testing.assert_allclose(
        np.sort(np.asarray(cloud.points), axis=0), np.sort(ref, axis=0), atol=1e-5
    )
    assert m["frames"] == 8 and "map_metrics" not in m
    # the summary figures, summed over the shards' tiles, are the one-process map's
    for key in ("mean_ignorance", "mean_uncertainty", "mean_conflict"):
        assert m[key] == pytest.approx(reference[1][key], rel=1e-6), key
    assert 0 < m["mean_conflict"] < 1


def test_killed_shard_rebuilds_its_tiles_from_the_chunk_files(tmp_path, reference, monkeypatch):
    from evmap.tools.distributed import KILL_SHARD_ONCE_ENV

    marker = tmp_path / "shard-killed"
    monkeypatch.setenv(KILL_SHARD_ONCE_ENV, str(marker))
    out = tmp_path / "s"
    m = _build(out, ROOM, "--workers", "2", "--chunk-frames", "2", "--shards", "2", "--tile-size-m", "0.2",
               "--max-voxels-per-shard", "300")  # fmt: skip
    assert marker.is_file() and int(marker.read_text()) > 0  # shard 0's process did die
    # the restarted shard 0 took at least the two chunks it had lost from their files
    assert m["tiles"]["shard_chunks_from_files"][0] >= 2
    assert m["tiles"]["shard_chunks_from_files"][1] == 0
    assert m["distributed"]["chunks_fused"] == 4 and m["frames"] == 8
    _same_map(VoxelMap.load(reference[0] / "map.npz"), VoxelMap.load(out / "tiles"))
    assert m["mean_conflict"] == pytest.approx(reference[1]["mean_conflict"], rel=1e-6)
    # --resume with shards: the three chunks left reach the shards from their files, one is fused
    (out / "chunks" / "chunk-00001.npz").unlink()
    m = _build(out, ROOM, "--workers", "2", "--chunk-frames", "2", "--shards", "2", "--tile-size-m", "0.2",
               "--max-voxels-per-shard", "300", "--resume")  # fmt: skip
    d, t = m["distributed"], m["tiles"]
    assert (d["chunks_reused"], d["chunks_fused"]) == (3, 1)
    assert t["shard_chunks_from_files"] == [3, 3]
    _same_map(VoxelMap.load(reference[0] / "map.npz"), VoxelMap.load(out / "tiles"))


def test_split_by_tile_round_trip_with_negative_coordinates():
    from evmap.mapping.tiles import split_by_tile

    rng = np.random.default_rng(0)
    vm = VoxelMap(0.1, 3, track_colors=True, track_alpha=True)
    pts = rng.uniform(-2, 2, (500, 3))
    bpa = rng.dirichlet(np.ones(4), 500).astype(np.float32)
    vm.integrate(pts, bpa, rng.uniform(0, 1, 500), rng.integers(0, 255, (500, 3), dtype=np.uint8))
    pieces = split_by_tile(vm.to_arrays(), 5)
    assert len(pieces) > 8  # the cube [-2, 2)³ at 0.5 m tiles spans 8 tiles per axis
    again = None
    for tile, arrays in pieces.items():
        part = VoxelMap.from_arrays(arrays)
        ijk = np.floor(part.decode().centers / 0.1).astype(int)
        assert (np.floor_divide(ijk, 5) == tile).all()
        again = part if again is None else (again.merge(part) or again)
    again.n_integrations = vm.n_integrations
    _same_map(vm, again)
    np.testing.assert_array_equal(vm.to_arrays()["color"], again.to_arrays()["color"])


def test_pairwise_is_a_tree_in_rounds():
    from evmap.tools.distributed import pairwise

    assert pairwise(list("abcde"), lambda a, b: f"({a}{b})") == "(((ab)(cd))e)"
    assert pairwise(["x"], lambda a, b: a + b) == "x"


def test_workers_merge_their_chunks_tsdfs_into_the_one_process_tsdf(tmp_path):
    """--mesh with Ray workers: each chunk integrates its own TSDF, the chunks' TSDFs merge by
    weighted sums into the one-process TSDF (weights exactly, distances to float rounding), and
    the mesh is written; --shards with --mesh is refused in one line."""
    from evmap.mapping.map_files import load_npz

    _build(tmp_path / "one", ROOM, "--mesh")
    m = _build(tmp_path / "w", ROOM, "--mesh", "--workers", "2", "--chunk-frames", "3")
    a, b = load_npz(tmp_path / "one" / "tsdf.npz"), load_npz(tmp_path / "w" / "tsdf.npz")
    np.testing.assert_array_equal(a["keys"], b["keys"])
    np.testing.assert_array_equal(a["weight"], b["weight"])
    seen = a["weight"] > 0
    np.testing.assert_allclose(a["tsdf"][seen], b["tsdf"][seen], atol=2e-6)
    assert int(b["frames"]) == 8 and m["mesh"]["triangles"] > 1000
    assert m["mesh"]["integrate_ms_per_frame"] > 0  # the workers' TSDF time, reported to the driver
    assert (tmp_path / "w" / "mesh.ply").is_file()
    res = runner.invoke(build_app, [ROOM, "--out", str(tmp_path / "s"), "-q", "--mesh", "--workers", "2",
                                    "--shards", "2"])  # fmt: skip
    assert res.exit_code == 2 and "--mesh with --shards" in res.output
