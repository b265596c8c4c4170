"""``map-eval selectivity``: does trust stay high on clean frames of scenes and cameras it never saw,
whatever their resolution?

Clean image sets (none of them in any shipped α-Net's training frames):

- ``kitchen-test`` — 7-Scenes kitchen frames 100–149 (every 5th), 640×480: the same camera and
  scene as the α-Nets' training frames 0–99, but views they never saw;
- ``ade20k 1-5`` and ``ade20k 6-10`` — the ten ADE20K validation photos of ``ade20k-tiny``
  (512×512; rooms, streets, landscapes): other cameras, other scenes (an α-Net may train on the
  first five, never on the last five);
- ``cityscapes`` — the Cityscapes frame at 2048×1024: a car's camera, outdoors;
- ``replica`` — every 4th of the 41 Replica office_0 frames (1200×680): a rendered camera indoors;
- ``room-dark`` — ``synthetic://room`` with near-black furniture in a dim light (640×480): clean
  pixels that look like the ``dark`` corruption.

Each image is scored at its own size, at half and at quarter size (area-averaged, as a camera of
that resolution would record it). Per set: the mean α over its images at each size, the lowest
image, and the largest change from the full size; against the trust issue's targets (mean α ≥ 0.90
per set at full and half size, every size within 0.03 of the full size's).

With ``scale_choice`` (``map-eval selectivity --alpha-scales eyes``) each image-only α-Net is
also scored as ``--alpha-scales eyes`` fuses it (:mod:`evmap.perception.scale_choice`): the two
recordings run frame by frame in their order (kitchen 100–149, the room's 0–59; a fresh choice
per size) and are scored on the same frames as above; a photo is a recording of one frame, which
keeps the α at its own size.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from PIL import Image

CLEAN_TARGET = 0.90
RESOLUTION_TOLERANCE = 0.03
SCALES = (1.0, 0.5, 0.25)
DARK_ROOM = "synthetic://room?furniture=dark&light=0.6&width=640&height=480&n_frames=60&seed=5"


def clean_recordings(shared: Path) -> dict[str, tuple[list[tuple[str, np.ndarray]], int]]:
    """``{set: ([(name, rgb), …] every frame in order, step)}`` of the two recordings above
    (the kitchen where ``shared`` has it); their image sets take every ``step``-th frame."""
    from evmap.datasets import open_sequence

    out = {}
    kitchen = shared / "data" / "7scenes-redkitchen-seq01"
    if kitchen.is_dir():
        seq = open_sequence(str(kitchen))
        out["kitchen-test"] = (
            [(f"frame {i}", seq[i].rgb) for i in range(100, min(150, len(seq)))],
            5,
        )
    room = open_sequence(DARK_ROOM)
    out["room-dark"] = ([(f"frame {i}", room[i].rgb) for i in range(len(room))], 10)
    replica = sorted((shared / "data" / "replica-office0-sem").glob("frame-*.color.jpg"))
    if replica:
        from evmap.datasets.frame_files import read_rgb

        out["replica"] = ([(p.name, read_rgb(p)) for p in replica], 4)
    return out


def clean_image_sets(
    shared: Path, recordings: dict | None = None
) -> dict[str, list[tuple[str, np.ndarray]]]:
    """``{set: [(name, rgb (H, W, 3) uint8), …]}`` of the sets above that exist under ``shared``
    (the ``../shared`` folder); the rendered room is always there. ``recordings``: those of
    :func:`clean_recordings`, if already read."""
    from evmap.datasets.frame_files import read_rgb

    data = shared / "data"
    recordings = clean_recordings(shared) if recordings is None else recordings
    sets: dict[str, list[tuple[str, np.ndarray]]] = {}
    if "kitchen-test" in recordings:
        frames, step = recordings["kitchen-test"]
        sets["kitchen-test"] = frames[::step]
    photos = sorted((data / "ade20k-tiny").glob("*.jpg"))
    for name, part in (("ade20k 1-5", photos[:5]), ("ade20k 6-10", photos[5:])):
        if part:
            sets[name] = [(p.name, read_rgb(p)) for p in part]
    city = sorted((data / "cityscapes-frame").glob("*_leftImg8bit_full.png"))
    if city:
        sets["cityscapes"] = [(p.name, read_rgb(p)) for p in city]
    for name in ("replica", "room-dark"):
        if name in recordings:
            frames, step = recordings[name]
            sets[name] = frames[::step]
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
        out[name] = _set_figures(rows)
    return out


def _score_per_size(sets: dict, recordings: dict, photo, recording) -> dict:
    """Per set, each image's mean α at each of :data:`SCALES` and the set's figures, the sets of
    ``recordings`` (:func:`clean_recordings`) as recordings, every other image (a photo) as a
    recording of one frame: ``photo(rgb)`` is a photo's mean α at one size, ``recording(frames,
    step)`` ``(alphas, extras)``: the mean α of every ``step``-th of a recording's ``frames`` at one
    size (in order) and figures to add to the set's, keyed by the size's suffix."""
    out: dict[str, dict] = {}
    for name, images in sets.items():
        frames, step = recordings.get(name, (None, 1))
        rows = [{"image": label, "size": list(rgb.shape[1::-1])} for label, rgb in images]
        extras: dict = {}
        for s in SCALES:
            key = f"alpha_x{s:g}"
            if frames is None:  # photos: each a recording of one frame
                alphas, more = [photo(resize(rgb, s)) for _, rgb in images], {}
            else:
                alphas, more = recording([resize(rgb, s) for _, rgb in frames], step)
            for row, a in zip(rows, alphas, strict=True):
                row[key] = a
            extras.update({f"{k}_x{s:g}": v for k, v in more.items()})
        out[name] = {**_set_figures(rows), **extras}
    return out


def score_sets_choosing_scales(net, sets: dict, recordings: dict) -> dict:
    """:func:`score_sets` for α-Net ``net`` (image-only) as ``--alpha-scales eyes`` fuses it:
    the sets of ``recordings`` (:func:`clean_recordings`) run frame by frame, a fresh choice per
    size, scored on their image set's frames; every other image alone. Each set's figures also
    count the scored images the eyes took smaller (``seen_smaller_x1``, ``seen_smaller_x0.5``)."""
    from evmap.perception.scale_choice import ScaleChoice

    def choosing():
        return _ImageOnly(net, ScaleChoice(net))

    def recording(frames, step):
        p, taken, alphas = choosing(), 0, []
        for j, rgb in enumerate(frames):
            before = p.choice.chosen
            a = mean_alpha(p, rgb)
            if j % step == 0:
                alphas.append(a)
                taken += p.choice.chosen > before
        return alphas, {"seen_smaller": taken}

    out = _score_per_size(sets, recordings, lambda rgb: mean_alpha(choosing(), rgb), recording)
    for name, figures in out.items():  # a photo is never seen smaller
        for s in SCALES:
            figures.setdefault(f"seen_smaller_x{s:g}", 0)
    return out


def score_sets_with_reference(net, sets: dict, recordings: dict, training: dict) -> dict:
    """:func:`score_sets` for α-Net ``net`` as ``--alpha-reference recording`` fuses it
    (:mod:`evmap.perception.alpha_reference`): each set of ``recordings`` is a recording whose
    reference is read off its sampled frames at each size; every other image (a photo) is a
    recording of one frame, its own reference. Each set's figures also give the mean α of the
    reference's samples under the fixed α-Net (``reference_fixed_alpha_x1``)."""
    import torch
    from evmap.perception.alpha_reference import ReferencedAlpha, sample_positions
    from evmap.perception.segmenter import make_input

    def x_of(rgb):
        return make_input(torch.tensor(rgb)[None])

    def referenced(frames):  # [rgb] of one recording, in order
        ra = ReferencedAlpha(net, training)
        positions = sample_positions(len(frames))
        ra.build(((j, x_of(frames[j])) for j in positions), len(positions))
        return ra

    def recording(frames, step):
        ra = referenced(frames)
        alphas = [float(ra(x_of(rgb), j).mean()) for j, rgb in enumerate(frames) if j % step == 0]
        return alphas, {"reference_fixed_alpha": ra.reference.alpha_fixed}

    with torch.inference_mode():
        return _score_per_size(sets, recordings, lambda rgb: float(referenced([rgb])(x_of(rgb), 0).mean()),
                               recording)  # fmt: skip


def _set_figures(rows: list[dict]) -> dict:
    """A set's figures (see the module docstring) from its images' ``alpha_x1``, ``alpha_x0.5``
    and ``alpha_x0.25``."""
    full = np.array([r["alpha_x1"] for r in rows])
    half = np.array([r["alpha_x0.5"] for r in rows])
    smaller = [np.array([r[f"alpha_x{s:g}"] for r in rows]) for s in SCALES[1:]]
    change = max(abs(full.mean() - a.mean()) for a in smaller)
    return {
        "images": rows,
        "mean_alpha": float(full.mean()),
        "mean_alpha_half_size": float(half.mean()),
        "mean_alpha_quarter_size": float(smaller[-1].mean()),
        "lowest_image_alpha": float(full.min()),
        "size_change": float(change),
        "largest_image_size_change": float(max(np.abs(full - a).max() for a in smaller)),
        "meets_clean_target": bool(min(full.mean(), half.mean()) >= CLEAN_TARGET),
        "meets_resolution_target": bool(change <= RESOLUTION_TOLERANCE),
    }


def run(
    segmenter: str,
    alpha_checkpoints: list[str] | None,
    out_json: Path,
    shared: Path,
    models: str | None = None,
    checkpoint: str | None = None,
    scale_choice: bool = False,
) -> dict:
    """Score the shipped α of ``segmenter`` (weights ``checkpoint``, as map-build takes them) or
    each of ``alpha_checkpoints`` on the clean sets — with ``scale_choice`` each image-only one
    also as ``--alpha-scales eyes`` fuses it (variant ``SOURCE + eyes' scales``); writes
    ``out_json`` and returns ``{variant: per-set figures}``."""
    from evmap.perception.perceiver import Perceiver

    from ..perception_loader import SegmenterOptions, load_perception

    recordings = clean_recordings(shared)
    sets = clean_image_sets(shared, recordings)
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
        training = _training_statistics(ck or loaded.alpha_source)
        if training is not None and not getattr(loaded.alpha_net, "uses_evidence", False):
            results[f"{ck or loaded.alpha_source} + recording reference"] = score_sets_with_reference(
                loaded.alpha_net, sets, recordings, training
            )
        if scale_choice and not getattr(loaded.alpha_net, "uses_evidence", False):
            results[f"{ck or loaded.alpha_source} + eyes' scales"] = score_sets_choosing_scales(
                loaded.alpha_net, sets, recordings
            )
    out_json.parent.mkdir(parents=True, exist_ok=True)
    out_json.write_text(json.dumps({"segmenter": segmenter, "targets": {"clean": CLEAN_TARGET,
                        "resolution": RESOLUTION_TOLERANCE}, "results": results}, indent=2))  # fmt: skip
    return results


def _training_statistics(source: str):
    """The training camera's statistics of an α checkpoint as map-build finds them, or None."""
    from evmap.perception.alpha_reference import load_training_statistics

    from ..config import alpha_statistics_for

    path = alpha_statistics_for(source)
    return None if path is None else load_training_statistics(path)


class _ImageOnly:
    """A stand-in :class:`Perceiver` for α-Nets that do not read the evidence: the same α as
    map-build's without running the segmenter (the evidence it would pass is unused)."""

    def __init__(self, alpha_net, choice=None) -> None:
        from evmap.perception.perceiver import Perceiver

        self.choice = choice  # a ScaleChoice: frames must come in their recording's order
        self._p = Perceiver(None, alpha_net, "scale", scale_choice=choice)

    def perceive(self, frame):
        import dataclasses

        h, w = frame.rgb.shape[:2]
        return self._p.perceive(dataclasses.replace(frame, evidence=np.ones((h, w, 2), np.float32)))
