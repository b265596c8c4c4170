"""16-bit greyscale PNG depth images straight to metres: one inflate, one compiled pass.

Depth cameras store depth as 16-bit greyscale PNGs (7-Scenes, TUM, Replica). Pillow, libspng
(``pyspng``) and ``imagecodecs`` all take 3.1–3.7 ms to decode a 640×480 one on this project's
machines, and the conversion to metres is another pass over the image. Most of that is the
reversal of PNG's row filters (Paeth, for most rows of a depth image), byte by byte in generic
code. Here the rows are unfiltered for two bytes a pixel and turned into metres through a table of
all 65,536 values in the same compiled pass, after ``zlib`` has inflated the image data: about
2 ms in all (ISA-L's inflate, where ``isal`` is installed, takes a further 0.7 ms off).

Only what depth cameras write is read this way: bit depth 16, colour type 0, no interlacing.
:func:`decode_depth_png` returns None for anything else (and without numba), and the caller reads
the file with Pillow. zlib checks the inflated data against its Adler-32 checksum, so a damaged
image is an error, not noise (ISA-L checks it too); the chunks' own CRCs are not checked (Pillow does not check IDAT
CRCs either).
"""

from __future__ import annotations

import struct
import zlib

try:  # ISA-L's inflate: the same bytes, about 2.7× zlib's speed (0.43 against 1.16 ms a frame)
    from isal import isal_zlib as _inflate
except ImportError:  # pragma: no cover - an optional dependency
    _inflate = zlib

import numpy as np
import numpy.typing as npt
from evmap.base.compiled import HAVE_NUMBA  # False without numba (or with EVMAP_NO_NUMBA)

from .frame import DatasetError

_SIGNATURE = b"\x89PNG\r\n\x1a\n"

if HAVE_NUMBA:
    from evmap.base.compiled import njit

    @njit(nogil=True, inline="always")
    def _paeth(a, b, c):  # pragma: no cover
        """PNG's Paeth predictor of a byte from its left ``a``, upper ``b`` and upper-left ``c``."""
        pa, pb, pc = abs(b - c), abs(a - c), abs(a + b - 2 * c)
        return a if (pa <= pb) & (pa <= pc) else (b if pb <= pc else c)

    @njit(nogil=True)
    def _unfilter_to_table(data, h, w, table, out):  # pragma: no cover
        """Undo the row filters of ``data`` (``h`` rows of ``1 + 2w`` bytes: a filter type, then
        big-endian 16-bit samples) in place and write ``table[sample]`` to ``out (h, w)``.

        Pixel by pixel, the two bytes of the pixel to the left (``a0, a1``) and above-left
        (``c0, c1``) carried along; the row above the first is zeros, as PNG defines.
        Returns the first row whose filter type is not 0–4, ``-2`` when the arrays disagree
        with ``h`` and ``w``, else ``-1``.

        capacity: ``data`` holds ``h·(1 + 2w)`` bytes, ``out`` is ``(h, w)`` and ``table`` has
        65,536 entries (checked below); ``cur`` and ``up`` are ``2w``-byte rows of ``data``
        (or the zero row), indexed below ``2w``."""
        stride = 1 + 2 * w
        if data.shape[0] < h * stride or out.shape[0] != h or out.shape[1] != w:
            return -2
        if table.shape[0] < 65536:
            return -2
        zero = np.zeros(2 * w, np.uint8)
        for r in range(h):
            kind = data[r * stride]
            if kind > 4:
                return r
            cur = data[r * stride + 1 : (r + 1) * stride]
            up = zero if r == 0 else data[(r - 1) * stride + 1 : r * stride]
            a0 = a1 = c0 = c1 = np.int32(0)
            for u in range(w):
                j = 2 * u
                x0, x1 = np.int32(cur[j]), np.int32(cur[j + 1])
                b0, b1 = np.int32(up[j]), np.int32(up[j + 1])
                if kind == 1:  # Sub
                    x0, x1 = x0 + a0, x1 + a1
                elif kind == 2:  # Up
                    x0, x1 = x0 + b0, x1 + b1
                elif kind == 3:  # Average
                    x0, x1 = x0 + ((a0 + b0) >> 1), x1 + ((a1 + b1) >> 1)
                elif kind == 4:  # Paeth
                    x0, x1 = x0 + _paeth(a0, b0, c0), x1 + _paeth(a1, b1, c1)
                x0, x1 = x0 & 0xFF, x1 & 0xFF
                cur[j], cur[j + 1] = x0, x1
                out[r, u] = table[(x0 << 8) | x1]
                a0, a1, c0, c1 = x0, x1, b0, b1
        return -1


def decode_depth_png(
    data: bytes, table: npt.NDArray[np.float32], path: object = "PNG"
) -> npt.NDArray[np.float32] | None:
    """``table[sample]`` for every pixel of a 16-bit greyscale PNG, ``(H, W)`` float32, or None
    when the PNG is of another kind (or numba is missing): the caller then decodes it otherwise.

    Args:
        data: the PNG file's bytes.
        table: ``(65536,)`` float32, e.g. metres of each raw value (invalid values 0).
        path: named in errors.

    Raises:
        DatasetError: a damaged file of the kind read here (truncated, bad image data).
    """
    if not HAVE_NUMBA or data[:8] != _SIGNATURE or data[12:16] != b"IHDR" or len(data) < 33:
        return None
    w, h, depth, colour, compression, filtering, interlace = struct.unpack(">IIBBBBB", data[16:29])
    if (depth, colour, compression, filtering, interlace) != (16, 0, 0, 0, 0) or not (w and h):
        return None
    chunks, pos, end = [], 8, len(data)
    while True:
        if pos + 8 > end:
            raise DatasetError(f"{path}: truncated PNG (no IEND chunk)")
        (n,) = struct.unpack(">I", data[pos : pos + 4])
        kind = data[pos + 4 : pos + 8]
        if pos + 12 + n > end:
            raise DatasetError(f"{path}: truncated PNG ({kind.decode('latin-1')} chunk cut short)")
        if kind == b"IDAT":
            chunks.append(data[pos + 8 : pos + 8 + n])
        elif kind == b"IEND":
            break
        pos += 12 + n
    expected = h * (1 + 2 * w)
    inflate = _inflate.decompressobj()
    try:  # never more than the header promises (a small file cannot inflate to gigabytes)
        raw = inflate.decompress(b"".join(chunks), expected + 1)
    except (zlib.error, _inflate.error) as exc:
        raise DatasetError(f"{path}: damaged PNG image data ({exc})") from None
    if len(raw) != expected or not inflate.eof:  # eof: the stream and its checksum were read
        if len(raw) > expected:
            what = "more bytes"
        else:
            what = f"{len(raw)} bytes" + ("" if inflate.eof else " (truncated stream)")
        raise DatasetError(f"{path}: PNG image data holds {what}, expected {expected} for {w}x{h}")
    buf = np.frombuffer(bytearray(raw), np.uint8)
    out = np.empty((h, w), np.float32)
    bad = _unfilter_to_table(buf, h, w, table, out)
    if bad >= 0:
        raise DatasetError(
            f"{path}: PNG row {bad} has an unknown filter type {buf[bad * (1 + 2 * w)]}"
        )
    if bad == -2:  # pragma: no cover - the sizes are computed above
        raise DatasetError(f"{path}: PNG decoder sizes disagree")
    return out
