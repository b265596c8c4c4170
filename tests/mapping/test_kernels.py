"""The compiled grouping kernel against the numpy fallback, and its input checks."""

from __future__ import annotations

import numpy as np
import pytest
from evmap.mapping import ds, kernels


@pytest.mark.parametrize("n", [1, 5000, 150_001])  # 150k points takes the two-thread path
def test_numba_grouping_equals_numpy_fallback(n):
    rng = np.random.default_rng(n)
    pts = rng.uniform(-3, 3, (n, 3)).astype(np.float32)
    pts[: n // 2] = np.round(pts[: n // 2], 1)  # many points on voxel boundaries and shared voxels
    m = ds.evidence_to_bpa(rng.gamma(1.0, 2.0, (n, 5))).astype(np.float32)
    colors = rng.integers(0, 256, (n, 3), dtype=np.uint8)
    keys, sums, counts = kernels.FrameGrouper().group(pts, 0.1, [m, colors])
    ref_keys, ref_sums, ref_counts = kernels._group_numpy(pts, 0.1, [m, colors], True)
    order = np.argsort(keys)
    np.testing.assert_array_equal(keys[order], ref_keys)
    np.testing.assert_array_equal(counts[order], ref_counts)
    np.testing.assert_allclose(sums[0][order], ref_sums[0], rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(sums[1][order], ref_sums[1])


@pytest.mark.parametrize("n", [10, 200_000])
def test_kernel_rejects_bad_rows_and_points(n):
    g = kernels.FrameGrouper()
    pts = np.zeros((n, 3), np.float32)
    m = np.full((n, 3), 1 / 3, np.float32)
    bad = n - 3
    for row, match in (
        ([np.nan, 0.5, 0.5], "NaN"),
        ([1.5, -0.5, 0.0], r"\[0, 1\]"),
        ([0.5, 0.5, 0.5], "sum to 1"),
    ):
        mm = m.copy()
        mm[bad] = row
        with pytest.raises(ValueError, match=f"bpa row {bad}.*{match}"):
            g.group(pts, 0.05, [mm])
    p = pts.copy()
    p[bad, 1] = np.inf
    with pytest.raises(ValueError, match=f"point {bad} contains NaN"):
        g.group(p, 0.05, [m])
    p[bad, 1] = 1e7
    with pytest.raises(ValueError, match=f"point {bad} lies outside"):
        g.group(p, 0.05, [m])
    keys, _, counts = g.group(pts, 0.05, [m])  # the scratch table is clean after errors
    assert len(keys) == 1 and counts[0] == n


@pytest.mark.parametrize("k", [1, 2, 3, 4, 7, 8, 20])  # every row width, 3 = 16-byte rows included
def test_compiled_dempster_encoding_equals_fusion_encode(k):
    from evmap.mapping import fusion

    rng = np.random.default_rng(3)
    m = ds.evidence_to_bpa(rng.gamma(0.5, 4.0, (3000, k))).astype(np.float32)
    m[:4, -1] = 0.0  # dogmatic rows: u is clamped
    m[4:8, 0] = -1e-6  # rounding negatives are clamped at 0
    np.testing.assert_allclose(
        kernels.dempster_encode(m), fusion.encode("dempster", m), rtol=2e-6, atol=1e-7
    )


def test_map_without_numba_equals_the_compiled_map(monkeypatch):
    """The numpy fallback (sort + reduceat, np.insert index, fancy-index scatter) gives the same map."""
    from evmap.mapping import voxel_map

    rng = np.random.default_rng(11)
    frames = []
    for _ in range(4):
        n = 120_000  # the two-thread path
        pts = rng.uniform(-2, 2, (n, 3)).astype(np.float32)
        pts[: n // 2] = np.round(pts[: n // 2], 1)
        m = ds.evidence_to_bpa(rng.gamma(0.8, 2.0, (n, 5))).astype(np.float32)
        frames.append(
            (
                pts,
                m,
                rng.uniform(0, 1, n).astype(np.float32),
                rng.integers(0, 256, (n, 3), dtype=np.uint8),
            )
        )

    def build():
        vm = voxel_map.VoxelMap(0.1, 5, track_colors=True, track_alpha=True)
        for f in frames:
            vm.integrate(*f)
        return vm.decode()

    fast = build()
    monkeypatch.setattr(kernels, "HAVE_NUMBA", False)
    monkeypatch.setattr(voxel_map, "HAVE_NUMBA", False)
    slow = build()
    np.testing.assert_array_equal(fast.keys, slow.keys)
    np.testing.assert_array_equal(fast.n_obs, slow.n_obs)
    np.testing.assert_allclose(fast.masses, slow.masses, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(fast.conflict, slow.conflict, rtol=1e-3, atol=1e-5)
    np.testing.assert_allclose(fast.mean_alpha, slow.mean_alpha, rtol=1e-5, atol=1e-6)
    assert np.abs(fast.colors.astype(int) - slow.colors).max() <= 1


@pytest.mark.parametrize("compiled", [True, False])
def test_key_range_edges_on_every_axis(compiled):
    """Points just inside the key range are keyed; one just outside, on any axis and side, is
    named by its index (the compiled kernel checks in a branch-free pass, then finds the point)."""
    vs = 0.5
    lim = kernels.KEY_OFFSET * vs  # |coordinate| at which keys run out
    group = (
        kernels.FrameGrouper().group
        if compiled
        else (lambda p, v, c: kernels._group_numpy(p, v, c, True))
    )
    m = np.full((6, 3), 1 / 3, np.float32)
    inside = np.zeros((6, 3))
    inside[:, :] = [0.25, 0.25, 0.25]
    inside[1] = [-lim, -lim, -lim]  # the lowest voxel
    inside[2] = [lim - vs / 2, lim - vs / 2, lim - vs / 2]  # inside the highest voxel
    keys, _, counts = group(inside, vs, [m])
    assert len(keys) == 3 and counts.sum() == 6
    for axis in range(3):
        for value in (lim, lim + 3 * vs, -lim - vs / 2):
            p = inside.copy()
            p[4, axis] = value
            with pytest.raises(ValueError, match="point 4 lies outside"):
                group(p, vs, [m])
            # alone in its frame (no in-range point to send the chunk to the exact check)
            with pytest.raises(ValueError, match="point 0 lies outside"):
                group(p[4:5], vs, [m[4:5]])


def test_first_bad_row_is_named_when_several_chunks_hold_bad_rows():
    n = 3 * kernels._CHUNK + 7  # one thread, four chunks
    pts = np.zeros((n, 3), np.float32)
    m = np.full((n, 3), 1 / 3, np.float32)
    for bad in (10, kernels._CHUNK + 5, 3 * kernels._CHUNK + 1):
        m[bad] = [0.5, 0.5, 0.5]
    with pytest.raises(ValueError, match="bpa row 10: masses must sum to 1"):
        kernels.FrameGrouper().group(pts, 0.05, [m])
    m[10] = 1 / 3  # the next one is named once the first is fixed
    with pytest.raises(ValueError, match=f"bpa row {kernels._CHUNK + 5}:"):
        kernels.FrameGrouper().group(pts, 0.05, [m])


def _numpy_check(m):
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(kernels, "HAVE_NUMBA", False)
        kernels.check_bpa_rows(m)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_compiled_table_check_names_the_row_numpy_names(dtype):
    """The compiled table check (one pass) raises the message the numpy check raises, on tables
    with bad rows of every kind at random places (a NaN row is named before an earlier row
    that only misses 1, as in numpy's order), and passes the valid ones."""
    rng = np.random.default_rng(7)
    for trial in range(60):
        n, d = int(rng.integers(1, 5000)), int(rng.integers(2, 24))
        m = rng.dirichlet(np.ones(d), n).astype(dtype)
        for _ in range(int(rng.integers(0, 4))):
            i = int(rng.integers(n))
            kind = int(rng.integers(4))
            if kind == 0:
                m[i, int(rng.integers(d))] = np.nan
            elif kind == 1:
                m[i] *= 1.01  # misses 1
            elif kind == 2:
                m[i, 0], m[i, 1] = -0.2, m[i, 1] + 0.2  # sums to 1, a mass below 0
            else:
                m[i, 0] = np.inf
        if trial % 3 == 0:
            m = m[::2]  # a strided table
        try:
            _numpy_check(m)
            expected = None
        except ValueError as exc:
            expected = str(exc)
        if expected is None:
            kernels.check_bpa_rows(m)
        else:
            with pytest.raises(ValueError) as got:
                kernels.check_bpa_rows(m)
            assert str(got.value) == expected


def test_at_most_two_extra_blocks():
    pts = np.zeros((4, 3), np.float32)
    m = np.full((4, 3), 1 / 3, np.float32)
    extra = np.ones((4, 1), np.float32)
    keys, sums, _ = kernels.FrameGrouper().group(pts, 0.05, [m, extra, extra])
    assert len(sums) == 3 and sums[2][0, 0] == 4.0
    with pytest.raises(ValueError, match="at most two blocks besides the first"):
        kernels.FrameGrouper().group(pts, 0.05, [m, extra, extra, extra])


def _skewed_bpas(rng, n, k):
    """``n`` BPAs of ``k`` classes: Dirichlet rows of very different sharpness, with dogmatic
    (``m_Θ = 0``), vacuous, one-hot and tiny-mass rows among them."""
    m = rng.dirichlet(np.full(k + 1, 0.05), n).astype(np.float32)
    m[:5] = 0.0
    m[:5, -1] = 1.0  # vacuous
    m[5:10, -1] = 0.0  # dogmatic
    m[5:10] /= m[5:10].sum(1, keepdims=True)
    m[10:15] = 0.0
    m[10:15, 0] = 1.0  # one-hot
    m[15:20, :-1] = 1e-30
    m[15:20, -1] = 1.0 - k * 1e-30
    return m


@pytest.mark.parametrize("k", [1, 2, 3, 6, 20, 32])
def test_compiled_temper_equals_numpy_temper(k):
    """``kernels.temper_rows`` (powers as exp·log) gives ``map_trust.temper``'s rows (np.power)
    to float32 rounding, leaves the other rows as they were, and keeps α = 0 vacuous."""
    from evmap.perception.map_trust import temper

    if not kernels.HAVE_NUMBA:
        pytest.skip("numba is not installed")
    rng = np.random.default_rng(k)
    m = _skewed_bpas(rng, 60_000, k)
    rows = np.concatenate([np.arange(20), 20 + np.sort(rng.choice(59_980, 20_000, replace=False))])
    alpha = rng.uniform(0.0, 1.0, len(rows)).astype(np.float32)
    alpha[::7], alpha[1::7], alpha[2::7] = 0.0, 1.0, 1e-3
    out = m.copy()
    kernels.temper_rows(out, rows, alpha)
    # exp·log against np.power, both float32: up to ~30 ulps near 1 (3.04e-6 seen for k = 32 on
    # one machine's numba build)
    np.testing.assert_allclose(out[rows], temper(m[rows], alpha), atol=5e-6, rtol=0)
    untouched = np.ones(len(m), bool)
    untouched[rows] = False
    assert np.array_equal(out[untouched], m[untouched])
    vacuous = rows[alpha == 0.0]
    assert (out[vacuous, :-1] == 0.0).all() and (out[vacuous, -1] == 1.0).all()
    np.testing.assert_allclose(out[rows[alpha == 1.0]], m[rows[alpha == 1.0]], atol=3e-6)


def test_compiled_temper_and_argmax_refuse_rows_outside_the_table():
    if not kernels.HAVE_NUMBA:
        pytest.skip("numba is not installed")
    m = np.full((4, 3), 1 / 3, np.float32)
    for rows in (np.array([0, 4]), np.array([-1])):
        with pytest.raises(kernels.KernelInvariantError, match="index the table"):
            kernels.temper_rows(m.copy(), rows, np.full(len(rows), 0.5))
        with pytest.raises(kernels.KernelInvariantError, match="index the table"):
            kernels.rows_argmax(m, rows, 2)
    with pytest.raises(kernels.KernelInvariantError, match="index the table, one α each"):
        kernels.temper_rows(m.copy(), np.array([0, 1]), np.array([0.5]))


@pytest.mark.parametrize("cols", [1, 2, 7])
def test_rows_argmax_is_numpys_first_argmax(cols, path):
    rng = np.random.default_rng(cols)
    m = rng.integers(0, 3, (5000, 8)).astype(np.float32)  # many ties: the first column wins
    rows = rng.integers(0, 5000, 20_000)
    assert np.array_equal(kernels.rows_argmax(m, rows, cols), m[rows, :cols].argmax(1))


@pytest.mark.parametrize("k", [1, 3, 20])
def test_map_summary_equals_the_full_decode(k, path):
    """``VoxelMap.query_summary`` (compiled for Dempster) reads the label, its mass, the
    ignorance, the mean conflict and the counts the full decode gives, for voxels seen once,
    seen often with conflicting and with huge evidence, and keys the map does not hold."""
    from evmap.mapping.voxel_map import VoxelMap, voxel_keys

    rng = np.random.default_rng(k)
    vm = VoxelMap(voxel_size_m=0.1, num_classes=k)
    pts = rng.uniform(-2, 2, (4000, 3))
    for i in range(7):  # frames 0–2 see all the voxels, 3–5 a quarter of them, 6 new ones once
        n = 4000 if i < 3 else 1000
        e = rng.gamma(0.3, 30.0 if i == 5 else 3.0, (n, k))  # frame 5: near-dogmatic evidence
        frame = pts[:n] + (10.0 if i == 6 else 0.0)
        vm.integrate(frame, ds.evidence_to_bpa(e).astype(np.float32), np.ones(n, np.float32))
    keys = np.unique(np.concatenate([voxel_keys(pts + off, 0.1) for off in (0.0, 10.0, 50.0)]))
    found, full = vm.query_keys(keys)
    found2, s = vm.query_summary(keys)
    assert np.array_equal(found, found2) and 0 < found.sum() < len(keys)
    assert np.array_equal(s.labels, full.labels) and np.array_equal(s.n_obs, full.n_obs)
    assert (s.n_obs == 1).any() and (s.n_obs > 3).any()
    for name in ("belief", "ignorance", "conflict"):
        np.testing.assert_allclose(getattr(s, name), getattr(full, name), atol=5e-6, rtol=1e-5)
