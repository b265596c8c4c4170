"""Stage 6b, the surface (``cfg.mesh``): a TSDF integrated from the same depth, poses and valid
pixels as the evidence (:mod:`evmap.mapping.tsdf`), and the semantic mesh extracted from it with
the map's voxels on its vertices (:mod:`evmap.mapping.mesh`), written as ``mesh.ply`` beside
``tsdf.npz`` (the volume, for ``map-export mesh`` and ``map-merge``)."""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

#: The run's TSDF beside ``map.npz``.
TSDF_FILE = "tsdf.npz"
MESH_FILE = "mesh.ply"


class MeshStage:
    """The run's TSDF (None unless ``--mesh`` on RGB-D input) and the last mesh extracted."""

    def __init__(self, cfg, warn: Callable[[str], None]) -> None:
        self.c, self.m, self.warn = cfg.mesh, cfg.mapping, warn
        self.volume = None
        self.integrate_s, self.extract_s, self.extractions, self.integrated = 0.0, 0.0, 0, 0
        self.last_extract_s: float | None = None
        self._cached: tuple[tuple, object] | None = None
        self.written: dict | None = None

    @property
    def active(self) -> bool:
        return self.volume is not None

    def open(self, source) -> None:
        """A fresh TSDF when ``--mesh`` is asked for and the input has depth images; LiDAR-only
        input gets a warning and no mesh."""
        from evmap.mapping.tsdf import TSDFVolume

        if not self.c.mesh:
            return
        if source.lidar:
            self.warn("--mesh needs depth images: this recording is LiDAR-only, so no mesh is written "
                      "(the voxel map is)")  # fmt: skip
            return
        self.volume = TSDFVolume(self.c.mesh_voxel_size_m, self.c.mesh_truncation_m, self.m.max_depth_m)

    def reset(self) -> None:
        """An empty TSDF of the same settings (a distributed chunk's own)."""
        from evmap.mapping.tsdf import TSDFVolume

        if self.volume is not None:
            self.volume = TSDFVolume(self.volume.voxel_size_m, self.volume.truncation_m, self.volume.max_depth_m)
            self._cached = None

    def adopt(self, arrays: dict[str, np.ndarray], where: str) -> None:
        """Take the TSDF of ``arrays`` (:meth:`TSDFVolume.to_arrays`; the merged chunks')."""
        from evmap.mapping.tsdf import TSDFVolume

        self.volume, self._cached = TSDFVolume.from_arrays(arrays, where), None

    def integrate(self, frame) -> None:
        """Fuse the frame's depth: the pixels the evidence back-projects (finite, within
        ``[min_depth_m, max_depth_m]``), at full resolution."""
        if self.volume is None or frame.depth_m is None:
            return
        t = time.perf_counter()
        d = frame.depth_m
        with np.errstate(invalid="ignore"):
            valid = np.isfinite(d) & (d >= self.m.min_depth_m) & (d <= self.m.max_depth_m)
        rgb = frame.rgb if frame.rgb is not None and frame.rgb.shape[:2] == d.shape else None  # else grey
        try:
            self.volume.integrate(d, frame.K, frame.world_from_sensor, rgb, valid)
        except ValueError as exc:
            raise ValueError(f"frame {frame.index}: TSDF: {exc}") from None
        self.integrate_s += time.perf_counter() - t
        self.integrated += 1

    def mesh(self, voxel_map):
        """The semantic mesh of the TSDF and ``voxel_map`` now (extracted once per state)."""
        from evmap.mapping.mesh import mesh_of

        state = (self.volume.frames, len(voxel_map), id(voxel_map))
        if self._cached is not None and self._cached[0] == state:
            return self._cached[1]
        t = time.perf_counter()
        out = mesh_of(self.volume, voxel_map, self.c.mesh_min_weight)
        self.last_extract_s = time.perf_counter() - t
        self.extract_s += self.last_extract_s
        self.extractions += 1
        self._cached = (state, out)
        return out

    # Checkpoints and outputs ------------------------------------------------------------------------

    def arrays(self) -> dict[str, np.ndarray]:
        """The TSDF as ``tsdf/…`` entries of a checkpoint (none without a TSDF)."""
        if self.volume is None:
            return {}
        return {f"tsdf/{k}": v for k, v in self.volume.to_arrays().items()}

    def restore(self, arrays: dict[str, np.ndarray], where: str) -> None:
        """Continue from a checkpoint's ``tsdf/…`` entries (``arrays``, the prefix taken off)."""
        from evmap.mapping.tsdf import TSDFVolume

        from .clock import PipelineError

        if self.volume is None:
            return
        if not arrays:
            raise PipelineError(f"{where}: the checkpoint holds no TSDF (it was written without --mesh); "
                                "resume without --mesh, or start afresh")  # fmt: skip
        loaded = TSDFVolume.from_arrays(arrays, where)
        if not loaded.same_settings(self.volume):
            raise PipelineError(f"{where}: the checkpoint's TSDF (voxel {loaded.voxel_size_m:g} m, truncation "
                                f"{loaded.truncation_m:g} m) does not match this configuration")  # fmt: skip
        self.volume = loaded

    def export(self, voxel_map, out: Path) -> None:
        """Write ``tsdf.npz`` and ``mesh.ply`` (a warning instead of an empty mesh)."""
        from evmap.mapping.map_files import save_npz

        if self.volume is None:
            return
        save_npz(Path(out) / TSDF_FILE, self.volume.to_arrays())
        mesh = self.mesh(voxel_map)
        if len(mesh.triangles) == 0:
            self.warn(f"--mesh: the TSDF holds no surface ({self.volume.frames} frames integrated, none with "
                      "valid depth in range?); no mesh.ply written (the voxel map is)")  # fmt: skip
            self.written = {"vertices": 0, "triangles": 0}
            return
        mesh.to_ply(Path(out) / MESH_FILE, self.c.mesh_colors, self.c.mesh_with_probs)
        self.written = {"vertices": len(mesh), "triangles": int(len(mesh.triangles)),
                        "observed_vertices": float(mesh.observed.mean())}  # fmt: skip

    def metrics(self) -> dict | None:
        """``metrics.json → mesh``: sizes, settings and times (None without a TSDF)."""
        if self.volume is None:
            return None
        return {
            **(self.written or {}),
            "tsdf_voxel_size_m": self.volume.voxel_size_m,
            "truncation_m": self.volume.truncation_m,
            "tsdf_blocks": len(self.volume),
            "tsdf_bytes": self.volume.nbytes,
            # this process's frames (a resumed run: since the resume)
            "integrate_ms_per_frame": 1e3 * self.integrate_s / self.integrated if self.integrated else None,
            "extract_s": self.last_extract_s,
            "extractions": self.extractions,
        }
