"""LiDAR out of the box: map-build on scans picks the shipped range checkpoint and the shipped
range α-Net, and scores the map over the checkpoint's classes matched by name."""

from __future__ import annotations

import json

from evmap.tools.cli import build_app
from evmap.tools.config import DEFAULT_ALPHA_RANGE, DEFAULT_RANGE_CHECKPOINT
from typer.testing import CliRunner


def test_map_build_on_a_real_scan_with_no_flags(shared_data, tmp_path):
    res = CliRunner().invoke(
        build_app, [str(shared_data / "semantickitti-scan"), "--out", str(tmp_path), "-q"]
    )
    assert res.exit_code == 0, res.output
    m = json.loads((tmp_path / "metrics.json").read_text())
    assert m["checkpoint"] == str(DEFAULT_RANGE_CHECKPOINT)
    assert m["alpha_checkpoint"] == str(DEFAULT_ALPHA_RANGE)
    assert m["frames"] == 1 and m["voxels"] > 50_000
    # 10 of SemanticKITTI's 19 classes are scored; the real-data figure is low (README)
    assert 0 < m["map_metrics"]["voxel_miou"] < 1 and "classes are ignored" in " ".join(
        m["warnings"]
    )
    # a clean real scan keeps nearly full trust (the range α-Net drops only on jittered ranges)
    assert 0.98 < m["mean_alpha"] <= 1
