"""The cautious rule (``fusion="cautious"``) against Denœux's normalised cautious rule computed over
the full power set for K = 3: canonical weights from the commonality function, the per-focal-set
minimum, the conjunctive combination of the simple support functions, normalised. And what makes it
a map's rule: idempotent, order-free, merged exactly, Dempster's conflict kept."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from evmap.mapping import fusion
from evmap.mapping.voxel_map import VoxelMap

K = 3
SUBSETS = [frozenset(c) for r in range(K + 1) for c in itertools.combinations(range(K), r)]
THETA = frozenset(range(K))


def to_power_set(m):
    """A singleton + Θ BPA ``(K+1,)`` as a dict over subsets."""
    out = {A: 0.0 for A in SUBSETS}
    for k in range(K):
        out[frozenset([k])] = float(m[k])
    out[THETA] += float(m[K])
    return out


def commonality(m):
    return {A: sum(v for B, v in m.items() if A <= B) for A in SUBSETS}


def canonical_weights(m):
    """Denœux's canonical conjunctive weights w(A) for every A ⊊ Θ (non-dogmatic m)."""
    q = commonality(m)
    return {A: np.exp(-sum((-1) ** (len(B) - len(A)) * np.log(q[B]) for B in SUBSETS if A <= B))
            for A in SUBSETS if A != THETA}  # fmt: skip


def conjunctive(m1, m2):
    out = {A: 0.0 for A in SUBSETS}
    for A, a in m1.items():
        for B, b in m2.items():
            out[A & B] += a * b
    return out


def from_weights(w):
    """The normalised conjunctive combination of the simple support functions A^{w(A)}."""
    m = {A: 0.0 for A in SUBSETS}
    m[THETA] = 1.0
    for A, wa in w.items():
        if A == frozenset():
            continue
        simple = {B: 0.0 for B in SUBSETS}
        simple[A] += 1 - wa
        simple[THETA] += wa
        m = conjunctive(m, simple)
    z = 1 - m[frozenset()]
    return {A: v / z for A, v in m.items() if A}


def cautious_reference(bpas):
    ws = [canonical_weights(to_power_set(m)) for m in bpas]
    w = {A: min(wi[A] for wi in ws) for A in ws[0]}
    return from_weights(w)


def dempster_reference(bpas):
    m = to_power_set(bpas[0])
    for other in bpas[1:]:
        m = conjunctive(m, to_power_set(other))
    z = 1 - m[frozenset()]
    return {A: v / z for A, v in m.items() if A}


def fused(bpas, rule):
    vm = VoxelMap(0.1, K, rule)
    for m in bpas:
        vm.integrate(np.array([[0.05, 0.05, 0.05]]), np.asarray(m, np.float32)[None])
    return vm.decode()


BPAS = [np.array([0.5, 0.1, 0.0, 0.4]), np.array([0.2, 0.6, 0.05, 0.15]), np.array([0.0, 0.3, 0.3, 0.4])]


def test_canonical_weights_of_a_singleton_bpa_are_u_over_m_plus_u():
    m = BPAS[1]
    w = canonical_weights(to_power_set(m))
    for k in range(K):
        assert w[frozenset([k])] == pytest.approx(m[K] / (m[k] + m[K]))
    # the weights of the other subsets are 1 (no support), bar the empty set's internal conflict
    assert all(w[A] == pytest.approx(1.0) for A in SUBSETS if len(A) == 2)


@pytest.mark.parametrize("n", [2, 3])
def test_cautious_matches_the_power_set_reference(n):
    bpas = BPAS[:n]
    ref = cautious_reference(bpas)
    v = fused(bpas, "cautious")
    np.testing.assert_allclose(v.masses[0], [ref[frozenset([k])] for k in range(K)], atol=2e-6)
    assert v.ignorance[0] == pytest.approx(ref[THETA], abs=2e-6)
    # only singletons and Θ carry mass: the rule stays inside evmap's BPAs
    assert sum(val for A, val in ref.items() if 1 < len(A) < K) == pytest.approx(0.0, abs=1e-12)


def test_cautious_is_idempotent_and_dempster_is_not():
    same = [BPAS[0]] * 30
    v = fused(same, "cautious")
    np.testing.assert_allclose(v.masses[0], BPAS[0][:K], atol=2e-6)
    assert v.ignorance[0] == pytest.approx(BPAS[0][K], abs=2e-6)
    d = fused(same, "dempster")
    assert d.belief[0] > 0.999  # thirty copies of one view: Dempster becomes certain


def test_cautious_keeps_dempsters_conflict():
    c, d = fused(BPAS, "cautious"), fused(BPAS, "dempster")
    np.testing.assert_allclose(c.conflict, d.conflict, atol=1e-6)
    np.testing.assert_allclose(c.total_conflict, d.total_conflict, atol=1e-6)
    # and Dempster's masses are the power-set Dempster's (the reference above is right too)
    ref = dempster_reference(BPAS)
    np.testing.assert_allclose(d.masses[0], [ref[frozenset([k])] for k in range(K)], atol=2e-6)


def test_cautious_is_order_free_and_merges_exactly():
    rng = np.random.default_rng(3)
    pts = rng.uniform(0, 1, (400, 3))
    frames = []
    for _ in range(6):
        m = rng.dirichlet(np.ones(K + 1), 400).astype(np.float32)
        m[:, K] = np.maximum(m[:, K], 0.05)
        frames.append(m / m.sum(1, keepdims=True))
    whole = VoxelMap(0.25, K, "cautious")
    for m in frames:
        whole.integrate(pts, m)
    a, b = VoxelMap(0.25, K, "cautious"), VoxelMap(0.25, K, "cautious")
    for m in frames[::-1][:3]:
        a.integrate(pts, m)
    for m in frames[::-1][3:]:
        b.integrate(pts, m)
    a.merge(b)
    va, vw = a.decode(), whole.decode()
    np.testing.assert_array_equal(va.keys, vw.keys)
    np.testing.assert_array_equal(va.n_obs, vw.n_obs)
    np.testing.assert_allclose(va.masses, vw.masses, atol=1e-6)
    np.testing.assert_allclose(va.conflict, vw.conflict, atol=1e-5)
    # a saved map reloads to the same state, and fusing it with itself changes no mass
    again = VoxelMap.from_arrays(whole.to_arrays())
    again.merge(whole)
    np.testing.assert_allclose(again.decode().masses, vw.masses, atol=1e-6)


def test_cautious_state_and_policy():
    assert fusion.state_dim("cautious", 5) == 11
    with pytest.raises(ValueError, match="frame_mean"):
        VoxelMap(0.1, K, "cautious", policy="per_point")
