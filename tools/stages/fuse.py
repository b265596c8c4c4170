"""Stage 4 and 6, into the map (``cfg.mapping``): a frame's pixels or points back-projected into
the world, then fused into the voxel map by the configured rule (the exact additive Dempster form
by default), with the labels, where the sequence has them, counted per voxel as ground truth."""

from __future__ import annotations

from pathlib import Path

import numpy as np


class BackProjection:
    """The frame's points in the world as the map fuses them (:class:`BackProjection` of
    :mod:`evmap.mapping.backproject`): a depth image by ``pixel_stride`` and the depth range, a
    LiDAR scan within 0.5–100 m."""

    def __init__(self, m) -> None:
        self.m = m

    def __call__(self, frame):
        from evmap.mapping.backproject import backproject_depth, transform_points

        m = self.m
        if frame.depth_m is not None:
            return backproject_depth(frame.depth_m, frame.K, frame.world_from_sensor, frame.rgb,
                                     m.pixel_stride, m.min_depth_m, m.max_depth_m)  # fmt: skip
        return transform_points(frame.points, frame.world_from_sensor, 0.5, 100.0)


class FuseStage:
    """The map's settings and the sequence's labels in the network's classes."""

    def __init__(self, m, class_names: tuple[str, ...], labelled_by: str, seq_names: tuple[str, ...],
                 ensemble: bool = False) -> None:  # fmt: skip
        self.m, self.class_names, self.labelled_by, self.ensemble = m, class_names, labelled_by, ensemble
        self.label_map = label_lookup(seq_names, class_names)
        self.references: dict = {}  # the run's recording references, given to every new map

    def new_map(self):
        """An empty map with this run's settings (voxel size, classes, rule, policy, tracking;
        an ensemble's maps also track its networks' conflict) and recording references."""
        from evmap.mapping.voxel_map import VoxelMap

        m = self.m
        vm = VoxelMap(m.voxel_size_m, len(self.class_names), m.fusion, m.policy,
                      self.class_names, track_colors=True, track_alpha=True,
                      labelled_by=self.labelled_by, track_source_conflict=self.ensemble)  # fmt: skip
        vm.references = dict(self.references)
        return vm

    def new_ground_truth(self):
        """Empty ground-truth counts (None when the sequence has no usable labels)."""
        from evmap.mapping.evaluation import VoxelGroundTruth

        if self.label_map is None:
            return None
        return VoxelGroundTruth(self.m.voxel_size_m, len(self.class_names))

    def fuse(self, voxel_map, gt, frame, bp, table, rows, alpha, stats, source_conflict=None) -> None:
        """Fuse the frame's BPA rows into ``voxel_map``, count its labels into ``gt`` and its
        points into ``stats``; ``source_conflict (H, W)``: an ensemble's, per pixel."""
        sc = None if source_conflict is None else source_conflict.reshape(-1)[bp.pixel_index]
        voxel_map.integrate(bp.points_world, table, alpha, bp.colors, rows, source_conflict=sc)
        if gt is not None and frame.labels is not None:
            gt.add(bp.points_world, mapped(self.label_map, frame.labels.reshape(-1)[bp.pixel_index]))
        stats.frames += 1
        stats.points += len(bp.points_world)
        stats.invalid_depth_pixels += bp.n_invalid
        stats.out_of_range_points += bp.n_out_of_range

    def label_warnings(self, seq_names: tuple[str, ...], first) -> list[str]:
        """What the map metrics cannot compare, as warnings."""
        names = self.class_names
        if seq_names and self.label_map is None:
            return ["sequence classes differ from the checkpoint's: no map metrics"]
        if not (seq_names and seq_names != names and first is not None and first.labels is not None):
            return []
        shared = set(seq_names) & set(names)
        missing = [n for n in names if n not in shared]
        return [
            f"map metrics over the {len(shared)} classes the checkpoint and the sequence share; "
            f"the sequence's other {len(seq_names) - len(shared)} classes are ignored"
            + (f"; the checkpoint's {', '.join(missing)} are not the sequence's" if missing else "")
        ]


def resolve_calibration(m, segmenter: str, class_names: tuple[str, ...], warn):
    """The map calibration of ``m.map_calibration`` (``auto``: the one shipped for ``segmenter``
    when it was fitted with this run's fusion rule and policy; ``off``; a file) or None.

    Raises:
        PipelineError: a named file that cannot be read or was fitted for other classes.
    """
    from evmap.mapping.confidence import UNCALIBRATED, CalibrationError, MapCalibration

    from ..config import DEFAULT_MAP_CALIBRATION
    from .clock import PipelineError

    choice = m.map_calibration
    if choice == "off":
        return None
    path = DEFAULT_MAP_CALIBRATION.get(segmenter) if choice == "auto" else Path(choice)
    if path is None or (choice == "auto" and not path.is_file()):
        return None
    try:
        cal = MapCalibration.load(path)
        cal.check_classes(class_names)
    except CalibrationError as exc:
        if choice == "auto":
            warn(f"map calibration: {exc}; confidence uncalibrated ({UNCALIBRATED})")
            return None
        raise PipelineError(str(exc)) from None
    fitted = cal.fitted_with
    differs = [f"{k} {fitted[k]!r} (this run: {getattr(m, k)!r})" for k in ("fusion", "policy")
               if k in fitted and fitted[k] != getattr(m, k)]  # fmt: skip
    if differs and choice == "auto":
        return None  # fitted for other settings: the uncalibrated rule is the honest confidence
    if differs:
        warn(f"{path}: fitted with {', '.join(differs)}; its confidence may not be calibrated here")
    return cal


def label_lookup(seq_names: tuple[str, ...], model_names: tuple[str, ...]) -> np.ndarray | None:
    """Sequence label → model class id, as a table indexed by ``label + 1`` (−1 = ignore).

    Identity when the class lists agree; by name when one list holds the other (sequence classes
    the model lacks become −1; model classes the sequence lacks are never the truth); None when
    the sequence has no classes or the lists only overlap (a room's "wall" and a street's "wall"
    do not make the two class sets comparable).
    """
    seq, model = set(seq_names), set(model_names)
    if not seq_names or not (model <= seq or seq <= model):
        return None
    index = {name: j for j, name in enumerate(model_names)}
    return np.array([-1] + [index.get(name, -1) for name in seq_names], np.int64)


def mapped(lut: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """Labels through a :func:`label_lookup` table; labels outside it (255, −1) become −1."""
    lab = labels.astype(np.int64)
    ok = (lab >= 0) & (lab < len(lut) - 1)
    return np.where(ok, lut[np.where(ok, lab + 1, 0)], -1)


def map_arrays(voxel_map, gt=None) -> dict:
    """A map and its ground-truth counts as one flat dict of arrays (``map/…``, ``gt/…``), as
    checkpoints and distributed sub-map results store them; :func:`part` takes them apart."""
    arrays = {f"map/{k}": v for k, v in voxel_map.to_arrays().items()}
    if gt is not None:
        arrays.update({f"gt/{k}": v for k, v in gt.counts.to_arrays().items()})
    return arrays


def part(arrays: dict, prefix: str) -> dict:
    """The entries of ``arrays`` under ``prefix`` (``"map/"``, ``"gt/"``), without it."""
    return {k[len(prefix) :]: v for k, v in arrays.items() if k.startswith(prefix)}
