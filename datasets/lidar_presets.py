"""LiDAR sensor presets, a sensor estimated from a scan, and whether a scan is from the sensor a
network was trained on.

A range network sees a scan through its spherical projection: the vertical field of view maps
elevations to rows, and the remission channel is read on the scale of the training sensor (KITTI's
HDL-64E: 0 … 1, median about 0.3). A preset gives the projection for a sensor; a scan without one
is described by :func:`estimate_sensor` (its elevation range, its number of rings, its remission
scale). :func:`mismatch` says in one line how far a scan's sensor is from the network's; the map
then trusts that scan less (``perception.sensor_mismatch_alpha``), since a network trained on one
sensor is lost on another (3D-MiniNet-tiny on an Ouster OS1-64 off-road scan: mIoU ≈ 0.01).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

KITTI_REMISSION_MEDIAN = 0.30
"""Median remission of KITTI's HDL-64E scans (``../shared/data/kitti-raw-scans``: 0.30)."""


@dataclass(frozen=True)
class LidarSensor:
    """A spinning LiDAR as a range network sees it.

    Attributes:
        name: preset name (``estimated`` for one read off a scan).
        rings: lasers (rows of its own range image).
        fov_up_deg, fov_down_deg: vertical field of view, degrees (down negative).
        intensity_scale: factor that brings its intensity to KITTI's 0 … 1 remission.
    """

    name: str
    rings: int
    fov_up_deg: float
    fov_down_deg: float
    intensity_scale: float = 1.0

    def describe(self) -> str:
        return (f"{self.name}: {self.rings} rings, {self.fov_up_deg:+.1f}° … {self.fov_down_deg:+.1f}°, "
                f"intensity ×{self.intensity_scale:g}")  # fmt: skip


#: Presets, by the name ``--lidar-sensor`` takes (spec-sheet fields of view; KITTI's HDL-64E as its
#: projection is set, 3° … −25°).
SENSORS: dict[str, LidarSensor] = {
    s.name: s
    for s in (
        LidarSensor("hdl-64e", 64, 3.0, -25.0),
        LidarSensor("os1-64", 64, 16.6, -16.6),
        LidarSensor("vlp-32c", 32, 15.0, -25.0),
        LidarSensor("vlp-16", 16, 15.0, -15.0),
    )
}
TRAINING_SENSOR = SENSORS["hdl-64e"]


def elevations_deg(points: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """Elevation (degrees) of each point ``(N, ≥3)`` seen from the sensor's origin."""
    p = np.asarray(points, dtype=np.float64)[:, :3]
    r = np.maximum(np.linalg.norm(p, axis=1), 1e-9)
    return np.degrees(np.arcsin(np.clip(p[:, 2] / r, -1, 1)))


LASER_FILL = 0.8
"""Share of a 2048-column row one laser fills in a turn (KITTI's HDL-64E: about 1,950 firings, a
few lost returns; 0.78 on ``../shared/data/kitti-raw-scans``)."""


def count_rings(points: npt.ArrayLike, fov_up_deg: float, fov_down_deg: float, rows: int = 64) -> int:
    """Lasers of a scan: the filled pixels of its ``rows`` × 2048 spherical projection over its
    field of view, in rows of one laser's fill (:data:`LASER_FILL`). Half of an HDL-64E's lasers
    give 36, a quarter 19 (its 64 give 62)."""
    from .range_image import pixels_of

    r, c, _ = pixels_of(points, rows, 2048, fov_up_deg, fov_down_deg)
    filled = np.zeros((rows, 2048), bool)
    filled[r, c] = True  # which point wins a pixel does not matter here
    return int(round(float(filled.mean(1).sum()) / LASER_FILL))


def estimate_sensor(points: npt.ArrayLike, intensity: npt.ArrayLike | None,
                    min_range_m: float = 5.0) -> LidarSensor:  # fmt: skip
    """The sensor read off one scan: field of view (the 0.5 % and 99.5 % elevation quantiles of
    the returns beyond ``min_range_m``, where the lasers' offsets from the sensor's centre no
    longer bend them), rings (:func:`count_rings`), intensity scale (KITTI's median remission over
    the scan's, 1 when they agree within 2×)."""
    p = np.asarray(points, dtype=np.float64)[:, :3]
    far = np.linalg.norm(p, axis=1) > min_range_m
    if far.sum() < 100:
        raise ValueError(f"a scan with {int(far.sum())} returns beyond {min_range_m:g} m is too small to estimate its sensor")
    lo, hi = np.percentile(elevations_deg(p[far]), [0.5, 99.5])
    rings = max(count_rings(p, hi + 0.25, lo - 0.25), 1)
    scale = 1.0
    if intensity is not None and len(intensity):
        med = float(np.median(np.asarray(intensity, np.float64)))
        if med > 0 and not 0.5 <= med / KITTI_REMISSION_MEDIAN <= 2.0:
            scale = KITTI_REMISSION_MEDIAN / med
    return LidarSensor("estimated", rings, float(hi), float(lo), scale)


def mismatch(sensor: LidarSensor, trained_on: LidarSensor = TRAINING_SENSOR,
             fov_tol_deg: float = 4.0, rings_tol: float = 0.25) -> str | None:  # fmt: skip
    """What differs between ``sensor`` and the one a network was ``trained_on`` (one phrase), or
    None: the field of view by more than ``fov_tol_deg`` at either end, the ring count by more than
    ``rings_tol`` of the training sensor's, or an intensity scale more than 2× from 1."""
    out = []
    if abs(sensor.fov_up_deg - trained_on.fov_up_deg) > fov_tol_deg or abs(
        sensor.fov_down_deg - trained_on.fov_down_deg
    ) > fov_tol_deg:
        out.append(f"field of view {sensor.fov_up_deg:+.1f}° … {sensor.fov_down_deg:+.1f}° "
                   f"(trained on {trained_on.fov_up_deg:+.1f}° … {trained_on.fov_down_deg:+.1f}°)")  # fmt: skip
    if abs(sensor.rings - trained_on.rings) > rings_tol * trained_on.rings:
        out.append(f"{sensor.rings} rings (trained on {trained_on.rings})")
    if not 0.5 <= sensor.intensity_scale <= 2.0:
        out.append(f"intensity on another scale (×{sensor.intensity_scale:.3g} to KITTI's)")
    return "; ".join(out) or None


@dataclass(frozen=True)
class ScanReading:
    """How a range network reads one scan (:func:`scan_reading`).

    Attributes:
        frame: the scan, its intensity brought to KITTI's remission scale.
        sensor: the sensor whose geometry projects it.
        projection: the scan's spherical projection on that sensor's field of view.
        mismatch: how the sensor differs from the network's training sensor (one phrase) or None.
        notes: ``(kind, message)`` pairs to tell the user once per kind (``small``, ``preset``).
    """

    frame: object
    sensor: LidarSensor
    projection: object
    mismatch: str | None
    notes: tuple[tuple[str, str], ...] = ()


def scan_reading(frame, name: str = "auto", width: int = 2048, estimate: bool = True) -> ScanReading:
    """The one rule by which map-build and map-eval read a LiDAR scan for a range network.

    Args:
        frame: a scan (``frame.points (N, 3)``, ``frame.intensity (N,)`` or None).
        name: ``auto`` (the scan's own estimated sensor where it differs from the training
            sensor, else the training sensor) or a :data:`SENSORS` preset (its geometry, with the
            intensity scale the scan shows).
        width: columns of the range image.
        estimate: False for networks that see every scan as the training sensor (the shipped
            synthetic range nets): no estimate, no mismatch.
    """
    import dataclasses

    from .range_image import spherical_projection

    notes: list[tuple[str, str]] = []
    if not estimate:
        sensor, differs = TRAINING_SENSOR, None
    else:
        try:
            est = estimate_sensor(frame.points, frame.intensity)
        except ValueError as exc:  # a handful of returns: read as the sensor named, or the network's
            sensor = TRAINING_SENSOR if name == "auto" else SENSORS[name]
            notes.append(("small", f"{exc}; read as {sensor.name}"))
            est, differs = None, mismatch(sensor)
        if est is not None and name == "auto":
            differs = mismatch(est)
            sensor = TRAINING_SENSOR if differs is None else est
        elif est is not None:
            sensor = dataclasses.replace(SENSORS[name], intensity_scale=est.intensity_scale)
            differs = mismatch(sensor)
            off = mismatch(dataclasses.replace(est, intensity_scale=1.0), trained_on=SENSORS[name])
            if off is not None:
                notes.append(("preset", f"the scan does not fit the {name} preset ({off}); check --lidar-sensor"))
    if sensor.intensity_scale != 1.0 and frame.intensity is not None:
        frame = frame.with_(intensity=(frame.intensity * sensor.intensity_scale).astype(np.float32))
    proj = spherical_projection(frame.points, 64, width, sensor.fov_up_deg, sensor.fov_down_deg)
    return ScanReading(frame, sensor, proj, differs, tuple(notes))
