"""LiDAR out of the box: map-build on real scans picks 3D-MiniNet-tiny (the real SemanticKITTI
network) when its files are found, the shipped street range checkpoint with a warning naming the
fetch command when they are not, and the shipped range α-Net either way."""

from __future__ import annotations

import json

from evmap.tools.cli import build_app
from evmap.tools.config import DEFAULT_ALPHA_RANGE, DEFAULT_RANGE_CHECKPOINT
from typer.testing import CliRunner


def test_map_build_on_real_scans_with_no_flags(shared_data, shared_models, tmp_path):
    """The three seq-00 scans, no poses (KISS-ICP), no flags: the real network labels them, and
    the map scores over all 19 classes."""
    res = CliRunner().invoke(
        build_app, [str(shared_data / "semantickitti-seq00-3scans"), "--out", str(tmp_path), "-q"]
    )
    assert res.exit_code == 0, res.output
    m = json.loads((tmp_path / "metrics.json").read_text())
    assert m["segmenter"] == "mininet3d" and m["labelled_by"].startswith("mininet3d ")
    assert m["alpha_checkpoint"] == str(DEFAULT_ALPHA_RANGE)
    assert m["evidence_calibration"].endswith("evidence_mininet3d.json")
    assert m["frames"] == 3 and (tmp_path / "poses.txt").is_file()
    assert not any("classes are ignored" in w for w in m["warnings"])  # the sequence's 19 classes
    # map-build's own figure: 5 cm voxels, classes predicted anywhere count (0.458 measured; the
    # street net scores 0.17 on a single real scan, README); map-eval lidar has the fair ones
    assert 0.4 < m["map_metrics"]["voxel_miou"] < 1
    assert 0.98 < m["mean_alpha"] <= 1  # clean real scans keep full trust


def test_without_the_real_network_the_street_net_and_a_warning(shared_data, tmp_path, monkeypatch):
    from evmap.perception import model_registry

    monkeypatch.setattr(model_registry, "_CHECKOUT_MODELS", tmp_path / "no-shared")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    monkeypatch.delenv("EVMAP_MODELS", raising=False)
    res = CliRunner().invoke(
        build_app, [str(shared_data / "semantickitti-scan"), "--out", str(tmp_path / "o"), "-q"]
    )
    assert res.exit_code == 0, res.output
    m = json.loads((tmp_path / "o" / "metrics.json").read_text())
    assert m["checkpoint"] == str(DEFAULT_RANGE_CHECKPOINT)
    assert any("map-models fetch 3d-mininet-tiny" in w for w in m["warnings"]), m["warnings"]
    # 10 of SemanticKITTI's 19 classes are scored; the real-data figure is low (README)
    assert 0 < m["map_metrics"]["voxel_miou"] < 1
