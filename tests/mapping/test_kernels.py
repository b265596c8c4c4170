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
