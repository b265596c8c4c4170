"""Dempster–Shafer math, back-projection, the voxel map, fusion rules, map I/O and metrics.

Heavy modules are imported lazily: ``import evmap.mapping.ds`` pulls in numpy only.
"""

from __future__ import annotations

from typing import Any

__all__ = ["VoxelMap", "MapView", "backproject_depth", "transform_points"]


def __getattr__(name: str) -> Any:
    if name in ("VoxelMap", "MapView"):
        from . import voxel_map

        return getattr(voxel_map, name)
    if name in ("backproject_depth", "transform_points"):
        from . import backproject

        return getattr(backproject, name)
    raise AttributeError(f"module 'evmap.mapping' has no attribute {name!r}")
