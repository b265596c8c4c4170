"""The depth's geometry as a second source of evidence on *sets* of classes (``--geometry on``).

A network that calls a sofa "wall" or a chair "floor" meets here evidence that says what kind of
surface it looks at, from the depth alone:

- horizontal (``|n · up| > 0.9``) within ``tolerance_m`` of the recording's floor level →
  {floor, rug};
- horizontal at its ceiling level → {ceiling};
- vertical (``|n · up| < 0.2``) → the structure classes {wall, door, windowpane, painting,
  curtain, mirror, cabinet, shelf, building};
- anything else → the object classes (every class but these, sky and the floor and ceiling).

Each cell of the network's grid (or pixel) takes the mean normal and height of its valid depth
pixels. The recording's up direction (the mean of the cameras' up axis, −y in OpenCV's convention)
and its floor and ceiling levels (the 1st and 99th percentile of the heights of its depth points)
are read off the recording before it is fused (:func:`scene_levels`), so every frame, chunk and
resumed run sees the same levels.

**Combination.** The network's BPA (singletons and Θ: ``m_k = e_k / S``, ``u = K / S``) and the
geometry's (``m(A) = w``, ``m(Θ) = 1 − w``) by Dempster's rule give masses on the singletons, on
``A`` and on Θ (:func:`combine_with_set`, exact; tested against Dempster over the whole power
set). The map keeps singletons-plus-Θ masses, so ``m(A)`` is then shared among ``A``'s classes in
proportion to their masses (evenly when the network puts none there): a stated approximation
that keeps the singleton maps' exact, mergeable additive fusion. The result goes back to evidence
``e_k = K · m_k / m(Θ)`` before discounting. On the Replica benchmark it lifts the default
map's voxel mIoU from 0.249 to 0.273 (docs/results.md); map-build's ``--geometry auto`` (the
default) turns it on for real camera recordings labelled by the ADE20K presets.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Final

import numpy as np
import numpy.typing as npt
from evmap.base.compiled import HAVE_NUMBA, compiled_on_first_use

from .set_evidence import combine_sets, refine_with_masses

GROUPS: Final[dict[str, tuple[str, ...]]] = {
    "floor": ("floor", "rug"),
    "ceiling": ("ceiling",),
    "structure": ("wall", "door", "windowpane", "painting", "curtain", "mirror", "cabinet",
                  "shelf", "building"),  # fmt: skip
}
NOT_OBJECTS: Final[tuple[str, ...]] = ("sky", "wall", "windowpane", "door", "painting", "curtain",
                                       "building", "floor", "rug", "ceiling")  # fmt: skip
"""Classes left out of the object set (surfaces, not things standing in the room)."""


@dataclass(frozen=True)
class SceneLevels:
    """The recording's up direction ``(3,)`` (unit, world frame) and floor and ceiling heights
    along it (metres)."""

    up: npt.NDArray[np.float64]
    floor_m: float
    ceiling_m: float


def scene_levels(sequence, indices, frame_step: int = 5, pixel_step: int = 16) -> SceneLevels:
    """:class:`SceneLevels` of the posed RGB-D ``sequence`` over ``indices`` (every
    ``frame_step``-th frame, every ``pixel_step``-th pixel of its valid depth).

    Raises:
        ValueError: no (readable) frame with depth, intrinsics and a pose.
    """
    ups, heights = [], []
    for i in list(indices)[::frame_step]:
        try:
            f = sequence[i]
        except (OSError, ValueError):  # an unreadable frame (DatasetError is a ValueError): the
            continue  # run meets it when it comes to it, and stops or skips it there
        if f.depth_m is None or f.K is None or f.world_from_sensor is None:
            continue
        ups.append(f.world_from_sensor)
        heights.append(_world_points(f)[f.depth_m > 0][::pixel_step])
    if not ups:
        raise ValueError("geometry on: no frame with depth, intrinsics and a pose to find the floor")
    up = camera_up(ups)
    h = _along(np.concatenate(heights), up)
    return SceneLevels(up, float(np.percentile(h, 1)), float(np.percentile(h, 99)))


def camera_up(poses) -> npt.NDArray[np.float64]:
    """The recording's up ``(3,)`` (unit, world frame): the mean of the cameras' up axes (−y in
    OpenCV's convention) over the ``(4, 4)`` ``poses``."""
    up = np.mean([-np.asarray(T, np.float64)[:3, 1] for T in poses], 0)
    return up / max(np.linalg.norm(up), 1e-12)


def _world_points(f) -> npt.NDArray[np.float64]:
    """``(H, W, 3)`` world points of every pixel of ``f``'s depth (0 depth → the camera centre)."""
    from evmap.mapping.backproject import rigid_transform

    z = np.asarray(f.depth_m, np.float64)
    z = np.where(np.isfinite(z), z, 0.0)
    h, w = z.shape
    v, u = np.mgrid[0:h, 0:w]
    K = np.asarray(f.K, np.float64)
    x, y = (u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1]
    # element-wise, not a BLAS matmul (whose spinning threads slow the torch inference after it)
    world = rigid_transform(x.reshape(-1), y.reshape(-1), z.reshape(-1), np.asarray(f.world_from_sensor, np.float64))
    return world.reshape(h, w, 3)


def cell_sums(depth_m, K, world_from_camera, up, cells, size: int):
    """Per cell of ``size``: the count of valid pixels, and the sums of their normals' |n · up|
    and heights ``p · up`` (``cells (H, W)``: each pixel's flat cell, in ``[0, size)``).

    A pixel's point comes from its depth, its normal from the cross product of the central
    differences of the points along the row and the column; pixels without depth (0, NaN), on the
    image border or with a zero normal are left out. Compiled where numba is
    (:func:`_cell_sums_compiled`), else :func:`_cell_sums_numpy`; the two agree to float rounding.
    """
    depth = np.asarray(depth_m)
    c = np.asarray(cells, np.int64)
    if c.shape != depth.shape:
        raise ValueError(f"cells {c.shape} do not match the depth {depth.shape}")
    if c.size and (c.min() < 0 or c.max() >= size):
        raise ValueError(f"cells must lie in [0, {size})")
    args = (np.ascontiguousarray(depth, np.float64), np.asarray(K, np.float64),
            np.asarray(world_from_camera, np.float64), np.asarray(up, np.float64), np.ascontiguousarray(c))  # fmt: skip
    if HAVE_NUMBA:
        return _cell_sums_compiled()(*args, int(size))
    return _cell_sums_numpy(*args, int(size))


def _cell_sums_numpy(z, K, T, up, cells, size: int):
    """:func:`cell_sums` in numpy (the reference)."""
    from types import SimpleNamespace

    p = _world_points(SimpleNamespace(depth_m=z, K=K, world_from_sensor=T))
    dx = np.zeros_like(p)
    dy = np.zeros_like(p)
    dx[:, 1:-1] = p[:, 2:] - p[:, :-2]
    dy[1:-1] = p[2:] - p[:-2]
    n = np.cross(dx, dy)
    norm = np.linalg.norm(n, axis=-1)
    nz = np.abs(_along(n, up)) / np.maximum(norm, 1e-12)
    height = _along(p, up)
    valid = np.isfinite(z) & (z > 0) & (norm > 0)
    cell = cells[valid]
    count = np.bincount(cell, minlength=size)
    return count, np.bincount(cell, nz[valid], size), np.bincount(cell, height[valid], size)


def _cell_sums_loop(z, K, T, up, cells, size):  # pragma: no cover - compiled
    h, w = z.shape
    count = np.zeros(size, np.int64)
    sum_z = np.zeros(size)
    sum_h = np.zeros(size)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    # world points of three rows at a time (row r − 1, r, r + 1 in rows[(r ± 1) % 3]): each
    # pixel's point is computed once, by the same arithmetic as the reference's
    rows = np.zeros((3, w, 3))

    def fill(r, out):
        for c in range(w):
            d = z[r, c]
            if not np.isfinite(d):
                d = 0.0
            x, y = (c - cx) * d / fx, (r - cy) * d / fy
            out[c, 0] = T[0, 0] * x + T[0, 1] * y + T[0, 2] * d + T[0, 3]
            out[c, 1] = T[1, 0] * x + T[1, 1] * y + T[1, 2] * d + T[1, 3]
            out[c, 2] = T[2, 0] * x + T[2, 1] * y + T[2, 2] * d + T[2, 3]

    if h < 3 or w < 3:
        return count, sum_z, sum_h
    fill(0, rows[0])
    fill(1, rows[1])
    for r in range(1, h - 1):
        fill(r + 1, rows[(r + 1) % 3])
        above, here, below = rows[(r - 1) % 3], rows[r % 3], rows[(r + 1) % 3]
        for c in range(1, w - 1):
            d = z[r, c]
            if not (np.isfinite(d) and d > 0):
                continue
            dx0 = here[c + 1, 0] - here[c - 1, 0]
            dx1 = here[c + 1, 1] - here[c - 1, 1]
            dx2 = here[c + 1, 2] - here[c - 1, 2]
            dy0 = below[c, 0] - above[c, 0]
            dy1 = below[c, 1] - above[c, 1]
            dy2 = below[c, 2] - above[c, 2]
            n0 = dx1 * dy2 - dx2 * dy1
            n1 = dx2 * dy0 - dx0 * dy2
            n2 = dx0 * dy1 - dx1 * dy0
            norm = np.sqrt(n0 * n0 + n1 * n1 + n2 * n2)
            if not norm > 0:
                continue
            k = cells[r, c]  # capacity: 0 <= k < size, checked by cell_sums before the call
            count[k] += 1
            sum_z[k] += abs(n0 * up[0] + n1 * up[1] + n2 * up[2]) / max(norm, 1e-12)
            sum_h[k] += here[c, 0] * up[0] + here[c, 1] * up[1] + here[c, 2] * up[2]
    return count, sum_z, sum_h


def _combine_loop(e, groups, member, w):  # pragma: no cover - compiled
    """:meth:`GeometrySource.combine` of ``e (N, K)`` float32 (float64 arithmetic, as numpy's)."""
    n, k = e.shape
    out = np.empty((n, k), np.float32)
    sizes = np.zeros(member.shape[0], np.int64)
    for j in range(member.shape[0]):
        for c in range(k):
            sizes[j] += member[j, c]
    for i in range(n):
        gid = groups[i]
        if gid < 0 or gid >= member.shape[0] or sizes[gid] == 0:  # no group: the evidence as it is
            for c in range(k):
                out[i, c] = e[i, c]
            continue
        total = 0.0
        for c in range(k):
            if member[gid, c]:
                total += np.float64(e[i, c])
        factor = (1.0 + w * k / max(total, 1e-300)) / (1.0 - w)
        even = k * w / (sizes[gid] * (1.0 - w))
        for c in range(k):
            if not member[gid, c]:
                out[i, c] = e[i, c]
            elif total > 0:
                out[i, c] = np.float64(e[i, c]) * factor
            else:
                out[i, c] = even
    return out


# The compiled kernels (built on first use)
_cell_sums_compiled = compiled_on_first_use(_cell_sums_loop)
"""The compiled :func:`cell_sums`: one pass over the pixels, each pixel's world point computed once
(three rows kept), no (H, W, 3) arrays; 52 ms → ≈ 3 ms a 640×480 frame."""
_combine_compiled = compiled_on_first_use(_combine_loop, nogil=True)
"""The compiled closed form of :meth:`GeometrySource.combine`."""


def _along(a: np.ndarray, up: np.ndarray) -> np.ndarray:
    """``a (..., 3) · up``, element-wise (see :func:`_world_points`)."""
    return a[..., 0] * up[0] + a[..., 1] * up[1] + a[..., 2] * up[2]


def combine_with_set(m: np.ndarray, u: np.ndarray, in_set: np.ndarray, w: float):
    """Dempster's rule of singleton masses ``m (N, K)`` with ignorance ``u (N,)`` and a source
    with ``m(A) = w``, ``m(Θ) = 1 − w`` (``A`` = ``in_set (K,)`` bool): the combined
    ``(singletons (N, K), m(A) (N,), m(Θ) (N,), conflict (N,))`` (one set of
    :func:`evmap.perception.set_evidence.combine_sets`)."""
    n = len(u)
    single, sets, theta, conflict = combine_sets(m, u, np.full((n, 1), w), np.full(n, 1.0 - w), in_set[None])
    return single, sets[:, 0], theta, conflict


class GeometrySource:
    """Evidence on sets of classes from the depth (module doc).

    Args:
        class_names: the network's classes (groups keep the names they find there).
        levels: the recording's :class:`SceneLevels`.
        mass: ``w``, the geometry's mass on its set (0.5).
        tolerance_m: how far from the floor or ceiling level a horizontal surface may lie.

    Raises:
        ValueError: the classes hold neither a floor nor a wall class (nothing to tell apart).
    """

    def __init__(self, class_names, levels: SceneLevels, mass: float = 0.5,
                 tolerance_m: float = 0.15) -> None:  # fmt: skip
        if not 0.0 < mass < 1.0:
            raise ValueError(f"geometry mass must lie in (0, 1), got {mass}")
        names = list(class_names)
        self.k = len(names)
        self.levels, self.mass, self.tolerance_m = levels, float(mass), float(tolerance_m)
        self.sets = [np.isin(names, GROUPS[g]) for g in ("floor", "ceiling", "structure")]
        self.sets.append(~np.isin(names, NOT_OBJECTS))
        if not (self.sets[0].any() and self.sets[2].any()):
            raise ValueError("geometry on needs floor and wall classes among the network's (e.g. ADE20K's)")

    def cell_groups(self, frame, cells: np.ndarray | None, grid: tuple[int, int]) -> npt.NDArray[np.int64]:
        """Group (0 floor, 1 ceiling, 2 structure, 3 objects, −1 none) of each cell of ``grid``
        (``cells``: each pixel's flat cell, None = the image's own pixels)."""
        size = grid[0] * grid[1]
        if cells is None:
            cells = np.arange(frame.depth_m.size, dtype=np.int64).reshape(frame.depth_m.shape)
        count, sum_z, sum_h = cell_sums(frame.depth_m, frame.K, frame.world_from_sensor, self.levels.up, cells, size)
        vz = sum_z / np.maximum(count, 1)
        vh = sum_h / np.maximum(count, 1)
        g = np.full(size, -1, np.int64)
        seen = count > 0
        flat = vz > 0.9
        g[seen & (vz >= 0.2)] = 3
        g[seen & (vz < 0.2)] = 2
        g[seen & flat & (np.abs(vh - self.levels.ceiling_m) < self.tolerance_m)] = 1
        g[seen & flat & (np.abs(vh - self.levels.floor_m) < self.tolerance_m)] = 0
        return g.reshape(grid)

    def combine(self, evidence: np.ndarray, groups: np.ndarray) -> npt.NDArray[np.float32]:
        """Evidence ``grid + (K,)`` after the geometry of ``groups`` (module doc).

        Dempster's rule with ``m(A) = w``, the set's mass shared in proportion and the result back
        to evidence (:func:`~evmap.perception.set_evidence.refine_with_masses`) reduce to a closed
        form, which this computes: a class outside ``A`` keeps its evidence; inside it,
        ``e_k' = e_k · (1 + w·K / Σ_A e) / (1 − w)``, or ``K·w / (|A|·(1 − w))`` for each class of
        ``A`` where ``Σ_A e = 0`` (the set's mass shared evenly). The normalisation by
        ``1 − conflict`` cancels between the singletons and Θ."""
        if HAVE_NUMBA:
            e = np.ascontiguousarray(evidence, np.float32)
            member = np.ascontiguousarray(np.stack(self.sets), np.bool_)
            g = np.ascontiguousarray(groups, np.int64).reshape(-1)
            if g.size * self.k != e.size:
                raise ValueError(f"groups {groups.shape} do not match the evidence {e.shape}")
            return _combine_compiled()(e.reshape(-1, self.k), g, member, self.mass).reshape(e.shape)
        e = np.asarray(evidence, np.float64)
        flat_e, flat_g = e.reshape(-1, self.k), groups.reshape(-1)
        out = flat_e.copy()
        w = self.mass
        for gid, in_set in enumerate(self.sets):
            rows = np.flatnonzero(flat_g == gid)
            cols = np.flatnonzero(in_set)
            if not rows.size or not cols.size:
                continue
            block = flat_e[np.ix_(rows, cols)]
            total = block.sum(1, keepdims=True)
            scaled = block * ((1.0 + w * self.k / np.maximum(total, 1e-300)) / (1.0 - w))
            even = self.k * w / (cols.size * (1.0 - w))
            out[np.ix_(rows, cols)] = np.where(total > 0, scaled, even)
        return out.reshape(e.shape).astype(np.float32)

    def combine_reference(self, evidence: np.ndarray, groups: np.ndarray) -> npt.NDArray[np.float32]:
        """:meth:`combine` by :func:`~evmap.perception.set_evidence.refine_with_masses` (the
        general rule; the reference its closed form is tested against)."""
        e = np.asarray(evidence, np.float64)
        flat_e, flat_g = e.reshape(-1, self.k), groups.reshape(-1)
        out = flat_e.copy()
        for gid, in_set in enumerate(self.sets):
            sel = flat_g == gid
            if not sel.any() or not in_set.any():
                continue
            n = int(sel.sum())
            out[sel] = refine_with_masses(flat_e[sel], np.full((n, 1), self.mass), np.full(n, 1.0 - self.mass),
                                          in_set[None])[0]  # fmt: skip
        return out.reshape(e.shape).astype(np.float32)
