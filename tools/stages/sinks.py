"""Stage 7, what a run leaves behind (``cfg.output``, ``cfg.rerun``): the map (``map.npz``,
``map.ply``), the resolved ``config.yaml``, ``metrics.json``, the rerun recording, and
checkpoints (``checkpoint/checkpoint.npz``: map, ground-truth counts and cursor in one atomic
file, with ``cursor.json`` a readable copy)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from evmap.base.files import atomic_write
from evmap.mapping.map_files import MapFileError, save_npz

from ..config import dump_config, to_dict
from .clock import PipelineError, finite, restore_stats, stats_dict
from .fuse import map_arrays, part


class Sinks:
    """The run's outputs in ``out``."""

    def __init__(self, cfg, out: Path) -> None:
        self.cfg, self.out = cfg, Path(out)

    def logger(self, map_trust: bool, sources: bool = False, mesh: bool = False):
        """The rerun logger (a null one without ``rrd`` or ``spawn``); ``mesh``: the run has a
        TSDF (its mesh is logged, and the voxel points only with ``map_points on``)."""
        from ..rerun_logger import make_logger

        r = self.cfg.rerun
        points = r.map_points == "on" or (r.map_points == "auto" and not mesh)
        return make_logger(r.rrd, r.spawn, r.log_depth, r.image_every, map_trust=map_trust, sources=sources,
                           mesh=mesh, points=points)  # fmt: skip

    def export(self, voxel_map) -> None:
        voxel_map.save(self.out / "map.npz")
        voxel_map.to_ply(self.out / "map.ply", with_probs=self.cfg.output.ply_with_probs)

    def write_config(self) -> None:
        with atomic_write(self.out / "config.yaml", "w") as fh:
            fh.write(dump_config(self.cfg))

    @property
    def checkpoint_dir(self) -> Path:
        return self.out / "checkpoint"

    def save_checkpoint(self, voxel_map, gt, next_position: int, n_indices: int, stats,
                        extra: dict | None = None) -> None:  # fmt: skip
        """One atomic file holds the map, the ground-truth counts, the cursor and ``extra`` (the
        TSDF's ``tsdf/…`` arrays), so a crash at any point leaves a consistent checkpoint."""
        cursor = {"next_position": next_position, "indices": n_indices, "stats": stats_dict(stats),
                  "sequence": self.cfg.data.sequence}  # fmt: skip
        arrays = map_arrays(voxel_map, gt)
        arrays["cursor"] = np.array(json.dumps(cursor))
        arrays.update(extra or {})
        save_npz(self.checkpoint_dir / "checkpoint.npz", arrays)
        with atomic_write(self.checkpoint_dir / "cursor.json", "w") as fh:
            json.dump(cursor, fh)

    def load_checkpoint(self, like):
        """``(map, gt counts or None, stats counters, next position, TSDF arrays)`` of the
        checkpoint, or None when there is none; ``like`` (an empty map of this run) must match its
        classes, rule and voxel size; the TSDF arrays are ``{}`` when it holds none."""
        from evmap.mapping.map_files import load_npz
        from evmap.mapping.voxel_map import VoxelMap

        path = self.checkpoint_dir / "checkpoint.npz"
        if not path.is_file():
            return None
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
        if (loaded.class_names, loaded.fusion, loaded.voxel_size_m) != (like.class_names, like.fusion, like.voxel_size_m):
            raise MapFileError(f"{path}: checkpoint map does not match this configuration")
        gt = VoxelMap.from_arrays(part(arrays, "gt/"), str(path)) if "gt/keys" in arrays else None
        stats = cursor.get("stats", {})  # counters only: this run's stage times and warnings stay
        counters = {k: v for k, v in stats.items() if k not in ("stage_ns", "stage_cpu_ns", "warnings")}
        return loaded, gt, counters, start, part(arrays, "tsdf/")

    def resume(self, run) -> bool:
        """``run`` (a :class:`MapBuildPipeline`) continued from its checkpoint: its map, ground
        truth, counters and next frame; False (with a warning) when there is none yet."""
        found = self.load_checkpoint(run.map)
        if found is None:  # killed before the first checkpoint: nothing to resume
            run.warn(f"--resume: no checkpoint in {self.checkpoint_dir} yet; started from the first frame")
            return False
        run.map, gt_counts, stats, run.start, tsdf = found
        run.map.set_calibration(run.calibration)  # this run's --map-calibration decodes the map
        if run.gt is not None and gt_counts is not None:
            run.gt.counts = gt_counts
        run.mesh.restore(tsdf, str(self.checkpoint_dir / "checkpoint.npz"))
        restore_stats(run.stats, stats)
        return True

    def write_metrics(self, run, wall_s: float, interrupted: bool, error: str | None = None) -> dict:
        """``metrics.json`` of ``run`` (a :class:`MapBuildPipeline`), returned as a dict."""
        from evmap.mapping.evaluation import evaluate_map, summary_from_sums, summary_sums
        from evmap.perception.onnx_runtime import OnnxAccelerated

        st, perceiver = run.stats, run.perceiver
        for net in (perceiver.segmenter, perceiver.alpha_net):
            for mod in net.modules() if net is not None else ():
                if isinstance(mod, OnnxAccelerated):
                    st.warnings.extend(n for n in mod.notes if n not in st.warnings)
        view = run.map.decode()
        summary = summary_from_sums(summary_sums(view))
        busy_s = sum(st.stage_ns.values()) / 1e9
        out = {
            "sequence": self.cfg.data.sequence,
            "segmenter": self.cfg.perception.segmenter,
            "evidence_calibration": getattr(perceiver.segmenter, "evidence_source", None),
            "labelled_by": run.labelled_by,
            "checkpoint": str(run.checkpoint_path),
            "alpha_checkpoint": run.alpha_source,
            "temperature": run.temperature,
            "references": run.map.references,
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
            "frames_per_s": run.loop_frames / run.loop_s if run.loop_s else 0.0,
            "stage_frames_per_s": st.frames / busy_s if busy_s else 0.0,
            "stage_seconds": {s: ns / 1e9 for s, ns in st.stage_ns.items()},
            "stage_ms_per_frame": {s: ns / 1e6 / max(st.frames, 1) for s, ns in st.stage_ns.items()},
            # process CPU over wall time while each stage ran (2 = both cores busy; with
            # --overlap the other thread's work counts too; approximate: the kernel accounts
            # other threads' CPU time coarsely, so a short stage can read above the core count)
            # (null for a stage under 1 ms a frame: the CPU clock's tick would dominate)
            # where perceive's time goes: input, network, alpha, evidence_rule (the Perceiver),
            # scan_reading, auditor, geometry (the stage); ms a frame over the frames perceived
            "perceive_ms_per_frame": perceiver.clock.ms_per_frame(st.frames),
            "stage_cores_busy": {
                s: st.stage_cpu_ns[s] / ns if ns >= 1e6 * max(st.frames, 1) else None
                for s, ns in st.stage_ns.items()
            },
            "mean_alpha": st.alpha_sum / st.alpha_count if st.alpha_count else float("nan"),
            "mean_alpha_map": st.map_alpha_sum / st.map_alpha_frames if st.map_alpha_frames else None,
            # an ensemble (--segmenter a+b): its networks' conflict, and each one's time a frame
            "mean_source_conflict": st.source_conflict_sum / st.source_conflict_frames
            if st.source_conflict_frames else None,
            "source_ms_per_frame": perceiver.segmenter.mean_ms() if run.perception.ensemble else None,
            # --alpha-scales eyes: the frames the eyes found normal, also seen smaller
            "frames_seen_smaller": None if perceiver.scale_choice is None else perceiver.scale_choice.chosen,
            "mean_conflict": summary["mean_conflict"],
            "mean_ignorance": summary["mean_ignorance"],
            "mean_confidence": summary["mean_confidence"],
            # what decoded each voxel's confidence: the calibration's record, or null (uncalibrated)
            "confidence_calibration": run.map.calibration.fitted_with if run.map.calibration is not None else None,
            "mean_uncertainty": summary["mean_uncertainty"],  # deprecated name, one release
            "map_bytes": run.map.nbytes,
            # --mesh: the TSDF and mesh.ply (sizes, settings, integration and extraction times)
            "mesh": run.mesh.metrics(),
            "warnings": st.warnings[:50],
            "config": to_dict(self.cfg),
        }
        if run.gt is not None:
            out["map_metrics"] = evaluate_map(view, run.gt)
        out.update(run.extra_metrics)
        with atomic_write(self.out / "metrics.json", "w") as fh:
            json.dump(finite(out), fh, indent=2)
        return out
