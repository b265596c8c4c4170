"""Microsoft 7-Scenes and 3DMatch RGB-D sequences.

Layout: ``frame-XXXXXX.color.(jpg|png)``, ``frame-XXXXXX.depth.png`` (uint16 millimetres; 0 and
65535 = no measurement), ``frame-XXXXXX.pose.txt`` (4x4 camera-to-world, metres). The folder is a
sequence itself or holds ``seq-XX/`` sub-folders (all used in sorted order unless ``seq`` names
some). ``camera-intrinsics.txt`` (3x3) is looked up in the sequence folder, then its parent; without
it 7-Scenes' published Kinect intrinsics (fx = fy = 585, cx = 320, cy = 240) are used.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from .frame import BaseSequence, DatasetError, Frame, select_indices
from .frame_files import check_rigid, intrinsics, read_depth_png, read_matrix, read_rgb, require_dir
from .registry import register

DEFAULT_K = intrinsics(585.0, 585.0, 320.0, 240.0)
_FRAME = re.compile(r"^frame-(\d+)\.color\.(jpg|png)$")


@register("7scenes")
class SevenScenesDataset(BaseSequence):
    """7-Scenes / 3DMatch reader.

    Args:
        data_dir: a sequence folder (``frame-*`` files) or a scene folder with ``seq-XX/``.
        seq: sub-folder name(s) to use, e.g. ``"seq-01"`` or ``["seq-01", "seq-02"]``.
        start, stop, stride, frames: frame subset (see ``select_indices``).
        depth_scale: raw depth units per metre (1000).
        K: override the intrinsics ``(3, 3)``.
    """

    def __init__(
        self,
        data_dir: Path,
        seq: str | list[str] | None = None,
        start: int = 0,
        stop: int | None = None,
        stride: int = 1,
        frames: list[int] | None = None,
        depth_scale: float = 1000.0,
        K: np.ndarray | None = None,
    ) -> None:
        root = require_dir(Path(data_dir), "7-Scenes sequence")
        self.name = root.name
        seq_dirs = self._sequence_dirs(root, seq)
        self._items: list[tuple[Path, str, str, np.ndarray]] = []
        self.warnings: list[str] = []
        """Things a user should know (e.g. intrinsics assumed), for the run's log."""
        for d in seq_dirs:
            k = (
                np.asarray(K, dtype=np.float64)
                if K is not None
                else self._intrinsics(d, self.warnings)
            )
            for color in sorted(p for p in d.iterdir() if _FRAME.match(p.name)):
                stem = color.name.split(".color.")[0]
                self._items.append((d, stem, color.suffix, k))
        if not self._items:
            raise DatasetError(f"{root}: no frame-XXXXXX.color.jpg/png files found")
        keep = select_indices(len(self._items), start, stop, stride, frames)
        self._items = [self._items[i] for i in keep]
        self.depth_scale = depth_scale

    @staticmethod
    def can_read(path: Path) -> bool:
        """True for a folder with ``frame-*.color.*`` files or ``seq-*/`` sub-folders holding them."""
        if not path.is_dir():
            return False
        if any(_FRAME.match(p.name) for p in path.iterdir()):
            return True
        return any(
            d.is_dir()
            and d.name.startswith("seq-")
            and any(_FRAME.match(p.name) for p in d.iterdir())
            for d in path.iterdir()
        )

    @staticmethod
    def _sequence_dirs(root: Path, seq: str | list[str] | None) -> list[Path]:
        if seq is not None:
            names = [seq] if isinstance(seq, str) else list(seq)
            return [require_dir(root / n, "7-Scenes sub-sequence") for n in names]
        subs = sorted(d for d in root.iterdir() if d.is_dir() and d.name.startswith("seq-"))
        return subs or [root]

    @staticmethod
    def _intrinsics(seq_dir: Path, warnings: list[str]) -> np.ndarray:
        for candidate in (
            seq_dir / "camera-intrinsics.txt",
            seq_dir.parent / "camera-intrinsics.txt",
        ):
            if candidate.is_file():
                return read_matrix(candidate, (3, 3))
        warnings.append(
            f"{seq_dir}: no camera-intrinsics.txt; using the 7-Scenes Kinect intrinsics (fx = fy = 585, "
            "cx = 320, cy = 240) — right for 7-Scenes, wrong for any other camera"
        )
        return DEFAULT_K.copy()

    def __len__(self) -> int:
        return len(self._items)

    def _load(self, i: int) -> Frame:
        d, stem, ext, k = self._items[i]
        rgb = read_rgb(d / f"{stem}.color{ext}")
        depth = read_depth_png(d / f"{stem}.depth.png", self.depth_scale, rgb.shape[:2], (0, 65535))
        pose_file = d / f"{stem}.pose.txt"
        pose = check_rigid(read_matrix(pose_file, (4, 4)), str(pose_file))
        number = int(stem.split("-")[1])
        return Frame(
            index=i,
            timestamp_s=number / 30.0,  # 7-Scenes has no timestamps; Kinect v1 runs at 30 Hz
            rgb=rgb,
            depth_m=depth,
            K=k.copy(),
            world_from_sensor=pose,
            meta={"source": str(d / stem)},
        )
