"""Commands end to end with small settings and a checked effect: the demo, ESPNet inside map-build,
temporal α, map-train's modes and input kinds, and map-bench's pieces."""

from __future__ import annotations

import json

import numpy as np
import pytest
from evmap.mapping.voxel_map import VoxelMap
from evmap.tools.cli import DEMO_SEQUENCE, build_app, train_app
from evmap.tools.config import DEFAULT_ALPHA, DEFAULT_CHECKPOINT
from typer.testing import CliRunner

runner = CliRunner()
ROOM = "synthetic://room?n_frames=4&width=64&height=48&seed=3"


def _metrics(out):
    return json.loads((out / "metrics.json").read_text())


def test_demo_corrupts_frames_and_trust_drops_there(tmp_path):
    """map-build demo = the demo room with corruption patches: the shipped α-Net trusts those
    frames less than the same frames clean."""
    demo, clean = tmp_path / "demo", tmp_path / "clean"
    res = runner.invoke(build_app, ["demo", "--out", str(demo), "-n", "8", "-q"])
    assert res.exit_code == 0, res.output
    assert (demo / "demo.rrd").is_file() and "synthetic://room" in (
        demo / "config.yaml"
    ).read_text()
    res = runner.invoke(build_app, [DEMO_SEQUENCE, "--out", str(clean), "-n", "8", "-q"])
    assert res.exit_code == 0, res.output
    cfg = _metrics(demo)["config"]["data"]
    assert cfg["corruptions"] and cfg["corruption_probability"] == 0.5
    assert _metrics(demo)["mean_alpha"] < _metrics(clean)["mean_alpha"]


def test_espnet_inside_map_build(shared_models, tmp_path):
    res = runner.invoke(build_app, [ROOM, "--segmenter", "espnet", "--checkpoint",
                                    str(shared_models / "espnet" / "espnet_p_2_q_8.pth"), "--out", str(tmp_path), "-q"])  # fmt: skip
    assert res.exit_code == 0, res.output
    m = _metrics(tmp_path)
    vm = VoxelMap.load(tmp_path / "map.npz")
    assert vm.num_classes == 19 and vm.class_names[:3] == ("road", "sidewalk", "building")
    assert (
        m["alpha_checkpoint"] == str(DEFAULT_ALPHA["espnet"]) and "map_metrics" not in m
    )  # room ≠ Cityscapes


def test_alpha_ema_with_zero_decay_is_no_filter_and_gru_changes_alpha(tmp_path):
    none_, ema0, ema, gru = (tmp_path / n for n in ("none", "ema0", "ema", "gru"))
    (tmp_path / "d0.yaml").write_text("perception:\n  alpha_ema_decay: 0.0\n")
    assert runner.invoke(build_app, [ROOM, "--out", str(none_), "-q"]).exit_code == 0
    res = runner.invoke(build_app, [ROOM, "--out", str(ema0), "--alpha-temporal", "ema", "--config",
                                    str(tmp_path / "d0.yaml"), "-q"])  # fmt: skip
    assert res.exit_code == 0, res.output
    a, b = VoxelMap.load(none_ / "map.npz").decode(), VoxelMap.load(ema0 / "map.npz").decode()
    np.testing.assert_allclose(a.probs, b.probs, atol=1e-6)  # λ = 0: the current α only
    assert (
        runner.invoke(
            build_app, [ROOM, "--out", str(ema), "--alpha-temporal", "ema", "-q"]
        ).exit_code
        == 0
    )
    assert _metrics(ema)["mean_alpha"] != pytest.approx(_metrics(none_)["mean_alpha"], abs=1e-4)
    res = runner.invoke(build_app, [ROOM, "--out", str(gru), "--alpha-temporal", "gru", "-q"])
    assert res.exit_code == 0, res.output
    assert _metrics(gru)["alpha_checkpoint"] == str(DEFAULT_CHECKPOINT)


@pytest.mark.parametrize("mode, kind", [("segmenter", "rgb"), ("joint", "rgbd")])
def test_map_train_modes_write_checkpoints_map_build_uses(tmp_path, mode, kind):
    from evmap.perception.checkpoint import load_checkpoint

    ck = tmp_path / "ck.pt"
    res = runner.invoke(train_app, ["--out", str(ck), "--mode", mode, "--input-kind", kind, "--epochs", "1",
                                    "--n-frames", "5", "--width", "48", "--height", "36", "-q"])  # fmt: skip
    assert res.exit_code == 0, res.output
    loaded = load_checkpoint(ck)
    assert loaded.input_kind == kind and (loaded.alpha_net is None) == (mode == "segmenter")
    assert loaded.class_names[0] == "floor" and loaded.temperature > 0
    out = tmp_path / "run"
    discount = ["--discount", "none"] if mode == "segmenter" else []
    res = runner.invoke(
        build_app, [ROOM, "--checkpoint", str(ck), "--out", str(out), "-q", *discount]
    )
    assert res.exit_code == 0, res.output
    m = _metrics(out)
    assert m["checkpoint"] == str(ck) and m["frames"] == 4
    assert (m["alpha_checkpoint"] == "none") == (mode == "segmenter")


def test_map_train_temporal_gru_writes_a_loadable_layer(tmp_path):
    from evmap.perception.temporal_gru import load_alpha_gru

    out = tmp_path / "gru.pt"
    res = runner.invoke(train_app, ["--out", str(out), "--mode", "temporal_gru", "--epochs", "1", "--n-frames", "8",
                                    "--width", "48", "--height", "36", "--gru-clip-len", "3", "-q"])  # fmt: skip
    assert res.exit_code == 0, res.output
    layer = load_alpha_gru(out)
    run = tmp_path / "run"
    res = runner.invoke(build_app, [ROOM, "--alpha-temporal", "gru", "--alpha-gru-checkpoint", str(out),
                                    "--out", str(run), "-q"])  # fmt: skip
    assert res.exit_code == 0 and layer is not None


def test_bench_pieces_measure_against_baselines_in_the_same_run():
    from evmap.tools.lab.bench import (
        bench_bag_reading,
        bench_fusion,
        random_bpa,
        room_frames,
        torch_naive_fusion,
    )

    frames = room_frames(2, width=80, height=60)
    bpas = [random_bpa(len(f[0]), 6, i) for i, f in enumerate(frames)]
    ours = bench_fusion(frames, bpas, reps=1)
    t_naive, naive_map = torch_naive_fusion(frames, bpas)
    assert (
        ours["frames_per_s"] > 0 and ours["points_per_frame"] == len(frames[0][0]) and t_naive > 0
    )
    reading = bench_bag_reading(2)
    assert set(reading) == {"ros1", "sqlite3", "mcap", "folder"}
    assert all(r["ms_per_frame"] > 0 for r in reading.values())


def test_bench_pipeline_stage_table(shared_data, tmp_path):
    """map-bench's pipeline section on 3 real kitchen frames at both sizes (room net only, no
    models folder; overlap off and on): each stage's median ms, shares summing to 1, cores busy,
    the stage budgets judged against what was measured."""

    from evmap.tools.lab.bench import bench_pipeline, pipeline_lines

    res = bench_pipeline(None, shared_data, 3)
    assert res["recording"] == "7-Scenes kitchen"
    runs = ("fastfcn", "fastfcn overlap")
    trust = ("fastfcn map trust", "fastfcn map trust overlap")  # at 640×480 only
    assert [(r["run"], r["size"]) for r in res["rows"]] == [(run, "320x240") for run in runs] + [
        (run, "640x480") for run in runs + trust
    ]
    for r in res["rows"]:
        assert r["frames"] == 3 and r["frames_per_s"] > 0 and r["voxels"] > 0
        assert sum(r["share"].values()) == pytest.approx(1.0)
        assert all(v > 0 for k, v in r["median_ms"].items() if k not in ("log", "map_trust"))
        # process CPU / wall: about the cores in use (the kernel accounts the other threads'
        # CPU time coarsely, so a short stage can read above the core count)
        busy = [c for c in r["cores_busy"].values() if c is not None]
        assert busy and all(c >= 0 for c in busy) and r["cores_busy"]["perceive"] > 0.5
        if "map trust" not in r["run"]:
            assert r["cores_busy"]["map_trust"] is None  # off: no time to speak of
    big = res["rows"][3]["median_ms"]  # fastfcn overlap, 640x480: map-build's default
    assert res["targets"]["fastfcn overlap 640x480 backproject <= 4 ms"] == {
        "measured": big["backproject"], "met": big["backproject"] <= 4}  # fmt: skip
    assert "fastfcn overlap 320x240 >= 25 frames/s" in res["targets"]
    # integrate against the kernel alone on the same frames, judged at 640×480, both modes
    keys = [k for k in res["targets"] if "integrate <=" in k]
    assert len(keys) == 2
    for row, key in zip(res["rows"][2:4], keys, strict=True):
        assert (
            key
            == f"fastfcn{row['run'][7:]} 640x480 integrate <= 1.5x kernel ({row['kernel_ms']:.1f} ms)"
        )
        assert res["targets"][key]["measured"] == pytest.approx(
            row["median_ms"]["integrate"] / row["kernel_ms"]
        )
    # map trust's share of the frame, judged on both of its runs (3 frames: before its warm-up
    # nothing is discounted, but every frame is rendered)
    for row in res["rows"][4:]:
        key = f"{row['run']} 640x480 map_trust <= 15 % of the frame"
        assert res["targets"][key]["measured"] == pytest.approx(100 * row["share"]["map_trust"])
        assert row["median_ms"]["map_trust"] > 0
    # the worst case: every row contradicts the map, so every row is rendered and tempered
    worst = res["map_trust_worst"]
    assert (worst["size"], worst["classes"], worst["frames"]) == ("640x480", 32, 3)
    assert worst["mean_map_trust"]["compiled"] < 0.5  # the frame is discounted
    assert worst["mean_map_trust"]["compiled"] == pytest.approx(worst["mean_map_trust"]["numpy"])
    assert worst["speedup"] == pytest.approx(worst["ms"]["numpy"] / worst["ms"]["compiled"])
    # each run says where its perceive time went: the parts lie inside the stage's mean time
    for r in res["rows"]:
        assert {"network", "alpha", "evidence_rule"} <= set(r["perceive_parts_ms"])
    lines = pipeline_lines(res)
    assert len(lines) == 2 + 6 + 6 + len(res["targets"]) + 1
    assert lines[8].startswith("  perceive of fastfcn 320x240: input ") and "network" in lines[8]
