"""Write frames as ROS 1 / ROS 2 (sqlite3, mcap) bags with rosbags' writers: used by the tests and
map-bench to make recordings, and by anyone converting a dataset folder into a bag.

``write_rgbd_bag`` / ``write_lidar_bag`` write whole sequences; ``BagWriter`` builds single
messages (Image, CompressedImage, CameraInfo, TFMessage, Odometry, PointCloud2)."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
from PIL import Image
from scipy.spatial.transform import Rotation

T0 = 1_700_000_000 * 10**9
DT = 33_000_000  # ns between frames


def typestore(storage: str):
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC if storage == "ros1" else Stores.ROS2_HUMBLE)
    if "tf2_msgs/msg/TFMessage" not in ts.types:
        ts.register(
            get_types_from_msg(
                "geometry_msgs/TransformStamped[] transforms", "tf2_msgs/msg/TFMessage"
            )
        )
    return ts


class BagWriter:
    """``with BagWriter(path, storage) as w: w.write(topic, msgtype, t_ns, **fields)`` — fields are
    built into messages of the storage's typestore (ROS 1 names differ: ``K``/``D``, ``seq``)."""

    def __init__(self, path: Path, storage: str, compression: str = "none") -> None:
        self.path, self.storage, self.ts = Path(path), storage, typestore(storage)
        self.compression = compression  # ROS 1: none | bz2 | lz4; ROS 2: none | storage | message
        self.conns: dict[str, object] = {}

    def __enter__(self):
        if self.storage == "ros1":
            from rosbags.rosbag1 import Writer

            self.w = Writer(self.path)
            if self.compression != "none":  # bz2 | lz4 chunks
                self.w.set_compression(Writer.CompressionFormat[self.compression.upper()])
        else:
            from rosbags.rosbag2 import StoragePlugin, Writer

            plugin = StoragePlugin.MCAP if self.storage == "mcap" else StoragePlugin.SQLITE3
            self.w = Writer(self.path, version=9, storage_plugin=plugin)
            if self.compression != "none":
                from rosbags.rosbag2 import CompressionFormat, CompressionMode

                self.w.set_compression(
                    CompressionMode[self.compression.upper()], CompressionFormat.ZSTD
                )
        self.w.open()
        return self

    def __exit__(self, *exc) -> None:
        self.w.close()

    def header(self, t: int, frame_id: str):
        time = self.ts.types["builtin_interfaces/msg/Time"](sec=t // 10**9, nanosec=t % 10**9)
        extra = {"seq": 0} if self.storage == "ros1" else {}
        return self.ts.types["std_msgs/msg/Header"](stamp=time, frame_id=frame_id, **extra)

    def msg(self, msgtype: str, **fields):
        return self.ts.types[msgtype](**fields)

    def write(self, topic: str, msgtype: str, t: int, message) -> None:
        if topic not in self.conns:
            self.conns[topic] = self.w.add_connection(topic, msgtype, typestore=self.ts)
        ser = self.ts.serialize_ros1 if self.storage == "ros1" else self.ts.serialize_cdr
        self.w.write(self.conns[topic], t, ser(message, msgtype))

    # Messages ----------------------------------------------------------------------------------

    def image(self, t: int, frame_id: str, arr: np.ndarray, encoding: str, step_pad: int = 0):
        h, w = arr.shape[:2]
        rows = arr.reshape(h, -1).view(np.uint8)
        if step_pad:
            rows = np.concatenate([rows, np.zeros((h, step_pad), np.uint8)], 1)
        return self.msg("sensor_msgs/msg/Image", header=self.header(t, frame_id), height=h, width=w,
                        encoding=encoding, is_bigendian=0, step=rows.shape[1], data=rows.reshape(-1))  # fmt: skip

    def compressed(self, t: int, frame_id: str, payload: bytes, fmt: str):
        return self.msg("sensor_msgs/msg/CompressedImage", header=self.header(t, frame_id), format=fmt,
                        data=np.frombuffer(payload, np.uint8))  # fmt: skip

    def camera_info(self, t: int, frame_id: str, K: np.ndarray, h: int, w: int, d=(0, 0, 0, 0, 0)):
        roi = self.msg(
            "sensor_msgs/msg/RegionOfInterest",
            x_offset=0,
            y_offset=0,
            height=0,
            width=0,
            do_rectify=False,
        )
        names = ("D", "K", "R", "P") if self.storage == "ros1" else ("d", "k", "r", "p")
        p = np.zeros((3, 4))
        p[:, :3] = K
        arrays = dict(
            zip(names, (np.array(d, float), K.reshape(-1), np.eye(3).reshape(-1), p.reshape(-1)))
        )
        return self.msg("sensor_msgs/msg/CameraInfo", header=self.header(t, frame_id), height=h, width=w,
                        distortion_model="plumb_bob", binning_x=0, binning_y=0, roi=roi, **arrays)  # fmt: skip

    def _tq(self, m: np.ndarray):
        q = Rotation.from_matrix(m[:3, :3]).as_quat()
        vec = self.msg("geometry_msgs/msg/Vector3", x=m[0, 3], y=m[1, 3], z=m[2, 3])
        quat = self.msg("geometry_msgs/msg/Quaternion", x=q[0], y=q[1], z=q[2], w=q[3])
        return vec, quat

    def tf(self, t: int, links: list[tuple[str, str, np.ndarray]]):
        out = []
        for parent, child, m in links:
            vec, quat = self._tq(m)
            tr = self.msg("geometry_msgs/msg/Transform", translation=vec, rotation=quat)
            out.append(self.msg("geometry_msgs/msg/TransformStamped", header=self.header(t, parent),
                                child_frame_id=child, transform=tr))  # fmt: skip
        return self.msg("tf2_msgs/msg/TFMessage", transforms=out)

    def odometry(self, t: int, parent: str, child: str, m: np.ndarray):
        vec, quat = self._tq(m)
        point = self.msg("geometry_msgs/msg/Point", x=vec.x, y=vec.y, z=vec.z)
        pose = self.msg("geometry_msgs/msg/Pose", position=point, orientation=quat)
        cov = np.zeros(36)
        pwc = self.msg("geometry_msgs/msg/PoseWithCovariance", pose=pose, covariance=cov)
        zero = self.msg("geometry_msgs/msg/Vector3", x=0.0, y=0.0, z=0.0)
        twist = self.msg("geometry_msgs/msg/TwistWithCovariance",
                         twist=self.msg("geometry_msgs/msg/Twist", linear=zero, angular=zero), covariance=cov)  # fmt: skip
        return self.msg("nav_msgs/msg/Odometry", header=self.header(t, parent), child_frame_id=child, pose=pwc,
                        twist=twist)  # fmt: skip

    def cloud(
        self, t: int, frame_id: str, points: np.ndarray, intensity: np.ndarray, point_step: int = 32
    ):
        """Ouster-like layout: x, y, z float32 at 0, 4, 8; intensity float32 at 16; padding."""
        n = len(points)
        buf = np.zeros((n, point_step), np.uint8)
        buf[:, 0:12] = points.astype("<f4").view(np.uint8).reshape(n, 12)
        buf[:, 16:20] = intensity.astype("<f4").view(np.uint8).reshape(n, 4)
        F = self.ts.types["sensor_msgs/msg/PointField"]
        fields = [
            F(name=nm, offset=o, datatype=7, count=1)
            for nm, o in (("x", 0), ("y", 4), ("z", 8), ("intensity", 16))
        ]
        return self.msg("sensor_msgs/msg/PointCloud2", header=self.header(t, frame_id), height=1, width=n,
                        fields=fields, is_bigendian=False, point_step=point_step, row_step=point_step * n,
                        data=buf.reshape(-1), is_dense=True)  # fmt: skip


def png_bytes(arr: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(arr).save(buf, format="PNG")
    return buf.getvalue()


def compressed_depth_bytes(depth_mm: np.ndarray) -> bytes:
    """image_transport's compressedDepth payload for 16UC1: a 12-byte header + PNG."""
    header = np.array([(0, 0.0, 0.0)], dtype="<i4,<f4,<f4").tobytes()
    return header + png_bytes(depth_mm.astype(np.uint16))


def write_rgbd_bag(path: Path, storage: str, frames, compressed: bool = False, poses: str = "tf",
                   color: str = "rgb8", step_pad: int = 0, compression: str = "none") -> None:  # fmt: skip
    """An RGB-D recording of ``frames``: colour, 16UC1 depth, CameraInfo and poses by ``tf``
    (a chain map → odom → base_link → camera with a static last link, each dynamic sample 5 ms
    before and after the frame), ``odometry`` (map → camera, same times) or ``posestamped``;
    colour rows padded by ``step_pad`` bytes; ``compression``: ``none``; ROS 1 ``bz2`` or ``lz4``
    chunks; ROS 2 ``storage`` (zstd-compressed MCAP chunks) or ``message`` (each message
    zstd-compressed)."""
    base_from_cam = np.eye(4)
    base_from_cam[:3, :3] = Rotation.from_euler("xyz", [-90, 0, -90], degrees=True).as_matrix()
    base_from_cam[:3, 3] = [0.1, 0.0, 0.3]
    with BagWriter(path, storage, compression) as w:
        f0 = frames[0]
        h, wd = f0.depth_m.shape
        w.write(
            "/camera/color/camera_info",
            "sensor_msgs/msg/CameraInfo",
            T0,
            w.camera_info(T0, "camera", f0.K, h, wd),
        )
        if poses == "tf":
            w.write(
                "/tf_static",
                "tf2_msgs/msg/TFMessage",
                T0,
                w.tf(T0, [("base_link", "camera", base_from_cam)]),
            )
        for i, f in enumerate(frames):
            t = T0 + i * DT
            for dt in (-5_000_000, 5_000_000):
                if poses == "tf":
                    w.write("/tf", "tf2_msgs/msg/TFMessage", t + dt, w.tf(t + dt, [
                        ("map", "odom", np.eye(4)),
                        ("odom", "base_link", f.world_from_sensor @ np.linalg.inv(base_from_cam))]))  # fmt: skip
                else:
                    w.write(
                        "/odom",
                        "nav_msgs/msg/Odometry",
                        t + dt,
                        w.odometry(t + dt, "map", "camera", f.world_from_sensor),
                    )
            mm = np.round(f.depth_m * 1000).astype(np.uint16)
            if compressed:
                w.write("/camera/color/image_raw/compressed", "sensor_msgs/msg/CompressedImage", t,
                        w.compressed(t, "camera", png_bytes(f.rgb), "rgb8; png compressed"))  # fmt: skip
                w.write("/camera/depth/image_raw/compressedDepth", "sensor_msgs/msg/CompressedImage", t + 2_000_000,
                        w.compressed(t + 2_000_000, "camera", compressed_depth_bytes(mm), "16UC1; compressedDepth png"))  # fmt: skip
            else:
                rgb = f.rgb[..., ::-1].copy() if color == "bgr8" else f.rgb
                w.write(
                    "/camera/color/image_raw",
                    "sensor_msgs/msg/Image",
                    t,
                    w.image(t, "camera", rgb, color, step_pad),
                )
                w.write("/camera/depth/image_raw", "sensor_msgs/msg/Image", t + 2_000_000,
                        w.image(t + 2_000_000, "camera", mm, "16UC1"))  # fmt: skip


def write_lidar_bag(path: Path, storage: str, frames, with_poses: bool = True) -> None:
    with BagWriter(path, storage) as w:
        for i, f in enumerate(frames):
            t = T0 + i * 100_000_000
            w.write(
                "/velodyne_points",
                "sensor_msgs/msg/PointCloud2",
                t,
                w.cloud(t, "velodyne", f.points, f.intensity),
            )
            if with_poses:
                w.write(
                    "/odom",
                    "nav_msgs/msg/Odometry",
                    t,
                    w.odometry(t, "world", "velodyne", f.world_from_sensor),
                )
