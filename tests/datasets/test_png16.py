"""The compiled 16-bit depth PNG decoder against Pillow: every row filter, split image data, the
real 7-Scenes frames; other PNG kinds go to Pillow; damaged files are one-line errors."""

from __future__ import annotations

import struct
import zlib

import numpy as np
import pytest
from evmap.datasets.frame import DatasetError
from evmap.datasets.frame_files import _depth_table, read_depth_png
from evmap.datasets.png16 import HAVE_NUMBA, decode_depth_png
from PIL import Image

pytestmark = pytest.mark.skipif(not HAVE_NUMBA, reason="the compiled decoder needs numba")
TABLE = np.arange(65536, dtype=np.float32)  # the raw value itself


def _chunk(kind: bytes, body: bytes) -> bytes:
    return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))


def _filter_row(kind: int, row: np.ndarray, up: np.ndarray) -> np.ndarray:
    """PNG's filter ``kind`` of one row of bytes (2 bytes a pixel), by the specification's
    definitions (the predictors read the unfiltered bytes, so the row is filtered at once)."""
    r, b = row.astype(np.int32), up.astype(np.int32)
    a = np.concatenate([[0, 0], r[:-2]])
    c = np.concatenate([[0, 0], b[:-2]])
    if kind == 0:
        pred = np.zeros_like(r)
    elif kind == 1:
        pred = a
    elif kind == 2:
        pred = b
    elif kind == 3:
        pred = (a + b) // 2
    else:
        p = a + b - c
        pa, pb, pc = np.abs(p - a), np.abs(p - b), np.abs(p - c)
        pred = np.where((pa <= pb) & (pa <= pc), a, np.where(pb <= pc, b, c))
    return ((r - pred) % 256).astype(np.uint8)


def _png16(img: np.ndarray, kinds: list[int], n_idat: int = 3) -> bytes:
    """A 16-bit greyscale PNG of ``img`` with row ``r`` filtered by ``kinds[r]``."""
    h, w = img.shape
    rows = img.astype(">u2").view(np.uint8).reshape(h, 2 * w)
    up = np.zeros(2 * w, np.uint8)
    body = b""
    for r in range(h):
        body += bytes([kinds[r]]) + _filter_row(kinds[r], rows[r], up).tobytes()
        up = rows[r]
    z = zlib.compress(body, 6)
    cuts = np.linspace(0, len(z), n_idat + 1).astype(int)
    ihdr = struct.pack(">IIBBBBB", w, h, 16, 0, 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", ihdr)
            + b"".join(_chunk(b"IDAT", z[a:b]) for a, b in zip(cuts[:-1], cuts[1:], strict=True))
            + _chunk(b"IEND", b""))  # fmt: skip


def _pillow(data: bytes, tmp_path) -> np.ndarray:
    (tmp_path / "p.png").write_bytes(data)
    with Image.open(tmp_path / "p.png") as im:
        return np.asarray(im)


@pytest.mark.parametrize("seed", [0, 1])
def test_every_row_filter_decodes_as_pillow_decodes_it(tmp_path, seed):
    rng = np.random.default_rng(seed)
    h, w = 23, 17
    smooth = np.cumsum(rng.integers(-300, 300, (h, w)), axis=1) + 30000  # depth-like
    img = np.where(rng.random((h, w)) < 0.2, rng.integers(0, 65536, (h, w)), smooth)
    img = np.clip(img, 0, 65535).astype(np.uint16)
    kinds = [int(k) for k in rng.integers(0, 5, h)]
    kinds[:5] = [0, 1, 2, 3, 4]  # each filter on the first row too (no row above)
    data = _png16(img, kinds)
    ours = decode_depth_png(data, TABLE)
    np.testing.assert_array_equal(_pillow(data, tmp_path), img)  # the encoder above is right
    np.testing.assert_array_equal(ours, img.astype(np.float32))


def test_a_large_skewed_frame_with_random_filters_decodes_as_pillow_decodes_it(tmp_path):
    """640×480 with every filter at random rows, depth-like runs, holes and bursts of noise."""
    rng = np.random.default_rng(5)
    h, w = 480, 640
    img = np.cumsum(rng.integers(-40, 40, (h, w)), axis=1) + 2000
    img[rng.random((h, w)) < 0.05] = 0  # holes
    img[100:140] = rng.integers(0, 65536, (40, w))  # a burst of noise
    img[300:, 500:] = 65535  # a saturated block
    img = np.clip(img, 0, 65535).astype(np.uint16)
    data = _png16(img, [int(k) for k in rng.integers(0, 5, h)], n_idat=7)
    np.testing.assert_array_equal(_pillow(data, tmp_path), img)
    np.testing.assert_array_equal(decode_depth_png(data, TABLE), img.astype(np.float32))


def test_real_depth_frames_give_pillows_metres(shared_data):
    folder = shared_data / "7scenes-redkitchen-seq01"
    table = _depth_table(1000.0, (0, 65535))
    for i in (0, 13, 57):
        path = folder / f"frame-{i:06d}.depth.png"
        with Image.open(path) as im:
            expected = table[np.asarray(im)]
        got = read_depth_png(path, 1000.0, (480, 640), (0, 65535))
        assert got.dtype == np.float32 and (got == expected).all()
        assert got.max() > 1.0 and (got == 0).any()


def test_other_png_kinds_go_to_pillow(tmp_path):
    Image.fromarray(np.full((4, 5), 7, np.uint8)).save(tmp_path / "g8.png")
    assert decode_depth_png((tmp_path / "g8.png").read_bytes(), TABLE) is None
    with pytest.raises(DatasetError, match="g8.png: depth must be a single-channel 16-bit PNG"):
        read_depth_png(tmp_path / "g8.png", 1000.0)
    assert decode_depth_png(b"not a png", TABLE) is None


def test_damaged_files_are_one_line_errors_naming_them(tmp_path):
    img = np.arange(12 * 9, dtype=np.uint16).reshape(12, 9) * 500
    good = _png16(img, [4] * 12, n_idat=1)
    path = tmp_path / "d.png"
    cases = {
        "truncated PNG": good[: len(good) - 40],
        "damaged PNG image data": good[:60] + bytes([good[60] ^ 0xFF]) + good[61:],
    }
    # a filter byte of 7 in row 5
    body = b"".join(bytes([7 if r == 5 else 0]) + img[r].astype(">u2").tobytes() for r in range(12))
    ihdr = struct.pack(">IIBBBBB", 9, 12, 16, 0, 0, 0, 0)
    cases["row 5 has an unknown filter type 7"] = (
        b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", ihdr) + _chunk(b"IDAT", zlib.compress(body))
        + _chunk(b"IEND", b"")
    )  # fmt: skip
    # an image that claims fewer rows than its data holds; one whose zlib stream stops early
    big = _png16(np.zeros((40, 9), np.uint16), [0] * 40, n_idat=1)
    ihdr_small = struct.pack(">IIBBBBB", 9, 12, 16, 0, 0, 0, 0)
    start = 8 + 25  # after the signature and the IHDR chunk
    cases["more bytes, expected 228 for 9x12"] = (
        b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", ihdr_small) + big[start:]
    )
    z = zlib.compress(b"".join(bytes([0]) + img[r].astype(">u2").tobytes() for r in range(12)))
    cases["truncated stream"] = (
        b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", ihdr) + _chunk(b"IDAT", z[:-4]) + _chunk(b"IEND", b"")
    )  # fmt: skip
    for message, data in cases.items():
        path.write_bytes(data)
        with pytest.raises(DatasetError, match=f"d.png: .*{message}"):
            read_depth_png(path, 1000.0)
