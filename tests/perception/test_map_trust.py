"""Map-aware trust: the map rendered into a hand-built camera, the tempered weighting against
Dempster's rule, a contradicting frame discounted over a confident map and not over an empty one,
the rows of a disagreeing cell judged one by one, contested voxels weighed by their conflict,
the release of contradicted voxels, and the price on a scene that changes (frames until the map
follows) against the burst it keeps out."""

from __future__ import annotations

import numpy as np
import pytest
from evmap.mapping.backproject import backproject_depth
from evmap.mapping.voxel_map import VoxelMap, voxel_keys
from evmap.perception.map_trust import Contradictions, MapTrust, block_cells, render, temper

K = 3


def _bpa(labels: np.ndarray, strength: float = 0.7) -> np.ndarray:
    m = np.full((len(labels), K + 1), (0.9 - strength) / (K - 1), np.float32)
    m[np.arange(len(labels)), labels] = strength
    m[:, -1] = 0.1
    return m


def test_render_the_map_into_a_hand_built_camera():
    # a 4x4 camera 1 m in front of a wall: left half of the image on voxel x<0, right on x>=0
    K_cam = np.array([[2.0, 0, 2.0], [0, 2.0, 2.0], [0, 0, 1]])
    depth = np.ones((4, 4), np.float32)
    depth[0, 0] = 0  # no depth: not back-projected
    bp = backproject_depth(depth, K_cam, np.eye(4))
    vm = VoxelMap(1.0, K)
    labels = np.where(bp.points_world[:, 0] < 0, 0, 2)
    vm.integrate(bp.points_world, _bpa(labels))  # one observation per voxel: belief = 0.7
    seen = render(vm, np.vstack([bp.points_world, [[50.0, 50.0, 50.0]]]))
    assert seen.found.tolist() == [True] * len(labels) + [False]
    np.testing.assert_array_equal(seen.label[:-1], labels)
    np.testing.assert_allclose(seen.belief[:-1], 0.7, atol=1e-6)
    np.testing.assert_allclose(seen.ignorance[:-1], 0.1, atol=1e-6)
    assert (seen.n_obs[:-1] == 1).all()
    assert (seen.label[-1], seen.belief[-1], seen.ignorance[-1], seen.n_obs[-1]) == (-1, 0, 1, 0)
    # each point's voxel: 4 wall voxels (x, y either side of 0) and the far one; one
    # observation each, no conflict yet
    far = np.vstack([bp.points_world, [[50.0, 50.0, 50.0]]])
    assert len(seen.keys) == 5
    np.testing.assert_array_equal(seen.keys[seen.voxel], voxel_keys(far, 1.0))
    assert (seen.conflict == 0).all()
    # a second, identical observation: Dempster's conflict Σ_{i≠j} m_i m_j = 0.9² − 0.51 = 0.30
    vm.integrate(bp.points_world, _bpa(labels))
    np.testing.assert_allclose(render(vm, bp.points_world).conflict, 0.30, atol=1e-5)
    empty = render(VoxelMap(1.0, K), bp.points_world)
    assert not empty.found.any() and (empty.label == -1).all()


def test_tempering_is_a_fractional_dempster_weight():
    m = np.array([[0.5, 0.2, 0.1, 0.2], [0.0, 0.0, 0.0, 1.0], [0.6, 0.3, 0.1, 0.0]], np.float32)
    np.testing.assert_allclose(temper(m, np.ones(3)), m, atol=1e-6)
    np.testing.assert_allclose(temper(m[:2], np.zeros(2)), [[0, 0, 0, 1]] * 2, atol=1e-6)
    # fusing the half-weighted BPA twice is fusing the BPA once (commonalities q^½ · q^½ = q)
    half = temper(m[:1], np.array([0.5]))
    once, twice = VoxelMap(1.0, K), VoxelMap(1.0, K)
    p = np.zeros((1, 3), np.float32)
    once.integrate(p, m[:1])
    twice.integrate(p, half)
    twice.integrate(p, half)
    np.testing.assert_allclose(twice.decode().probs, once.decode().probs, atol=1e-6)
    np.testing.assert_allclose(twice.decode().masses, once.decode().masses, atol=1e-6)


def test_a_frame_that_contradicts_a_confident_map_is_discounted():
    rng = np.random.default_rng(0)
    pts = (rng.uniform(0, 1, (3000, 3)) * [1, 1, 0.05]).astype(np.float32)
    rows = np.arange(len(pts))
    cells = np.zeros(len(pts), np.int64)  # one trust cell
    contradicting = _bpa(np.ones(len(pts), np.int64))
    # over an empty map nothing is discounted, and nothing is learnt about the recording
    fresh = MapTrust()
    out = fresh.discount(VoxelMap(0.1, K), pts, contradicting, rows, cells, 1)
    np.testing.assert_array_equal(out, contradicting)
    assert fresh.reference() is None and fresh.last["mean_alpha_map"] == 1.0
    # a map sure of class 0 (10 frames): the frame saying 1 everywhere is weighted by
    # 1 − (1 − floor_cell)·min(1, excess of belief over the reference 0 + tolerance) and by
    # the frame factor
    vm = VoxelMap(0.1, K)
    trust = MapTrust()
    for _ in range(10):  # frames 4-10 see voxels observed 3 times: the reference's warm-up
        agreeing = trust.discount(vm, pts, _bpa(np.zeros(len(pts), np.int64)), rows, cells, 1)
        vm.integrate(pts, agreeing)
    assert trust.reference() == 0.0  # clean frames agreed with the map everywhere
    v = vm.decode()
    out = trust.discount(vm, pts, contradicting, rows, cells, 1)
    # every sample disagrees, weighted by its voxel's belief and 1 − its conflict
    d = float((v.belief * (1 - v.conflict)).mean())
    b = 0.0 + trust.tolerance_cell  # D_ref = 0 plus the tolerance
    excess = max(0.0, d - b) / (1 - b)
    alpha = (1 - (1 - trust.floor_cell) * min(1.0, excess)) * trust.last["frame_factor"]
    assert trust.last["frame_factor"] == pytest.approx(trust.floor_frame)  # D = 1 vs D_ref = 0
    np.testing.assert_allclose(out, temper(contradicting, np.full(len(pts), alpha)), atol=1e-4)
    assert trust.last["mean_alpha_map"] == pytest.approx(alpha, rel=1e-4)
    # the same frame agreeing with the map is left alone
    same = trust.discount(vm, pts, _bpa(np.zeros(len(pts), np.int64)), rows, cells, 1)
    np.testing.assert_allclose(same, _bpa(np.zeros(len(pts), np.int64)), atol=1e-6)


def test_the_eyes_weigh_a_frame_against_the_recordings_own_distrust():
    """With ``eyes_margin``, a frame whose appearance distrust exceeds the 25th percentile of the
    last frames' by more than the margin is weighted by 1 − 0.75·min(1, 10·excess) on top of what
    the map says, even where it agrees with the map; a look that lasts becomes the new normal."""
    rng = np.random.default_rng(0)
    pts = (rng.uniform(0, 1, (3000, 3)) * [1, 1, 0.05]).astype(np.float32)
    rows, cells = np.arange(len(pts)), np.zeros(len(pts), np.int64)
    agreeing = _bpa(np.zeros(len(pts), np.int64))
    vm, trust, plain = VoxelMap(0.1, K), MapTrust(eyes_margin=0.05), MapTrust()
    for _ in range(10):
        vm.integrate(pts, trust.discount(vm, pts, agreeing, rows, cells, 1, 0.02))
        plain.discount(vm, pts, agreeing, rows, cells, 1, 0.02)
        assert trust.last["eyes_factor"] == 1.0
    for distrust, weight in ((0.08, 1 - 0.75 * 10 * 0.01), (0.2, 0.25), (0.06, 1.0)):
        out = trust.discount(vm, pts, agreeing, rows, cells, 1, distrust)
        assert trust.last["frame_factor"] == 1.0  # the map has nothing against the frame
        assert trust.last["eyes_factor"] == pytest.approx(weight)
        np.testing.assert_allclose(out, temper(agreeing, np.full(len(pts), weight)), atol=1e-5)
        # without eyes_margin the distrust is not read
        np.testing.assert_array_equal(plain.discount(vm, pts, agreeing, rows, cells, 1, distrust),
                                      agreeing)  # fmt: skip
    # a look that lasts: once three quarters of the last 20 frames look like it, it costs
    # nothing. Before its 15th frame the window holds 6 others (3 × 0.02, 0.08, 0.2, 0.06): the
    # 25th percentile, at 4.75 of 20 sorted, is 0.08 + 0.75·(0.2 − 0.08) = 0.17; before its 16th,
    # 5 others (0.02, 0.02, 0.08, 0.2, 0.06): 0.2 + 0.75·0.1 = 0.275, no excess.
    factors = []
    for _ in range(16):
        trust.discount(vm, pts, agreeing, rows, cells, 1, 0.3)
        factors.append(trust.last["eyes_factor"])
    assert factors[:14] == [0.25] * 14
    assert factors[14:] == pytest.approx([1 - 0.75 * 10 * (0.3 - 0.17 - 0.05), 1.0])


def test_the_eyes_reference_is_a_low_quantile_after_their_own_warmup():
    """``eyes_quantile`` 0.25 and ``eyes_warmup`` 3: three clean frames (distrust 0.02) are
    enough to judge the next; a burst (0.3) that follows is judged against the 25th percentile of
    the distrust so far (linear interpolation), which stays clean until the burst's values reach
    it: by hand, weights 0.25 for eight frames, then 0.325, 0.85 and 1 (the new normal)."""
    rng = np.random.default_rng(0)
    pts = (rng.uniform(0, 1, (3000, 3)) * [1, 1, 0.05]).astype(np.float32)
    rows, cells = np.arange(len(pts)), np.zeros(len(pts), np.int64)
    agreeing = _bpa(np.zeros(len(pts), np.int64))
    vm = VoxelMap(0.1, K)
    trust = MapTrust(eyes_margin=0.05, eyes_quantile=0.25, eyes_warmup=3)
    median = MapTrust(eyes_margin=0.05, eyes_quantile=0.5, eyes_warmup=5)  # as first released
    got, got_median = [], []
    for distrust in [0.02] * 3 + [0.3] * 11:
        trust.discount(vm, pts, agreeing, rows, cells, 1, distrust)
        median.discount(vm, pts, agreeing, rows, cells, 1, distrust)
        got.append(trust.last["eyes_factor"])
        got_median.append(median.last["eyes_factor"])
    # the 25th percentile of n values sits at 0.25·(n − 1): clean while that is ≤ 2 (n ≤ 9)
    ref = [0.02 + 0.28 * min(1.0, max(0.0, 0.25 * (n - 1) - 2)) for n in range(3, 14)]
    want = [1 - 0.75 * min(1, 10 * max(0, 0.3 - r - 0.05)) for r in ref]
    np.testing.assert_allclose(got, [1.0] * 3 + want, atol=1e-9)
    assert want[:8] == [0.25] * 8 and want[8:] == pytest.approx([0.325, 0.85, 1.0])
    # the median, after 5 frames: judges the burst's 3rd frame, and from its 4th the burst is
    # half of its reference (median 0.16: weight 0.325), from its 5th more than half
    assert got_median == pytest.approx([1.0] * 5 + [0.25, 0.325] + [1.0] * 7)


def test_in_a_disagreeing_cell_the_rows_that_agree_keep_their_weight():
    """One trust cell, a map sure of class 0: a frame whose first half says 1 and second half 0.
    The cell's disagreement exceeds the reference, but only the rows that contradict their
    voxels are tempered; the agreeing rows keep their BPA (up to the frame factor)."""
    rng = np.random.default_rng(2)
    pts = (rng.uniform(0, 1, (4000, 3)) * [1, 1, 0.05]).astype(np.float32)
    rows, cells = np.arange(len(pts)), np.zeros(len(pts), np.int64)
    vm, trust = VoxelMap(0.1, K), MapTrust()
    for _ in range(10):
        vm.integrate(
            pts, trust.discount(vm, pts, _bpa(np.zeros(len(pts), np.int64)), rows, cells, 1)
        )
    half = pts[:, 0] < 0.5  # whole voxels (0.1 m) on each side
    frame = _bpa(half.astype(np.int64))
    out = trust.discount(vm, pts, frame, rows, cells, 1)
    f = trust.last["frame_factor"]
    assert f < 1.0  # D ≈ 0.5 against D_ref = 0: the frame factor falls too
    seen = render(vm, pts[half])
    sure = float((seen.belief * (1 - seen.conflict)).mean())  # d of the cell: half the samples
    excess = max(0.0, sure * half.mean() - trust.tolerance_cell) / (1 - trust.tolerance_cell)
    a_bad = (1 - (1 - trust.floor_cell) * min(1.0, excess)) * f
    np.testing.assert_allclose(trust.row_alpha[~half], f, rtol=1e-5)
    np.testing.assert_allclose(trust.row_alpha[half], a_bad, rtol=2e-2)  # sampled cell rate
    np.testing.assert_allclose(
        out[~half], temper(frame[~half], np.full((~half).sum(), f)), atol=1e-5
    )


def test_contradictions_release_a_voxel_over_its_span():
    """Strength ``1 − count/span`` before each frame; a run of contradictions ends when a frame
    agrees, and the next run starts at full strength with its own span."""
    c = Contradictions()
    keys, span = np.array([5, 9]), np.array([4, 2])
    both = np.array([True, True])
    np.testing.assert_allclose(c.step(keys, both, span), [1.0, 1.0])
    np.testing.assert_allclose(c.step(keys, both, span), [0.75, 0.5])
    np.testing.assert_allclose(c.step(keys, both, span), [0.5, 0.0])
    np.testing.assert_allclose(c.step(np.array([3, 5]), np.array([True, False]), np.array([7, 1])),
                               [1.0, 0.25])  # fmt: skip
    assert c.keys.tolist() == [3, 9] and c.count.tolist() == [1, 3] and c.span.tolist() == [7, 2]
    np.testing.assert_allclose(c.step(np.array([5, 9]), both, np.array([1, 1])), [1.0, 0.0])
    assert c.keys.tolist() == [3, 5, 9] and c.span.tolist() == [7, 1, 2]


def _changed_scene(trust: bool, region, burst: int | None, before=20, after=60, eyes=None):
    """Frames of class 0 on a wall; then ``region`` turns class 1 (for ``burst`` frames, or for
    good). Returns the share of ``region``'s voxels the map labels 1, after each frame. ``eyes``:
    map trust also asks the eyes (``eyes_margin`` 0.05), which see a distrust of 0.02 in every
    frame, and ``eyes`` (e.g. 0.3) in the frames of the burst."""
    rng = np.random.default_rng(1)
    pts = (rng.uniform(0, 1, (6000, 3)) * [2, 2, 0.05]).astype(np.float32)
    cells, n_cells = block_cells((16, 16), 1)[0], 256
    cell_of = np.minimum((pts[:, 0] * 8).astype(int), 15) * 16 + np.minimum(
        (pts[:, 1] * 8).astype(int), 15
    )
    mask = region(pts)
    vm = VoxelMap(0.1, K)
    mt = MapTrust(eyes_margin=None if eyes is None else 0.05) if trust else None
    shares = []
    for t in range(before + after):
        lab = np.zeros(len(pts), np.int64)
        changed = t >= before and (burst is None or t < before + burst)
        if changed:
            lab[mask] = 1
        table, rows = _bpa(lab), np.arange(len(pts))
        if mt is not None:
            distrust = None if eyes is None else (eyes if changed and burst else 0.02)
            table = mt.discount(vm, pts, table, rows, cells[cell_of], n_cells, distrust)
        vm.integrate(pts, table, rows=rows)
        _, view = vm.query(pts[mask])
        shares.append(float((view.labels == 1).mean()))
    return shares


@pytest.mark.parametrize("name", ["object", "whole view"])
def test_the_price_of_a_real_change_is_bounded(name):
    """A lasting change reaches the map at most twice as late (measured: an object 25 frames
    instead of 20, the whole view 30 instead of 20; docs/guide/trust.md). A 30-frame burst on
    the object shows for 11 frames, where without map trust it takes the map over for 21 (its
    voxels are released over 20 frames of contradiction, and their conflict grows); on the
    whole view it shows in its last frame only (after 10 frames the recording's median
    disagreement is the burst's: map trust cannot tell a 30-frame burst of everything from a
    real change, by design). Neither keeps the burst's label after it."""
    region = (
        (lambda p: (p[:, 0] < 0.5) & (p[:, 1] < 0.25))
        if name == "object"
        else (lambda p: p[:, 0] > -1)
    )

    def follows(shares, before=20):
        return next(i - before + 1 for i, s in enumerate(shares) if i >= before and s > 0.5)

    plain = follows(_changed_scene(False, region, None))
    aware = follows(_changed_scene(True, region, None))
    assert plain < aware <= 2 * plain
    assert (plain, aware) == (20, 25 if name == "object" else 30)  # the docs' figures
    burst_plain = _changed_scene(False, region, 30)
    burst_aware = _changed_scene(True, region, 30)
    assert sum(s > 0.5 for s in burst_plain) == 21
    assert sum(s > 0.5 for s in burst_aware) == (11 if name == "object" else 1)
    assert burst_aware[-1] == 0.0 and burst_plain[-1] == 0.0  # neither keeps the burst's label
    # asking the eyes: a real change they do not see costs what it cost; a burst they see
    # (distrust 0.3 against 0.02) never reaches the map
    assert follows(_changed_scene(True, region, None, eyes=0.3)) == aware
    assert sum(s > 0.5 for s in _changed_scene(True, region, 30, eyes=0.3)) == 0


def test_a_voxel_clean_views_disagree_on_is_no_judge():
    """The same contradicting frame over two maps that both label every voxel class 0 with
    belief 1: one built from agreeing frames, one where every fourth frame said class 1
    (conflict 0.45). The contested map's cell trust (the frame factor aside: the frame
    contradicts both maps everywhere) is the higher, as its voxels count ``1 − conflict``."""
    rng = np.random.default_rng(4)
    pts = (rng.uniform(0, 1, (3000, 3)) * [1, 1, 0.05]).astype(np.float32)
    rows, cells = np.arange(len(pts)), np.zeros(len(pts), np.int64)
    out = {}
    for name, every in (("agreeing", 0), ("contested", 4)):
        vm, trust = VoxelMap(0.1, K), MapTrust()
        for t in range(16):
            lab = np.full(len(pts), 1 if every and t % every == every - 1 else 0, np.int64)
            vm.integrate(pts, _bpa(lab, 0.85))
            trust._past.append(0.0)  # a recording whose clean frames agree with the map
        seen = render(vm, pts)
        assert (seen.label == 0).all() and seen.belief.min() > 0.999
        trust.discount(vm, pts, _bpa(np.ones(len(pts), np.int64)), rows, cells, 1)
        assert trust.last["frame_factor"] == pytest.approx(trust.floor_frame)
        cell = trust.row_alpha / trust.last["frame_factor"]
        b = trust.tolerance_cell
        sure = float((1 - seen.conflict).mean())
        np.testing.assert_allclose(
            cell, 1 - (1 - trust.floor_cell) * (sure - b) / (1 - b), rtol=1e-4
        )
        out[name] = float(seen.conflict.mean()), float(cell.mean())
    assert out["agreeing"][0] < 0.1 < 0.3 < out["contested"][0]
    assert out["contested"][1] > out["agreeing"][1] + 0.3


def test_block_cells_by_hand():
    # a 4x6 image in 2-pixel blocks: 2 x 3 blocks
    pixels, n = block_cells((4, 6), 2)
    assert n == 6
    np.testing.assert_array_equal(
        pixels.reshape(4, 6)[:, ::2], [[0, 1, 2], [0, 1, 2], [3, 4, 5], [3, 4, 5]]
    )
    # a 2x3 cell grid over the same image: cell centres (1, 1), (1, 3), (1, 5), (3, 1), (3, 3), (3, 5)
    cells, n = block_cells((4, 6), 2, (2, 3))
    np.testing.assert_array_equal(cells, [0, 1, 2, 3, 4, 5])
    # 3-pixel blocks: centres at rows 1, 3 and columns 1, 3, 5 fall in blocks (0|1) x (0|1|1)
    cells, n = block_cells((4, 6), 3, (2, 3))
    assert n == 4
    np.testing.assert_array_equal(cells, [0, 1, 1, 2, 3, 3])
    with pytest.raises(ValueError):  # the cached arrays are shared: read-only
        cells[0] = 9


def test_map_build_with_map_trust(tmp_path):
    """--alpha-map through the CLI: the map is built, metrics.json has the mean map trust and
    the stage's time, and clean rendered frames keep a high trust. ``on`` also asks the eyes:
    on clean frames they all trust it changes nothing against ``map-only``; on frames half of
    which carry noise the eyes see, it weighs those frames down on top of what the map says;
    ``eyes`` is the same as ``on``."""
    import json

    from evmap.tools.cli import build_app
    from typer.testing import CliRunner

    def build(room, mode, *extra):
        out = tmp_path / f"{mode}{len(extra)}{room[-6:]}"
        res = CliRunner().invoke(
            build_app, [room, "--alpha-map", mode, "--out", str(out), "-q", *extra]
        )
        assert res.exit_code == 0, res.output
        return json.loads((out / "metrics.json").read_text())

    m = build("synthetic://room?n_frames=12&width=64&height=48&seed=3", "map-only")
    assert m["frames"] == 12 and m["config"]["perception"]["alpha_map"] == "map-only"
    assert 0.9 <= m["mean_alpha_map"] <= 1.0
    assert m["stage_seconds"]["map_trust"] > 0
    room = "synthetic://room?n_frames=10&width=128&height=96&seed=3"
    runs = {(mode, bool(extra)): build(room, mode, *extra)
            for mode, extra in (("on", ()), ("map-only", ()), ("on", ("--corruptions", "gaussian_noise")),
                                ("map-only", ("--corruptions", "gaussian_noise")),
                                ("eyes", ("--corruptions", "gaussian_noise")))}  # fmt: skip
    assert runs["on", False]["config"]["perception"]["alpha_map"] == "on"
    assert 0.9 <= runs["on", False]["mean_alpha_map"] == runs["map-only", False]["mean_alpha_map"]
    assert runs["on", True]["mean_alpha_map"] < runs["map-only", True]["mean_alpha_map"] - 0.05
    assert runs["eyes", True]["mean_alpha_map"] == runs["on", True]["mean_alpha_map"]


@pytest.mark.parametrize("per_cell", [1, 16], ids=["a row per point", "16 points per row"])
def test_compiled_map_trust_equals_its_numpy_path(per_cell, monkeypatch):
    """Twelve frames over a map of three trust cells, the last four contradicting part of it
    (rows that disagree in cells that disagree, rows that agree among them): the compiled path
    (kernels for tempering, the row argmax and the map summary) gives the numpy path's BPAs and
    row trust, with a row per point (pixels) and with many points per row (a network's cells)."""
    from evmap.mapping import kernels, voxel_map

    if not kernels.HAVE_NUMBA:
        pytest.skip("numba is not installed")
    rng = np.random.default_rng(5)
    pts = (rng.uniform(0, 1, (4800, 3)) * [1, 1, 0.05]).astype(np.float32)
    rows = np.arange(len(pts)) // per_cell
    n_rows = int(rows[-1]) + 1
    cells = (np.arange(n_rows) * 3) // n_rows  # three cells of consecutive rows
    row_x = np.bincount(rows, weights=pts[:, 0]) / np.bincount(rows)

    def frames():
        for i in range(12):
            labels = np.zeros(n_rows, np.int64)
            if i >= 8:  # the first cell's rows on the left turn class 1, the others stay 0
                labels[(cells == 0) & (row_x < 0.6 - 0.05 * (i - 8))] = 1
            yield _bpa(labels, 0.6 + 0.02 * i)

    def run():
        vm, trust, got = VoxelMap(0.1, K), MapTrust(), []
        for table in frames():
            out = trust.discount(vm, pts, table, rows, cells, 3)
            got.append((out, trust.row_alpha.copy()))
            vm.integrate(pts, out[rows])
        return got

    compiled = run()
    assert min(float(a.min()) for _, a in compiled) < 0.9  # something was discounted
    monkeypatch.setattr(kernels, "HAVE_NUMBA", False)
    monkeypatch.setattr(voxel_map, "HAVE_NUMBA", False)
    for (out_c, a_c), (out_n, a_n) in zip(compiled, run(), strict=True):
        np.testing.assert_allclose(a_c, a_n, atol=1e-6)
        np.testing.assert_allclose(out_c, out_n, atol=3e-6)
