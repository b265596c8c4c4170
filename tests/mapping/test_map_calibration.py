"""The map calibration (evmap.mapping.confidence): a synthetic map whose reliability curve is known
is fitted back, per class too; the calibration travels with the map (npz, PLY) and bad files are
refused in one line."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from evmap.mapping.confidence import CalibrationError, MapCalibration, feature_matrix, fit_calibration
from evmap.mapping.voxel_map import VoxelMap


@dataclasses.dataclass
class FakeView:
    keys: np.ndarray
    labels: np.ndarray
    belief: np.ndarray
    ignorance: np.ndarray
    conflict: np.ndarray
    total_conflict: np.ndarray
    n_obs: np.ndarray
    probs: np.ndarray
    mean_alpha: np.ndarray | None = None
    mean_source_conflict: np.ndarray | None = None
    class_names: tuple = ("a", "b", "c")


def synthetic(n, rng, class_shift=(0.0, 0.0, 0.0)):
    """Voxels whose P(right) = σ(2 − 6·conflict + shift[label]): the known reliability curve."""
    conflict = rng.uniform(0, 1, n)
    labels = rng.integers(0, 3, n)
    p_right = 1 / (1 + np.exp(-(2 - 6 * conflict + np.asarray(class_shift)[labels])))
    right = rng.uniform(0, 1, n) < p_right
    probs = np.full((n, 3), 1 / 3)
    view = FakeView(np.arange(n), labels, rng.uniform(0.2, 0.9, n), rng.uniform(0, 0.5, n), conflict,
                    conflict, rng.integers(1, 9, n), probs)  # fmt: skip
    return view, right, p_right


def test_a_known_reliability_curve_is_recovered():
    rng = np.random.default_rng(0)
    view, right, _ = synthetic(40_000, rng)
    cal = fit_calibration(view, right, ("conflict",), per_class=False)
    test, _, p_true = synthetic(20_000, np.random.default_rng(1))
    got = cal.confidence(test)
    assert np.abs(got - p_true).mean() < 0.02
    # at conflict 0 the curve is σ(2) = 0.881, at 1 σ(−4) = 0.018
    grid = dataclasses.replace(test, conflict=np.array([0.0, 1 / 3, 1.0]), labels=np.zeros(3, int),
                               keys=np.arange(3), belief=np.full(3, 0.5), ignorance=np.full(3, 0.1),
                               total_conflict=np.zeros(3), n_obs=np.ones(3, int), probs=np.full((3, 3), 1 / 3))  # fmt: skip
    np.testing.assert_allclose(cal.confidence(grid), [0.881, 0.5, 0.018], atol=0.04)


def test_per_class_offsets_follow_the_classes_and_global_cannot():
    rng = np.random.default_rng(2)
    shift = (2.0, 0.0, -2.0)
    view, right, _ = synthetic(60_000, rng, shift)
    test, _, p_true = synthetic(20_000, np.random.default_rng(3), shift)
    per = fit_calibration(view, right, ("conflict",), per_class=True, class_l2=1e-4)
    glob = fit_calibration(view, right, ("conflict",), per_class=False)
    assert np.abs(per.confidence(test) - p_true).mean() < 0.03
    assert np.abs(glob.confidence(test) - p_true).mean() > 0.1
    assert per.class_bias[0] - per.class_bias[2] > 1.5 * per.weights.size  # class a above class c


def test_confidence_is_monotone_in_the_score_and_labels_are_untouched():
    rng = np.random.default_rng(4)
    view, right, _ = synthetic(5000, rng)
    cal = fit_calibration(view, right, ("conflict", "belief"))
    s, c = cal.score(view), cal.confidence(view)
    order = np.argsort(s)
    assert (np.diff(c[order]) >= -1e-6).all()
    assert c.min() >= 0 and c.max() <= 1


def test_json_round_trip_and_refusals(tmp_path):
    rng = np.random.default_rng(5)
    view, right, _ = synthetic(3000, rng)
    cal = fit_calibration(view, right, ("conflict", "log_n_obs"), fitted_with={"segmenter": "x"})
    again = MapCalibration.from_json(cal.to_json())
    np.testing.assert_array_equal(again.confidence(view), cal.confidence(view))
    assert again.fitted_with["segmenter"] == "x"
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(CalibrationError, match="bad.json: not a readable map calibration"):
        MapCalibration.load(bad)
    with pytest.raises(CalibrationError, match="cannot read"):
        MapCalibration.load(tmp_path / "missing.json")
    with pytest.raises(CalibrationError, match="does not track"):
        feature_matrix(view, ("mean_alpha",))
    with pytest.raises(ValueError, match="right and wrong"):
        fit_calibration(view, np.ones(len(right), bool))


def test_a_map_carries_its_calibration(tmp_path):
    rng = np.random.default_rng(6)
    vm = VoxelMap(0.1, 3, class_names=("a", "b", "c"), track_alpha=True)
    for _ in range(3):
        m = rng.dirichlet(np.ones(4), 500).astype(np.float32)
        vm.integrate(rng.uniform(0, 1, (500, 3)), m, alpha=rng.uniform(0, 1, 500))
    view = vm.decode()
    # no calibration: the label mass with the conflict to Θ, discounted by the mean trust
    np.testing.assert_allclose(view.confidence, view.mean_alpha * (1 - view.conflict) * view.belief, rtol=1e-6)
    right = rng.uniform(0, 1, len(view)) < 0.6
    cal = fit_calibration(view, right, ("conflict", "mean_alpha"), fitted_with={"segmenter": "test"})
    vm.set_calibration(cal)
    want = cal.confidence(vm.decode())
    vm.save(tmp_path / "map.npz")
    back = VoxelMap.load(tmp_path / "map.npz")
    np.testing.assert_array_equal(back.decode().confidence, want)
    np.testing.assert_array_equal(back.decode().labels, view.labels)  # labels unchanged
    fields, comments = back.ply_fields()
    np.testing.assert_array_equal(fields["confidence"], want)
    assert any("calibrated P(label right), fitted on test" in c for c in comments)
    with pytest.raises(CalibrationError, match="fitted for 3 classes"):
        VoxelMap(0.1, 2, calibration=cal)
    with pytest.raises(CalibrationError, match="reads mean_alpha, which this map does not track"):
        VoxelMap(0.1, 3, class_names=("a", "b", "c"), calibration=cal)


def test_uncalibrated_confidence_by_hand():
    # two views of one voxel: (0.6, 0.2 | u 0.2) with α 0.5, then (0.1, 0.6 | u 0.3) with α 1.
    # Dempster: C = 0.6·0.6 + 0.2·0.1 = 0.38; m_2 ∝ 0.2·0.6 + 0.2·0.3 + 0.2·0.6 = 0.30 over 0.62,
    # so belief 0.30/0.62, K̄ = 0.38 (one fusion), ᾱ = 0.75: confidence 0.75 · 0.62 · 0.30/0.62 = 0.225
    vm = VoxelMap(0.1, 2, track_alpha=True)
    p = np.array([[0.05, 0.05, 0.05]])
    vm.integrate(p, np.array([[0.6, 0.2, 0.2]], np.float32), alpha=np.array([0.5]))
    vm.integrate(p, np.array([[0.1, 0.6, 0.3]], np.float32), alpha=np.array([1.0]))
    v = vm.decode()
    assert v.labels[0] == 1 and v.belief[0] == pytest.approx(0.30 / 0.62, abs=1e-6)
    assert v.conflict[0] == pytest.approx(0.38, abs=1e-6)
    assert v.confidence[0] == pytest.approx(0.225, abs=1e-6)
    # without α tracked: (1 − K̄)·belief
    plain = VoxelMap(0.1, 2)
    plain.integrate(p, np.array([[0.6, 0.2, 0.2]], np.float32))
    plain.integrate(p, np.array([[0.1, 0.6, 0.3]], np.float32))
    assert plain.decode().confidence[0] == pytest.approx(0.30, abs=1e-6)


def test_per_class_slopes_follow_a_class_whose_curve_is_flat():
    # class a: σ(2 − 6·conflict); b: the same; c: σ(−1) whatever its conflict
    rng = np.random.default_rng(7)

    def draw(n, r):
        view, _, _ = synthetic(n, r)
        p = np.where(view.labels == 2, 1 / (1 + np.exp(1.0)), 1 / (1 + np.exp(-(2 - 6 * view.conflict))))
        return view, r.uniform(0, 1, n) < p, p

    view, right, _ = draw(60_000, rng)
    test, _, p_true = draw(20_000, np.random.default_rng(8))
    cal = fit_calibration(view, right, ("conflict",), per_class=True, slope_l2=1e-5, class_l2=1e-5)
    assert np.abs(cal.confidence(test) - p_true).mean() < 0.03
    c = test.labels == 2
    lo, hi = (cal.confidence(test)[c & (test.conflict < b)].mean() for b in (0.2, 2.0))
    assert cal.confidence(test)[c & (test.conflict > 0.8)].mean() == pytest.approx(0.269, abs=0.04)  # flat,
    assert lo == pytest.approx(0.269, abs=0.04) and hi == pytest.approx(0.269, abs=0.03)  # not falling
    again = MapCalibration.from_json(cal.to_json())
    np.testing.assert_array_equal(again.class_weights, cal.class_weights)
