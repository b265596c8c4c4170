"""VoxelMap: known answers, a slow Dempster reference, order independence, merge, persistence, PLY."""

from __future__ import annotations

import numpy as np
import pytest
from evmap.mapping import ds
from evmap.mapping.map_files import MapFileError
from evmap.mapping.voxel_map import VoxelMap, pack_keys, unpack_keys, voxel_keys

K = 4


def _frames(n_frames=6, n_points=400, seed=0, extent=0.5, k=K):
    """Random frames over a small region so that voxels are revisited."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n_frames):
        p = rng.uniform(0, extent, (n_points, 3))
        e = rng.gamma(0.8, 2.0, (n_points, k))
        alpha = rng.uniform(0, 1, n_points)
        m = ds.evidence_to_bpa(ds.discount(e, alpha))
        c = rng.integers(0, 256, (n_points, 3), dtype=np.uint8)
        out.append((p, m, alpha, c))
    return out


def _slow_reference(frames, voxel_size, policy="frame_mean"):
    """Fuse voxel by voxel with pairwise dempster_combine (float64)."""
    fused: dict[int, np.ndarray] = {}
    log_nc: dict[int, float] = {}
    n: dict[int, int] = {}
    for p, m, _, _ in frames:
        keys = voxel_keys(p, voxel_size)
        sources = []
        if policy == "frame_mean":
            for key in np.unique(keys):
                sources.append((key, m[keys == key].mean(axis=0)))
        else:
            sources = list(zip(keys, m))
        for key, src in sources:
            if key in fused:
                fused[key], c = ds.dempster_combine(fused[key], src)
                log_nc[key] += np.log1p(-c)
            else:
                fused[key], log_nc[key], n[key] = src, 0.0, 0
            n[key] += 1
    return fused, log_nc, n


@pytest.mark.parametrize("policy", ["frame_mean", "per_point"])
# K = 3: a float32 state row 16 bytes wide (numpy 2.4's SIMD bug)
@pytest.mark.parametrize("k", [3, K])
def test_matches_slow_pairwise_reference(policy, k):
    frames = _frames(n_frames=4, n_points=150, k=k)
    vm = VoxelMap(0.1, k, policy=policy)
    for p, m, _, _ in frames:
        vm.integrate(p, m)
    ref, ref_lnc, ref_n = _slow_reference(frames, 0.1, policy)
    v = vm.decode()
    assert len(v) == len(ref)
    for i, key in enumerate(v.keys):
        np.testing.assert_allclose(v.masses[i], ref[key][:k], rtol=2e-4, atol=1e-6)
        np.testing.assert_allclose(v.ignorance[i], ref[key][k], rtol=2e-4, atol=1e-6)
        assert v.n_obs[i] == ref_n[key]
        if ref_n[key] > 1:
            np.testing.assert_allclose(
                v.conflict[i], -np.expm1(ref_lnc[key] / (ref_n[key] - 1)), rtol=1e-3, atol=1e-5
            )
        else:
            assert v.conflict[i] == 0


def test_two_points_in_one_voxel_known_answer():
    vm = VoxelMap(1.0, 2, track_colors=True, track_alpha=True)
    p = np.array([[0.2, 0.2, 0.2], [0.7, 0.6, 0.9]])
    m = np.array([[0.6, 0.2, 0.2], [0.4, 0.2, 0.4]])
    vm.integrate(
        p, m, alpha=np.array([1.0, 0.5]), colors=np.array([[100, 0, 0], [200, 50, 0]], np.uint8)
    )
    v = vm.decode()
    assert len(v) == 1 and v.n_obs[0] == 1
    np.testing.assert_allclose(v.centers[0], [0.5, 0.5, 0.5])
    np.testing.assert_allclose(v.masses[0], [0.5, 0.2], rtol=1e-6)  # frame mean of the two BPAs
    np.testing.assert_allclose(v.ignorance[0], 0.3, rtol=1e-6)
    assert v.labels[0] == 0 and v.belief[0] == pytest.approx(0.5)
    np.testing.assert_array_equal(v.colors[0], [150, 25, 0])
    assert v.mean_alpha[0] == pytest.approx(0.75)
    # a second frame with the same BPA: Dempster of (0.5, 0.2, 0.3) with itself
    vm.integrate(p[:1], np.array([[0.5, 0.2, 0.3]]))
    ref, c = ds.dempster_combine(np.array([0.5, 0.2, 0.3]), np.array([0.5, 0.2, 0.3]))
    v = vm.decode()
    np.testing.assert_allclose(v.masses[0], ref[:2], rtol=1e-5)
    np.testing.assert_allclose(v.conflict[0], c, rtol=1e-5)
    assert v.n_obs[0] == 2


def test_fusion_order_independence():
    frames = _frames()
    a, b = VoxelMap(0.1, K), VoxelMap(0.1, K)
    for f in frames:
        a.integrate(*f[:2])
    for i in np.random.default_rng(1).permutation(len(frames)):
        b.integrate(*frames[i][:2])
    va, vb = a.decode(), b.decode()
    np.testing.assert_array_equal(va.keys, vb.keys)
    np.testing.assert_allclose(va.probs, vb.probs, atol=1e-5)
    np.testing.assert_allclose(va.conflict, vb.conflict, atol=1e-5)
    np.testing.assert_array_equal(va.n_obs, vb.n_obs)


def test_merge_of_two_half_maps_equals_joint_map():
    frames = _frames()
    joint, h1, h2 = (VoxelMap(0.1, K, track_alpha=True) for _ in range(3))
    for i, (p, m, a, _) in enumerate(frames):
        joint.integrate(p, m, alpha=a)
        (h1 if i % 2 else h2).integrate(p, m, alpha=a)
    h1.merge(h2)
    vj, vm = joint.decode(), h1.decode()
    np.testing.assert_array_equal(vj.keys, vm.keys)
    np.testing.assert_allclose(vm.masses, vj.masses, atol=1e-5)
    np.testing.assert_allclose(vm.conflict, vj.conflict, atol=1e-5)
    np.testing.assert_allclose(vm.mean_alpha, vj.mean_alpha, atol=1e-5)
    with pytest.raises(ValueError, match="cannot merge"):
        h1.merge(VoxelMap(0.2, K))
    # same K, other classes: their evidence means other things, so they are not summed
    other = VoxelMap(0.1, K, class_names=tuple(f"other_{k}" for k in range(K)))
    other.integrate(*frames[0][:2])
    before = h1.to_arrays()
    with pytest.raises(ValueError, match="differ in their class names"):
        h1.merge(other)
    np.testing.assert_array_equal(h1.to_arrays()["state"], before["state"])  # left as it was


def test_save_load_integrate_more_equals_uninterrupted(tmp_path):
    frames = _frames()
    whole = VoxelMap(0.1, K, class_names=("a", "b", "c", "d"), track_colors=True)
    part = VoxelMap(0.1, K, class_names=("a", "b", "c", "d"), track_colors=True)
    for i, (p, m, _, c) in enumerate(frames):
        whole.integrate(p, m, colors=c)
        if i < 3:
            part.integrate(p, m, colors=c)
    part.save(tmp_path / "map.npz")
    resumed = VoxelMap.load(tmp_path / "map.npz")
    assert resumed.class_names == ("a", "b", "c", "d") and resumed.n_integrations == 3
    for p, m, _, c in frames[3:]:
        resumed.integrate(p, m, colors=c)
    vw, vr = whole.decode(), resumed.decode()
    np.testing.assert_array_equal(vw.keys, vr.keys)
    np.testing.assert_array_equal(vw.n_obs, vr.n_obs)
    np.testing.assert_allclose(vr.masses, vw.masses, atol=1e-6)
    np.testing.assert_array_equal(vr.colors, vw.colors)


def test_corrupt_and_foreign_map_files(tmp_path):
    vm = VoxelMap(0.1, K)
    vm.integrate(*_frames(1)[0][:2])
    vm.save(tmp_path / "map.npz")
    raw = bytearray((tmp_path / "map.npz").read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    (tmp_path / "bad.npz").write_bytes(bytes(raw))
    with pytest.raises(MapFileError, match="bad.npz"):
        VoxelMap.load(tmp_path / "bad.npz")
    (tmp_path / "trunc.npz").write_bytes(bytes(raw[:100]))
    with pytest.raises(MapFileError, match="trunc.npz"):
        VoxelMap.load(tmp_path / "trunc.npz")
    with pytest.raises(MapFileError, match="not found"):
        VoxelMap.load(tmp_path / "none.npz")
    from evmap.mapping.map_files import save_npz

    arrays = vm.to_arrays()
    arrays["format_version"] = np.array(99)
    save_npz(tmp_path / "v99.npz", arrays)
    with pytest.raises(MapFileError, match="version 99"):
        VoxelMap.load(tmp_path / "v99.npz")


def test_ply_round_trip_keeps_every_field(tmp_path):
    import open3d as o3d

    vm = VoxelMap(0.1, K, track_colors=True)
    for p, m, _, c in _frames(3):
        vm.integrate(p, m, colors=c)
    n = vm.to_ply(tmp_path / "map.ply", with_probs=True)
    v = vm.decode()
    pc = o3d.t.io.read_point_cloud(str(tmp_path / "map.ply"))
    attrs = pc.point
    assert n == len(v) == len(attrs["positions"])
    np.testing.assert_allclose(attrs["positions"].numpy(), v.centers, atol=1e-6)
    np.testing.assert_array_equal(attrs["colors"].numpy(), v.colors)
    np.testing.assert_array_equal(attrs["label"].numpy().ravel(), v.labels)
    np.testing.assert_array_equal(attrs["n_obs"].numpy().ravel(), v.n_obs)
    for name, field in (
        ("belief", "belief"),
        ("ignorance", "ignorance"),
        ("conflict", "conflict"),
    ):
        np.testing.assert_allclose(attrs[name].numpy().ravel(), getattr(v, field), rtol=1e-7)
    for k in range(K):
        np.testing.assert_allclose(attrs[f"prob_{k}"].numpy().ravel(), v.probs[:, k], rtol=1e-7)


@pytest.mark.parametrize("rule", ["cumulative", "bayes", "vote"])
def test_other_rules_known_answers(rule):
    vm = VoxelMap(1.0, 2, fusion=rule)
    p = np.array([[0.5, 0.5, 0.5]])
    m1, m2 = np.array([[0.6, 0.2, 0.2]]), np.array([[0.1, 0.5, 0.4]])
    vm.integrate(p, m1)
    vm.integrate(p, m2)
    v = vm.decode()
    if rule == "cumulative":  # e = K m / u: (6, 2) + (0.5, 2.5) = (6.5, 4.5); S = 13
        np.testing.assert_allclose(v.probs[0], [7.5 / 13, 5.5 / 13], rtol=1e-6)
        np.testing.assert_allclose(v.ignorance[0], 2 / 13, rtol=1e-6)
    elif rule == "bayes":  # p = m + u/2: (0.7, 0.3) and (0.3, 0.7): product normalised = (0.5, 0.5)
        np.testing.assert_allclose(v.probs[0], [0.5, 0.5], rtol=1e-6)
        assert np.isnan(v.ignorance[0])
    else:  # one vote each
        np.testing.assert_allclose(v.probs[0], [0.5, 0.5])
    assert np.isnan(v.conflict[0]) and v.n_obs[0] == 2


def test_query_returns_voxels_under_points():
    vm = VoxelMap(0.5, 2)
    vm.integrate(
        np.array([[0.1, 0.1, 0.1], [1.2, 0.1, 0.1]]), np.array([[0.8, 0.1, 0.1], [0.1, 0.8, 0.1]])
    )
    found, v = vm.query(np.array([[0.4, 0.3, 0.2], [5.0, 5.0, 5.0], [1.4, 0.2, 0.4]]))
    np.testing.assert_array_equal(found, [True, False, True])
    np.testing.assert_array_equal(v.labels, [0, 1])


def test_keys_round_trip_and_range():
    ijk = np.array([[0, 0, 0], [-1, 2, -3], [(1 << 20) - 1, -(1 << 20), 5]])
    np.testing.assert_array_equal(unpack_keys(pack_keys(ijk)), ijk)
    with pytest.raises(ValueError, match="outside the voxel key range"):
        voxel_keys(np.array([[1e6, 0, 0]]), 0.05)


@pytest.mark.parametrize(
    "points, bpa, match",
    [
        (np.zeros((2, 2)), np.full((2, 3), 1 / 3), "points must be"),
        (np.zeros((2, 3)), np.full((2, 4), 0.25), "bpa must be"),
        (np.array([[np.nan, 0, 0]]), np.full((1, 3), 1 / 3), "NaN"),
        (np.zeros((1, 3)), np.array([[0.5, 0.5, 0.5]]), "sum to 1"),
        (np.zeros((1, 3)), np.array([[1.5, -0.5, 0.0]]), r"\[0, 1\]"),
    ],
)
def test_integrate_rejects_bad_input_and_fuses_nothing(points, bpa, match):
    vm = VoxelMap(0.1, 2)
    with pytest.raises(ValueError, match=match):
        vm.integrate(points, bpa)
    assert len(vm) == 0 and vm.n_integrations == 0


def test_memory_per_voxel():
    vm = VoxelMap(0.05, 20)
    p, m, _, _ = _frames(1, 5000, extent=2.0)[0]
    m = np.concatenate([m, np.zeros((len(m), 16))], 1)[:, [0, 1, 2, 3] + list(range(5, 21)) + [4]]
    vm.integrate(p, m)
    assert vm.nbytes / len(vm) == 4 * 21 + 16


def test_recursive_rule_follows_the_paper_update_frame_by_frame(tmp_path):
    """m ← α·m + (1 − α)·(m ⊕ o) from a vacuous start, per voxel and frame (paper §3.5)."""
    from evmap.mapping import ds
    from evmap.mapping.recursive import recursive_update

    rng = np.random.default_rng(4)
    k = 3
    pts = np.array([[0.01, 0.01, 0.01], [0.02, 0.03, 0.01], [1.01, 0.0, 0.0]], np.float32)
    frames = [(ds.evidence_to_bpa(rng.gamma(1.0, 3.0, (3, k))).astype(np.float32), rng.uniform(0.2, 0.8, 3))
              for _ in range(4)]  # fmt: skip
    vm = VoxelMap(0.1, k, fusion="recursive")
    ref = {0: np.r_[np.zeros(k), 1.0], 1: np.r_[np.zeros(k), 1.0]}
    log_nc = {0: 0.0, 1: 0.0}
    for t, (m, a) in enumerate(frames):
        vm.integrate(pts, m, a.astype(np.float32))
        groups = {0: [0, 1], 1: [2]}  # points 0 and 1 share a voxel: one source, their means
        for v, idx in groups.items():
            o, alpha = m[idx].astype(np.float64).mean(0), a[idx].mean()
            if t > 0:
                log_nc[v] += np.log1p(-ds.dempster_combine(ref[v], o)[1])
            ref[v] = recursive_update(ref[v], o, alpha)
    found, view = vm.query(pts[[0, 2]])
    assert found.all()
    for row, v in enumerate((0, 1)):
        np.testing.assert_allclose(view.masses[row], ref[v][:k], atol=1e-5)
        np.testing.assert_allclose(view.ignorance[row], ref[v][k], atol=1e-5)
        np.testing.assert_allclose(view.total_conflict[row], -np.expm1(log_nc[v]), atol=1e-5)
    # order-dependent, unlike the additive rules
    rev = VoxelMap(0.1, k, fusion="recursive")
    for m, a in frames[::-1]:
        rev.integrate(pts, m, a.astype(np.float32))
    assert not np.allclose(rev.decode().masses, vm.decode().masses, atol=1e-4)
    with pytest.raises(ValueError, match="cannot be merged"):
        vm.merge(rev)
    vm.save(tmp_path / "r.npz")
    back = VoxelMap.load(tmp_path / "r.npz")
    np.testing.assert_array_equal(back.decode().masses, vm.copy().decode().masses)
    with pytest.raises(ValueError, match="frame_mean"):
        VoxelMap(0.1, k, fusion="recursive", policy="per_point")


def test_labelled_by_travels_with_the_map(tmp_path):
    """Which network labelled a map: saved, loaded, copied and written in the PLY header; maps
    saved without it still load."""
    vm = VoxelMap(0.1, 2, labelled_by="ade20k  model.tflite\n")
    vm.integrate(np.zeros((1, 3)), np.array([[0.5, 0.25, 0.25]]))
    assert vm.labelled_by == "ade20k model.tflite"  # one line
    vm.save(tmp_path / "m.npz")
    assert VoxelMap.load(tmp_path / "m.npz").labelled_by == "ade20k model.tflite"
    assert vm.copy().labelled_by == "ade20k model.tflite"
    vm.to_ply(tmp_path / "m.ply")
    assert b"comment evmap labelled_by ade20k model.tflite\n" in (tmp_path / "m.ply").read_bytes()
    plain = VoxelMap(0.1, 2)
    plain.save(tmp_path / "p.npz")
    assert VoxelMap.load(tmp_path / "p.npz").labelled_by is None


# the recursive rule updates once per frame: frame_mean only
@pytest.mark.parametrize(
    ("fusion", "policy"), [("dempster", "frame_mean"), ("cumulative", "per_point")]
)
def test_runs_of_one_table_row_in_one_voxel_fuse_as_the_gathered_rows(fusion, policy):
    """Neighbouring pixels of one network cell in one voxel (the case the compiled kernel adds
    as count × row once): the same map as the gathered rows, to float32 rounding."""
    import evmap.mapping.kernels as kernels

    if not kernels.HAVE_NUMBA:
        pytest.skip("numba is not installed")
    rng = np.random.default_rng(11)
    k = 20
    h, w = 240, 320  # an image of pixels on a slanted plane; cells of 5×4 pixels
    v, u = np.mgrid[0:h, 0:w]
    pts = np.stack([u * 0.004, v * 0.004, 1.0 + 0.001 * u], -1).reshape(-1, 3).astype(np.float32)
    cells = ((v // 4) * (w // 5) + u // 5).reshape(-1)
    table = rng.dirichlet(np.ones(k + 1) * 0.3, cells.max() + 1).astype(np.float32)
    alpha = rng.uniform(0, 1, len(pts)).astype(np.float32)
    colors = rng.integers(0, 256, (len(pts), 3), dtype=np.uint8)
    a, b = (
        VoxelMap(0.05, k, fusion, policy, track_colors=True, track_alpha=True) for _ in range(2)
    )
    for _ in range(2):
        a.integrate(pts, table, alpha, colors, rows=cells)
        b.integrate(pts, table[cells], alpha, colors)
    runs = np.flatnonzero(np.diff(cells) == 0).size
    assert runs > len(pts) // 2  # most points continue a run
    ra, rb = a.to_arrays(), b.to_arrays()
    assert ra.keys() == rb.keys()
    for key in ra:
        if ra[key].dtype.kind in "fc":
            np.testing.assert_allclose(ra[key], rb[key], rtol=2e-6, atol=2e-6, err_msg=key)
        else:
            np.testing.assert_array_equal(ra[key], rb[key], err_msg=key)
    np.testing.assert_array_equal(a.decode().labels, b.decode().labels)


@pytest.mark.parametrize(
    ("fusion", "policy"),
    [("dempster", "frame_mean"), ("dempster", "per_point"), ("cumulative", "frame_mean"),
     ("cumulative", "per_point"), ("recursive", "frame_mean")],
)  # fmt: skip
def test_integrate_from_a_bpa_table_equals_the_gathered_rows(path, fusion, policy):
    """``integrate(points, table, rows=r)`` (one BPA per network cell) is ``integrate(points,
    table[r])`` to the bit — compiled (150k points: both threads) and on the numpy path."""
    compiled = path == "compiled"
    rng = np.random.default_rng(7)
    k = 5
    table = rng.dirichlet(np.ones(k + 1), 300).astype(np.float32)
    maps = [VoxelMap(0.1, k, fusion, policy, track_colors=True, track_alpha=True) for _ in range(2)]
    for _ in range(2):
        n = 150_000 if compiled else 20_000
        pts = rng.normal(0, 1.5, (n, 3)).astype(np.float32)
        rows = rng.integers(0, len(table), n)
        alpha = rng.uniform(0, 1, n).astype(np.float32)
        colors = rng.integers(0, 256, (n, 3), dtype=np.uint8)
        maps[0].integrate(pts, table, alpha, colors, rows=rows)
        maps[1].integrate(pts, table[rows], alpha, colors)
    a, b = maps[0].to_arrays(), maps[1].to_arrays()
    assert a.keys() == b.keys()
    for key in a:
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)
    with pytest.raises(ValueError, match=r"rows must lie in \[0, 300\)"):
        maps[0].integrate(pts[:2], table, rows=np.array([0, 300]))
    bad = table.copy()
    bad[3] = np.nan
    with pytest.raises(ValueError):
        maps[0].integrate(pts[:2], bad, rows=np.array([0, 3]))
    assert maps[0].n_integrations == 2


def test_ignorance_keeps_its_old_name_as_a_deprecated_alias():
    vm = VoxelMap(1.0, 2)
    vm.integrate(np.array([[0.5, 0.5, 0.5]]), np.array([[0.6, 0.1, 0.3]]))
    v = vm.decode()
    np.testing.assert_allclose(v.ignorance, [0.3], atol=1e-6)
    with pytest.warns(DeprecationWarning, match="MapView.ignorance"):
        np.testing.assert_array_equal(v.uncertainty, v.ignorance)
    from evmap.mapping.fusion import decode

    d = decode("dempster", vm._state[: len(vm)], vm._n_obs[: len(vm)])
    with pytest.warns(DeprecationWarning, match="Decoded.ignorance"):
        np.testing.assert_array_equal(d.uncertainty, d.ignorance)
    from evmap.perception.perceiver import Observation

    obs = Observation(np.array([[0.6, 0.1, 0.3]], np.float32), np.ones(1, np.float32), None, None)
    assert obs.ignorance.tolist() == [pytest.approx(0.3)]
    with pytest.warns(DeprecationWarning, match="Observation.ignorance"):
        np.testing.assert_array_equal(obs.uncertainty, obs.ignorance)


@pytest.mark.parametrize("n", [2_000, 120_000])  # one thread; two halves
def test_a_table_is_checked_where_points_take_it(path, n):
    """With rows (frame_mean), the rows the points take are checked while they are summed: a bad
    one fails the frame naming the first bad row they take (numpy's message, both paths, one
    thread or two), nothing is fused; a bad row no point takes is never read."""
    rng = np.random.default_rng(3)
    table = rng.dirichlet(np.ones(4), 50).astype(np.float32)
    pts = rng.normal(0, 2.0, (n, 3)).astype(np.float32)
    rows = rng.integers(0, 30, n)  # rows 30-49 are taken only as set here
    rows[-1] = 30  # only by the last point (of the frame, and of the second half)
    rows[n // 2 - 1] = 33  # only by the last point of the first half
    bad = table.copy()
    bad[45] = np.nan  # not taken: not read
    bad[30] = [0.5, 0.5, 0.5, 0.5]  # taken: sums to 2
    bad[33, :2] = [-0.3, table[33, 0] + table[33, 1] + 0.3]  # taken: a negative mass, sum 1
    m = VoxelMap(0.5, 3)
    with pytest.raises(ValueError, match=r"^bpa row 30: masses must sum to 1$"):
        m.integrate(pts, bad, rows=rows)
    bad[30] = table[30]
    with pytest.raises(ValueError, match=r"^bpa row 33: masses must lie in \[0, 1\]$"):
        m.integrate(pts, bad, rows=rows)
    assert len(m) == 0 and m.n_integrations == 0
    bad[33] = table[33]  # only row 45 (NaN) is left, and no point takes it
    m.integrate(pts, bad, rows=rows)
    ref = VoxelMap(0.5, 3)
    ref.integrate(pts, table[rows])
    np.testing.assert_allclose(m.decode().probs, ref.decode().probs, atol=1e-6)  # run-length sums


# --- behaviour pinned by hand-computed values (before the application layer moves) ---


@pytest.mark.parametrize("policy, expected", [("per_point", 0.625), ("frame_mean", 0.75)])
def test_mean_alpha_bookkeeping_of_several_points_in_one_voxel(policy, expected):
    """Frame 1 puts three points of α 0.2, 0.5, 0.8 in voxel A and one of α 0.4 in voxel B; frame 2
    one point of α 1.0 in A. per_point: every point is a source, A's mean α = (0.2 + 0.5 + 0.8 +
    1.0) / 4 = 0.625 over n_obs 4; frame_mean: one source per frame, (mean(0.2, 0.5, 0.8) + 1.0) / 2
    = 0.75 over n_obs 2. B holds 0.4 either way."""
    vmap = VoxelMap(1.0, 2, policy=policy, track_alpha=True)
    m = np.array([[0.5, 0.2, 0.3]] * 4)
    pts = np.array([[0.1, 0.1, 0.1], [0.5, 0.5, 0.5], [0.9, 0.2, 0.7], [1.5, 0.5, 0.5]])
    vmap.integrate(pts, m, alpha=np.array([0.2, 0.5, 0.8, 0.4]))
    vmap.integrate(pts[:1], m[:1], alpha=np.array([1.0]))
    view = vmap.decode()
    a, b = np.argsort(view.centers[:, 0])
    np.testing.assert_allclose(view.mean_alpha[[a, b]], [expected, 0.4], atol=1e-6)
    assert list(view.n_obs[[a, b]]) == ([4, 1] if policy == "per_point" else [2, 1])


def test_fused_conflict_of_strongly_conflicting_frames_hand_computed():
    """Three frames, one voxel: m1 = m3 = (a 0.9, Θ 0.1), m2 = (b 0.9, Θ 0.1). The pairwise
    conflict of m1 and m2 is 0.81 (> 0.5); whatever the order, the normalisers multiply to
    (1 − 0.81)·(10.9/19) = 0.109, so the total conflict is 0.891 and the mean per fusion
    1 − √0.109; the masses are a 9.9/10.9, b 0.9/10.9, Θ 0.1/10.9."""
    m_a, m_b = np.array([[0.9, 0.0, 0.1]]), np.array([[0.0, 0.9, 0.1]])
    p = np.array([[0.2, 0.2, 0.2]])
    two = VoxelMap(1.0, 2)
    two.integrate(p, m_a)
    two.integrate(p, m_b)
    np.testing.assert_allclose(two.decode().conflict, [0.81], atol=1e-5)
    for order in ([m_a, m_b, m_a], [m_a, m_a, m_b], [m_b, m_a, m_a]):
        vmap = VoxelMap(1.0, 2)
        for m in order:
            vmap.integrate(p, m)
        v = vmap.decode()
        np.testing.assert_allclose(v.total_conflict, [0.891], atol=1e-5)
        np.testing.assert_allclose(v.conflict, [1 - np.sqrt(0.109)], atol=1e-5)
        np.testing.assert_allclose(v.masses[0], [9.9 / 10.9, 0.9 / 10.9], atol=1e-5)
        np.testing.assert_allclose(v.ignorance, [0.1 / 10.9], atol=1e-5)


@pytest.mark.parametrize("policy", ["per_point", "frame_mean"])
def test_source_conflict_per_voxel_by_hand_saved_merged_and_in_the_ply(tmp_path, policy):
    """Frame 1 puts two points in voxel A with the networks' conflict 0.2 and 0.6 and one in B
    with 0.4; frame 2 one in A with 1.0. per_point: A's mean is (0.2 + 0.6 + 1.0) / 3 = 0.6 over
    n_obs 3; frame_mean: (mean(0.2, 0.6) + 1.0) / 2 = 0.7. B holds 0.4 either way."""
    m = np.array([[0.5, 0.2, 0.3]] * 3)
    pts = np.array([[0.1, 0.1, 0.1], [0.5, 0.5, 0.5], [1.5, 0.5, 0.5]])
    vmap = VoxelMap(1.0, 2, policy=policy, track_alpha=True, track_source_conflict=True)
    vmap.integrate(pts, m, alpha=np.ones(3), source_conflict=np.array([0.2, 0.6, 0.4]))
    vmap.integrate(pts[:1], m[:1], alpha=np.ones(1), source_conflict=np.array([1.0]))
    view = vmap.decode()
    a, b = np.argsort(view.centers[:, 0])
    want = 0.6 if policy == "per_point" else 0.7
    np.testing.assert_allclose(view.mean_source_conflict[[a, b]], [want, 0.4], atol=1e-6)
    vmap.save(tmp_path / "m.npz")
    again = VoxelMap.load(tmp_path / "m.npz").decode()
    np.testing.assert_array_equal(again.mean_source_conflict, view.mean_source_conflict)
    halves = [VoxelMap(1.0, 2, policy=policy, track_alpha=True, track_source_conflict=True) for _ in range(2)]
    halves[0].integrate(pts, m, alpha=np.ones(3), source_conflict=np.array([0.2, 0.6, 0.4]))
    halves[1].integrate(pts[:1], m[:1], alpha=np.ones(1), source_conflict=np.array([1.0]))
    halves[0].merge(halves[1])
    np.testing.assert_allclose(halves[0].decode().mean_source_conflict, view.mean_source_conflict, atol=1e-7)
    vmap.to_ply(tmp_path / "m.ply")
    header = (tmp_path / "m.ply").read_bytes().split(b"end_header")[0].decode()
    assert "property float source_conflict" in header
    assert VoxelMap(1.0, 2).decode().mean_source_conflict is None
    with pytest.raises(ValueError, match="source_conflict must be"):
        vmap.integrate(pts, m, source_conflict=np.array([0.2, 1.5, 0.0]))
