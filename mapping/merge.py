"""Merging maps of separate recordings or robots (``map-merge``).

Maps fused with an additive rule (``dempster``, ``cumulative``, ``bayes``, ``vote``) are sums of
their observations' states (``cautious``: sums, and a per-class max), so merging maps in the same
world frame is exact and independent of order (:meth:`VoxelMap.merge`). Maps in different frames are first moved by a rigid transform:
every voxel is re-binned by its *centre* into the voxel of the target grid that the moved centre
falls in (voxels landing together are summed). That is approximate — a voxel's evidence moves
whole rather than being re-split between the up to eight voxels it overlaps — and exact only for
transforms that map the grid onto itself (translations by whole voxels, 90° turns about an axis).
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from .fusion import max_columns
from .voxel_map import VoxelMap, unpack_keys, voxel_keys


def check_mergeable(maps: list[VoxelMap], names: list[str]) -> None:
    """``ValueError`` naming the first map whose voxel size, classes, fusion rule or policy differ
    from the first map's, or that uses the order-dependent ``recursive`` rule."""
    first = maps[0]
    for vm, name in zip(maps, names):
        if vm.fusion == "recursive":
            raise ValueError(
                f"{name}: fusion 'recursive' depends on the order of observations; it cannot be merged"
            )
        for what, a, b in (("voxel size", vm.voxel_size_m, first.voxel_size_m),
                           ("classes", vm.class_names, first.class_names),
                           ("fusion rule", vm.fusion, first.fusion), ("policy", vm.policy, first.policy)):  # fmt: skip
            if a != b:
                raise ValueError(
                    f"{name}: {what} {a!r} differs from {names[0]}'s {b!r}; cannot merge"
                )


def rebinned(vm: VoxelMap, target_from_map: npt.ArrayLike) -> VoxelMap:
    """``vm`` moved by the rigid ``target_from_map (4, 4)``: each voxel's state, observation count,
    α sum and colour go to the voxel its moved centre falls in (see the module docstring)."""
    T = np.asarray(target_from_map, np.float64)
    z = vm.to_arrays()
    if not len(z["keys"]):
        return vm.copy()
    centres = (unpack_keys(z["keys"]) + 0.5) * vm.voxel_size_m
    moved = centres @ T[:3, :3].T + T[:3, 3]
    keys, inverse = np.unique(voxel_keys(moved, vm.voxel_size_m), return_inverse=True)
    m = len(keys)

    def summed(a: np.ndarray) -> np.ndarray:
        out = np.zeros((m, *a.shape[1:]), np.float64)
        np.add.at(out, inverse, a)
        return out

    w = z["n_obs"].astype(np.float64)[:, None]
    state = summed(z["state"])
    cols = max_columns(vm.fusion, vm.num_classes)
    if cols is not None:  # the cautious rule's max columns: voxels landing together take the max
        top = np.full((m, cols.stop - cols.start), -np.inf)
        np.maximum.at(top, inverse, z["state"][:, cols].astype(np.float64))
        state[:, cols] = top
    out = dict(z, keys=keys, state=state.astype(np.float32),
               n_obs=summed(z["n_obs"].astype(np.int64)).astype(np.int32))  # fmt: skip
    if "alpha_sum" in z:
        out["alpha_sum"] = summed(z["alpha_sum"]).astype(np.float32)
    if "source_conflict_sum" in z:
        out["source_conflict_sum"] = summed(z["source_conflict_sum"]).astype(np.float32)
    if "color" in z:  # the observation-weighted mean colour of the voxels that land together
        colour = summed(z["color"].astype(np.float64) * w) / np.maximum(summed(w), 1e-9)
        out["color"] = np.clip(np.round(colour), 0, 255).astype(np.uint8)
    return VoxelMap.from_arrays(out, "re-binned map")


def merge_maps(
    maps: list[VoxelMap],
    names: list[str] | None = None,
    transforms: dict[int, npt.ArrayLike] | None = None,
) -> VoxelMap:
    """One map holding every map's observations; ``transforms[i]`` (4, 4) moves map ``i`` into the
    first map's frame before merging. The inputs are not modified."""
    if not maps:
        raise ValueError("merging needs at least one map")
    names = names or [f"map {i}" for i in range(len(maps))]
    check_mergeable(maps, names)
    transforms = transforms or {}
    out = rebinned(maps[0], transforms[0]) if 0 in transforms else maps[0].copy()
    for i, vm in enumerate(maps[1:], 1):
        out.merge(rebinned(vm, transforms[i]) if i in transforms else vm)
    return out
