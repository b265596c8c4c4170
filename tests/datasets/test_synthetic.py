"""Synthetic worlds: exact ground truth, determinism, the paper's stated distributions."""

from __future__ import annotations

import numpy as np
import pytest
from evmap.datasets import DatasetError, open_sequence
from evmap.datasets.range_image import spherical_projection, unproject_range_image
from evmap.mapping.backproject import backproject_depth, transform_points


def test_paper_protocol_distributions():
    seq = open_sequence("synthetic://paper")
    assert len(seq) == 200 and seq.class_names == ("class_0", "class_1", "class_2", "class_3")
    frames = [seq[i] for i in range(20)]
    for f in frames:
        assert f.rgb.shape == (64, 64, 3) and f.evidence.shape == (64, 64, 4)
        assert f.noise_mask.sum() == round(0.3 * 64 * 64)  # exactly 30 % noisy
    e = np.concatenate([f.evidence.reshape(-1, 4) for f in frames])
    y = np.concatenate([f.labels.ravel() for f in frames])
    n = np.concatenate([f.noise_mask.ravel() for f in frames])
    rgb = np.concatenate([f.rgb.reshape(-1, 3) for f in frames]) / 255.0
    true_e = e[np.arange(len(y)), y]
    assert true_e[~n].min() >= 4.0 and true_e[~n].max() <= 6.0
    assert true_e[n].min() >= 0.5 and true_e[n].max() <= 2.0
    others = e.copy()
    others[np.arange(len(y)), y] = np.nan
    assert np.nanmin(others[~n]) >= 0.5 and np.nanmax(others[~n]) <= 1.5
    assert 3.0 <= np.nanmax(others[n], axis=1).min() and np.nanmax(others[n], axis=1).max() <= 5.0
    # noisy pixels are overconfidently wrong, clean pixels right
    assert (e[n].argmax(1) != y[n]).all() and (e[~n].argmax(1) == y[~n]).all()
    assert rgb[~n].min() >= 0.7 - 1 / 255 and rgb[n].max() <= 0.3 + 1 / 255
    assert abs(true_e[~n].mean() - 5.0) < 0.02 and abs(true_e[n].mean() - 1.25) < 0.02
    # every class occurs, in contiguous regions (most pixels share their right neighbour's label)
    assert set(np.unique(y)) == {0, 1, 2, 3}
    lab = frames[0].labels
    assert (lab[:, 1:] == lab[:, :-1]).mean() > 0.8


def test_synthetic_is_deterministic_and_seeded():
    a, b = (
        open_sequence("synthetic://paper?seed=3")[5],
        open_sequence("synthetic://paper", seed=3)[5],
    )
    np.testing.assert_array_equal(a.evidence, b.evidence)
    c = open_sequence("synthetic://paper?seed=4")[5]
    assert not np.array_equal(a.evidence, c.evidence)
    r1, r2 = (
        open_sequence("synthetic://room?n_frames=3&width=64&height=48"),
        open_sequence("synthetic://room", n_frames=3, width=64, height=48),
    )
    np.testing.assert_array_equal(r1[2].rgb, r2[2].rgb)


@pytest.fixture(scope="module")
def room():
    return open_sequence("synthetic://room", n_frames=30, width=160, height=120, num_classes=8)


def test_room_backprojection_lands_on_labelled_surfaces(room):
    assert room.class_names[:6] == ("floor", "wall", "ceiling", "table", "chair", "object")
    assert len(room.class_names) == 8
    seen = set()
    for i in (0, 10, 25):
        f = room[i]
        assert (f.depth_m > 0).all() and (f.labels >= 0).all()  # a closed room: every ray hits
        bp = backproject_depth(
            f.depth_m, f.K, f.world_from_sensor, f.rgb, min_depth_m=0, max_depth_m=100
        )
        dist, label = room.scene.closest(bp.points_world)
        assert dist.max() < 1e-3  # sub-millimetre
        gt = f.labels.ravel()[bp.pixel_index]
        # the nearest surface is the one hit, except within a hair of a seam between meshes
        agree = label == gt
        assert agree.mean() > 0.999
        seen |= set(np.unique(gt).tolist())
    assert {0, 1, 3, 4, 5} <= seen


def test_room_two_frames_agree_after_reprojection(room):
    f0, f1 = room[0], room[3]
    bp = backproject_depth(f0.depth_m, f0.K, f0.world_from_sensor, min_depth_m=0, max_depth_m=100)
    cam1 = (bp.points_world - f1.world_from_sensor[:3, 3]) @ f1.world_from_sensor[:3, :3]
    z = cam1[:, 2]
    u = np.round(f1.K[0, 0] * cam1[:, 0] / z + f1.K[0, 2]).astype(int)
    v = np.round(f1.K[1, 1] * cam1[:, 1] / z + f1.K[1, 2]).astype(int)
    inside = (z > 0) & (u >= 0) & (u < 160) & (v >= 0) & (v < 120)
    visible = inside.copy()
    visible[inside] = np.abs(f1.depth_m[v[inside], u[inside]] - z[inside]) < 0.01  # not occluded
    assert visible.sum() > 5000
    l0 = f0.labels.ravel()[bp.pixel_index[visible]]
    l1 = f1.labels[v[visible], u[visible]]
    assert (l0 == l1).mean() > 0.98  # disagreements only at edges (rounding to the nearest pixel)


def test_room_colours_are_class_textures(room):
    f = room[0]
    # different classes have clearly different mean colours
    means = np.array([f.rgb[f.labels == k].mean(0) for k in np.unique(f.labels)])
    d = np.linalg.norm(means[:, None] - means[None], axis=-1)
    assert d[np.triu_indices(len(means), 1)].min() > 20


def test_room_dark_furniture_and_dim_light():
    base = open_sequence("synthetic://room?n_frames=4&seed=3")[1]
    dark = open_sequence("synthetic://room?n_frames=4&seed=3&furniture=dark")[1]
    dim = open_sequence("synthetic://room?n_frames=4&seed=3&light=0.5")[1]
    np.testing.assert_array_equal(base.labels, dark.labels)  # same layout and view
    np.testing.assert_array_equal(base.depth_m, dim.depth_m)
    furniture = base.labels >= 3  # table, chairs, objects: darker by the factor (8-bit rounding)
    ratio = dark.rgb[furniture].astype(float).sum() / base.rgb[furniture].astype(float).sum()
    assert ratio == pytest.approx(0.22, abs=0.01)
    np.testing.assert_array_equal(dark.rgb[~furniture], base.rgb[~furniture])  # walls, floor kept
    # half the light: every pixel about half as bright (none of the default room saturates)
    lit = base.rgb.astype(float) >= 20
    np.testing.assert_allclose(dim.rgb[lit] / base.rgb[lit], 0.5, atol=0.03)


def test_room_rejects_bad_options():
    with pytest.raises(DatasetError, match="num_classes"):
        open_sequence("synthetic://room?num_classes=3")
    with pytest.raises(DatasetError, match="furniture"):
        open_sequence("synthetic://room?furniture=plaid")
    with pytest.raises(DatasetError, match="light"):
        open_sequence("synthetic://room?light=0")
    with pytest.raises(DatasetError, match="unknown synthetic"):
        open_sequence("synthetic://nowhere")


def test_street_lidar_points_on_surfaces_with_labels():
    seq = open_sequence("synthetic://street-lidar", n_frames=5)
    f = seq[4]
    assert 100_000 < len(f.points) <= 64 * 2048
    assert set(np.unique(f.labels)) >= {0, 1, 2, 3, 4, 6}
    assert f.intensity.min() >= 0 and f.intensity.max() <= 1
    bp = transform_points(f.points, f.world_from_sensor)
    dist, label = seq.scene.closest(bp.points_world)
    assert np.quantile(dist, 0.999) < 2e-3  # float32 ray casting at tens of metres
    assert (label == f.labels).mean() > 0.995
    np.testing.assert_allclose(
        f.world_from_sensor[:3, 3], [4.0, 0.6 * np.sin(2 * np.pi * 4 / 60) - 1.2, 1.73]
    )


def test_spherical_projection_round_trip():
    f = open_sequence("synthetic://street-lidar", n_frames=1)[0]
    proj = spherical_projection(f.points)
    assert proj.index.shape == (64, 2048)
    # gather(scatter(x)) is x for every point that owns its pixel
    ids = np.arange(len(f.points))
    back = proj.to_points(proj.to_image(ids, fill=-1))
    owners = back == ids
    assert owners.mean() > 0.9
    # the pixel kept is the nearest point in it
    r = np.linalg.norm(f.points, axis=1)
    assert (r[back] <= r + 1e-6).all()
    # unprojecting the range image gives points within the angular quantisation of the originals
    xyz = unproject_range_image(proj.range_m)
    err = np.linalg.norm(xyz[proj.rows[owners], proj.cols[owners]] - f.points[owners], axis=1)
    pix = np.radians(28.0 / 64) * r[owners]  # one vertical pixel at that range
    assert (err <= 1.5 * pix + 1e-3).mean() > 0.99
