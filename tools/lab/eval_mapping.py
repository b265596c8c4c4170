"""``map-eval mapping``: the multi-frame experiment (§4.13's first limitation, done for real).

Builds maps of the same corrupted sequence with discount none / global / mask (oracle) / α-Net
(all with Dempster fusion), and with the α-Net and fusion dempster / cumulative / bayes / vote,
then tabulates voxel mIoU, voxel ECE, and mean conflict / ignorance on correct vs wrong voxels.
"""

from __future__ import annotations

import json
from pathlib import Path

VARIANTS: tuple[tuple[str, str, str], ...] = (
    ("none+dempster", "none", "dempster"),
    ("global+dempster", "global", "dempster"),
    ("mask+dempster", "mask", "dempster"),
    ("alpha+dempster", "scale", "dempster"),
    ("alpha+cumulative", "scale", "cumulative"),
    ("alpha+bayes", "scale", "bayes"),
    ("alpha+vote", "scale", "vote"),
    ("alpha+recursive", "scale", "recursive"),
)
KEYS = ("voxel_miou", "voxel_accuracy", "voxel_ece", "voxel_brier", "mean_conflict_correct",
        "mean_conflict_wrong", "mean_ignorance_correct", "mean_ignorance_wrong")  # fmt: skip


def run(
    out_dir: str | Path,
    sequence: str = "synthetic://room?n_frames=60&width=320&height=240&seed=11",
    checkpoint: str | None = None,
    corruptions: tuple[str, ...] = ("gaussian_noise", "motion_blur", "fog", "dark", "overexposure"),
    corruption_probability: float = 0.6,
    max_frames: int | None = None,
    voxel_size_m: float = 0.05,
    seed: int = 0,
) -> dict:
    """Build every variant's map; write ``results.json``, ``table.md`` and ``mapping.png``."""
    from ..config import load_config
    from ..pipeline import MapBuildPipeline
    from ..stages.clock import finite as _finite
    from .plots import bar_table

    out = Path(out_dir)
    rows: dict[str, dict] = {}
    for name, discount, fusion in VARIANTS:
        cfg = load_config(None, {
            "data": {"sequence": sequence, "corruptions": list(corruptions),
                     "corruption_probability": corruption_probability, "max_frames": max_frames,
                     "corruption_seed": seed},
            "perception": {"discount": discount, "checkpoint": checkpoint},
            "mapping": {"fusion": fusion, "voxel_size_m": voxel_size_m},
            "output": {"out_dir": str(out / name)},
        })  # fmt: skip
        m = MapBuildPipeline(cfg).run()
        rows[name] = {**m.get("map_metrics", {}), "voxels": m["voxels"], "frames_per_s": m["frames_per_s"],
                      "mean_alpha": m["mean_alpha"]}  # fmt: skip
    result = {
        "sequence": sequence,
        "corruptions": list(corruptions),
        "seed": seed,
        "variants": rows,
    }
    (out / "results.json").write_text(json.dumps(_finite(result), indent=2))
    (out / "table.md").write_text(table(rows))
    bar_table(
        out / "mapping.png",
        rows,
        ["voxel_miou", "voxel_ece", "mean_conflict_wrong"],
        "map variants",
    )
    return result


def table(rows: dict[str, dict]) -> str:
    """Markdown table of the variants."""
    head = "| variant | " + " | ".join(KEYS) + " |\n|" + "---|" * (len(KEYS) + 1) + "\n"
    body = ""
    for name, r in rows.items():
        cells = [
            f"{r[k]:.4f}" if isinstance(r.get(k), float) and r[k] == r[k] else "n/a" for k in KEYS
        ]
        body += f"| {name} | " + " | ".join(cells) + " |\n"
    return head + body
