"""Stage 2, perception (``cfg.perception``): the segmenter and α-Net a run uses (resolved from
``auto``, loaded once per process), the :class:`~evmap.perception.perceiver.Perceiver` that turns a
frame into an observation (evidence, the eyes' α, the discounted BPA), the scale the eyes choose,
the depth's geometry as a second source of evidence, and the LiDAR sensor a scan is read as."""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
from evmap.base.files import atomic_write
from evmap.mapping.voxel_map import ADE20K_NAMES
from evmap.perception.presets import PRESETS

from ..config import DEFAULT_CHECKPOINT, EYES_MARGIN, is_ensemble, resolve_device
from .clock import PipelineError


class PerceiveStage:
    """The network side of a run.

    Attributes (after :meth:`open`):
        kind: the resolved segmenter (written back into ``cfg.perception.segmenter``).
        class_names: the network's K classes.
        perceiver: the :class:`Perceiver`.
        labelled_by, checkpoint_path, alpha_source, temperature: what labelled the map.
        predictions: the folder of saved predictions replayed instead of a network, or None.
        geometry: the :class:`GeometrySource` of ``geometry on``, or None.
    """

    def __init__(self, p, source, warn: Callable[[str], None], cache: dict | None = None) -> None:
        self.p, self.source, self.warn = p, source, warn
        self.cache = cache if cache is not None else {}
        self._sensor_warned: set[str] = set()  # kinds of LiDAR sensor warning already given
        self.range_width = 2048

    def open(self) -> None:
        from evmap.perception.perceiver import Perceiver

        from ..perception_loader import load_perception, resolve_segmenter

        p, src = self.p, self.source
        kind, note = resolve_segmenter("predictions" if p.predictions else p.segmenter, p.checkpoint,
                                       src.data.sequence, src.lidar, p.models)  # fmt: skip
        if note:
            self.warn(note)
        self.kind = p.segmenter = kind  # the resolved choice goes into config.yaml and metrics.json
        loaded = self._load(kind, load_perception)
        self.class_names = loaded.class_names
        self.predictions = None
        if kind == "predictions":
            from evmap.perception.predictions import PredictionFolder

            self.predictions = PredictionFolder(p.predictions, len(self.class_names), p.prediction_kind,
                                                p.evidence or "exp", p.label_confidence)  # fmt: skip
        self.save_predictions = Path(p.save_predictions) if p.save_predictions else None
        if self.save_predictions is not None:
            with atomic_write(self.save_predictions / "classes.txt", "w") as fh:
                fh.write("\n".join(self.class_names) + "\n")
        self.checkpoint_path, self.alpha_source = loaded.checkpoint, loaded.alpha_source
        if kind == "predictions":  # no network: metrics.json names the predictions folder
            self.checkpoint_path = Path(p.predictions)
        self.labelled_by = f"{kind} {Path(self.checkpoint_path).name}"
        for w in loaded.warnings:
            self.warn(w)
        self.temperature = loaded.temperature if p.temperature is None else p.temperature
        alpha_net = self._working_scale(loaded.alpha_net)
        self.perceiver = Perceiver(loaded.segmenter, alpha_net, p.discount, self.temperature,
                                   p.global_alpha, p.alpha_noisy, p.alpha_clean, resolve_device(p.device),
                                   "range" if src.lidar else "rgb", p.grid,
                                   self._scale_choice(loaded.segmenter, alpha_net))  # fmt: skip
        refs: dict = {}
        if p.references:  # another run's references, where this run does not set its own
            from .references import read_references

            refs = read_references(p.references)
            if refs.get("geometry_levels") and not p.geometry_levels:
                p.geometry_levels = list(refs["geometry_levels"])
            elif not refs:
                self.warn(f"references {p.references}: it holds none; this run reads its own")
        self.geometry = self._geometry()
        if refs.get("geometry_levels") and self.geometry is None:
            self.warn(f"references {p.references}: this run has no geometry source; its levels are not used")
        self.alpha_reference = self._alpha_reference(refs.get("alpha_reference"))
        if refs.get("alpha_reference") and self.alpha_reference is None:
            self.warn(f"references {p.references}: this run fuses the alpha as trained; its alpha reference is not used")
        self.perceiver.alpha_reference = self.alpha_reference
        self.auditor = None
        if p.auditor == "flip":
            if src.lidar or self.ensemble:
                raise PipelineError("auditor flip audits one camera network (not LiDAR scans or an ensemble)")
            self.auditor = Perceiver(loaded.segmenter, None, "none", self.temperature, device=resolve_device(p.device),
                                     grid=p.grid)  # fmt: skip

    def _load(self, kind: str, load_perception):
        """The networks of ``kind`` (from the process's cache when an earlier run loaded them)."""
        from ..perception_loader import SegmenterOptions

        p = self.p
        classes = p.classes
        if kind == "predictions" and not classes and (Path(p.predictions) / "classes.txt").is_file():
            classes = str(Path(p.predictions) / "classes.txt")
        if kind == "predictions" and not classes:
            raise PipelineError(
                f"{p.predictions}: give the class names (--classes FILE, or classes.txt in the folder)"
            )
        onnx = {"layout": p.onnx_layout, "color": p.onnx_color, "scale": p.onnx_scale, "output": p.onnx_output,
                "mean": tuple(p.onnx_mean) if p.onnx_mean else None,
                "std": tuple(p.onnx_std) if p.onnx_std else None}  # fmt: skip
        opts = SegmenterOptions(p.backend, classes, p.evidence, onnx, self.source.lidar, p.tflite_scores,
                                p.models, p.evidence_calibration, p.input_fit, p.combination,
                                tuple(p.source_sets), tuple(p.source_reliability))  # fmt: skip
        alpha_ck = p.alpha_checkpoint
        if p.alpha_temporal == "gru" and not alpha_ck and not p.alpha_gru_checkpoint:
            alpha_ck = str(DEFAULT_CHECKPOINT)  # the shipped GRU layer was trained on its α-Net
        key = (kind, p.checkpoint, alpha_ck, repr(opts))
        if key not in self.cache:
            self.cache[key] = load_perception(kind, p.checkpoint, alpha_ck, opts)
        return self.cache[key]

    def _working_scale(self, alpha_net):
        """``alpha_working_scale``: the α-Net seen at that shorter side
        (:class:`~evmap.perception.alpha_net.WorkingScale`), else as loaded."""
        n = self.p.alpha_working_scale
        if not n or alpha_net is None:
            return alpha_net
        from evmap.perception.alpha_net import DualAlphaNet, WorkingScale

        if self.source.lidar:
            self.warn(f"alpha_working_scale {n}: it shrinks camera frames; these LiDAR scans keep their size")
            return alpha_net
        if isinstance(alpha_net, DualAlphaNet):
            raise PipelineError(f"alpha_working_scale {n} needs a single-branch alpha-net (this one is dual)")
        inner = alpha_net.inner if isinstance(alpha_net, WorkingScale) else alpha_net
        return WorkingScale(inner, n)

    def _scale_choice(self, segmenter, alpha_net):
        """``--alpha-scales eyes``: the recording's :class:`ScaleChoice`, or None."""
        from evmap.perception.dual import DualBranchSegmenter

        p = self.p
        if p.alpha_scales == "full":
            return None
        if isinstance(segmenter, DualBranchSegmenter):
            raise PipelineError(f"alpha_scales {p.alpha_scales} needs a single-branch segmenter "
                                "(this checkpoint is dual: each branch has its own alpha)")  # fmt: skip
        if self.source.lidar:
            self.warn(f"alpha_scales {p.alpha_scales}: the eyes choose the scale "
                                 "of camera frames; these LiDAR scans keep theirs")  # fmt: skip
            return None
        if p.discount not in ("scale", "shafer", "linear") or alpha_net is None:
            raise PipelineError(f"alpha_scales {p.alpha_scales} chooses the scale of a learned alpha; "
                                f"discount {p.discount!r} (or no alpha-net) learns none")  # fmt: skip
        from evmap.perception.scale_choice import ScaleChoice

        try:
            return ScaleChoice(alpha_net, margin=EYES_MARGIN)
        except ValueError as exc:
            raise PipelineError(f"alpha_scales {p.alpha_scales}: {exc}") from None

    def _geometry(self):
        """``geometry on``: the :class:`GeometrySource` of the recording's levels, or None;
        ``auto`` resolves to ``on`` for real camera recordings labelled by the ADE20K presets (or
        an ensemble of them), where it was measured, else ``off`` (written back into the config)."""
        auto = self.p.geometry == "auto"
        if auto:
            ade = tuple(self.class_names[: len(ADE20K_NAMES)]) == ADE20K_NAMES
            preset = (self.kind in PRESETS or is_ensemble(self.kind)) and ade
            real = not str(self.source.data.sequence).startswith("synthetic://")
            self.p.geometry = "on" if preset and real and not self.source.lidar else "off"
        if self.p.geometry == "off":
            return None
        if self.source.lidar:
            self.warn("geometry on: the geometry source reads depth images; these LiDAR scans are fused without it")
            return None
        from evmap.perception.geometry_source import GeometrySource, scene_levels

        from .references import levels_values, scene_levels_of

        try:
            if self.p.geometry_levels:  # given, or handed over by --references
                levels = scene_levels_of(self.p.geometry_levels)
            else:
                levels = scene_levels(self.source.sequence, self.source.indices)
            source = GeometrySource(self.class_names, levels, self.p.geometry_mass)
            self.p.geometry_levels = levels_values(levels)  # the run's reference, in config.yaml
            return source
        except ValueError as exc:
            if not auto:
                raise PipelineError(str(exc)) from None
            self.warn(f"geometry auto: {exc}; fused without it")
            self.p.geometry = "off"
            return None

    def _alpha_reference(self, given: dict | None):
        """``alpha_reference``: the :class:`~evmap.perception.alpha_reference.ReferencedAlpha` of
        the run with its recording's reference (``given``: another run's, as saved), or None for
        the α as trained; ``auto`` and an unusable ``recording`` resolve (written back into the
        config)."""
        p = self.p
        if p.alpha_reference == "fixed":
            return None
        why = self._alpha_reference_unusable()
        if why is None and p.alpha_reference == "auto" and str(self.source.data.sequence).startswith("synthetic://"):
            why = "rendered"  # evmap's own sequences: the α-Nets trained on them
        referenced = self._referenced_alpha() if why is None else why
        if isinstance(referenced, str):
            return self._as_trained(referenced, warn=p.alpha_reference == "recording")
        from evmap.perception.alpha_reference import RecordingReference

        p.alpha_reference = "recording"
        if given:
            referenced.reference = RecordingReference.from_json(given)
            return referenced
        return self._read_alpha_reference(referenced)

    def _as_trained(self, why: str, warn: bool) -> None:
        """The run fuses the α as trained (``alpha_reference fixed`` in its config); ``warn``: it
        says why in a warning."""
        if warn:
            self.warn(f"alpha_reference recording: {why}; the alpha is fused as trained")
        self.p.alpha_reference = "fixed"

    def _alpha_reference_unusable(self) -> str | None:
        """Why this run cannot take its recording's α reference, or None."""
        p, src = self.p, self.source
        if src.lidar:
            return "it reads camera images; these are LiDAR scans"
        if p.discount not in ("scale", "shafer", "linear") or self.perceiver.alpha_net is None:
            return f"discount {p.discount} learns no alpha"
        if self.perceiver.dual:
            return "this checkpoint is dual (each branch has its own alpha)"
        if p.alpha_working_scale:
            return "alpha_working_scale runs the alpha-net on frames of another size"
        return None

    def _referenced_alpha(self):
        """The :class:`ReferencedAlpha` of the run's α-Net and its training camera's statistics
        (the shipped ones for the shipped α-Nets, else ``ALPHA.statistics.json`` beside the
        α checkpoint), or why there is none (a string)."""
        from evmap.perception.alpha_reference import ReferencedAlpha, load_training_statistics

        from ..config import alpha_statistics_for

        path = alpha_statistics_for(self.alpha_source)
        if path is None:
            source = Path(str(self.alpha_source))
            return f"no training camera statistics for {source.name} (write {source.stem}.statistics.json beside it)"
        try:
            return ReferencedAlpha(self.perceiver.alpha_net, load_training_statistics(path))
        except ValueError as exc:
            return str(exc)

    def _read_alpha_reference(self, referenced):
        """``referenced`` with the reference read off frames sampled over the run (as the run
        sees them, corruptions included); frames that cannot be read are left out of it."""
        from evmap.datasets import DatasetError
        from evmap.perception.alpha_reference import DISTRUSTED_NORMAL, sample_positions

        src = self.source
        positions = sample_positions(len(src.indices))
        skipped: list[int] = []

        def frames():
            for pos in positions:
                i = src.indices[pos]
                try:
                    frame = src.sequence[i]
                    if frame.rgb is None:
                        raise ValueError("no RGB image")
                    x = self.perceiver._input(frame, None)
                except (DatasetError, ValueError, OSError):
                    skipped.append(i)  # the run names it when it reaches the frame
                    continue
                yield i, x

        try:
            ref = referenced.build(frames(), len(positions))
        except ValueError as exc:
            return self._as_trained(str(exc), warn=True)
        departed = ref.departed()
        if departed:
            self.warn(f"alpha_reference recording: {len(departed)} of {len(ref.frames)} sampled frames depart "
                      f"from the recording's normal and are left out of it (frames {_listed(departed)})")  # fmt: skip
        if ref.alpha_fixed is not None and ref.alpha_fixed < DISTRUSTED_NORMAL:
            self.warn(f"alpha_reference recording: the alpha-net as trained distrusts this recording's normal "
                      f"(mean alpha {ref.alpha_fixed:.2f} of sampled frames, {ref.alpha_referenced:.2f} referenced); "
                      "it is taken as this camera's look (a recording corrupted throughout: --alpha-reference fixed)")  # fmt: skip
        if skipped:
            self.warn(f"alpha_reference recording: sampled frames {_listed(skipped)} could not be read; left out")
        return referenced

    @property
    def references(self) -> dict:
        """The recording references this run fused with (:mod:`.references`): ``{}``, or
        ``geometry_levels`` ``[ux, uy, uz, floor_m, ceiling_m]`` and ``alpha_reference``
        (:meth:`~evmap.perception.alpha_reference.RecordingReference.to_json`)."""
        out: dict = {}
        if self.geometry is not None and self.p.geometry_levels:
            out["geometry_levels"] = [float(v) for v in self.p.geometry_levels]
        if self.alpha_reference is not None and self.alpha_reference.reference is not None:
            out["alpha_reference"] = self.alpha_reference.reference.to_json()
        return out

    @property
    def ensemble(self) -> bool:
        """The run's network is several (:class:`evmap.perception.sources.EnsembleSegmenter`)."""
        from evmap.perception.sources import EnsembleSegmenter

        return isinstance(self.perceiver.segmenter, EnsembleSegmenter)

    def replay(self, frame):
        """``frame`` with the saved prediction it is replayed with (as it is without one)."""
        if self.predictions is None:
            return frame
        evidence, trust = self.predictions.read(frame, self.p.grid == "network")
        return frame.with_(evidence=evidence, trust=trust)

    def perceive(self, i: int, frame) -> tuple:
        """``(frame, observation, mismatch)`` of frame ``i``: a scan is read as its sensor (its
        intensity rescaled), the network and the eyes run, the geometry source joins; ``mismatch``
        says how the scan's sensor differs from the network's (None: it does not, or a camera)."""
        clock, t = self.perceiver.clock, time.perf_counter_ns()
        proj, mismatch = None, None
        if frame.points is not None:
            # the sensor a scan is read as (the one rule map-eval lidar reads it by too): for the
            # real network (trained on KITTI's HDL-64E); the shipped range nets see every scan as
            # their synthetic HDL-64E, as before
            frame, proj, mismatch = self.read_scan(i, frame)
            clock.add("scan_reading", t)
        obs = self.perceiver.perceive(frame, proj)
        t = time.perf_counter_ns()
        obs = self._sources_weighed(frame, obs)
        if self.auditor is not None and frame.rgb is not None:
            obs.source_conflict = self._audit(frame, obs)
            t = clock.add("auditor", t)
        if self.geometry is not None and frame.depth_m is not None:  # a second source of evidence
            grid = obs.cell_bpa.shape[:2]
            groups = self.geometry.cell_groups(frame, obs.cells, grid)
            obs = self.perceiver.reobserve(obs, self.geometry.combine(obs.cell_evidence, groups),
                                           frame.noise_mask, obs.alpha)  # fmt: skip
            clock.add("geometry", t)
        return frame, obs, mismatch

    def _audit(self, frame, obs) -> np.ndarray:
        """``auditor flip``: ``(H, W)`` float32, 1 where the network on the mirrored image gives
        another label than the frame's observation (before the geometry joins), else 0."""
        mirrored = frame.with_(rgb=np.ascontiguousarray(frame.rgb[:, ::-1]))
        other = np.asarray(self.auditor.perceive(mirrored, None).labels).reshape(frame.rgb.shape[:2])[:, ::-1]
        return (np.asarray(obs.labels).reshape(other.shape) != other).astype(np.float32)

    def _sources_weighed(self, frame, obs):
        """An ensemble's observation with each pixel's trust times ``1 − w·C`` (C: its networks'
        conflict there, kept on the observation as ``source_conflict``, the image's)."""
        if not self.ensemble or frame.depth_m is None:
            return obs
        conflict = self.perceiver.segmenter.last_conflict
        c = conflict.numpy()
        image = c.reshape(-1)[obs.cells] if obs.cells is not None else c
        w = np.float32(self.p.source_conflict_weight)
        obs.source_conflict = image.astype(np.float32)
        if w > 0:
            alpha = obs.alpha * (1 - w * image).astype(np.float32)
            obs = self.perceiver.reobserve(obs, obs.cell_evidence, frame.noise_mask, alpha)
        return obs

    def save(self, frame, obs) -> None:
        """``save_predictions``: the frame's evidence on the grid it was computed on, and its α
        (a replay takes each pixel's cell)."""
        if self.save_predictions is None:
            return
        from evmap.perception.predictions import frame_keys, write_prediction

        name = frame_keys(frame)[0]
        write_prediction(self.save_predictions / f"{name}.npz", obs.cell_evidence, obs.alpha)

    def read_scan(self, i: int, frame):
        """``(frame, projection, mismatch)`` of scan ``i`` by
        :func:`~evmap.datasets.lidar_presets.scan_reading`; the first scan of each kind of note, and
        of a sensor mismatch, is named in a warning."""
        from evmap.datasets.lidar_presets import TRAINING_SENSOR, scan_reading

        r = scan_reading(frame, self.p.lidar_sensor, self.range_width, estimate=self.p.segmenter == "mininet3d")
        seen = self._sensor_warned
        for kind, note in r.notes:
            if kind not in seen:
                seen.add(kind)
                self.warn(f"frame {i}: {note}")
        if r.mismatch is not None and "mismatch" not in seen:
            seen.add("mismatch")
            factor = self.p.sensor_mismatch_alpha
            self.warn(f"frame {i}: a scan of another sensor than the network's {TRAINING_SENSOR.name} "
                      f"({r.mismatch}): its trust is scaled by {factor:g}")  # fmt: skip
        return r.frame, r.projection, r.mismatch


def _listed(frames: list[int], most: int = 8) -> str:
    """``frames`` as ``1, 2, 3`` (the first ``most``, then how many more)."""
    head = ", ".join(str(f) for f in frames[:most])
    return head if len(frames) <= most else f"{head} and {len(frames) - most} more"
