"""Known-answer and reference tests for evmap.mapping.ds."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch
from evmap.mapping import ds

# Reference: Dempster's rule over the full power set ------------------------------------------


def _powerset_combine(m1: np.ndarray, m2: np.ndarray) -> tuple[np.ndarray, float]:
    """Dempster over all subsets of Θ (bitmasks) for singleton+Θ BPAs (K+1,), K <= 4."""
    k = m1.size - 1
    theta = (1 << k) - 1

    def as_sets(m):
        d = {1 << i: m[i] for i in range(k)}
        d[theta] = d.get(theta, 0.0) + m[k]
        return d

    out: dict[int, float] = {}
    for (a, ma), (b, mb) in itertools.product(as_sets(m1).items(), as_sets(m2).items()):
        out[a & b] = out.get(a & b, 0.0) + ma * mb
    conflict = out.pop(0, 0.0)
    z = sum(out.values())
    res = np.zeros(k + 1)
    for s, v in out.items():
        if s == theta:
            res[k] += v / z
        else:  # intersections of singletons and Θ are singletons
            assert bin(s).count("1") == 1
            res[s.bit_length() - 1] += v / z
    return res, conflict


def _random_bpa(rng, k, n, dogmatic=False):
    m = rng.dirichlet(np.ones(k + 1), size=n)
    if dogmatic:  # near-dogmatic: almost no ignorance
        m[:, k] *= 1e-9
        m /= m.sum(axis=1, keepdims=True)
    return m


@pytest.mark.parametrize("k", [2, 3, 4])  # for K = 1 the singleton is Θ itself
@pytest.mark.parametrize("dogmatic", [False, True])
def test_dempster_matches_powerset_reference(k, dogmatic):
    rng = np.random.default_rng(k)
    m1, m2 = _random_bpa(rng, k, 50, dogmatic), _random_bpa(rng, k, 50, dogmatic)
    m12, c = ds.dempster_combine(m1, m2)
    for i in range(50):
        ref, ref_c = _powerset_combine(m1[i], m2[i])
        np.testing.assert_allclose(m12[i], ref, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(c[i], ref_c, rtol=1e-10, atol=1e-12)


def test_dempster_hand_computed():
    # K=2: m1 = (0.6, 0.2, u=0.2), m2 = (0.3, 0.5, u=0.2)
    m12, c = ds.dempster_combine(np.array([0.6, 0.2, 0.2]), np.array([0.3, 0.5, 0.2]))
    # C = 0.6*0.5 + 0.2*0.3 = 0.36; numerators: 0.18+0.12+0.06=0.36, 0.10+0.04+0.10=0.24, 0.04
    np.testing.assert_allclose(c, 0.36)
    np.testing.assert_allclose(m12, np.array([0.36, 0.24, 0.04]) / 0.64)


def test_dempster_total_conflict_is_vacuous():
    m12, c = ds.dempster_combine(np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0]))
    np.testing.assert_array_equal(m12, [0.0, 0.0, 1.0])
    assert c == 1.0


def test_dempster_vacuous_is_neutral():
    m = np.array([0.5, 0.3, 0.1, 0.1])
    m12, c = ds.dempster_combine(m, np.array([0.0, 0.0, 0.0, 1.0]))
    np.testing.assert_allclose(m12, m)
    assert c == 0.0


def test_evidence_to_bpa_and_probability_known_values():
    e = np.array([4.0, 1.0, 0.0])  # S = 5 + 3 = 8
    np.testing.assert_allclose(ds.evidence_to_bpa(e), [0.5, 0.125, 0.0, 0.375])
    np.testing.assert_allclose(ds.expected_probability(e), [5 / 8, 2 / 8, 1 / 8])
    # p_k = b_k + u/K  (paper eq. 5 / 12)
    np.testing.assert_allclose(ds.bpa_to_probability(ds.evidence_to_bpa(e)), [5 / 8, 2 / 8, 1 / 8])
    np.testing.assert_allclose(ds.bpa_to_evidence(ds.evidence_to_bpa(e)), e)


@pytest.mark.parametrize(
    "bad", [np.array([1.0, -0.5]), np.array([1.0, np.nan]), np.array([np.inf, 1])]
)
def test_evidence_rejects_bad_values(bad):
    with pytest.raises(ValueError, match="evidence"):
        ds.evidence_to_bpa(bad)


# Discounting ---------------------------------------------------------------------------------


def _rand_evidence(rng, shape=(200,), k=5):
    return rng.gamma(1.5, 3.0, size=shape + (k,))


@pytest.mark.parametrize("mode", ["scale", "shafer", "linear"])
def test_discount_alpha_one_is_identity_and_zero_is_ignorance(mode):
    rng = np.random.default_rng(0)
    e = _rand_evidence(rng)
    np.testing.assert_allclose(ds.discount(e, np.ones(200), mode), e, rtol=1e-12)
    m0 = ds.evidence_to_bpa(ds.discount(e, np.zeros(200), mode))
    if mode == "linear":  # ê = 1 for every class: uniform expected probability, not total ignorance
        np.testing.assert_allclose(
            ds.expected_probability(ds.discount(e, np.zeros(200), mode)), 0.2
        )
        np.testing.assert_allclose(m0[:, -1], 5 / 10)
    else:
        np.testing.assert_allclose(m0[:, -1], 1.0)
        np.testing.assert_allclose(m0[:, :-1], 0.0, atol=1e-12)


@pytest.mark.parametrize("mode", ["scale", "shafer"])
def test_discount_preserves_argmax_and_ratios(mode):
    rng = np.random.default_rng(1)
    e = _rand_evidence(rng)
    alpha = rng.uniform(0.01, 1.0, 200)
    e_hat = ds.discount(e, alpha, mode)
    np.testing.assert_array_equal(e_hat.argmax(-1), e.argmax(-1))
    np.testing.assert_allclose(e_hat / e_hat.sum(-1, keepdims=True), e / e.sum(-1, keepdims=True))
    assert (ds.evidence_to_bpa(e_hat)[:, -1] >= ds.evidence_to_bpa(e)[:, -1] - 1e-12).all()


def test_linear_changes_ratios():
    e = np.array([[6.0, 2.0, 1.0]])
    e_hat = ds.discount(e, np.array([0.5]), "linear")
    np.testing.assert_allclose(e_hat, [[3.5, 1.5, 1.0]])
    assert not np.allclose(e_hat / e_hat.sum(), e / e.sum())


def test_scale_and_shafer_differ_and_match_formulas():
    e = np.array([6.0, 2.0])  # S = 10, b = (0.6, 0.2), u = 0.2
    # scale, α=0.5: ê = (3, 1), S = 6 -> (0.5, 1/6, 1/3)
    np.testing.assert_allclose(
        ds.evidence_to_bpa(ds.discount(e, 0.5, "scale")), [0.5, 1 / 6, 1 / 3]
    )
    # shafer, α=0.5: (0.3, 0.1, 1 - 0.5*0.8 = 0.6)
    m = ds.discount(ds.evidence_to_bpa(e), 0.5, "shafer", kind="bpa")
    np.testing.assert_allclose(m, [0.3, 0.1, 0.6])
    np.testing.assert_allclose(ds.evidence_to_bpa(ds.discount(e, 0.5, "shafer")), [0.3, 0.1, 0.6])


def test_discount_on_bpa_equals_discount_on_evidence():
    rng = np.random.default_rng(2)
    e = _rand_evidence(rng)
    alpha = rng.uniform(0, 1, 200)
    for mode in ("scale", "shafer", "linear"):
        via_e = ds.evidence_to_bpa(ds.discount(e, alpha, mode))
        via_m = ds.discount(ds.evidence_to_bpa(e), alpha, mode, kind="bpa")
        np.testing.assert_allclose(via_m, via_e, rtol=1e-9, atol=1e-12)


def test_global_mask_none_modes():
    rng = np.random.default_rng(3)
    e = _rand_evidence(rng, (4, 6))
    np.testing.assert_array_equal(ds.discount(e, None, "none"), e)
    np.testing.assert_allclose(ds.discount(e, 0.5, "global"), 0.5 * e)
    mask = rng.uniform(size=(4, 6)) < 0.3
    out = ds.discount(e, None, "mask", noise_mask=mask)
    np.testing.assert_allclose(out[mask], 0.1 * e[mask])
    np.testing.assert_allclose(out[~mask], 0.9 * e[~mask])
    out = ds.discount(e, None, "mask", noise_mask=mask, formula="linear", alpha_noisy=0.0)
    np.testing.assert_allclose(out[mask], 1.0)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"alpha": np.array([1.5]), "mode": "scale"}, "alpha"),
        ({"alpha": np.array([np.nan]), "mode": "scale"}, "alpha"),
        ({"alpha": np.array([0.5]), "mode": "bogus"}, "mode"),
        ({"alpha": None, "mode": "mask"}, "noise_mask"),
        ({"alpha": None, "mode": "scale"}, "alpha"),
    ],
)
def test_discount_rejects_bad_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        ds.discount(np.array([[1.0, 2.0]]), **kwargs)


# The additive form ----------------------------------------------------------------------------


def _sequential(ms):
    acc, log_nc = ms[0], 0.0
    for m in ms[1:]:
        acc, c = ds.dempster_combine(acc, m)
        log_nc += np.log1p(-c)
    return acc, log_nc


@pytest.mark.parametrize("k", [2, 4, 10])
def test_additive_fusion_equals_sequential_dempster_any_order(k):
    rng = np.random.default_rng(k)
    # 200 sources, moderately informative, on one "voxel"; beliefs drawn around a true class
    ms = ds.evidence_to_bpa(rng.gamma(0.6, 0.7, size=(200, k)))
    a = ds.to_additive(ms).sum(axis=0)
    log_u = ds.log_ignorance(ms).sum()
    for seed in range(3):
        perm = np.random.default_rng(seed).permutation(200)
        ref, ref_log_nc = _sequential(ms[perm])
        np.testing.assert_allclose(ds.from_additive(a), ref, rtol=1e-9, atol=1e-12)
        mean, total = ds.fused_conflict(a, log_u, 200)
        np.testing.assert_allclose(ds.log_nonconflict(a, log_u), ref_log_nc, rtol=1e-9)
        np.testing.assert_allclose(total, -np.expm1(ref_log_nc), rtol=1e-9)
        np.testing.assert_allclose(mean, -np.expm1(ref_log_nc / 199), rtol=1e-9)


def test_additive_fusion_float32():
    rng = np.random.default_rng(7)
    ms = ds.evidence_to_bpa(rng.gamma(0.6, 0.7, size=(200, 4)))
    ref, _ = _sequential(ms)
    a32 = ds.to_additive(ms.astype(np.float32)).sum(axis=0, dtype=np.float32)
    assert a32.dtype == np.float32
    np.testing.assert_allclose(ds.from_additive(a32), ref, rtol=1e-5, atol=1e-5)


def test_additive_merge_of_two_halves():
    rng = np.random.default_rng(8)
    ms = ds.evidence_to_bpa(rng.gamma(0.6, 0.7, size=(50, 3)))
    whole = ds.to_additive(ms).sum(0)
    halves = ds.to_additive(ms[:20]).sum(0) + ds.to_additive(ms[20:]).sum(0)
    np.testing.assert_allclose(ds.from_additive(halves), ds.from_additive(whole), rtol=1e-12)


def test_additive_stays_finite_after_1e5_confident_sources_float32():
    k = 10
    e = np.zeros((100_000, k), dtype=np.float32)
    e[:, 3] = 500.0  # confident: u = 10/510
    e[::10, 5] = 400.0  # a conflicting minority
    m = ds.evidence_to_bpa(e)
    a = ds.to_additive(m).sum(axis=0, dtype=np.float32)
    log_u = ds.log_ignorance(m).sum(dtype=np.float32)
    assert a.max() > 1e5  # far beyond exp() range of float32
    dec = ds.from_additive(a)
    assert dec.dtype == np.float32 and np.isfinite(dec).all()
    assert dec.argmax() == 3 and dec[3] == pytest.approx(1.0)
    mean, total = ds.fused_conflict(a, log_u, np.float32(100_000))
    assert (
        np.isfinite(mean) and np.isfinite(total) and 0 <= mean <= 1 and total == pytest.approx(1.0)
    )


def test_dogmatic_source_is_clamped():
    m = np.array([1.0, 0.0, 0.0])  # u = 0: no additive form without clamping
    assert (
        ds.EPS_U == 1e-6
    )  # the documented clamp (module docstring: a_k <= log(1 + 1/EPS_U) ≈ 13.8)
    a = ds.to_additive(m)
    np.testing.assert_allclose(a, [np.log1p(1e6), 0.0])
    assert 13.81 < a[0] < 13.82
    dec = ds.from_additive(a)
    np.testing.assert_allclose(dec, [1 / (1 + 1e-6), 0.0, 1e-6 / (1 + 1e-6)])
    np.testing.assert_allclose(ds.log_ignorance(m), np.log(1e-6 / (1 + 1e-6)))


def test_fused_conflict_single_and_agreeing_sources():
    m = np.array([[0.7, 0.1, 0.2]])
    mean, total = ds.fused_conflict(ds.to_additive(m).sum(0), ds.log_ignorance(m).sum(), 1)
    assert mean == 0.0 and total == 0.0
    # two identical sources: C = 0.7*0.1 + 0.1*0.7 = 0.14
    m2 = np.repeat(m, 2, axis=0)
    mean, total = ds.fused_conflict(ds.to_additive(m2).sum(0), ds.log_ignorance(m2).sum(), 2)
    np.testing.assert_allclose([mean, total], [0.14, 0.14])


def test_pairwise_conflict_known_values():
    b1 = np.array([0.6, 0.2])
    b2 = np.array([0.3, 0.5])
    np.testing.assert_allclose(ds.pairwise_conflict(b1, b2), 0.36)
    np.testing.assert_allclose(ds.pairwise_conflict(np.array([1.0, 0]), np.array([1.0, 0])), 0.0)
    np.testing.assert_allclose(ds.pairwise_conflict(np.array([1.0, 0]), np.array([0, 1.0])), 1.0)
    # brute force over i != j
    rng = np.random.default_rng(4)
    b1, b2 = rng.dirichlet(np.ones(6), 20)[:, :5], rng.dirichlet(np.ones(6), 20)[:, :5]
    brute = np.array(
        [sum(x[i] * y[j] for i in range(5) for j in range(5) if i != j) for x, y in zip(b1, b2)]
    )
    np.testing.assert_allclose(ds.pairwise_conflict(b1, b2), brute)


# numpy and torch agree; torch paths are differentiable -----------------------------------------


def test_torch_and_numpy_agree(backend):
    to, back = backend
    rng = np.random.default_rng(5)
    e = _rand_evidence(rng, (7, 9), k=4)
    alpha = rng.uniform(0, 1, (7, 9))
    m1, m2 = ds.evidence_to_bpa(e[0]), ds.evidence_to_bpa(e[1])
    ref = {
        "bpa": ds.evidence_to_bpa(e),
        "p": ds.expected_probability(e),
        "scale": ds.discount(e, alpha, "scale"),
        "shafer": ds.discount(ds.evidence_to_bpa(e), alpha, "shafer", kind="bpa"),
        "linear": ds.discount(e, alpha, "linear"),
        "dempster": ds.dempster_combine(m1, m2)[0],
        "conflict": ds.dempster_combine(m1, m2)[1],
        "additive": ds.from_additive(ds.to_additive(ds.evidence_to_bpa(e)).sum(0)),
    }
    got = {
        "bpa": ds.evidence_to_bpa(to(e)),
        "p": ds.expected_probability(to(e)),
        "scale": ds.discount(to(e), to(alpha), "scale"),
        "shafer": ds.discount(ds.evidence_to_bpa(to(e)), to(alpha), "shafer", kind="bpa"),
        "linear": ds.discount(to(e), to(alpha), "linear"),
        "dempster": ds.dempster_combine(to(m1), to(m2))[0],
        "conflict": ds.dempster_combine(to(m1), to(m2))[1],
        "additive": ds.from_additive(ds.to_additive(ds.evidence_to_bpa(to(e))).sum(0)),
    }
    for key in ref:
        np.testing.assert_allclose(back(got[key]), ref[key], rtol=1e-12, atol=1e-14, err_msg=key)


def test_gradients_flow_through_scale_discount_and_conflict():
    e = torch.tensor([[4.0, 1.0, 0.5], [0.5, 3.0, 1.0]], dtype=torch.float64)
    alpha = torch.tensor([0.8, 0.6], dtype=torch.float64, requires_grad=True)
    m = ds.evidence_to_bpa(ds.discount(e, alpha, "scale"))
    k = ds.pairwise_conflict(m[0, :3], m[1, :3])
    k.backward()
    assert alpha.grad is not None and torch.isfinite(alpha.grad).all()
    # Lower trust in either frame lowers the conflict: dK/dα > 0 for both
    assert (alpha.grad > 0).all()
    # Check the gradient numerically
    assert torch.autograd.gradcheck(
        lambda a: ds.pairwise_conflict(
            ds.evidence_to_bpa(ds.discount(e, a, "scale"))[0, :3],
            ds.evidence_to_bpa(ds.discount(e, a, "scale"))[1, :3],
        ),
        (alpha.detach().clone().requires_grad_(),),
    )


def test_dempster_encoding_equals_the_ds_definitions():
    """The in-place encoding of ``fusion.encode`` is ``[to_additive, log_ignorance]`` exactly."""
    from evmap.mapping import fusion

    rng = np.random.default_rng(7)
    m = ds.evidence_to_bpa(rng.gamma(0.5, 4.0, (500, 6))).astype(np.float32)
    m[:5, -1] = 0.0  # dogmatic rows take the clamp
    m[5:10, 0] = -1e-6  # tiny negative masses from rounding are clamped at 0
    got = fusion.encode("dempster", m)
    np.testing.assert_allclose(got[:, :-1], ds.to_additive(m), rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(got[:, -1], ds.log_ignorance(m), rtol=1e-6, atol=1e-6)


def test_global_discount_needs_one_scalar_alpha_and_combination_needs_one_k():
    with pytest.raises(ValueError, match="needs one scalar alpha"):
        ds.discount(np.ones((2, 3)), np.array([0.5, 0.5]), "global")
    np.testing.assert_allclose(
        ds.discount(np.ones((2, 3)), np.float64(0.5), "global"), np.full((2, 3), 0.5)
    )
    with pytest.raises(ValueError, match=r"disagree on K\+1: 4 vs 3"):
        ds.dempster_combine(np.array([0.2, 0.3, 0.1, 0.4]), np.array([0.5, 0.2, 0.3]))


def test_empty_inputs_validate_and_convert(backend):
    to, back = backend
    e = to(np.zeros((0, 3)))
    assert back(ds.evidence_to_bpa(e)).shape == (0, 4)
    assert back(ds.discount(e, to(np.zeros(0)), "scale")).shape == (0, 3)


def test_mask_discount_with_a_numpy_mask_on_torch_evidence_and_validation_by_default():
    import torch

    e = torch.tensor([[2.0, 4.0], [2.0, 4.0]])
    out = ds.discount(
        e, None, "mask", noise_mask=np.array([True, False]), alpha_noisy=0.25, alpha_clean=1.0
    )
    assert isinstance(out, torch.Tensor)
    np.testing.assert_allclose(out.numpy(), [[0.5, 1.0], [2.0, 4.0]])
    with pytest.raises(ValueError, match=">= 0"):
        ds.expected_probability(np.array([1.0, -0.5]))
