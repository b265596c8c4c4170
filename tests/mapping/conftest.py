"""Fixtures of the mapping tests."""

from __future__ import annotations

import pytest
from evmap.mapping import kernels, voxel_map


@pytest.fixture(params=["compiled", "numpy"])
def path(request, monkeypatch):
    """Run a test on the compiled kernels and again on the numpy path (``HAVE_NUMBA`` off)."""
    if request.param == "numpy":
        monkeypatch.setattr(kernels, "HAVE_NUMBA", False)
        monkeypatch.setattr(voxel_map, "HAVE_NUMBA", False)
    elif not kernels.HAVE_NUMBA:
        pytest.skip("numba is not installed")
    return request.param
