"""``map-eval consistency SEQ --segmenter a,b,a+b``: label-free cross-view consistency of networks
(and ensembles) on a posed RGB-D recording.

Every ``pixel_step``-th pixel with valid depth of each frame is kept with its label (the argmax of
the network's logits, or of an ensemble's combined evidence) and its 5 cm voxel; a pixel
*disagrees* when its label is not the majority label the other frames give its voxel (each other
frame votes once, with its own majority there), counted over the pixels two or more other frames
see (:func:`evmap.perception.evidence_calibration.other_view_labels`). Lower is more consistent;
consistent is not right (a network that calls everything "wall" never disagrees), so this stands
beside the labelled benchmark, not in its place. The networks run at their own grid and are read
at the image's pixels; the depth's geometry source is not part of this figure.
"""

from __future__ import annotations


class _Logits:
    """``collect`` reads ``logits(x)``: the segmenter's output (an ensemble's: evidence)."""

    def __init__(self, segmenter) -> None:
        self.segmenter = segmenter

    def logits(self, x):
        import torch

        with torch.no_grad():
            return self.segmenter(x)


def parse_frames(text: str | None, n: int) -> list[int]:
    """``START:STOP`` (either may be empty; :func:`evmap.datasets.parse_frame_range`) → the frame
    indices of a recording of ``n`` frames."""
    from evmap.datasets import parse_frame_range

    start, stop = parse_frame_range(text)
    picked = list(range(n))[start:stop]
    if not picked:
        raise ValueError(f"--frames {text}: no frames of the {n}")
    return picked


def run(sequence: str, segmenters: list[str], frames: str | None = None, pixel_step: int = 8,
        models: str | None = None, reliability: list[str] | None = None) -> dict:  # fmt: skip
    """Each segmenter's share of pixels disagreeing with the other views (module docstring).

    ``reliability``: ``NAME=R`` items (map-build's ``--source-reliability``); an ensemble holding
    NAME is scored once per R given for it (a sweep), as ``ENSEMBLE NAME=R``."""
    from evmap.datasets import open_sequence
    from evmap.perception.evidence_calibration import collect, other_view_labels

    from ..perception_loader import SegmenterOptions, load_segmenter

    seq = open_sequence(sequence)
    picked = parse_frames(frames, len(seq))
    rows = {}
    runs = []
    for name in segmenters:
        swept = [x for x in reliability or [] if x.split("=")[0].strip() in name.split("+") and "+" in name]
        runs += [(f"{name} {x}", name, (x,)) for x in swept] or [(name, name, ())]
    for label, name, rel in runs:
        seg = load_segmenter(name, None, SegmenterOptions(models=models, source_reliability=rel))[0]
        s = collect(_Logits(seg), seq, picked, pixel_step=pixel_step)
        other = other_view_labels(s)
        seen = other >= 0
        if not seen.any():
            raise ValueError(f"{sequence}: no pixel is seen by two other frames (frames {frames or 'all'})")
        rows[label] = {"pixels": int(seen.sum()),
                      "disagree": float((s.logits.argmax(1)[seen] != other[seen]).mean())}  # fmt: skip
    return {"sequence": str(sequence), "frames": [picked[0], picked[-1] + 1], "pixel_step": pixel_step, "rows": rows}


def summary(r: dict) -> str:
    lines = [f"map-eval consistency: {r['sequence']}, frames {r['frames'][0]}-{r['frames'][1] - 1}, every "
             f"{r['pixel_step']}th pixel with depth:"]  # fmt: skip
    for name, row in sorted(r["rows"].items(), key=lambda kv: kv[1]["disagree"]):
        lines.append(f"  {name:24s} disagrees with the other views on {100 * row['disagree']:.1f} % of "
                     f"{row['pixels']} pixels")  # fmt: skip
    return "\n".join(lines)
