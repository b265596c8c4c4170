"""LiDAR sensors: presets, a sensor read off a scan, and the map trusting a scan of another sensor
less (a KITTI scan thinned to every 4th laser with its remission ×0.01, like a 16-ring sensor on
another intensity scale)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from evmap.datasets.lidar_presets import (
    SENSORS,
    TRAINING_SENSOR,
    LidarSensor,
    estimate_sensor,
    mismatch,
)
from evmap.datasets.lidar_sensor import kitti_rings


def _scan(shared_data):
    return np.fromfile(shared_data / "kitti-raw-scans" / "000000.bin", np.float32).reshape(-1, 4)


def test_a_kitti_scan_is_read_as_the_training_sensor(shared_data):
    p = _scan(shared_data)
    s = estimate_sensor(p[:, :3], p[:, 3])
    assert 58 <= s.rings <= 64 and s.intensity_scale == 1.0
    assert abs(s.fov_up_deg - 3.0) < 1.0 and abs(s.fov_down_deg + 25.0) < 4.0
    assert mismatch(s) is None


def test_a_sparser_dimmer_sensor_is_told_apart(shared_data):
    p = _scan(shared_data)
    q = p[kitti_rings(p) % 4 == 0]
    s = estimate_sensor(q[:, :3], q[:, 3] * 0.01)
    assert 14 <= s.rings <= 22 and s.intensity_scale == pytest.approx(100, rel=0.2)
    msg = mismatch(s)
    assert "rings (trained on 64)" in msg and "intensity on another scale" in msg
    assert "field of view" in mismatch(SENSORS["os1-64"]) and mismatch(SENSORS["vlp-16"]).count(";") == 1
    assert mismatch(LidarSensor("x", 60, 2.0, -23.0)) is None and TRAINING_SENSOR.name == "hdl-64e"
    with pytest.raises(ValueError, match="too small"):
        estimate_sensor(np.zeros((50, 3)), None)


def test_map_build_trusts_a_scan_of_another_sensor_less(shared_data, shared_models, tmp_path):
    from evmap.tools.cli import build_app
    from typer.testing import CliRunner

    src = shared_data / "semantickitti-seq00-3scans"
    dst = tmp_path / "sparse"
    (dst / "velodyne").mkdir(parents=True)
    (dst / "labels").mkdir()
    for i in range(2):
        p = np.fromfile(src / "velodyne" / f"{i:06d}.bin", np.float32).reshape(-1, 4)
        lab = np.fromfile(src / "labels" / f"{i:06d}.label", np.uint32)
        keep = kitti_rings(p) % 4 == 0
        q = p[keep].copy()
        q[:, 3] *= 0.01
        q.tofile(dst / "velodyne" / f"{i:06d}.bin")
        lab[keep].tofile(dst / "labels" / f"{i:06d}.label")
    res = CliRunner().invoke(build_app, [str(dst), "--out", str(tmp_path / "o"), "-q"])
    assert res.exit_code == 0, res.output
    m = json.loads((tmp_path / "o" / "metrics.json").read_text())
    assert any("another sensor than the network's hdl-64e" in w for w in m["warnings"]), m["warnings"]
    assert m["mean_alpha"] <= 0.5
    # the map's confidence of a sensor it was not trained on: trust and disagreement lower it
    assert m["mean_confidence"] <= 0.6 and m["confidence_calibration"] is None
    mm = m["map_metrics"]
    assert mm["mean_ignorance_wrong"] > mm["mean_ignorance_correct"]
    # map-eval lidar reads the scans by map-build's rule: its per-point accuracy is the map's,
    # read back at the points (the disagreement was 0.004 against 0.26 on a real Ouster scan)
    from evmap.tools.lab.eval_lidar import run as eval_lidar

    r = eval_lidar(str(dst), tmp_path / "eval", kinds=(), voxel_size_m=0.2)
    assert r["sensor_mismatch"] is not None and "rings (trained on 64)" in r["sensor_mismatch"]
    assert abs(r["point_accuracy"] - r["fused"]["point_accuracy"]) <= 0.05
    assert r["fused"]["confidence"]["mean_confidence"] <= 0.6
    assert (tmp_path / "eval" / "reliability.png").is_file() and (tmp_path / "eval" / "risk_coverage.png").is_file()
    res = CliRunner().invoke(build_app, [str(dst), "--out", str(tmp_path / "p"), "-q", "--lidar-sensor", "hdl-64e"])
    m = json.loads((tmp_path / "p" / "metrics.json").read_text())
    # named, the preset's geometry is kept; the dimmed remission is still another sensor's
    assert any("does not fit the hdl-64e preset (" in w for w in m["warnings"]), m["warnings"]
    assert any("intensity on another scale" in w for w in m["warnings"]) and m["mean_alpha"] <= 0.5
