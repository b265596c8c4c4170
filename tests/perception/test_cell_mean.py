"""The mean α of each network cell (grid ``network``): the compiled sums are numpy's bincount,
bit for bit, on the image sizes and grids of the shipped networks and on skewed ones."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from evmap.perception import perceiver
from evmap.perception.perceiver import _cell_mean, cell_index


@pytest.mark.parametrize("image, grid", [((480, 640), (96, 128)), ((680, 1200), (128, 128)), ((7, 1), (3, 1)),
                                         ((1, 301), (1, 17))])  # fmt: skip
def test_compiled_cell_means_are_numpys(image, grid, monkeypatch):
    if not perceiver.HAVE_NUMBA:
        pytest.skip("numba is not installed")
    rng = np.random.default_rng(sum(image))
    cells = cell_index(image, grid)
    alpha = torch.from_numpy(rng.random(image).astype(np.float32))
    e = torch.zeros(*grid, 4)
    got = _cell_mean(alpha, cells, e)
    monkeypatch.setattr(perceiver, "HAVE_NUMBA", False)
    want = _cell_mean(alpha, cells, e)
    assert got.shape == (*grid, 1) and np.array_equal(got.numpy(), want.numpy())
    # by hand: the first cell's pixels
    first = alpha.numpy()[cells == 0]
    assert got[0, 0, 0] == pytest.approx(float(first.astype(np.float64).mean()), rel=1e-6)
