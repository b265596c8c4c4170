"""The recursive update of §3.5: its limits, and convergence on consistent evidence."""

from __future__ import annotations

import numpy as np
from evmap.mapping import ds
from evmap.mapping.recursive import convergence_curve, recursive_update


def test_recursive_update_limits():
    rng = np.random.default_rng(0)
    m, o = rng.dirichlet(np.ones(4), 10), rng.dirichlet(np.ones(4), 10)
    np.testing.assert_allclose(recursive_update(m, o, 0.0), ds.dempster_combine(m, o)[0])
    np.testing.assert_allclose(recursive_update(m, o, 1.0), m)
    half = recursive_update(m, o, 0.5)
    np.testing.assert_allclose(half, 0.5 * m + 0.5 * ds.dempster_combine(m, o)[0])
    np.testing.assert_allclose(half.sum(-1), 1.0)


def test_convergence_curve_decreases_and_fits_an_exponential():
    r = convergence_curve(n_voxels=500, steps=30, seed=1)
    err = np.asarray(r["error"])
    assert err[-1] < 0.2 * err[0]  # the state converges towards the true class
    assert r["gamma"] > 0
    fit = r["C"] * np.exp(-r["gamma"] * np.asarray(r["t"])) + r["floor"]
    assert np.abs(fit - err).max() < 0.1 * err[0]
