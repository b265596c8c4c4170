"""Back-projection of depth images and LiDAR scans into world coordinates."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from .kernels import HAVE_NUMBA, KernelInvariantError

if HAVE_NUMBA:
    from evmap.base.compiled import njit


@dataclass(frozen=True)
class BackProjection:
    """World points of one frame and where they came from.

    Attributes:
        points_world: ``(N, 3)`` float32, metres.
        pixel_index: flat index into the source grid ``(N,)`` int64 (``v * W + u`` for images,
            the point index for scans), to gather per-pixel values (``bpa.reshape(-1, K+1)[idx]``).
        colors: ``(N, 3)`` uint8 or None.
        n_invalid: samples dropped for invalid (0, NaN, inf, negative) depth.
        n_out_of_range: valid samples dropped by ``min_depth_m`` / ``max_depth_m``.
    """

    points_world: npt.NDArray[np.float32]
    pixel_index: npt.NDArray[np.int64]
    colors: npt.NDArray[np.uint8] | None
    n_invalid: int
    n_out_of_range: int


def rigid_transform(
    x: np.ndarray, y: np.ndarray, z: np.ndarray, T: np.ndarray
) -> npt.NDArray[np.float64]:
    """``T · [x y z 1]ᵀ`` for coordinate vectors ``(N,)`` → ``(N, 3)``.

    Written element-wise on purpose: a BLAS matmul here leaves OpenBLAS threads spinning, which on
    a 2-core machine halved the speed of the torch inference that runs right after it.
    """
    out = np.empty((len(x), 3))
    for r in range(3):
        out[:, r] = T[r, 0] * x + T[r, 1] * y + T[r, 2] * z + T[r, 3]
    return out


def backproject_depth(
    depth_m: npt.ArrayLike,
    K: npt.ArrayLike,
    world_from_camera: npt.ArrayLike,
    rgb: npt.ArrayLike | None = None,
    stride: int = 1,
    min_depth_m: float = 0.1,
    max_depth_m: float = 10.0,
) -> BackProjection:
    """Back-project a depth image: pixel ``(u, v)`` with depth ``z`` → ``T · [z K⁻¹ (u, v, 1)ᵀ; 1]``.

    Args:
        depth_m: ``(H, W)`` metres along the optical axis; 0, NaN, inf and negative are invalid.
        K: ``(3, 3)`` intrinsics (pixels).
        world_from_camera: ``(4, 4)`` pose.
        rgb: optional ``(H, W, 3)`` uint8 colours kept per point.
        stride: use every ``stride``-th row and column.
        min_depth_m, max_depth_m: valid depth range.
    """
    depth = np.asarray(depth_m, dtype=np.float32)
    K = np.asarray(K, dtype=np.float64)
    T = np.asarray(world_from_camera, dtype=np.float64)
    if HAVE_NUMBA and depth.ndim == 2:
        return _backproject_compiled(depth, K, T, rgb, stride, min_depth_m, max_depth_m)
    h, w = depth.shape
    v, u = np.mgrid[0:h:stride, 0:w:stride]
    z = depth[v, u]
    valid = np.isfinite(z) & (z > 0)
    in_range = valid & (z >= min_depth_m) & (z <= max_depth_m)
    u, v, z = u[in_range], v[in_range], z[in_range].astype(np.float64)
    x = (u - K[0, 2]) * z / K[0, 0]
    y = (v - K[1, 2]) * z / K[1, 1]
    world = rigid_transform(x, y, z, T)
    idx = (v * w + u).astype(np.int64)
    colors = np.asarray(rgb, dtype=np.uint8).reshape(-1, 3)[idx] if rgb is not None else None
    return BackProjection(
        world.astype(np.float32),
        idx,
        colors,
        n_invalid=int((~valid).sum()),
        n_out_of_range=int((valid & ~in_range).sum()),
    )


def _backproject_compiled(depth, K, T, rgb, stride, min_depth_m, max_depth_m) -> BackProjection:
    """:func:`backproject_depth` in one compiled pass (same arithmetic, same results)."""
    h, w = depth.shape
    n = ((h + stride - 1) // stride) * ((w + stride - 1) // stride)
    pts, idx = np.empty((n, 3), np.float32), np.empty(n, np.int64)
    if rgb is not None:
        img = np.ascontiguousarray(np.asarray(rgb, dtype=np.uint8).reshape(h, w, 3))
        col = np.empty((n, 3), np.uint8)
    else:
        img, col = np.zeros((0, 0, 3), np.uint8), np.empty((0, 3), np.uint8)
    # the depth range as float32, as numpy compares a float32 image with a Python float
    counts = _backproject_kernel(np.ascontiguousarray(depth), K, T, int(stride),
                                 np.float32(min_depth_m), np.float32(max_depth_m), img, pts, idx, col)  # fmt: skip
    kept, n_invalid, n_out = (int(c) for c in counts)
    if kept < 0:
        raise KernelInvariantError("back-projection: the output holds one row per sample")
    colors = col[:kept] if rgb is not None else None
    return BackProjection(pts[:kept], idx[:kept], colors, n_invalid, n_out)


if HAVE_NUMBA:

    @njit(nogil=True)
    def _backproject_kernel(depth, K, T, stride, lo, hi, rgb, pts, idx, col):  # pragma: no cover
        """Fill ``pts``/``idx`` (and ``col`` from ``rgb`` unless it is empty) with the kept
        samples in row-major order; returns ``(kept, invalid, out of range)``.

        capacity: ``pts``/``idx``/``col`` hold one row per sample (the caller sizes them
        ``ceil(H/stride)·ceil(W/stride)``; checked) and ``kept`` ≤ samples; ``rgb`` is checked
        to be the depth image's size."""
        h, w = depth.shape
        kept = invalid = out = 0
        n = ((h + stride - 1) // stride) * ((w + stride - 1) // stride)
        colours = rgb.shape[0] > 0
        if pts.shape[0] < n or idx.shape[0] < n or (colours and (
                col.shape[0] < n or rgb.shape[0] != h or rgb.shape[1] != w)):  # fmt: skip
            return np.array([-1, 0, 0], np.int64)
        fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
        t00, t01, t02, t03 = T[0, 0], T[0, 1], T[0, 2], T[0, 3]
        t10, t11, t12, t13 = T[1, 0], T[1, 1], T[1, 2], T[1, 3]
        t20, t21, t22, t23 = T[2, 0], T[2, 1], T[2, 2], T[2, 3]
        for v in range(0, h, stride):
            dv = v - cy
            for u in range(0, w, stride):
                z32 = depth[v, u]
                if not (np.isfinite(z32) and z32 > 0):
                    invalid += 1
                    continue
                if not (z32 >= lo and z32 <= hi):
                    out += 1
                    continue
                z = np.float64(z32)
                x = (u - cx) * z / fx
                y = dv * z / fy
                pts[kept, 0] = np.float32(t00 * x + t01 * y + t02 * z + t03)
                pts[kept, 1] = np.float32(t10 * x + t11 * y + t12 * z + t13)
                pts[kept, 2] = np.float32(t20 * x + t21 * y + t22 * z + t23)
                idx[kept] = v * w + u
                if colours:
                    for c in range(3):
                        col[kept, c] = rgb[v, u, c]
                kept += 1
        return np.array([kept, invalid, out], np.int64)


def transform_points(
    points: npt.ArrayLike,
    world_from_sensor: npt.ArrayLike,
    min_range_m: float = 0.0,
    max_range_m: float = np.inf,
) -> BackProjection:
    """LiDAR points ``(N, 3)`` (sensor frame) → world, dropping non-finite and out-of-range points."""
    p = np.asarray(points, dtype=np.float64)
    T = np.asarray(world_from_sensor, dtype=np.float64)
    finite = np.isfinite(p).all(axis=1)
    r = np.linalg.norm(np.where(finite[:, None], p, 0), axis=1)
    keep = finite & (r >= min_range_m) & (r <= max_range_m)
    idx = np.flatnonzero(keep).astype(np.int64)
    q = p[idx]
    world = rigid_transform(q[:, 0], q[:, 1], q[:, 2], T)
    return BackProjection(
        world.astype(np.float32), idx, None, int((~finite).sum()), int((finite & ~keep).sum())
    )


def project_visible(
    points_world: npt.ArrayLike,
    depth_m: npt.ArrayLike,
    K: npt.ArrayLike,
    world_from_camera: npt.ArrayLike,
    depth_tol: float = 0.02,
    min_depth_m: float = 0.0,
) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.bool_]]:
    """Where world points appear in a depth camera, and whether they are seen (not occluded).

    A point is visible when it lies in front of the camera (``z > min_depth_m``), projects inside
    the image (nearest pixel) and the image's depth there agrees with ``z`` within ``depth_tol``
    (relative).

    Args:
        points_world: ``(N, 3)`` metres (NaN rows are never visible).
        depth_m: ``(H, W)`` the camera's depth image.
        K: ``(3, 3)`` intrinsics; world_from_camera: ``(4, 4)`` pose.

    Returns:
        ``(flat pixel index v·W + u (N,) int64, 0 where not visible; visible (N,) bool)``.
    """
    p = np.asarray(points_world, dtype=np.float64).reshape(-1, 3)
    K = np.asarray(K, dtype=np.float64)
    T = np.asarray(world_from_camera, dtype=np.float64)
    depth = np.asarray(depth_m)
    cam = rigid_transform(p[:, 0], p[:, 1], p[:, 2], np.linalg.inv(T))
    z = cam[:, 2]
    h, w = depth.shape
    with np.errstate(divide="ignore", invalid="ignore"):
        u = np.round(K[0, 0] * cam[:, 0] / z + K[0, 2])
        v = np.round(K[1, 1] * cam[:, 1] / z + K[1, 2])
        ok = (z > min_depth_m) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
    ui, vi = np.where(ok, u, 0).astype(np.int64), np.where(ok, v, 0).astype(np.int64)
    d = depth[vi, ui]
    with np.errstate(invalid="ignore"):
        ok &= np.isfinite(d) & (np.abs(d - z) <= depth_tol * np.abs(z))
    return np.where(ok, vi * w + ui, 0), ok
