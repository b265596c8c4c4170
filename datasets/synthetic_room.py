"""``synthetic://room`` — an indoor RGB-D sequence ray-cast from a procedural scene of labelled meshes.

The room (6 x 5 x 2.8 m, world z up) holds a floor, four walls, a ceiling, a table, chairs and small
objects, plus — when ``num_classes`` > 6 — further object kinds ``object_2 …`` scattered on the floor.
Each class has its own base colour and procedural texture (tiles, stripes, grain, spots), shaded by
a Lambertian ceiling light. The camera circles the table on a smooth path, looking at it.
Depth is the exact ray-cast depth along the optical axis; labels are the class of the mesh each
pixel's ray hits. Deterministic per ``seed``.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from .frame import BaseSequence, DatasetError, Frame, require_image_size
from .registry import register_synthetic
from .scene import LabelledScene, rotate_vectors

BASE_CLASSES: tuple[str, ...] = ("floor", "wall", "ceiling", "table", "chair", "object")
MAX_CLASSES = 20
ROOM_SIZE_M = (6.0, 5.0, 2.8)
FURNITURE = ("default", "dark")
DARK_FURNITURE_FACTOR = 0.22
"""``furniture=dark``: the base colour of the table, chairs and objects times this (0.10–0.19 peak)."""


def class_colors(n: int) -> npt.NDArray[np.float64]:
    """Base RGB colour in ``[0, 1]`` per class ``(n, 3)`` (fixed, distinct hues)."""
    fixed = [
        (0.55, 0.42, 0.30),  # floor: wood brown
        (0.80, 0.78, 0.70),  # wall: off-white
        (0.92, 0.92, 0.95),  # ceiling
        (0.45, 0.25, 0.12),  # table: dark wood
        (0.15, 0.35, 0.65),  # chair: blue
        (0.85, 0.20, 0.15),  # object: red
    ]
    out = list(fixed[:n])
    for k in range(len(out), n):  # extra object kinds: evenly spaced hues
        h = (k * 0.618034) % 1.0
        out.append(tuple(0.5 + 0.4 * np.cos(2 * np.pi * (h + np.array([0.0, 1 / 3, 2 / 3])))))
    return np.asarray(out, dtype=np.float64)


def look_at(
    eye: npt.ArrayLike, target: npt.ArrayLike, up: npt.ArrayLike = (0, 0, 1)
) -> npt.NDArray[np.float64]:
    """OpenCV camera pose ``world_from_camera`` (4x4): z towards ``target``, y down, x right."""
    eye, target, up = (np.asarray(v, dtype=np.float64) for v in (eye, target, up))
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, z], axis=1)
    T[:3, 3] = eye
    return T


def pinhole_rays(K: npt.ArrayLike, width: int, height: int) -> npt.NDArray[np.float64]:
    """Camera-frame ray directions ``(H, W, 3)`` with z = 1, through pixel centres ``(u, v)``."""
    K = np.asarray(K, dtype=np.float64)
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    return np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], axis=-1)


@register_synthetic("room")
class RoomDataset(BaseSequence):
    """Synthetic indoor RGB-D world with exact depth and labels.

    Args:
        n_frames: number of frames (60).
        width, height: image size in pixels (320 x 240).
        num_classes: 6 (floor, wall, ceiling, table, chair, object) up to 20 (extra object kinds).
        seed: layout and texture seed.
        orbit_fraction: fraction of a full circle the camera travels over the sequence (0.75).
        furniture: ``default`` or ``dark`` (table, chairs and objects in near-black tones, as a
            dark sofa or dark chairs are: clean pixels that look like an under-exposed frame).
        light: brightness of the ceiling light, a factor on the shading (1.0; 0.5 = a dim room).
    """

    def __init__(
        self,
        n_frames: int = 60,
        width: int = 320,
        height: int = 240,
        num_classes: int = 6,
        seed: int = 0,
        orbit_fraction: float = 0.75,
        furniture: str = "default",
        light: float = 1.0,
    ) -> None:
        if furniture not in FURNITURE:
            raise DatasetError(
                f"synthetic://room: furniture must be one of {FURNITURE}, got {furniture!r}"
            )
        if not 0.05 <= float(light) <= 2.0:
            raise DatasetError(f"synthetic://room: light must lie in 0.05..2, got {light}")
        if not len(BASE_CLASSES) <= num_classes <= MAX_CLASSES:
            raise DatasetError(
                f"synthetic://room: num_classes must lie in 6..{MAX_CLASSES}, got {num_classes}"
            )
        require_image_size("synthetic://room", n_frames, width, height)
        self.n_frames, self.width, self.height = int(n_frames), int(width), int(height)
        self.num_classes, self.seed, self.orbit_fraction = (
            int(num_classes),
            int(seed),
            float(orbit_fraction),
        )
        self.name = "synthetic-room"
        self.class_names = BASE_CLASSES + tuple(
            f"object_{k}" for k in range(2, self.num_classes - 4)
        )
        f = 0.8 * self.width
        self.K = np.array(
            [[f, 0, (self.width - 1) / 2], [0, f, (self.height - 1) / 2], [0, 0, 1.0]]
        )
        self._rays = pinhole_rays(self.K, self.width, self.height)
        self._colors = class_colors(self.num_classes)
        if furniture == "dark":
            self._colors[3:] = self._colors[3:] * DARK_FURNITURE_FACTOR
        self.furniture, self.light = furniture, float(light)
        self._scene: LabelledScene | None = None
        rng = np.random.default_rng(self.seed)
        self._table_center = np.array([3.0, 2.5]) + rng.uniform(-0.3, 0.3, 2)
        self._layout_seed = int(rng.integers(1 << 31))

    @property
    def scene(self) -> LabelledScene:
        """The ray-cast scene (built on first use)."""
        if self._scene is None:
            self._scene = self._build_scene()
        return self._scene

    def _build_scene(self) -> LabelledScene:
        rng = np.random.default_rng(self._layout_seed)
        sx, sy, sz = ROOM_SIZE_M
        s = LabelledScene()
        t = 0.1  # wall thickness
        s.add_box((-t, -t, -t), (sx + t, sy + t, 0.0), 0, "floor")
        s.add_box((-t, -t, sz), (sx + t, sy + t, sz + t), 2, "ceiling")
        s.add_box((-t, -t, 0), (0.0, sy + t, sz), 1, "wall")
        s.add_box((sx, -t, 0), (sx + t, sy + t, sz), 1, "wall")
        s.add_box((0, -t, 0), (sx, 0.0, sz), 1, "wall")
        s.add_box((0, sy, 0), (sx, sy + t, sz), 1, "wall")
        # Table: top and four legs
        cx, cy = self._table_center
        half = np.array([0.7, 0.45])
        s.add_box(
            (cx - half[0], cy - half[1], 0.72), (cx + half[0], cy + half[1], 0.76), 3, "table top"
        )
        for dx in (-1, 1):
            for dy in (-1, 1):
                lx, ly = cx + dx * (half[0] - 0.06), cy + dy * (half[1] - 0.06)
                s.add_box((lx - 0.03, ly - 0.03, 0.0), (lx + 0.03, ly + 0.03, 0.72), 3, "table leg")
        # Chairs on two sides of the table
        for side in (-1, 1):
            ccx, ccy = cx + side * (half[0] + 0.45), cy + rng.uniform(-0.2, 0.2)
            s.add_box(
                (ccx - 0.22, ccy - 0.22, 0.42), (ccx + 0.22, ccy + 0.22, 0.46), 4, "chair seat"
            )
            bx = ccx + side * 0.2
            s.add_box((bx - 0.02, ccy - 0.22, 0.46), (bx + 0.02, ccy + 0.22, 0.95), 4, "chair back")
            for dx in (-1, 1):
                for dy in (-1, 1):
                    lx, ly = ccx + dx * 0.19, ccy + dy * 0.19
                    s.add_box(
                        (lx - 0.02, ly - 0.02, 0.0), (lx + 0.02, ly + 0.02, 0.42), 4, "chair leg"
                    )
        # Objects on the table
        for _ in range(3):
            ox, oy = cx + rng.uniform(-0.5, 0.5), cy + rng.uniform(-0.3, 0.3)
            if rng.uniform() < 0.5:
                r = rng.uniform(0.06, 0.1)
                s.add_sphere((ox, oy, 0.76 + r), r, 5, "object")
            else:
                s.add_cylinder(
                    (ox, oy, 0.76), rng.uniform(0.04, 0.07), rng.uniform(0.1, 0.25), 5, "object"
                )
        # Extra object kinds along the walls
        for k in range(len(BASE_CLASSES), self.num_classes):
            along = rng.uniform(0.4, 0.9 * (2 * (sx + sy)) / 2)
            wall = (k - len(BASE_CLASSES)) % 4
            pos = [(along % (sx - 0.8) + 0.4, 0.35), (sx - 0.35, along % (sy - 0.8) + 0.4),
                   (along % (sx - 0.8) + 0.4, sy - 0.35), (0.35, along % (sy - 0.8) + 0.4)][wall]  # fmt: skip
            size = rng.uniform(0.2, 0.45, 3) * [1, 1, 2.5]
            lo = (pos[0] - size[0] / 2, pos[1] - size[1] / 2, 0.0)
            s.add_box(lo, (lo[0] + size[0], lo[1] + size[1], size[2]), k, f"object_{k - 4}")
        return s

    def pose(self, i: int) -> npt.NDArray[np.float64]:
        """Camera pose ``world_from_sensor`` of frame ``i`` (4x4): an orbit around the table."""
        theta = 2 * np.pi * self.orbit_fraction * i / max(self.n_frames, 1) + 0.3
        cx, cy = self._table_center
        eye = (cx + 1.9 * np.cos(theta), cy + 1.6 * np.sin(theta), 1.45 + 0.1 * np.sin(3 * theta))
        target = (cx + 0.3 * np.cos(2 * theta), cy + 0.3 * np.sin(2 * theta), 0.7)
        return look_at(eye, target)

    def __len__(self) -> int:
        return self.n_frames

    def _load(self, i: int) -> Frame:
        T = self.pose(i)
        dirs = rotate_vectors(self._rays, T[:3, :3])  # z-component 1 in the camera: t is the depth
        hits = self.scene.cast(T[:3, 3], dirs)
        hit = np.isfinite(hits.t)
        depth = np.where(hit, hits.t, 0.0).astype(np.float32)
        labels = hits.labels
        points = T[:3, 3] + dirs * np.where(hit, hits.t, 0.0)[..., None]
        rgb = self._shade(points, hits.normals, labels, hit)
        return Frame(
            index=i,
            timestamp_s=i / 30.0,
            rgb=rgb,
            depth_m=depth,
            K=self.K.copy(),
            world_from_sensor=T,
            labels=labels,
            meta={"generator": "synthetic://room", "seed": self.seed},
        )

    def _shade(
        self, p: np.ndarray, n: np.ndarray, labels: np.ndarray, hit: np.ndarray
    ) -> npt.NDArray[np.uint8]:
        base = self._colors[np.clip(labels, 0, None)]
        x, y, z = p[..., 0], p[..., 1], p[..., 2]
        pattern = np.ones(labels.shape)
        tiles = ((np.floor(x / 0.5) + np.floor(y / 0.5)) % 2) * 0.25 + 0.75
        stripes = 0.85 + 0.15 * np.sin(2 * np.pi * (x + y) / 0.3)
        grain = 0.8 + 0.2 * np.sin(40 * x + 3 * np.sin(7 * y))
        spots = 0.8 + 0.2 * np.sin(25 * x) * np.sin(25 * y) * np.sin(25 * z)
        for cls, pat in ((0, tiles), (1, stripes), (3, grain), (4, spots)):
            pattern = np.where(labels == cls, pat, pattern)
        extra = labels >= len(BASE_CLASSES)
        pattern = np.where(extra, 0.75 + 0.25 * (np.floor(z / 0.1) % 2), pattern)
        light = np.array([ROOM_SIZE_M[0] / 2, ROOM_SIZE_M[1] / 2, ROOM_SIZE_M[2] - 0.05])
        to_light = light - p
        to_light /= np.maximum(np.linalg.norm(to_light, axis=-1, keepdims=True), 1e-9)
        lambert = np.clip(np.sum(n * to_light, axis=-1), 0, 1)
        shade = (0.35 + 0.65 * lambert) * self.light
        rgb = base * (pattern * shade)[..., None]
        rgb = np.where(hit[..., None], rgb, 0.0)
        return np.clip(np.round(rgb * 255), 0, 255).astype(np.uint8)
