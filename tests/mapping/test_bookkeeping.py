"""Map bookkeeping with known answers: merge of every tracked field equals fusing everything in one
map (any rule, both policies, negative and mixed-sign coordinates, numpy and compiled paths), and
evaluate_map on a hand-made map and ground truth."""

from __future__ import annotations

import numpy as np
import pytest
from evmap.mapping.evaluation import VoxelGroundTruth, evaluate_map
from evmap.mapping.voxel_map import VoxelMap, voxel_keys

K = 4


def _frames(seed: int, n: int = 4, points: int = 3000):
    """Frames of points in [-2.3, 1.7)³ (mixed signs), random BPAs, colours and α."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        p = rng.uniform(-2.3, 1.7, (points, 3))
        e = rng.gamma(1.0, 2.0, (points, K))
        s = e.sum(1, keepdims=True) + K
        m = np.concatenate([e / s, K / s], 1).astype(np.float32)
        out.append(
            (p, m, rng.uniform(0, 1, points), rng.integers(0, 256, (points, 3), dtype=np.uint8))
        )
    return out


@pytest.mark.parametrize("fusion", ["dempster", "cumulative", "bayes", "vote"])
@pytest.mark.parametrize("policy", ["frame_mean", "per_point"])
def test_merge_of_every_field_equals_one_map(path, fusion, policy):
    frames = _frames(1)

    def build(fs):
        vm = VoxelMap(0.25, K, fusion, policy, track_colors=True, track_alpha=True)
        for p, m, a, c in fs:
            vm.integrate(p, m, a, c)
        return vm

    whole, a, b = build(frames), build(frames[:2]), build(frames[2:])
    a.merge(b)
    wa, ma = whole.to_arrays(), a.to_arrays()
    assert np.array_equal(wa["keys"], ma["keys"])
    np.testing.assert_allclose(ma["state"], wa["state"], rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(ma["n_obs"], wa["n_obs"])
    np.testing.assert_allclose(ma["alpha_sum"], wa["alpha_sum"], rtol=1e-5)
    # colours are running means rounded to uint8 after each frame / merge
    assert np.abs(ma["color"].astype(int) - wa["color"].astype(int)).max() <= 1
    assert a.n_integrations == whole.n_integrations == 4
    va, vw = a.decode(), whole.decode()
    np.testing.assert_allclose(va.mean_alpha, vw.mean_alpha, rtol=1e-5)
    np.testing.assert_allclose(va.probs, vw.probs, atol=1e-5)


def test_keys_and_centres_with_negative_and_mixed_sign_coordinates(path):
    v = 0.1
    pts = np.array(
        [[-0.05, 0.05, -0.0001], [-0.15, -0.95, 3.0], [0.0, -0.0, 0.0999], [-1e-9, 1e-9, -0.15]]
    )
    vm = VoxelMap(v, 2)
    vm.integrate(pts, np.tile([0.5, 0.25, 0.25], (4, 1)).astype(np.float32))
    centres = vm.decode().centers
    expected = (
        np.floor(pts / v) + 0.5
    ) * v  # the voxel holding each point, by floor (not truncation)
    np.testing.assert_allclose(np.sort(centres, 0), np.sort(expected, 0), atol=1e-9)
    keys = voxel_keys(pts, v)
    assert len(set(keys.tolist())) == 4 and set(keys.tolist()) == set(vm.decode().keys.tolist())
    found, view = vm.query(pts)
    assert found.all() and np.allclose(view.centers, expected)


def test_evaluate_map_known_answer():
    """Four labelled voxels: three right (low conflict and ignorance), one wrong and disputed; one
    voxel without labels."""
    vm = VoxelMap(1.0, 2)
    a, b = np.array([[0.7, 0.1, 0.2]]), np.array([[0.1, 0.6, 0.3]])
    p = [[[x + 0.5, 0.5, 0.5]] for x in range(5)]
    vm.integrate(np.array(p[0]), a)  # class 0, right
    vm.integrate(np.array(p[1]), b)  # class 1, right
    vm.integrate(
        np.array(p[2]), a
    )  # class 0 but labelled 1: wrong, and disputed by a second source
    vm.integrate(np.array(p[2]), np.array([[0.0, 0.45, 0.55]]))
    vm.integrate(np.array(p[3]), b)  # class 1, right
    vm.integrate(np.array(p[4]), a)  # no ground truth here
    gt = VoxelGroundTruth(1.0, 2)
    gt.add(np.array(p[0] + p[1] + p[2] + p[3]), np.array([0, 1, 1, 1]))
    view = vm.decode()
    r = evaluate_map(view, gt)
    assert r["voxels_with_ground_truth"] == 4
    assert r["voxel_accuracy"] == pytest.approx(3 / 4)
    # IoU: class 0 = 1 / 2 (voxel 0 right, voxel 2 predicted 0 but is 1), class 1 = 2 / 3
    assert isinstance(r["voxel_miou"], float) and r["voxel_miou"] == pytest.approx(
        (1 / 2 + 2 / 3) / 2
    )
    assert view.labels[2] != 1
    assert r["mean_conflict_wrong"] == pytest.approx(float(view.conflict[2]), abs=1e-6)
    assert r["mean_ignorance_correct"] == pytest.approx(
        float(np.mean(view.ignorance[[0, 1, 3]])), abs=1e-6
    )
    assert r["mean_ignorance_wrong"] == pytest.approx(float(view.ignorance[2]), abs=1e-6)
    assert r["mean_conflict_wrong"] > 0.05 > r["mean_conflict_correct"]
    assert gt.labels_for(view.keys).tolist() == [0, 1, 1, 1, -1]  # −1 where no ground truth fell


def test_evaluate_map_ece_uses_15_bins_and_ground_truth_ignores_out_of_range_labels():
    from evmap.mapping import metrics

    rng = np.random.default_rng(3)
    pts = np.stack([np.arange(300) + 0.5, np.full(300, 0.5), np.full(300, 0.5)], 1)
    e = rng.gamma(1.0, 3.0, (300, 3))
    m = np.concatenate([e / (e.sum(1, keepdims=True) + 3), 3 / (e.sum(1, keepdims=True) + 3)], 1)
    vm = VoxelMap(1.0, 3)
    vm.integrate(pts, m)
    y = rng.integers(0, 3, 300)
    gt = VoxelGroundTruth(1.0, 3)
    gt.add(pts, y)
    view = vm.decode()
    r = evaluate_map(view, gt)
    assert r["voxel_ece"] == pytest.approx(metrics.expected_calibration_error(view.probs, y, 15))
    assert r["voxel_ece"] != pytest.approx(metrics.expected_calibration_error(view.probs, y, 14))
    # labels outside 0..K−1 (−1, K, 255) are not counted
    g2 = VoxelGroundTruth(1.0, 3)
    g2.add(pts[:5], np.array([-1, 3, 255, 2, 0]))
    assert g2.labels_for(vm.decode().keys[:5]).tolist() == [-1, -1, -1, 2, 0]


def test_out_of_range_points_are_counted_in_the_error():
    far = 1e12
    pts = np.array([[0.0, 0.0, 0.0], [far, 0.0, 0.0], [0.0, -far, 0.0]])
    with pytest.raises(ValueError, match=r"^2 points lie outside the voxel key range"):
        voxel_keys(pts, 0.1)


def test_summary_sums_of_parts_give_the_whole_maps_figures():
    """Mean ignorance over voxels with a finite one, mean conflict over voxels seen twice: the
    key-wise sum of two parts' sums gives the figures of the whole, by hand."""
    from types import SimpleNamespace

    from evmap.mapping.evaluation import summary_from_sums, summary_sums

    a = SimpleNamespace(ignorance=np.array([0.2, np.nan, 0.4]), conflict=np.array([0.1, 0.5, 0.3]),
                        n_obs=np.array([2, 3, 1]), confidence=np.array([0.9, 0.5, 0.1]))  # fmt: skip
    b = SimpleNamespace(ignorance=np.array([0.6]), conflict=np.array([np.nan]), n_obs=np.array([4]),
                        confidence=np.array([0.3]))  # fmt: skip
    sa, sb = summary_sums(a), summary_sums(b)
    assert sa == {"ignorance": pytest.approx(0.6), "ignorance_n": 2,
                  "conflict": pytest.approx(0.6), "conflict_n": 2,
                  "confidence": pytest.approx(1.5), "confidence_n": 3}  # fmt: skip
    whole = summary_from_sums({k: sa[k] + sb[k] for k in sa})
    assert whole["mean_ignorance"] == pytest.approx((0.2 + 0.4 + 0.6) / 3)
    assert whole["mean_confidence"] == pytest.approx((0.9 + 0.5 + 0.1 + 0.3) / 4)
    assert whole["mean_uncertainty"] == whole["mean_ignorance"]  # the deprecated name
    assert whole["mean_conflict"] == pytest.approx((0.1 + 0.5) / 2)
    empty = summary_from_sums({})
    assert np.isnan(empty["mean_ignorance"]) and empty["mean_conflict"] == 0.0
