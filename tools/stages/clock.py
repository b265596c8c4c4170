"""A run's counters and the clock its stages are timed with."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

#: The timed stages, as ``metrics.json → stage_ms_per_frame`` names them.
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
    source_conflict_sum: float = 0.0  # per frame: mean conflict of an ensemble's networks
    source_conflict_frames: int = 0
    stage_ns: dict[str, int] = field(default_factory=lambda: dict.fromkeys(STAGES, 0))
    stage_cpu_ns: dict[str, int] = field(default_factory=lambda: dict.fromkeys(STAGES, 0))
    """Process CPU time (all threads) while each stage ran: ``cpu / wall`` = cores it kept busy."""
    warnings: list[str] = field(default_factory=list)


def now() -> tuple[int, int]:
    """``(wall ns, process CPU ns)``: the clocks a stage is timed with."""
    return time.perf_counter_ns(), time.process_time_ns()


class StageClock:
    """Adds each stage's wall and CPU time to the run's :class:`RunStats` (``stats`` may be
    swapped for a fresh one between chunks) and to the frame's own times (ms)."""

    def __init__(self, stats: RunStats) -> None:
        self.stats = stats

    def tick(self, stage: str, t: tuple[int, int], times: dict[str, float]) -> tuple[int, int]:
        """Add the time since ``t`` (:func:`now`) to ``stage``; returns the new start."""
        t1 = now()
        wall = t1[0] - t[0]
        self.stats.stage_ns[stage] += wall
        self.stats.stage_cpu_ns[stage] += t1[1] - t[1]
        times[stage] = wall / 1e6
        return t1


def restore_stats(st: RunStats, values: dict) -> RunStats:
    """``st`` with the :class:`RunStats` fields named in ``values`` set (others ignored)."""
    for key, value in values.items():
        if hasattr(st, key):
            setattr(st, key, value)
    return st


def stats_dict(st: RunStats) -> dict:
    """The counters of ``st`` (no stage times, no warnings), as a checkpoint's cursor keeps them."""
    return {
        k: v for k, v in st.__dict__.items() if k not in ("stage_ns", "stage_cpu_ns", "warnings")
    }


def finite(obj):
    """JSON cannot hold NaN/inf: write them as null."""
    if isinstance(obj, dict):
        return {k: finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [finite(v) for v in obj]
    if isinstance(obj, (float, np.floating)):
        return float(obj) if math.isfinite(obj) else None
    if isinstance(obj, np.integer):
        return int(obj)
    return obj
