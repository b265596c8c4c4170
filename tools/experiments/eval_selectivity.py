"""``map-eval selectivity``: does trust stay high on clean frames of scenes and cameras it never saw,
whatever their resolution?

Clean image sets (none of them in any shipped α-Net's training frames):

- ``kitchen-test`` — 7-Scenes kitchen frames 100–149 (every 5th), 640×480: the same camera and
  scene as the α-Nets' training frames 0–99, but views they never saw;
- ``ade20k 1-5`` and ``ade20k 6-10`` — the ten ADE20K validation photos of ``ade20k-tiny``
  (512×512; rooms, streets, landscapes): other cameras, other scenes (an α-Net may train on the
  first five, never on the last five);
- ``cityscapes`` — the Cityscapes frame at 2048×1024: a car's camera, outdoors;
- ``room-dark`` — ``synthetic://room`` with near-black furniture in a dim light (640×480): clean
  pixels that look like the ``dark`` corruption.

Each image is scored at its own size and at half size (area-averaged, as a camera of half the
resolution would record it). Per set: the mean α over its images at each size, the lowest image,
and the change between the two sizes; against the trust issue's targets (mean α ≥ 0.90 per set,
sizes within 0.03).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from PIL import Image

CLEAN_TARGET = 0.90
RESOLUTION_TOLERANCE = 0.03
SCALES = (1.0, 0.5)
DARK_ROOM = "synthetic://room?furniture=dark&light=0.6&width=640&height=480&n_frames=60&seed=5"


def clean_image_sets(shared: Path) -> dict[str, list[tuple[str, np.ndarray]]]:
    """``{set: [(name, rgb (H, W, 3) uint8), …]}`` of the sets above that exist under ``shared``
    (the ``../shared`` folder); the rendered room is always there."""
    from evmap.datasets import open_sequence
    from evmap.datasets.io import read_rgb

    data = shared / "data"
    sets: dict[str, list[tuple[str, np.ndarray]]] = {}
    kitchen = data / "7scenes-redkitchen-seq01"
    if kitchen.is_dir():
        seq = open_sequence(str(kitchen))
        sets["kitchen-test"] = [
            (f"frame {i}", seq[i].rgb) for i in range(100, min(150, len(seq)), 5)
        ]
    photos = sorted((data / "ade20k-tiny").glob("*.jpg"))
    for name, part in (("ade20k 1-5", photos[:5]), ("ade20k 6-10", photos[5:])):
        if part:
            sets[name] = [(p.name, read_rgb(p)) for p in part]
    city = sorted((data / "cityscapes-frame").glob("*_leftImg8bit_full.png"))
    if city:
        sets["cityscapes"] = [(p.name, read_rgb(p)) for p in city]
    room = open_sequence(DARK_ROOM)
    sets["room-dark"] = [(f"frame {i}", room[i].rgb) for i in range(0, len(room), 10)]
    return sets


def resize(rgb: np.ndarray, scale: float) -> np.ndarray:
    """``rgb`` scaled by ``scale`` with area averaging (Pillow's box filter); 1.0 returns it."""
    if scale == 1.0:
        return rgb
    h, w = rgb.shape[:2]
    size = (max(1, round(w * scale)), max(1, round(h * scale)))
    return np.asarray(Image.fromarray(rgb).resize(size, Image.Resampling.BOX))


def mean_alpha(perceiver, rgb: np.ndarray) -> float:
    """Mean α over the pixels of one clean image, as map-build's :class:`Perceiver` computes it."""
    from evmap.datasets.frame import Frame

    return float(perceiver.perceive(Frame(index=0, timestamp_s=0.0, rgb=rgb)).alpha.mean())


def score_sets(perceiver, sets: dict[str, list[tuple[str, np.ndarray]]]) -> dict:
    """Per set and image: mean α at each of :data:`SCALES`, and the set's figures (see module)."""
    out: dict[str, dict] = {}
    for name, images in sets.items():
        rows = []
        for label, rgb in images:
            alphas = [mean_alpha(perceiver, resize(rgb, s)) for s in SCALES]
            rows.append({"image": label, "size": list(rgb.shape[1::-1]),
                         **{f"alpha_x{s:g}": a for s, a in zip(SCALES, alphas, strict=True)}})  # fmt: skip
        full = np.array([r["alpha_x1"] for r in rows])
        half = np.array([r["alpha_x0.5"] for r in rows])
        out[name] = {
            "images": rows,
            "mean_alpha": float(full.mean()),
            "mean_alpha_half_size": float(half.mean()),
            "lowest_image_alpha": float(full.min()),
            "size_change": float(abs(full.mean() - half.mean())),
            "largest_image_size_change": float(np.abs(full - half).max()),
            "meets_clean_target": bool(min(full.mean(), half.mean()) >= CLEAN_TARGET),
            "meets_resolution_target": bool(abs(full.mean() - half.mean()) <= RESOLUTION_TOLERANCE),
        }
    return out


def run(
    segmenter: str,
    alpha_checkpoints: list[str] | None,
    out_json: Path,
    shared: Path,
    models: str | None = None,
    checkpoint: str | None = None,
) -> dict:
    """Score the shipped α of ``segmenter`` (weights ``checkpoint``, as map-build takes them) or
    each of ``alpha_checkpoints`` on the clean sets; writes ``out_json`` and returns
    ``{variant: per-set figures}``."""
    from evmap.perception.observation import Perceiver

    from ..perception_loader import SegmenterOptions, load_perception

    sets = clean_image_sets(shared)
    results: dict[str, dict] = {}
    for ck in alpha_checkpoints or [None]:
        loaded = load_perception(segmenter, checkpoint, ck, SegmenterOptions(models=models))
        if loaded.alpha_net is None:
            raise ValueError(f"{ck or segmenter}: no alpha-net to score")
        if getattr(loaded.alpha_net, "uses_evidence", False):
            perceiver = Perceiver(loaded.segmenter, loaded.alpha_net, "scale", grid="network")
        else:  # the α-Net reads the image only: no need to run the segmenter
            perceiver = _ImageOnly(loaded.alpha_net)
        results[ck or loaded.alpha_source] = score_sets(perceiver, sets)
    out_json.parent.mkdir(parents=True, exist_ok=True)
    out_json.write_text(json.dumps({"segmenter": segmenter, "targets": {"clean": CLEAN_TARGET,
                        "resolution": RESOLUTION_TOLERANCE}, "results": results}, indent=2))  # fmt: skip
    return results


class _ImageOnly:
    """A stand-in :class:`Perceiver` for α-Nets that do not read the evidence: the same α as
    map-build's without running the segmenter (the evidence it would pass is unused)."""

    def __init__(self, alpha_net) -> None:
        from evmap.perception.observation import Perceiver

        self._p = Perceiver(None, alpha_net, "scale")

    def perceive(self, frame):
        import dataclasses

        h, w = frame.rgb.shape[:2]
        return self._p.perceive(dataclasses.replace(frame, evidence=np.ones((h, w, 2), np.float32)))
