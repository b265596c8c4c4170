"""A ray-castable scene of labelled triangle meshes (Open3D ``RaycastingScene``).

The synthetic worlds build one of these and render exact depth, labels and normals from it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt


@dataclass(frozen=True)
class RayHits:
    """Result of casting ``(..., 3)`` rays.

    Attributes:
        t: ray parameter of the first hit ``(...)`` float64, in units of the direction length;
            ``inf`` where nothing was hit.
        labels: class id of the hit mesh ``(...)`` int32, −1 where nothing was hit.
        normals: unit normal of the hit triangle, oriented towards the ray origin ``(..., 3)``.
        meshes: index of the hit mesh in insertion order ``(...)`` int64, −1 where nothing was hit.
    """

    t: npt.NDArray[np.float64]
    labels: npt.NDArray[np.int32]
    normals: npt.NDArray[np.float64]
    meshes: npt.NDArray[np.int64]


def rotate_vectors(v: npt.NDArray, R: npt.NDArray) -> npt.NDArray[np.float64]:
    """``R · v`` for vectors ``(..., 3)``, element-wise (a BLAS matmul would leave OpenBLAS threads
    spinning against the torch inference that follows on a small machine)."""
    out = np.empty(v.shape, dtype=np.float64)
    for r in range(3):
        out[..., r] = R[r, 0] * v[..., 0] + R[r, 1] * v[..., 1] + R[r, 2] * v[..., 2]
    return out


class LabelledScene:
    """Triangle meshes with one class id each, for exact ray casting and closest-point queries."""

    def __init__(self) -> None:
        import open3d as o3d

        self._o3d = o3d
        self._scene = o3d.t.geometry.RaycastingScene()
        self._labels: list[int] = []
        self._names: list[str] = []

    def add(self, mesh: object, label: int, name: str = "") -> int:
        """Add a legacy ``open3d.geometry.TriangleMesh`` with class ``label``; returns its index."""
        gid = self._scene.add_triangles(self._o3d.t.geometry.TriangleMesh.from_legacy(mesh))
        if gid != len(self._labels):
            raise RuntimeError(f"unexpected geometry id {gid}")
        self._labels.append(int(label))
        self._names.append(name)
        return gid

    def add_box(self, lo: npt.ArrayLike, hi: npt.ArrayLike, label: int, name: str = "") -> int:
        """Add the axis-aligned box ``lo..hi`` (metres)."""
        lo, hi = np.asarray(lo, float), np.asarray(hi, float)
        box = self._o3d.geometry.TriangleMesh.create_box(*(hi - lo))
        box.translate(lo)
        return self.add(box, label, name)

    def add_cylinder(
        self, center: npt.ArrayLike, radius: float, height: float, label: int, name: str = ""
    ) -> int:
        """Add a vertical (z) cylinder standing on ``center`` (bottom centre)."""
        cyl = self._o3d.geometry.TriangleMesh.create_cylinder(
            radius, height, resolution=24, split=1
        )
        cyl.translate(np.asarray(center, float) + [0.0, 0.0, height / 2])
        return self.add(cyl, label, name)

    def add_sphere(self, center: npt.ArrayLike, radius: float, label: int, name: str = "") -> int:
        """Add a sphere."""
        sph = self._o3d.geometry.TriangleMesh.create_sphere(radius, resolution=16)
        sph.translate(np.asarray(center, float))
        return self.add(sph, label, name)

    @property
    def mesh_labels(self) -> npt.NDArray[np.int32]:
        """Class id of each mesh ``(M,)``."""
        return np.asarray(self._labels, dtype=np.int32)

    def cast(self, origins: npt.ArrayLike, directions: npt.ArrayLike) -> RayHits:
        """Cast rays ``origins + t · directions`` (both ``(..., 3)``, broadcastable)."""
        o = np.broadcast_to(np.asarray(origins, np.float32), np.shape(directions))
        d = np.asarray(directions, np.float32)
        rays = np.concatenate([o, d], axis=-1).reshape(-1, 6)
        res = self._scene.cast_rays(self._o3d.core.Tensor(np.ascontiguousarray(rays)))
        shape = d.shape[:-1]
        t = res["t_hit"].numpy().astype(np.float64).reshape(shape)
        gid = res["geometry_ids"].numpy().astype(np.int64).reshape(shape)
        hit = np.isfinite(t)
        meshes = np.where(hit, gid, -1)
        labels = np.where(hit, self.mesh_labels[np.where(hit, gid, 0)], -1).astype(np.int32)
        n = res["primitive_normals"].numpy().astype(np.float64).reshape(shape + (3,))
        facing = np.sum(n * d, axis=-1, keepdims=True) > 0
        n = np.where(facing, -n, n)
        return RayHits(t, labels, n, meshes)

    def closest(
        self, points: npt.ArrayLike
    ) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.int32]]:
        """Distance ``(N,)`` to the nearest surface and that surface's class id ``(N,)``."""
        q = self._o3d.core.Tensor(
            np.ascontiguousarray(np.asarray(points, np.float32).reshape(-1, 3))
        )
        res = self._scene.compute_closest_points(q)
        nearest = res["points"].numpy().astype(np.float64)
        dist = np.linalg.norm(nearest - np.asarray(points, np.float64).reshape(-1, 3), axis=1)
        return dist, self.mesh_labels[res["geometry_ids"].numpy().astype(np.int64)]
