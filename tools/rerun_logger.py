"""Visual logging: ``RerunLogger`` (rerun-sdk) and ``NullLogger`` share one interface; pick once.

Entity layout (world z up for synthetic scenes; the camera sub-tree uses OpenCV's RDF):

- ``world`` — class annotation context (static);
- ``world/camera`` — pose (``Transform3D``) per frame; ``world/camera/image`` — pinhole;
  ``…/image/rgb``, ``…/image/depth``, ``…/image/labels`` (segmentation);
- ``trust/alpha`` and ``trust/uncertainty`` — the α trust map and the ignorance map as images;
- ``world/map/labels``, ``world/map/conflict``, ``world/map/uncertainty`` — the fused voxels,
  logged every N frames only; ``world/lidar`` — LiDAR points per frame;
- ``metrics/*`` — scalars: mean α, mean conflict, voxels, frames/s.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from evmap.mapping.backproject import rigid_transform


class NullLogger:
    """Does nothing; the pipeline calls it exactly like :class:`RerunLogger`."""

    def log_static(self, class_names, palette) -> None:
        pass

    def log_frame(self, frame, obs, scalars: dict[str, float]) -> None:
        pass

    def log_map(self, frame_index: int, voxel_map) -> None:
        pass

    def close(self) -> None:
        pass


def _heat(values: np.ndarray) -> np.ndarray:
    """A [0, 1] map as an RGB image (dark blue → yellow) for viewing."""
    v = np.clip(np.nan_to_num(values, nan=0.0), 0, 1)[..., None]
    lo, hi = np.array([30, 20, 90], float), np.array([250, 230, 40], float)
    return (lo + (hi - lo) * v).astype(np.uint8)


class RerunLogger:
    """Logs to a ``.rrd`` file (``rrd``) and/or a spawned viewer (``spawn``)."""

    def __init__(
        self, rrd: str | Path | None = None, spawn: bool = False, application_id: str = "evmap"
    ) -> None:
        import rerun as rr

        self.rr = rr
        rr.init(application_id, spawn=spawn)
        if rrd is not None:
            Path(rrd).parent.mkdir(parents=True, exist_ok=True)
            rr.save(str(rrd))

    def log_static(self, class_names, palette) -> None:
        rr = self.rr
        rr.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        ctx = [(i, name, tuple(int(c) for c in palette[i])) for i, name in enumerate(class_names)]
        rr.log("world", rr.AnnotationContext(ctx), static=True)
        rr.log("trust", rr.AnnotationContext(ctx), static=True)

    def log_frame(self, frame, obs, scalars: dict[str, float]) -> None:
        rr = self.rr
        rr.set_time("frame", sequence=int(frame.index))
        if frame.world_from_sensor is not None:
            T = frame.world_from_sensor
            rr.log("world/camera", rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]))
        if frame.K is not None and frame.rgb is not None:
            h, w = frame.rgb.shape[:2]
            rr.log("world/camera/image", rr.Pinhole(image_from_camera=frame.K, resolution=[w, h],
                                                    camera_xyz=rr.ViewCoordinates.RDF))  # fmt: skip
        if frame.rgb is not None:
            rr.log("world/camera/image/rgb", rr.Image(frame.rgb))
        if frame.depth_m is not None:
            rr.log(
                "world/camera/image/depth", rr.DepthImage(np.nan_to_num(frame.depth_m), meter=1.0)
            )
        if obs is not None and obs.labels.ndim == 2:
            rr.log("world/camera/image/labels", rr.SegmentationImage(obs.labels))
            rr.log("trust/alpha", rr.Image(_heat(obs.alpha)))
            rr.log("trust/uncertainty", rr.Image(_heat(obs.uncertainty)))
        if frame.points is not None and obs is not None and obs.labels.ndim == 1:
            T = frame.world_from_sensor if frame.world_from_sensor is not None else np.eye(4)
            p = frame.points
            pts = rigid_transform(p[:, 0], p[:, 1], p[:, 2], T)
            rr.log("world/lidar", rr.Points3D(pts, class_ids=obs.labels, radii=0.03))
        for name, value in scalars.items():
            if value is not None and np.isfinite(value):
                rr.log(f"metrics/{name}", rr.Scalars(float(value)))

    def log_map(self, frame_index: int, voxel_map) -> None:
        """Decode and log the fused map (only this logger pays for the decode)."""
        rr = self.rr
        rr.set_time("frame", sequence=int(frame_index))
        view = voxel_map.decode()
        if len(view) == 0:
            return
        rr.log("world/map/labels", rr.Points3D(view.centers, class_ids=view.labels, radii=0.02))
        rr.log(
            "world/map/conflict", rr.Points3D(view.centers, colors=_heat(view.conflict), radii=0.02)
        )
        rr.log(
            "world/map/uncertainty",
            rr.Points3D(view.centers, colors=_heat(view.uncertainty), radii=0.02),
        )

    def close(self) -> None:
        self.rr.disconnect()


def make_logger(rrd: str | Path | None, spawn: bool) -> NullLogger | RerunLogger:
    """``RerunLogger`` when a recording or viewer is asked for, else ``NullLogger``."""
    return RerunLogger(rrd, spawn) if (rrd or spawn) else NullLogger()
