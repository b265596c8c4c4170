"""A folder of plain photographs: RGB only, no depth, poses or labels.

Layout: image files (``.jpg``, ``.jpeg``, ``.png``) and nothing else, read in sorted name order.
Such a folder cannot be mapped (no depth, no poses) but it feeds what needs clean real images
only: label-free α training with the ``mask`` target (``map-train --also FOLDER``) and the
clean-trust check (``map-eval selectivity``). ``FOLDER?start=0&stop=5`` keeps the first five.
"""

from __future__ import annotations

from pathlib import Path

from .frame import BaseSequence, DatasetError, Frame, select_indices
from .frame_files import read_rgb, require_dir
from .registry import register

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")


def _files(path: Path) -> list[Path]:
    return sorted(p for p in path.iterdir() if not p.name.startswith("."))


@register("images")
class ImageFolder(BaseSequence):
    """Photographs as frames with ``rgb`` only (``K``, ``depth_m`` and the pose are None).

    Args:
        data_dir: the folder.
        start, stop, stride, frames: image subset (see ``select_indices``).
    """

    def __init__(
        self,
        data_dir: Path,
        start: int = 0,
        stop: int | None = None,
        stride: int = 1,
        frames: list[int] | None = None,
    ) -> None:
        root = require_dir(Path(data_dir), "image folder")
        self.name = root.name
        images = [p for p in _files(root) if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES]
        if not images:
            raise DatasetError(f"{root}: no .jpg/.jpeg/.png images found")
        self._images = [images[i] for i in select_indices(len(images), start, stop, stride, frames)]
        self.warnings: list[str] = []

    @staticmethod
    def can_read(path: Path) -> bool:
        """True for a folder holding images and nothing else (no depth, poses or sub-folders)."""
        if not path.is_dir():
            return False
        files = _files(path)
        return bool(files) and all(
            p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES for p in files
        )

    def __len__(self) -> int:
        return len(self._images)

    def _load(self, i: int) -> Frame:
        path = self._images[i]
        return Frame(index=i, timestamp_s=float(i), rgb=read_rgb(path), meta={"source": path.name})
