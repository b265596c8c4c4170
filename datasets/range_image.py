"""The spherical range-image projection of LiDAR scans (RangeNet++'s convention): where each point
lands in an ``(H, W)`` image, the network's input channels, and the image's points back."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt


@dataclass(frozen=True)
class RangeProjection:
    """Where each point of a scan lands in a ``(H, W)`` range image, and back.

    Attributes:
        rows, cols: pixel of each point ``(N,)`` int64.
        index: point index shown at each pixel ``(H, W)`` int64 (the nearest point), −1 = empty.
        range_m: range image ``(H, W)`` float32, metres (0 where empty).
    """

    rows: npt.NDArray[np.int64]
    cols: npt.NDArray[np.int64]
    index: npt.NDArray[np.int64]
    range_m: npt.NDArray[np.float32]

    def to_image(self, values: np.ndarray, fill: float = 0.0) -> np.ndarray:
        """Scatter per-point ``values (N, ...)`` into the image ``(H, W, ...)`` (nearest point wins)."""
        out = np.full(self.index.shape + values.shape[1:], fill, dtype=values.dtype)
        full = self.index >= 0
        out[full] = values[self.index[full]]
        return out

    def to_points(self, image: np.ndarray) -> np.ndarray:
        """Gather a per-pixel image ``(H, W, ...)`` back to every point ``(N, ...)`` (the inverse)."""
        return image[self.rows, self.cols]


def pixels_of(
    points: npt.ArrayLike,
    height: int = 64,
    width: int = 2048,
    fov_up_deg: float = 3.0,
    fov_down_deg: float = -25.0,
) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.int64], npt.NDArray[np.float64]]:
    """``(rows, cols, ranges)`` of sensor-frame points ``(N, 3)`` in the range image of
    :func:`spherical_projection` (its convention, both clamped to the image)."""
    p = np.asarray(points, dtype=np.float64)
    r = np.linalg.norm(p, axis=1)
    fov_up, fov_down = np.radians(fov_up_deg), np.radians(fov_down_deg)
    yaw = np.arctan2(p[:, 1], p[:, 0])
    pitch = np.arcsin(np.clip(p[:, 2] / np.maximum(r, 1e-9), -1, 1))
    cols = np.clip(np.floor(0.5 * (1 - yaw / np.pi) * width), 0, width - 1).astype(np.int64)
    rows = np.clip(
        np.floor((1 - (pitch - fov_down) / (fov_up - fov_down)) * height), 0, height - 1
    ).astype(np.int64)
    return rows, cols, r


def spherical_projection(
    points: npt.ArrayLike,
    height: int = 64,
    width: int = 2048,
    fov_up_deg: float = 3.0,
    fov_down_deg: float = -25.0,
) -> RangeProjection:
    """Project sensor-frame points ``(N, 3)`` to a range image (RangeNet++ convention).

    Column = ``0.5 (1 − atan2(y, x)/π) W``, row = ``(1 − (pitch − fov_down)/fov) H``, both clamped to
    the image; where several points share a pixel the nearest is kept.
    """
    rows, cols, r = pixels_of(points, height, width, fov_up_deg, fov_down_deg)
    index = np.full((height, width), -1, dtype=np.int64)
    order = np.argsort(-r, kind="stable")  # far first, so the nearest point is written last
    index[rows[order], cols[order]] = order
    range_img = np.zeros((height, width), dtype=np.float32)
    full = index >= 0
    range_img[full] = r[index[full]]
    return RangeProjection(rows, cols, index, range_img)


def range_image_channels(
    points: npt.ArrayLike, remission: npt.ArrayLike, proj: RangeProjection
) -> npt.NDArray[np.float32]:
    """The 5-channel network input ``(5, H, W)``: range, x, y, z, remission (0 where empty)."""
    p = np.asarray(points, dtype=np.float32)
    feats = np.concatenate(
        [np.linalg.norm(p, axis=1, keepdims=True), p, np.asarray(remission, np.float32)[:, None]], 1
    )
    return np.moveaxis(proj.to_image(feats), -1, 0).astype(np.float32)


def unproject_range_image(
    range_m: npt.ArrayLike, fov_up_deg: float = 3.0, fov_down_deg: float = -25.0
) -> npt.NDArray[np.float32]:
    """Points ``(H, W, 3)`` of a range image at its pixel centres (0 where the range is 0)."""
    rng = np.asarray(range_m, dtype=np.float64)
    h, w = rng.shape
    fov_up, fov_down = np.radians(fov_up_deg), np.radians(fov_down_deg)
    yaw = np.pi * (1 - 2 * (np.arange(w) + 0.5) / w)
    pitch = fov_down + (1 - (np.arange(h) + 0.5) / h) * (fov_up - fov_down)
    cp = np.cos(pitch)[:, None]
    xyz = np.stack(
        [cp * np.cos(yaw)[None], cp * np.sin(yaw)[None], np.sin(pitch)[:, None] * np.ones((1, w))],
        -1,
    )
    return (xyz * rng[..., None]).astype(np.float32)
