"""``synthetic://drive-lidar`` — KITTI-like drives: rural and urban roads seen by a modelled HDL-64E.

Each layout is drawn at random: an ``urban`` street (sidewalks, kerbs, buildings near and far,
parked cars, trees, poles, signs, hedges, fences) or a ``rural`` road (a shoulder, wide uneven
terrain with slopes and ditches, bushes, hedgerows and tree lines of varied height and density,
field fences, utility poles, the odd farm building, few cars). Cars also stand on the lanes (the
traffic); they have rounded bodies of any paint from black to white and glass cabins that return
few echoes. Roads have a camber; the sensor rolls and pitches a little. ``layout=frame`` draws a new layout for every scan (training data: no two scans alike);
``layout=drive`` drives 0.7–1.0 m a scan through one long layout (mapping). The sensor is
``lidar_sensor.Hdl64e``: KITTI's beam elevations, range noise, lost weak echoes, remission by
surface, incidence and range. World z up, the road runs along +x; the sensor frame is KITTI's
(x forward, y left, z up), about 1.73 m above the road.

The 10 classes are SemanticKITTI's names, so its label files match by name (``map-eval lidar``);
its other 9 classes (people, bikes, trucks, parking, other-ground, …) have no counterpart here.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from .frame import BaseSequence, DatasetError, Frame
from .lidar_sensor import Hdl64e
from .registry import register_synthetic
from .scene import LabelledScene

CLASS_NAMES: tuple[str, ...] = (
    "road", "sidewalk", "building", "fence", "car", "vegetation", "trunk", "terrain", "pole",
    "traffic-sign",
)  # fmt: skip
ROAD, SIDEWALK, BUILDING, FENCE, CAR, VEGETATION, TRUNK, TERRAIN, POLE, SIGN = range(10)
#: Reflectance range at 905 nm per class (drawn per object): asphalt dark, foliage bright, signs retro-reflective.
REFLECTANCE = np.array(
    [(0.15, 0.30), (0.25, 0.45), (0.15, 0.60), (0.20, 0.50), (0.05, 0.60), (0.35, 0.65),
     (0.25, 0.45), (0.25, 0.55), (0.20, 0.45), (0.70, 1.00)]
)  # fmt: skip
STYLES = ("urban", "rural")


class _Builder:
    """Adds labelled primitives to a scene and draws each one's reflectance."""

    def __init__(self, rng: np.random.Generator) -> None:
        import open3d as o3d

        self.o3d, self.rng = o3d, rng
        self.scene = LabelledScene()
        self.reflectance: list[float] = []

    def _note(self, label: int, reflectance: tuple[float, float] | None = None) -> None:
        lo, hi = REFLECTANCE[label] if reflectance is None else reflectance
        self.reflectance.append(float(self.rng.uniform(lo, hi)))

    def box(self, lo, hi, label: int) -> None:
        lo, hi = np.asarray(lo, float), np.asarray(hi, float)
        if np.any(hi - lo <= 0):
            return
        self.scene.add_box(lo, hi, label)
        self._note(label)

    def rounded_box(self, lo, hi, label: int, roundness: float, reflectance=None) -> None:
        """A box ``lo..hi`` with rounded edges (a superellipsoid: ``roundness`` 0 = box, 1 = ellipsoid)."""
        lo, hi = np.asarray(lo, float), np.asarray(hi, float)
        m = self.o3d.geometry.TriangleMesh.create_sphere(1.0, resolution=12)
        v = np.asarray(m.vertices)
        v = np.sign(v) * np.abs(v) ** roundness
        m.vertices = self.o3d.utility.Vector3dVector((lo + hi) / 2 + v * (hi - lo) / 2)
        self.scene.add(m, label)
        self._note(label, reflectance)

    def cylinder(self, base, radius: float, height: float, label: int) -> None:
        self.scene.add_cylinder(base, radius, height, label)
        self._note(label)

    def blob(self, center, radii, label: int) -> None:
        """An ellipsoid with a bumpy surface (foliage)."""
        m = self.o3d.geometry.TriangleMesh.create_sphere(1.0, resolution=10)
        v = np.asarray(m.vertices)
        v = v * (1 + 0.15 * self.rng.standard_normal((len(v), 1))) * np.asarray(radii, float)
        m.vertices = self.o3d.utility.Vector3dVector(v + np.asarray(center, float))
        self.scene.add(m, label)
        self._note(label)

    def heightfield(self, x0: float, x1: float, y0: float, y1: float, z, label: int, step: float = 1.0) -> None:  # fmt: skip
        """A surface ``z(x, y)`` over the rectangle, triangulated on a ``step`` grid."""
        xs = np.arange(x0, x1 + step / 2, step)
        ys = np.linspace(y0, y1, max(2, int(abs(y1 - y0) / step) + 1))
        X, Y = np.meshgrid(xs, ys, indexing="ij")
        verts = np.stack([X, Y, z(X, Y)], -1).reshape(-1, 3)
        nx, ny = X.shape
        i = np.arange(nx - 1)[:, None] * ny + np.arange(ny - 1)[None]
        a, b, c, d = i, i + ny, i + ny + 1, i + 1
        tris = np.concatenate([np.stack([a, b, c], -1), np.stack([a, c, d], -1)]).reshape(-1, 3)
        m = self.o3d.geometry.TriangleMesh(
            self.o3d.utility.Vector3dVector(verts), self.o3d.utility.Vector3iVector(tris)
        )
        self.scene.add(m, label)
        self._note(label)


def _along(rng: np.random.Generator, x0: float, x1: float, gap: tuple[float, float]):
    """Positions from ``x0`` to ``x1`` separated by gaps drawn from ``gap``."""
    x = x0 + rng.uniform(0, gap[1])
    while x < x1:
        yield x
        x += rng.uniform(*gap)


def _tree(b: _Builder, x: float, y: float, z0: float, rng: np.random.Generator, scale: float = 1.0) -> None:  # fmt: skip
    trunk_h = rng.uniform(1.2, 3.5) * scale
    b.cylinder((x, y, z0 - 0.1), rng.uniform(0.08, 0.35) * scale, trunk_h + 0.5, TRUNK)
    r = rng.uniform(1.0, 3.0) * scale
    for _ in range(rng.integers(1, 4)):
        off = rng.normal(0, 0.4 * r, 3) * (1, 1, 0.3)
        b.blob((x + off[0], y + off[1], z0 + trunk_h + r * 0.8 + off[2]), (r, r, r * rng.uniform(0.7, 1.3)), VEGETATION)  # fmt: skip


def _car(b: _Builder, x: float, y: float, rng: np.random.Generator, z0: float = 0.0) -> float:
    """A car or van with its front at ``x``; returns its length."""
    van = rng.random() < 0.2
    length = rng.uniform(4.5, 5.5) if van else rng.uniform(3.6, 4.9)
    width = rng.uniform(1.6, 2.0)
    body = rng.uniform(0.7, 1.0)
    cabin = rng.uniform(1.0, 1.4) if van else rng.uniform(0.4, 0.6)
    paint = (0.02, 0.6)  # black to white paint
    b.rounded_box((x, y - width / 2, z0 + 0.15), (x + length, y + width / 2, z0 + 0.25 + body), CAR, 0.3, paint)  # fmt: skip
    c0 = x + (0.1 if van else rng.uniform(0.8, 1.3))
    c1 = x + length - (0.2 if van else rng.uniform(0.8, 1.3))
    # the cabin is mostly glass: few echoes come back from it
    glass = (0.0, 0.08) if not van else paint
    b.rounded_box((c0, y - width / 2 + 0.1, z0 + 0.15 + body), (c1, y + width / 2 - 0.1, z0 + 0.25 + body + cabin), CAR, 0.5, glass)  # fmt: skip
    return length


def _tiles(x0: float, x1: float, length: float = 10.0):
    """``(xa, xb)`` pieces of at most ``length`` covering ``x0 … x1``: long surfaces are tiled, as
    float32 ray/triangle tests lose precision on huge triangles."""
    for xa in np.arange(x0, x1, length):
        yield xa, min(xa + length, x1)


def _rail_fence(b: _Builder, x0: float, x1: float, y: float, h: float, rng: np.random.Generator, z) -> None:  # fmt: skip
    """Posts every 2–4 m and two thin rails: a fence the scene behind shows through."""
    for x in _along(rng, x0, x1, (2.0, 4.0)):
        b.box((x, y - 0.05, z(x) - 0.2), (x + 0.1, y + 0.05, z(x) + h), FENCE)
    for xa, xb in _tiles(x0, x1):
        for frac in (0.45, 0.9):
            zr = z(xa) + frac * h
            b.box((xa, y - 0.02, zr - 0.03), (xb, y + 0.02, zr + 0.03), FENCE)


def build_layout(rng: np.random.Generator, x0: float, x1: float, style: str) -> tuple[LabelledScene, np.ndarray, float]:  # fmt: skip
    """A random layout spanning ``x0 … x1``; returns the scene, its meshes' reflectance and the
    half width of the road (metres)."""
    b = _Builder(rng)
    urban = style == "urban"
    half = rng.uniform(3.0, 7.0) if urban else rng.uniform(2.5, 4.0)
    crown = rng.uniform(0.0, 0.025)  # the road's camber: it falls 0-2.5 % from its centre
    for xa, xb in _tiles(x0, x1):  # the road
        b.heightfield(xa, xb, -half, half, lambda X, Y, c=crown: -c * np.abs(Y), ROAD, 1.0)  # fmt: skip
    for side in (-1.0, 1.0):
        edge = half
        if urban:
            walk, kerb = rng.uniform(1.5, 5.0), rng.uniform(0.08, 0.2)
            ya, yb = sorted((side * edge, side * (edge + walk)))
            for xa, xb in _tiles(x0, x1):
                b.box((xa, ya, -0.3), (xb, yb, kerb), SIDEWALK)
            edge += walk
            grass = rng.uniform(0, 6) if rng.random() < 0.5 else 0.0
            if grass:
                ya, yb = sorted((side * edge, side * (edge + grass)))
                b.heightfield(x0, x1, ya, yb, lambda X, Y, k=kerb: k - 0.05 + 0.1 * np.sin(X / 3.0) * np.cos(Y), TERRAIN, 2.0)  # fmt: skip
                edge += grass
            # buildings near and far; each starts 0-10 m after the last one's start, so they
            # overlap into rows and blocks (parked cars below likewise, into tight rows)
            for x in _along(rng, x0, x1, (0.0, 10.0)):
                length = rng.uniform(6, 30)
                setback = rng.uniform(0, 8) if rng.random() < 0.7 else rng.uniform(8, 25)
                depth, height = rng.uniform(5, 15), rng.uniform(3, 25)
                ya, yb = sorted((side * (edge + setback), side * (edge + setback + depth)))
                b.box((x, ya, -0.3), (x + length, yb, height), BUILDING)
                if setback > 2 and rng.random() < 0.5:  # a fence or a hedge in front
                    yf = side * (edge + rng.uniform(0.3, setback - 0.5))
                    h = rng.uniform(0.6, 2.0)
                    kind = rng.choice(["wall", "rails", "hedge"])
                    if kind == "rails":
                        _rail_fence(b, x, x + length, yf, h, rng, lambda _x, k=kerb: k)
                    else:
                        lab, w = (
                            (FENCE, 0.05) if kind == "wall" else (VEGETATION, rng.uniform(0.5, 1.2))
                        )
                        b.box((x, min(yf, yf + side * w), kerb), (x + length, max(yf, yf + side * w), kerb + h), lab)  # fmt: skip
            for x in _along(rng, x0, x1, (6.0, 25.0)):  # street trees on the sidewalk
                _tree(b, x, side * (half + rng.uniform(0.8, walk)), kerb, rng)
            for x in _along(rng, x0, x1, (10.0, 40.0)):  # poles and signs at the kerb
                h = rng.uniform(3.0, 8.0)
                yp = side * (half + rng.uniform(0.3, 0.8))
                b.cylinder((x, yp, kerb), rng.uniform(0.05, 0.15), h, POLE)
                if rng.random() < 0.35:
                    s = rng.uniform(0.4, 0.9)
                    b.box((x - 0.03, yp - s / 2, h - s), (x + 0.03, yp + s / 2, h), SIGN)
            for x in _along(rng, x0, x1, (1.0, 25.0)):  # parked cars
                if rng.random() < 0.5:
                    _car(b, x, side * (half - rng.uniform(0.9, 1.2)), rng)
        else:
            shoulder = rng.uniform(0.3, 1.5)
            width = rng.uniform(12, 45)
            ditch = rng.uniform(0, 0.8) if rng.random() < 0.5 else 0.0
            slope = rng.uniform(-0.15, 0.25)
            phase = rng.uniform(0, 10, 2)

            def ground(X, Y, e=edge, sh=shoulder, d=ditch, sl=slope, ph=phase, sd=side):
                u = np.abs(Y) - e  # metres from the road edge
                z = -d * np.exp(-(((u - sh - 1.0) / 0.8) ** 2)) + sl * np.maximum(u - sh - 2.0, 0)
                return z + 0.15 * np.sin(X / 4.0 + ph[0]) * np.cos(Y / 3.0 + ph[1]) - 0.05

            ya, yb = sorted((side * edge, side * (edge + width)))
            b.heightfield(x0, x1, ya, yb, ground, TERRAIN, 1.0)

            def z_at(x: float, y: float) -> float:
                return float(ground(np.array(x), np.array(y)))

            if rng.random() < 0.7:  # bushes and tall weeds on the verge
                for x in _along(rng, x0, x1, (1.0, 8.0)):
                    y = side * (edge + shoulder + rng.uniform(1.0, width * 0.6))
                    r = rng.uniform(0.3, 1.6)
                    b.blob((x, y, z_at(x, y) + r * 0.5), (r * rng.uniform(1, 2.5), r, r * rng.uniform(0.5, 1.0)), VEGETATION)  # fmt: skip
            if rng.random() < 0.7:  # a tree line or a hedgerow
                dist = rng.uniform(3.0, min(30.0, width - 1))
                dense = rng.uniform(2.0, 8.0)
                hedge = rng.random() < 0.4
                for x in _along(rng, x0, x1, (dense * 0.5, dense)):
                    y = side * (edge + dist + rng.normal(0, 1.0))
                    if hedge:
                        h = rng.uniform(1.0, 3.5)
                        b.blob((x, y, z_at(x, y) + h / 2), (dense * 0.8, rng.uniform(0.8, 2.0), h / 2 + 0.3), VEGETATION)  # fmt: skip
                    else:
                        _tree(b, x, y, z_at(x, y), rng, rng.uniform(0.8, 1.8))
            if rng.random() < 0.35:  # a field fence: posts and two rails, the field seen through
                yf = side * (edge + shoulder + rng.uniform(1.5, 6.0))
                _rail_fence(b, x0, x1, yf, rng.uniform(0.8, 1.6), rng, lambda x, y=yf: z_at(x, y))
            for x in _along(rng, x0, x1, (25.0, 60.0)):  # utility poles
                y = side * (edge + shoulder + rng.uniform(0.5, 3.0))
                b.cylinder((x, y, z_at(x, y) - 0.2), rng.uniform(0.1, 0.2), rng.uniform(6, 10), POLE)  # fmt: skip
                if rng.random() < 0.2:
                    b.box((x - 0.03, y - 0.35, 1.5), (x + 0.03, y + 0.35, 2.2), SIGN)
            if rng.random() < 0.3:  # a farm building or a house
                xb = rng.uniform(x0, x1)
                yb0 = side * (edge + rng.uniform(10, 50))
                d = rng.uniform(6, 15)
                b.box((xb, min(yb0, yb0 + side * d), -1.0), (xb + rng.uniform(8, 25), max(yb0, yb0 + side * d), rng.uniform(4, 10)), BUILDING)  # fmt: skip
            for x in _along(rng, x0, x1, (15.0, 120.0)):  # the odd car on the shoulder
                if rng.random() < 0.3:
                    _car(b, x, side * (edge + rng.uniform(0.2, 1.0)), rng, z0=0.0)
    for x in _along(rng, x0, x1, (8.0, 60.0)):  # traffic on the lanes
        lane = rng.choice([-1.0, 1.0]) * half * rng.uniform(0.25, 0.55)
        if abs(lane) > 0.5 and rng.random() < 0.6:
            _car(b, x, lane, rng)
    return b.scene, np.asarray(b.reflectance), half


@register_synthetic("drive-lidar")
class DriveLidarDataset(BaseSequence):
    """KITTI-like synthetic LiDAR drives with exact per-point labels and poses.

    Args:
        n_frames: number of scans (50).
        layout: ``frame`` (a new random layout every scan, for training) or ``drive`` (one layout,
            the car driving through it, for mapping).
        style: ``mixed`` (each layout urban or rural at random), ``urban`` or ``rural``.
        azimuth_steps: firings per laser and turn (2048).
        max_range_m: maximum range (120 m).
        seed: layout seed.
    """

    class_names = CLASS_NAMES

    def __init__(
        self,
        n_frames: int = 50,
        layout: str = "frame",
        style: str = "mixed",
        azimuth_steps: int = 2048,
        max_range_m: float = 120.0,
        seed: int = 0,
    ) -> None:
        if n_frames < 1 or azimuth_steps < 4:
            raise DatasetError(f"synthetic://drive-lidar: bad size n_frames={n_frames} azimuth_steps={azimuth_steps}")  # fmt: skip
        if layout not in ("frame", "drive"):
            raise DatasetError(f"synthetic://drive-lidar: layout must be frame or drive, not {layout!r}")  # fmt: skip
        if style not in ("mixed", *STYLES):
            raise DatasetError(f"synthetic://drive-lidar: style must be mixed, urban or rural, not {style!r}")  # fmt: skip
        self.n_frames, self.layout, self.style = int(n_frames), layout, style
        self.sensor = Hdl64e(azimuth_steps=int(azimuth_steps), max_range_m=float(max_range_m))
        self.seed = int(seed)
        self.name = "synthetic-drive-lidar"
        self._drive: tuple | None = None

    def __len__(self) -> int:
        return self.n_frames

    def _style(self, rng: np.random.Generator) -> str:
        return str(rng.choice(STYLES)) if self.style == "mixed" else self.style

    def _drive_world(self):
        if self._drive is None:
            rng = np.random.default_rng([self.seed, 1 << 20])
            steps = rng.uniform(0.7, 1.0, self.n_frames)
            xs = np.concatenate([[0.0], np.cumsum(steps[:-1])])
            r = self.sensor.max_range_m
            scene, refl, half = build_layout(rng, -r - 10, xs[-1] + r + 10, self._style(rng))
            lane = -half * rng.uniform(0.3, 0.6)
            height = rng.uniform(1.68, 1.80)
            self._drive = (scene, refl, xs, lane, height)
        return self._drive

    def pose(self, i: int) -> npt.NDArray[np.float64]:
        """``world_from_sensor`` (4x4) of scan ``i`` (for ``layout=frame``: that scan's own layout)."""
        return self._scene_and_pose(i)[2]

    def _scene_and_pose(self, i: int):
        if self.layout == "drive":
            scene, refl, xs, lane, height = self._drive_world()
            x = xs[i]
            y = lane + 0.3 * np.sin(2 * np.pi * x / 80.0)
            yaw = np.arctan(0.3 * 2 * np.pi / 80.0 * np.cos(2 * np.pi * x / 80.0))
            roll = pitch = 0.0
        else:
            rng = np.random.default_rng([self.seed, i])
            r = self.sensor.max_range_m
            scene, refl, half = build_layout(rng, -r - 10, r + 10, self._style(rng))
            x, y = 0.0, -half * rng.uniform(0.2, 0.7) * rng.choice([1, 1, 1, -1])
            height = rng.uniform(1.68, 1.80)
            yaw, roll, pitch = rng.normal(0, np.radians(4)), *rng.normal(0, np.radians(1.2), 2)
        cy, sy, cr, sr, cp, sp = np.cos(yaw), np.sin(yaw), np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch)  # fmt: skip
        Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
        Ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
        Rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
        T = np.eye(4)
        T[:3, :3] = Rz @ Ry @ Rx
        T[:3, 3] = (x, y, height)
        return scene, refl, T

    def _load(self, i: int) -> Frame:
        scene, refl, T = self._scene_and_pose(i)
        scan = self.sensor.scan(scene, T, refl, np.random.default_rng([self.seed, i, 7]))
        return Frame(
            index=i,
            timestamp_s=i / 10.0,
            points=scan.points,
            intensity=scan.intensity,
            world_from_sensor=T,
            labels=scan.labels,
            meta={"generator": "synthetic://drive-lidar", "seed": self.seed, "layout": self.layout},
        )
