"""Self-training from the map: which voxels become labels, and a round that helps on held-out scans."""

from __future__ import annotations

import numpy as np
from evmap.mapping.voxel_map import VoxelMap
from evmap.tools.self_train import PseudoLabelRule, confident, pseudo_labels

SURE, OTHER, WEAK, CLASS2, ONCE = [0.9, 0, 0, 0.1], [0, 0.9, 0, 0.1], [0.1, 0, 0, 0.9], [0, 0, 0.7, 0.3], [0.95, 0, 0, 0.05]  # fmt: skip


def _hand_built_map() -> VoxelMap:
    """Five 1 m voxels along x, three scans (K = 3):

    0: three sure votes for class 0 — belief 1 − 0.1³ = 0.999, u = 0.001, no conflict;
    1: class 0, class 1, class 0 — conflict 1 − √(0.19 · 0.5737) = 0.670;
    2: one sure vote (seen by one scan only);
    3: three weak votes — u = 0.9³ = 0.729, belief 0.271;
    4: three votes for class 2 — belief 1 − 0.3³ = 0.973, u = 0.027.
    """
    vm = VoxelMap(1.0, 3)
    at = lambda xs: np.array([[x + 0.5, 0.5, 0.5] for x in xs])  # noqa: E731
    vm.integrate(at([0, 1, 2, 3, 4]), np.array([SURE, SURE, ONCE, WEAK, CLASS2]))
    vm.integrate(at([0, 1, 3, 4]), np.array([SURE, OTHER, WEAK, CLASS2]))
    vm.integrate(at([0, 1, 3, 4]), np.array([SURE, SURE, WEAK, CLASS2]))
    return vm


def test_hand_built_map_has_the_hand_computed_figures():
    found, v = _hand_built_map().query(np.array([[x + 0.5, 0.5, 0.5] for x in range(5)]))
    assert found.all()
    np.testing.assert_allclose(v.belief, [0.999, 0.9083, 0.95, 0.271, 0.973], atol=1e-3)
    np.testing.assert_allclose(v.ignorance, [0.001, 0.0092, 0.05, 0.729, 0.027], atol=1e-3)
    np.testing.assert_allclose(v.conflict, [0, 0.670, 0, 0, 0], atol=2e-3)
    np.testing.assert_array_equal(v.n_obs, [3, 3, 1, 3, 3])


def test_only_sure_well_observed_unconflicted_voxels_pass():
    vm = _hand_built_map()
    rule = PseudoLabelRule(min_belief=0.6, max_ignorance=0.2, max_conflict=0.25, min_scans=3)
    _, v = vm.query(np.array([[x + 0.5, 0.5, 0.5] for x in range(5)]))
    np.testing.assert_array_equal(confident(v, rule), [True, False, False, False, True])
    # points inside voxels 0..4, two in voxel 4, and one where the map has nothing
    pts = np.array([[0.2, 0.2, 0.2], [1.5, 0.5, 0.5], [2.5, 0.1, 0.9], [3.7, 0.5, 0.5],
                    [4.1, 0.2, 0.3], [4.9, 0.9, 0.9], [9.5, 0.5, 0.5]])  # fmt: skip
    np.testing.assert_array_equal(pseudo_labels(vm, pts, rule), [0, -1, -1, -1, 2, 2, -1])
    # each condition on its own: one scan suffices -> voxel 2 passes; a high conflict bar -> voxel 1
    np.testing.assert_array_equal(
        confident(v, PseudoLabelRule(0.6, 0.2, 0.25, min_scans=1)), [True, False, True, False, True]
    )
    np.testing.assert_array_equal(
        confident(v, PseudoLabelRule(0.6, 0.2, max_conflict=0.7, min_scans=3)),
        [True, True, False, False, True],  # fmt: skip
    )


def test_a_round_of_self_training_raises_held_out_accuracy_on_a_street_it_never_saw(tmp_path):
    """The shipped range network (trained on ``drive-lidar``) maps the first 8 scans of a drive
    down ``synthetic://street-lidar``, another generator it never trained on (8 of its 10
    classes, matched by name). The labels its sure voxels give are more often right than the
    network itself, and one round of fine-tuning on them raises its accuracy on later scans of
    that street that no round trained on.

    Measured when this test was written, seed 21 (the first tried): 0.752 → 0.760 on scans
    10-13; seeds 22 and 23 gave 0.818 → 0.850 and 0.718 → 0.740 (docs/guide/lidar.md). On the
    drive generator it was trained on, a round keeps its accuracy (0.914 → 0.912) but does not
    raise it: there is little left for the map to correct."""
    from evmap.datasets import open_sequence
    from evmap.datasets.range_image import spherical_projection
    from evmap.perception.checkpoint import load_checkpoint
    from evmap.perception.perceiver import Perceiver
    from evmap.tools.config import DEFAULT_RANGE_CHECKPOINT
    from evmap.tools.self_train import SelfTrainConfig, self_train
    from evmap.tools.stages.fuse import label_lookup
    from evmap.tools.stages.fuse import mapped as _mapped

    street = open_sequence("synthetic://street-lidar?seed=21&n_frames=14")
    rec = "synthetic://street-lidar?seed=21&n_frames=8"  # its scans 0-7
    start = load_checkpoint(DEFAULT_RANGE_CHECKPOINT)
    lut = label_lookup(tuple(street.class_names), tuple(start.class_names))
    assert lut is not None and (lut[1:] >= 0).all()  # every street class is one of the network's

    def accuracy(ck, frames):
        c = load_checkpoint(ck)
        perc = Perceiver(c.segmenter, None, "none", c.temperature)
        right = total = 0
        for i in frames:
            f = street[i]
            obs = perc.perceive(f, spherical_projection(f.points, width=2048))
            y = _mapped(lut, f.labels)
            right += int((obs.labels[y >= 0] == y[y >= 0]).sum())
            total += int((y >= 0).sum())
        return right / total

    cfg = SelfTrainConfig(recording=rec, checkpoint=str(DEFAULT_RANGE_CHECKPOINT), rounds=1, epochs=3, n_synthetic=4)  # fmt: skip
    res = self_train(cfg, tmp_path / "st.pt")
    rnd = res["rounds"][0]
    assert 0.3 < rnd["points_labelled"] < 1 and rnd["confident_voxels"] > 1000
    # the pseudo-labels against the truth the recording has (self-training never trains on it)
    assert rnd["pseudo_label_accuracy"] > accuracy(DEFAULT_RANGE_CHECKPOINT, range(8)) + 0.02
    # scans 10-13: 2 m and more past the last scan self-training saw
    before = accuracy(DEFAULT_RANGE_CHECKPOINT, range(10, 14))
    after = accuracy(tmp_path / "st.pt", range(10, 14))
    assert after > before, (before, after)
