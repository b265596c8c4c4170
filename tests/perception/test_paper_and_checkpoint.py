"""The paper's separable case, discount invariants, and checkpoint round trips."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from evmap.datasets.synthetic_paper import PaperSyntheticDataset
from evmap.mapping import metrics
from evmap.mapping.map_files import MapFileError
from evmap.perception.alpha_net import make_alpha_net
from evmap.perception.checkpoint import load_checkpoint, save_checkpoint
from evmap.perception.perceiver import Perceiver
from evmap.perception.segmenter import make_segmenter
from evmap.tools.lab.eval_paper import (
    PaperExperimentConfig,
    _alpha_of,
    train_logistic_alpha,
)


def test_logistic_alpha_learns_the_separable_case():
    cfg = PaperExperimentConfig(epochs=30, n_train=24, batch_size=4)  # 180 Adam steps
    data = PaperSyntheticDataset(n_frames=40)
    train = [data.view(i, 0) for i in range(24)]
    partner = [data.view(i, 1) for i in range(24)]
    net = train_logistic_alpha(cfg, train, partner, cfg.lr)
    held_out = [data.view(i, 0) for i in range(30, 40)]
    alpha = _alpha_of(net, held_out)
    noise = np.stack([f.noise_mask for f in held_out])
    assert metrics.alpha_noise_iou(alpha, noise) >= 0.99
    assert (net.w > 0).all()  # bright = trustworthy, as the paper reports
    assert metrics.selectivity(alpha, noise) > 0.5


def test_scale_discount_keeps_the_argmax():
    rng = np.random.default_rng(0)
    e = rng.gamma(1.0, 3.0, (32, 40, 6)).astype(np.float32)
    alpha = rng.uniform(0.01, 1, (32, 40)).astype(np.float32)
    undiscounted = Perceiver(None, discount="none").observe(e, None, None)
    for mode in ("scale", "shafer"):
        obs = Perceiver(None, make_alpha_net("logistic"), discount=mode).observe(e, None, alpha)
        np.testing.assert_array_equal(obs.labels, undiscounted.labels)
        np.testing.assert_allclose(obs.alpha, alpha)
        assert (obs.ignorance >= undiscounted.ignorance - 1e-6).all()
    mask = rng.uniform(size=(32, 40)) < 0.3
    obs = Perceiver(None, discount="mask").observe(e, mask, None)
    np.testing.assert_allclose(obs.alpha, np.where(mask, 0.1, 0.9))
    with pytest.raises(ValueError, match="NaN"):
        Perceiver(None, discount="none").observe(np.full((2, 2, 3), np.nan, np.float32), None, None)


def test_checkpoint_round_trip_gives_identical_outputs(tmp_path):
    from evmap.datasets import open_sequence
    from evmap.perception.train import TrainConfig, train

    cfg = TrainConfig(
        sequence_options={"n_frames": 12, "width": 64, "height": 48}, epochs=2, val_every=1
    )
    res = train(cfg, tmp_path / "ck.pt")
    assert res.history[-1]["epoch"] == 2 and "val_miou" in res.history[-1]
    ck = load_checkpoint(tmp_path / "ck.pt", num_classes=6)
    assert ck.class_names[:3] == ("floor", "wall", "ceiling") and ck.alpha_variant == "cnn"
    assert ck.temperature == pytest.approx(res.temperature)
    frame = open_sequence("synthetic://room", n_frames=2, width=64, height=48)[1]
    a = Perceiver(ck.segmenter, ck.alpha_net, "scale", ck.temperature).perceive(frame)
    ck2 = load_checkpoint(tmp_path / "ck.pt")
    b = Perceiver(ck2.segmenter, ck2.alpha_net, "scale", ck2.temperature).perceive(frame)
    np.testing.assert_array_equal(a.bpa, b.bpa)
    np.testing.assert_array_equal(a.alpha, b.alpha)


def test_bad_checkpoints_are_rejected(tmp_path):
    seg = make_segmenter("rgb", 4)
    save_checkpoint(tmp_path / "ok.pt", seg, None, ["a", "b", "c", "d"], None, 16)
    with pytest.raises(MapFileError, match="4 classes, expected 6"):
        load_checkpoint(tmp_path / "ok.pt", num_classes=6)
    torch.save(seg.state_dict(), tmp_path / "plain.pt")
    with pytest.raises(MapFileError, match="not an evmap checkpoint"):
        load_checkpoint(tmp_path / "plain.pt")
    (tmp_path / "trunc.pt").write_bytes((tmp_path / "ok.pt").read_bytes()[:500])
    with pytest.raises(MapFileError, match="trunc.pt: not a readable checkpoint"):
        load_checkpoint(tmp_path / "trunc.pt")
    with pytest.raises(MapFileError, match="not found"):
        load_checkpoint(tmp_path / "missing.pt")


def test_seed_statistics_against_scipy():
    from evmap.tools.lab.eval_paper import STAT_KEYS, seed_statistics
    from scipy import stats

    rng = np.random.default_rng(3)
    per_seed = [
        {"variants": {v: {k: float(rng.uniform()) for k in STAT_KEYS} for v in ("V1", "V4")}}
        for _ in range(4)
    ]
    st = seed_statistics(per_seed)
    v1 = [r["variants"]["V1"]["ece"] for r in per_seed]
    v4 = [r["variants"]["V4"]["ece"] for r in per_seed]
    assert st["ece"]["p_value"] == pytest.approx(stats.ttest_rel(v4, v1).pvalue)
    assert st["ece"]["mean_method"] == pytest.approx(np.mean(v4))


def test_uncertainty_baselines_run_and_rank_errors(tmp_path):
    from evmap.tools.lab.eval_uncertainty import run

    r = run(tmp_path, mc_passes=3, members=1, eval_frames=3)
    assert set(r) == {"evidential", "evidential+alpha", "mc_dropout", "ensemble"}
    for m in r.values():
        assert 0 <= m["ece"] <= 1 and m["frames_per_s"] > 0
    # the evidential ignorance ranks wrong pixels above right ones far better than chance
    assert r["evidential"]["auroc_wrong"] > 0.7
    assert r["mc_dropout"]["passes"] == 3 and r["ensemble"]["members"] == 1
