"""The compiled back-projection against the numpy one: the same points to the bit, the same
pixels, colours and counts, on a frame with every kind of invalid depth and at several strides."""

from __future__ import annotations

import numpy as np
import pytest
from evmap.mapping import backproject as bp
from evmap.mapping.kernels import HAVE_NUMBA


@pytest.mark.skipif(not HAVE_NUMBA, reason="the compiled path needs numba")
@pytest.mark.parametrize("stride", [1, 2, 3])
def test_compiled_backprojection_equals_numpy(monkeypatch, stride):
    rng = np.random.default_rng(stride)
    h, w = 97, 131  # odd sizes: strides that do not divide them
    depth = rng.uniform(-1, 9, (h, w)).astype(np.float32)
    depth[rng.random((h, w)) < 0.1] = np.nan
    depth[0, :6] = [np.inf, -np.inf, 0.0, np.float32(0.1), 8.0, np.nextafter(np.float32(8), 9)]
    K = np.array([[525.0, 0, 64.3], [0, 530.0, 47.9], [0, 0, 1]])
    T = np.eye(4)
    T[:3, :3] = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    T[:3, 3] = [1.5, -2.0, 0.3]
    rgb = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    for colours in (rgb, None):
        fast = bp.backproject_depth(depth, K, T, colours, stride, 0.1, 8.0)
        monkeypatch.setattr(bp, "HAVE_NUMBA", False)
        ref = bp.backproject_depth(depth, K, T, colours, stride, 0.1, 8.0)
        monkeypatch.setattr(bp, "HAVE_NUMBA", True)
        np.testing.assert_array_equal(fast.points_world, ref.points_world)
        np.testing.assert_array_equal(fast.pixel_index, ref.pixel_index)
        assert (fast.n_invalid, fast.n_out_of_range) == (ref.n_invalid, ref.n_out_of_range)
        if colours is None:
            assert fast.colors is None and ref.colors is None
        else:
            np.testing.assert_array_equal(fast.colors, ref.colors)
    assert ref.n_invalid > 0 and ref.n_out_of_range > 0 and len(ref.points_world) > 0
    with pytest.raises(ValueError):  # a colour image of another size is refused
        bp.backproject_depth(depth, K, T, rgb[:-1], stride)
