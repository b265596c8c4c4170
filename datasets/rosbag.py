"""ROS 1 ``.bag``, ROS 2 (``.db3`` / ``.mcap`` folders) and bare ``.mcap`` recordings, read with
``rosbags`` (pure Python, no ROS install), as the same ``Frame``\\ s as the folder readers.

Frames are the colour images (RGB-D) or the point clouds (LiDAR), by their header stamps; depth is
the depth image nearest in time (within ``tolerance_s``); K comes from ``CameraInfo`` (a non-zero
distortion is refused: evmap does not undistort); poses from ``nav_msgs/Odometry`` or
``geometry_msgs/PoseStamped`` (``pose_topic``), else from ``/tf`` + ``/tf_static`` (the chain
``world_frame → sensor_frame``, every dynamic link interpolated — lerp + slerp — at the frame's
stamp). Frames without a pose within ``tolerance_s`` of the pose samples are counted and skipped
(``skipped``); a LiDAR bag without any pose source is posed by map-build with KISS-ICP.

Decoded encodings: ``rgb8``, ``bgr8``, ``rgba8``, ``bgra8``, ``mono8`` colour; ``16UC1`` (mm) and
``32FC1`` (m) depth; ``CompressedImage`` jpeg / png, and ``compressedDepth`` (png, 16UC1 or
inverse-quantised 32FC1); ``PointCloud2`` with float32/float64 x, y, z and an optional
intensity / reflectivity field of any numeric type, any point layout.
"""

from __future__ import annotations

import heapq
import io
import struct
from bisect import bisect_left
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt

from .frame import BaseSequence, DatasetError, Frame
from .registry import register

IMAGE = "sensor_msgs/msg/Image"
COMPRESSED = "sensor_msgs/msg/CompressedImage"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
CLOUD = "sensor_msgs/msg/PointCloud2"
ODOMETRY = "nav_msgs/msg/Odometry"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
TF = "tf2_msgs/msg/TFMessage"
DEPTH_ENCODINGS = ("16UC1", "32FC1", "mono16")
_FIELD_TYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}


def is_bag(path: Path) -> bool:
    """A ROS 1 ``.bag``, an ``.mcap`` file, or a ROS 2 folder (``metadata.yaml``)."""
    return (path.is_file() and path.suffix in (".bag", ".mcap")) or (
        path.is_dir() and (path / "metadata.yaml").is_file()
    )


def _stamp_ns(header) -> int:
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


def _matrix(t, q) -> npt.NDArray[np.float64]:
    """4×4 from a translation (x, y, z) and a unit quaternion (x, y, z, w)."""
    from scipy.spatial.transform import Rotation

    m = np.eye(4)
    m[:3, :3] = Rotation.from_quat([q.x, q.y, q.z, q.w]).as_matrix()
    m[:3, 3] = [t.x, t.y, t.z]
    return m


def interpolate_pose(
    times: list[int], poses: list[np.ndarray], t: int, tolerance_ns: int
) -> np.ndarray | None:
    """The pose at ``t`` ns from samples ``(times sorted, poses)``: lerp of the translation and
    slerp of the rotation between the neighbours; the nearest sample within ``tolerance_ns``
    outside their span; None when none is that close."""
    from scipy.spatial.transform import Rotation, Slerp

    j = bisect_left(times, t)
    if j < len(times) and times[j] == t:
        return poses[j]
    if 0 < j < len(times):
        t0, t1 = times[j - 1], times[j]
        w = (t - t0) / (t1 - t0)
        out = np.eye(4)
        rots = Rotation.from_matrix(np.stack([poses[j - 1][:3, :3], poses[j][:3, :3]]))
        out[:3, :3] = Slerp([0.0, 1.0], rots)([w]).as_matrix()[0]
        out[:3, 3] = (1 - w) * poses[j - 1][:3, 3] + w * poses[j][:3, 3]
        return out
    near = 0 if j == 0 else len(times) - 1
    return poses[near] if abs(times[near] - t) <= tolerance_ns else None


@dataclass
class _Track:
    """Time-stamped poses of one link (``static``: one pose, valid at all times)."""

    times: list[int]
    poses: list[np.ndarray]
    static: bool = False

    def at(self, t: int, tol: int) -> np.ndarray | None:
        if self.static:
            return self.poses[-1]
        return interpolate_pose(self.times, self.poses, t, tol)


class TfTree:
    """``/tf`` + ``/tf_static`` links ``parent → child``; ``lookup(world, sensor, t)`` composes
    the chain through the tree (links walked either way)."""

    def __init__(self) -> None:
        self.links: dict[tuple[str, str], _Track] = {}

    def add(self, parent: str, child: str, t: int, pose: np.ndarray, static: bool) -> None:
        track = self.links.setdefault(
            (parent.lstrip("/"), child.lstrip("/")), _Track([], [], static)
        )
        track.times.append(t)
        track.poses.append(pose)

    def finish(self) -> None:
        for track in self.links.values():
            order = np.argsort(track.times, kind="stable")
            track.times = [track.times[i] for i in order]
            track.poses = [track.poses[i] for i in order]

    @property
    def frames(self) -> set[str]:
        return {f for link in self.links for f in link}

    def roots(self) -> list[str]:
        children = {c for _, c in self.links}
        return sorted({p for p, _ in self.links} - children)

    def _path(self, a: str, b: str) -> list[tuple[str, str, bool]] | None:
        """Links from ``a`` to ``b``: ``(parent, child, forward)`` (BFS)."""
        nbrs = defaultdict(list)
        for p, c in self.links:
            nbrs[p].append((c, (p, c), True))
            nbrs[c].append((p, (p, c), False))
        prev: dict[str, tuple[str, tuple[str, str], bool] | None] = {a: None}
        queue = [a]
        while queue:
            f = queue.pop(0)
            if f == b:
                break
            for g, link, fwd in nbrs[f]:
                if g not in prev:
                    prev[g] = (f, link, fwd)
                    queue.append(g)
        if b not in prev:
            return None
        out, f = [], b
        while prev[f] is not None:
            g, link, fwd = prev[f]
            out.append((*link, fwd))
            f = g
        return out[::-1]

    def lookup(self, world: str, sensor: str, t: int, tol: int) -> np.ndarray | None:
        """``world_from_sensor`` at ``t`` ns, or None (no chain, or a link has no pose near t)."""
        path = self._path(world, sensor)
        if path is None:
            return None
        m = np.eye(4)
        for parent, child, fwd in path:
            pose = self.links[(parent, child)].at(t, tol)
            if pose is None:
                return None
            m = m @ (pose if fwd else np.linalg.inv(pose))
        return m


@register("rosbag")
class RosbagSequence(BaseSequence):
    """Frames of a ROS 1 / ROS 2 / MCAP recording.

    Args:
        path: the ``.bag`` or ``.mcap`` file, or the ROS 2 bag folder.
        rgb_topic, depth_topic, camera_info_topic, pointcloud_topic: topics (None = the only one of
            its kind; an ambiguous choice is an error that names the option).
        pose_topic: an ``Odometry`` / ``PoseStamped`` topic (None = the only one, else ``/tf``).
        world_frame: the tf frame of the map (None = the root of the tf tree).
        sensor_frame: the camera's / LiDAR's tf frame (None = its messages' ``frame_id``).
        tolerance_s: time association tolerance (depth to colour, poses to frames).
    """

    class_names: tuple[str, ...] = ()

    def __init__(
        self,
        path: Path,
        rgb_topic: str | None = None,
        depth_topic: str | None = None,
        camera_info_topic: str | None = None,
        pointcloud_topic: str | None = None,
        pose_topic: str | None = None,
        world_frame: str | None = None,
        sensor_frame: str | None = None,
        tolerance_s: float = 0.02,
    ) -> None:
        from rosbags.highlevel import AnyReader

        self.path, self.name = Path(path), Path(path).stem
        self.tol = int(round(tolerance_s * 1e9))
        try:
            self.reader = AnyReader([self.path])
            self.reader.open()
        except Exception as exc:  # rosbags' reader errors, truncated files, bad metadata
            raise DatasetError(
                f"{self.path}: not a readable bag ({' '.join(str(exc).split())[:200]})"
            ) from None
        _memory_map_sqlite(self.reader)
        self._maps = _bag_maps(self.reader)
        self.topics = {t: (info.msgtype, info.msgcount) for t, info in self.reader.topics.items()}
        self._conns = {c.topic: c for c in self.reader.connections}
        self._stream, self._stream_at = None, None
        try:
            self._index(rgb_topic, depth_topic, camera_info_topic, pointcloud_topic, pose_topic, world_frame,
                        sensor_frame)  # fmt: skip
        except DatasetError:
            self.close()
            raise

    # Opening --------------------------------------------------------------------------------------

    @staticmethod
    def can_read(path: Path) -> bool:
        return is_bag(path)

    def _of_type(self, *types: str) -> list[str]:
        return sorted(t for t, (mt, _) in self.topics.items() if mt in types)

    def _pick(self, given: str | None, candidates: list[str], what: str, option: str) -> str | None:
        if given is not None:
            if given not in self.topics:
                raise DatasetError(f"{self.path}: topic {given} not in the bag (see --list-topics)")
            return given
        if len(candidates) > 1:
            raise DatasetError(
                f"{self.path}: several {what} topics ({', '.join(candidates)}); set {option}"
            )
        return candidates[0] if candidates else None

    def _decode(self, conn, t: int, raw, pixels_only: bool = False):
        """One message, or ``DatasetError`` naming the topic and time when it is corrupt.
        ``pixels_only``: an ``Image`` may come back as a :class:`CdrImage` (no header)."""
        if pixels_only and conn.msgtype == IMAGE:
            fast = image_from_cdr(raw) if self.reader.is2 else image_from_ros1(raw)
            if fast is not None:
                return fast
        try:
            return self.reader.deserialize(bytes(raw), conn.msgtype)
        except Exception as exc:  # rosbags raises its own types for truncated / bad records
            raise DatasetError(
                f"{self.path}: {conn.topic} at {t} ns: undecodable message ({type(exc).__name__})"
            ) from None

    def _raw_messages(self, conns: list, start: int | None = None, stop: int | None = None):
        """``(connection, bag time ns, raw bytes or view)`` in time order: through memory maps
        for ROS 1 and MCAP bags (:mod:`evmap.datasets.bagmap`), else rosbags."""
        if self._maps is None:
            yield from self.reader.messages(connections=conns, start=start, stop=stop)
            return
        topics = {c.topic: c for c in conns}
        streams = [
            m.messages(
                {x.id: topics[x.topic] for x in m.connections if x.topic in topics}, start, stop
            )
            for m in self._maps
        ]
        yield from streams[0] if len(streams) == 1 else heapq.merge(*streams, key=lambda m: m[1])

    def _messages(self, topic: str):
        for conn, t, raw in self._raw_messages([self._conns[topic]]):
            yield t, self._decode(conn, t, raw)

    def _index(self, rgb, depth, info, cloud, pose, world, sensor) -> None:
        images = self._of_type(IMAGE, COMPRESSED)
        firsts = {t: next(self._messages(t))[1] for t in images if self.topics[t][1]}
        is_depth = {t: _looks_like_depth(m) for t, m in firsts.items()}
        self.rgb_topic = self._pick(
            rgb, [t for t in firsts if not is_depth[t]], "colour image", "--rgb-topic"
        )
        self.depth_topic = self._pick(
            depth, [t for t in firsts if is_depth[t]], "depth image", "--depth-topic"
        )
        self.cloud_topic = self._pick(
            cloud, self._of_type(CLOUD), "PointCloud2", "--pointcloud-topic"
        )
        camera = self.rgb_topic is not None or self.depth_topic is not None
        if camera and self.cloud_topic is not None and rgb is None and cloud is None:
            raise DatasetError(
                f"{self.path}: both images and point clouds; set --rgb-topic or --pointcloud-topic"
            )
        self.lidar = not camera
        if self.lidar and self.cloud_topic is None:
            raise DatasetError(
                f"{self.path}: no Image, CompressedImage or PointCloud2 topic (see --list-topics)"
            )
        if camera and self.depth_topic is None:
            raise DatasetError(
                f"{self.path}: no depth image topic (16UC1/32FC1 Image or compressedDepth); set --depth-topic"
            )
        self.K = None
        if camera:
            info = self._pick(info, self._of_type(CAMERA_INFO), "CameraInfo", "--camera-info-topic")
            if info is None:
                raise DatasetError(
                    f"{self.path}: no CameraInfo topic: the camera intrinsics are unknown"
                )
            self.K = self._intrinsics(info)
        main = self.cloud_topic if self.lidar else (self.rgb_topic or self.depth_topic)
        self.frames = [(_stamp_ns(m.header), t, m.header.frame_id) for t, m in self._messages(main)]
        self.frames.sort()
        if not self.frames:
            raise DatasetError(f"{self.path}: topic {main} has no messages")
        self.depth_index: list[tuple[int, int]] = []
        if camera and self.depth_topic != main:
            self.depth_index = sorted(
                (_stamp_ns(m.header), t) for t, m in self._messages(self.depth_topic)
            )
        self._poses(pose, world, sensor or self.frames[0][2])
        self._frame_topics = [t for t in (self.cloud_topic if self.lidar else None, self.rgb_topic,
                                          None if self.lidar else self.depth_topic) if t]  # fmt: skip

    def _intrinsics(self, topic: str) -> np.ndarray:
        _, msg = next(self._messages(topic))
        k = np.asarray(getattr(msg, "k", None) if hasattr(msg, "k") else msg.K, np.float64).reshape(
            3, 3
        )
        d = np.asarray(getattr(msg, "d", None) if hasattr(msg, "d") else msg.D, np.float64)
        if d.size and np.abs(d).max() > 0:
            raise DatasetError(
                f"{self.path}: {topic}: distortion model {msg.distortion_model!r} with non-zero coefficients; "
                "evmap does not undistort — rectify the images first (e.g. image_proc)"
            )
        if not (k[0, 0] > 0 and k[1, 1] > 0):
            raise DatasetError(f"{self.path}: {topic}: invalid intrinsics (fx, fy must be > 0)")
        return k

    def _poses(self, pose_topic, world, sensor) -> None:
        candidates = self._of_type(ODOMETRY, POSE_STAMPED)
        self.pose_topic = self._pick(pose_topic, candidates, "pose", "--pose-topic")
        self.tf = TfTree()
        for topic in ("/tf", "/tf_static", "tf", "tf_static"):
            if topic in self.topics and self.topics[topic][0] == TF:
                for _, msg in self._messages(topic):
                    for tr in msg.transforms:
                        self.tf.add(tr.header.frame_id, tr.child_frame_id, _stamp_ns(tr.header),
                                    _matrix(tr.transform.translation, tr.transform.rotation), "static" in topic)  # fmt: skip
        self.tf.finish()
        self.sensor_frame = sensor.lstrip("/")
        self.track: _Track | None = None
        if self.pose_topic is not None:
            times, poses, child = [], [], None
            for _, m in self._messages(self.pose_topic):
                p = m.pose.pose if self.topics[self.pose_topic][0] == ODOMETRY else m.pose
                times.append(_stamp_ns(m.header))
                poses.append(_matrix(p.position, p.orientation))
                child = getattr(m, "child_frame_id", None) or child
                world = world or m.header.frame_id.lstrip("/")
            order = np.argsort(times, kind="stable")
            self.track = _Track([times[i] for i in order], [poses[i] for i in order])
            # the pose is of child_frame_id; reach the sensor through tf when they differ
            self.body_frame = (child or self.sensor_frame).lstrip("/")
        roots = self.tf.roots()
        self.world_frame = (world or (roots[0] if len(roots) == 1 else None) or "").lstrip("/")
        if self.track is None and self.tf.links and not self.world_frame:
            raise DatasetError(
                f"{self.path}: the tf tree has several roots ({', '.join(roots)}); set --world-frame"
            )
        if self.track is None and self.tf.links and self.sensor_frame not in self.tf.frames:
            raise DatasetError(
                f"{self.path}: sensor frame {self.sensor_frame!r} is not in the tf tree; set --sensor-frame"
            )
        self.has_poses = self.track is not None or bool(self.tf.links)
        if not self.has_poses and not self.lidar:
            raise DatasetError(
                f"{self.path}: no poses: no Odometry/PoseStamped topic and no /tf (camera frames need poses)"
            )
        self.items, self.skipped = [], 0
        for stamp, t, _ in self.frames:
            pose = self._pose_at(stamp) if self.has_poses else np.eye(4)
            if pose is None:
                self.skipped += 1
                continue
            self.items.append((stamp, t, pose))
        if not self.items:
            raise DatasetError(f"{self.path}: no frame has a pose within {self.tol / 1e9:g} s")

    def _pose_at(self, stamp: int) -> np.ndarray | None:
        if self.track is not None:
            body = self.track.at(stamp, self.tol)
            if body is None or self.body_frame == self.sensor_frame:
                return body
            link = self.tf.lookup(self.body_frame, self.sensor_frame, stamp, self.tol)
            return None if link is None else body @ link
        return self.tf.lookup(self.world_frame, self.sensor_frame, stamp, self.tol)

    # Frames -------------------------------------------------------------------------------------

    def __len__(self) -> int:
        return len(self.items)

    def _read(self, *wanted: tuple[str, int]) -> list:
        """The messages ``(topic, bag time ns)`` asked for. Frames read in order come from one
        stream over the bag (each chunk read once); a jump back reads a time window."""
        times = [t for _, t in wanted]
        raws = (
            self._from_stream(wanted)
            if self._stream_at is not None and min(times) >= self._stream_at
            else None
        )
        if raws is None:
            self._close_stream()
            conns = list({topic: self._conns[topic] for topic, _ in wanted}.values())
            raws = {(c.topic, t): (c, raw) for c, t, raw in self._raw_messages(
                conns, start=min(times), stop=max(times) + 1) if (c.topic, t) in wanted}  # fmt: skip
            self._stream_at = max(times) + 1  # the next frame streams from here
        out = []
        for topic, t in wanted:
            if (topic, t) not in raws:
                raise DatasetError(f"{self.path}: {topic}: no message at {t} ns")
            conn, raw = raws[(topic, t)]
            out.append(self._decode(conn, t, raw, pixels_only=True))
        return out

    def _from_stream(self, wanted) -> dict | None:
        if self._stream is None:
            conns = [self._conns[t] for t in self._frame_topics]
            self._stream = self._raw_messages(conns, start=self._stream_at)
        need, got = set(wanted), {}
        last = max(t for _, t in wanted)
        for c, t, raw in self._stream:
            if (c.topic, t) in need:
                got[(c.topic, t)] = (c, raw)
                if len(got) == len(need):
                    self._stream_at = t + 1
                    return got
            if t > last:
                break
        self._close_stream()
        return None  # not found in order: fall back to a window

    def _close_stream(self) -> None:
        if self._stream is not None:
            self._stream.close()
        self._stream = None

    def _load(self, i: int) -> Frame:
        stamp, t, pose = self.items[i]
        meta = {"source": f"{self.path}#{stamp}", "stamp_ns": stamp}
        if self.lidar:
            (msg,) = self._read((self.cloud_topic, t))
            pts, inten = decode_cloud(msg, f"{self.path}: {self.cloud_topic}")
            return Frame(index=i, timestamp_s=stamp / 1e9, points=pts, intensity=inten,
                         world_from_sensor=pose.copy(), meta=meta)  # fmt: skip
        d_t = self._nearest_depth(stamp, t)
        if d_t is None:
            raise DatasetError(
                f"{self.path}: frame {i}: no depth image within {self.tol / 1e9:g} s of {stamp} ns"
            )
        if self.rgb_topic is not None:
            color_msg, depth_msg = self._read((self.rgb_topic, t), (self.depth_topic, d_t))
            rgb = decode_color(color_msg, f"{self.path}: {self.rgb_topic}")
        else:
            rgb, (depth_msg,) = None, self._read((self.depth_topic, d_t))
        depth = decode_depth(depth_msg, f"{self.path}: {self.depth_topic}")
        if rgb is not None and rgb.shape[:2] != depth.shape:
            raise DatasetError(
                f"{self.path}: frame {i}: colour {rgb.shape[1]}x{rgb.shape[0]} and depth "
                f"{depth.shape[1]}x{depth.shape[0]} differ (register depth to colour first)"
            )
        return Frame(index=i, timestamp_s=stamp / 1e9, rgb=rgb, depth_m=depth, K=self.K.copy(),
                     world_from_sensor=pose.copy(), meta=meta)  # fmt: skip

    def _nearest_depth(self, stamp: int, t: int) -> int | None:
        if not self.depth_index:
            return t  # colour-less: the frame is the depth message
        stamps = [s for s, _ in self.depth_index]
        j = bisect_left(stamps, stamp)
        best = min(
            (k for k in (j - 1, j) if 0 <= k < len(stamps)), key=lambda k: abs(stamps[k] - stamp)
        )
        return self.depth_index[best][1] if abs(stamps[best] - stamp) <= self.tol else None

    def close(self) -> None:
        self._close_stream()
        for m in self._maps or ():
            m.close()
        self.reader.close()


def _bag_maps(reader) -> list | None:
    """Memory maps (:mod:`evmap.datasets.bagmap`) of a one-bag ``AnyReader``: the ROS 1 bag, or
    every storage file of a ROS 2 / MCAP bag whose storages are all indexed MCAP files without
    per-message compression; None where rosbags' own reader must read (sqlite3, unindexed MCAP)."""
    from .bagmap import McapMap, Ros1Map

    subs = getattr(reader, "readers", [])
    if len(subs) != 1:
        return None
    try:
        if Ros1Map.usable(subs[0]):
            return [Ros1Map(subs[0])]
        top = subs[0].storage  # a ROS 2 folder's reader, or the bare .mcap file's own
        storages = [top] if McapMap.usable(top) else list(getattr(top, "storages", None) or [])
        if (not storages or subs[0].compression_mode == "message"
                or not all(McapMap.usable(s) for s in storages)):  # fmt: skip
            return None
        return [McapMap(s) for s in storages]
    except (OSError, ValueError, AttributeError):  # no memory map here, or another rosbags
        return None


def _memory_map_sqlite(reader, size: int = 1 << 30) -> None:
    """Let sqlite read a ROS 2 ``.db3`` through a memory map (``PRAGMA mmap_size``): image blobs
    span hundreds of pages, and reading them by ``read()`` calls costs ≈ 15 % of a frame's read.
    Reaches into rosbags' reader objects; where they differ (another rosbags) it does nothing."""
    for sub in getattr(reader, "readers", []):
        for storage in getattr(getattr(sub, "storage", None), "storages", []):
            conn = getattr(storage, "dbconn", None)
            if conn is not None:
                try:
                    list(conn.execute(f"PRAGMA mmap_size={int(size)}"))
                except Exception:  # a read-only or exotic build of sqlite: keep the default
                    pass


def list_topics(path: str | Path) -> list[tuple[str, str, int]]:
    """``(topic, message type, count)`` of a bag."""
    from rosbags.highlevel import AnyReader

    try:
        with AnyReader([Path(path)]) as reader:
            return sorted((t, i.msgtype, i.msgcount) for t, i in reader.topics.items())
    except Exception as exc:
        raise DatasetError(
            f"{path}: not a readable bag ({' '.join(str(exc).split())[:200]})"
        ) from None


# Decoding -----------------------------------------------------------------------------------------


def _looks_like_depth(msg) -> bool:
    if msg.__msgtype__ == COMPRESSED:
        return "compresseddepth" in msg.format.lower().replace(" ", "")
    return msg.encoding in DEPTH_ENCODINGS


@dataclass(frozen=True)
class CdrImage:
    """The fields of a ``sensor_msgs/msg/Image`` that decoding reads (``data`` is a view of the
    message bytes, not a copy)."""

    height: int
    width: int
    encoding: str
    is_bigendian: int
    step: int
    data: np.ndarray
    __msgtype__ = IMAGE  # a class attribute, as on rosbags' message classes


def image_from_cdr(raw: bytes) -> CdrImage | None:
    """A ROS 2 ``Image`` read straight from its little-endian CDR bytes (the bag-reading hot path:
    rosbags' generic deserializer costs as much as the copy of the pixels); None when the
    message is not plain little-endian CDR or does not parse, so the caller falls back to rosbags."""
    buf = memoryview(raw)
    if len(buf) < 4 or bytes(buf[:2]) != b"\x00\x01":  # CDR_LE encapsulation
        return None

    def align(pos: int, n: int) -> int:  # alignment counts from the end of the 4-byte header
        return 4 + ((pos - 4 + n - 1) // n) * n

    try:
        pos = 4 + 8  # header.stamp: int32 sec, uint32 nanosec
        (n,) = struct.unpack_from("<I", buf, pos)
        pos = align(pos + 4 + n, 4)  # header.frame_id (length includes the NUL)
        height, width = struct.unpack_from("<II", buf, pos)
        (n,) = struct.unpack_from("<I", buf, pos + 8)
        encoding = bytes(buf[pos + 12 : pos + 12 + n]).rstrip(b"\x00").decode("ascii")
        pos = pos + 12 + n
        is_bigendian = buf[pos]
        pos = align(pos + 1, 4)
        step, n = struct.unpack_from("<II", buf, pos)
        pos += 8
    except (struct.error, IndexError, UnicodeDecodeError):
        return None
    if pos + n > len(buf):
        return None
    return CdrImage(
        height, width, encoding, is_bigendian, step, np.frombuffer(raw, np.uint8, n, pos)
    )


def image_from_ros1(raw: bytes) -> CdrImage | None:
    """A ROS 1 ``Image`` read straight from its serialized bytes (little-endian, unaligned:
    header seq, stamp, frame_id, then height, width, encoding, is_bigendian, step, data); None
    when it does not parse, so the caller falls back to rosbags."""
    buf = memoryview(raw)
    try:
        (n,) = struct.unpack_from("<I", buf, 12)  # after seq, stamp.secs, stamp.nsecs
        pos = 16 + n
        height, width, n = struct.unpack_from("<III", buf, pos)
        encoding = bytes(buf[pos + 12 : pos + 12 + n]).decode("ascii")
        pos += 12 + n
        is_bigendian = buf[pos]
        step, n = struct.unpack_from("<II", buf, pos + 1)
        pos += 9
    except (struct.error, IndexError, UnicodeDecodeError):
        return None
    if pos + n != len(buf):
        return None
    return CdrImage(
        height, width, encoding, is_bigendian, step, np.frombuffer(raw, np.uint8, n, pos)
    )


def _raw_image(msg, where: str) -> np.ndarray:
    channels = {
        "rgb8": 3,
        "bgr8": 3,
        "rgba8": 4,
        "bgra8": 4,
        "mono8": 1,
        "16UC1": 1,
        "mono16": 1,
        "32FC1": 1,
    }
    if msg.encoding not in channels:
        raise DatasetError(f"{where}: unsupported image encoding {msg.encoding!r}")
    dtype = {"16UC1": "u2", "mono16": "u2", "32FC1": "f4"}.get(msg.encoding, "u1")
    dt = np.dtype(dtype).newbyteorder(">" if msg.is_bigendian else "<")
    c, h, w = channels[msg.encoding], int(msg.height), int(msg.width)
    row = w * c * dt.itemsize
    data = np.asarray(msg.data, np.uint8)
    if msg.step < row or len(data) < msg.step * h:
        raise DatasetError(
            f"{where}: image data of {len(data)} bytes is too short for {w}x{h} {msg.encoding}"
        )
    rows = data[: msg.step * h].reshape(h, msg.step)[:, :row]
    img = np.ascontiguousarray(rows).view(dt).reshape(h, w, c)  # a copy only when rows are padded
    return img.astype(dt.newbyteorder("="), copy=False)


def decode_color(msg, where: str) -> npt.NDArray[np.uint8]:
    """``(H, W, 3)`` uint8 RGB of an ``Image`` or ``CompressedImage``."""
    if msg.__msgtype__ == COMPRESSED:
        from PIL import Image

        try:
            with Image.open(io.BytesIO(bytes(msg.data))) as im:
                return np.asarray(im.convert("RGB"))
        except Exception:
            raise DatasetError(
                f"{where}: undecodable compressed image (format {msg.format!r})"
            ) from None
    img = _raw_image(msg, where)
    if msg.encoding not in ("rgb8", "bgr8", "rgba8", "bgra8", "mono8"):
        raise DatasetError(f"{where}: {msg.encoding!r} is not a colour encoding")
    if msg.encoding == "mono8":
        return np.repeat(img, 3, axis=2)
    if msg.encoding == "rgb8":
        return img
    img = img[..., :3]
    return np.ascontiguousarray(img[..., ::-1] if msg.encoding.startswith("bgr") else img)


def decode_depth(msg, where: str) -> npt.NDArray[np.float32]:
    """``(H, W)`` float32 metres (0 = no measurement) of a depth ``Image`` or ``compressedDepth``."""
    if msg.__msgtype__ == COMPRESSED:
        return _compressed_depth(msg, where)
    img = _raw_image(msg, where)[..., 0]
    if msg.encoding == "32FC1":
        return np.nan_to_num(img.astype(np.float32), nan=0.0, posinf=0.0, neginf=0.0)
    # one pass: cast and divide as the folder readers do (bit-identical depth)
    return np.divide(img, np.float32(1000.0), dtype=np.float32)


def _compressed_depth(msg, where: str) -> npt.NDArray[np.float32]:
    """image_transport's ``compressedDepth``: a 12-byte header (format, quantisation A, B) + PNG."""
    from PIL import Image

    data = bytes(msg.data)
    if len(data) < 12:
        raise DatasetError(f"{where}: compressedDepth message shorter than its header")
    _, qa, qb = np.frombuffer(data[:12], dtype="<i4,<f4,<f4")[0].tolist()
    try:
        with Image.open(io.BytesIO(data[12:])) as im:
            raw = np.asarray(im).astype(np.float32)
    except Exception:
        raise DatasetError(f"{where}: undecodable compressedDepth PNG") from None
    if "32fc1" in msg.format.lower():  # inverse depth quantisation: d = A / (v − B)
        out = np.zeros_like(raw)
        ok = raw > 0
        out[ok] = qa / (raw[ok] - qb)
        return out
    return raw / 1000.0


def decode_cloud(msg, where: str) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32] | None]:
    """Points ``(N, 3)`` float32 and intensity ``(N,)`` (or None) of a ``PointCloud2``; NaN points
    are dropped."""
    fields = {f.name: f for f in msg.fields}
    if not {"x", "y", "z"} <= set(fields):
        raise DatasetError(f"{where}: PointCloud2 without x, y, z fields (has {', '.join(fields)})")
    names, formats, offsets = [], [], []
    end = ">" if msg.is_bigendian else "<"
    inten = next((n for n in ("intensity", "reflectivity", "i", "remission") if n in fields), None)
    for name in ("x", "y", "z", *([inten] if inten else [])):
        f = fields[name]
        if f.datatype not in _FIELD_TYPES:
            raise DatasetError(f"{where}: field {name} has unknown datatype {f.datatype}")
        names.append(name)
        formats.append(end + _FIELD_TYPES[f.datatype])
        offsets.append(f.offset)
    dt = np.dtype(
        {"names": names, "formats": formats, "offsets": offsets, "itemsize": int(msg.point_step)}
    )
    n = int(msg.width) * int(msg.height)
    data = np.asarray(msg.data, np.uint8)
    if msg.row_step * msg.height > len(data) or msg.width * msg.point_step > msg.row_step:
        raise DatasetError(
            f"{where}: PointCloud2 data of {len(data)} bytes is too short for {n} points"
        )
    rows = data[: msg.row_step * msg.height].reshape(msg.height, msg.row_step)[
        :, : msg.width * msg.point_step
    ]
    arr = np.ascontiguousarray(rows).reshape(-1).view(dt)
    pts = np.stack([arr["x"], arr["y"], arr["z"]], -1).astype(np.float32)
    ok = np.isfinite(pts).all(1)
    values = None
    if inten:
        values = arr[inten].astype(np.float32)
        if np.issubdtype(np.dtype(_FIELD_TYPES[fields[inten].datatype]), np.integer):
            values = values / float(np.iinfo(np.dtype(_FIELD_TYPES[fields[inten].datatype])).max)
        values = values[ok]
    return np.ascontiguousarray(pts[ok]), values
