"""``MapBuildPipeline``: map-build's stages run in order over a recording (:mod:`evmap.tools.stages`).

``run()`` reads as the table of contents: open the stages, fuse every frame, export the map,
write the resolved config and ``metrics.json``. A frame goes source → perceive → frame trust →
back-project → map trust → fuse → the rerun view; with ``perception.overlap`` the next frame is
loaded and perceived on a worker thread while this one is fused. Checkpoints are written every
``checkpoint_every`` frames and on SIGINT/SIGTERM; ``resume=True`` continues from them.
"""

from __future__ import annotations

import signal
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path

from evmap.datasets import DatasetError

from .config import BuildConfig
from .stages.clock import STAGES, Interrupted, PipelineError, RunStats, StageClock, now
from .stages.fuse import BackProjection, FuseStage, resolve_calibration
from .stages.mesh import MeshStage
from .stages.overlap import frames_ahead, torch_inference
from .stages.perceive import PerceiveStage
from .stages.sinks import Sinks
from .stages.source import FrameSource
from .stages.trust import FrameTrust, MapTrustStage

__all__ = ["STAGES", "Interrupted", "MapBuildPipeline", "PipelineError", "RunStats", "torch_inference"]


class MapBuildPipeline:
    """Builds a map as configured. ``progress`` receives ``(done, total, frames_per_s, map_mb)``.

    ``perception_cache``: networks loaded by an earlier pipeline of the same process (a distributed
    worker maps several sequences with one copy of the model); KISS-ICP poses go to
    ``OUT/poses_name``.
    """

    def __init__(self, cfg: BuildConfig, resume: bool = False, skip_bad_frames: bool = False,
                 progress: Callable[[int, int, float, float], None] | None = None,
                 perception_cache: dict | None = None, poses_name: str = "poses.txt") -> None:  # fmt: skip
        self.cfg, self.resume, self.skip_bad_frames, self.progress = cfg, resume, skip_bad_frames, progress
        self.out = Path(cfg.output.out_dir)
        self.clock = StageClock(RunStats())
        self.source = FrameSource(cfg.data, self.out, self.warn, poses_name)
        self.perception = PerceiveStage(cfg.perception, self.source, self.warn, perception_cache)
        self.sinks = Sinks(cfg, self.out)
        self.mesh = MeshStage(cfg, self.warn)
        self.extra_metrics: dict = {}  # fields a wrapper (the distributed build) adds to metrics.json
        self._stop_signal: int | None = None
        self.loop_s, self.loop_frames = 0.0, 0  # wall time of the frame loop, frames it fused
        # the stage times (ms) of the last fused frames, for map-bench's medians
        self.frame_stage_ms: deque[dict[str, float]] = deque(maxlen=10_000)
        self._t_loop = time.perf_counter()

    @property
    def stats(self) -> RunStats:
        """The run's counters (a distributed chunk swaps in fresh ones: the clock follows)."""
        return self.clock.stats

    @stats.setter
    def stats(self, value: RunStats) -> None:
        self.clock.stats = value

    def warn(self, message: str) -> None:
        """A warning of this run (``metrics.json → warnings``; printed by map-build)."""
        self.stats.warnings.append(message)

    # Public interface ---------------------------------------------------------------------------

    def run(self) -> dict:
        """Build, export and report; returns the metrics written to ``metrics.json``."""
        self.out.mkdir(parents=True, exist_ok=True)
        self._open()
        self.sinks.write_config()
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
        metrics = self.sinks.write_metrics(self, wall, interrupted, str(error) if error else None)
        if interrupted:
            raise Interrupted(
                f"interrupted by signal {self._stop_signal}; map of {self.stats.frames} frames saved to {self.out}"
            )
        if error is not None:
            raise PipelineError(f"{error} (map of the {self.stats.frames} frames before it saved to {self.out})")
        return metrics

    def backproject(self, frame):
        """The frame's points in the world as the map fuses them (:class:`BackProjection`)."""
        return self.backprojection(frame)

    # Opening the stages -------------------------------------------------------------------------

    def _open(self) -> None:
        from evmap.mapping.voxel_map import palette_for

        src, pc = self.source, self.perception
        src.open()
        pc.open()
        for name in ("class_names", "perceiver", "labelled_by", "checkpoint_path", "alpha_source", "temperature"):
            setattr(self, name, getattr(pc, name))
        self.frame_trust = FrameTrust(self.cfg.perception, pc.perceiver)
        self.map_trust_stage = MapTrustStage(self.cfg.perception, src.lidar, self.warn)
        self.map_trust = self.map_trust_stage.trust
        self.backprojection = BackProjection(self.cfg.mapping)
        seq_names = tuple(getattr(src.sequence, "class_names", ()) or ())
        ensemble = pc.ensemble
        self.fusion = FuseStage(self.cfg.mapping, self.class_names, self.labelled_by, seq_names,
                                ensemble or pc.auditor is not None)  # fmt: skip
        self.fusion.references = pc.references  # saved in map.npz: another run can be handed them
        self.map, self.gt = self.fusion.new_map(), self.fusion.new_ground_truth()
        self.calibration = resolve_calibration(self.cfg.mapping, pc.kind, self.class_names, self.warn)
        self.map.set_calibration(self.calibration)
        for w in self.fusion.label_warnings(seq_names, src.first):
            self.warn(w)
        self.palette = palette_for(self.class_names)
        self.mesh.open(src)
        self.start = 0
        if self.resume:
            self._load_checkpoint()
        self.logger = self.sinks.logger(map_trust=self.map_trust is not None, sources=ensemble,
                                        mesh=self.mesh.active)  # fmt: skip
        self.logger.log_static(self.class_names, self.palette)

    # The frame loop -------------------------------------------------------------------------------

    def _run_pipeline(self) -> None:
        import torch

        previous = {s: signal.signal(s, self._on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
        every, max_voxels = self.cfg.output.checkpoint_every, self.cfg.mapping.max_voxels
        t_start, frames0 = time.perf_counter(), self.stats.frames
        self._t_loop = t_start
        try:
            with torch.inference_mode(), self._frames_ahead() as ahead:
                for pos in range(self.start, len(self.source.indices)):
                    if self._stop_signal is not None:
                        raise Interrupted
                    ahead(pos)
                    self.start = pos + 1
                    if every and self.start % every == 0:
                        self._save_checkpoint()
                    if max_voxels and len(self.map) >= max_voxels:
                        self.warn(f"stopped after frame {self.source.indices[pos]}: the map holds {len(self.map)} voxels "
                                  f"(max_voxels {max_voxels}); the map so far is kept")  # fmt: skip
                        break
                    if self.progress is not None:
                        rate = self.start / max(time.perf_counter() - t_start, 1e-9)
                        self.progress(self.start, len(self.source.indices), rate, self.map.nbytes / 2**20)
        finally:
            self.loop_s += time.perf_counter() - t_start
            self.loop_frames += self.stats.frames - frames0
            for s, h in previous.items():
                signal.signal(s, h)
        last = self.source.indices[max(self.start - 1, 0)] if self.source.indices else 0
        self.logger.log_map(last, self.map, final=True)
        if self.mesh.active and self.logger.wants_mesh:
            self.logger.log_mesh(last, self.mesh.mesh(self.map), final=True)

    def _frames_ahead(self):
        return frames_ahead(self.source.indices, self.cfg.perception.overlap == "on", self._perceive_loaded, self._fuse,
                            self._process, self._bad_frame, self._load)  # fmt: skip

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
        """Load frame ``i``, perceive it, trust it and back-project it: ``(frame, observation,
        stage times, (back-projection, BPA table, rows, α))``. Touches neither the map nor the
        logger, so it may run on a worker thread ahead of :meth:`_fuse`, in frame order."""
        return self._perceive_loaded(i, self._load(i), keep)

    def _load(self, i: int) -> tuple:
        """Frame ``i`` as read (with its saved prediction when replayed) and its stage times:
        ``(frame, times)``; in frame order, on a worker thread when ``overlap`` is on."""
        times: dict[str, float] = {}
        t = now()
        frame = self.perception.replay(self.source.load(i))
        self.clock.tick("load", t, times)
        return frame, times

    def _perceive_loaded(self, i: int, loaded: tuple, keep: bool = True) -> tuple:
        """:meth:`_perceive` of frame ``i`` already read (``loaded``: :meth:`_load`'s)."""
        frame, times = loaded
        t = now()
        frame, obs, mismatch = self.perception.perceive(i, frame)
        obs = self.frame_trust.apply(i, frame, obs, mismatch)
        if keep:
            self.perception.save(frame, obs)
        t = self.clock.tick("perceive", t, times)
        # the frame's points and their rows in the observation's BPA table: they need no map,
        # so they are computed here, beside the fusion of the frame before
        bp = self.backproject(frame)
        placed = (bp, *obs.table(bp.pixel_index))
        self.clock.tick("backproject", t, times)
        return frame, obs, times, placed

    def _fuse(self, i: int, frame, obs, times: dict[str, float], placed: tuple) -> None:
        """Let the map judge frame ``i`` and fuse it (main thread); ``times``: the frame's stage
        times so far (ms), completed here; ``placed``: its back-projection and BPA table rows
        (:meth:`_perceive_loaded`)."""
        st, clock = self.stats, self.clock
        bp, table, rows, alpha = placed
        t = now()
        row_alpha, scalars = None, {}
        if self.map_trust_stage.applies(frame, rows):
            table, row_alpha, mean_map = self.map_trust_stage.apply(self.map, frame, obs, bp.points_world, table, rows)
            st.map_alpha_sum += mean_map
            st.map_alpha_frames += 1
            scalars = {"mean_alpha_map": mean_map}
            t = clock.tick("map_trust", t, times)
        else:  # not timed: a thread switch here would read as map trust's time
            times["map_trust"] = 0.0
        self.mesh.integrate(frame)  # before the map: a frame the TSDF refuses leaves both untouched
        self.fusion.fuse(self.map, self.gt, frame, bp, table, rows, alpha, st, obs.source_conflict)
        t = clock.tick("integrate", t, times)
        if obs.source_conflict is not None:
            st.source_conflict_sum += float(obs.source_conflict.mean())
            st.source_conflict_frames += 1
            scalars["mean_source_conflict"] = float(obs.source_conflict.mean())
        st.alpha_sum += float(obs.alpha.sum())
        st.alpha_count += int(obs.alpha.size)
        fps = st.frames / max(time.perf_counter() - self._t_loop, 1e-9)
        self.logger.log_frame(frame, obs, {"mean_alpha": float(obs.alpha.mean()), "voxels": float(len(self.map)),
                                           "map_mb": self.map.nbytes / 2**20, "frames_per_s": fps, **scalars},
                              row_alpha)  # fmt: skip
        if st.frames % self.cfg.rerun.map_every == 0:
            self.logger.log_map(i, self.map)
        if self.mesh.active and self.logger.wants_mesh and st.frames % self.cfg.rerun.mesh_every == 0:
            self.logger.log_mesh(i, self.mesh.mesh(self.map))
        clock.tick("log", t, times)
        self.frame_stage_ms.append(times)

    def _bad_frame(self, i: int, exc: Exception) -> None:
        """A frame that cannot be used: stop (``PipelineError``) or skip it with a warning."""
        msg = str(exc) if str(exc).startswith(("frame", "/")) or "frame" in str(exc) else f"frame {i}: {exc}"
        if not self.skip_bad_frames:
            raise PipelineError(msg) from None
        self.stats.skipped_frames += 1
        self.warn(msg)

    # Outputs --------------------------------------------------------------------------------------

    def _save_checkpoint(self) -> None:
        self.sinks.save_checkpoint(self.map, self.gt, self.start, len(self.source.indices), self.stats,
                                   self.mesh.arrays())  # fmt: skip

    def _load_checkpoint(self) -> None:
        self.resumed = self.sinks.resume(self)

    def _export(self) -> None:
        self.sinks.export(self.map)
        self.mesh.export(self.map, self.out)

