"""Tiled maps: a map stored as one ``.npz`` per spatial tile plus an ``index.json``, for maps larger
than one node's memory (``map-build --workers N --shards S``).

A tile is a cube of ``tile_voxels³`` voxels; tile ``(tx, ty, tz)`` holds the voxels whose integer
coordinates ``ijk`` satisfy ``⌊ijk / tile_voxels⌋ = (tx, ty, tz)`` (negative coordinates included).
Tiles partition the keys, so the tiled map is the plain map cut into pieces: merging every tile
gives it back exactly. ``index.json`` records the settings (voxel size, classes, rule, policy), the
total ``n_integrations`` and, per tile, its file, voxel count and bounds in metres.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import numpy as np
from evmap.base.files import atomic_write

from .map_files import MapFileError
from .voxel_map import VoxelMap, unpack_keys

INDEX = "index.json"
PER_VOXEL = ("keys", "state", "n_obs", "color", "alpha_sum", "source_conflict_sum")


def tile_coords(keys: np.ndarray, tile_voxels: int) -> np.ndarray:
    """``(N, 3)`` int64 tile coordinates of voxel ``keys (N,)``."""
    return np.floor_divide(unpack_keys(keys), int(tile_voxels))


def split_by_tile(arrays: dict, tile_voxels: int) -> dict[tuple[int, int, int], dict]:
    """A map's :meth:`VoxelMap.to_arrays` cut into one arrays dict per tile (keys stay sorted;
    ``n_integrations`` is 0 in the pieces: the index keeps the total)."""
    keys = arrays["keys"]
    if not len(keys):
        return {}
    tiles = tile_coords(keys, tile_voxels)
    uniq, inverse = np.unique(tiles, axis=0, return_inverse=True)
    inverse = inverse.reshape(-1)
    order = np.argsort(inverse, kind="stable")  # stable: keys stay sorted inside each tile
    bounds = np.searchsorted(inverse[order], np.arange(len(uniq) + 1))
    out = {}
    for t, (a, b) in enumerate(zip(bounds[:-1], bounds[1:])):
        rows = order[a:b]
        piece = {k: v for k, v in arrays.items() if k not in PER_VOXEL}
        piece.update({k: arrays[k][rows] for k in PER_VOXEL if k in arrays})
        piece["n_integrations"] = np.array(0)
        out[tuple(int(c) for c in uniq[t])] = piece
    return out


def tile_name(tile: tuple[int, int, int]) -> str:
    return "tile_{}_{}_{}.npz".format(*tile)


def merge_into_file(path: Path, vm: VoxelMap) -> VoxelMap:
    """Add ``vm`` to the tile stored at ``path`` (created when absent), atomically; returns the
    tile now on disk."""
    if path.is_file():
        on_disk = VoxelMap.load(path)
        on_disk.merge(vm)
        vm = on_disk
    vm.save(path)
    return vm


def tile_entry(tile: tuple[int, int, int], vm: VoxelMap) -> dict:
    """The index entry of a tile: file, voxels, bounds (voxel corners, metres)."""
    ijk = unpack_keys(vm.to_arrays()["keys"])
    s = vm.voxel_size_m
    return {"tile": list(tile), "file": tile_name(tile), "voxels": len(vm),
            "bounds_min_m": (ijk.min(0) * s).tolist() if len(vm) else None,
            "bounds_max_m": ((ijk.max(0) + 1) * s).tolist() if len(vm) else None}  # fmt: skip


def write_index(
    folder: Path, settings: VoxelMap, tile_voxels: int, n_integrations: int, entries: list[dict]
) -> Path:
    """Write ``folder/index.json`` for ``entries`` (see :func:`tile_entry`)."""
    index = {"format": "evmap-tiled-map", "voxel_size_m": settings.voxel_size_m,
             "class_names": list(settings.class_names), "fusion": settings.fusion, "policy": settings.policy,
             "tile_voxels": int(tile_voxels), "tile_size_m": tile_voxels * settings.voxel_size_m,
             "n_integrations": int(n_integrations), "voxels": int(sum(e["voxels"] for e in entries)),
             "tiles": sorted(entries, key=lambda e: e["tile"])}  # fmt: skip
    with atomic_write(folder / INDEX, "w") as fh:
        json.dump(index, fh, indent=1)
    return folder / INDEX


def is_tiled(path: str | Path) -> bool:
    p = Path(path)
    return (p.is_dir() and (p / INDEX).is_file()) or p.name == INDEX


def read_index(path: str | Path) -> tuple[Path, dict]:
    """``(folder, index)`` of a tiled map given its folder or its ``index.json``."""
    p = Path(path)
    folder = p if p.is_dir() else p.parent
    try:
        index = json.loads((folder / INDEX).read_text())
        if index.get("format") != "evmap-tiled-map":
            raise ValueError("not an evmap tiled map")
        index["tiles"]  # noqa: B018 - presence check
    except (OSError, ValueError, KeyError) as exc:
        raise MapFileError(f"{folder / INDEX}: unreadable tiled-map index ({exc})") from None
    return folder, index


def iter_tiles(path: str | Path) -> Iterator[VoxelMap]:
    """The tiles of a tiled map, one at a time (memory: one tile)."""
    folder, index = read_index(path)
    for entry in index["tiles"]:
        vm = VoxelMap.load(folder / entry["file"])
        if (vm.voxel_size_m, list(vm.class_names), vm.fusion) != (
            index["voxel_size_m"],
            index["class_names"],
            index["fusion"],
        ):
            raise MapFileError(
                f"{folder / entry['file']}: tile settings differ from {folder / INDEX}"
            )
        yield vm


def load_tiled(path: str | Path) -> VoxelMap:
    """The whole map of a tiled map (for maps that fit in memory)."""
    _, index = read_index(path)
    out = None
    for vm in iter_tiles(path):
        if out is None:
            out = vm
        else:
            out.merge(vm)
    if out is None:
        out = VoxelMap(index["voxel_size_m"], len(index["class_names"]), index["fusion"], index["policy"],
                       index["class_names"])  # fmt: skip
    out.n_integrations = int(index["n_integrations"])
    return out


def write_tiled_ply(path: str | Path, out: str | Path, with_probs: bool = False) -> int:
    """One PLY of a tiled map written tile by tile (memory: one tile); returns the voxels written."""
    from .map_files import write_ply_parts

    _, index = read_index(path)
    tiles = iter_tiles(path)

    def parts():
        for vm in tiles:
            fields, comments = vm.ply_fields(with_probs)
            yield fields, comments

    return write_ply_parts(out, parts(), int(index["voxels"]))
