"""File readers shared by the dataset loaders; every error is a one-line ``DatasetError`` naming the file."""

from __future__ import annotations

import functools
import io
import warnings
from pathlib import Path

import numpy as np
import numpy.typing as npt

from .frame import DatasetError

#: Largest deviation from orthonormality (``|RᵀR − I|``, ``|det R − 1|``) accepted in a pose.
ROTATION_TOLERANCE = 1e-2


def read_rgb(path: Path) -> npt.NDArray[np.uint8]:
    """Read a colour image as ``(H, W, 3)`` uint8 RGB (JPEG files through libjpeg-turbo's
    ``simplejpeg`` where it is installed, else Pillow)."""
    from PIL import Image, UnidentifiedImageError

    if Path(path).suffix.lower() in (".jpg", ".jpeg"):
        rgb = _read_jpeg(Path(path))
        if rgb is not None:
            return rgb
    try:
        with Image.open(path) as img:
            img.load()
            return np.asarray(img.convert("RGB"), dtype=np.uint8)
    except FileNotFoundError:
        raise DatasetError(f"{path}: file not found") from None
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as exc:
        raise DatasetError(f"{path}: unreadable or truncated image ({exc})") from None


def _read_jpeg(path: Path) -> npt.NDArray[np.uint8] | None:
    """``(H, W, 3)`` RGB of a JPEG by ``simplejpeg``; None where that is not installed or cannot
    decode the file (Pillow then reads it, or names what is wrong with it)."""
    try:
        import simplejpeg
    except ImportError:
        return None
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise DatasetError(f"{path}: file not found") from None
    except OSError as exc:
        raise DatasetError(f"{path}: unreadable image ({exc})") from None
    try:
        return simplejpeg.decode_jpeg(data, colorspace="RGB")
    except ValueError:  # not a JPEG it decodes: Pillow decides (and names what is wrong)
        return None


def read_depth_png(
    path: Path, scale: float, shape: tuple[int, int] | None = None, invalid: tuple[int, ...] = (0,)
) -> npt.NDArray[np.float32]:
    """Read a 16-bit depth PNG and convert it to metres (``value / scale``).

    Args:
        path: the PNG file.
        scale: raw units per metre (1000 for millimetres, 5000 for TUM).
        shape: expected ``(H, W)``; a mismatch is an error.
        invalid: raw values meaning "no measurement" (become 0).
    """
    from PIL import Image, UnidentifiedImageError

    from .png16 import decode_depth_png

    try:
        data = Path(path).read_bytes()
    except FileNotFoundError:
        raise DatasetError(f"{path}: file not found") from None
    except OSError as exc:
        raise DatasetError(f"{path}: unreadable depth image ({exc})") from None
    table = _depth_table(float(scale), tuple(int(v) for v in invalid))
    depth = decode_depth_png(data, table, path)  # 16-bit greyscale: one compiled pass
    if depth is not None:
        if shape is not None and depth.shape != tuple(shape):
            raise DatasetError(
                f"{path}: depth is {depth.shape[1]}x{depth.shape[0]}, expected {shape[1]}x{shape[0]}"
            )
        return depth
    try:
        with Image.open(io.BytesIO(data)) as img:
            img.load()
            raw = np.asarray(img)
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as exc:
        raise DatasetError(f"{path}: unreadable or truncated depth image ({exc})") from None
    if raw.ndim != 2 or raw.dtype not in (np.uint16, np.int32, np.uint32):
        raise DatasetError(
            f"{path}: depth must be a single-channel 16-bit PNG, got shape {raw.shape} dtype {raw.dtype}"
        )
    if shape is not None and raw.shape != tuple(shape):
        raise DatasetError(
            f"{path}: depth is {raw.shape[1]}x{raw.shape[0]}, expected {shape[1]}x{shape[0]}"
        )
    if raw.dtype == np.uint16:  # one gather through a table of all 65,536 values
        return table[raw]
    depth = raw.astype(np.float32) / np.float32(scale)
    for value in invalid:
        depth[raw == value] = 0.0
    return depth


@functools.lru_cache(maxsize=8)
def _depth_table(scale: float, invalid: tuple[int, ...]) -> npt.NDArray[np.float32]:
    """``value / scale`` in float32 for every 16-bit value, 0 for the ``invalid`` ones (read-only)."""
    table = np.arange(65536, dtype=np.float32) / np.float32(scale)
    table[[v for v in invalid if 0 <= v < 65536]] = 0.0
    table.flags.writeable = False
    return table


def read_matrix(path: Path, shape: tuple[int, int]) -> npt.NDArray[np.float64]:
    """Read a whitespace-separated matrix file of the given shape."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # an empty file is reported below as a wrong shape
            m = np.loadtxt(path, dtype=np.float64, ndmin=2)
    except FileNotFoundError:
        raise DatasetError(f"{path}: file not found") from None
    except ValueError as exc:
        raise DatasetError(f"{path}: not a numeric matrix ({exc})") from None
    if m.shape != shape:
        raise DatasetError(
            f"{path}: expected a {shape[0]}x{shape[1]} matrix, got {m.shape[0]}x{m.shape[1]}"
        )
    return m


def parse_numbers(text: str, n: int, where: str) -> npt.NDArray[np.float64]:
    """Exactly ``n`` whitespace-separated numbers from ``text`` (``DatasetError`` naming ``where``)."""
    try:
        values = np.array([float(v) for v in text.split()])
    except ValueError:
        raise DatasetError(f"{where}: non-numeric values") from None
    if values.size != n:
        raise DatasetError(f"{where}: expected {n} numbers, got {values.size}")
    return values


def read_rows(path: Path, n: int) -> list[npt.NDArray[np.float64]]:
    """Every non-blank line of ``path`` as ``n`` numbers (errors name ``path:line``)."""
    if not path.is_file():
        raise DatasetError(f"{path}: file not found")
    lines = path.read_text().splitlines()
    return [
        parse_numbers(line, n, f"{path}:{i}") for i, line in enumerate(lines, 1) if line.strip()
    ]


def check_rigid(T: npt.ArrayLike, where: str) -> npt.NDArray[np.float64]:
    """Validate a 4x4 rigid transform and return it with its rotation re-orthonormalised (SVD).

    Raises ``DatasetError`` (naming ``where``) for NaN/inf, a bad last row, or a rotation that is off
    by more than :data:`ROTATION_TOLERANCE`.
    """
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4):
        raise DatasetError(f"{where}: pose must be 4x4, got {T.shape}")
    if not np.isfinite(T).all():
        raise DatasetError(f"{where}: pose contains NaN or inf")
    if not np.allclose(T[3], [0, 0, 0, 1], atol=1e-6):
        raise DatasetError(f"{where}: pose last row must be [0 0 0 1], got {T[3].tolist()}")
    R = T[:3, :3]
    orth = np.abs(R.T @ R - np.eye(3)).max()
    det = np.linalg.det(R)
    if orth > ROTATION_TOLERANCE or abs(det - 1) > ROTATION_TOLERANCE:
        raise DatasetError(
            f"{where}: pose is not rigid (|RᵀR − I| = {orth:.3g}, det R = {det:.4g})"
        )
    u, _, vt = np.linalg.svd(R)
    out = T.copy()
    out[:3, :3] = u @ vt
    return out


def quaternion_to_rotation(qx: float, qy: float, qz: float, qw: float) -> npt.NDArray[np.float64]:
    """Rotation matrix ``(3, 3)`` of a unit quaternion (Hamilton, scalar last; normalised first)."""
    q = np.array([qw, qx, qy, qz], dtype=np.float64)
    norm = np.linalg.norm(q)
    if not np.isfinite(norm) or norm < 1e-9:
        raise DatasetError(f"quaternion {q.tolist()} has no direction")
    w, x, y, z = q / norm
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def intrinsics(fx: float, fy: float, cx: float, cy: float) -> npt.NDArray[np.float64]:
    """Pinhole matrix ``K`` ``(3, 3)``."""
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def require_dir(path: Path, what: str) -> Path:
    """``path`` as a Path, or a ``DatasetError`` saying it is missing."""
    path = Path(path)
    if not path.is_dir():
        raise DatasetError(f"{path}: {what} folder not found")
    return path
