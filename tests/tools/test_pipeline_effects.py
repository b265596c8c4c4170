"""Known answers for map-build's bookkeeping that the mutation run of tools/pipeline.py found
unguarded: label mapping, the checkpoint cursor, stage times, mean α, the LiDAR range limits, the
depth-or-points check and the API's default of stopping on a bad frame."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from evmap.tools.cli import build_app
from evmap.tools.config import load_config
from evmap.tools.pipeline import MapBuildPipeline, PipelineError
from evmap.tools.stages.fuse import label_lookup
from evmap.tools.stages.fuse import mapped as _mapped
from tiny_scenes import write_tiny_scene
from typer.testing import CliRunner

runner = CliRunner()


def test_label_mapping_by_name_known_answers():
    lut = label_lookup(("road", "car", "tree", "sky"), ("car", "road", "sky"))
    assert lut.tolist() == [-1, 1, 0, -1, 2]  # index label + 1; "tree" has no model class
    labels = np.array([-1, 0, 1, 2, 3, 4, 255, 7])
    assert _mapped(lut, labels).tolist() == [-1, 1, 0, -1, 2, -1, -1, -1]
    ident = label_lookup(("a", "b"), ("a", "b"))
    assert _mapped(ident, np.array([0, 1, 2, -1])).tolist() == [0, 1, -1, -1]
    # a sequence with fewer classes than the model is scored on those ("b" is never the truth);
    # lists that only overlap are not comparable
    assert _mapped(label_lookup(("a",), ("a", "b")), np.array([0, 1])).tolist() == [0, -1]
    assert label_lookup((), ("a",)) is None and label_lookup(("a", "c"), ("a", "b")) is None


def _scene(tmp_path, n=4, alpha=(0.5, 0.25, 1.0, 0.75)):
    """n 2×2 RGB-D frames with precomputed evidence and α (as in test_option_wiring)."""
    return write_tiny_scene(
        tmp_path, [np.array([4.0, 1.0, 0.0])] * n, [alpha[i % len(alpha)] for i in range(n)]
    )


def test_cursor_stage_times_and_mean_alpha(tmp_path):
    seq, pred = _scene(tmp_path)
    out = tmp_path / "out"
    res = runner.invoke(build_app, [str(seq), "--predictions", str(pred), "--voxel-size-m", "0.1", "--out", str(out),
                                    "--checkpoint-every", "1", "-q"])  # fmt: skip
    assert res.exit_code == 0, res.output
    m = json.loads((out / "metrics.json").read_text())
    # every frame's cursor moved one past it: after 4 frames the next position is 4
    assert json.loads((out / "checkpoint" / "cursor.json").read_text())["next_position"] == 4
    assert m["frames"] == 4 and m["mean_alpha"] == pytest.approx(
        np.mean([0.5, 0.25, 1.0, 0.75]), abs=1e-7
    )
    for stage, seconds in m["stage_seconds"].items():  # seconds, not whole seconds
        assert seconds == pytest.approx(m["stage_ms_per_frame"][stage] * 4 / 1e3, rel=1e-9)
    assert sum(m["stage_seconds"].values()) > 0


def test_api_stops_on_a_bad_frame_by_default(tmp_path):
    seq, pred = _scene(tmp_path, n=3)
    (seq / "frame-000001.depth.png").unlink()
    cfg = load_config(None, {"data": {"sequence": str(seq)}, "mapping": {"voxel_size_m": 0.1},
                             "perception": {"predictions": str(pred)}, "output": {"out_dir": str(tmp_path / "o")}})  # fmt: skip
    with pytest.raises(PipelineError, match="frame-000001.depth.png"):
        MapBuildPipeline(cfg).run()
    assert MapBuildPipeline(cfg, skip_bad_frames=True).run()["skipped_frames"] == 1


def test_lidar_range_limits_and_points_without_depth(tmp_path):
    # one scan, no poses (the reader's identity): points at 0.3 m and 100.5 m fall outside
    # [0.5, 100] m, those at 0.6, 50 and 99.5 m are mapped
    scans = tmp_path / "scans"
    scans.mkdir()
    xyz = [[0.3, 0, 0], [0.6, 0, 0], [0, 50.0, 0], [0, 0, 99.5], [100.5, 0, 0]]
    np.hstack([np.array(xyz, np.float32), np.full((5, 1), 0.5, np.float32)]).tofile(
        scans / "000000.bin"
    )
    out = tmp_path / "out"
    res = runner.invoke(
        build_app,
        [str(scans), "--poses", "sequence", "--voxel-size-m", "0.5", "--out", str(out), "-q"],
    )
    assert res.exit_code == 0, res.output
    m = json.loads((out / "metrics.json").read_text())
    assert (m["points"], m["out_of_range_points"], m["voxels"]) == (3, 2, 3)


def test_a_frame_without_depth_or_points_is_one_line(tmp_path, monkeypatch):
    from evmap.datasets.frame import Frame

    seq, pred = _scene(tmp_path, n=2)
    cfg = load_config(None, {"data": {"sequence": str(seq)}, "mapping": {"voxel_size_m": 0.1},
                             "perception": {"predictions": str(pred)}, "output": {"out_dir": str(tmp_path / "o")}})  # fmt: skip
    pipe = MapBuildPipeline(cfg)
    pipe._open()
    good = pipe.source.sequence[0]
    blind = Frame(index=0, timestamp_s=0.0, rgb=good.rgb, K=good.K, world_from_sensor=good.world_from_sensor,
                  meta=good.meta)  # fmt: skip
    monkeypatch.setattr(pipe.source, "sequence", {0: blind})
    with pytest.raises(PipelineError, match="frame 0: no depth image or LiDAR points"):
        pipe._process(0)
    shutil.rmtree(tmp_path / "o", ignore_errors=True)


def test_progress_rate_checkpoint_cadence_resume_and_throughput(tmp_path):
    import time

    seq, pred = _scene(tmp_path)
    out = tmp_path / "o"
    cfg = load_config(None, {"data": {"sequence": str(seq)}, "mapping": {"voxel_size_m": 0.1},
                             "perception": {"predictions": str(pred), "overlap": "off"},
                             "output": {"out_dir": str(out), "checkpoint_every": 3}})  # fmt: skip
    seen = []

    def progress(done, total, rate, map_mb):
        cursor = out / "checkpoint" / "cursor.json"
        at = json.loads(cursor.read_text())["next_position"] if cursor.is_file() else None
        seen.append((done, total, rate, at, time.perf_counter()))

    t0 = time.perf_counter()
    m = MapBuildPipeline(cfg, progress=progress).run()
    # a checkpoint every 3 frames: after frame 3 the cursor says 3, and not before
    assert [(d, t, at) for d, t, _, at, _ in seen] == [
        (1, 4, None),
        (2, 4, None),
        (3, 4, 3),
        (4, 4, 3),
    ]
    for (
        done,
        _,
        rate,
        _,
        when,
    ) in seen:  # frames per second since the start, at least done / elapsed
        assert rate >= done / (when - t0) * (1 - 1e-9)
    # frames/s is the frames over the frame loop's wall clock (the stages and what lies between
    # them: checkpoints, progress); stage_frames_per_s over the stages' time alone. Only a
    # sequential run (overlap off) bounds one by the other: overlapped stages sum to more than
    # the wall clock (CI saw 245.5 > 243.3 frames/s with overlap on)
    assert m["stage_frames_per_s"] == pytest.approx(
        m["frames"] / sum(m["stage_seconds"].values()), rel=1e-9
    )
    assert 0 < m["frames_per_s"] <= m["stage_frames_per_s"]
    assert m["frames_per_s"] >= m["frames"] / (time.perf_counter() - t0)
    # resuming a finished run adds nothing (the checkpoint matches this configuration)
    again = MapBuildPipeline(cfg, resume=True).run()
    assert again["frames"] == 4
    from evmap.mapping.voxel_map import VoxelMap

    assert VoxelMap.load(out / "map.npz").n_integrations == 4


def test_default_alpha_source_and_map_snapshots(tmp_path):
    from evmap.tools.config import DEFAULT_ALPHA
    from rerun.chunk import RrdReader

    room = "synthetic://room?n_frames=4&width=64&height=48&seed=2"
    (tmp_path / "c.yaml").write_text("rerun:\n  map_every: 2\n")
    out, rrd = tmp_path / "o", tmp_path / "run.rrd"
    res = runner.invoke(
        build_app,
        [room, "--out", str(out), "--rrd", str(rrd), "--config", str(tmp_path / "c.yaml"), "-q"],
    )
    assert res.exit_code == 0, res.output
    assert json.loads((out / "metrics.json").read_text())["alpha_checkpoint"] == str(
        DEFAULT_ALPHA["evmap"]
    )
    frames = sorted({f for c in RrdReader(str(rrd)).stream() if c.entity_path == "/world/map/class"
                     for f in c.to_record_batch().column("frame").to_pylist()})  # fmt: skip
    assert frames == [1, 3]  # a snapshot every 2 frames fused (the last one is also the final map)


def test_poses_from_a_file_move_the_scan(tmp_path):
    scans = tmp_path / "scans"
    scans.mkdir()
    pts = np.array([[0, 50.0, 0, 0.5], [0, 0, 20.0, 0.5]], np.float32)
    pts.tofile(scans / "000000.bin")
    poses = tmp_path / "poses.txt"
    np.savetxt(poses, [[1, 0, 0, 10.0, 0, 1, 0, 0, 0, 0, 1, 0]])  # KITTI: the 3x4 rows
    out = tmp_path / "out"
    res = runner.invoke(
        build_app,
        [str(scans), "--poses", str(poses), "--voxel-size-m", "0.5", "--out", str(out), "-q"],
    )
    assert res.exit_code == 0, res.output
    from evmap.mapping.voxel_map import VoxelMap

    centres = VoxelMap.load(out / "map.npz").decode().centers
    np.testing.assert_allclose(np.sort(centres[:, 0]), [10.25, 10.25])  # moved 10 m along x


def test_alpha_scales_eyes_lifts_trust_where_the_room_looks_normal(tmp_path):
    """``--alpha-scales eyes`` on a clean room with dark furniture (which the shipped α partly
    distrusts): frames the eyes find normal, never the first 20, take an α at least as high per
    pixel, so the mean α rises; a run without it records none. Without a learned α there is no
    scale to choose: one line, exit 2."""
    room = "synthetic://room?furniture=dark&light=0.6&width=96&height=72&n_frames=24&seed=5"
    metrics = {}
    for scales in ("full", "eyes"):
        out = tmp_path / scales
        res = runner.invoke(build_app, [room, "--alpha-scales", scales, "--out", str(out), "-q"])
        assert res.exit_code == 0, res.output
        metrics[scales] = json.loads((out / "metrics.json").read_text())
    assert metrics["full"]["frames_seen_smaller"] is None
    assert 1 <= metrics["eyes"]["frames_seen_smaller"] <= 24 - 20
    assert metrics["eyes"]["mean_alpha"] > metrics["full"]["mean_alpha"]
    res = runner.invoke(build_app, [room, "--alpha-scales", "eyes", "--discount", "none", "--out",
                                    str(tmp_path / "none"), "-q"])  # fmt: skip
    assert res.exit_code == 2
    assert "alpha_scales eyes chooses the scale of a learned alpha" in res.output
    assert "Traceback" not in res.output
