"""``MapBuildPipeline``: frames → perception → back-projection → voxel fusion → exports.

``run()`` reads as the table of contents: open everything, fuse every frame, export the map
(``map.npz``, ``map.ply``), write the resolved config and ``metrics.json``. Checkpoints
(``checkpoint/checkpoint.npz``: map, ground-truth counts and cursor in one atomic file) are written every ``checkpoint_every``
frames and on SIGINT/SIGTERM; ``resume=True`` continues from them.
"""

from __future__ import annotations

import contextlib
import json
import math
import signal
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from evmap.base.files import atomic_write
from evmap.datasets import DatasetError
from evmap.datasets.frame_files import check_rigid
from evmap.mapping.map_files import MapFileError, save_npz

from .config import (
    DEFAULT_ALPHA_GRU,
    DEFAULT_CHECKPOINT,
    BuildConfig,
    dump_config,
    resolve_device,
    to_dict,
)
from .rerun_logger import make_logger

STAGES = ("load", "perceive", "backproject", "map_trust", "integrate", "log")


class PipelineError(RuntimeError):
    """A run cannot go on; the message is one line naming the file or frame."""


class Interrupted(RuntimeError):
    """SIGINT/SIGTERM arrived; the map was checkpointed and exported."""


@dataclass
class RunStats:
    """Counters of a run (all integers or floats, JSON-ready)."""

    frames: int = 0
    skipped_frames: int = 0
    points: int = 0
    invalid_depth_pixels: int = 0
    out_of_range_points: int = 0
    alpha_sum: float = 0.0
    alpha_count: int = 0
    map_alpha_sum: float = 0.0  # per frame: mean map-aware trust of its fused pixels
    map_alpha_frames: int = 0
    stage_ns: dict[str, int] = field(default_factory=lambda: dict.fromkeys(STAGES, 0))
    stage_cpu_ns: dict[str, int] = field(default_factory=lambda: dict.fromkeys(STAGES, 0))
    """Process CPU time (all threads) while each stage ran: ``cpu / wall`` = cores it kept busy."""
    warnings: list[str] = field(default_factory=list)


class MapBuildPipeline:
    """Builds a map as configured. ``progress`` receives ``(done, total, frames_per_s, map_mb)``."""

    def __init__(
        self,
        cfg: BuildConfig,
        resume: bool = False,
        skip_bad_frames: bool = False,
        progress: Callable[[int, int, float, float], None] | None = None,
        perception_cache: dict | None = None,
        poses_name: str = "poses.txt",
    ) -> None:
        self.cfg, self.resume, self.skip_bad_frames, self.progress = (
            cfg,
            resume,
            skip_bad_frames,
            progress,
        )
        # networks loaded by an earlier pipeline of the same process (a distributed worker maps
        # several sequences with one copy of the model); KISS-ICP poses go to OUT/poses_name
        self.perception_cache = perception_cache
        self.poses_name = poses_name
        self.poses_file: Path | None = None
        self.extra_metrics: dict = {}  # fields a wrapper (the distributed build) adds to metrics.json
        self._sensor_warned: set[str] = set()  # kinds of LiDAR sensor warning already given
        self.out = Path(cfg.output.out_dir)
        self.stats = RunStats()
        self._stop_signal: int | None = None
        self.loop_s, self.loop_frames = 0.0, 0  # wall time of the frame loop, frames it fused
        # the stage times (ms) of the last fused frames, for map-bench's medians
        self.frame_stage_ms: deque[dict[str, float]] = deque(maxlen=10_000)
        self._t_loop = time.perf_counter()

    # Public interface ---------------------------------------------------------------------------

    def run(self) -> dict:
        """Build, export and report; returns the metrics written to ``metrics.json``."""
        self.out.mkdir(parents=True, exist_ok=True)
        self._open()
        self._write_config()
        t0 = time.perf_counter()
        interrupted, error = False, None
        try:
            self._run_pipeline()
        except Interrupted:
            interrupted = True
        except PipelineError as exc:
            error = exc
        finally:
            self.logger.close()
        wall = time.perf_counter() - t0
        # Whatever happened, the frames fused so far are kept
        self._save_checkpoint()
        self._export()
        metrics = self._write_metrics(wall, interrupted, str(error) if error else None)
        if interrupted:
            raise Interrupted(
                f"interrupted by signal {self._stop_signal}; map of {self.stats.frames} frames saved to {self.out}"
            )
        if error is not None:
            raise PipelineError(
                f"{error} (map of the {self.stats.frames} frames before it saved to {self.out})"
            )
        return metrics

    # Private interface --------------------------------------------------------------------------

    def _open(self) -> None:
        from evmap.datasets import CorruptedSequence, open_sequence
        from evmap.mapping.voxel_map import palette_for
        from evmap.perception.perceiver import Perceiver

        d, p = self.cfg.data, self.cfg.perception
        seq = open_sequence(d.sequence, format=d.format, **bag_options(d))
        if d.corruptions:
            seq = CorruptedSequence(seq, d.corruptions, probability=d.corruption_probability,
                                    region=d.corruption_region, seed=d.corruption_seed)  # fmt: skip
        self.sequence = seq
        self.reader = reader = _innermost(seq)
        self.stats.warnings.extend(getattr(reader, "warnings", []))
        if getattr(reader, "skipped", 0):
            self.stats.warnings.append(
                f"{reader.skipped} frames of {d.sequence} have no pose within {d.sync_tolerance_s:g} s: skipped"
            )
        indices = list(range(0, len(seq), d.stride))
        self.indices = indices[: d.max_frames] if d.max_frames else indices
        from .perception_loader import SegmenterOptions, load_perception

        first = seq[self.indices[0]] if self.indices else None
        lidar = first is not None and first.points is not None and first.depth_m is None
        self.sequence = seq = self._posed(seq, lidar)
        from .perception_loader import resolve_segmenter

        kind, note = resolve_segmenter(
            "predictions" if p.predictions else p.segmenter,
            p.checkpoint,
            d.sequence,
            lidar,
            p.models,
        )
        if note:
            self.stats.warnings.append(note)
        p.segmenter = kind  # the resolved choice goes into config.yaml and metrics.json
        classes = p.classes
        if (
            kind == "predictions"
            and not classes
            and (Path(p.predictions) / "classes.txt").is_file()
        ):
            classes = str(Path(p.predictions) / "classes.txt")
        if kind == "predictions" and not classes:
            raise PipelineError(
                f"{p.predictions}: give the class names (--classes FILE, or classes.txt in the folder)"
            )
        onnx = {"layout": p.onnx_layout, "color": p.onnx_color, "scale": p.onnx_scale, "output": p.onnx_output,
                "mean": tuple(p.onnx_mean) if p.onnx_mean else None,
                "std": tuple(p.onnx_std) if p.onnx_std else None}  # fmt: skip
        opts = SegmenterOptions(
            p.backend,
            classes,
            p.evidence,
            onnx,
            lidar,
            p.tflite_scores,
            p.models,
            p.evidence_calibration,
            p.input_fit,
        )
        alpha_ck = p.alpha_checkpoint
        if p.alpha_temporal == "gru" and not alpha_ck and not p.alpha_gru_checkpoint:
            alpha_ck = str(DEFAULT_CHECKPOINT)  # the shipped GRU layer was trained on its α-Net
        key = (kind, p.checkpoint, alpha_ck, repr(opts))
        cache = self.perception_cache if self.perception_cache is not None else {}
        if key not in cache:
            cache[key] = load_perception(kind, p.checkpoint, alpha_ck, opts)
        loaded = cache[key]
        segmenter, alpha_net, self.class_names, fitted_t = (
            loaded.segmenter,
            loaded.alpha_net,
            loaded.class_names,
            loaded.temperature,
        )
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
        self.stats.warnings.extend(loaded.warnings)
        self.range_width = 2048
        temperature = fitted_t if p.temperature is None else p.temperature
        self.temperature = temperature
        self.perceiver = Perceiver(segmenter, alpha_net, p.discount, temperature, p.global_alpha,
                                   p.alpha_noisy, p.alpha_clean, resolve_device(p.device),
                                   "range" if lidar else "rgb", p.grid,
                                   self._make_scale_choice(segmenter, alpha_net, lidar))  # fmt: skip
        self.alpha_filter = self._make_alpha_filter()
        self.geometry = self._make_geometry(lidar)
        self.map_trust = None
        if p.alpha_map != "off":
            from evmap.perception.map_trust import MapTrust

            from .config import EYES_MARGIN

            self.map_trust = MapTrust(
                eyes_margin=None if p.alpha_map == "map-only" else EYES_MARGIN
            )
            if lidar:
                self.stats.warnings.append(f"alpha_map {p.alpha_map}: map-aware trust works on camera "
                                           "frames; these LiDAR scans are fused without it")  # fmt: skip
        self.map = self.new_map()
        seq_names = tuple(getattr(seq, "class_names", ()) or ())
        self.label_map = label_lookup(seq_names, self.class_names)
        self.gt = self.new_ground_truth()
        if seq_names and self.label_map is None:
            self.stats.warnings.append(
                "sequence classes differ from the checkpoint's: no map metrics"
            )
        elif (
            seq_names
            and seq_names != self.class_names
            and first is not None
            and first.labels is not None
        ):
            shared = set(seq_names) & set(self.class_names)
            missing = [n for n in self.class_names if n not in shared]
            self.stats.warnings.append(
                f"map metrics over the {len(shared)} classes the checkpoint and the sequence share; "
                f"the sequence's other {len(seq_names) - len(shared)} classes are ignored"
                + (
                    f"; the checkpoint's {', '.join(missing)} are not the sequence's"
                    if missing
                    else ""
                )
            )
        self.palette = palette_for(self.class_names)
        self.start = 0
        if self.resume:
            self._load_checkpoint()
        r = self.cfg.rerun
        self.logger = make_logger(r.rrd, r.spawn, r.log_depth, r.image_every,
                                  map_trust=self.map_trust is not None)  # fmt: skip
        self.logger.log_static(self.class_names, self.palette)

    def new_map(self):
        """An empty map with this run's settings (voxel size, classes, rule, policy, tracking)."""
        from evmap.mapping.voxel_map import VoxelMap

        m = self.cfg.mapping
        return VoxelMap(m.voxel_size_m, len(self.class_names), m.fusion, m.policy,
                        self.class_names, track_colors=True, track_alpha=True,
                        labelled_by=self.labelled_by)  # fmt: skip

    def new_ground_truth(self):
        """Empty ground-truth counts (None when the sequence has no usable labels)."""
        from evmap.mapping.evaluation import VoxelGroundTruth

        if self.label_map is None:
            return None
        return VoxelGroundTruth(self.cfg.mapping.voxel_size_m, len(self.class_names))

    def _make_scale_choice(self, segmenter, alpha_net, lidar: bool):
        """``--alpha-scales eyes``: the recording's :class:`ScaleChoice`, or None."""
        from evmap.perception.dual import DualBranchSegmenter

        p = self.cfg.perception
        if p.alpha_scales == "full":
            return None
        if isinstance(segmenter, DualBranchSegmenter):
            raise PipelineError(f"alpha_scales {p.alpha_scales} needs a single-branch segmenter "
                                "(this checkpoint is dual: each branch has its own alpha)")  # fmt: skip
        if lidar:
            self.stats.warnings.append(f"alpha_scales {p.alpha_scales}: the eyes choose the scale "
                                       "of camera frames; these LiDAR scans keep theirs")  # fmt: skip
            return None
        if p.discount not in ("scale", "shafer", "linear") or alpha_net is None:
            raise PipelineError(f"alpha_scales {p.alpha_scales} chooses the scale of a learned alpha; "
                                f"discount {p.discount!r} (or no alpha-net) learns none")  # fmt: skip
        from evmap.perception.scale_choice import ScaleChoice

        from .config import EYES_MARGIN

        try:
            return ScaleChoice(alpha_net, margin=EYES_MARGIN)
        except ValueError as exc:
            raise PipelineError(f"alpha_scales {p.alpha_scales}: {exc}") from None

    def _make_geometry(self, lidar: bool):
        """``geometry on``: the :class:`GeometrySource` of the recording's levels, or None."""
        p = self.cfg.perception
        if p.geometry == "off":
            return None
        if lidar:
            self.stats.warnings.append("geometry on: the geometry source reads depth images; these LiDAR scans are fused without it")
            return None
        from evmap.perception.geometry_source import GeometrySource, scene_levels

        try:
            levels = scene_levels(self.sequence, self.indices)
            return GeometrySource(self.class_names, levels, p.geometry_mass)
        except ValueError as exc:
            raise PipelineError(str(exc)) from None

    def _make_alpha_filter(self):
        """The temporal α filter (EMA or GRU) in its initial state, or None."""
        p = self.cfg.perception
        if p.alpha_temporal == "none":
            return None
        if p.discount not in ("scale", "shafer", "linear"):
            raise PipelineError(
                f"alpha_temporal {p.alpha_temporal} fuses a learned alpha; discount {p.discount!r} has none"
            )
        if self.perceiver.dual:
            raise PipelineError(
                f"alpha_temporal {p.alpha_temporal} needs a single-branch segmenter (this checkpoint is dual)"
            )
        if p.alpha_temporal == "ema":
            from evmap.perception.temporal import AlphaEMA

            return AlphaEMA(p.alpha_ema_decay)
        from evmap.perception.temporal_gru import AlphaGRUFilter, load_alpha_gru

        return AlphaGRUFilter(load_alpha_gru(p.alpha_gru_checkpoint or DEFAULT_ALPHA_GRU))

    def _posed(self, seq, lidar: bool):
        """``seq`` with the poses ``data.poses`` asks for (KISS-ICP ones are written to
        ``OUT/poses.txt``, one line per frame used)."""
        from evmap.datasets.odometry import (
            PosedSequence,
            kiss_icp_poses,
            read_kitti_poses,
            write_kitti_poses,
        )

        how = self.cfg.data.poses
        if how == "sequence" or (
            how == "auto" and (not lidar or getattr(self.reader, "has_poses", True))
        ):
            return seq
        if how not in ("auto", "kiss-icp"):
            poses = read_kitti_poses(how)
            if len(poses) != len(self.indices):
                raise PipelineError(
                    f"{how}: {len(poses)} poses for the {len(self.indices)} frames used"
                )
            return PosedSequence(seq, dict(zip(self.indices, poses)))
        if not lidar:
            raise PipelineError(
                "poses kiss-icp: KISS-ICP poses LiDAR scans; this sequence has camera frames"
            )
        scans = (self.reader[i].points for i in self.indices)  # odometry on the clean scans
        t = time.perf_counter()
        poses = kiss_icp_poses(scans, max_range_m=100.0)
        self.poses_file = self.out / self.poses_name
        write_kitti_poses(self.poses_file, poses)
        self.stats.warnings.append(
            f"no poses in the sequence: {len(poses)} scans posed by KISS-ICP in "
            f"{time.perf_counter() - t:.1f} s, written to {self.poses_file} (reuse: --poses FILE)"
        )
        return PosedSequence(seq, dict(zip(self.indices, poses)))

    def _run_pipeline(self) -> None:
        import torch

        previous = {s: signal.signal(s, self._on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
        every = self.cfg.output.checkpoint_every
        t_start, frames0 = time.perf_counter(), self.stats.frames
        self._t_loop = t_start
        try:
            with torch.inference_mode(), self._frames_ahead() as ahead:
                for pos in range(self.start, len(self.indices)):
                    if self._stop_signal is not None:
                        raise Interrupted
                    ahead(pos)
                    self.start = pos + 1
                    if every and self.start % every == 0:
                        self._save_checkpoint()
                    if self.cfg.mapping.max_voxels and len(self.map) >= self.cfg.mapping.max_voxels:
                        self.stats.warnings.append(
                            f"stopped after frame {self.indices[pos]}: the map holds {len(self.map)} voxels "
                            f"(max_voxels {self.cfg.mapping.max_voxels}); the map so far is kept"
                        )
                        break
                    if self.progress is not None:
                        done = self.start
                        rate = done / max(time.perf_counter() - t_start, 1e-9)
                        self.progress(done, len(self.indices), rate, self.map.nbytes / 2**20)
        finally:
            self.loop_s += time.perf_counter() - t_start
            self.loop_frames += self.stats.frames - frames0
            for s, h in previous.items():
                signal.signal(s, h)
        self.logger.log_map(
            self.indices[max(self.start - 1, 0)] if self.indices else 0, self.map, final=True
        )

    @contextlib.contextmanager
    def _frames_ahead(self):
        """``process(pos)``: fuse the frame at ``pos`` of the run. With ``perception.overlap``,
        a worker thread loads and perceives the next frame while this one is fused (LiteRT,
        onnxruntime, torch and the numba kernels release the GIL); the frames are fused in order
        and a frame that fails stops the run after the frames before it are fused."""
        if self.cfg.perception.overlap == "off":
            yield lambda pos: self._process(self.indices[pos])
            return
        from concurrent.futures import ThreadPoolExecutor

        pending: dict[int, object] = {}

        def perceive(i: int):
            with torch_inference():
                return self._perceive(i)

        with ThreadPoolExecutor(max_workers=1, thread_name_prefix="evmap-perceive") as pool:

            def process(pos: int) -> None:
                i = self.indices[pos]
                fut = pending.pop(pos, None) or pool.submit(perceive, i)
                if pos + 1 < len(self.indices):
                    pending[pos + 1] = pool.submit(perceive, self.indices[pos + 1])
                try:
                    self._fuse(i, *fut.result())
                except (DatasetError, ValueError) as exc:
                    self._bad_frame(i, exc)

            try:
                yield process
            finally:
                for fut in pending.values():  # a stop: the frame perceived ahead is not fused
                    fut.cancel()

    def _on_signal(self, signum, _frame) -> None:
        self._stop_signal = signum

    def _process(self, i: int, fuse: bool = True) -> None:
        """Perceive frame ``i`` and fuse it; ``fuse=False`` (a warm-up frame of a distributed
        chunk) only advances the temporal α filter."""
        try:
            perceived = self._perceive(i, fuse)
            if fuse:
                self._fuse(i, *perceived)
        except (DatasetError, ValueError) as exc:
            self._bad_frame(i, exc)

    def _perceive(self, i: int, keep: bool = True) -> tuple:
        """Load frame ``i`` and run perception (and the temporal α filter) on it: ``(frame,
        observation)``. Touches neither the map nor the logger, so it may run on a worker thread
        ahead of :meth:`_fuse`, in frame order."""
        times: dict[str, float] = {}
        t = _now()
        frame = self.sequence[i]
        if frame.world_from_sensor is None:
            raise DatasetError(f"frame {i}: no pose")
        check_rigid(frame.world_from_sensor, f"frame {i}")
        if frame.depth_m is None and frame.points is None:
            raise DatasetError(f"frame {i}: no depth image or LiDAR points")
        if self.predictions is not None:
            evidence, trust = self.predictions.read(frame, self.cfg.perception.grid == "network")
            frame = frame.with_(evidence=evidence, trust=trust)
        t = self._tick("load", t, times)
        proj, mismatch = None, None
        if frame.points is not None:
            from evmap.datasets.lidar_presets import TRAINING_SENSOR
            from evmap.datasets.range_image import spherical_projection

            # the sensor a scan is read as: for the real network (trained on KITTI's HDL-64E);
            # the shipped range nets see every scan as their synthetic HDL-64E, as before
            sensor, mismatch = (self._lidar_sensor(i, frame) if self.cfg.perception.segmenter == "mininet3d"
                                else (TRAINING_SENSOR, None))  # fmt: skip
            if sensor.intensity_scale != 1.0 and frame.intensity is not None:
                frame = frame.with_(intensity=(frame.intensity * sensor.intensity_scale).astype(np.float32))
            proj = spherical_projection(frame.points, 64, self.range_width, sensor.fov_up_deg, sensor.fov_down_deg)
        obs = self.perceiver.perceive(frame, proj)
        if self.geometry is not None and frame.depth_m is not None:  # a second source of evidence
            grid = obs.cell_bpa.shape[:2]
            groups = self.geometry.cell_groups(frame, obs.cells, grid)
            distrust = obs.eyes_distrust
            obs = self.perceiver.observe(self.geometry.combine(obs.cell_evidence, groups), frame.noise_mask,
                                         obs.alpha, obs.cells)  # fmt: skip
            obs.eyes_distrust = distrust
        if mismatch is not None and self.cfg.perception.sensor_mismatch_alpha < 1.0:
            # a network out of its sensor: the whole scan is trusted less
            alpha = obs.alpha * np.float32(self.cfg.perception.sensor_mismatch_alpha)
            obs = self.perceiver.observe(obs.cell_evidence, frame.noise_mask, alpha, obs.cells)
        if self.alpha_filter is not None:
            if frame.depth_m is None:
                raise ValueError(
                    f"frame {i}: alpha_temporal warps alpha with depth images; this frame has none (LiDAR?)"
                )
            fused = self.alpha_filter.update(
                obs.alpha, frame.depth_m, frame.K, frame.world_from_sensor
            )
            distrust = obs.eyes_distrust
            obs = self.perceiver.observe(obs.cell_evidence, frame.noise_mask, fused, obs.cells)
            obs.eyes_distrust = distrust
        if keep and self.save_predictions is not None:
            from evmap.perception.predictions import frame_keys, write_prediction

            name = frame_keys(frame)[0]
            # the evidence on the grid it was computed on (a replay takes each pixel's cell)
            write_prediction(self.save_predictions / f"{name}.npz", obs.cell_evidence, obs.alpha)
        self._tick("perceive", t, times)
        return frame, obs, times

    def _lidar_sensor(self, i: int, frame):
        """``(the sensor whose geometry projects frame i, what differs from the network's training
        sensor or None)``; the first scan of each kind of difference is named in a warning."""
        from evmap.datasets.lidar_presets import SENSORS, TRAINING_SENSOR, estimate_sensor, mismatch

        name = self.cfg.perception.lidar_sensor
        seen = self._sensor_warned
        try:
            est = estimate_sensor(frame.points, frame.intensity)
        except ValueError as exc:  # a handful of returns: read as the sensor named, or the network's
            if "small" not in seen:
                seen.add("small")
                self.stats.warnings.append(f"frame {i}: {exc}; read as {name if name != 'auto' else TRAINING_SENSOR.name}")
            sensor = TRAINING_SENSOR if name == "auto" else SENSORS[name]
            return sensor, mismatch(sensor)
        if name == "auto":
            differs = mismatch(est)
            sensor = TRAINING_SENSOR if differs is None else est
        else:  # the preset's geometry, the intensity scale the scan shows
            import dataclasses

            sensor = dataclasses.replace(SENSORS[name], intensity_scale=est.intensity_scale)
            differs = mismatch(sensor)
            off = mismatch(dataclasses.replace(est, intensity_scale=1.0), trained_on=SENSORS[name])
            if off is not None and "preset" not in seen:
                seen.add("preset")
                self.stats.warnings.append(f"frame {i}: the scan does not fit the {name} preset ({off}); check --lidar-sensor")
        if differs is not None and "mismatch" not in seen:
            seen.add("mismatch")
            factor = self.cfg.perception.sensor_mismatch_alpha
            self.stats.warnings.append(f"frame {i}: a scan of another sensor than the network's {TRAINING_SENSOR.name} "
                                       f"({differs}): its trust is scaled by {factor:g}")  # fmt: skip
        return sensor, differs

    def backproject(self, frame):
        """The frame's points in the world as the map fuses them (:class:`BackProjection`): a
        depth image by the configured stride and depth range, a LiDAR scan within 0.5–100 m."""
        from evmap.mapping.backproject import backproject_depth, transform_points

        m = self.cfg.mapping
        if frame.depth_m is not None:
            return backproject_depth(frame.depth_m, frame.K, frame.world_from_sensor, frame.rgb,
                                     m.pixel_stride, m.min_depth_m, m.max_depth_m)  # fmt: skip
        return transform_points(frame.points, frame.world_from_sensor, 0.5, 100.0)

    def _fuse(self, i: int, frame, obs, times: dict[str, float]) -> None:
        """Back-project frame ``i`` and fuse its observation into the map (main thread);
        ``times``: the frame's stage times so far (ms), completed here."""
        st = self.stats
        t = _now()
        bp = self.backproject(frame)
        flat_labels = None if frame.labels is None else frame.labels.reshape(-1)
        table, rows, alpha = obs.table(bp.pixel_index)
        t = self._tick("backproject", t, times)
        if self.map_trust is not None and frame.depth_m is not None and len(rows):
            from evmap.perception.map_trust import block_cells

            # trust per block of pixels: each row of the table (a pixel, or a network cell) in
            # the block of its centre
            grid = None if obs.cells is None else obs.cell_bpa.shape[:2]
            cells, n_cells = block_cells(frame.depth_m.shape, self.map_trust.block, grid)
            # what the eyes think of the frame, where map trust asks them
            distrust = None
            if self.map_trust.eyes_margin is not None:  # of the α at the frame's own size
                distrust = obs.eyes_distrust
                if distrust is None:
                    distrust = 1.0 - float(np.mean(obs.alpha))
            table = self.map_trust.discount(self.map, bp.points_world, table, rows, cells, n_cells,
                                            distrust)  # fmt: skip
            st.map_alpha_sum += self.map_trust.last["mean_alpha_map"]
            st.map_alpha_frames += 1
            t = self._tick("map_trust", t, times)
            row_alpha = self.map_trust.row_alpha
            scalars = {"mean_alpha_map": self.map_trust.last["mean_alpha_map"]}
        else:  # not timed: a thread switch here would read as map trust's time
            times["map_trust"] = 0.0
            row_alpha, scalars = None, {}
        self.map.integrate(bp.points_world, table, alpha, bp.colors, rows)
        if self.gt is not None and flat_labels is not None:
            self.gt.add(bp.points_world, _mapped(self.label_map, flat_labels[bp.pixel_index]))
        t = self._tick("integrate", t, times)
        st.frames += 1
        st.points += len(bp.points_world)
        st.invalid_depth_pixels += bp.n_invalid
        st.out_of_range_points += bp.n_out_of_range
        st.alpha_sum += float(obs.alpha.sum())
        st.alpha_count += int(obs.alpha.size)
        fps = st.frames / max(time.perf_counter() - self._t_loop, 1e-9)
        self.logger.log_frame(frame, obs, {"mean_alpha": float(obs.alpha.mean()), "voxels": float(len(self.map)),
                                           "map_mb": self.map.nbytes / 2**20, "frames_per_s": fps, **scalars},
                              row_alpha)  # fmt: skip
        if st.frames % self.cfg.rerun.map_every == 0:
            self.logger.log_map(i, self.map)
        self._tick("log", t, times)
        self.frame_stage_ms.append(times)

    def _bad_frame(self, i: int, exc: Exception) -> None:
        """A frame that cannot be used: stop (``PipelineError``) or skip it with a warning."""
        msg = (
            str(exc)
            if str(exc).startswith(("frame", "/")) or "frame" in str(exc)
            else f"frame {i}: {exc}"
        )
        if not self.skip_bad_frames:
            raise PipelineError(msg) from None
        self.stats.skipped_frames += 1
        self.stats.warnings.append(msg)

    def _tick(self, stage: str, t: tuple[int, int], times: dict[str, float]) -> tuple[int, int]:
        """Add the time since ``t`` (:func:`_now`) to ``stage``: the run's totals and the
        frame's ``times`` (ms); returns the new start."""
        now = _now()
        wall = now[0] - t[0]
        self.stats.stage_ns[stage] += wall
        self.stats.stage_cpu_ns[stage] += now[1] - t[1]
        times[stage] = wall / 1e6
        return now

    # Checkpoints ----------------------------------------------------------------------------------

    @property
    def _ck_dir(self) -> Path:
        return self.out / "checkpoint"

    def _save_checkpoint(self) -> None:
        """One atomic file holds the map, the ground-truth counts and the cursor, so a crash at
        any point leaves a consistent checkpoint (``cursor.json`` is a readable copy for people)."""
        cursor = {"next_position": self.start, "indices": len(self.indices), "stats": _stats_dict(self.stats),
                  "sequence": self.cfg.data.sequence}  # fmt: skip
        arrays = map_arrays(self.map, self.gt)
        arrays["cursor"] = np.array(json.dumps(cursor))
        save_npz(self._ck_dir / "checkpoint.npz", arrays)
        with atomic_write(self._ck_dir / "cursor.json", "w") as fh:
            json.dump(cursor, fh)

    def _load_checkpoint(self) -> None:
        from evmap.mapping.map_files import load_npz
        from evmap.mapping.voxel_map import VoxelMap

        path = self._ck_dir / "checkpoint.npz"
        if not path.is_file():  # killed before the first checkpoint: nothing to resume
            self.stats.warnings.append(
                f"--resume: no checkpoint in {self._ck_dir} yet; started from the first frame"
            )
            self.resumed = False
            return
        arrays = load_npz(path)
        try:
            cursor = json.loads(str(arrays["cursor"]))
            start = int(cursor["next_position"])
        except (KeyError, json.JSONDecodeError, TypeError, ValueError):
            raise MapFileError(f"{path}: corrupt cursor") from None
        if cursor.get("sequence") != self.cfg.data.sequence:
            raise PipelineError(
                f"{path}: checkpoint is of {cursor.get('sequence')!r}, not {self.cfg.data.sequence!r}"
            )

        loaded = VoxelMap.from_arrays(part(arrays, "map/"), str(path))
        if (loaded.class_names, loaded.fusion, loaded.voxel_size_m) != (
            self.class_names,
            self.map.fusion,
            self.map.voxel_size_m,
        ):
            raise MapFileError(f"{path}: checkpoint map does not match this configuration")
        self.map = loaded
        if self.gt is not None and "gt/keys" in arrays:
            self.gt.counts = VoxelMap.from_arrays(part(arrays, "gt/"), str(path))
        stats = cursor.get("stats", {})  # counters only: this run's stage times and warnings stay
        restore_stats(
            self.stats,
            {k: v for k, v in stats.items() if k not in ("stage_ns", "stage_cpu_ns", "warnings")},
        )
        self.start = start
        self.resumed = True

    # Outputs --------------------------------------------------------------------------------------

    def _export(self) -> None:
        self.map.save(self.out / "map.npz")
        self.map.to_ply(self.out / "map.ply", with_probs=self.cfg.output.ply_with_probs)

    def _write_config(self) -> None:
        with atomic_write(self.out / "config.yaml", "w") as fh:
            fh.write(dump_config(self.cfg))

    def _write_metrics(self, wall_s: float, interrupted: bool, error: str | None = None) -> dict:
        from evmap.mapping.evaluation import evaluate_map, summary_from_sums, summary_sums

        st = self.stats
        from evmap.perception.onnx_runtime import OnnxAccelerated

        for net in (self.perceiver.segmenter, self.perceiver.alpha_net):
            for mod in net.modules() if net is not None else ():
                if isinstance(mod, OnnxAccelerated):
                    st.warnings.extend(n for n in mod.notes if n not in st.warnings)
        view = self.map.decode()
        summary = summary_from_sums(summary_sums(view))
        busy_s = sum(st.stage_ns.values()) / 1e9
        out = {
            "sequence": self.cfg.data.sequence,
            "segmenter": self.cfg.perception.segmenter,
            "evidence_calibration": getattr(self.perceiver.segmenter, "evidence_source", None),
            "labelled_by": self.labelled_by,
            "checkpoint": str(self.checkpoint_path),
            "alpha_checkpoint": self.alpha_source,
            "temperature": self.temperature,
            "frames": st.frames,
            "skipped_frames": st.skipped_frames,
            "interrupted": interrupted,
            "error": error,
            "voxels": len(view),
            "points": st.points,
            "invalid_depth_pixels": st.invalid_depth_pixels,
            "out_of_range_points": st.out_of_range_points,
            "seconds": wall_s,
            # wall clock of this run's frame loop (stages overlap: their sum is not the wall time)
            "frames_per_s": self.loop_frames / self.loop_s if self.loop_s else 0.0,
            "stage_frames_per_s": st.frames / busy_s if busy_s else 0.0,
            "stage_seconds": {s: ns / 1e9 for s, ns in st.stage_ns.items()},
            "stage_ms_per_frame": {
                s: ns / 1e6 / max(st.frames, 1) for s, ns in st.stage_ns.items()
            },
            # process CPU over wall time while each stage ran (2 = both cores busy; with
            # --overlap the other thread's work counts too; approximate: the kernel accounts
            # other threads' CPU time coarsely, so a short stage can read above the core count)
            # (null for a stage under 1 ms a frame: the CPU clock's tick would dominate)
            "stage_cores_busy": {
                s: st.stage_cpu_ns[s] / ns if ns >= 1e6 * max(st.frames, 1) else None
                for s, ns in st.stage_ns.items()
            },
            "mean_alpha": st.alpha_sum / st.alpha_count if st.alpha_count else float("nan"),
            "mean_alpha_map": st.map_alpha_sum / st.map_alpha_frames
            if st.map_alpha_frames
            else None,
            # --alpha-scales eyes: the frames the eyes found normal, also seen smaller
            "frames_seen_smaller": None
            if self.perceiver.scale_choice is None
            else self.perceiver.scale_choice.chosen,
            "mean_conflict": summary["mean_conflict"],
            "mean_ignorance": summary["mean_ignorance"],
            "mean_uncertainty": summary["mean_uncertainty"],  # deprecated name, one release
            "map_bytes": self.map.nbytes,
            "warnings": st.warnings[:50],
            "config": to_dict(self.cfg),
        }
        if self.gt is not None:
            out["map_metrics"] = evaluate_map(view, self.gt)
        out.update(self.extra_metrics)
        with atomic_write(self.out / "metrics.json", "w") as fh:
            json.dump(_finite(out), fh, indent=2)
        return out


def _now() -> tuple[int, int]:
    """``(wall ns, process CPU ns)``: the clocks a stage is timed with."""
    return time.perf_counter_ns(), time.process_time_ns()


def torch_inference():
    """torch's inference mode (thread-local: a worker thread enters it itself)."""
    import torch

    return torch.inference_mode()


def _innermost(seq):
    """The reader under wrappers such as ``CorruptedSequence`` (which keep it as ``base``)."""
    while hasattr(seq, "base"):
        seq = seq.base
    return seq


def bag_options(d) -> dict:
    """The reader options of a bag recording (``{}`` for anything else)."""
    from evmap.datasets.rosbag import is_bag

    if d.format not in (None, "rosbag") or str(d.sequence).startswith("synthetic://"):
        return {}
    if d.format is None and not is_bag(Path(d.sequence)):
        return {}
    return {"rgb_topic": d.rgb_topic, "depth_topic": d.depth_topic, "camera_info_topic": d.camera_info_topic,
            "pointcloud_topic": d.pointcloud_topic, "pose_topic": d.pose_topic, "world_frame": d.world_frame,
            "sensor_frame": d.sensor_frame, "tolerance_s": d.sync_tolerance_s}  # fmt: skip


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


def _mapped(lut: np.ndarray, labels: np.ndarray) -> np.ndarray:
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


def restore_stats(st: RunStats, values: dict) -> RunStats:
    """``st`` with the :class:`RunStats` fields named in ``values`` set (others ignored)."""
    for key, value in values.items():
        if hasattr(st, key):
            setattr(st, key, value)
    return st


def _stats_dict(st: RunStats) -> dict:
    return {
        k: v for k, v in st.__dict__.items() if k not in ("stage_ns", "stage_cpu_ns", "warnings")
    }


def _finite(obj):
    """JSON cannot hold NaN/inf: write them as null."""
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    if isinstance(obj, (float, np.floating)):
        return float(obj) if math.isfinite(obj) else None
    if isinstance(obj, np.integer):
        return int(obj)
    return obj
