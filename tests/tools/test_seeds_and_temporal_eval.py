"""--seeds statistics against scipy, the tracks of map-eval temporal, and its commands end to end."""

from __future__ import annotations

import json

import numpy as np
import pytest
from evmap.tools.cli import eval_app
from scipy import stats
from typer.testing import CliRunner

runner = CliRunner()


def test_seed_statistics_match_scipy(tmp_path):
    from evmap.tools.lab.seeds import run_seeds

    def experiment(seed, out):  # a known function of the seed
        r = np.random.default_rng(seed)
        base = float(r.normal())
        return {
            "base": {"err": base, "n": 3},
            "method": {"err": base - 0.5 + 0.1 * float(r.normal())},
        }

    st = run_seeds(experiment, tmp_path, 5, "base")
    vals_b = [experiment(s, None)["base"]["err"] for s in range(5)]
    vals_m = [experiment(s, None)["method"]["err"] for s in range(5)]
    e = st["variants"]["method"]["err"]
    assert e["mean"] == pytest.approx(np.mean(vals_m)) and e["std"] == pytest.approx(
        np.std(vals_m, ddof=1)
    )
    ref = stats.ttest_rel(vals_m, vals_b)
    assert e["vs_baseline"]["p_value"] == pytest.approx(ref.pvalue)
    d = np.subtract(vals_m, vals_b)
    assert e["vs_baseline"]["cohens_d"] == pytest.approx(d.mean() / d.std(ddof=1))
    assert "vs_baseline" not in st["variants"]["base"]["err"]
    on_disk = json.loads((tmp_path / "statistics.json").read_text())
    assert on_disk["seeds"] == [0, 1, 2, 3, 4] and on_disk["variants"]["base"]["n"]["std"] == 0.0


def test_tracks_are_seen_where_they_were_seeded():
    from evmap.datasets import open_sequence
    from evmap.tools.lab.eval_temporal import make_tracks, observe_tracks

    seq = open_sequence("synthetic://room", n_frames=6, width=80, height=60, seed=2)
    frames = list(seq)
    tr = make_tracks(frames, stride=8, every=5)
    f0 = frames[0]
    idx, vis = observe_tracks(tr.points, f0)
    n0 = int(((f0.labels[4::8, 4::8] >= 0) & (f0.depth_m[4::8, 4::8] > 0)).sum())
    assert vis[:n0].mean() > 0.95  # seeded from frame 0: visible there …
    v, u = np.divmod(idx[:n0][vis[:n0]], 80)
    assert (u % 8 == 4).all() and (v % 8 == 4).all()  # … at the pixel they came from
    assert (tr.labels[:n0][vis[:n0]] == f0.labels[v, u]).all()


def test_map_eval_temporal_and_interpret(tmp_path):
    seq = "synthetic://room?n_frames=6&width=80&height=60&seed=21"
    res = runner.invoke(eval_app, ["temporal", "--out", str(tmp_path / "t"), "--sequence", seq])
    assert res.exit_code == 0, res.output
    rows = json.loads((tmp_path / "t" / "results.json").read_text())["variants"]
    assert set(rows) == {"none", "ema", "gru"}
    # a per-pixel α never changes the argmax: the per-frame labels are the same for all variants
    assert rows["none"]["jit_pixel"] == rows["ema"]["jit_pixel"] == rows["gru"]["jit_pixel"]
    assert rows["none"]["miou_pixel"] == rows["gru"]["miou_pixel"]
    assert all(0 <= r["tECE"] <= 1 and r["alpha_var"] >= 0 for r in rows.values())
    res = runner.invoke(
        eval_app, ["interpret", "--out", str(tmp_path / "i"), "--sequence", seq, "--worst", "2"]
    )
    assert res.exit_code == 0, res.output
    info = json.loads((tmp_path / "i" / "interpret.json").read_text())
    assert sum(b["pixels"] for b in info["bins"]) == info["pixels"] > 0
    assert len(info["gallery_frames"]) == 2
    for png in ("alpha_by_conflict.png", "failure_gallery.png"):
        assert (tmp_path / "i" / png).read_bytes()[:4] == b"\x89PNG"


def test_map_eval_convergence_over_seeds(tmp_path):
    res = runner.invoke(
        eval_app, ["convergence", "--out", str(tmp_path), "--seeds", "2", "--steps", "10"]
    )
    assert res.exit_code == 0, res.output
    st = json.loads((tmp_path / "statistics.json").read_text())
    g = [json.loads((tmp_path / f"seed_{s}" / "results.json").read_text())["gamma"] for s in (0, 1)]
    assert st["variants"]["recursive"]["gamma"]["mean"] == pytest.approx(np.mean(g))
    res = runner.invoke(eval_app, ["convergence", "--out", str(tmp_path), "--seeds", "0"])
    assert res.exit_code == 2 and "--seeds must be >= 1" in res.output
