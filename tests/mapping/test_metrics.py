"""Hand-computed cases for evmap.mapping.metrics."""

from __future__ import annotations

import numpy as np
import pytest
from evmap.mapping import metrics as M

# Four samples, K = 2. Confidences 0.9, 0.6, 0.8, 0.55; correct: yes, no, yes, yes.
PROBS = np.array([[0.9, 0.1], [0.4, 0.6], [0.2, 0.8], [0.55, 0.45]])
LABELS = np.array([0, 0, 1, 0])


def test_ece_uniform_hand_computed():
    # 2 bins: (0, .5] empty; (.5, 1]: all four, acc 0.75, conf 0.7125 -> ECE 0.0375
    assert M.expected_calibration_error(PROBS, LABELS, n_bins=2) == pytest.approx(0.0375)
    # 10 bins: .55,.6 in (.5,.6]: acc 1/2 conf .575; .8 in (.7,.8]: acc 1; .9 in (.8,.9]: acc 1
    # ECE = (2*.075 + .2 + .1) / 4 = 0.1125; MCE = 0.2
    assert M.expected_calibration_error(PROBS, LABELS, n_bins=10) == pytest.approx(0.1125)
    assert M.maximum_calibration_error(PROBS, LABELS, n_bins=10) == pytest.approx(0.2)


def test_ece_adaptive_hand_computed():
    # sorted conf .55(c) .6(w) | .8(c) .9(c): bins acc .5 conf .575 ; acc 1 conf .85
    # ECE = .5*.075 + .5*.15 = 0.1125
    assert M.expected_calibration_error(
        PROBS, LABELS, n_bins=2, binning="adaptive"
    ) == pytest.approx(0.1125)
    d = M.reliability_diagram(PROBS, LABELS, n_bins=2, binning="adaptive")
    np.testing.assert_array_equal(d.count, [2, 2])
    np.testing.assert_allclose(d.accuracy, [0.5, 1.0])
    np.testing.assert_allclose(d.confidence, [0.575, 0.85])
    np.testing.assert_allclose(d.edges, [0.55, 0.8, 0.9])


def test_reliability_diagram_uniform_bins_and_edges():
    d = M.reliability_diagram(PROBS, LABELS, n_bins=10)
    np.testing.assert_allclose(d.edges, np.linspace(0, 1, 11))
    np.testing.assert_array_equal(d.count, [0, 0, 0, 0, 0, 2, 0, 1, 1, 0])
    assert np.isnan(d.accuracy[0]) and d.accuracy[5] == 0.5


def test_ignore_index_drops_samples():
    labels = np.array([0, 255, 1, -1])
    # left: samples 0 and 2, both correct, conf .9 and .8 -> 2 bins ECE = |1 - .85| = .15
    assert M.expected_calibration_error(PROBS, labels, n_bins=2) == pytest.approx(0.15)
    assert M.accuracy(PROBS.argmax(1), labels) == 1.0


def test_perfectly_calibrated_is_zero():
    rng = np.random.default_rng(0)
    n = 200_000
    conf = rng.uniform(0.5, 1.0, n)
    correct = rng.uniform(size=n) < conf
    probs = np.stack([conf, 1 - conf], axis=1)
    labels = np.where(correct, 0, 1)
    assert M.expected_calibration_error(probs, labels) < 0.01
    overconfident = np.stack([np.full(n, 0.99), np.full(n, 0.01)], 1)
    assert M.expected_calibration_error(overconfident, labels) == pytest.approx(
        0.99 - correct.mean()
    )


def test_brier_and_nll_hand_computed():
    # Brier per sample: (.1²+.1²)=.02, (.6²+.6²)=.72, (.2²+.2²)=.08, (.45²+.45²)=.405
    assert M.brier_score(PROBS, LABELS) == pytest.approx((0.02 + 0.72 + 0.08 + 0.405) / 4)
    nll = -(np.log(0.9) + np.log(0.4) + np.log(0.8) + np.log(0.55)) / 4
    assert M.negative_log_likelihood(PROBS, LABELS) == pytest.approx(nll)
    assert M.negative_log_likelihood(np.array([[1.0, 0.0]]), np.array([1])) == pytest.approx(
        -np.log(1e-12)
    )


def test_mean_iou_hand_computed_and_absent_classes():
    pred = np.array([0, 0, 1, 1, 2, 0])
    gt = np.array([0, 1, 1, 1, 0, 255])
    # class 0: TP 1, FP 1 (pos1), FN 1 (pos4) -> 1/3; class 1: TP 2, FN 1 -> 2/3;
    # class 2: FP 1 -> 0; class 3 absent everywhere -> NaN
    miou, iou = M.mean_iou(pred, gt, num_classes=4)
    np.testing.assert_allclose(iou[:3], [1 / 3, 2 / 3, 0.0])
    assert np.isnan(iou[3])
    assert miou == pytest.approx(1 / 3)
    miou_gt, iou_gt = M.mean_iou(pred, gt, num_classes=4, present="gt")
    assert np.isnan(iou_gt[2]) and miou_gt == pytest.approx(0.5)


def test_confusion_matrix_and_bad_ids():
    cm = M.confusion_matrix([0, 1, 1], [0, 0, 1], 2)
    np.testing.assert_array_equal(cm, [[1, 1], [0, 1]])
    with pytest.raises(ValueError, match="class ids"):
        M.confusion_matrix([0, 5], [0, 1], 2)


def test_alpha_metrics_hand_computed():
    noise = np.array([1, 1, 0, 0, 0], dtype=bool)
    alpha = np.array([0.1, 0.6, 0.9, 0.2, 1.0])
    # low α: {0, 3}; noisy: {0, 1}; IoU = 1 / 3
    assert M.alpha_noise_iou(alpha, noise) == pytest.approx(1 / 3)
    assert M.selectivity(alpha, noise) == pytest.approx(0.7 - 0.35)
    r = np.corrcoef(alpha, noise.astype(float))[0, 1]
    assert M.alpha_noise_correlation(alpha, noise) == pytest.approx(r)
    ideal = 1.0 - noise
    assert M.alpha_noise_iou(ideal, noise) == 1.0
    assert M.alpha_noise_correlation(ideal, noise) == pytest.approx(-1.0)
    assert M.selectivity(ideal, noise) == 1.0
    assert np.isnan(M.alpha_noise_correlation(np.ones(5), noise))


def test_shape_mismatch_is_rejected():
    with pytest.raises(ValueError, match="disagree"):
        M.expected_calibration_error(PROBS, LABELS[:3])
    with pytest.raises(ValueError, match="disagree"):
        M.alpha_noise_iou(np.ones(3), np.ones(4, bool))


def test_auroc_known_values():
    assert M.auroc([0.1, 0.2, 0.8, 0.9], [0, 0, 1, 1]) == 1.0
    assert M.auroc([0.9, 0.8, 0.2, 0.1], [0, 0, 1, 1]) == 0.0
    # six positive/negative pairs: four ordered right, one tied, one wrong
    assert M.auroc([0.1, 0.5, 0.5, 0.9, 0.3], [0, 1, 0, 1, 1]) == pytest.approx((4 + 0.5) / 6)
    assert np.isnan(M.auroc([0.1, 0.2], [1, 1]))
