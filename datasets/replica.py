"""Replica RGB-D renders in the NICE-SLAM layout.

Layout: ``<scene>/results/frameXXXXXX.jpg`` and ``depthXXXXXX.png``; ``<scene>/traj.txt`` with one
row-major 4x4 camera-to-world matrix per line, line ``i`` = frame ``i``; ``cam_params.json`` in the
scene folder or its parent: ``{"camera": {"w", "h", "fx", "fy", "cx", "cy", "scale"}}`` where
``scale`` is raw depth units per metre. The frames are the image files present (there may be fewer
than poses).
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np

from .frame import BaseSequence, DatasetError, Frame, select_indices
from .frame_files import check_rigid, intrinsics, read_depth_png, read_rgb, read_rows, require_dir
from .registry import register

_FRAME = re.compile(r"^frame(\d+)\.(jpg|png)$")


@register("replica")
class ReplicaDataset(BaseSequence):
    """Replica (NICE-SLAM layout) reader.

    Args:
        data_dir: the scene folder (holds ``results/`` and ``traj.txt``).
        start, stop, stride, frames: frame subset.
    """

    def __init__(
        self,
        data_dir: Path,
        start: int = 0,
        stop: int | None = None,
        stride: int = 1,
        frames: list[int] | None = None,
    ) -> None:
        root = require_dir(Path(data_dir), "Replica scene")
        results = require_dir(root / "results", "Replica results")
        self.root, self.name = root, root.name
        cam = self._camera(root)
        self.K = intrinsics(cam["fx"], cam["fy"], cam["cx"], cam["cy"])
        self.shape = (int(cam["h"]), int(cam["w"]))
        self.depth_scale = float(cam["scale"])
        poses = self._trajectory(root / "traj.txt")
        self._items = []
        for img in sorted(p for p in results.iterdir() if _FRAME.match(p.name)):
            number = int(_FRAME.match(img.name).group(1))
            if number >= len(poses):
                raise DatasetError(
                    f"{img}: frame {number} has no pose ({root / 'traj.txt'} has {len(poses)} lines)"
                )
            self._items.append((number, img, results / f"depth{number:06d}.png", poses[number]))
        if not self._items:
            raise DatasetError(f"{results}: no frameXXXXXX.jpg/png images found")
        keep = select_indices(len(self._items), start, stop, stride, frames)
        self._items = [self._items[i] for i in keep]

    @staticmethod
    def can_read(path: Path) -> bool:
        """True for a folder with ``results/`` and ``traj.txt``."""
        return path.is_dir() and (path / "results").is_dir() and (path / "traj.txt").is_file()

    @staticmethod
    def _camera(root: Path) -> dict[str, float]:
        for candidate in (root / "cam_params.json", root.parent / "cam_params.json"):
            if candidate.is_file():
                try:
                    cam = json.loads(candidate.read_text())["camera"]
                    return {k: float(cam[k]) for k in ("w", "h", "fx", "fy", "cx", "cy", "scale")}
                except (json.JSONDecodeError, KeyError, TypeError, ValueError) as exc:
                    raise DatasetError(f"{candidate}: bad camera parameters ({exc!r})") from None
        raise DatasetError(f"{root}: cam_params.json not found here or in {root.parent}")

    @staticmethod
    def _trajectory(path: Path) -> list[np.ndarray]:
        return [row.reshape(4, 4) for row in read_rows(path, 16)]

    def __len__(self) -> int:
        return len(self._items)

    def _load(self, i: int) -> Frame:
        number, img, depth_file, pose = self._items[i]
        rgb = read_rgb(img)
        if rgb.shape[:2] != self.shape:
            raise DatasetError(
                f"{img}: image is {rgb.shape[1]}x{rgb.shape[0]}, cam_params says {self.shape[1]}x{self.shape[0]}"
            )
        depth = read_depth_png(depth_file, self.depth_scale, self.shape)
        return Frame(
            index=i,
            timestamp_s=float(number),  # NICE-SLAM renders carry no timestamps: frame number
            rgb=rgb,
            depth_m=depth,
            K=self.K.copy(),
            world_from_sensor=check_rigid(pose, f"{self.root / 'traj.txt'} line {number + 1}"),
            meta={"source": str(img)},
        )
