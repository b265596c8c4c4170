"""The hashed sparse voxel map: additive fusion states keyed by packed integer voxel coordinates.

Voxel ``(i, j, k) = floor(p / voxel_size_m)``; each axis is offset by 2²⁰ and packed into 21 bits
of an int64 key, so coordinates must lie in ``[−2²⁰, 2²⁰)`` voxels (±52 km at 5 cm).

Storage (no per-voxel Python objects), in insertion ("slot") order:
``state (M, D) float32`` (the fusion rule's additive state, D = K+1 for Dempster), ``n_obs (M,)
int32``, optional ``color (M, 3) uint8`` (running mean) and ``alpha_sum (M,) float32``; plus a
sorted-key index: ``sorted_keys (M,) int64`` with ``sorted_slots (M,) int32``. That is
``4·D + 16`` bytes per voxel, plus 3 for colour and 4 for α when tracked.
"""

from __future__ import annotations

import json

from dataclasses import dataclass
from pathlib import Path
from typing import Final, NamedTuple

import numpy as np
import numpy.typing as npt

from . import ds, fusion
from .kernels import (
    HAVE_NUMBA,
    FrameGrouper,
    _invariant,
    check_bpa_rows,
    dempster_encode,
    dempster_summary,
)
from .confidence import UNCALIBRATED
from .map_files import MapFileError, classes_comment, load_npz, save_npz, write_ply

if HAVE_NUMBA:
    from .kernels import _scatter_add, _sorted_insert, _sorted_lookup

KEY_BITS: Final[int] = 21
KEY_OFFSET: Final[int] = 1 << (KEY_BITS - 1)
KEY_MASK: Final[int] = (1 << KEY_BITS) - 1
FORMAT_VERSION: Final[int] = 1
POLICIES: Final[tuple[str, ...]] = ("frame_mean", "per_point")


def pack_keys(ijk: npt.NDArray[np.int64]) -> npt.NDArray[np.int64]:
    """Pack integer voxel coordinates ``(N, 3)`` into int64 keys ``(N,)``."""
    ijk = np.asarray(ijk, dtype=np.int64)
    if ijk.size and (ijk.min() < -KEY_OFFSET or ijk.max() >= KEY_OFFSET):
        bad = int(((ijk < -KEY_OFFSET) | (ijk >= KEY_OFFSET)).any(axis=1).sum())
        raise ValueError(
            f"{bad} points lie outside the voxel key range ±{KEY_OFFSET} voxels per axis"
        )
    u = ijk + KEY_OFFSET
    return (u[:, 0] << (2 * KEY_BITS)) | (u[:, 1] << KEY_BITS) | u[:, 2]


def unpack_keys(keys: npt.NDArray[np.int64]) -> npt.NDArray[np.int64]:
    """Inverse of :func:`pack_keys`: ``(N,)`` → ``(N, 3)``."""
    k = np.asarray(keys, dtype=np.int64)
    return (
        np.stack([(k >> (2 * KEY_BITS)) & KEY_MASK, (k >> KEY_BITS) & KEY_MASK, k & KEY_MASK], 1)
        - KEY_OFFSET
    )


def voxel_keys(points: npt.ArrayLike, voxel_size_m: float) -> npt.NDArray[np.int64]:
    """Keys ``(N,)`` of the voxels containing ``points (N, 3)`` (metres)."""
    ijk = np.floor(np.asarray(points, dtype=np.float64) / voxel_size_m)
    lim = float(KEY_OFFSET)
    if ijk.size and (ijk.min() < -lim or ijk.max() >= lim):
        bad = int(((ijk < -lim) | (ijk >= lim)).any(axis=1).sum())
        raise ValueError(
            f"{bad} points lie outside the voxel key range ±{KEY_OFFSET * voxel_size_m:.0f} m per axis"
        )
    return pack_keys(ijk.astype(np.int64))


class MapSummary(NamedTuple):
    """What :meth:`VoxelMap.query_summary` reads of ``M`` voxels, as in :class:`MapView`:
    ``labels (M,)`` int32, ``belief``, ``ignorance``, ``conflict`` ``(M,)`` float32 and
    ``n_obs (M,)`` int32."""

    labels: npt.NDArray[np.int32]
    belief: npt.NDArray[np.float32]
    ignorance: npt.NDArray[np.float32]
    conflict: npt.NDArray[np.float32]
    n_obs: npt.NDArray[np.int32]


@dataclass(frozen=True)
class MapView:
    """Decoded voxels, ordered by key (M voxels, K classes).

    Attributes:
        keys: packed voxel keys ``(M,)`` int64.
        centers: voxel centres ``(M, 3)`` float64, metres.
        labels: argmax class ``(M,)`` int32.
        probs: expected class probabilities ``(M, K)``.
        masses: singleton masses ``(M, K)``.
        belief: mass of the label ``(M,)``.
        ignorance: ignorance ``u = m(Θ)`` ``(M,)`` (NaN where the rule has none); ``uncertainty``
            is its deprecated old name.
        conflict: mean conflict per fusion ``(M,)`` (NaN where the rule has none).
        total_conflict: ``1 − Π(1 − C_i)`` ``(M,)``.
        n_obs: fused observations ``(M,)`` int32.
        colors: mean colour ``(M, 3)`` uint8 or None.
        mean_alpha: mean trust of the fused pixels ``(M,)`` or None.
        mean_source_conflict: mean conflict between the networks of an ensemble over the fused
            pixels ``(M,)`` or None (tracked with ``track_source_conflict``).
        confidence: the calibrated probability that the label is right ``(M,)``
            (:mod:`evmap.mapping.confidence`); without a calibration
            :func:`uncalibrated_confidence` (``ᾱ·(1 − K̄)·belief``).
        class_names: the map's K class names.
    """

    keys: npt.NDArray[np.int64]
    centers: npt.NDArray[np.float64]
    labels: npt.NDArray[np.int32]
    probs: npt.NDArray[np.float32]
    masses: npt.NDArray[np.float32]
    belief: npt.NDArray[np.float32]
    ignorance: npt.NDArray[np.float32]
    conflict: npt.NDArray[np.float32]
    total_conflict: npt.NDArray[np.float32]
    n_obs: npt.NDArray[np.int32]
    colors: npt.NDArray[np.uint8] | None
    mean_alpha: npt.NDArray[np.float32] | None
    mean_source_conflict: npt.NDArray[np.float32] | None = None
    confidence: npt.NDArray[np.float32] | None = None
    class_names: tuple[str, ...] | None = None

    @property
    def uncertainty(self) -> npt.NDArray[np.float32]:
        """Deprecated name of :attr:`ignorance` (kept for one release)."""
        import warnings

        warnings.warn(
            "MapView.uncertainty is now MapView.ignorance", DeprecationWarning, stacklevel=2
        )
        return self.ignorance

    def __len__(self) -> int:
        return len(self.keys)


@dataclass(frozen=True)
class IntegrateStats:
    """What one ``integrate`` call did."""

    n_points: int
    n_voxels: int
    n_new_voxels: int


class VoxelMap:
    """Sparse voxel map fusing per-point BPAs with one of the rules of :mod:`evmap.mapping.fusion`.

    Args:
        voxel_size_m: voxel edge length in metres.
        num_classes: K.
        fusion: ``dempster`` (default), ``cautious``, ``cumulative``, ``bayes``, ``vote`` or
            ``recursive`` (:mod:`evmap.mapping.fusion`).
        policy: ``frame_mean`` (average the BPAs of one frame's points in a voxel into one source)
            or ``per_point`` (every point is a source).
        class_names: K names (default ``class_0 …``).
        track_colors: keep a running mean colour per voxel (+3 bytes/voxel).
        track_alpha: keep the sum of per-point trust α per voxel (+4 bytes/voxel).
        track_source_conflict: keep the sum of the per-point conflict between an ensemble's
            networks per voxel (+4 bytes/voxel; :mod:`evmap.perception.sources`).
        labelled_by: which network labelled the map (one line, e.g. ``ade20k
            deeplabv3_mnv2_ade20k_int8.tflite``); saved with it and written in the PLY header.
        calibration: a :class:`~evmap.mapping.confidence.MapCalibration` that decodes each
            voxel's ``confidence`` (None: :func:`uncalibrated_confidence`); saved with the map.
    """

    def __init__(
        self,
        voxel_size_m: float,
        num_classes: int,
        fusion: str = "dempster",
        policy: str = "frame_mean",
        class_names: tuple[str, ...] | list[str] | None = None,
        track_colors: bool = False,
        track_alpha: bool = False,
        labelled_by: str | None = None,
        track_source_conflict: bool = False,
        calibration=None,
    ) -> None:
        from . import fusion as fusion_rules

        if not (np.isfinite(voxel_size_m) and voxel_size_m > 0):
            raise ValueError(f"voxel_size_m must be a positive number, got {voxel_size_m}")
        if num_classes < 1:
            raise ValueError(f"num_classes must be >= 1, got {num_classes}")
        fusion_rules.check_rule(fusion)
        if policy not in POLICIES:
            raise ValueError(f"unknown policy {policy!r}, expected one of {POLICIES}")
        if fusion == "recursive" and policy != "frame_mean":
            raise ValueError("the recursive rule updates once per frame: use policy frame_mean")
        if fusion == "cautious" and policy != "frame_mean":
            raise ValueError("the cautious rule fuses one source per frame and voxel: use policy frame_mean")
        names = (
            tuple(class_names)
            if class_names is not None
            else tuple(f"class_{k}" for k in range(num_classes))
        )
        if len(names) != num_classes:
            raise ValueError(f"{len(names)} class names for {num_classes} classes")
        self.voxel_size_m, self.num_classes = float(voxel_size_m), int(num_classes)
        self.fusion, self.policy, self.class_names = fusion, policy, names
        self.track_colors, self.track_alpha = bool(track_colors), bool(track_alpha)
        self.labelled_by = " ".join(str(labelled_by).split()) if labelled_by else None
        self._dim = fusion_rules.state_dim(fusion, num_classes)
        self._size = 0
        self._state = np.zeros((0, self._dim), np.float32)
        self._n_obs = np.zeros(0, np.int32)
        self._color = np.zeros((0, 3), np.uint8) if track_colors else None
        self._alpha_sum = np.zeros(0, np.float32) if track_alpha else None
        self._conflict_sum = np.zeros(0, np.float32) if track_source_conflict else None
        self._sorted_keys = np.zeros(0, np.int64)
        self._sorted_slots = np.zeros(0, np.int32)
        self.n_integrations = 0
        self._grouper = FrameGrouper()
        self.calibration = None
        self.set_calibration(calibration)
        self.references: dict = {}
        """What the run read off the whole recording before fusing (JSON-able; e.g. the geometry
        source's ``geometry_levels``), saved with the map so another run can be handed it."""

    def set_calibration(self, calibration) -> None:
        """Decode ``confidence`` with ``calibration`` from now on (None: :func:`uncalibrated_confidence`).

        Raises:
            CalibrationError: it was fitted for other classes, or reads a quantity this map does
                not track (``mean_alpha``, ``source_conflict``).
        """
        if calibration is not None:
            calibration.check_classes(self.class_names)
            tracked = {"mean_alpha": self._alpha_sum is not None, "source_conflict": self._conflict_sum is not None}
            missing = [f for f in calibration.features if not tracked.get(f, True)]
            if missing:
                from .confidence import CalibrationError

                raise CalibrationError(f"the calibration reads {', '.join(missing)}, which this map does not track")
        self.calibration = calibration

    # Public interface ---------------------------------------------------------------------

    def __len__(self) -> int:
        return self._size

    @property
    def nbytes(self) -> int:
        """Bytes held by the map's used storage."""
        per_slot = [self._state, self._n_obs, self._color, self._alpha_sum, self._conflict_sum]
        used = sum(a[: self._size].nbytes for a in per_slot if a is not None)
        return used + self._sorted_keys.nbytes + self._sorted_slots.nbytes

    @property
    def allocated_bytes(self) -> int:
        """Bytes allocated (including spare capacity)."""
        arrays = [
            self._state,
            self._n_obs,
            self._sorted_keys,
            self._sorted_slots,
            self._color,
            self._alpha_sum,
            self._conflict_sum,
        ]
        return sum(a.nbytes for a in arrays if a is not None)

    def integrate(
        self,
        points_world: npt.ArrayLike,
        bpa: npt.ArrayLike,
        alpha: npt.ArrayLike | None = None,
        colors: npt.ArrayLike | None = None,
        rows: npt.ArrayLike | None = None,
        source_conflict: npt.ArrayLike | None = None,
    ) -> IntegrateStats:
        """Fuse one frame's observations.

        Args:
            points_world: ``(N, 3)`` world points, metres.
            bpa: ``(N, K+1)`` discounted BPAs of those points — or, with ``rows``, a table
                ``(C, K+1)`` of which point ``i`` takes row ``rows[i]`` (one BPA per network cell:
                the same map as ``bpa[rows]``, without gathering it).
            alpha: optional trust ``(N,)`` in ``[0, 1]`` (recorded when ``track_alpha``).
            colors: optional ``(N, 3)`` uint8 (recorded when ``track_colors``).
            rows: optional ``(N,)`` integer rows of ``bpa``, each in ``[0, C)``.
            source_conflict: optional ``(N,)`` conflict in ``[0, 1]`` between the networks of an
                ensemble at each point (recorded when ``track_source_conflict``).

        Raises:
            ValueError: wrong shapes, NaN/inf, masses outside ``[0, 1]`` or not summing to 1 (with
                ``rows`` and the ``frame_mean`` policy: in a table row some point takes; rows no
                point takes are not read), points outside the key range. Nothing is fused when it
                raises.
        """
        p, m, a, c, r = self._check_inputs(points_world, bpa, alpha, colors, rows)
        sc = None
        if source_conflict is not None and self._conflict_sum is not None:
            sc = np.asarray(source_conflict, np.float32).reshape(-1)
            if sc.shape != (len(p),) or not np.isfinite(sc).all() or (sc.size and (sc.min() < 0 or sc.max() > 1)):
                raise ValueError(f"source_conflict must be (N,) = ({len(p)},) finite values in [0, 1]")
        n = len(p)
        if n == 0:
            self.n_integrations += 1
            return IntegrateStats(0, 0, 0)
        # Group the frame's points by voxel (frame-local hash, compiled); groups come in key order
        frame_mean = self.policy == "frame_mean"
        if not frame_mean:  # else validated by the kernel while it sums (a table: the rows taken)
            check_bpa_rows(m)
        blocks = [m] if frame_mean else [self._encode(m)]
        if self._color is not None and c is not None:
            blocks.append(c)
        recursive = self.fusion == "recursive"
        # one block of per-point scalars summed per voxel: the networks' conflict, then α (the
        # recursive rule reads α from its last column)
        scalars = [v for v in (sc, a if (self._alpha_sum is not None or recursive) else None) if v is not None]
        if scalars:
            blocks.append(np.stack(scalars, 1).astype(np.float32))
        uniq, sums, counts = self._grouper.group(
            p, self.voxel_size_m, blocks, check_first=frame_mean,
            mean_first=frame_mean, rows=r,
        )  # fmt: skip
        first = self._size
        slots, n_new = self._lookup_or_insert(uniq)
        old_n = self._n_obs[slots].astype(np.float64) if self._color is not None else None
        if recursive:  # order-dependent: the voxels' current BPAs are updated in place
            alpha_sum = sums[-1][:, -1] if a is not None else None
            self._update_recursive(slots, first, n_new, sums[0], alpha_sum, counts)
        else:
            # Encode per voxel (frame_mean: one source = the mean BPA) or sum per-point encodings
            if frame_mean:
                inc = self._encode(sums[0])
                obs = np.ones(len(uniq), np.int32)
            else:
                inc = np.asarray(sums[0], np.float32)
                obs = counts.astype(np.int32)
            if fusion.max_columns(self.fusion, self.num_classes) is not None:
                fusion.combine_into(self.fusion, self.num_classes, self._state, slots, inc)
                self._n_obs[slots] += obs
            elif HAVE_NUMBA:  # capacity: slots < self._size <= allocated rows (_reserve)
                _invariant(_scatter_add(self._state, self._n_obs, slots, inc, obs),
                           "every slot lies inside the map's storage")  # fmt: skip
            else:
                self._state[slots] += inc
                self._n_obs[slots] += obs
        extra = iter(sums[1:])
        if self._color is not None and c is not None:
            mean_c = next(extra) / counts[:, None]
            w = counts if self.policy == "per_point" else np.ones(len(uniq))
            blended = (
                self._color[slots] + (mean_c - self._color[slots]) * (w / (old_n + w))[:, None]
            )
            self._color[slots] = np.clip(np.round(blended), 0, 255).astype(np.uint8)
        summed = next(extra) if scalars else None
        if sc is not None:
            csum = summed[:, 0]
            self._conflict_sum[slots] += (csum if self.policy == "per_point" else csum / counts).astype(np.float32)
        if self._alpha_sum is not None and a is not None:
            asum = summed[:, -1]
            self._alpha_sum[slots] += (
                asum if self.policy == "per_point" else asum / counts
            ).astype(np.float32)
        self.n_integrations += 1
        return IntegrateStats(n, len(uniq), n_new)

    def _update_recursive(self, slots, first, n_new, mean_bpa, alpha_sum, counts) -> None:
        """§3.5: ``m ← α·m + (1 − α)·(m ⊕ o)`` per voxel, with ``o`` the frame's mean BPA there and
        ``α`` the mean trust of its pixels (0 without α: plain sequential Dempster). New voxels
        start vacuous. The last state column sums ``log(1 − C)`` of the Dempster steps."""
        k = self.num_classes
        self._state[first : first + n_new] = 0.0
        self._state[first : first + n_new, k] = 1.0  # vacuous
        m = self._state[slots, : k + 1].astype(np.float64)
        fused, conflict = ds.dempster_combine(m, np.asarray(mean_bpa, np.float64))
        alpha = np.zeros(len(slots)) if alpha_sum is None else np.clip(alpha_sum / counts, 0.0, 1.0)
        new = alpha[:, None] * m + (1 - alpha[:, None]) * fused
        self._state[slots, : k + 1] = new.astype(np.float32)
        # the first observation of a voxel meets the vacuous state: no conflict, no fusion counted
        had = self._n_obs[slots] > 0
        self._state[slots, k + 1] += np.where(
            had, np.log1p(-np.minimum(conflict, 1 - 1e-7)), 0.0
        ).astype(np.float32)
        self._n_obs[slots] += 1

    def decode(self) -> MapView:
        """All voxels, decoded, ordered by key."""
        return self._view(self._sorted_slots, self._sorted_keys)

    def query(self, points: npt.ArrayLike) -> tuple[npt.NDArray[np.bool_], MapView]:
        """The voxels under ``points (N, 3)``.

        Returns:
            ``(found (N,), view)`` where ``view`` has one row per *found* point, in input order.
        """
        return self.query_keys(
            voxel_keys(np.asarray(points, dtype=np.float64).reshape(-1, 3), self.voxel_size_m)
        )

    def query_keys(self, keys: npt.NDArray[np.int64]) -> tuple[npt.NDArray[np.bool_], MapView]:
        """Like :meth:`query` for packed voxel keys ``(N,)``."""
        keys = np.asarray(keys, dtype=np.int64)
        pos, found = self._find(keys)
        return found, self._view(self._sorted_slots[pos[found]], keys[found])

    def query_summary(
        self, keys: npt.NDArray[np.int64]
    ) -> tuple[npt.NDArray[np.bool_], MapSummary]:
        """Like :meth:`query_keys`, but only each found voxel's label, its mass, the ignorance,
        the mean conflict and the observation count (what map-aware trust reads of the map;
        compiled for Dempster maps, a fraction of the full decode's time)."""
        keys = np.asarray(keys, dtype=np.int64)
        pos, found = self._find(keys)
        slots = self._sorted_slots[pos[found]]
        if self.fusion == "dempster" and HAVE_NUMBA:
            labels, belief, ignorance, conflict = dempster_summary(self._state, self._n_obs, slots)
            return found, MapSummary(labels, belief, ignorance, conflict, self._n_obs[slots])
        v = self._view(slots, keys[found])
        return found, MapSummary(v.labels, v.belief, v.ignorance, v.conflict, v.n_obs)

    def merge(self, other: VoxelMap) -> None:
        """Add ``other``'s voxels into this map (exact: additive states are summed).

        Raises:
            ValueError: the maps differ in their settings, or the rule is ``recursive`` (its
                result depends on the order of the observations, so it has no merge).
        """
        if self.fusion == "recursive":
            raise ValueError(
                "recursive maps depend on the order of observations and cannot be merged"
            )
        same = (other.voxel_size_m, other.num_classes, other.fusion, other.policy) == (
            self.voxel_size_m, self.num_classes, self.fusion, self.policy
        )  # fmt: skip
        if not same:
            raise ValueError(
                "maps differ in voxel size, classes, fusion rule or policy; cannot merge"
            )
        if other.class_names != self.class_names:  # same K, other meaning: summing would mix them
            raise ValueError(
                f"maps differ in their class names ({', '.join(other.class_names[:3])}, … vs "
                f"{', '.join(self.class_names[:3])}, …); cannot merge"
            )
        keys, slots_o = other._sorted_keys, other._sorted_slots
        if not len(keys):
            return
        slots, _ = self._lookup_or_insert(keys)
        fusion.combine_into(self.fusion, self.num_classes, self._state, slots, other._state[slots_o])
        n_self = self._n_obs[slots].astype(np.float64)
        n_other = other._n_obs[slots_o].astype(np.float64)
        self._n_obs[slots] += other._n_obs[slots_o]
        if self._color is not None and other._color is not None:
            w = n_other / np.maximum(n_self + n_other, 1)
            blended = (
                self._color[slots]
                + (other._color[slots_o].astype(np.float64) - self._color[slots]) * w[:, None]
            )
            self._color[slots] = np.clip(np.round(blended), 0, 255).astype(np.uint8)
        if self._alpha_sum is not None and other._alpha_sum is not None:
            self._alpha_sum[slots] += other._alpha_sum[slots_o]
        if self._conflict_sum is not None and other._conflict_sum is not None:
            self._conflict_sum[slots] += other._conflict_sum[slots_o]
        self.n_integrations += other.n_integrations

    def copy(self) -> VoxelMap:
        """An independent copy."""
        return VoxelMap.from_arrays(self.to_arrays())

    # Persistence ----------------------------------------------------------------------------

    def to_arrays(self) -> dict[str, np.ndarray]:
        """The raw map as plain arrays (voxels in key order)."""
        s = self._sorted_slots
        arrays = {
            "format": np.array("evmap-voxel-map"),
            "format_version": np.array(FORMAT_VERSION),
            "voxel_size_m": np.array(self.voxel_size_m),
            "class_names": np.array(self.class_names, dtype=str),
            "fusion": np.array(self.fusion),
            "policy": np.array(self.policy),
            "n_integrations": np.array(self.n_integrations),
            "keys": self._sorted_keys.copy(),
            "state": self._state[s],
            "n_obs": self._n_obs[s],
        }
        if self._color is not None:
            arrays["color"] = self._color[s]
        if self._alpha_sum is not None:
            arrays["alpha_sum"] = self._alpha_sum[s]
        if self._conflict_sum is not None:
            arrays["source_conflict_sum"] = self._conflict_sum[s]
        if self.labelled_by:
            arrays["labelled_by"] = np.array(self.labelled_by)
        if self.calibration is not None:
            arrays["calibration"] = np.array(self.calibration.to_json())
        if self.references:
            arrays["references"] = np.array(json.dumps(self.references, sort_keys=True))
        return arrays

    def save(self, path: str | Path) -> None:
        """Save as a checksummed, versioned ``.npz`` (no pickles), atomically."""
        save_npz(path, self.to_arrays())

    @classmethod
    def load(cls, path: str | Path) -> VoxelMap:
        """Load a map saved by :meth:`save` (``MapFileError`` if corrupt or of another version), or
        a tiled map (its folder or ``index.json``; see :mod:`evmap.mapping.tiles`) as one map."""
        from .tiles import is_tiled, load_tiled

        if is_tiled(path):
            return load_tiled(path)
        z = load_npz(path)
        return cls.from_arrays(z, str(path))

    @classmethod
    def from_arrays(cls, z: dict[str, np.ndarray], where: str = "map") -> VoxelMap:
        """Rebuild a map from :meth:`to_arrays` output."""
        try:
            if str(z["format"]) != "evmap-voxel-map":
                raise MapFileError(f"{where}: not an evmap voxel map (format {str(z['format'])!r})")
            version = int(z["format_version"])
            if version != FORMAT_VERSION:
                raise MapFileError(
                    f"{where}: map format version {version}, this evmap reads {FORMAT_VERSION}"
                )
            names = tuple(str(n) for n in z["class_names"])
            vm = cls(float(z["voxel_size_m"]), len(names), str(z["fusion"]), str(z["policy"]), names,
                     "color" in z, "alpha_sum" in z,
                     str(z["labelled_by"]) if "labelled_by" in z else None,
                     "source_conflict_sum" in z)  # fmt: skip
            keys, state, n_obs = (
                z["keys"].astype(np.int64),
                z["state"].astype(np.float32),
                z["n_obs"].astype(np.int32),
            )
        except KeyError as exc:
            raise MapFileError(f"{where}: missing entry {exc}") from None
        except ValueError as exc:
            if isinstance(exc, MapFileError):
                raise
            raise MapFileError(f"{where}: bad map header ({exc})") from None
        m = len(keys)
        if (
            state.shape != (m, vm._dim)
            or n_obs.shape != (m,)
            or (m > 1 and not (np.diff(keys) > 0).all())
        ):
            raise MapFileError(f"{where}: inconsistent map arrays")
        vm._sorted_keys = keys
        vm._sorted_slots = np.arange(m, dtype=np.int32)
        vm._state, vm._n_obs, vm._size = state, n_obs, m
        if vm._color is not None:
            vm._color = z["color"].astype(np.uint8)
        if vm._alpha_sum is not None:
            vm._alpha_sum = z["alpha_sum"].astype(np.float32)
        if vm._conflict_sum is not None:
            vm._conflict_sum = z["source_conflict_sum"].astype(np.float32)
        vm.n_integrations = int(z["n_integrations"])
        if "references" in z:
            try:
                refs = json.loads(str(z["references"]))
            except ValueError:
                raise MapFileError(f"{where}: corrupt references (not JSON)") from None
            if not isinstance(refs, dict):
                raise MapFileError(f"{where}: references must be a mapping")
            vm.references = refs
        if "calibration" in z:
            from .confidence import CalibrationError, MapCalibration

            try:
                vm.set_calibration(MapCalibration.from_json(str(z["calibration"]), f"{where}: calibration"))
            except CalibrationError as exc:
                raise MapFileError(str(exc)) from None
        return vm

    def to_ply(
        self, path: str | Path, with_probs: bool = False, palette: np.ndarray | None = None
    ) -> int:
        """Write voxel centres with ``red green blue label belief ignorance conflict n_obs
        confidence`` (and ``mean_alpha`` when α is tracked).

        Colour is the tracked mean colour, else the class colour from ``palette (K, 3) uint8``
        (default :func:`palette_for` the class names). ``with_probs`` adds ``prob_0 … prob_{K−1}``. The header
        says what the file holds: ``comment evmap …`` lines with the class names (index order),
        voxel size, fusion rule and policy, and the units (x, y, z in metres at voxel centres;
        belief, ignorance, conflict, mean α in [0, 1]).

        Returns:
            the number of voxels written.
        """
        fields, comments = self.ply_fields(with_probs, palette)
        write_ply(path, fields, comments)
        return len(next(iter(fields.values())))

    def ply_fields(
        self, with_probs: bool = False, palette: np.ndarray | None = None
    ) -> tuple[dict[str, np.ndarray], list[str]]:
        """The ``(fields, header comments)`` :meth:`to_ply` writes."""
        v = self.decode()
        if v.colors is not None:
            rgb = v.colors
        else:
            pal = (
                palette_for(self.class_names) if palette is None else np.asarray(palette, np.uint8)
            )
            rgb = pal[v.labels] if len(v) else np.zeros((0, 3), np.uint8)
        fields: dict[str, np.ndarray] = {
            "x": v.centers[:, 0].astype(np.float32),
            "y": v.centers[:, 1].astype(np.float32),
            "z": v.centers[:, 2].astype(np.float32),
            "red": rgb[:, 0], "green": rgb[:, 1], "blue": rgb[:, 2],
            "label": v.labels.astype(np.int32),
            "belief": v.belief, "ignorance": v.ignorance, "conflict": v.conflict,
            "n_obs": v.n_obs.astype(np.int32), "confidence": np.asarray(v.confidence, np.float32),
        }  # fmt: skip
        if v.mean_alpha is not None:
            fields["mean_alpha"] = np.asarray(v.mean_alpha, np.float32)
        if v.mean_source_conflict is not None:
            fields["source_conflict"] = np.asarray(v.mean_source_conflict, np.float32)
        if with_probs:
            for k in range(self.num_classes):
                fields[f"prob_{k}"] = v.probs[:, k]
        comments = [
            "evmap fused evidential voxel map",
            classes_comment(self.class_names),
            f"evmap voxel_size_m {self.voxel_size_m:g}",
            f"evmap fusion {self.fusion} policy {self.policy}",
            *([f"evmap labelled_by {self.labelled_by}"] if self.labelled_by else []),
            "evmap units x y z metres (voxel centres); belief ignorance conflict confidence mean_alpha"
            + (" source_conflict" if v.mean_source_conflict is not None else "") + " in [0, 1]; "
            "label = class index; n_obs = fused observations",
            "evmap confidence " + ("calibrated P(label right), " + _fitted_on(self.calibration)
                                   if self.calibration is not None else f"= {UNCALIBRATED} (no calibration)"),
        ]
        return fields, comments

    # Private interface ------------------------------------------------------------------------

    def _check_inputs(self, points, bpa, alpha, colors, rows=None):
        p = np.asarray(points)
        m = np.asarray(bpa, dtype=np.float32)
        k = self.num_classes
        if p.ndim != 2 or p.shape[1] != 3:
            raise ValueError(f"points must be (N, 3), got {p.shape}")
        r = None
        if rows is not None:
            r = np.asarray(rows)
            if m.ndim != 2 or m.shape[1] != k + 1:
                raise ValueError(f"a bpa table must be (C, K+1) = (C, {k + 1}), got {m.shape}")
            if r.shape != (len(p),) or not np.issubdtype(r.dtype, np.integer):
                raise ValueError(
                    f"rows must be (N,) = ({len(p)},) integers, got {r.shape} {r.dtype}"
                )
            if r.size and (r.min() < 0 or r.max() >= len(m)):
                raise ValueError(f"rows must lie in [0, {len(m)}) (the bpa table's rows)")
            r = r.astype(np.int64, copy=False)
        elif m.shape != (len(p), k + 1):
            raise ValueError(f"bpa must be (N, K+1) = ({len(p)}, {k + 1}), got {m.shape}")
        # Finiteness, key range and the BPA rows are checked by the grouping kernel in one pass.
        a = None
        if alpha is not None:
            a = np.asarray(alpha, dtype=np.float32).reshape(-1)
            if (
                a.shape != (len(p),)
                or not np.isfinite(a).all()
                or (a.size and (a.min() < 0 or a.max() > 1))
            ):
                raise ValueError(f"alpha must be (N,) = ({len(p)},) finite values in [0, 1]")
        c = None
        if colors is not None:
            c = np.asarray(colors)
            if c.shape != (len(p), 3):
                raise ValueError(f"colors must be (N, 3) = ({len(p)}, 3), got {c.shape}")
        return p, m, a, c, r

    def _encode(self, m: np.ndarray) -> np.ndarray:
        """Additive increments of BPAs ``m (G, K+1)`` under the map's rule."""
        if self.fusion == "cautious":
            return fusion.cautious_increments(dempster_encode(m))
        return dempster_encode(m) if self.fusion == "dempster" else fusion.encode(self.fusion, m)

    def _find(self, keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Insertion positions of ``keys`` in the sorted index and whether each key is present
        (where present, the position is the key's own)."""
        pos = np.searchsorted(self._sorted_keys, keys)
        if not self._size:
            return pos, np.zeros(len(keys), bool)
        return pos, self._sorted_keys[np.minimum(pos, self._size - 1)] == keys

    def _lookup_or_insert(self, uniq: np.ndarray) -> tuple[np.ndarray, int]:
        """Slots of the sorted unique keys ``uniq``; new keys get new slots."""
        if HAVE_NUMBA:  # one compiled merge walk, one pass to insert the new keys
            pos = np.empty(len(uniq), np.int64)
            found = np.empty(len(uniq), np.bool_)
            n_new = _sorted_lookup(self._sorted_keys, self._size, uniq, pos, found)
            _invariant(n_new >= 0, "keys looked up in the sorted index are strictly increasing")
            if not n_new:
                return self._sorted_slots[pos], 0
            first = self._size
            self._reserve(first + n_new)
            slots = np.empty(len(uniq), np.int32)
            out_keys = np.empty(first + n_new, np.int64)
            out_slots = np.empty(first + n_new, np.int32)
            # capacity: the new index holds the old size plus one entry per absent key
            ok = _sorted_insert(self._sorted_keys, self._sorted_slots, first, uniq, pos, found,
                                slots, first, out_keys, out_slots)  # fmt: skip
            _invariant(ok, "the merged index holds exactly the old keys plus the new ones")
            self._sorted_keys, self._sorted_slots = out_keys, out_slots
            self._size += n_new
            return slots, n_new
        pos, exists = self._find(uniq)
        slots = np.empty(len(uniq), np.int32)
        slots[exists] = self._sorted_slots[pos[exists]]
        new = ~exists
        n_new = int(new.sum())
        if n_new:
            first = self._size
            self._reserve(first + n_new)
            new_slots = np.arange(first, first + n_new, dtype=np.int32)
            slots[new] = new_slots
            self._sorted_keys = np.insert(self._sorted_keys, pos[new], uniq[new])
            self._sorted_slots = np.insert(self._sorted_slots, pos[new], new_slots)
            self._size += n_new
        return slots, n_new

    def _reserve(self, n: int) -> None:
        cap = len(self._n_obs)
        if n <= cap:
            return
        new_cap = max(n, int(cap * 1.5) + 1024)

        def grow(a: np.ndarray | None) -> np.ndarray | None:
            if a is None:
                return None
            out = np.zeros((new_cap,) + a.shape[1:], a.dtype)
            out[: self._size] = a[: self._size]
            return out

        self._state, self._n_obs = grow(self._state), grow(self._n_obs)
        self._color, self._alpha_sum = grow(self._color), grow(self._alpha_sum)
        self._conflict_sum = grow(self._conflict_sum)

    def _view(self, slots: np.ndarray, keys: np.ndarray) -> MapView:
        d = fusion.decode(self.fusion, self._state[slots], self._n_obs[slots])
        centers = (unpack_keys(keys) + 0.5) * self.voxel_size_m
        n_obs = self._n_obs[slots].copy()
        colors = self._color[slots].copy() if self._color is not None else None
        mean_alpha = None
        if self._alpha_sum is not None:
            mean_alpha = (self._alpha_sum[slots] / np.maximum(n_obs, 1)).astype(np.float32)
        mean_sc = None
        if self._conflict_sum is not None:
            mean_sc = (self._conflict_sum[slots] / np.maximum(n_obs, 1)).astype(np.float32)
        view = MapView(keys.copy(), centers, d.labels, d.probs, d.masses, d.belief, d.ignorance,
                       d.conflict, d.total_conflict, n_obs, colors, mean_alpha, mean_sc,
                       None, self.class_names)  # fmt: skip
        import dataclasses

        conf = (uncalibrated_confidence(d.belief, d.conflict, mean_alpha) if self.calibration is None
                else self.calibration.confidence(view))  # fmt: skip
        return dataclasses.replace(view, confidence=conf)


def uncalibrated_confidence(belief: np.ndarray, conflict: np.ndarray,
                            mean_alpha: np.ndarray | None) -> npt.NDArray[np.float32]:  # fmt: skip
    """A map's confidence without a calibration ``(M,)``: the label's mass after the voxel's mean
    conflict per fusion ``K̄`` is moved to Θ (Yager's rule at decode: ``m'_k = (1 − K̄)·m_k``) and
    Shafer's discount by the mean trust ``ᾱ`` of the views that made it (``m''_k = ᾱ·m'_k``):
    ``ᾱ·(1 − K̄)·belief`` (``ᾱ = 1`` where α is not tracked, ``K̄ = 0`` where the rule has none)."""
    c = np.asarray(belief, np.float32) * (1 - np.nan_to_num(np.asarray(conflict, np.float32), nan=0.0))
    if mean_alpha is not None:
        c = c * np.clip(np.asarray(mean_alpha, np.float32), 0, 1)
    return c.astype(np.float32)


def _fitted_on(cal) -> str:
    """One line: what a calibration was fitted on (its ``fitted_with`` record)."""
    w = cal.fitted_with
    what = " ".join(str(w[k]) for k in ("segmenter", "sequence", "frames") if k in w)
    return f"fitted on {what}" if what else "fitted"


#: Colours of known class sets, by class name: indoor rooms (distinct hues, floor and wall muted so
#: objects stand out), driving (Cityscapes / SemanticKITTI conventions) and PASCAL VOC (its own map).
NAMED_COLOURS: dict[str, tuple[int, int, int]] = {
    # indoor
    "floor": (166, 118, 29), "wall": (178, 178, 200), "ceiling": (240, 228, 170), "table": (214, 39, 40),
    "chair": (31, 119, 180), "object": (44, 160, 44), "sofa": (148, 103, 189), "bed": (140, 86, 75),
    "cabinet": (227, 119, 194), "window": (23, 190, 207), "door": (188, 189, 34),
    # driving (Cityscapes / SemanticKITTI)
    "road": (128, 64, 128), "sidewalk": (244, 35, 232), "building": (70, 70, 70), "car": (0, 0, 142),
    "vegetation": (107, 142, 35), "trunk": (135, 60, 0), "terrain": (152, 251, 152), "pole": (153, 153, 153),
    "person": (220, 20, 60), "bicycle": (119, 11, 32), "motorcycle": (0, 0, 230), "truck": (0, 0, 70),
    "fence": (190, 153, 153), "traffic-sign": (220, 220, 0), "traffic sign": (220, 220, 0),
    "traffic light": (250, 170, 30), "sky": (70, 130, 180), "rider": (255, 0, 0),
    "bus": (0, 60, 100), "train": (0, 80, 100), "parking": (250, 170, 160), "other-ground": (81, 0, 81),
    "other-vehicle": (0, 0, 110), "bicyclist": (255, 40, 200), "motorcyclist": (150, 30, 90),
}  # fmt: skip
VOC_NAMES = ("background", "aeroplane", "bicycle", "bird", "boat", "bottle", "bus", "car", "cat", "chair",
             "cow", "diningtable", "dog", "horse", "motorbike", "person", "pottedplant", "sheep", "sofa",
             "train", "tvmonitor")  # fmt: skip


#: The ADE20K presets' classes (:mod:`evmap.perception.presets`): 0 = every ADE20K class not
#: listed, then ADE20K's 31 most frequent classes in ADE20K's order.
ADE20K_NAMES = (
    "other", "wall", "building", "sky", "floor", "tree", "ceiling", "road", "bed", "windowpane",
    "grass", "cabinet", "sidewalk", "person", "earth", "door", "table", "mountain", "plant",
    "curtain", "chair", "car", "water", "painting", "sofa", "shelf", "house", "sea", "mirror",
    "rug", "field", "armchair",
)  # fmt: skip
#: ADE20K's colours (the SceneParsing / MMSegmentation palette) for classes 1–31; black for other.
ADE20K_PALETTE = np.array(
    [[0, 0, 0], [120, 120, 120], [180, 120, 120], [6, 230, 230], [80, 50, 50], [4, 200, 3],
     [120, 120, 80], [140, 140, 140], [204, 5, 255], [230, 230, 230], [4, 250, 7], [224, 5, 255],
     [235, 255, 7], [150, 5, 61], [120, 120, 70], [8, 255, 51], [255, 6, 82], [143, 255, 140],
     [204, 255, 4], [255, 51, 7], [204, 70, 3], [0, 102, 200], [61, 230, 250], [255, 6, 51],
     [11, 102, 255], [255, 7, 71], [255, 9, 224], [9, 7, 230], [220, 220, 220], [255, 9, 92],
     [112, 9, 255], [8, 255, 214]], dtype=np.uint8)  # fmt: skip


def voc_palette(n: int = 21) -> npt.NDArray[np.uint8]:
    """PASCAL VOC's colour map (the bit-interleaving of the class index)."""
    out = np.zeros((n, 3), np.uint8)
    for i in range(n):
        c, r, g, b = i, 0, 0, 0
        for j in range(8):
            r |= ((c >> 0) & 1) << (7 - j)
            g |= ((c >> 1) & 1) << (7 - j)
            b |= ((c >> 2) & 1) << (7 - j)
            c >>= 3
        out[i] = (r, g, b)
    return out


def palette_for(class_names: tuple[str, ...] | list[str]) -> npt.NDArray[np.uint8]:
    """Colours ``(K, 3)`` uint8 for a class set: VOC's map for the VOC classes, ADE20K's for the
    ADE20K preset's classes, the named colours
    of :data:`NAMED_COLOURS` where known (indoor, driving), :func:`class_palette` for the rest."""
    names = tuple(class_names)
    if names == VOC_NAMES:
        return voc_palette(len(names))
    if names == ADE20K_NAMES:
        return ADE20K_PALETTE.copy()
    fallback = class_palette(len(names))
    return np.array(
        [NAMED_COLOURS.get(n.lower(), tuple(fallback[i])) for i, n in enumerate(names)], np.uint8
    )


def class_palette(n: int) -> npt.NDArray[np.uint8]:
    """A fixed, distinct colour per class ``(n, 3)`` uint8."""
    base = np.array(
        [[128, 64, 128], [244, 35, 232], [70, 70, 70], [102, 102, 156], [190, 153, 153], [153, 153, 153],
         [250, 170, 30], [220, 220, 0], [107, 142, 35], [152, 251, 152], [70, 130, 180], [220, 20, 60],
         [255, 0, 0], [0, 0, 142], [0, 0, 70], [0, 60, 100], [0, 80, 100], [0, 0, 230], [119, 11, 32],
         [0, 255, 255]], dtype=np.uint8)  # fmt: skip
    if n <= len(base):
        return base[:n].copy()
    rng = np.random.default_rng(0)
    return np.concatenate([base, rng.integers(0, 256, (n - len(base), 3), dtype=np.uint8)])
