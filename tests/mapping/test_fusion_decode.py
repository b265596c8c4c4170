"""Decoding of every rule's state with hand-computed values (the recursive and cumulative rules'
masses and conflict included), and the edge cases: no voxels, and the rule without an encoding."""

from __future__ import annotations

import numpy as np
import pytest
from evmap.mapping import fusion


def test_recursive_decode_known_answer():
    # state [m_1, m_2, u, Σ log(1 − C)] of two voxels fused 3 and 1 times
    log_nc = np.log(0.8) + np.log(0.5)
    s = np.array([[0.5, 0.2, 0.3, log_nc], [0.1, 0.6, 0.3, 0.0]], np.float32)
    d = fusion.decode("recursive", s, np.array([3, 1]))
    np.testing.assert_allclose(d.probs, [[0.65, 0.35], [0.25, 0.75]], atol=1e-6)
    np.testing.assert_allclose(d.masses, s[:, :2])
    np.testing.assert_allclose(d.ignorance, [0.3, 0.3])
    # mean conflict per fusion is geometric over the n − 1 = 2 fusions; 0 for one observation
    np.testing.assert_allclose(d.conflict, [1 - np.sqrt(0.4), 0.0], atol=1e-6)
    np.testing.assert_allclose(d.total_conflict, [0.6, 0.0], atol=1e-6)
    d2 = fusion.decode("recursive", s[:1], np.array([2]))
    np.testing.assert_allclose(d2.conflict, [0.6], atol=1e-6)


def test_cumulative_decode_masses_and_ignorance():
    s = np.array([[4.0, 2.0, 0.0]], np.float32)  # summed evidence
    d = fusion.decode("cumulative", s, np.array([2]))
    np.testing.assert_allclose(d.masses, [[4 / 9, 2 / 9, 0.0]], atol=1e-6)
    np.testing.assert_allclose(d.probs, [[5 / 9, 3 / 9, 1 / 9]], atol=1e-6)
    np.testing.assert_allclose(d.ignorance, [3 / 9], atol=1e-6)
    assert np.isnan(d.conflict).all()


@pytest.mark.parametrize(
    "rule, dim", [("dempster", 4), ("cumulative", 3), ("bayes", 3), ("vote", 3), ("recursive", 5)]
)
def test_decode_of_no_voxels(rule, dim):
    d = fusion.decode(rule, np.zeros((0, dim), np.float32), np.zeros(0, np.int32))
    assert d.probs.shape == (0, 3) and d.labels.shape == (0,) and d.belief.shape == (0,)


def test_the_recursive_rule_has_no_additive_encoding():
    with pytest.raises(ValueError, match="no additive encoding"):
        fusion.encode("recursive", np.array([[0.5, 0.25, 0.25]], np.float32))
