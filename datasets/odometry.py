"""Poses for pose-less LiDAR: KISS-ICP odometry (Vizzo et al., RA-L 2023; the ``kiss-icp``
package), and KITTI-format pose files to write and reuse them.

Poses are ``world_from_sensor`` of each scan in the sensor (LiDAR) frame, the first scan at the
identity. KITTI odometry format: one pose per line, the 12 numbers of its top 3×4 rows.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from pathlib import Path

import numpy as np
import numpy.typing as npt

from .frame import BaseSequence, DatasetError, Frame


def kiss_icp_poses(
    scans: Iterable[npt.NDArray[np.floating]],
    max_range_m: float = 100.0,
    min_range_m: float = 0.0,
    progress: Callable[[int], None] | None = None,
) -> list[npt.NDArray[np.float64]]:
    """``world_from_sensor`` ``(4, 4)`` of each scan ``(N, 3)`` metres, by KISS-ICP.

    KISS-ICP's defaults, with its voxel size ``max_range_m / 100`` and no de-skewing (scans carry
    no per-point timestamps here).
    """
    from kiss_icp.config.parser import load_config
    from kiss_icp.kiss_icp import KissICP

    cfg = load_config(None)
    cfg.data.max_range, cfg.data.min_range, cfg.data.deskew = (
        float(max_range_m),
        float(min_range_m),
        False,
    )
    cfg.mapping.voxel_size = float(max_range_m) / 100.0
    odometry = KissICP(cfg)
    poses = []
    for i, pts in enumerate(scans):
        pts = np.ascontiguousarray(pts, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3 or not np.isfinite(pts).all():
            raise DatasetError(f"scan {i}: odometry needs finite (N, 3) points, got {pts.shape}")
        odometry.register_frame(pts, np.zeros(0))
        poses.append(np.array(odometry.last_pose, dtype=np.float64))
        if progress is not None:
            progress(i + 1)
    return poses


def write_kitti_poses(path: str | Path, poses: Iterable[np.ndarray]) -> None:
    """Write poses in the KITTI odometry format (atomically)."""
    from evmap.base.files import atomic_write

    with atomic_write(path, "w") as fh:
        for p in poses:
            fh.write(" ".join(f"{v:.9g}" for v in np.asarray(p)[:3].reshape(-1)) + "\n")


def read_kitti_poses(path: str | Path) -> list[npt.NDArray[np.float64]]:
    """Read a KITTI-format pose file (``DatasetError`` naming the file and line otherwise)."""
    from .frame_files import check_rigid

    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: pose file not found")
    poses = []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            vals = [float(v) for v in line.split()]
        except ValueError:
            raise DatasetError(f"{path}:{n}: not numbers") from None
        if len(vals) != 12:
            raise DatasetError(f"{path}:{n}: expected 12 numbers, got {len(vals)}")
        pose = np.eye(4)
        pose[:3] = np.reshape(vals, (3, 4))
        check_rigid(pose, f"{path}:{n}")
        poses.append(pose)
    return poses


class PosedSequence(BaseSequence):
    """A sequence whose frames get the given poses (``index → world_from_sensor``)."""

    def __init__(self, base, poses: dict[int, np.ndarray]) -> None:
        self.base, self.poses = base, poses
        self.name = getattr(base, "name", "sequence")
        self.class_names = tuple(getattr(base, "class_names", ()) or ())

    def __len__(self) -> int:
        return len(self.base)

    def _load(self, i: int) -> Frame:
        frame = self.base[i]
        if i not in self.poses:
            raise DatasetError(f"frame {i}: no pose")
        return frame.with_(world_from_sensor=np.array(self.poses[i], dtype=np.float64))
