"""Hand-computed cases for the confidence metrics of evmap.mapping.metrics: binary ECE, AUROC,
AUPR, the risk–coverage curve and its area."""

from __future__ import annotations

import numpy as np
import pytest
from evmap.mapping import metrics as M


def test_binary_ece_and_reliability_by_hand():
    conf = np.array([0.2, 0.4, 0.9, 1.0])
    ok = np.array([0, 1, 1, 1], bool)
    # 2 bins: (0, .5]: conf .3, acc .5; (.5, 1]: conf .95, acc 1 → ECE = .5·.2 + .5·.05 = 0.125
    assert M.binary_ece(conf, ok, 2) == pytest.approx(0.125)
    d = M.binary_reliability(conf, ok, 2)
    np.testing.assert_array_equal(d.count, [2, 2])
    np.testing.assert_allclose(d.confidence, [0.3, 0.95])
    np.testing.assert_allclose(d.accuracy, [0.5, 1.0])
    assert np.isnan(M.binary_ece(np.zeros(0), np.zeros(0, bool)))


def test_auroc_by_hand_with_a_tie():
    # positives score 0.9, 0.5; negatives 0.5, 0.1: pairs (0.9>0.5, 0.9>0.1, 0.5=0.5 half, 0.5>0.1) → 3.5/4
    assert M.auroc([0.9, 0.5, 0.5, 0.1], [1, 1, 0, 0]) == pytest.approx(0.875)


def test_aupr_by_hand():
    # ranked 0.9 (+), 0.8 (−), 0.7 (+), 0.1 (−): AP = ½·1 + ½·(2/3)
    assert M.aupr([0.9, 0.8, 0.7, 0.1], [1, 0, 1, 0]) == pytest.approx(0.5 + 1 / 3)
    # a tie of a positive and a negative enters together: precision 1/2 at recall 1
    assert M.aupr([0.5, 0.5], [1, 0]) == pytest.approx(0.5)
    assert np.isnan(M.aupr([0.3, 0.2], [0, 0]))


def test_risk_coverage_and_aurc_by_hand():
    conf = np.array([0.9, 0.8, 0.7, 0.6])
    ok = np.array([1, 0, 1, 1], bool)
    cov, acc = M.risk_coverage(conf, ok)
    np.testing.assert_allclose(cov, [0.25, 0.5, 0.75, 1.0])
    np.testing.assert_allclose(acc, [1.0, 0.5, 2 / 3, 0.75])
    # AURC = mean risk = (0 + 1/2 + 1/3 + 1/4) / 4
    assert M.aurc(conf, ok) == pytest.approx((0.5 + 1 / 3 + 0.25) / 4)
    # a perfect ranking: the errors last
    assert M.aurc([1, 1, 1, 0], ok[[0, 2, 3, 1]]) == pytest.approx((0 + 0 + 0 + 0.25) / 4)


def test_risk_coverage_spreads_tied_confidences_evenly():
    # all tied: every coverage has the whole set's accuracy
    cov, acc = M.risk_coverage([0.5, 0.5, 0.5, 0.5], [1, 0, 0, 1])
    np.testing.assert_allclose(acc, [0.5, 0.5, 0.5, 0.5])
    # a tie after a sure one: 1, then the tied pair at 1/2 each
    _, acc = M.risk_coverage([0.9, 0.5, 0.5], [1, 1, 0])
    np.testing.assert_allclose(acc, [1.0, 0.75, 2 / 3])


def test_uncertainty_report_and_its_line():
    conf = np.array([0.9, 0.8, 0.7, 0.6])
    ok = np.array([1, 0, 1, 1], bool)
    rep = M.uncertainty_report(conf, ok, {"1-confidence": 1 - conf, "ignorance": [0.0, 1.0, np.nan, 0.0]})
    assert rep["accuracy"] == 0.75 and rep["mean_confidence"] == pytest.approx(0.75)
    # the one wrong voxel has ignorance 1, every right one ≤ 0 (NaN as 0): AUROC 1, AUPR 1
    assert rep["fields"]["ignorance"] == {"auroc": 1.0, "aupr": 1.0}
    # 1 − confidence of the wrong voxel (0.2) is above one right voxel's (0.1) of three: 1/3
    assert rep["fields"]["1-confidence"]["auroc"] == pytest.approx(1 / 3)
    assert rep["aurc_optimal"] == pytest.approx(0.25 / 4)
    line = M.report_line(rep)
    assert "ECE" in line and "AUROC 1-confidence → wrong 0.333" in line and "ignorance 1.000" in line
