"""``synthetic://street-lidar`` — a spinning 64-beam LiDAR driving down a procedural street.

World z up, the road runs along +x. The scene: road (y in ±4 m), raised sidewalks, terrain strips,
buildings, parked cars, trees (trunk + canopy) and poles, each with its class. The sensor (x forward,
y left, z up, as KITTI's Velodyne) sits 1.73 m above the road and moves 1 m per frame (10 Hz at
36 km/h) with a gentle lateral sway. Each scan casts 64 beams (elevation +2° … −24.8°, as an
HDL-64E) at ``azimuth_steps`` azimuths; returns beyond ``max_range_m`` are dropped. Points are in
the sensor frame with exact per-point labels; remission depends on the class and incidence angle.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from .frame import BaseSequence, DatasetError, Frame
from .registry import register_synthetic
from .scene import LabelledScene, rotate_vectors

CLASS_NAMES: tuple[str, ...] = (
    "road",
    "sidewalk",
    "building",
    "car",
    "vegetation",
    "trunk",
    "terrain",
    "pole",
)
#: Mean remission per class.
REMISSION = np.array([0.25, 0.35, 0.45, 0.6, 0.3, 0.4, 0.2, 0.55])
SENSOR_HEIGHT_M = 1.73
TILE_M = 10.0


def beam_directions(n_beams: int, azimuth_steps: int) -> npt.NDArray[np.float64]:
    """Unit ray directions ``(n_beams, azimuth_steps, 3)`` in the sensor frame (row 0 = top beam)."""
    elev = np.radians(np.linspace(2.0, -24.8, n_beams))
    azim = np.pi - 2 * np.pi * (np.arange(azimuth_steps) + 0.5) / azimuth_steps
    ce = np.cos(elev)[:, None]
    return np.stack(
        [ce * np.cos(azim), ce * np.sin(azim), np.sin(elev)[:, None] * np.ones_like(azim)], -1
    )


@register_synthetic("street-lidar")
class StreetLidarDataset(BaseSequence):
    """Synthetic LiDAR street with exact per-point labels and poses.

    Args:
        n_frames: number of scans (50).
        n_beams: beams per scan (64).
        azimuth_steps: azimuths per revolution (2048 → up to 131,072 points).
        max_range_m: maximum range (80 m).
        speed_m_per_frame: forward motion per scan (1.0).
        seed: layout seed.
    """

    class_names = CLASS_NAMES

    def __init__(
        self,
        n_frames: int = 50,
        n_beams: int = 64,
        azimuth_steps: int = 2048,
        max_range_m: float = 80.0,
        speed_m_per_frame: float = 1.0,
        seed: int = 0,
    ) -> None:
        if n_frames < 1 or n_beams < 1 or azimuth_steps < 4:
            raise DatasetError(
                f"synthetic://street-lidar: bad size n_frames={n_frames} n_beams={n_beams} azimuth_steps={azimuth_steps}"
            )
        self.n_frames, self.n_beams, self.azimuth_steps = (
            int(n_frames),
            int(n_beams),
            int(azimuth_steps),
        )
        self.max_range_m, self.speed, self.seed = (
            float(max_range_m),
            float(speed_m_per_frame),
            int(seed),
        )
        self.name = "synthetic-street-lidar"
        self._dirs = beam_directions(self.n_beams, self.azimuth_steps)
        self._scene: LabelledScene | None = None

    @property
    def scene(self) -> LabelledScene:
        """The ray-cast street (built on first use)."""
        if self._scene is None:
            self._scene = self._build_scene()
        return self._scene

    def _build_scene(self) -> LabelledScene:
        rng = np.random.default_rng(self.seed)
        x0, x1 = -self.max_range_m - 20, self.n_frames * self.speed + self.max_range_m + 20
        s = LabelledScene()

        def strip(y0: float, y1: float, top: float, label: int, name: str) -> None:
            # Long surfaces are tiled: float32 ray/triangle tests lose precision on huge triangles
            for xa in np.arange(x0, x1, TILE_M):
                s.add_box(
                    (xa, min(y0, y1), -0.2), (min(xa + TILE_M, x1), max(y0, y1), top), label, name
                )

        strip(-4.0, 4.0, 0.0, 0, "road")
        for side in (-1, 1):
            strip(side * 4.0, side * 7.0, 0.15, 1, "sidewalk")
            strip(side * 7.0, side * 12.0, 0.05, 6, "terrain")
            x = x0
            while x < x1:  # buildings with gaps
                length = rng.uniform(8, 25)
                depth, height = rng.uniform(6, 12), rng.uniform(6, 20)
                y_in, y_out = sorted((side * 12.0, side * (12.0 + depth)))
                s.add_box((x, y_in, 0.0), (x + length, y_out, height), 2, "building")
                x += length + rng.uniform(1, 6)
            x = x0 + rng.uniform(0, 10)
            while x < x1:  # trees on the terrain
                ty = side * rng.uniform(8.0, 11.0)
                h = rng.uniform(1.8, 3.0)
                s.add_cylinder((x, ty, 0.05), rng.uniform(0.15, 0.3), h, 5, "trunk")
                s.add_sphere((x, ty, 0.05 + h + 1.0), rng.uniform(1.2, 2.0), 4, "vegetation")
                x += rng.uniform(8, 18)
            x = x0 + rng.uniform(0, 15)
            while x < x1:  # poles at the kerb
                s.add_cylinder((x, side * 4.5, 0.15), 0.08, rng.uniform(4, 7), 7, "pole")
                x += rng.uniform(15, 30)
            x = x0 + rng.uniform(0, 8)
            while x < x1:  # parked cars: body + cabin
                cy = side * 2.9
                s.add_box((x, cy - 0.9, 0.2), (x + 4.2, cy + 0.9, 1.0), 3, "car")
                s.add_box((x + 1.0, cy - 0.8, 1.0), (x + 3.2, cy + 0.8, 1.5), 3, "car")
                x += 4.2 + rng.uniform(2, 15)
        return s

    def pose(self, i: int) -> npt.NDArray[np.float64]:
        """``world_from_sensor`` (4x4) of scan ``i``: forward along x with a slight sway and yaw."""
        x = i * self.speed
        y = 0.6 * np.sin(2 * np.pi * x / 60.0) - 1.2  # drive on the right lane (between the cars)
        yaw = np.arctan(0.6 * 2 * np.pi / 60.0 * np.cos(2 * np.pi * x / 60.0))
        c, s = np.cos(yaw), np.sin(yaw)
        T = np.eye(4)
        T[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
        T[:3, 3] = (x, y, SENSOR_HEIGHT_M)
        return T

    def __len__(self) -> int:
        return self.n_frames

    def _load(self, i: int) -> Frame:
        T = self.pose(i)
        dirs_world = rotate_vectors(self._dirs, T[:3, :3])
        hits = self.scene.cast(T[:3, 3], dirs_world)
        keep = np.isfinite(hits.t) & (hits.t <= self.max_range_m)
        t = hits.t[keep]
        points = (self._dirs[keep] * t[:, None]).astype(np.float32)
        labels = hits.labels[keep].astype(np.int32)
        cos_inc = np.abs(np.sum(hits.normals[keep] * dirs_world[keep], axis=-1))
        intensity = np.clip(REMISSION[labels] * (0.5 + 0.5 * cos_inc), 0, 1).astype(np.float32)
        return Frame(
            index=i,
            timestamp_s=i / 10.0,
            points=points,
            intensity=intensity,
            world_from_sensor=T,
            labels=labels,
            meta={"generator": "synthetic://street-lidar", "seed": self.seed},
        )
