"""Stage 1, the frames of a run (``cfg.data``): the sequence opened with its reader's options and
the corruptions asked for, the frames used (stride, ``max_frames``), their poses (the sequence's,
KISS-ICP's or a pose file's), and each frame loaded and checked."""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path

from evmap.datasets import DatasetError
from evmap.datasets.frame_files import check_rigid

from .clock import PipelineError


class FrameSource:
    """The frames a run fuses.

    Attributes (after :meth:`open`):
        sequence: the (corrupted, posed) sequence frames are read from.
        reader: the reader under its wrappers.
        indices: the sequence indices used, in order.
        first: the first frame used (None for an empty run).
        lidar: the frames are LiDAR scans (points, no depth image).
        poses_file: where KISS-ICP poses were written, or None.
    """

    def __init__(self, data, out: Path, warn: Callable[[str], None], poses_name: str = "poses.txt") -> None:
        self.data, self.out, self.warn, self.poses_name = data, Path(out), warn, poses_name
        self.poses_file: Path | None = None

    def open(self) -> None:
        from evmap.datasets import CorruptedSequence, open_sequence

        d = self.data
        seq = open_sequence(d.sequence, format=d.format, **bag_options(d))
        if d.corruptions:
            seq = CorruptedSequence(seq, d.corruptions, probability=d.corruption_probability,
                                    region=d.corruption_region, seed=d.corruption_seed)  # fmt: skip
        self.reader = reader = innermost(seq)
        for w in getattr(reader, "warnings", []):
            self.warn(w)
        if getattr(reader, "skipped", 0):
            self.warn(
                f"{reader.skipped} frames of {d.sequence} have no pose within {d.sync_tolerance_s:g} s: skipped"
            )
        from evmap.datasets import parse_frame_range

        start, stop = parse_frame_range(d.frames)
        stop = len(seq) if stop is None else min(stop, len(seq))
        if d.frames and not 0 <= start < stop:
            raise DatasetError(f"{d.sequence}: frames {d.frames} select no frame of its {len(seq)}")
        indices = list(range(start, stop, d.stride))
        self.indices = indices[: d.max_frames] if d.max_frames else indices
        self.first = seq[self.indices[0]] if self.indices else None
        self.lidar = self.first is not None and self.first.points is not None and self.first.depth_m is None
        self.sequence = self._posed(seq)

    def load(self, i: int):
        """Frame ``i``, checked: a rigid pose, and a depth image or LiDAR points."""
        frame = self.sequence[i]
        if frame.world_from_sensor is None:
            raise DatasetError(f"frame {i}: no pose")
        check_rigid(frame.world_from_sensor, f"frame {i}")
        if frame.depth_m is None and frame.points is None:
            raise DatasetError(f"frame {i}: no depth image or LiDAR points")
        return frame

    def _posed(self, seq):
        """``seq`` with the poses ``data.poses`` asks for (KISS-ICP ones are written to
        ``OUT/poses.txt``, one line per frame used)."""
        from evmap.datasets.odometry import (
            PosedSequence,
            kiss_icp_poses,
            read_kitti_poses,
            write_kitti_poses,
        )

        how = self.data.poses
        if how == "sequence" or (
            how == "auto" and (not self.lidar or getattr(self.reader, "has_poses", True))
        ):
            return seq
        if how not in ("auto", "kiss-icp"):
            poses = read_kitti_poses(how)
            if len(poses) != len(self.indices):
                raise PipelineError(
                    f"{how}: {len(poses)} poses for the {len(self.indices)} frames used"
                )
            return PosedSequence(seq, dict(zip(self.indices, poses)))
        if not self.lidar:
            raise PipelineError(
                "poses kiss-icp: KISS-ICP poses LiDAR scans; this sequence has camera frames"
            )
        scans = (self.reader[i].points for i in self.indices)  # odometry on the clean scans
        t = time.perf_counter()
        poses = kiss_icp_poses(scans, max_range_m=100.0)
        self.poses_file = self.out / self.poses_name
        write_kitti_poses(self.poses_file, poses)
        self.warn(
            f"no poses in the sequence: {len(poses)} scans posed by KISS-ICP in "
            f"{time.perf_counter() - t:.1f} s, written to {self.poses_file} (reuse: --poses FILE)"
        )
        return PosedSequence(seq, dict(zip(self.indices, poses)))


def innermost(seq):
    """The reader under wrappers such as ``CorruptedSequence`` (which keep it as ``base``)."""
    while hasattr(seq, "base"):
        seq = seq.base
    return seq


def bag_options(d) -> dict:
    """The reader options of a bag recording (``{}`` for anything else)."""
    from evmap.datasets.rosbag import is_bag

    if d.format not in (None, "rosbag") or str(d.sequence).startswith("synthetic://"):
        return {}
    if d.format is None and not is_bag(Path(d.sequence)):
        return {}
    return {"rgb_topic": d.rgb_topic, "depth_topic": d.depth_topic, "camera_info_topic": d.camera_info_topic,
            "pointcloud_topic": d.pointcloud_topic, "pose_topic": d.pose_topic, "world_frame": d.world_frame,
            "sensor_frame": d.sensor_frame, "tolerance_s": d.sync_tolerance_s}  # fmt: skip
