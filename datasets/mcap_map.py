"""Messages of indexed MCAP files read through a memory map, without copies.

rosbags parses the MCAP summary (schemas, channels, chunk index) and decodes the messages; this
module only replaces its message loop for reading frames: rosbags copies every message three
times (the chunk, the record, the payload), which for 640×480 RGB-D frames costs as much as the
fusion of a frame's points. Here an uncompressed chunk is a slice of the file's memory map and a
message a slice of it (``memoryview``); an lz4 / zstd chunk is decompressed once. A non-zero
chunk CRC is checked, as rosbags does.

Used by :class:`evmap.datasets.rosbag.RosbagSequence` when every storage of the bag is an indexed
MCAP file without per-message compression; otherwise rosbags' own reader is used.
"""

from __future__ import annotations

import heapq
import mmap
import struct
import zlib
from collections.abc import Iterator
from pathlib import Path

from .frame import DatasetError

_MESSAGE = 0x05
_RECORD = struct.Struct("<BQ")  # opcode, length
_MESSAGE_HEAD = struct.Struct("<HIQ")  # channel id, sequence, log time (then publish time)
_MESSAGE_HEAD_SIZE = 22


def _decompressor(name: str):
    if name == "":
        return None
    if name == "lz4":
        from lz4.frame import decompress

        return decompress
    if name == "zstd":
        try:
            from compression import zstd  # Python ≥ 3.14
        except ImportError:
            from backports import zstd
        return zstd.decompress
    return False


class McapMap:
    """One MCAP file mapped into memory, with the chunk index rosbags read from its summary.

    Args:
        storage: an open ``rosbags.rosbag2.storage_mcap.McapReader`` (its ``path``, ``chunks``
            and ``connections`` are used).
    """

    def __init__(self, storage) -> None:
        self.path = Path(storage.path)
        self.chunks = list(storage.chunks)
        self.connections = list(storage.connections)
        self._file = open(self.path, "rb")
        try:
            self._map = mmap.mmap(self._file.fileno(), 0, access=mmap.ACCESS_READ)
        except (OSError, ValueError):
            self._file.close()
            raise
        self._view = memoryview(self._map)

    @staticmethod
    def usable(storage) -> bool:
        """Whether ``storage`` is an indexed MCAP reader this module can read."""
        return (
            type(storage).__name__ == "McapReader"
            and bool(getattr(storage, "chunks", None))
            and all(_decompressor(c.compression) is not False for c in storage.chunks)
        )

    def messages(
        self, channels: dict, start: int | None = None, stop: int | None = None
    ) -> Iterator[tuple[object, int, memoryview]]:
        """``(connection, log time ns, payload)`` of the messages on ``channels`` (channel id →
        the connection to yield) with ``start <= t < stop``, in time order (file order on ties).
        A chunk is read only when the merge reaches its first message time."""
        lo = -(2**63) if start is None else start
        hi = 2**63 if stop is None else stop
        sources = [
            self._chunk(c, channels, lo, hi)
            for c in self.chunks
            if lo <= c.message_end_time and c.message_start_time < hi
            and any(c.channel_count.get(cid, 0) for cid in channels)
        ]  # fmt: skip
        for t, _, conn, data in heapq.merge(*sources, key=lambda m: (m[0], m[1])):
            if conn is not None:
                yield conn, t, data

    def _chunk(self, chunk, channels: dict, lo: int, hi: int):
        yield chunk.message_start_time, -1, None, None  # opens the chunk only when it is due
        yield from self.chunk_messages(chunk, channels, lo, hi)

    def chunk_messages(self, chunk, channels: dict, lo: int, hi: int) -> list:
        """``(t, chunk offset, connection, payload view)`` of one chunk, sorted by time."""
        base = chunk.chunk_start_offset
        name = chunk.compression
        where = f"{self.path}: chunk at byte {base}"
        try:
            (crc,) = struct.unpack_from("<I", self._view, base + 9 + 24)
            at = base + 9 + 40 + len(name.encode())
            raw = self._view[at : at + chunk.compressed_size]
            if len(raw) != chunk.compressed_size:
                raise DatasetError(f"{where}: truncated file")
            decompress = _decompressor(name)
            records = raw if decompress is None else memoryview(decompress(raw))
        except struct.error:
            raise DatasetError(f"{where}: truncated file") from None
        except DatasetError:
            raise
        except Exception as exc:  # lz4 / zstd errors on corrupt data
            raise DatasetError(f"{where}: cannot decompress ({type(exc).__name__})") from None
        if len(records) != chunk.uncompressed_size:
            raise DatasetError(
                f"{where}: {len(records)} bytes where the index says {chunk.uncompressed_size}"
            )
        if crc and zlib.crc32(records) != crc:
            raise DatasetError(f"{where}: checksum mismatch (corrupt file)")
        out, pos, end = [], 0, len(records)
        try:
            while pos < end:
                op, size = _RECORD.unpack_from(records, pos)
                body, after = pos + 9, pos + 9 + size
                if after > end:
                    raise struct.error
                if op == _MESSAGE:
                    cid, _, t = _MESSAGE_HEAD.unpack_from(records, body)
                    if cid in channels and lo <= t < hi:
                        out.append(
                            (t, base, channels[cid], records[body + _MESSAGE_HEAD_SIZE : after])
                        )
                pos = after
        except struct.error:
            raise DatasetError(f"{where}: malformed record at byte {pos} of the chunk") from None
        out.sort(key=lambda m: m[0])
        return out

    def close(self) -> None:
        """Unmap the file (views still held elsewhere keep it mapped until they are dropped)."""
        try:
            self._view.release()
            self._map.close()
        except BufferError:  # a caller still holds a view of a message: the map goes with it
            pass
        self._file.close()
