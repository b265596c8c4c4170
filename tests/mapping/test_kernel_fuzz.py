"""Differential fuzzing of the compiled fusion path against the numpy path on large, skewed frames.

The compiled grouping splits frames of ``FrameGrouper.SPLIT`` points or more over two threads and
merges the second half's voxels into the first half's storage; its capacity arithmetic is what
broke (a first half over many voxels, a second over few: an out-of-bounds write). These tests draw
exactly such shapes — halves with very different voxel counts in both orders, frames much larger
or smaller than the one before, one voxel then a million points, negative and mixed-sign
coordinates, K from 2 to 40, both policies, every additive rule, merges of such maps — and
require the numpy path's map: the same voxels and observation counts, probabilities to 1e-5.
CI runs this module under ``NUMBA_BOUNDSCHECK=1``, where any out-of-bounds access raises.
"""

from __future__ import annotations

import contextlib

import numpy as np
import pytest
from evmap.mapping import kernels, voxel_map
from evmap.mapping.voxel_map import VoxelMap
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

VS = 0.05
RULES = ("dempster", "cumulative", "bayes", "vote")


@contextlib.contextmanager
def numpy_path():
    """The numpy fallback (sort + reduceat, np.insert index, fancy-index scatter) for a while."""
    saved = kernels.HAVE_NUMBA, voxel_map.HAVE_NUMBA
    kernels.HAVE_NUMBA = voxel_map.HAVE_NUMBA = False
    try:
        yield
    finally:
        kernels.HAVE_NUMBA, voxel_map.HAVE_NUMBA = saved


def part(rng, n_points, n_voxels, layout, origin, signs):
    """``n_points`` points spread over ``n_voxels`` distinct voxels laid out as a line along
    ``layout`` (an axis 0–2) or a cube (3), from voxel ``origin``, mirrored per axis by ``signs``."""
    ids = rng.integers(0, n_voxels, n_points)
    if layout < 3:
        ijk = np.zeros((n_points, 3), np.int64)
        ijk[:, layout] = ids
    else:
        side = int(np.ceil(n_voxels ** (1 / 3)))
        ijk = np.stack(np.unravel_index(ids, (side, side, side)), 1).astype(np.int64)
    ijk = ijk * np.asarray(signs) + np.asarray(origin)
    return ((ijk + rng.uniform(0.0, 1.0, (n_points, 3))) * VS).astype(np.float32)


def frame(rng, parts, k):
    """One frame: the concatenated parts (points, in order), BPAs, trust and colours."""
    pts = np.concatenate([part(rng, *p) for p in parts])
    n = len(pts)
    bpa = rng.dirichlet(np.full(k + 1, 0.7), n).astype(np.float32)
    alpha = rng.uniform(0, 1, n).astype(np.float32)
    colors = rng.integers(0, 256, (n, 3), dtype=np.uint8)
    return pts, bpa, alpha, colors


def build(frames, k, rule, policy):
    vm = VoxelMap(VS, k, rule, policy, track_colors=True, track_alpha=True)
    for f in frames:
        vm.integrate(*f)
    return vm


def assert_same_map(fast: VoxelMap, slow: VoxelMap) -> None:
    """Same voxels and counts; probabilities and ignorance to 1e-5, widened only by the float32
    resolution of the fused state itself (both paths store float32: an additive state of
    |A| = 10³, reached by a few hundred per-point sources, has an ulp of 6e-5, and a probability
    moves by at most a quarter of the change of A): ``1e-5 + 2.4e-7·max|A|`` per voxel."""
    a, b = fast.decode(), slow.decode()
    np.testing.assert_array_equal(a.keys, b.keys)
    np.testing.assert_array_equal(a.n_obs, b.n_obs)
    state = np.abs(slow.to_arrays()["state"]).max(axis=1, initial=0.0)
    tol = 1e-5 + 2.4e-7 * state
    for name, x, y in (("probs", a.probs, b.probs), ("ignorance", a.ignorance[:, None],
                                                     b.ignorance[:, None])):  # fmt: skip
        gap = np.where(np.isnan(x) & np.isnan(y), 0.0, np.abs(x - y)).max(axis=1, initial=0.0)
        worst = int(np.argmax(gap - tol)) if len(gap) else 0
        assert (gap <= tol).all(), (
            f"{name}: voxel {worst} differs by {gap[worst]:.3g} > {tol[worst]:.3g}"
        )
    np.testing.assert_allclose(a.mean_alpha, b.mean_alpha, rtol=1e-5, atol=1e-6)
    assert np.abs(a.colors.astype(int) - b.colors).max(initial=0) <= 1


def check_frames(frames, k, rule, policy):
    fast = build(frames, k, rule, policy)
    with numpy_path():
        slow = build(frames, k, rule, policy)
    assert_same_map(fast, slow)
    return fast, slow


def the_issue_frame(rng, first, second):
    """Issue 27's frame: halves of 130k points over ``first`` then ``second`` voxels."""
    return frame(rng, [(130_000, first, 0, (0, 0, 0), (1, 1, 1)),
                       (130_000, second, 1, (0, 0, 200), (1, 1, 1))], 6)  # fmt: skip


@pytest.mark.parametrize("first, second", [(15_000, 3_400), (3_400, 15_000), (40_000, 500),
                                           (500, 40_000), (60_000, 60_000)])  # fmt: skip
def test_skewed_halves_give_the_numpy_map(first, second):
    rng = np.random.default_rng(first + second)
    check_frames([the_issue_frame(rng, first, second)], 6, "dempster", "frame_mean")


def test_the_issue_case_verbatim():
    """The reproduction from issue 27, as a user wrote it (wrote out of bounds before the fix)."""
    rng = np.random.default_rng(0)
    a = (rng.integers(0, 15000, 130000)[:, None] * np.array([1, 0, 0]) * 0.05 + 0.025).astype(
        np.float32
    )
    b = (rng.integers(0, 3400, 130000)[:, None] * np.array([0, 1, 0]) * 0.05 + 0.025
         + np.array([0, 0, 10])).astype(np.float32)  # fmt: skip
    pts = np.concatenate([a, b])
    bpa = rng.dirichlet(np.ones(7), len(pts)).astype(np.float32)
    fast = VoxelMap(voxel_size_m=0.05, num_classes=6, fusion="dempster", policy="frame_mean")
    stats = fast.integrate(pts, bpa)
    assert stats.n_voxels == len(np.unique(np.floor(pts.astype(np.float64) / 0.05), axis=0))
    with numpy_path():
        slow = VoxelMap(voxel_size_m=0.05, num_classes=6, fusion="dempster", policy="frame_mean")
        slow.integrate(pts, bpa)
    a_, b_ = fast.decode(), slow.decode()
    np.testing.assert_array_equal(a_.keys, b_.keys)
    np.testing.assert_allclose(a_.probs, b_.probs, rtol=0, atol=1e-5)


@pytest.mark.parametrize("policy", ["frame_mean", "per_point"])
def test_one_voxel_then_a_million_points(policy):
    """A first frame of one voxel sizes the scratch for few groups; the next has 1M points over
    250k voxels in mixed-sign coordinates (the storage must grow, the frame be redone)."""
    rng = np.random.default_rng(7)
    tiny = frame(rng, [(3, 1, 3, (-5, 4, -2), (1, 1, 1))], 3)
    big = frame(rng, [(500_000, 200_000, 3, (-20, -30, 10), (-1, 1, -1)),
                      (500_000, 50_000, 0, (-100, 0, 0), (1, -1, 1))], 3)  # fmt: skip
    fast, _ = check_frames([tiny, big, tiny], 3, "dempster", policy)
    assert len(fast) > 200_000


@pytest.mark.parametrize("rule", RULES)
def test_large_then_small_frames_and_their_merge(rule):
    """A frame much larger than the next, K = 40, and the merge of two such maps."""
    rng = np.random.default_rng(11)
    k = 40
    big = frame(rng, [(110_000, 30_000, 3, (0, 0, 0), (1, -1, 1)),
                      (110_000, 300, 2, (-7, -7, -7), (1, 1, 1))], k)  # fmt: skip
    small = frame(rng, [(2_000, 900, 3, (-3, 2, 1), (1, 1, 1))], k)
    whole, whole_np = check_frames([big, small, big], k, rule, "frame_mean")
    left = build([big], k, rule, "frame_mean")
    left.merge(build([small, big], k, rule, "frame_mean"))
    with numpy_path():
        left_np = build([big], k, rule, "frame_mean")
        left_np.merge(build([small, big], k, rule, "frame_mean"))
    assert_same_map(left, left_np)
    assert_same_map(left, whole_np)


@st.composite
def skewed_sequences(draw):
    """Sequences of 1–3 frames, each one part or two (sized to take the two-thread path or not),
    with voxel counts from 1 to 60k, line or cube layouts, any signs and origins."""
    k = draw(st.integers(2, 40))
    frames = []
    for _ in range(draw(st.integers(1, 3))):
        parts = []
        two = draw(st.booleans())
        budget = 8_000_000 // (k + 1)  # points × (K+1) bounded: a few seconds per example
        for _ in range(2 if two else 1):
            n_points = draw(st.sampled_from([1, 40, 3_000, 60_000, 130_000, 200_000]))
            n_points = min(n_points, budget // (2 if two else 1))
            n_voxels = min(2 ** draw(st.integers(0, 16)), max(n_points, 1))
            layout = draw(st.integers(0, 3))
            origin = tuple(draw(st.integers(-5_000, 5_000)) for _ in range(3))
            signs = tuple(draw(st.sampled_from([-1, 1])) for _ in range(3))
            parts.append((n_points, n_voxels, layout, origin, signs))
        frames.append(parts)
    rule = draw(st.sampled_from(RULES))
    policy = draw(st.sampled_from(["frame_mean", "per_point"]))
    seed = draw(st.integers(0, 2**32 - 1))
    return k, frames, rule, policy, seed


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(skewed_sequences())
def test_fuzz_compiled_equals_numpy(case):
    k, plans, rule, policy, seed = case
    rng = np.random.default_rng(seed)
    frames = [frame(rng, parts, k) for parts in plans]
    fast, slow = check_frames(frames, k, rule, policy)
    if len(frames) > 1:  # the merge of two such maps equals the map of all frames
        left = build(frames[:1], k, rule, policy)
        left.merge(build(frames[1:], k, rule, policy))
        assert_same_map(left, slow)


def test_grouper_capacity_holds_for_any_earlier_frame():
    """Scratch sized by one frame (large or small halves) must hold the next frame's halves in
    any proportion: the merged groups never exceed the first half's storage."""
    rng = np.random.default_rng(5)
    g = kernels.FrameGrouper()
    for first, second in [(60_000, 10), (10, 60_000), (2_000, 2_000), (50_000, 49_000), (1, 1)]:
        pts = np.concatenate([part(rng, 120_000, first, 3, (0, 0, 0), (1, 1, 1)),
                              part(rng, 120_000, second, 3, (0, 0, 500), (1, 1, 1))])  # fmt: skip
        m = rng.dirichlet(np.ones(4), len(pts)).astype(np.float32)
        keys, sums, counts = g.group(pts, VS, [m])
        ref_keys, ref_sums, ref_counts = kernels._group_numpy(pts, VS, [m], True)
        np.testing.assert_array_equal(keys, ref_keys)
        np.testing.assert_array_equal(counts, ref_counts)
        np.testing.assert_allclose(sums[0], ref_sums[0], rtol=1e-5, atol=1e-3)
        a = g._halves[0]
        assert len(keys) <= a.capacity and not a.dirty and (a.keys == -1).all()


def test_real_3dmatch_layout_frames_give_the_numpy_map(shared_data, tmp_path):
    """Real 640×480 Kinect frames read through the 3DMatch layout (``seq-01/``): every valid
    pixel back-projected and fused (the frames of issue 27's report were of this kind)."""
    from evmap.datasets import open_sequence
    from evmap.mapping.backproject import backproject_depth

    src = shared_data / "7scenes-redkitchen-seq01"
    seq_dir = tmp_path / "kitchen" / "seq-01"
    seq_dir.mkdir(parents=True)
    for f in src.iterdir():
        (seq_dir / f.name).symlink_to(f)
    seq = open_sequence(str(tmp_path / "kitchen"))
    rng = np.random.default_rng(27)
    frames = []
    for i in (0, 75, 149):
        f = seq[i]
        bp = backproject_depth(f.depth_m, f.K, f.world_from_sensor, f.rgb)
        n = len(bp.points_world)
        frames.append((bp.points_world, rng.dirichlet(np.ones(7), n).astype(np.float32),
                       rng.uniform(0, 1, n).astype(np.float32), bp.colors))  # fmt: skip
    assert min(len(p) for p, *_ in frames) > kernels.FrameGrouper.SPLIT  # the two-thread path
    for policy in ("frame_mean", "per_point"):
        check_frames(frames, 6, "dempster", policy)
