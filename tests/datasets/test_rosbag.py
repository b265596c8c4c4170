"""Bags (ROS 1, ROS 2 sqlite3 and mcap) written from real 7-Scenes frames and synthetic scans give
the folder reader's map; poses through tf chains and odometry with interpolation; bad bags fail in
one line."""

from __future__ import annotations

import numpy as np
import pytest
from evmap.datasets import DatasetError, open_sequence
from evmap.datasets.bagwrite import BagWriter, write_lidar_bag, write_rgbd_bag
from evmap.datasets.rosbag import interpolate_pose
from evmap.mapping.voxel_map import VoxelMap
from evmap.tools.cli import build_app
from scipy.spatial.transform import Rotation
from typer.testing import CliRunner

runner = CliRunner()
N = 3
BAG_NAMES = {"ros1": "rec.bag", "sqlite3": "rec_db3", "mcap": "rec_mcap"}


@pytest.fixture(scope="module")
def kitchen(shared_data):
    path = shared_data / "7scenes-redkitchen-seq01"
    return path, [open_sequence(str(path))[i] for i in range(N)]


@pytest.fixture(scope="module")
def folder_map(kitchen, tmp_path_factory):
    out = tmp_path_factory.mktemp("folder")
    res = runner.invoke(
        build_app, [str(kitchen[0]), "--out", str(out), "-n", str(N), "--backend", "torch", "-q"]
    )
    assert res.exit_code == 0, res.output
    return VoxelMap.load(out / "map.npz").decode()


def _same_map(a, b, atol=1e-5):
    assert np.array_equal(a.keys, b.keys) and np.array_equal(a.n_obs, b.n_obs)
    np.testing.assert_allclose(a.probs, b.probs, atol=atol)
    np.testing.assert_allclose(a.ignorance, b.ignorance, atol=atol)


@pytest.mark.parametrize(
    "storage, compressed, poses, color",
    [("ros1", False, "tf", "rgb8"), ("sqlite3", True, "odometry", "rgb8"), ("mcap", False, "odometry", "bgr8"),
     ("mcap", True, "tf", "rgb8"), ("ros1", True, "posestamped", "rgb8")],
)  # fmt: skip
def test_rgbd_bag_gives_the_folder_map(
    kitchen, folder_map, tmp_path, storage, compressed, poses, color
):
    bag = tmp_path / BAG_NAMES[storage]
    write_rgbd_bag(
        bag, storage, kitchen[1], compressed, poses, color, step_pad=8 if storage == "ros1" else 0
    )
    seq = open_sequence(str(bag))
    assert len(seq) == N and seq.skipped == 0
    np.testing.assert_allclose(seq[1].world_from_sensor, kitchen[1][1].world_from_sensor, atol=1e-9)
    np.testing.assert_array_equal(seq[2].rgb, kitchen[1][2].rgb)
    out = tmp_path / "out"
    res = runner.invoke(build_app, [str(bag), "--out", str(out), "--backend", "torch", "-q"])
    assert res.exit_code == 0, res.output
    _same_map(VoxelMap.load(out / "map.npz").decode(), folder_map)


def test_lidar_bag_gives_the_synthetic_map_and_posesless_bag_uses_kiss_icp(tmp_path):
    uri = "synthetic://street-lidar?n_frames=2&azimuth_steps=512"
    frames = list(open_sequence(uri))
    write_lidar_bag(tmp_path / "scans", "mcap", frames)
    bag = tmp_path / "scans"
    a, b = tmp_path / "synthetic", tmp_path / "bag"
    assert runner.invoke(build_app, [uri, "--out", str(a), "-q"]).exit_code == 0
    # a bag is a real recording to map-build: name the synthetic street's net for a like-for-like map
    res = runner.invoke(build_app, [str(bag), "--out", str(b), "-q", "--segmenter", "evmap"])
    assert res.exit_code == 0, res.output
    _same_map(VoxelMap.load(a / "map.npz").decode(), VoxelMap.load(b / "map.npz").decode(), 1e-6)
    write_lidar_bag(tmp_path / "noposes.bag", "ros1", frames, with_poses=False)
    res = runner.invoke(
        build_app, [str(tmp_path / "noposes.bag"), "--out", str(tmp_path / "np"), "-q"]
    )
    assert res.exit_code == 0, res.output
    assert (tmp_path / "np" / "poses.txt").read_text().count("\n") == 2


def test_interpolation_lerps_and_slerps():
    a, b = np.eye(4), np.eye(4)
    b[:3, :3] = Rotation.from_euler("z", 90, degrees=True).as_matrix()
    b[:3, 3] = [2.0, 0.0, -4.0]
    mid = interpolate_pose([0, 10], [a, b], 5, 0)
    np.testing.assert_allclose(
        Rotation.from_matrix(mid[:3, :3]).as_euler("xyz", degrees=True), [0, 0, 45], atol=1e-9
    )
    np.testing.assert_allclose(mid[:3, 3], [1.0, 0.0, -2.0])
    assert interpolate_pose([0, 10], [a, b], 13, 2) is None
    np.testing.assert_allclose(interpolate_pose([0, 10], [a, b], 12, 2), b)


def test_list_topics(kitchen, tmp_path):
    write_rgbd_bag(tmp_path / "rec.bag", "ros1", kitchen[1][:1])
    res = runner.invoke(build_app, [str(tmp_path / "rec.bag"), "--list-topics"])
    assert res.exit_code == 0
    assert (
        "/camera/depth/image_raw  sensor_msgs/msg/Image  1" in res.output
        and "/tf_static" in res.output
    )


def test_bad_bags_fail_in_one_line(kitchen, tmp_path):
    frames = kitchen[1][:2]
    write_rgbd_bag(tmp_path / "ok.bag", "ros1", frames)
    data = (tmp_path / "ok.bag").read_bytes()
    (tmp_path / "cut.bag").write_bytes(data[: len(data) // 3])
    res = runner.invoke(build_app, [str(tmp_path / "cut.bag"), "--out", str(tmp_path / "o1"), "-q"])
    assert res.exit_code == 2 and "cut.bag" in res.output and "Traceback" not in res.output
    res = runner.invoke(
        build_app, [str(tmp_path / "ok.bag"), "--rgb-topic", "/nope", "--out", str(tmp_path / "o2")]
    )
    assert res.exit_code == 2 and "topic /nope not in the bag" in res.output
    res = runner.invoke(
        build_app,
        [
            str(tmp_path / "ok.bag"),
            "--world-frame",
            "elsewhere",
            "--out",
            str(tmp_path / "o3"),
            "-q",
        ],
    )
    assert res.exit_code == 2 and "no frame has a pose" in res.output

    K = frames[0].K

    def tiny_bag(path, image, encoding):
        """CameraInfo, one colour image as given, a 4×4 depth image and an odometry pose."""
        with BagWriter(path, "ros1") as w:
            w.write(
                "/cam/info", "sensor_msgs/msg/CameraInfo", 1, w.camera_info(1, "camera", K, 4, 4)
            )
            w.write("/cam/image", "sensor_msgs/msg/Image", 1, w.image(1, "camera", image, encoding))
            depth = w.image(1, "camera", np.zeros((4, 4), np.uint16), "16UC1")
            w.write("/cam/depth", "sensor_msgs/msg/Image", 1, depth)
            w.write("/odom", "nav_msgs/msg/Odometry", 1, w.odometry(1, "map", "camera", np.eye(4)))

    tiny_bag(tmp_path / "yuv.bag", np.zeros((4, 4, 2), np.uint8), "yuv422")  # unknown encoding
    res = runner.invoke(build_app, [str(tmp_path / "yuv.bag"), "--out", str(tmp_path / "o4"), "-q"])
    assert res.exit_code == 2 and "/cam/image: unsupported image encoding 'yuv422'" in res.output
    tiny_bag(
        tmp_path / "sizes.bag", np.zeros((4, 6, 3), np.uint8), "rgb8"
    )  # colour/depth sizes differ
    with pytest.raises(DatasetError, match=r"frame 0: colour 6x4 and depth 4x4 differ"):
        open_sequence(str(tmp_path / "sizes.bag"))[0]
    with BagWriter(tmp_path / "noinfo.bag", "ros1") as w:
        w.write(
            "/cam/depth",
            "sensor_msgs/msg/Image",
            1,
            w.image(1, "camera", np.zeros((4, 4), np.uint16), "16UC1"),
        )
    with pytest.raises(DatasetError, match="no CameraInfo topic"):
        open_sequence(str(tmp_path / "noinfo.bag"))
    with BagWriter(tmp_path / "distorted.bag", "ros1") as w:
        w.write(
            "/cam/info",
            "sensor_msgs/msg/CameraInfo",
            1,
            w.camera_info(1, "camera", K, 4, 4, d=(0.1, 0, 0, 0, 0)),
        )
        w.write(
            "/cam/depth",
            "sensor_msgs/msg/Image",
            1,
            w.image(1, "camera", np.zeros((4, 4), np.uint16), "16UC1"),
        )
    with pytest.raises(
        DatasetError, match="/cam/info: distortion model 'plumb_bob' with non-zero coefficients"
    ):
        open_sequence(str(tmp_path / "distorted.bag"))


@pytest.mark.parametrize(
    "frame_id", ["", "c", "cam", "camera_optical", "camera_color_optical_frame"]
)
@pytest.mark.parametrize("encoding, dtype, channels", [("rgb8", np.uint8, 3), ("mono8", np.uint8, 1),
                                                       ("16UC1", np.uint16, 1), ("32FC1", np.float32, 1)])  # fmt: skip
def test_fast_image_parsers_equal_rosbags(frame_id, encoding, dtype, channels):
    """ROS 2 (CDR) and ROS 1 ``Image`` bytes read straight give rosbags' deserialized fields."""
    from evmap.datasets.bagwrite import typestore
    from evmap.datasets.rosbag import decode_color, decode_depth, image_from_cdr, image_from_ros1

    rng = np.random.default_rng(len(frame_id))
    arr = rng.integers(1, 200, (5, 7, channels)).astype(dtype)  # odd sizes: padded strings and rows
    for storage, fast_parse in (("sqlite3", image_from_cdr), ("ros1", image_from_ros1)):
        ts = typestore(storage)
        ser, de = (
            (ts.serialize_cdr, ts.deserialize_cdr)
            if storage == "sqlite3"
            else (ts.serialize_ros1, ts.deserialize_ros1)
        )
        w = BagWriter.__new__(BagWriter)
        w.storage, w.ts = storage, ts
        for pad in (0, 3):
            msg = w.image(1_700_000_123_456_789, frame_id, arr, encoding, step_pad=pad)
            raw = ser(msg, "sensor_msgs/msg/Image")
            fast, ref = fast_parse(raw), de(raw, "sensor_msgs/msg/Image")
            assert (fast.height, fast.width, fast.encoding, fast.is_bigendian, fast.step) == (
                ref.height, ref.width, ref.encoding, ref.is_bigendian, ref.step)  # fmt: skip
            np.testing.assert_array_equal(fast.data, ref.data)
            decode = decode_color if encoding in ("rgb8", "mono8") else decode_depth
            np.testing.assert_array_equal(decode(fast, "t"), decode(ref, "t"))
        assert fast_parse(raw[:30]) is None  # cut short: left to rosbags
        if storage == "sqlite3":  # not little-endian CDR: left to rosbags
            assert image_from_cdr(b"\x00\x00" + raw[2:]) is None
        else:  # ROS 1 has no padding: trailing bytes mean it is not an Image
            assert image_from_ros1(bytes(raw) + b"\x00") is None


def _rosbags_records(path):
    """``(topic, time, payload bytes)`` of every message of a bag through rosbags."""
    from rosbags.highlevel import AnyReader

    with AnyReader([path]) as r:
        return [(c.topic, t, bytes(raw)) for c, t, raw in r.messages()]


@pytest.mark.parametrize("storage, compression", [("mcap", "none"), ("mcap", "storage"), ("mcap", "message"),
                                                  ("ros1", "none"), ("ros1", "bz2"), ("ros1", "lz4"), ("sqlite3", "none")])  # fmt: skip
def test_memory_mapped_bags_read_what_rosbags_reads(tmp_path, storage, compression):
    """The memory-mapped paths (ROS 1 plain, bz2 and lz4 chunks; MCAP plain and zstd chunks) yield rosbags' messages and
    frames, in the same order; per-message compression and sqlite3 stay with rosbags' reader."""
    from evmap.datasets.rosbag import RosbagSequence

    frames = list(open_sequence("synthetic://room", n_frames=4, width=64, height=48))
    path = tmp_path / BAG_NAMES[storage]
    write_rgbd_bag(path, storage, frames, poses="tf", compression=compression)
    seq = RosbagSequence(path)
    mapped = storage == "ros1" or (storage == "mcap" and compression != "message")
    assert (seq._maps is not None) == mapped
    want = _rosbags_records(path)
    conns = list(seq._conns.values())
    got = [(c.topic, t, bytes(raw)) for c, t, raw in seq._raw_messages(conns)]
    assert got == want
    lo, hi = want[3][1], want[9][1]
    window = [(c.topic, t) for c, t, _ in seq._raw_messages(conns, lo, hi)]
    assert window == [(topic, t) for topic, t, _ in want if lo <= t < hi]
    for f, g in zip([seq[i] for i in range(len(seq))], frames):
        np.testing.assert_array_equal(f.rgb, g.rgb)
        np.testing.assert_allclose(f.depth_m, g.depth_m, atol=6e-4)  # mm quantisation
        np.testing.assert_allclose(f.world_from_sensor, g.world_from_sensor, atol=1e-9)
    seq.close()


def test_ros1_memory_map_names_a_corrupt_record(tmp_path):
    from evmap.datasets.rosbag import RosbagSequence

    frames = list(open_sequence("synthetic://room", n_frames=2, width=32, height=24))
    write_rgbd_bag(tmp_path / "rec.bag", "ros1", frames, poses="odometry")
    seq = RosbagSequence(tmp_path / "rec.bag")
    m = seq._maps[0]
    entry = next(iter(m.indexes.values()))[0]
    seq.close()
    data = bytearray((tmp_path / "rec.bag").read_bytes())
    # the first indexed message record (uncompressed chunk): its header length made to overrun
    start = entry.chunk_pos
    (hlen,) = np.frombuffer(bytes(data[start : start + 4]), "<u4")
    data_at = start + 4 + int(hlen) + 4  # uncompressed chunk data
    msg_at = data_at + entry.offset
    data[msg_at : msg_at + 4] = (10**6).to_bytes(4, "little")
    (tmp_path / "bad.bag").write_bytes(bytes(data))
    with pytest.raises(
        DatasetError, match=r"bad\.bag: message at \d+ ns \(chunk at byte \d+\): malformed record"
    ):
        RosbagSequence(tmp_path / "bad.bag")


def test_mcap_memory_map_checks_crc_and_truncation(tmp_path):
    import zlib

    from evmap.datasets.rosbag import RosbagSequence

    frames = list(open_sequence("synthetic://room", n_frames=2, width=32, height=24))
    write_rgbd_bag(tmp_path / "rec", "mcap", frames, poses="odometry")
    (path,) = (tmp_path / "rec").glob("*.mcap")
    seq = RosbagSequence(tmp_path / "rec")
    chunk = seq._maps[0].chunks[0]
    seq.close()
    data = bytearray(path.read_bytes())
    base = chunk.chunk_start_offset
    at = base + 9 + 40 + len(chunk.compression)
    records = bytes(data[at : at + chunk.uncompressed_size])
    data[base + 33 : base + 37] = zlib.crc32(records).to_bytes(4, "little")  # a real CRC: reads
    path.write_bytes(bytes(data))
    seq = RosbagSequence(tmp_path / "rec")
    np.testing.assert_array_equal(seq[0].rgb, frames[0].rgb)
    seq.close()
    data[at + 40] ^= 0xFF  # one flipped byte inside the chunk
    path.write_bytes(bytes(data))
    with pytest.raises(DatasetError, match=r"rec\.mcap: chunk at byte \d+: checksum mismatch"):
        RosbagSequence(tmp_path / "rec")
    data[at + 40] ^= 0xFF
    data[base + 33 : base + 37] = bytes(4)  # no CRC, and a first record longer than the chunk
    data[at + 1 : at + 9] = (10 * chunk.uncompressed_size).to_bytes(8, "little")
    path.write_bytes(bytes(data))
    with pytest.raises(
        DatasetError, match=r"rec\.mcap: chunk at byte \d+: malformed record at byte 0"
    ):
        RosbagSequence(tmp_path / "rec")
