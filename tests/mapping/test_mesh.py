"""The TSDF and the semantic mesh: a generated room of boxes meshed onto its true planes with its
true classes, the vertex rule against a hand-built map, the PLY through Open3D, and the TSDF's
save/restore and merge equalities."""

from __future__ import annotations

import numpy as np
import pytest
from evmap.mapping.ds import evidence_to_bpa
from evmap.mapping.mesh import SemanticMesh, semantic_mesh, vertex_voxels
from evmap.mapping.tsdf import TriangleMesh, TSDFError, TSDFVolume, merge_arrays
from evmap.mapping.voxel_map import VoxelMap

TSDF_VOXEL = 0.02


@pytest.fixture(scope="module")
def room():
    """Ten 240×180 frames of the generated room (boxes: table, chairs, objects in walls, floor
    and ceiling), their exact depth and labels."""
    from evmap.datasets.synthetic_room import RoomDataset

    seq = RoomDataset(n_frames=10, width=240, height=180, seed=3)
    return seq, [seq[i] for i in range(len(seq))]


def _integrate(frames, volume: TSDFVolume) -> TSDFVolume:
    for f in frames:
        volume.integrate(f.depth_m, f.K, f.world_from_sensor, f.rgb)
    return volume


def test_room_of_boxes_mesh_lies_on_the_planes_with_their_classes(room):
    """The map fed the true labels (one-hot evidence): the mesh's vertices lie on the scene's
    surfaces (median within a tenth of a TSDF voxel, 97 % within half a voxel; depth
    discontinuities leave a few off) and carry their surfaces' classes (≥ 97 %; the rest sit on
    class borders, where the nearest 5 cm voxel may be the neighbour's)."""
    from evmap.mapping.backproject import backproject_depth

    seq, frames = room
    k = len(seq.class_names)
    volume = _integrate(frames, TSDFVolume(TSDF_VOXEL, 4 * TSDF_VOXEL))
    vm = VoxelMap(0.05, k, class_names=seq.class_names)
    for f in frames:
        bp = backproject_depth(f.depth_m, f.K, f.world_from_sensor, None, 1, 0.1, 8.0)
        lab = f.labels.reshape(-1)[bp.pixel_index]
        ev = np.zeros((len(lab), k), np.float32)
        ev[np.arange(len(lab)), lab] = 10.0
        vm.integrate(bp.points_world, evidence_to_bpa(ev), np.ones(len(lab), np.float32))
    mesh = semantic_mesh(volume.extract(), vm.decode(), seq.class_names, 0.05, TSDF_VOXEL, 4 * TSDF_VOXEL)
    assert len(mesh.triangles) > 50_000
    dist, cls = seq.scene.closest(mesh.vertices)
    assert np.median(dist) <= 0.1 * TSDF_VOXEL
    assert (dist <= TSDF_VOXEL / 2).mean() >= 0.97
    assert mesh.observed.mean() >= 0.999
    assert (mesh.labels == cls).mean() >= 0.97
    # the floor's vertices lie at z = 0 (the plane the room was built on)
    floor = (mesh.labels == seq.class_names.index("floor")) & (cls == seq.class_names.index("floor"))
    assert abs(float(np.median(mesh.vertices[floor, 2]))) <= 0.1 * TSDF_VOXEL


def _hand_map():
    """Voxels of 0.5 m: A at (0, 0, 0) observed as class 0 twice, B at (2, 0, 0) as class 1 once."""
    vm = VoxelMap(0.5, 2, class_names=("a", "b"), track_alpha=True)
    e = np.array([[4.0, 0.0], [0.0, 2.0]], np.float32)
    vm.integrate(np.array([[0.25, 0.25, 0.25], [1.25, 0.25, 0.25]]), evidence_to_bpa(e),
                 np.array([1.0, 0.5], np.float32))  # fmt: skip
    vm.integrate(np.array([[0.1, 0.2, 0.3]]), evidence_to_bpa(e[:1]), np.array([0.5], np.float32))
    return vm


def test_vertex_rule_by_hand():
    vm = _hand_map()
    view = vm.decode()  # ordered by key: A (i = 0) before B (i = 2)
    assert list(view.labels) == [0, 1]
    vertices = np.array([
        [0.25, 0.25, 0.25],   # inside A
        [0.95, 0.25, 0.25],   # in the empty voxel (1, 0, 0): B's centre 0.3 away, A's 0.7
        [0.75, 0.25, 0.25],   # the same voxel, midway (0.5 each): the first of equals in (dx, dy, dz) order, A (dx = −1)
        [0.55, 0.95, 0.25],   # in (1, 1, 0): A at (−1, −1, 0) is nearer than B at (+1, −1, 0)
        [2.75, 0.25, 0.25],   # (5, 0, 0): no occupied voxel among the 27
    ], np.float32)  # fmt: skip
    np.testing.assert_array_equal(vertex_voxels(view, vertices, 0.5), [0, 1, 0, 0, -1])
    tri = TriangleMesh(vertices, np.array([[0, 1, 2], [2, 3, 4]], np.int32), np.zeros((5, 3), np.uint8))
    m = semantic_mesh(tri, view, vm.class_names, 0.5, 0.02, 0.08)
    np.testing.assert_array_equal(m.labels, [0, 1, 0, 0, -1])
    # A's masses; mean α (1 + 0.5) / 2 (the α integrate was told: the masses are given as they are)
    np.testing.assert_allclose(m.belief[:4], view.belief[[0, 1, 0, 0]], rtol=0, atol=0)
    np.testing.assert_allclose(m.mean_alpha, [0.75, 0.5, 0.75, 0.75, 0.0])
    np.testing.assert_array_equal(m.n_obs, [2, 1, 2, 2, 0])
    assert m.ignorance[4] == 1.0 and m.belief[4] == 0.0 and m.conflict[4] == 0.0
    np.testing.assert_allclose(m.probs[4], [0.5, 0.5])
    np.testing.assert_allclose(m.probs[1], view.probs[1])
    # B alone: evidence 2 on b, S = 2 + K = 4: m(b) = 1/2, u = 1/2
    np.testing.assert_allclose([m.belief[1], m.ignorance[1]], [0.5, 0.5], rtol=1e-6)
    rgb = m.class_colors(np.array([[255, 0, 0], [0, 255, 0]], np.uint8))
    np.testing.assert_array_equal(rgb[[0, 1, 4]], [[255, 0, 0], [0, 255, 0], [128, 128, 128]])


def test_mesh_ply_round_trip_through_open3d(tmp_path):
    import open3d as o3d

    vm = _hand_map()
    vertices = np.array([[0.25, 0.25, 0.25], [0.95, 0.25, 0.25], [0.55, 0.95, 0.25], [2.75, 0.25, 0.25]], np.float32)
    tri = TriangleMesh(vertices, np.array([[0, 1, 2], [1, 3, 2]], np.int32),
                       np.array([[10, 20, 30], [40, 50, 60], [70, 80, 90], [1, 2, 3]], np.uint8))  # fmt: skip
    m = semantic_mesh(tri, vm.decode(), ("a b", "c"), 0.5, 0.02, 0.08)
    path = tmp_path / "mesh.ply"
    assert m.to_ply(path, colors="image", with_probs=True) == 2
    legacy = o3d.io.read_triangle_mesh(str(path))
    np.testing.assert_allclose(np.asarray(legacy.vertices), vertices, atol=1e-7)
    np.testing.assert_array_equal(np.asarray(legacy.triangles), [[0, 1, 2], [1, 3, 2]])
    np.testing.assert_allclose(np.asarray(legacy.vertex_colors) * 255, tri.colors, atol=1e-4)
    points = o3d.t.io.read_point_cloud(str(path)).point
    fields, _ = m.ply_fields("image", True)
    for name, values in fields.items():
        if name in "xyz" or name in ("red", "green", "blue"):
            continue
        np.testing.assert_array_equal(points[name].numpy().reshape(-1), values, err_msg=name)
    header = path.read_bytes().split(b"end_header")[0].decode()
    assert "comment evmap classes 2 0:a_b 1:c" in header
    assert "element face 2" in header and "property list uchar int vertex_indices" in header
    assert [ln.split()[-1] for ln in header.splitlines() if ln.startswith("property float prob_")] == ["prob_0", "prob_1"]


def test_tsdf_resume_and_merge_equal_one_volume(room):
    """Saved and restored mid-way, the volume continues bit for bit; two volumes of disjoint
    frames merge into the one volume of all frames (weights exactly, distances and colours to
    float rounding) and give its mesh."""
    _, frames = room
    full = _integrate(frames, TSDFVolume(TSDF_VOXEL, 0.08))
    half = TSDFVolume.from_arrays(_integrate(frames[:5], TSDFVolume(TSDF_VOXEL, 0.08)).to_arrays())
    _integrate(frames[5:], half)
    a, b = full.to_arrays(), half.to_arrays()
    for name in ("keys", "tsdf", "weight", "color"):
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)
    assert half.frames == full.frames == 10
    first, second = _integrate(frames[::2], TSDFVolume(TSDF_VOXEL, 0.08)), _integrate(frames[1::2], TSDFVolume(TSDF_VOXEL, 0.08))
    merged = first.merge(second).to_arrays()
    np.testing.assert_array_equal(merged["keys"], a["keys"])
    np.testing.assert_array_equal(merged["weight"], a["weight"])
    seen = a["weight"] > 0
    np.testing.assert_allclose(merged["tsdf"][seen], a["tsdf"][seen], atol=2e-6)
    np.testing.assert_allclose(merged["color"][seen[..., 0]], a["color"][seen[..., 0]], atol=1e-3)
    m_full, m_merged = full.extract(), TSDFVolume.from_arrays(merged).extract()
    assert abs(len(m_full) - len(m_merged)) <= 1e-3 * len(m_full)
    assert merged["frames"] == 10


def test_merge_is_the_weighted_mean_by_hand():
    """One shared block, one block each: weights 1 and 3 with distances 0.2 and −0.2 merge to
    weight 4 and distance (0.2 − 0.6) / 4 = −0.1; a voxel neither saw stays unseen."""
    r = 8

    def part(keys, w, t, c):
        n = len(keys)
        return {"keys": np.array(keys, np.int32), "weight": np.full((n, r, r, r, 1), w, np.float32),
                "tsdf": np.full((n, r, r, r, 1), t, np.float32), "color": np.full((n, r, r, r, 3), c, np.float32),
                "voxel_size_m": 0.02, "truncation_m": 0.08, "max_depth_m": 8.0, "frames": 1}  # fmt: skip

    a, b = part([[0, 0, 0], [5, -1, 2]], 1.0, 0.2, 10.0), part([[0, 0, 0], [-3, 0, 0]], 3.0, -0.2, 50.0)
    a["weight"][0, 1, 2, 3, 0] = b["weight"][0, 1, 2, 3, 0] = 0.0
    m = merge_arrays([a, b])
    np.testing.assert_array_equal(m["keys"], [[-3, 0, 0], [0, 0, 0], [5, -1, 2]])
    np.testing.assert_allclose(m["weight"][1, 0, 0, 0], [4.0])
    np.testing.assert_allclose(m["tsdf"][1, 0, 0, 0], [-0.1], rtol=1e-6)
    np.testing.assert_allclose(m["color"][1, 0, 0, 0], [40.0] * 3, rtol=1e-6)
    assert m["weight"][1, 1, 2, 3, 0] == 0.0
    np.testing.assert_allclose([m["tsdf"][0, 0, 0, 0, 0], m["tsdf"][2, 0, 0, 0, 0]], [-0.2, 0.2], rtol=1e-6)
    assert m["frames"] == 2
    assert len(TSDFVolume.from_arrays(m)) == 3


def test_tsdf_refusals_and_empty_volume():
    with pytest.raises(TSDFError, match=r"TSDF voxel 0.1 m is larger than its truncation 0.05 m"):
        TSDFVolume(0.1, 0.05)
    a, b = TSDFVolume(0.02, 0.08), TSDFVolume(0.02, 0.1)
    with pytest.raises(TSDFError, match="truncation 0.08 vs 0.1 m"):
        a.merge(b)
    with pytest.raises(TSDFError, match="t.npz: TSDF arrays lack weight"):
        TSDFVolume.from_arrays({k: v for k, v in a.to_arrays().items() if k != "weight"}, "t.npz")
    empty = TSDFVolume(0.02, 0.08)
    empty.integrate(np.full((4, 4), np.nan, np.float32), np.eye(3), np.eye(4))
    assert len(empty.extract()) == 0 and empty.frames == 1 and len(empty) == 0
    restored = TSDFVolume.from_arrays(empty.to_arrays())
    assert len(restored) == 0 and restored.frames == 1
    with pytest.raises(TSDFError, match="finite 4×4"):
        TSDFVolume(0.02, 0.08).integrate(np.ones((4, 4), np.float32), np.eye(3), np.full((4, 4), np.nan))
    assert isinstance(semantic_mesh(empty.extract(), _hand_map().decode(), ("a", "b"), 0.5, 0.02, 0.08), SemanticMesh)
