"""TUM RGB-D benchmark sequences (``rgbd_dataset_freiburgN_*``).

Layout: ``rgb.txt`` and ``depth.txt`` (``timestamp filename`` lines, ``#`` comments),
``groundtruth.txt`` (``timestamp tx ty tz qx qy qz qw``, camera-to-world), 16-bit depth PNGs scaled
by 5000 per metre. Each RGB image is paired with the nearest depth image and the nearest pose whose
timestamps lie within ``max_dt_s``; RGB images without both are skipped.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .frame import BaseSequence, DatasetError, Frame, select_indices
from .frame_files import (
    check_rigid,
    intrinsics,
    parse_numbers,
    quaternion_to_rotation,
    read_depth_png,
    read_rgb,
    require_dir,
)
from .registry import register

#: Published intrinsics per camera (fx, fy, cx, cy); "default" is the ROS default for other folders.
TUM_INTRINSICS: dict[str, tuple[float, float, float, float]] = {
    "freiburg1": (517.3, 516.5, 318.6, 255.3),
    "freiburg2": (520.9, 521.0, 325.1, 249.7),
    "freiburg3": (535.4, 539.2, 320.1, 247.6),
    "default": (525.0, 525.0, 319.5, 239.5),
}


def read_timestamped_list(path: Path, n_fields: int) -> tuple[np.ndarray, list[list[str]]]:
    """Parse a TUM list file: timestamps ``(N,)`` and the remaining fields of each line."""
    if not path.is_file():
        raise DatasetError(f"{path}: file not found")
    stamps, rows = [], []
    for lineno, line in enumerate(path.read_text().splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.replace(",", " ").split()
        if len(parts) != n_fields + 1:
            raise DatasetError(f"{path}:{lineno}: expected {n_fields + 1} fields, got {len(parts)}")
        try:
            stamps.append(float(parts[0]))
        except ValueError:
            raise DatasetError(f"{path}:{lineno}: bad timestamp {parts[0]!r}") from None
        rows.append(parts[1:])
    return np.asarray(stamps, dtype=np.float64), rows


def associate(query: np.ndarray, target: np.ndarray, max_dt_s: float) -> np.ndarray:
    """For each query time, the index of the nearest target time within ``max_dt_s`` (else −1)."""
    if target.size == 0:
        return np.full(query.shape, -1)
    order = np.argsort(target)
    t = target[order]
    pos = np.clip(np.searchsorted(t, query), 1, max(t.size - 1, 1))
    left = np.clip(pos - 1, 0, t.size - 1)
    right = np.clip(pos, 0, t.size - 1)
    nearest = np.where(np.abs(t[left] - query) <= np.abs(t[right] - query), left, right)
    ok = np.abs(t[nearest] - query) <= max_dt_s
    return np.where(ok, order[nearest], -1)


@register("tum")
class TumDataset(BaseSequence):
    """TUM RGB-D reader.

    Args:
        data_dir: the sequence folder (holds ``rgb.txt``, ``depth.txt``, ``groundtruth.txt``).
        max_dt_s: association tolerance in seconds (0.02, as TUM's ``associate.py``).
        camera: key of :data:`TUM_INTRINSICS`; guessed from the folder name when omitted.
        K: override the intrinsics ``(3, 3)``.
        start, stop, stride, frames: frame subset.
    """

    def __init__(
        self,
        data_dir: Path,
        max_dt_s: float = 0.02,
        camera: str | None = None,
        K: np.ndarray | None = None,
        start: int = 0,
        stop: int | None = None,
        stride: int = 1,
        frames: list[int] | None = None,
    ) -> None:
        root = require_dir(Path(data_dir), "TUM RGB-D sequence")
        self.root = root
        self.name = root.name
        if K is not None:
            self.K = np.asarray(K, dtype=np.float64)
        else:
            cam = camera or next((c for c in TUM_INTRINSICS if c in root.name), "default")
            if cam not in TUM_INTRINSICS:
                raise DatasetError(
                    f"unknown TUM camera {cam!r} (known: {', '.join(TUM_INTRINSICS)})"
                )
            self.K = intrinsics(*TUM_INTRINSICS[cam])
        rgb_t, rgb_rows = read_timestamped_list(root / "rgb.txt", 1)
        depth_t, depth_rows = read_timestamped_list(root / "depth.txt", 1)
        gt_t, gt_rows = read_timestamped_list(root / "groundtruth.txt", 7)
        d_idx = associate(rgb_t, depth_t, max_dt_s)
        p_idx = associate(rgb_t, gt_t, max_dt_s)
        self._items = [
            (rgb_t[i], rgb_rows[i][0], depth_rows[d][0], gt_rows[p], i)
            for i, (d, p) in enumerate(zip(d_idx, p_idx))
            if d >= 0 and p >= 0
        ]
        if not self._items:
            raise DatasetError(
                f"{root}: no RGB image has both a depth image and a pose within {max_dt_s} s"
            )
        keep = select_indices(len(self._items), start, stop, stride, frames)
        self._items = [self._items[i] for i in keep]

    @staticmethod
    def can_read(path: Path) -> bool:
        """True for a folder holding ``rgb.txt``, ``depth.txt`` and ``groundtruth.txt``."""
        return path.is_dir() and all(
            (path / f).is_file() for f in ("rgb.txt", "depth.txt", "groundtruth.txt")
        )

    def __len__(self) -> int:
        return len(self._items)

    def _load(self, i: int) -> Frame:
        stamp, rgb_name, depth_name, pose_row, _ = self._items[i]
        rgb = read_rgb(self.root / rgb_name)
        depth = read_depth_png(self.root / depth_name, 5000.0, rgb.shape[:2])
        where = f"{self.root / 'groundtruth.txt'} at t={stamp:.4f}"
        values = parse_numbers(" ".join(pose_row), 7, where)
        T = np.eye(4)
        try:
            T[:3, :3] = quaternion_to_rotation(*values[3:7])
        except DatasetError as exc:
            raise DatasetError(f"{where}: {exc}") from None
        T[:3, 3] = values[:3]
        return Frame(
            index=i,
            timestamp_s=float(stamp),
            rgb=rgb,
            depth_m=depth,
            K=self.K.copy(),
            world_from_sensor=check_rigid(T, where),
            meta={"source": str(self.root / rgb_name)},
        )
