"""End-to-end: map-build on synthetic and real sequences, outputs and the rerun recording checked."""

from __future__ import annotations

import json

import numpy as np
import pytest
import yaml
from evmap.tools.cli import build_app, eval_app
from tiny_scenes import rrd_entities
from typer.testing import CliRunner

runner = CliRunner()


def test_map_build_synthetic_room_end_to_end(tmp_path):
    import open3d as o3d

    out = tmp_path / "run"
    res = runner.invoke(build_app, ["synthetic://room?n_frames=6&width=96&height=72", "--out", str(out),
                                    "--rrd", str(out / "run.rrd"), "--corruptions", "motion_blur,dark", "-q"])  # fmt: skip
    assert res.exit_code == 0, res.output
    assert "6 frames" in res.output
    for name in ("map.npz", "map.ply", "metrics.json", "config.yaml", "run.rrd"):
        assert (out / name).is_file(), name
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["frames"] == 6 and metrics["voxels"] > 100
    assert set(metrics["stage_seconds"]) == {
        "load",
        "perceive",
        "backproject",
        "map_trust",
        "integrate",
        "log",
    }
    assert 0 < metrics["mean_alpha"] <= 1
    mm = metrics["map_metrics"]
    assert mm["voxels_with_ground_truth"] > 0.9 * metrics["voxels"] and 0 <= mm["voxel_miou"] <= 1
    cfg = yaml.safe_load((out / "config.yaml").read_text())
    assert (
        cfg["data"]["corruptions"] == ["motion_blur", "dark"]
        and cfg["mapping"]["fusion"] == "dempster"
    )
    pc = o3d.t.io.read_point_cloud(str(out / "map.ply"))
    assert len(pc.point["positions"]) == metrics["voxels"]
    labels = pc.point["label"].numpy().ravel()
    assert labels.min() >= 0 and labels.max() < 6
    ents = rrd_entities(out / "run.rrd")
    assert "DepthImage:buffer" in ents["/trust/alpha"]
    assert (
        "Points3D:positions" in ents["/world/map/class"]
        and "Points3D:class_ids" in ents["/world/map/class"]
    )
    assert "Transform3D:translation" in ents["/world/camera"]
    assert any("Pinhole" in c for c in ents["/world/camera/image"])


def test_map_build_real_7scenes(shared_data, tmp_path):
    out = tmp_path / "kitchen"
    res = runner.invoke(build_app, [str(shared_data / "7scenes-redkitchen-seq01"), "--out", str(out), "-n", "3",
                                    "--stride", "20", "--rrd", str(out / "k.rrd"), "-q"])  # fmt: skip
    assert res.exit_code == 0, res.output
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["frames"] == 3 and metrics["voxels"] > 1000
    assert metrics["invalid_depth_pixels"] > 0  # the real Kinect depth has holes
    assert "map_metrics" not in metrics  # no labels in 7-Scenes
    from evmap.mapping import VoxelMap

    vm = VoxelMap.load(out / "map.npz")
    v = vm.decode()
    assert len(v) == metrics["voxels"] and (v.n_obs >= 1).all()
    # the kitchen lies within a few metres of the first camera
    assert np.abs(v.centers).max() < 10
    assert "DepthImage:buffer" in rrd_entities(out / "k.rrd")["/trust/alpha"]
    # a real recording without --segmenter is labelled by the default preset, MOSAIC (its file
    # is in ../shared/models), and every output says so
    from evmap.perception.presets import PRESETS

    if PRESETS["mosaic"].find() is not None:
        assert metrics["segmenter"] == "mosaic" and metrics["labelled_by"].startswith("mosaic ")
        assert metrics["evidence_calibration"].endswith("evidence_mosaic.json")
        assert vm.class_names == PRESETS["mosaic"].class_names
        assert vm.labelled_by == metrics["labelled_by"]
        assert (
            yaml.safe_load((out / "config.yaml").read_text())["perception"]["segmenter"] == "mosaic"
        )
        header = (out / "map.ply").read_bytes()[:4096].decode(errors="replace")
        assert f"comment evmap labelled_by {metrics['labelled_by']}" in header
        from evmap.tools.cli.info import map_summary

        assert map_summary(out / "map.npz")["labelled_by"] == metrics["labelled_by"]


def test_dump_config_and_overrides(tmp_path):
    res = runner.invoke(build_app, ["--dump-config", "--voxel-size-m", "0.1", "--fusion", "bayes"])
    assert res.exit_code == 0, res.output
    cfg = yaml.safe_load(res.output)
    assert cfg["mapping"]["voxel_size_m"] == 0.1 and cfg["mapping"]["fusion"] == "bayes"
    (tmp_path / "c.yaml").write_text("mapping:\n  voxel_size_m: 0.2\n  policy: per_point\n")
    res = runner.invoke(
        build_app, ["--dump-config", "--config", str(tmp_path / "c.yaml"), "--voxel-size-m", "0.3"]
    )
    cfg = yaml.safe_load(res.output)
    assert cfg["mapping"]["voxel_size_m"] == 0.3 and cfg["mapping"]["policy"] == "per_point"


@pytest.mark.parametrize(
    "args, message",
    [
        (["/nonexistent/seq"], "/nonexistent/seq: no such file or folder"),
        (["synthetic://room", "--fusion", "magic"], "mapping.fusion must be one of"),
        (["synthetic://room", "--voxel-size-m", "-1"], "voxel_size_m must be > 0"),
        (
            ["synthetic://room", "--checkpoint", "/nonexistent.pt"],
            "/nonexistent.pt: checkpoint not found",
        ),
    ],
)
def test_bad_input_gives_one_line_error(args, message, tmp_path):
    res = runner.invoke(build_app, [*args, "--out", str(tmp_path / "o"), "-q"])
    assert res.exit_code == 2
    err = res.output.strip()
    assert message in err and "Traceback" not in err and len(err.splitlines()) == 1


def test_bad_config_key(tmp_path):
    (tmp_path / "c.yaml").write_text("mapping:\n  voxel: 0.2\n")
    res = runner.invoke(build_app, ["synthetic://room", "--config", str(tmp_path / "c.yaml")])
    assert res.exit_code == 2 and "unknown key 'voxel'" in res.output


def test_map_eval_help_lists_experiments():
    res = runner.invoke(eval_app, ["--help"])
    assert res.exit_code == 0
    for cmd in ("paper-synthetic", "perception", "mapping", "temporal", "interpret", "uncertainty"):
        assert cmd in res.output


def test_map_build_with_temporal_alpha(tmp_path):
    out = tmp_path / "ema"
    res = runner.invoke(build_app, ["synthetic://room?n_frames=4&width=64&height=48", "--alpha-temporal", "ema",
                                    "--out", str(out), "-q"])  # fmt: skip
    assert res.exit_code == 0, res.output
    assert (
        yaml.safe_load((out / "config.yaml").read_text())["perception"]["alpha_temporal"] == "ema"
    )
    res = runner.invoke(build_app, ["synthetic://room?n_frames=2", "--alpha-temporal", "ema", "--discount", "mask",
                                    "--out", str(tmp_path / "x"), "-q"])  # fmt: skip
    assert res.exit_code == 2 and "fuses a learned alpha" in res.output
    out = tmp_path / "gru"
    res = runner.invoke(build_app, ["synthetic://room?n_frames=4&width=64&height=48", "--alpha-temporal", "gru",
                                    "--out", str(out), "-q"])  # fmt: skip
    assert res.exit_code == 0, res.output
    res = runner.invoke(build_app, ["synthetic://room?n_frames=2&width=64&height=48", "--alpha-temporal", "gru",
                                    "--alpha-gru-checkpoint", str(tmp_path / "missing.pt"), "--out", str(tmp_path / "y"), "-q"])  # fmt: skip
    assert res.exit_code == 2 and "missing.pt" in res.output


def test_map_train_fits_an_ema_decay_that_map_build_uses(tmp_path):
    from evmap.tools.cli import train_app

    cfg = tmp_path / "ema.yaml"
    res = runner.invoke(train_app, ["--mode", "temporal_ema", "--out", str(cfg), "--n-frames", "6", "--width", "64",
                                    "--height", "48"])  # fmt: skip
    assert res.exit_code == 0, res.output
    decay = yaml.safe_load(cfg.read_text())["perception"]["alpha_ema_decay"]
    assert 0 <= decay < 1
    out = tmp_path / "run"
    res = runner.invoke(build_app, ["synthetic://room?n_frames=3&width=64&height=48", "--config", str(cfg),
                                    "--out", str(out), "-q"])  # fmt: skip
    assert res.exit_code == 0, res.output
    used = yaml.safe_load((out / "config.yaml").read_text())["perception"]
    assert used["alpha_temporal"] == "ema" and used["alpha_ema_decay"] == decay


def test_openmp_threads_wait_passively_unless_the_user_says_otherwise():
    import os
    import subprocess
    import sys

    code = "import evmap.tools.cli, os; print(os.environ['OMP_WAIT_POLICY'])"
    env = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert out.stdout.strip() == "PASSIVE", out.stderr
    env["OMP_WAIT_POLICY"] = "ACTIVE"
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert out.stdout.strip() == "ACTIVE", out.stderr
