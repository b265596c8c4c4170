"""Messages of indexed MCAP files and ROS 1 bags read through a memory map, without copies.

rosbags parses the indexes (MCAP: the summary's schemas, channels and chunk index; ROS 1: the
connections, chunk infos and per-connection message indexes) and decodes the messages; this
module only replaces its message loop for reading frames. rosbags copies every message two
(ROS 1: the chunk, the payload) or three times (MCAP: the chunk, the record, the payload), which
for 640×480 RGB-D frames costs as much as a tenth of the fusion of a frame's points. Here an
uncompressed chunk is a slice of the file's memory map and a message a slice of it
(``memoryview``); a compressed chunk (MCAP lz4 / zstd, ROS 1 bz2 / lz4) is decompressed once.
A non-zero MCAP chunk CRC is checked, as rosbags does.

Used by :class:`evmap.datasets.rosbag.RosbagSequence` for a ROS 1 bag, and for a ROS 2 bag or
``.mcap`` file whose storages are all indexed MCAP files without per-message compression;
otherwise (sqlite3, unindexed MCAP) rosbags' own reader is used.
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
    """None for no compression, the function for a known one, False for an unknown one."""
    if name in ("", "none"):
        return None
    if name == "bz2":
        from bz2 import decompress

        return decompress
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


def _inflate(raw: memoryview, name: str, where: str) -> memoryview:
    """A chunk's records: ``raw`` itself when uncompressed, else decompressed once;
    ``DatasetError`` naming ``where`` for an unknown compression or corrupt data."""
    decompress = _decompressor(name)
    if decompress is None:
        return raw
    if decompress is False:
        raise DatasetError(f"{where}: unsupported compression {name!r}")
    try:
        return memoryview(decompress(raw))
    except Exception as exc:  # bz2 / lz4 / zstd errors on corrupt data
        raise DatasetError(f"{where}: cannot decompress ({type(exc).__name__})") from None


class _FileMap:
    """A file mapped read-only into memory (``_view``)."""

    def __init__(self, path) -> None:
        self.path = Path(path)
        self._file = open(self.path, "rb")
        try:
            self._map = mmap.mmap(self._file.fileno(), 0, access=mmap.ACCESS_READ)
        except (OSError, ValueError):
            self._file.close()
            raise
        self._view = memoryview(self._map)

    def close(self) -> None:
        """Unmap the file (views still held elsewhere keep it mapped until they are dropped)."""
        self._release()
        try:
            self._view.release()
            self._map.close()
        except BufferError:  # a caller still holds a view of a message: the map goes with it
            pass
        self._file.close()

    def _release(self) -> None:
        pass


class McapMap(_FileMap):
    """One MCAP file mapped into memory, with the chunk index rosbags read from its summary.

    Args:
        storage: an open ``rosbags.rosbag2.storage_mcap.McapReader`` (its ``path``, ``chunks``
            and ``connections`` are used).
    """

    def __init__(self, storage) -> None:
        super().__init__(storage.path)
        self.chunks = list(storage.chunks)
        self.connections = list(storage.connections)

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
        except struct.error:
            raise DatasetError(f"{where}: truncated file") from None
        if len(raw) != chunk.compressed_size:
            raise DatasetError(f"{where}: truncated file")
        records = _inflate(raw, name, where)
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


_ROS1_MSGDATA, _ROS1_CHUNK, _ROS1_CONNECTION = 2, 5, 7
_U32 = struct.Struct("<I")


def _ros1_fields(view: memoryview, pos: int) -> tuple[dict[bytes, memoryview], int]:
    """The ``name=value`` fields of the ROS 1 record header at ``pos`` and where its data starts."""
    (size,) = _U32.unpack_from(view, pos)
    at, end, fields = pos + 4, pos + 4 + size, {}
    while at < end:
        (n,) = _U32.unpack_from(view, at)
        field = view[at + 4 : at + 4 + n]
        eq = bytes(field[:32]).index(b"=")
        fields[bytes(field[:eq])] = field[eq + 1 :]
        at += 4 + n
    if at != end:
        raise struct.error
    return fields, end


class Ros1Map(_FileMap):
    """One ROS 1 bag mapped into memory, with the indexes rosbags read from it.

    Args:
        reader: an open ``rosbags.rosbag1.Reader`` (its ``path``, ``connections`` and
            ``indexes`` — per connection id, the ``(time, chunk position, offset)`` of every
            message — are used).
    """

    def __init__(self, reader) -> None:
        super().__init__(reader.path)
        self.connections = list(reader.connections)
        self.indexes = reader.indexes
        self._chunk = (-1, None)  # (position, records) of the chunk read last

    @staticmethod
    def usable(reader) -> bool:
        """Whether ``reader`` is an open rosbags ROS 1 reader this module can read."""
        return type(reader).__module__.startswith("rosbags.rosbag1") and isinstance(
            getattr(reader, "indexes", None), dict
        )

    def messages(
        self, channels: dict, start: int | None = None, stop: int | None = None
    ) -> Iterator[tuple[object, int, memoryview]]:
        """``(connection, time ns, payload)`` of the messages on ``channels`` (connection id →
        the connection to yield) with ``start <= t < stop``, in time order, as rosbags yields them."""

        def tagged(cid: int):
            return ((e, cid) for e in self.indexes.get(cid, ()))

        streams = [tagged(cid) for cid in channels]
        for entry, cid in heapq.merge(*streams, key=lambda m: m[0].time):
            if start is not None and entry.time < start:
                continue
            if stop is not None and entry.time >= stop:
                return
            yield channels[cid], entry.time, self._payload(entry, cid)

    def _records(self, pos: int) -> memoryview:
        if self._chunk[0] != pos:
            where = f"{self.path}: chunk at byte {pos}"
            try:
                fields, at = _ros1_fields(self._view, pos)
                if fields.get(b"op", b"\x00")[0] != _ROS1_CHUNK:
                    raise DatasetError(f"{where}: not a chunk record (corrupt index)")
                name = bytes(fields.get(b"compression", b"none")).decode("ascii", "replace")
                (size,) = _U32.unpack_from(self._view, at)
                raw = self._view[at + 4 : at + 4 + size]
            except struct.error:
                raise DatasetError(f"{where}: truncated file") from None
            if len(raw) != size:
                raise DatasetError(f"{where}: truncated file")
            self._chunk = (pos, _inflate(raw, name, where))
        return self._chunk[1]

    def _payload(self, entry, cid: int) -> memoryview:
        records = self._records(entry.chunk_pos)
        pos = entry.offset
        where = f"{self.path}: message at {entry.time} ns (chunk at byte {entry.chunk_pos})"
        try:
            while True:
                fields, at = _ros1_fields(records, pos)
                (size,) = _U32.unpack_from(records, at)
                op = fields[b"op"][0]
                if op != _ROS1_CONNECTION:
                    break
                pos = at + 4 + size  # connection records may sit before the message
            (conn,) = _U32.unpack_from(fields[b"conn"], 0)
        except (struct.error, KeyError, ValueError, IndexError):
            raise DatasetError(f"{where}: malformed record") from None
        if op != _ROS1_MSGDATA or conn != cid:
            raise DatasetError(f"{where}: the index points at another record (corrupt file)")
        data = records[at + 4 : at + 4 + size]
        if len(data) != size:
            raise DatasetError(f"{where}: truncated record")
        return data

    def _release(self) -> None:
        self._chunk = (-1, None)
