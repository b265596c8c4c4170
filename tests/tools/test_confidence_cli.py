"""The confidence where a user meets it: map-info's line, and map-merge's note when two maps were
decoded with different calibrations."""

from __future__ import annotations

import json

import numpy as np
from evmap.mapping.confidence import fit_calibration
from evmap.mapping.voxel_map import VoxelMap
from evmap.tools.cli.info import info_app
from evmap.tools.cli.merge import merge_app
from typer.testing import CliRunner

runner = CliRunner()


def _map(seed, calibrated):
    rng = np.random.default_rng(seed)
    vm = VoxelMap(0.1, 3, class_names=("a", "b", "c"), track_alpha=True)
    for _ in range(2):
        vm.integrate(rng.uniform(0, 1, (300, 3)), rng.dirichlet(np.ones(4), 300).astype(np.float32),
                     alpha=rng.uniform(0.5, 1, 300))  # fmt: skip
    if calibrated:
        view = vm.decode()
        right = rng.uniform(0, 1, len(view)) < view.belief
        vm.set_calibration(fit_calibration(view, right, ("belief",), fitted_with={"segmenter": "net", "sequence": "rec", "frames": "0:9"}))
    return vm


def test_map_info_says_how_confidence_was_decoded(tmp_path):
    a, b = _map(0, True), _map(1, False)
    a.save(tmp_path / "a.npz")
    b.save(tmp_path / "b.npz")
    res = runner.invoke(info_app, [str(tmp_path / "a.npz")])
    assert res.exit_code == 0, res.output
    want = float(np.mean(a.decode().confidence))
    assert f"mean confidence {want:.3f} (calibrated P(label right), fitted on net rec frames 0:9)" in res.output
    res = runner.invoke(info_app, [str(tmp_path / "b.npz")])
    assert "(uncalibrated: mean_alpha x (1 - conflict) x belief)" in res.output


def test_map_merge_notes_different_calibrations(tmp_path):
    _map(0, True).save(tmp_path / "a.npz")
    _map(1, False).save(tmp_path / "b.npz")
    res = runner.invoke(merge_app, [str(tmp_path / "a.npz"), str(tmp_path / "b.npz"), "--out", str(tmp_path / "m")])
    assert res.exit_code == 0, res.output
    assert "different map calibrations" in res.output
    report = json.loads((tmp_path / "m" / "merge.json").read_text())
    assert "takes" in report["calibration_note"]
    merged = VoxelMap.load(tmp_path / "m" / "map.npz")
    assert merged.calibration is not None  # the first map's
    res = runner.invoke(merge_app, [str(tmp_path / "b.npz"), str(tmp_path / "b.npz"), "--out", str(tmp_path / "n")])
    assert res.exit_code == 0 and "calibrations" not in res.output


def test_metrics_say_where_perceive_time_goes(tmp_path):
    """metrics.json → perceive_ms_per_frame: the Perceiver's parts, which lie inside the perceive
    stage's own time."""
    from evmap.tools.cli import build_app

    res = runner.invoke(build_app, ["synthetic://room?n_frames=4&width=96&height=72&seed=1", "--out", str(tmp_path), "-q",
                                    "--overlap", "off"])  # fmt: skip
    assert res.exit_code == 0, res.output
    m = json.loads((tmp_path / "metrics.json").read_text())
    parts = m["perceive_ms_per_frame"]
    assert {"input", "network", "alpha", "evidence_rule"} <= set(parts)
    assert all(v >= 0 for v in parts.values()) and parts["network"] > 0
    assert sum(parts.values()) <= m["stage_ms_per_frame"]["perceive"] * 1.02 + 0.5
    assert 0 <= m["mean_confidence"] <= 1 and m["confidence_calibration"] is None


def test_map_train_map_calibrate_on_replica(shared_data, shared_models, tmp_path):
    """map-train --mode map_calibrate on four labelled Replica frames: the features are the
    cross-validation's argmin, the calibration is calibrated on its own frames (isotonic), and
    map-build decodes with it and names it in metrics.json."""
    from evmap.mapping.confidence import MapCalibration
    from evmap.tools.cli import build_app
    from evmap.tools.cli.train import train_app

    seq = shared_data / "replica-office0-sem"
    out = tmp_path / "cal.json"
    res = runner.invoke(train_app, ["--out", str(out), "--mode", "map_calibrate", "--sequence", str(seq),
                                    "--frames", "0:4", "--segmenter", "mosaic"])  # fmt: skip
    assert res.exit_code == 0, res.output
    cal = MapCalibration.load(out)
    rep = json.loads(out.with_suffix(".report.json").read_text())
    cv = rep["cross_validation"]
    assert len(cv) == 1 + 7 + 21  # every subset of up to two of the seven candidates, and none
    assert list(cal.features) == min(cv, key=lambda r: r["held_out_nll"])["features"]
    assert cal.fitted_with["frames"] == "0:4" and cal.fitted_with["segmenter"] == "mosaic"
    assert rep["on_fitting_frames"]["ece"] < 0.05
    assert f"wrote {out}" in res.output
    res = runner.invoke(build_app, [str(seq), "--frames", "0:4", "--out", str(tmp_path / "m"), "-q",
                                    "--map-calibration", str(out)])  # fmt: skip
    assert res.exit_code == 0, res.output
    m = json.loads((tmp_path / "m" / "metrics.json").read_text())
    assert m["confidence_calibration"]["frames"] == "0:4" and m["frames"] == 4
    assert VoxelMap.load(tmp_path / "m" / "map.npz").calibration.to_json() == cal.to_json()
