"""A truncated signed distance field beside the evidential map, for its surface mesh.

:class:`TSDFVolume` integrates depth frames into Open3D's hashed ``VoxelBlockGrid`` (CPU, blocks
of 8³ voxels holding ``tsdf``, ``weight`` and ``color``) and extracts a triangle mesh by marching
cubes. Open3D's integration is a running weighted mean with weight 1 a frame and no cap, so two
volumes of disjoint frames merge exactly by weighted sums (:meth:`TSDFVolume.merge`), and a volume
saved and restored (:meth:`to_arrays`, :meth:`from_arrays`) continues as if never stopped.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

#: Voxels per block edge (Open3D's default).
BLOCK_RESOLUTION = 8
_ATTRS = ("tsdf", "weight", "color")


class TSDFError(ValueError):
    """Bad TSDF settings or state (one line)."""


@dataclass(frozen=True)
class TriangleMesh:
    """A mesh extracted from the TSDF, in a canonical order (vertices sorted by x, y, z; each
    triangle's corners as marching cubes wrote them, triangles sorted), so equal volumes give
    equal meshes.

    Attributes:
        vertices: ``(V, 3)`` float32, metres, world frame.
        triangles: ``(F, 3)`` int32 vertex indices.
        colors: ``(V, 3)`` uint8, the mean image colour the TSDF integrated.
    """

    vertices: npt.NDArray[np.float32]
    triangles: npt.NDArray[np.int32]
    colors: npt.NDArray[np.uint8]

    def __len__(self) -> int:
        return len(self.vertices)


def _empty_mesh() -> TriangleMesh:
    return TriangleMesh(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int32), np.zeros((0, 3), np.uint8))


def check_settings(voxel_size_m: float, truncation_m: float) -> None:
    """``TSDFError`` unless ``0 < voxel_size_m <= truncation_m`` (a band thinner than a voxel
    leaves marching cubes no sign change to find)."""
    if not voxel_size_m > 0:
        raise TSDFError(f"TSDF voxel size must be > 0 (got {voxel_size_m:g} m)")
    if voxel_size_m > truncation_m:
        raise TSDFError(f"TSDF voxel {voxel_size_m:g} m is larger than its truncation {truncation_m:g} m: "
                        "the truncation must be at least one voxel (default 4)")  # fmt: skip


class TSDFVolume:
    """A hashed TSDF of ``voxel_size_m`` voxels truncated at ``truncation_m`` (metres); pixels
    beyond ``max_depth_m`` are not integrated.

    Args:
        voxel_size_m: voxel edge (default map-build setting 0.02 m).
        truncation_m: the signed-distance band on either side of a surface (≥ one voxel).
        max_depth_m: depth range of the integration.
        capacity: blocks reserved at first (the hash map grows beyond it).
    """

    def __init__(self, voxel_size_m: float = 0.02, truncation_m: float = 0.08, max_depth_m: float = 8.0,
                 capacity: int = 4096) -> None:  # fmt: skip
        import open3d as o3d
        import open3d.core as o3c

        check_settings(voxel_size_m, truncation_m)
        self.voxel_size_m, self.truncation_m, self.max_depth_m = float(voxel_size_m), float(truncation_m), float(max_depth_m)
        self._o3d, self._o3c = o3d, o3c
        self._device = o3c.Device("CPU:0")
        f32 = o3c.float32
        self._grid = o3d.t.geometry.VoxelBlockGrid(
            attr_names=_ATTRS, attr_dtypes=(f32, f32, f32), attr_channels=((1), (1), (3)),
            voxel_size=self.voxel_size_m, block_resolution=BLOCK_RESOLUTION, block_count=max(int(capacity), 16),
            device=self._device)  # fmt: skip
        self.frames = 0

    def __len__(self) -> int:
        """Allocated blocks."""
        return int(self._grid.hashmap().size())

    @property
    def nbytes(self) -> int:
        """Bytes of the allocated blocks' voxels (tsdf, weight, colour: 5 float32 a voxel)."""
        return len(self) * BLOCK_RESOLUTION**3 * 5 * 4

    def integrate(self, depth_m: npt.ArrayLike, K: npt.ArrayLike, world_from_camera: npt.ArrayLike,
                  rgb: npt.ArrayLike | None = None, valid: npt.ArrayLike | None = None) -> None:  # fmt: skip
        """Fuse one depth frame.

        Args:
            depth_m: ``(H, W)`` metres along the optical axis; NaN, ≤ 0 and pixels outside
                ``valid`` are skipped.
            K: ``(3, 3)`` pinhole intrinsics of the depth image.
            world_from_camera: ``(4, 4)`` camera pose (OpenCV axes).
            rgb: ``(H, W, 3)`` uint8 colour registered to the depth (grey when None).
            valid: ``(H, W)`` bool, the pixels to integrate (the ones the evidence used).
        """
        o3d, o3c = self._o3d, self._o3c
        d = np.asarray(depth_m, np.float32)
        if d.ndim != 2:
            raise TSDFError(f"depth must be (H, W), got shape {d.shape}")
        keep = np.isfinite(d) & (d > 0) & (d <= self.max_depth_m)
        if valid is not None:
            keep &= np.asarray(valid, bool)
        d = np.ascontiguousarray(np.where(keep, d, 0.0), np.float32)
        if not keep.any():
            self.frames += 1
            return
        if rgb is None:
            colour = np.full((*d.shape, 3), 0.5, np.float32)
        else:
            colour = np.ascontiguousarray(np.asarray(rgb, np.float32) / 255.0)
            if colour.shape != (*d.shape, 3):
                raise TSDFError(f"colour image {colour.shape} does not match the depth {d.shape}")
        pose = np.asarray(world_from_camera, np.float64)
        if pose.shape != (4, 4) or not np.isfinite(pose).all():
            raise TSDFError("the camera pose must be a finite 4×4 matrix")
        k = np.asarray(K, np.float64)[:3, :3]
        # Open3D reads the pixel a voxel projects to by truncating its coordinate (pixel u spans
        # [u, u + 1)); evmap's intrinsics put pixel centres at integers (OpenCV), so the sampling
        # gets the principal point half a pixel on: the nearest pixel. Without it a 160×120 room's
        # mesh lies 8 mm off its planes (median; 0.2 mm with it).
        k_sample = k.copy()
        k_sample[:2, 2] += 0.5
        extr = o3c.Tensor(np.linalg.inv(pose))
        depth_img, colour_img = o3d.t.geometry.Image(o3c.Tensor(d)), o3d.t.geometry.Image(o3c.Tensor(colour))
        mult = self.truncation_m / self.voxel_size_m
        try:
            blocks = self._grid.compute_unique_block_coordinates(depth_img, o3c.Tensor(k), extr, 1.0,
                                                                 self.max_depth_m, mult)  # fmt: skip
            intr = o3c.Tensor(k_sample)
            self._grid.integrate(blocks, depth_img, colour_img, intr, intr, extr, 1.0, self.max_depth_m, mult)
        except RuntimeError as exc:  # Open3D's own checks (one line, without its colour codes)
            text = " ".join(str(exc).replace("\x1b[1;31m", "").replace("\x1b[0;m", "").split())
            raise TSDFError(f"Open3D refused the frame: {text[-160:]}") from None
        self.frames += 1

    def extract(self, min_weight: float = 1.0) -> TriangleMesh:
        """Marching cubes over the voxels integrated at least ``min_weight`` times (an empty mesh
        when nothing was)."""
        if len(self) == 0:
            return _empty_mesh()
        try:
            mesh = self._grid.extract_triangle_mesh(weight_threshold=float(min_weight))
        except RuntimeError:  # Open3D refuses a grid with no surface at all
            return _empty_mesh()
        v = mesh.vertex.positions.numpy().astype(np.float32) if "positions" in mesh.vertex else np.zeros((0, 3), np.float32)
        if len(v) == 0 or "indices" not in mesh.triangle:
            return _empty_mesh()
        f = mesh.triangle.indices.numpy().astype(np.int64)
        c = mesh.vertex.colors.numpy() if "colors" in mesh.vertex else np.full((len(v), 3), 0.5)
        return canonical_mesh(v, f, np.clip(np.round(np.asarray(c, np.float64) * 255), 0, 255).astype(np.uint8))

    # State -----------------------------------------------------------------------------------------

    def to_arrays(self) -> dict[str, np.ndarray]:
        """The volume as plain arrays, blocks sorted by key: ``keys (B, 3)`` int32 block
        coordinates, ``tsdf``/``weight`` ``(B, 8, 8, 8, 1)`` and ``color (B, 8, 8, 8, 3)``
        float32, and the settings."""
        o3c = self._o3c
        hm = self._grid.hashmap()
        settings = {"voxel_size_m": np.float64(self.voxel_size_m), "truncation_m": np.float64(self.truncation_m),
                    "max_depth_m": np.float64(self.max_depth_m), "frames": np.int64(self.frames)}  # fmt: skip
        if hm.size() == 0:
            r = BLOCK_RESOLUTION
            return {"keys": np.zeros((0, 3), np.int32), "tsdf": np.zeros((0, r, r, r, 1), np.float32),
                    "weight": np.zeros((0, r, r, r, 1), np.float32), "color": np.zeros((0, r, r, r, 3), np.float32),
                    **settings}  # fmt: skip
        idx = hm.active_buf_indices().to(o3c.int64)
        keys = hm.key_tensor()[idx].numpy()
        order = np.lexsort(keys.T[::-1])
        out = {"keys": np.ascontiguousarray(keys[order], np.int32)}
        for name in _ATTRS:
            out[name] = np.ascontiguousarray(self._grid.attribute(name)[idx].numpy()[order])
        return {**out, **settings}

    @classmethod
    def from_arrays(cls, z: dict[str, np.ndarray], where: str = "tsdf") -> TSDFVolume:
        """The volume :meth:`to_arrays` gave (``TSDFError`` naming ``where`` when incomplete)."""
        missing = [k for k in ("keys", *_ATTRS, "voxel_size_m", "truncation_m", "max_depth_m") if k not in z]
        if missing:
            raise TSDFError(f"{where}: TSDF arrays lack {', '.join(missing)}")
        keys = np.asarray(z["keys"], np.int32)
        r = BLOCK_RESOLUTION
        shapes = {"tsdf": (len(keys), r, r, r, 1), "weight": (len(keys), r, r, r, 1), "color": (len(keys), r, r, r, 3)}
        for name, shape in shapes.items():
            if np.shape(z[name]) != shape:
                raise TSDFError(f"{where}: TSDF {name} has shape {np.shape(z[name])}, expected {shape}")
        vol = cls(float(z["voxel_size_m"]), float(z["truncation_m"]), float(z["max_depth_m"]),
                  capacity=2 * len(keys) + 16)  # fmt: skip
        vol.frames = int(z.get("frames", 0))
        if len(keys):
            o3c = vol._o3c
            values = [o3c.Tensor(np.ascontiguousarray(z[n], np.float32)) for n in _ATTRS]
            _, ok = vol._grid.hashmap().insert(o3c.Tensor(np.ascontiguousarray(keys)), values)
            if not ok.numpy().all():
                raise TSDFError(f"{where}: TSDF holds duplicate blocks")
        return vol

    def same_settings(self, other: TSDFVolume) -> bool:
        return (self.voxel_size_m, self.truncation_m, self.max_depth_m) == (
            other.voxel_size_m, other.truncation_m, other.max_depth_m)  # fmt: skip

    def merge(self, other: TSDFVolume) -> TSDFVolume:
        """A volume holding both volumes' frames: per voxel, weights add and the signed distance
        and colour are the weight-weighted means (exactly what integrating both sets of frames
        into one volume gives, up to float rounding)."""
        if not self.same_settings(other):
            raise TSDFError(
                f"TSDFs differ in their settings (voxel {self.voxel_size_m:g} vs {other.voxel_size_m:g} m, "
                f"truncation {self.truncation_m:g} vs {other.truncation_m:g} m, depth range "
                f"{self.max_depth_m:g} vs {other.max_depth_m:g} m)")  # fmt: skip
        return TSDFVolume.from_arrays(merge_arrays([self.to_arrays(), other.to_arrays()]))


def merge_arrays(parts: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """:meth:`TSDFVolume.merge` on :meth:`TSDFVolume.to_arrays` of volumes with the same settings."""
    from .voxel_map import pack_keys, unpack_keys

    packed = pack_keys(np.concatenate([p["keys"] for p in parts]).astype(np.int64).reshape(-1, 3))
    uniq, inv = np.unique(packed, return_inverse=True)  # packed order is (x, y, z) order
    inv = inv.reshape(-1)
    r = BLOCK_RESOLUTION
    w = np.zeros((len(uniq), r, r, r, 1), np.float64)
    wt = np.zeros_like(w)
    wc = np.zeros((len(uniq), r, r, r, 3), np.float64)
    start = 0
    for p in parts:
        rows = inv[start : start + len(p["keys"])]
        start += len(p["keys"])
        pw = p["weight"].astype(np.float64)
        w[rows] += pw
        wt[rows] += pw * p["tsdf"]
        wc[rows] += pw * p["color"]
    seen = w > 0
    tsdf = np.where(seen, wt / np.where(seen, w, 1.0), 1.0)
    color = np.where(seen, wc / np.where(seen, w, 1.0), 0.0)
    first = parts[0]
    return {"keys": unpack_keys(uniq).astype(np.int32).reshape(-1, 3), "tsdf": tsdf.astype(np.float32), "weight": w.astype(np.float32),
            "color": color.astype(np.float32), "voxel_size_m": first["voxel_size_m"],
            "truncation_m": first["truncation_m"], "max_depth_m": first["max_depth_m"],
            "frames": np.int64(sum(int(p.get("frames", 0)) for p in parts))}  # fmt: skip


def canonical_mesh(vertices: np.ndarray, triangles: np.ndarray, colors: np.ndarray) -> TriangleMesh:
    """The mesh with vertices sorted by (x, y, z), triangles re-indexed and sorted by their
    corners (each keeps its winding)."""
    order = np.lexsort(vertices.T[::-1])
    rank = np.empty(len(order), np.int64)
    rank[order] = np.arange(len(order))
    tri = rank[triangles]
    tri = tri[np.lexsort(tri.T[::-1])]
    return TriangleMesh(np.ascontiguousarray(vertices[order], np.float32), tri.astype(np.int32), colors[order])
