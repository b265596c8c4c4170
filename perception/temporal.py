"""Temporal fusion of the trust map α across consecutive frames (paper §4.9): an EMA over the
previous frame's fused α warped into the current frame by depth and relative pose.

Warping is backward: each current pixel is back-projected with its depth, moved into the previous
camera and projected; it takes the previous α at the nearest pixel when the previous depth there
agrees (not occluded, within ``depth_tol`` relative). Pixels without a correspondence keep the
current α.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt


def warp_indices(
    prev_depth: npt.NDArray,
    prev_K: npt.NDArray,
    prev_pose: npt.NDArray,
    depth: npt.NDArray,
    K: npt.NDArray,
    pose: npt.NDArray,
    depth_tol: float = 0.02,
) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.bool_]]:
    """For every current pixel, the flat index of its correspondence in the previous frame.

    Args:
        prev_depth, prev_K, prev_pose: the previous frame's depth ``(H', W')`` (metres),
            intrinsics and ``world_from_camera``.
        depth, K, pose: the current frame's (depth ``(H, W)``).
        depth_tol: relative depth agreement needed for a correspondence (occlusion test).

    Returns:
        ``(index (H, W) int64 into the previous frame's H'·W' pixels (0 where invalid),
        valid (H, W) bool)``.
    """
    from evmap.mapping.backproject import project_visible, rigid_transform

    h, w = depth.shape
    v, u = np.mgrid[0:h, 0:w]
    z = depth.astype(np.float64)
    ok = np.isfinite(z) & (z > 0)
    z = np.where(ok, z, np.nan)  # invalid pixels project nowhere
    x, y = (u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1]
    world = rigid_transform(
        x.reshape(-1), y.reshape(-1), z.reshape(-1), np.asarray(pose, np.float64)
    )
    idx, seen = project_visible(world, prev_depth, prev_K, prev_pose, depth_tol)
    ok &= seen.reshape(h, w)
    return np.where(ok, idx.reshape(h, w), 0), ok


def warp_previous(
    prev_values: npt.NDArray,
    prev_depth: npt.NDArray,
    prev_K: npt.NDArray,
    prev_pose: npt.NDArray,
    depth: npt.NDArray,
    K: npt.NDArray,
    pose: npt.NDArray,
    depth_tol: float = 0.02,
) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.bool_]]:
    """The previous frame's per-pixel values seen from the current frame (see :func:`warp_indices`).

    Args:
        prev_values: ``(H', W')`` or ``(H', W', C)`` values of the previous frame.

    Returns:
        ``(warped (H, W[, C]) float32, NaN where invalid; valid (H, W) bool)``.
    """
    idx, ok = warp_indices(prev_depth, prev_K, prev_pose, depth, K, pose, depth_tol)
    hp, wp = prev_depth.shape
    flat = np.asarray(prev_values).reshape(hp * wp, -1)[idx]  # (H, W, C)
    warped = np.where(ok[..., None], flat, np.nan).astype(np.float32)
    return (warped[..., 0] if np.ndim(prev_values) == 2 else warped), ok


@dataclass
class AlphaEMA:
    """``α̃_t = λ · warp(α̃_{t−1}) + (1 − λ) · α_t`` where a correspondence exists, else ``α_t``.

    Args:
        decay: λ in ``[0, 1)``.
    """

    decay: float = 0.6
    _prev: tuple | None = None

    def __post_init__(self) -> None:
        if not 0 <= self.decay < 1:
            raise ValueError(f"EMA decay must lie in [0, 1), got {self.decay}")

    def reset(self) -> None:
        self._prev = None

    def update(
        self, alpha: npt.NDArray, depth: npt.NDArray, K: npt.NDArray, pose: npt.NDArray
    ) -> npt.NDArray[np.float32]:
        """Fuse the current α ``(H, W)`` with the history; returns the fused α."""
        fused = np.asarray(alpha, np.float32)
        if self._prev is not None:
            warped, ok = warp_previous(*self._prev, depth, K, pose)
            fused = np.where(ok, self.decay * warped + (1 - self.decay) * fused, fused).astype(
                np.float32
            )
        self._prev = (fused, depth, K, pose)
        return fused
