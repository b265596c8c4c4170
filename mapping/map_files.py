"""Map files: checksummed ``.npz`` archives, binary PLY point clouds, and the error a bad map file raises."""

from __future__ import annotations

import hashlib
from collections.abc import Mapping
from pathlib import Path

import numpy as np
from evmap.base.files import atomic_write


class MapFileError(ValueError):
    """A map or checkpoint file is missing, corrupt, of the wrong version or the wrong kind."""


def arrays_checksum(arrays: Mapping[str, np.ndarray]) -> str:
    """SHA-256 over names, dtypes, shapes and bytes of the arrays (sorted by name)."""
    h = hashlib.sha256()
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        h.update(f"{name}|{a.dtype.str}|{a.shape}|".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def save_npz(path: str | Path, arrays: Mapping[str, np.ndarray]) -> None:
    """Write arrays to ``path`` (``.npz``, no pickles) atomically, with a ``checksum`` entry."""
    payload = {k: np.asarray(v) for k, v in arrays.items()}
    for name, a in payload.items():
        if a.dtype == object:
            raise TypeError(f"array {name!r} has dtype object; maps hold plain arrays only")
    payload["checksum"] = np.array(arrays_checksum(payload))
    with atomic_write(path) as fh:
        np.savez(fh, **payload)


def load_npz(path: str | Path) -> dict[str, np.ndarray]:
    """Read an archive written by :func:`save_npz`, verifying its checksum (``MapFileError``)."""
    path = Path(path)
    if not path.is_file():
        raise MapFileError(f"{path}: file not found")
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except Exception as exc:  # zipfile / format errors of a corrupt archive
        raise MapFileError(
            f"{path}: not a readable .npz archive ({type(exc).__name__}: {exc})"
        ) from None
    stored = arrays.pop("checksum", None)
    if stored is None:
        raise MapFileError(f"{path}: no checksum (not written by evmap?)")
    if str(stored) != arrays_checksum(arrays):
        raise MapFileError(f"{path}: checksum mismatch (file corrupt)")
    return arrays


def classes_comment(class_names) -> str:
    """The ``evmap classes K 0:name 1:name …`` header comment of a PLY (spaces in names as ``_``)."""
    names = [n.replace(" ", "_") for n in class_names]
    return f"evmap classes {len(names)} " + " ".join(f"{i}:{n}" for i, n in enumerate(names))


_PLY_TYPES = {
    np.dtype("float32"): "float",
    np.dtype("float64"): "double",
    np.dtype("uint8"): "uchar",
    np.dtype("int32"): "int",
    np.dtype("int16"): "short",
}


def _ply_layout(
    fields: Mapping[str, np.ndarray], comments: list[str] | None, n_total: int
) -> tuple[bytes, list]:
    """The PLY header for ``n_total`` vertices with ``fields``' properties, and the record dtype."""
    header = ["ply", "format binary_little_endian 1.0"]
    for c in comments or []:
        text = " ".join(str(c).split())
        if not text.isascii():
            raise ValueError(f"PLY comment {text!r} is not ASCII")
        header.append(f"comment {text}")
    header.append(f"element vertex {n_total}")
    dtype = []
    for name, a in fields.items():
        if a.dtype not in _PLY_TYPES:
            raise ValueError(f"PLY field {name!r} has unsupported dtype {a.dtype}")
        header.append(f"property {_PLY_TYPES[a.dtype]} {name}")
        dtype.append((name, a.dtype.newbyteorder("<")))
    header.append("end_header")
    return ("\n".join(header) + "\n").encode("ascii"), dtype


def _ply_records(cols: Mapping[str, np.ndarray], dtype: list) -> bytes:
    n = len(next(iter(cols.values())))
    if [(name, np.dtype(t).newbyteorder("=")) for name, t in dtype] != [
        (name, a.dtype.newbyteorder("=")) for name, a in cols.items()
    ]:
        raise ValueError("PLY parts differ in their fields")
    rec = np.empty(n, dtype=dtype)
    for name, a in cols.items():
        if a.shape != (n,):
            raise ValueError(f"PLY field {name!r} has shape {a.shape}, expected ({n},)")
        rec[name] = a
    return rec.tobytes()


def write_ply(
    path: str | Path, fields: Mapping[str, np.ndarray], comments: list[str] | None = None
) -> None:
    """Write a binary little-endian PLY with one ``vertex`` element (atomic).

    ``fields`` maps property names to ``(N,)`` arrays of float32/float64/uint8/int32/int16, in order;
    ``comments`` become ``comment`` header lines (one line each, ASCII).
    """
    cols = {k: np.asarray(v) for k, v in fields.items()}
    n = len(next(iter(cols.values())))
    header, dtype = _ply_layout(cols, comments, n)
    body = _ply_records(cols, dtype)
    with atomic_write(path) as fh:
        fh.write(header)
        fh.write(body)


def write_ply_parts(path: str | Path, parts, n_total: int) -> int:
    """Write one PLY from ``parts``, an iterable of ``(fields, comments)`` with the same fields
    (the first part's comments make the header), one part in memory at a time (atomic).
    ``n_total`` must be the sum of the parts' lengths; returns it."""
    written, dtype = 0, None
    with atomic_write(path) as fh:
        for fields, comments in parts:
            cols = {k: np.asarray(v) for k, v in fields.items()}
            if dtype is None:
                header, dtype = _ply_layout(cols, comments, n_total)
                fh.write(header)
            fh.write(_ply_records(cols, dtype))
            written += len(next(iter(cols.values())))
        if dtype is None:
            raise ValueError("no PLY parts to write")
        if written != n_total:
            raise ValueError(f"PLY parts hold {written} vertices, the header says {n_total}")
    return written


def write_mesh_ply(
    path: str | Path, fields: Mapping[str, np.ndarray], triangles: np.ndarray, comments: list[str] | None = None
) -> None:
    """Write a binary little-endian PLY mesh (atomic): one ``vertex`` element with ``fields``
    (as :func:`write_ply`) and one ``face`` element of ``triangles (F, 3)`` vertex indices
    (``property list uchar int vertex_indices``)."""
    cols = {k: np.asarray(v) for k, v in fields.items()}
    n = len(next(iter(cols.values())))
    tri = np.asarray(triangles, np.int64).reshape(-1, 3)
    if tri.size and (tri.min() < 0 or tri.max() >= n):
        raise ValueError(f"PLY faces index vertices outside 0 … {n - 1}")
    header, dtype = _ply_layout(cols, comments, n)
    head = header.decode("ascii").replace(
        "end_header\n", f"element face {len(tri)}\nproperty list uchar int vertex_indices\nend_header\n"
    )
    faces = np.empty(len(tri), dtype=[("n", "u1"), ("v", "<i4", (3,))])
    faces["n"] = 3
    faces["v"] = tri
    with atomic_write(path) as fh:
        fh.write(head.encode("ascii"))
        fh.write(_ply_records(cols, dtype))
        fh.write(faces.tobytes())
