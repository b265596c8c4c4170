"""A Velodyne HDL-64E as KITTI recorded it: beam elevations, ring pattern, dropouts and remission.

The 64 elevations are those of KITTI's own scans, not of a spec sheet: ``kitti_rings`` recovers each
point's laser from the order in which a KITTI ``.bin`` stores them (laser by laser, each a full turn
starting at the front), and ``HDL64E_ELEVATIONS_DEG`` is the median elevation of each laser over the
six scans of ``../shared/data/kitti-raw-scans`` (each scan's own medians lie within 0.07° of it). They show
the HDL-64E's two blocks of 32 lasers: the upper block +2.6° … −7.8° about 1/3° apart, the lower
−8.4° … −23.7° about 1/2° apart. ``tests/test_lidar_sensor.py`` measures them again on those scans
and on the SemanticKITTI scan.

``Hdl64e.scan`` casts the beams into a ``LabelledScene`` and turns hits into a KITTI-like scan:
range noise, returns lost where the echo is weak (dark or grazing surfaces, long range), and a
remission from the surface's reflectance, the incidence angle and the range, scaled to KITTI's
0 … 1 values. On the raw scans remission has median 0.30 (quartiles 0.22 / 0.37) and falls with
range (mean 0.28 / 0.35 / 0.26 / 0.10 at 0–10 / 10–20 / 20–40 / 40–80 m); on twelve random drive
layouts the model gives median 0.30 (0.22 / 0.41) and 0.32 / 0.35 / 0.30 / 0.19.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from .scene import LabelledScene, rotate_vectors

#: Elevation of each laser in degrees, top (row 0) to bottom, measured on KITTI's scans.
HDL64E_ELEVATIONS_DEG: tuple[float, ...] = (
    2.61, 2.23, 2.00, 1.54, 1.26, 0.83, 0.57, 0.18, -0.16, -0.57, -0.88, -1.22, -1.57, -1.87,
    -2.17, -2.52, -2.84, -3.24, -3.52, -3.91, -4.22, -4.58, -4.89, -5.18, -5.54, -5.85, -6.15,
    -6.41, -6.78, -7.14, -7.38, -7.77, -8.40, -8.91, -9.37, -9.76, -10.22, -10.82, -11.32, -11.75,
    -12.20, -12.62, -13.15, -13.67, -14.24, -14.68, -15.17, -15.54, -16.17, -16.69, -17.26,
    -17.72, -18.21, -18.63, -19.07, -19.63, -20.13, -20.79, -21.26, -21.68, -22.11, -22.75,
    -23.21, -23.74,
)  # fmt: skip


def kitti_rings(points: npt.ArrayLike) -> npt.NDArray[np.int64]:
    """Laser index ``(N,)`` of each point of a KITTI-ordered scan ``(N, ≥3)``.

    KITTI stores a scan laser by laser, each laser's points counter-clockwise from the front; a new
    laser starts where the azimuth crosses from just below 0 to 0 or above.
    """
    p = np.asarray(points, dtype=np.float64)
    az = np.arctan2(p[:, 1], p[:, 0])
    new = (az[:-1] < 0) & (az[1:] >= 0) & (az[:-1] > -np.pi / 2) & (az[1:] < np.pi / 2)
    return np.concatenate([[0], np.cumsum(new)]).astype(np.int64)


def ring_elevations_deg(points: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """Median elevation (degrees) of each laser of a KITTI-ordered scan, top to bottom."""
    p = np.asarray(points, dtype=np.float64)[:, :3]
    ring = kitti_rings(p)
    el = np.degrees(np.arcsin(p[:, 2] / np.maximum(np.linalg.norm(p, axis=1), 1e-9)))
    return np.array([np.median(el[ring == k]) for k in range(int(ring.max()) + 1)])


def ring_roughness_m(points: npt.ArrayLike, near_m: tuple[float, float] = (5.0, 15.0)) -> float:
    """Median ``|r[i−1] − 2 r[i] + r[i+1]|`` (metres) along the lasers of a KITTI-ordered scan, over
    returns ``near_m`` away on smooth surfaces (neighbours within 0.3 m of each other): the range
    noise as a scan shows it (i.i.d. noise σ gives ≈ 1.65 σ). KITTI's raw scans: 0.0163–0.0167 m."""
    p = np.asarray(points, dtype=np.float64)[:, :3]
    ring = kitti_rings(p)
    r = np.linalg.norm(p, axis=1)
    same = (ring[:-2] == ring[1:-1]) & (ring[1:-1] == ring[2:])
    mid = r[1:-1]
    smooth = (mid > near_m[0]) & (mid < near_m[1]) & (np.abs(r[:-2] - r[2:]) < 0.3)
    d2 = np.abs(r[:-2] - 2 * mid + r[2:])[same & smooth]
    return float(np.median(d2)) if len(d2) else float("nan")


@dataclass(frozen=True)
class LidarScan:
    """One simulated scan in the sensor frame.

    Attributes:
        points: ``(N, 3)`` float32, metres (x forward, y left, z up).
        intensity: ``(N,)`` float32 remission in 0 … 1.
        labels: ``(N,)`` int32 class of the surface hit.
        ring: ``(N,)`` int16 laser index (0 = top).
    """

    points: npt.NDArray[np.float32]
    intensity: npt.NDArray[np.float32]
    labels: npt.NDArray[np.int32]
    ring: npt.NDArray[np.int16]


@dataclass(frozen=True)
class Hdl64e:
    """The sensor model.

    Args:
        azimuth_steps: firings per laser and turn (2048; KITTI's scans hold ≈ 1,950 a laser).
        max_range_m: returns beyond are lost (120 m; the KITTI scans in ``../shared`` stop at 79.8 m,
            a mismatch found after the shipped range model was trained on 120 m).
        range_noise_m: standard deviation of the range error (0.01 m: the ring roughness of KITTI's
            scans, see ``ring_roughness_m``).
        min_echo: echo strength ``reflectance · cos(incidence) / (1 + (r/r0)²)`` below which a
            return is lost (0.012).
        echo_range_m: ``r0`` of the range falloff (40 m).
    """

    azimuth_steps: int = 2048
    max_range_m: float = 120.0
    range_noise_m: float = 0.01
    min_echo: float = 0.012
    echo_range_m: float = 40.0

    def directions(self, azimuth_phase: float = 0.0) -> npt.NDArray[np.float64]:
        """Unit ray directions ``(64, azimuth_steps, 3)`` in the sensor frame (row 0 = top laser)."""
        elev = np.radians(np.asarray(HDL64E_ELEVATIONS_DEG))
        step = 2 * np.pi / self.azimuth_steps
        azim = azimuth_phase + step * np.arange(self.azimuth_steps)
        ce = np.cos(elev)[:, None]
        return np.stack(
            [ce * np.cos(azim), ce * np.sin(azim), np.sin(elev)[:, None] * np.ones_like(azim)], -1
        )

    def scan(
        self,
        scene: LabelledScene,
        world_from_sensor: npt.NDArray[np.float64],
        reflectance: npt.NDArray[np.float64],
        rng: np.random.Generator,
    ) -> LidarScan:
        """Cast one turn into ``scene`` from the pose ``world_from_sensor`` (4x4).

        ``reflectance (M,)`` is each mesh's reflectance at the laser's wavelength (0 … 1).
        """
        dirs = self.directions(rng.uniform(0, 2 * np.pi / self.azimuth_steps))
        dirs_world = rotate_vectors(dirs, world_from_sensor[:3, :3])
        hits = scene.cast(world_from_sensor[:3, 3], dirs_world)
        t = hits.t
        hit = np.isfinite(t) & (t <= self.max_range_m)
        cos_inc = np.abs(np.sum(hits.normals * dirs_world, axis=-1))
        refl = np.where(hit, reflectance[np.where(hit, hits.meshes, 0)], 0.0)
        refl = refl * rng.lognormal(0.0, 0.15, size=t.shape)  # surface texture, speckle
        echo = refl * (0.3 + 0.7 * cos_inc) / (1 + (np.where(hit, t, 0) / self.echo_range_m) ** 2)
        keep = hit & (echo >= self.min_echo)
        rows, cols = np.nonzero(keep)
        r = t[keep] + rng.normal(0.0, self.range_noise_m, size=len(rows))
        points = (dirs[rows, cols] * r[:, None]).astype(np.float32)
        # KITTI's remission is roughly range-compensated near the car and fades past ~20 m
        remission = 1.3 * refl[keep] * (0.6 + 0.4 * cos_inc[keep]) / (1 + (r / 45.0) ** 2)
        remission = np.where(rng.random(len(r)) < 0.03, 0.0, remission)  # saturated / zero reads
        return LidarScan(
            points=points,
            intensity=np.clip(remission, 0, 1).astype(np.float32),
            labels=hits.labels[keep].astype(np.int32),
            ring=rows.astype(np.int16),
        )
