"""Stage 3 and 5, trust beyond the eyes (``cfg.perception``'s trust keys).

:class:`FrameTrust` runs right after perception, on the frame: a LiDAR scan of another sensor than
the network's is trusted less (``sensor_mismatch_alpha``), and α is fused over time
(``alpha_temporal``). :class:`MapTrustStage` runs after back-projection, on the map
(``alpha_map``): what contradicts a confident, well-observed map loses weight before it is fused.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from ..config import DEFAULT_ALPHA_GRU, EYES_MARGIN
from .clock import PipelineError


class FrameTrust:
    """α after perception. ``filter`` is the temporal α filter (None: α is not fused over time);
    a distributed chunk starts it afresh with :meth:`new_filter`."""

    def __init__(self, p, perceiver) -> None:
        self.p, self.perceiver = p, perceiver
        self.filter = self.new_filter()

    def new_filter(self):
        """The temporal α filter (EMA or GRU) in its initial state, or None."""
        p = self.p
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

    def apply(self, i: int, frame, obs, mismatch):
        """The observation of frame ``i`` with its trust scaled (a scan of another sensor) and
        fused over time (the frame's depth warps the previous α into it)."""
        if mismatch is not None and self.p.sensor_mismatch_alpha < 1.0:
            # a network out of its sensor: the whole scan is trusted less
            alpha = obs.alpha * np.float32(self.p.sensor_mismatch_alpha)
            obs = self.perceiver.reobserve(obs, obs.cell_evidence, frame.noise_mask, alpha)
        if self.filter is not None:
            if frame.depth_m is None:
                raise ValueError(
                    f"frame {i}: alpha_temporal warps alpha with depth images; this frame has none (LiDAR?)"
                )
            fused = self.filter.update(obs.alpha, frame.depth_m, frame.K, frame.world_from_sensor)
            obs = self.perceiver.reobserve(obs, obs.cell_evidence, frame.noise_mask, fused)
        return obs


class MapTrustStage:
    """``alpha_map on | map-only``: each block of a camera frame against the map where its points
    fall (:class:`evmap.perception.map_trust.MapTrust`); ``trust`` is None when it is off."""

    def __init__(self, p, lidar: bool, warn: Callable[[str], None]) -> None:
        self.trust = None
        if p.alpha_map == "off":
            return
        from evmap.perception.map_trust import MapTrust

        self.trust = MapTrust(eyes_margin=None if p.alpha_map == "map-only" else EYES_MARGIN)
        if lidar:
            warn(f"alpha_map {p.alpha_map}: map-aware trust works on camera "
                 "frames; these LiDAR scans are fused without it")  # fmt: skip

    def applies(self, frame, rows) -> bool:
        return self.trust is not None and frame.depth_m is not None and len(rows) > 0

    def apply(self, voxel_map, frame, obs, points_world, table, rows):
        """``(table, row_alpha, mean map trust)``: the BPA table with each row tempered by what
        the map says of its block (rows are pixels, or the network's cells)."""
        from evmap.perception.map_trust import block_cells

        mt = self.trust
        grid = None if obs.cells is None else obs.cell_bpa.shape[:2]
        cells, n_cells = block_cells(frame.depth_m.shape, mt.block, grid)
        # what the eyes think of the frame, where map trust asks them (of the α at its own size)
        distrust = None
        if mt.eyes_margin is not None:
            distrust = obs.eyes_distrust
            if distrust is None:
                distrust = 1.0 - float(np.mean(obs.alpha))
        table = mt.discount(voxel_map, points_world, table, rows, cells, n_cells, distrust)
        return table, mt.row_alpha, mt.last["mean_alpha_map"]
