"""A flat folder of LiDAR scans as ``.pcd`` or ``.ply`` files (read with Open3D), without poses:
map-build poses them with KISS-ICP. (Folders of KITTI ``.bin`` scans are read by the SemanticKITTI
reader.) Scans are taken in name order; an ``intensity`` (or ``reflectivity``) attribute becomes
the frame's intensity, scaled to ``[0, 1]`` when it is larger."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .frame import BaseSequence, DatasetError, Frame
from .frame_files import require_dir
from .registry import register

SUFFIXES = (".pcd", ".ply")


@register("scans")
class ScanFolder(BaseSequence):
    """Scans ``*.pcd`` / ``*.ply`` of a folder (one suffix per folder), identity poses.

    Args:
        data_dir: the folder.
    """

    class_names: tuple[str, ...] = ()
    has_poses = False

    def __init__(self, data_dir: Path) -> None:
        root = require_dir(Path(data_dir), "scan folder")
        self.root, self.name = root, root.name
        found = {s: sorted(root.glob(f"*{s}")) for s in SUFFIXES}
        kinds = [s for s, files in found.items() if files]
        if len(kinds) != 1:
            raise DatasetError(
                f"{root}: expected .pcd or .ply scans (one kind), found {kinds or 'none'}"
            )
        self.files = found[kinds[0]]

    @staticmethod
    def can_read(path: Path) -> bool:
        return path.is_dir() and any(any(path.glob(f"*{s}")) for s in SUFFIXES)

    def __len__(self) -> int:
        return len(self.files)

    def _load(self, i: int) -> Frame:
        import open3d as o3d

        path = self.files[i]
        try:
            pc = o3d.t.io.read_point_cloud(str(path))
        except RuntimeError as exc:
            raise DatasetError(f"{path}: unreadable point cloud ({exc})") from None
        if "positions" not in pc.point or len(pc.point.positions) == 0:
            raise DatasetError(f"{path}: no points (missing or unreadable file)")
        pts = pc.point.positions.numpy().astype(np.float32)
        inten = None
        for key in ("intensity", "reflectivity", "remission"):
            if key in pc.point:
                inten = pc.point[key].numpy().reshape(-1).astype(np.float32)
                top = float(inten.max()) if inten.size else 0.0
                inten = inten / top if top > 1.0 else inten
                break
        ok = np.isfinite(pts).all(1)
        return Frame(index=i, timestamp_s=float(i) / 10.0, points=np.ascontiguousarray(pts[ok]),
                     intensity=None if inten is None else np.ascontiguousarray(inten[ok]),
                     world_from_sensor=np.eye(4), meta={"source": str(path)})  # fmt: skip
