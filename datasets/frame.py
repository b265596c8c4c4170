"""The shared data contract: one ``Frame`` per sensor sample, a ``Sequence`` of them."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field, replace
from typing import Protocol, runtime_checkable

import numpy as np
import numpy.typing as npt


class DatasetError(ValueError):
    """Bad or missing input data. The message is one line naming the file or frame."""


@dataclass(frozen=True, eq=False)
class Frame:
    """One sensor sample. Every field but ``index`` and ``timestamp_s`` is optional.

    Camera frames use the OpenCV convention (x right, y down, z forward); pixel ``(u, v)`` = (column,
    row) has its centre at integer coordinates, so a depth pixel back-projects to
    ``z · K⁻¹ [u, v, 1]ᵀ``.
    """

    index: int
    """Position of the frame in its sequence (after subsetting)."""
    timestamp_s: float
    """Capture time in seconds (sequence-relative or absolute, as the format gives it)."""
    rgb: npt.NDArray[np.uint8] | None = None
    """Colour image ``(H, W, 3)`` uint8, RGB order."""
    depth_m: npt.NDArray[np.float32] | None = None
    """Depth along the optical axis ``(H, W)`` float32 in metres; 0 or NaN = no measurement."""
    points: npt.NDArray[np.float32] | None = None
    """LiDAR points ``(N, 3)`` float32 in metres, sensor frame."""
    intensity: npt.NDArray[np.float32] | None = None
    """LiDAR remission ``(N,)`` float32, nominally in ``[0, 1]``."""
    K: npt.NDArray[np.float64] | None = None
    """Camera intrinsics ``(3, 3)`` float64, pixels."""
    world_from_sensor: npt.NDArray[np.float64] | None = None
    """Rigid pose ``(4, 4)`` float64 mapping sensor coordinates to world coordinates (metres)."""
    labels: npt.NDArray[np.int32] | None = None
    """Ground-truth class ids ``(H, W)`` or ``(N,)`` int32; −1 (or 255) = ignore."""
    noise_mask: npt.NDArray[np.bool_] | None = None
    """True where a corruption altered the sample, ``(H, W)`` or ``(N,)``."""
    evidence: npt.NDArray[np.float32] | None = None
    """Pre-computed evidence ``(H, W, K)`` or ``(N, K)`` float32 (synthetic://paper, or read from
    ``map-build --predictions``); an image's may lie on a coarser grid ``(h, w, K)``, ``h ≤ H``,
    ``w ≤ W`` (each pixel then takes its nearest cell)."""
    trust: npt.NDArray[np.float32] | None = None
    """Pre-computed trust α ``(H, W)`` or ``(N,)`` float32 in ``[0, 1]`` (a predictions file's
    ``alpha``); used instead of the α-Net's when present."""
    meta: dict[str, object] = field(default_factory=dict)
    """Free-form provenance (source file names, corruption applied)."""

    def __post_init__(self) -> None:
        where = f"frame {self.index}"
        if self.rgb is not None:
            _expect(
                self.rgb.ndim == 3 and self.rgb.shape[2] == 3,
                where,
                "rgb must be (H, W, 3)",
                self.rgb,
            )
            _expect(self.rgb.dtype == np.uint8, where, "rgb must be uint8", self.rgb)
        if self.depth_m is not None:
            _expect(self.depth_m.ndim == 2, where, "depth_m must be (H, W)", self.depth_m)
            _expect(
                self.depth_m.dtype == np.float32, where, "depth_m must be float32", self.depth_m
            )
        if self.rgb is not None and self.depth_m is not None:
            _expect(
                self.rgb.shape[:2] == self.depth_m.shape,
                where,
                "rgb and depth_m sizes differ",
                self.depth_m,
            )
        if self.points is not None:
            _expect(
                self.points.ndim == 2 and self.points.shape[1] == 3,
                where,
                "points must be (N, 3)",
                self.points,
            )
            if self.intensity is not None:
                _expect(
                    self.intensity.shape == self.points.shape[:1],
                    where,
                    "intensity must be (N,)",
                    self.intensity,
                )
        if self.K is not None:
            _expect(self.K.shape == (3, 3), where, "K must be (3, 3)", self.K)
        if self.world_from_sensor is not None:
            _expect(
                self.world_from_sensor.shape == (4, 4),
                where,
                "world_from_sensor must be (4, 4)",
                self.world_from_sensor,
            )
        grid = self.shape
        for name in ("labels", "noise_mask", "trust"):
            arr = getattr(self, name)
            if arr is not None and grid is not None:
                _expect(arr.shape == grid, where, f"{name} must have shape {grid}", arr)
        if self.evidence is not None and grid is not None:
            e_grid = self.evidence.shape[:-1]
            coarse = len(grid) == 2 == len(e_grid) and e_grid[0] <= grid[0] and e_grid[1] <= grid[1]
            _expect(
                e_grid == grid or coarse,
                where,
                f"evidence must have shape {grid} + (K,) (or a coarser image grid)",
                self.evidence,
            )

    @property
    def shape(self) -> tuple[int, ...] | None:
        """``(H, W)`` for camera frames, ``(N,)`` for LiDAR frames, None if neither is present."""
        if self.depth_m is not None:
            return self.depth_m.shape
        if self.rgb is not None:
            return self.rgb.shape[:2]
        if self.points is not None:
            return self.points.shape[:1]
        return None

    def with_(self, **changes: object) -> Frame:
        """A copy with some fields replaced (validated again)."""
        return replace(self, **changes)


def _expect(ok: bool, where: str, what: str, arr: np.ndarray) -> None:
    if not ok:
        raise DatasetError(f"{where}: {what}, got shape {tuple(arr.shape)} dtype {arr.dtype}")


@runtime_checkable
class Sequence(Protocol):
    """A recorded or generated sequence of frames."""

    name: str
    """Short name used for output files."""
    class_names: tuple[str, ...]
    """Names of the label classes (empty when the sequence has no labels)."""

    def __len__(self) -> int: ...

    def __getitem__(self, i: int) -> Frame: ...

    def __iter__(self) -> Iterator[Frame]: ...


class BaseSequence:
    """Iteration and bounds checking for readers that implement ``__len__`` and ``_load(i)``."""

    name: str = "sequence"
    class_names: tuple[str, ...] = ()

    def __len__(self) -> int:  # pragma: no cover - overridden
        raise NotImplementedError

    def _load(self, i: int) -> Frame:  # pragma: no cover - overridden
        raise NotImplementedError

    def __getitem__(self, i: int) -> Frame:
        n = len(self)
        if not -n <= i < n:
            raise IndexError(f"{self.name}: frame {i} out of range (0..{n - 1})")
        return self._load(i % n)

    def __iter__(self) -> Iterator[Frame]:
        for i in range(len(self)):
            yield self[i]

    def __repr__(self) -> str:
        return f"{type(self).__name__}(name={self.name!r}, frames={len(self)})"


def require_image_size(uri: str, n_frames: int, width: int, height: int) -> None:
    """Raise :class:`DatasetError` naming ``uri`` (``synthetic://NAME``) unless a generated
    camera sequence has at least one frame of at least 8x8 pixels."""
    if n_frames < 1 or width < 8 or height < 8:
        raise DatasetError(f"{uri}: bad size n_frames={n_frames} width={width} height={height}")


def select_indices(
    n: int,
    start: int = 0,
    stop: int | None = None,
    stride: int = 1,
    frames: list[int] | None = None,
) -> list[int]:
    """The positions a reader keeps out of ``n`` available samples.

    ``frames`` (explicit positions) wins over ``start``/``stop``/``stride`` (a Python slice).
    """
    if stride < 1:
        raise DatasetError(f"stride must be >= 1, got {stride}")
    if frames is not None:
        bad = [f for f in frames if not 0 <= f < n]
        if bad:
            raise DatasetError(f"frames {bad[:5]} out of range 0..{n - 1}")
        return list(frames)
    return list(range(n))[start:stop:stride]
