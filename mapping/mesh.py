"""The semantic mesh: the TSDF's surface (:mod:`evmap.mapping.tsdf`) carrying, at each vertex, the
evidential map's class, belief, ignorance, conflict, trust and observation count.

**The vertex rule** (:func:`vertex_voxels`): a vertex takes the attributes of the map voxel that
contains it; where the map holds no such voxel (the map's pixels are sparser than the TSDF's, or
the surface passes a voxel's corner), of the occupied voxel among the 26 around it whose centre is
nearest the vertex (the first in ``(dx, dy, dz)`` order among equals); where none of the 27 is
occupied, the vertex is *unobserved*: label −1, belief 0, ignorance 1, conflict 0, mean α 0,
n_obs 0 and uniform probabilities. Masses are not interpolated: a vertex shows exactly one voxel's
masses, so the mesh and ``map.ply`` agree voxel for voxel.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt

from .map_files import classes_comment, write_mesh_ply
from .tsdf import TriangleMesh
from .voxel_map import MapView, pack_keys, palette_for

#: How a mesh's vertices are coloured in ``mesh.ply``.
MESH_COLORS = ("class", "image")
#: Colour of unobserved vertices (label −1).
UNOBSERVED_RGB = (128, 128, 128)
_OFFSETS = np.array([(dx, dy, dz) for dx in (-1, 0, 1) for dy in (-1, 0, 1) for dz in (-1, 0, 1)
                     if (dx, dy, dz) != (0, 0, 0)], np.int64)  # fmt: skip


def vertex_voxels(view: MapView, vertices: npt.ArrayLike, voxel_size_m: float) -> npt.NDArray[np.int64]:
    """The row of ``view`` (ordered by key, as :meth:`VoxelMap.decode` gives it) whose voxel each
    vertex ``(V, 3)`` (metres) takes by the module's rule; ``(V,)`` int64, −1 where unobserved."""
    v = np.asarray(vertices, np.float64).reshape(-1, 3)
    ijk = np.floor(v / voxel_size_m).astype(np.int64)
    rows = _rows(view.keys, pack_keys(ijk))
    miss = np.flatnonzero(rows < 0)
    if len(miss) == 0 or len(view) == 0:
        return rows
    cand_ijk = ijk[miss, None, :] + _OFFSETS[None]  # (m, 26, 3)
    cand = _rows(view.keys, pack_keys(cand_ijk.reshape(-1, 3))).reshape(len(miss), len(_OFFSETS))
    centres = (cand_ijk + 0.5) * voxel_size_m
    d2 = ((centres - v[miss, None, :]) ** 2).sum(-1)
    d2[cand < 0] = np.inf
    best = np.argmin(d2, axis=1)  # the first of equals, in offset order
    found = np.isfinite(d2[np.arange(len(miss)), best])
    rows[miss[found]] = cand[np.flatnonzero(found), best[found]]
    return rows


def _rows(sorted_keys: np.ndarray, keys: np.ndarray) -> np.ndarray:
    pos = np.searchsorted(sorted_keys, keys)
    pos = np.minimum(pos, max(len(sorted_keys) - 1, 0))
    hit = (sorted_keys[pos] == keys) if len(sorted_keys) else np.zeros(len(keys), bool)
    return np.where(hit, pos, -1).astype(np.int64)


@dataclass(frozen=True)
class SemanticMesh:
    """A triangle mesh whose vertices carry the map's voxels (V vertices, F triangles, K classes).

    Attributes:
        vertices: ``(V, 3)`` float32, metres, world frame.
        triangles: ``(F, 3)`` int32.
        labels: ``(V,)`` int32 class index, −1 where unobserved.
        belief, ignorance, conflict, mean_alpha: ``(V,)`` float32 in [0, 1] (as ``map.ply``'s).
        n_obs: ``(V,)`` int32 fused observations of the voxel.
        probs: ``(V, K)`` float32 expected class probabilities.
        image_colors: ``(V, 3)`` uint8 mean image colour (the TSDF's).
        class_names: the map's classes; ``voxel_size_m``: the TSDF's voxel; ``map_voxel_size_m``;
        ``truncation_m``.
        confidence: ``(V,)`` float32, the voxel's calibrated P(label right) (as ``map.ply``'s;
            0 where unobserved; None: ``belief``).
    """

    vertices: npt.NDArray[np.float32]
    triangles: npt.NDArray[np.int32]
    labels: npt.NDArray[np.int32]
    belief: npt.NDArray[np.float32]
    ignorance: npt.NDArray[np.float32]
    conflict: npt.NDArray[np.float32]
    mean_alpha: npt.NDArray[np.float32]
    n_obs: npt.NDArray[np.int32]
    probs: npt.NDArray[np.float32]
    image_colors: npt.NDArray[np.uint8]
    class_names: tuple[str, ...]
    voxel_size_m: float
    map_voxel_size_m: float
    truncation_m: float
    confidence: npt.NDArray[np.float32] | None = None

    def __len__(self) -> int:
        return len(self.vertices)

    @property
    def observed(self) -> npt.NDArray[np.bool_]:
        """``(V,)`` the vertices that took a voxel."""
        return self.labels >= 0

    def class_colors(self, palette: np.ndarray | None = None) -> npt.NDArray[np.uint8]:
        """``(V, 3)`` uint8: each vertex's class colour (grey where unobserved)."""
        pal = palette_for(self.class_names) if palette is None else np.asarray(palette, np.uint8)
        rgb = np.tile(np.array(UNOBSERVED_RGB, np.uint8), (len(self), 1))
        ok = self.observed
        rgb[ok] = pal[self.labels[ok]]
        return rgb

    def ply_fields(self, colors: str = "class", with_probs: bool = False) -> tuple[dict[str, np.ndarray], list[str]]:
        """The vertex properties and header comments of :meth:`to_ply`."""
        if colors not in MESH_COLORS:
            raise ValueError(f"mesh colours must be one of {', '.join(MESH_COLORS)}, not {colors!r}")
        rgb = self.class_colors() if colors == "class" else self.image_colors
        v = self.vertices
        fields: dict[str, np.ndarray] = {
            "x": v[:, 0], "y": v[:, 1], "z": v[:, 2],
            "red": rgb[:, 0], "green": rgb[:, 1], "blue": rgb[:, 2],
            "label": self.labels, "belief": self.belief, "ignorance": self.ignorance, "conflict": self.conflict,
            "mean_alpha": self.mean_alpha, "n_obs": self.n_obs,
            "confidence": self.belief if self.confidence is None else self.confidence,
        }  # fmt: skip
        if with_probs:
            for k in range(self.probs.shape[1]):
                fields[f"prob_{k}"] = np.ascontiguousarray(self.probs[:, k])
        comments = [
            "evmap semantic mesh (marching cubes on the TSDF)",
            classes_comment(self.class_names),
            f"evmap tsdf_voxel_size_m {self.voxel_size_m:g} truncation_m {self.truncation_m:g}",
            f"evmap map_voxel_size_m {self.map_voxel_size_m:g}",
            "evmap vertex rule: the map voxel containing the vertex, else the nearest occupied of its 26 "
            "neighbours, else unobserved (label -1, ignorance 1)",
            f"evmap colours {colors}; units x y z metres; belief ignorance conflict mean_alpha confidence in [0, 1]; "
            "label = class index; n_obs = fused observations",
        ]
        return fields, comments

    def to_ply(self, path: str | Path, colors: str = "class", with_probs: bool = False) -> int:
        """Write a binary PLY with a ``vertex`` element (the fields of :meth:`ply_fields`) and a
        ``face`` element (``vertex_indices``); returns the triangle count."""
        fields, comments = self.ply_fields(colors, with_probs)
        write_mesh_ply(path, fields, self.triangles, comments)
        return len(self.triangles)


def semantic_mesh(mesh: TriangleMesh, view: MapView, class_names: tuple[str, ...], map_voxel_size_m: float,
                  voxel_size_m: float, truncation_m: float) -> SemanticMesh:  # fmt: skip
    """``mesh``'s vertices with the attributes of ``view``'s voxels (the module's vertex rule)."""
    rows = vertex_voxels(view, mesh.vertices, map_voxel_size_m)
    ok = rows >= 0
    r = rows[ok]
    n, k = len(rows), len(class_names)

    def take(values, fill, dtype):
        out = np.full(n, fill, dtype)
        if values is not None:
            out[ok] = values[r]
        return out

    probs = np.full((n, k), 1.0 / max(k, 1), np.float32)
    probs[ok] = view.probs[r]
    return SemanticMesh(
        mesh.vertices, mesh.triangles, take(view.labels, -1, np.int32), take(view.belief, 0.0, np.float32),
        take(view.ignorance, 1.0, np.float32), take(np.nan_to_num(view.conflict), 0.0, np.float32),
        take(view.mean_alpha, 0.0, np.float32), take(view.n_obs, 0, np.int32), probs, mesh.colors,
        tuple(class_names), float(voxel_size_m), float(map_voxel_size_m), float(truncation_m),
        take(view.confidence, 0.0, np.float32))  # fmt: skip


def mesh_of(volume, voxel_map, min_weight: float = 1.0) -> SemanticMesh:
    """The semantic mesh of a :class:`~evmap.mapping.tsdf.TSDFVolume` and a
    :class:`~evmap.mapping.voxel_map.VoxelMap` now: marching cubes over the voxels integrated at
    least ``min_weight`` times, each vertex with its map voxel (the module's rule)."""
    return semantic_mesh(volume.extract(min_weight), voxel_map.decode(), voxel_map.class_names,
                         voxel_map.voxel_size_m, volume.voxel_size_m, volume.truncation_m)  # fmt: skip


def mesh_from_files(map_path: str | Path, tsdf_path: str | Path | None = None, min_weight: float = 1.0) -> SemanticMesh:
    """The semantic mesh of a saved run: ``map.npz`` and the ``tsdf.npz`` beside it (or
    ``tsdf_path``). ``MapFileError`` naming the file when either is missing or corrupt."""
    from .map_files import MapFileError, load_npz
    from .tsdf import TSDFError, TSDFVolume
    from .voxel_map import VoxelMap

    map_path = Path(map_path)
    tsdf_path = map_path.with_name("tsdf.npz") if tsdf_path is None else Path(tsdf_path)
    if not tsdf_path.is_file():
        raise MapFileError(f"{tsdf_path}: no TSDF beside the map (build it with map-build --mesh)")
    voxel_map = VoxelMap.load(map_path)
    try:
        volume = TSDFVolume.from_arrays(load_npz(tsdf_path), str(tsdf_path))
    except TSDFError as exc:
        raise MapFileError(str(exc)) from None
    return mesh_of(volume, voxel_map, min_weight)
