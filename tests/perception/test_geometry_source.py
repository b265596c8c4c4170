"""The depth's geometry as a source on sets of classes: Dempster's rule with a set-valued source
against Dempster over the whole power set, the projection back to singletons by hand, the groups
of a hand-built frame, and map-build's refusals."""

from __future__ import annotations

import numpy as np
import pytest
from evmap.datasets.frame import Frame
from evmap.perception.geometry_source import GeometrySource, SceneLevels, combine_with_set


def _dempster_power_set(m1: dict, m2: dict) -> dict:
    """Dempster's rule over arbitrary focal sets (frozensets), normalised."""
    out: dict = {}
    conflict = 0.0
    for a, x in m1.items():
        for b, y in m2.items():
            c = a & b
            if c:
                out[c] = out.get(c, 0.0) + x * y
            else:
                conflict += x * y
    return {k: v / (1 - conflict) for k, v in out.items()}, conflict


def test_combination_with_a_set_is_dempster_over_the_power_set():
    theta = frozenset(range(3))
    rng = np.random.default_rng(0)
    for members in ([0, 1], [2], [0, 1, 2]):
        a = frozenset(members)
        e = rng.uniform(0, 5, 3)
        s = e.sum() + 3
        m, u = e / s, 3 / s
        w = 0.4
        m1 = {frozenset([k]): m[k] for k in range(3)} | {theta: u}
        m2 = {a: w} if a == theta else {a: w, theta: 1 - w}
        if a == theta:
            m2 = {theta: 1.0}
        ref, ref_conflict = _dempster_power_set(m1, m2)
        in_set = np.isin(np.arange(3), members)
        got_m, got_a, got_t, conflict = combine_with_set(m[None], np.array([u]), in_set, 1.0 if a == theta else w)
        for k in range(3):  # a one-class set's mass is that class's singleton mass
            extra = got_a[0] if a == frozenset([k]) else 0.0
            assert got_m[0, k] + extra == pytest.approx(ref.get(frozenset([k]), 0.0), abs=1e-12)
        if a == theta:
            assert got_a[0] + got_t[0] == pytest.approx(ref[theta], abs=1e-12)
        else:
            if len(a) > 1:
                assert got_a[0] == pytest.approx(ref.get(a, 0.0), abs=1e-12)
            assert got_t[0] == pytest.approx(ref[theta], abs=1e-12)
        assert conflict[0] == pytest.approx(ref_conflict, abs=1e-12)
        # the power set holds nothing else (singletons, A, Θ)
        assert set(ref) <= {frozenset([k]) for k in range(3)} | {a, theta}


def _source(names=("other", "wall", "floor", "ceiling", "chair", "rug", "sofa")):
    levels = SceneLevels(np.array([0.0, 0.0, 1.0]), floor_m=0.0, ceiling_m=2.5)
    return GeometrySource(names, levels, mass=0.5), list(names)


def test_combine_shares_the_set_mass_by_the_networks_masses():
    geo, names = _source()
    k = len(names)
    e = np.array([[0, 1, 6, 0, 3, 2, 0]], np.float64)  # floor 6, chair 3, rug 2, wall 1
    out = geo.combine(e[None], np.array([[0]]))[0, 0]  # a floor-level horizontal cell
    s = e.sum() + k
    m, u = e[0] / s, k / s
    in_set = np.isin(names, ["floor", "rug"])
    keep = np.where(in_set, m, m * 0.5)
    m_a, m_t = u * 0.5, u * 0.5
    z = 1 - 0.5 * m[~in_set].sum()
    keep, m_a, m_t = keep / z, m_a / z, m_t / z
    share = np.where(in_set, keep, 0) / keep[in_set].sum()
    want = k * (keep + share * m_a) / m_t
    np.testing.assert_allclose(out, want, rtol=1e-5)
    # in evidence (e = K m / m(Θ)): the classes of the set gain, the others keep theirs (their
    # mass shrinks by (1 − w) as m(Θ) does)
    assert out.argmax() == names.index("floor") and out[names.index("floor")] > e[0, names.index("floor")]
    assert out[names.index("chair")] == pytest.approx(e[0, names.index("chair")], rel=1e-5)
    # an objects cell moves evidence away from wall and floor; a cell without depth keeps its own
    obj = geo.combine(e[None], np.array([[3]]))[0, 0]
    assert obj[names.index("chair")] > 3 and obj[names.index("floor")] == pytest.approx(6, rel=1e-5)
    np.testing.assert_allclose(geo.combine(e[None], np.array([[-1]]))[0, 0], e[0], rtol=1e-6)


def _level_camera(h: int = 40, w: int = 40, f: float = 40.0) -> Frame:
    """A camera 1.5 m up looking level: the lower half of its image sees the floor (z = 0), the
    upper half a wall 8 m ahead."""
    K = np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1]])
    # camera axes: x right, y down, z forward; world: x forward, y left, z up
    T = np.eye(4)
    T[:3, :3] = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], float)
    T[:3, 3] = [0, 0, 1.5]
    v = np.arange(h)[:, None] - K[1, 2]
    depth = np.full((h, w), 8.0, np.float32)
    below = v[:, 0] > 1.5 * f / 8.0  # rays that meet the floor before the wall
    depth[below] = np.minimum(8.0, 1.5 * f / v[below, 0])[:, None]
    return Frame(index=0, timestamp_s=0.0, depth_m=depth, K=K, world_from_sensor=T)


def test_groups_of_a_hand_built_frame():
    """The level camera (:func:`_level_camera`): wall cells vertical, near floor cells horizontal at
    the floor's level."""
    h, w = 40, 40
    frame = _level_camera(h, w)
    geo, _ = _source()
    g = geo.cell_groups(frame, None, (h, w))
    assert (g[5:15, 5:35] == 2).all()  # the wall: vertical
    assert (g[34:38, 5:35] == 0).all()  # the floor near the camera: horizontal at floor level


def test_map_build_refuses_geometry_without_floor_and_wall_classes(tmp_path):
    import json

    from evmap.tools.cli import build_app
    from tiny_scenes import write_tiny_scene
    from typer.testing import CliRunner

    seq, pred = write_tiny_scene(tmp_path, [[1.0, 0, 0]] * 2, [1.0, 1.0])
    res = CliRunner().invoke(build_app, [str(seq), "--predictions", str(pred), "--geometry", "on",
                                         "--out", str(tmp_path / "o")])  # fmt: skip
    assert res.exit_code == 2 and "geometry on needs floor and wall classes" in res.output.strip().splitlines()[-1]
    res = CliRunner().invoke(build_app, [str(seq), "--predictions", str(pred), "--out", str(tmp_path / "p"), "-q"])
    assert res.exit_code == 0 and json.loads((tmp_path / "p" / "metrics.json").read_text())["frames"] == 2


def test_scene_levels_read_past_an_unreadable_frame():
    """The levels of the level camera (floor at 0 m) come out the same when one of the frames they read cannot be read: that frame is
    the run's to stop at or skip, not the levels'."""
    from evmap.datasets import DatasetError
    from evmap.perception.geometry_source import scene_levels

    good = _level_camera()

    class Seq:
        def __init__(self, bad):
            self.bad = bad

        def __getitem__(self, i):
            if i in self.bad:
                raise DatasetError(f"frame {i}: file not found")
            return good

    clean = scene_levels(Seq(set()), range(10), frame_step=5, pixel_step=1)
    skipped = scene_levels(Seq({5}), range(10), frame_step=5, pixel_step=1)
    np.testing.assert_allclose(clean.up, [0, 0, 1], atol=1e-12)
    assert (skipped.floor_m, skipped.ceiling_m) == (clean.floor_m, clean.ceiling_m)
    assert abs(clean.floor_m) < 0.05
    with pytest.raises(ValueError, match="no \\(readable\\) frame|no frame with depth"):
        scene_levels(Seq({0, 5}), range(10), frame_step=5)


def test_compiled_cell_sums_equal_the_numpy_reference():
    """The compiled per-cell sums against the numpy path, bit for bit on real-like frames: depth
    with holes (0, NaN, inf), a tilted pose, the network's cells and the image's own pixels, a
    skewed frame (one tall column); refusals of cells outside the grid."""
    from evmap.perception import geometry_source as gs

    if not gs.HAVE_NUMBA:
        pytest.skip("numba is not installed")
    rng = np.random.default_rng(7)
    K = np.array([[300.0, 0, 159.5], [0, 310.0, 120.2], [0, 0, 1]])
    c, s = np.cos(0.4), np.sin(0.4)
    T = np.array([[c, 0, s, 0.3], [0, 1, 0, -1.2], [-s, 0, c, 2.0], [0, 0, 0, 1]])
    up = np.array([0.1, -0.99, 0.05]) / np.linalg.norm([0.1, -0.99, 0.05])
    for h, w, grid in ((240, 320, (64, 64)), (400, 3, (5, 1)), (3, 3, (1, 1))):
        z = 1.0 + rng.random((h, w)) * 3 + np.linspace(0, 1, w)[None]
        holes = rng.random((h, w))
        z[holes < 0.05] = 0.0
        z[(holes >= 0.05) & (holes < 0.08)] = np.nan
        z[(holes >= 0.08) & (holes < 0.09)] = np.inf
        z = z.astype(np.float32)  # as frames hold it
        rows, cols = np.arange(h) * grid[0] // h, np.arange(w) * grid[1] // w
        for cells, size in (((rows[:, None] * grid[1] + cols[None]).astype(np.int64), grid[0] * grid[1]),
                            (np.arange(h * w, dtype=np.int64).reshape(h, w), h * w)):  # fmt: skip
            want = gs._cell_sums_numpy(z.astype(np.float64), K, T, up, cells, size)
            got = gs.cell_sums(z, K, T, up, cells, size)
            for a, b in zip(want, got):
                np.testing.assert_array_equal(a, b)
    with pytest.raises(ValueError, match=r"cells must lie in \[0, 4\)"):
        gs.cell_sums(np.ones((3, 3)), K, T, up, np.full((3, 3), 4, np.int64), 4)
    with pytest.raises(ValueError, match="do not match the depth"):
        gs.cell_sums(np.ones((3, 3)), K, T, up, np.zeros((2, 3), np.int64), 4)


@pytest.mark.parametrize("compiled", [True, False])
def test_closed_form_combine_equals_dempster_refinement(compiled, monkeypatch):
    """:meth:`GeometrySource.combine` (its closed form, compiled and in numpy) against the general
    rule (:func:`refine_with_masses` via ``combine_reference``) on every group, on cells whose
    evidence inside the set is zero (the set's mass shared evenly), large and tiny evidence, and
    the 32 ADE20K classes; a group grid that does not fit the evidence is refused."""
    from evmap.mapping.voxel_map import ADE20K_NAMES
    from evmap.perception import geometry_source as gs

    if compiled and not gs.HAVE_NUMBA:
        pytest.skip("numba is not installed")
    monkeypatch.setattr(gs, "HAVE_NUMBA", compiled)
    rng = np.random.default_rng(11)
    geo = GeometrySource(ADE20K_NAMES, SceneLevels(np.array([0.0, 0.0, 1.0]), 0.0, 2.5), 0.5)
    k = len(ADE20K_NAMES)
    e = (rng.gamma(0.5, 4.0, (37, 41, k)) * rng.choice([1e-4, 1.0, 1e3], (37, 41, 1))).astype(np.float32)
    e[:5] = 0.0  # no evidence at all
    floor = np.isin(ADE20K_NAMES, ["floor", "rug"])
    e[5:9][..., floor] = 0.0  # none inside the floor set, some outside it
    groups = rng.integers(-1, 4, (37, 41))
    got, want = geo.combine(e, groups), geo.combine_reference(e, groups)
    assert got.dtype == np.float32 and got.shape == e.shape
    np.testing.assert_allclose(got, want, rtol=2e-7, atol=0)
    # by hand: a floor cell without floor evidence gets K·w / (|A|·(1 − w)) on floor and rug
    row = np.argwhere(groups[5:9] == 0)[0] + (5, 0)
    np.testing.assert_allclose(got[tuple(row)][floor], k * 0.5 / (2 * 0.5), rtol=1e-6)
    np.testing.assert_array_equal(got[groups == -1], e[groups == -1])  # no depth: unchanged
    if compiled:
        with pytest.raises(ValueError, match="do not match the evidence"):
            geo.combine(e, groups[:-1])
