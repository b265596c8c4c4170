"""SemanticKITTI LiDAR scans with per-point labels (the range image they are seen in:
:mod:`evmap.datasets.range_image`).

Layout: ``sequences/XX/velodyne/NNNNNN.bin`` (float32 x, y, z, remission), ``labels/NNNNNN.label``
(uint32, semantic id = ``label & 0xFFFF``), ``poses.txt`` (3x4 row-major per line, left-camera
poses in the first camera frame) and ``calib.txt`` (``Tr:`` = velodyne → left camera). LiDAR poses
are ``world_from_velo = Tr⁻¹ · pose_cam · Tr``. A flat folder of ``.bin`` (and ``.label``) files
without poses is read too, with identity poses.

Raw ids are mapped to the 19 training classes by the standard learning map; unlabeled/outlier/
other classes become −1 (ignore).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import numpy.typing as npt

from .frame import BaseSequence, DatasetError, Frame, select_indices
from .frame_files import check_rigid, parse_numbers, read_rows, require_dir
from .registry import register

#: The 19 training classes, in order (index = our class id).
CLASS_NAMES: tuple[str, ...] = (
    "car", "bicycle", "motorcycle", "truck", "other-vehicle", "person", "bicyclist",
    "motorcyclist", "road", "parking", "sidewalk", "other-ground", "building", "fence",
    "vegetation", "trunk", "terrain", "pole", "traffic-sign",
)  # fmt: skip

#: Raw SemanticKITTI id → training id 1..19 (0 = ignore), from semantic-kitti.yaml.
LEARNING_MAP: dict[int, int] = {
    0: 0, 1: 0, 10: 1, 11: 2, 13: 5, 15: 3, 16: 5, 18: 4, 20: 5, 30: 6, 31: 7, 32: 8, 40: 9,
    44: 10, 48: 11, 49: 12, 50: 13, 51: 14, 52: 0, 60: 9, 70: 15, 71: 16, 72: 17, 80: 18, 81: 19,
    99: 0, 252: 1, 253: 7, 254: 6, 255: 8, 256: 5, 257: 5, 258: 4, 259: 5,
}  # fmt: skip

_LUT = np.full(1 << 16, -1, dtype=np.int32)
for _raw, _train in LEARNING_MAP.items():
    _LUT[_raw] = _train - 1  # training id 0 (ignore) → −1


def map_labels(raw: npt.NDArray[np.uint32]) -> npt.NDArray[np.int32]:
    """Raw ``.label`` values ``(N,)`` → class ids 0..18, −1 = ignore (unknown ids too)."""
    return _LUT[np.asarray(raw, dtype=np.uint32) & 0xFFFF]


def _record_count(path: Path, record_bytes: int, what: str) -> int:
    """Number of fixed-size records in ``path`` (``DatasetError`` if missing or truncated)."""
    try:
        size = path.stat().st_size
    except FileNotFoundError:
        raise DatasetError(f"{path}: file not found") from None
    if size % record_bytes:
        raise DatasetError(
            f"{path}: truncated {what} ({size} bytes is not a multiple of {record_bytes})"
        )
    return size // record_bytes


def read_scan(path: Path) -> npt.NDArray[np.float32]:
    """Read a ``.bin`` scan as ``(N, 4)`` float32 (x, y, z, remission)."""
    _record_count(path, 16, "scan")
    scan = np.fromfile(path, dtype=np.float32).reshape(-1, 4)
    if not np.isfinite(scan).all():
        raise DatasetError(f"{path}: scan contains NaN or inf")
    return scan


def read_labels(path: Path, n_points: int) -> npt.NDArray[np.int32]:
    """Read a ``.label`` file for a scan of ``n_points`` points; returns class ids ``(N,)``."""
    count = _record_count(path, 4, "label file")
    if count != n_points:
        raise DatasetError(f"{path}: {count} labels for a scan of {n_points} points")
    return map_labels(np.fromfile(path, dtype=np.uint32))


def read_calib_tr(path: Path) -> npt.NDArray[np.float64]:
    """The ``Tr`` (velodyne → camera) entry of ``calib.txt`` as a 4x4 matrix."""
    if not path.is_file():
        raise DatasetError(f"{path}: file not found")
    for line in path.read_text().splitlines():
        key, _, values = line.partition(":")
        if key.strip() == "Tr":
            m = parse_numbers(values, 12, f"{path} Tr")
            return check_rigid(np.vstack([m.reshape(3, 4), [0, 0, 0, 1]]), f"{path} Tr")
    raise DatasetError(f"{path}: no 'Tr:' line")


def read_poses(path: Path) -> list[npt.NDArray[np.float64]]:
    """``poses.txt``: one 3x4 row-major pose per line → list of 4x4 (validated rigid)."""
    rows = read_rows(path, 12)
    return [
        check_rigid(np.vstack([m.reshape(3, 4), [0, 0, 0, 1]]), f"{path} pose {i}")
        for i, m in enumerate(rows)
    ]


@register("semantickitti")
class SemanticKittiDataset(BaseSequence):
    """SemanticKITTI reader.

    Args:
        data_dir: ``…/sequences/XX`` (with ``velodyne/``), the dataset root with ``sequence=XX``,
            or a flat folder of ``NNNNNN.bin`` [+ ``.label``] files.
        sequence: sequence number when ``data_dir`` is the dataset root.
        start, stop, stride, frames: scan subset.
    """

    class_names = CLASS_NAMES

    def __init__(
        self,
        data_dir: Path,
        sequence: str | int | None = None,
        start: int = 0,
        stop: int | None = None,
        stride: int = 1,
        frames: list[int] | None = None,
    ) -> None:
        root = require_dir(Path(data_dir), "SemanticKITTI")
        if sequence is not None:
            root = require_dir(
                root / "sequences" / f"{int(sequence):02d}", "SemanticKITTI sequence"
            )
        self.root, self.name = root, root.name
        scan_dir = root / "velodyne" if (root / "velodyne").is_dir() else root
        label_dir = root / "labels" if (root / "labels").is_dir() else scan_dir
        scans = sorted(scan_dir.glob("*.bin"))
        if not scans:
            raise DatasetError(f"{scan_dir}: no .bin scans found")
        self.has_poses = (root / "poses.txt").is_file()
        """False for a folder without ``poses.txt``: the scans then sit at the identity (map-build
        poses them with KISS-ICP)."""
        if self.has_poses:
            cam_poses = read_poses(root / "poses.txt")
            tr = read_calib_tr(root / "calib.txt")
            if len(cam_poses) < len(scans):
                raise DatasetError(
                    f"{root / 'poses.txt'}: {len(cam_poses)} poses for {len(scans)} scans"
                )
            tr_inv = np.linalg.inv(tr)
            poses = [tr_inv @ p @ tr for p in cam_poses]
        else:
            poses = [np.eye(4) for _ in scans]
        self._items = []
        for scan, pose in zip(scans, poses):
            label = label_dir / f"{scan.stem}.label"
            self._items.append((scan, label if label.is_file() else None, pose))
        if any(lab is None for _, lab, _ in self._items) and any(lab for _, lab, _ in self._items):
            missing = next(s for s, lab, _ in self._items if lab is None)
            raise DatasetError(f"{label_dir / (missing.stem + '.label')}: file not found")
        keep = select_indices(len(self._items), start, stop, stride, frames)
        self._items = [self._items[i] for i in keep]

    @staticmethod
    def can_read(path: Path) -> bool:
        """True for a folder with ``velodyne/*.bin`` or ``*.bin`` files."""
        if not path.is_dir():
            return False
        if (path / "velodyne").is_dir():
            return True
        return any(path.glob("*.bin"))

    def __len__(self) -> int:
        return len(self._items)

    def _load(self, i: int) -> Frame:
        scan_file, label_file, pose = self._items[i]
        scan = read_scan(scan_file)
        labels = read_labels(label_file, len(scan)) if label_file is not None else None
        return Frame(
            index=i,
            timestamp_s=float(int(scan_file.stem)) / 10.0 if scan_file.stem.isdigit() else float(i),
            points=np.ascontiguousarray(scan[:, :3]),
            intensity=np.ascontiguousarray(scan[:, 3]),
            world_from_sensor=pose.copy(),
            labels=labels,
            meta={"source": str(scan_file)},
        )
