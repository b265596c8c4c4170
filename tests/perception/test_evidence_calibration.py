"""The label-free evidence calibration: other-view votes by hand, the confidence rule's closed form,
its fit on a recording whose doubtful pixels disagree with the other views, and the real kitchen."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from evmap.mapping.map_files import MapFileError
from evmap.mapping.metrics import auroc
from evmap.perception import evidence_calibration as ec


def test_other_view_votes_by_hand():
    # voxel 0: frame 0 says class 1 (twice), frame 1 class 2, frame 2 class 1; voxel 1: frame 0 only
    logits = np.full((6, 3), -5.0, np.float32)
    for i, c in enumerate([1, 1, 2, 1, 0, 2]):
        logits[i, c] = 5.0
    s = ec.Samples(logits, np.array([0, 0, 1, 2, 0, 1]), np.array([0, 0, 0, 0, 1, 0]))
    # pixel 5 (frame 1, voxel 0, class 2): frame 1's vote for voxel 0 is its majority (class 2)
    votes = ec.other_view_votes(s)
    np.testing.assert_array_equal(votes[0], [0, 1, 1])  # frames 1 (2) and 2 (1)
    np.testing.assert_array_equal(votes[2], [0, 2, 0])  # frames 0 and 2, both class 1
    np.testing.assert_array_equal(votes[3], [0, 1, 1])
    np.testing.assert_array_equal(votes[4], [0, 0, 0])  # nobody else sees voxel 1
    np.testing.assert_array_equal(ec.other_view_labels(s), [1, 1, 1, 1, -1, 1])  # ties: lowest


def test_confidence_rule_closed_form_and_file(tmp_path):
    em = ec.EvidenceMap(temperature=0.5, shift=1.0, gamma=2.0)
    z = np.array([[2.0, 1.0, 0.0], [0.0, 0.0, 0.0]], np.float32)
    p = np.exp(z / 0.5) / np.exp(z / 0.5).sum(1, keepdims=True)
    c = p.max(1)
    w = np.exp(1.0 + 2.0 * np.log(c / (1 - c)))
    np.testing.assert_allclose(em.evidence(z), w[:, None] * p, rtol=1e-5)
    assert em.evidence(z).argmax(1)[0] == 0  # the label is kept
    em.save(tmp_path / "e.json", note="x")
    assert ec.EvidenceMap.load(tmp_path / "e.json") == em
    (tmp_path / "bad.json").write_text(
        '{"form": "confidence", "temperature": -1, "shift": 0, "gamma": 1}'
    )
    with pytest.raises(MapFileError, match="bad.json: temperature must be > 0"):
        ec.EvidenceMap.load(tmp_path / "bad.json")
    (tmp_path / "other.json").write_text("[1, 2]")
    with pytest.raises(MapFileError, match="other.json: not an evidence calibration"):
        ec.EvidenceMap.load(tmp_path / "other.json")


def simulated_recording(rng, n_voxels=3000, views=5, k=6):
    """Voxels of a true class seen by ``views`` frames; a pixel's logits favour the true class by a
    margin drawn per pixel, so low-margin pixels are the ones that disagree."""
    true = rng.integers(0, k, n_voxels)
    voxel = np.repeat(np.arange(n_voxels), views)
    frame = np.tile(np.arange(views), n_voxels)
    z = rng.normal(0, 1.0, (len(voxel), k))
    margin = rng.exponential(3.0, len(voxel))
    z[np.arange(len(voxel)), true[voxel]] += margin
    return ec.Samples((2 * z).astype(np.float32), frame, voxel), true[voxel]


def test_fit_makes_ignorance_follow_disagreement():
    rng = np.random.default_rng(0)
    s, true = simulated_recording(rng)
    votes = ec.other_view_votes(s)
    target = np.where(votes.sum(1) >= 2, votes.argmax(1), -1)
    train = s.frame < 3
    em = ec.fit(s.logits, votes, train & (target >= 0))
    held = np.where(~train, target, -1)
    before, after = ec.figures(s.logits, held, ec.ExpRule()), ec.figures(s.logits, held, em)
    assert after["nll"] < before["nll"]  # the other views' labels are better predicted
    assert after["auroc_ignorance_disagree"] > 0.7
    assert 0.02 < after["mean_ignorance"] < 0.9
    assert (em.evidence(s.logits).argmax(1) == s.logits.argmax(1)).all()  # labels are kept
    e = em.evidence(s.logits[~train])
    u = s.logits.shape[1] / (e.sum(1) + s.logits.shape[1])
    wrong = s.logits[~train].argmax(1) != true[~train]  # against the truth, not the votes
    assert u[wrong].mean() > u[~wrong].mean() and auroc(u, wrong) > 0.75


def test_kitchen_ignorance_is_higher_where_other_views_disagree(shared_models, shared_data):
    """The real ADE20K net on 7-Scenes frames: fitted on frames 0-38, figures on 40-58."""
    from evmap.datasets import open_sequence
    from evmap.tools.perception_loader import SegmenterOptions, load_segmenter

    seg, *_ = load_segmenter("ade20k", None, SegmenterOptions(evidence_calibration="none"))
    assert seg.evidence_map is None
    seq = open_sequence(str(shared_data / "7scenes-redkitchen-seq01"))
    em, r = ec.calibrate_recording(seg, seq, range(0, 40, 2), range(40, 60, 2), pixel_step=16)
    assert r["after"]["auroc_ignorance_disagree"] > 0.7
    assert r["after"]["ece"] < r["before"]["ece"]
    assert r["after"]["mean_ignorance"] < 0.5 < r["before"]["mean_ignorance"]  # was pinned near 1
    shipped, *_ = load_segmenter("ade20k", None)  # the shipped rule is set by default
    assert isinstance(shipped.evidence_map, ec.EvidenceMap)
    x = torch.rand(1, 3, 64, 64)
    with torch.no_grad():
        torch.testing.assert_close(
            shipped(x), shipped.evidence_map.torch_evidence(shipped.logits(x), 1)
        )
