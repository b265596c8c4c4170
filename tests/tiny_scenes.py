"""Tiny hand-computable RGB-D recordings for map-build tests, and what a run's rerun recording
holds (imported by test modules)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image


def write_tiny_scene(
    root: Path, evidence: list[np.ndarray], alpha: list[float]
) -> tuple[Path, Path]:
    """A 7-Scenes folder ``root/seq`` of ``len(evidence)`` 2×2 RGB-D frames at 1 m (all four
    pixels of a frame in one 0.1 m voxel, identity poses) and ``root/pred`` with each frame's
    evidence ``(3,)`` on every pixel and its α, plus ``classes.txt`` (a, b, c)."""
    seq, pred = root / "seq", root / "pred"
    seq.mkdir()
    pred.mkdir()
    np.savetxt(seq / "camera-intrinsics.txt", [[1000, 0, -10], [0, 1000, -10], [0, 0, 1]])
    for i, (e, a) in enumerate(zip(evidence, alpha)):
        stem = seq / f"frame-{i:06d}"
        Image.fromarray(np.full((2, 2, 3), 128, np.uint8)).save(f"{stem}.color.png")
        Image.fromarray(np.full((2, 2), 1000, np.uint16)).save(f"{stem}.depth.png")
        np.savetxt(f"{stem}.pose.txt", np.eye(4))
        np.savez(pred / f"frame-{i:06d}.npz", evidence=np.tile(np.asarray(e, np.float32), (2, 2, 1)),
                 alpha=np.full((2, 2), a, np.float32))  # fmt: skip
    (pred / "classes.txt").write_text("a\nb\nc\n")
    return seq, pred


def rrd_entities(rrd) -> dict[str, set[str]]:
    """Entity path → the component columns a ``.rrd`` recording logs there."""
    from rerun.chunk import RrdReader

    out: dict[str, set[str]] = {}
    for chunk in RrdReader(str(rrd)).stream():
        out.setdefault(chunk.entity_path, set()).update(chunk.to_record_batch().schema.names)
    return out
