"""``map-eval perception``: α-Net variants on rendered RGB-D frames under real corruption types.

The paper's Tables 3 and 6 in kind: on ``synthetic://room`` the segmenter of a checkpoint is frozen,
one α-Net per variant (logistic / cnn / attn) is trained on it with corruptions (``alpha_only``
mode), and all are evaluated on held-out frames per corruption type and severity (patches of
``coverage``), beside the undiscounted baseline: mIoU, ECE, Brier, NLL, α-noise IoU and frames/s.
Brightness alone does not reveal blur, noise or fog, which is where the variants differ.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

TYPES = ("motion_blur", "gaussian_noise", "fog", "dark", "overexposure")
KEYS = ("miou", "ece", "brier", "nll", "alpha_noise_iou", "frames_per_s")


def run(
    out_dir: str | Path,
    checkpoint: str | None = None,
    sequence: str = "synthetic://room",
    n_frames: int = 60,
    width: int = 320,
    height: int = 240,
    variants: tuple[str, ...] = ("logistic", "cnn", "attn"),
    epochs: int = 15,
    severities: tuple[int, ...] = (1, 2, 3, 4, 5),
    coverage: float = 0.35,
    eval_frames: int = 12,
    seed: int = 0,
) -> dict:
    """Train the α-Nets, evaluate per corruption and severity; write results, report and PNG."""
    from evmap.datasets import corrupt, open_sequence
    from evmap.perception.checkpoint import load_checkpoint, save_checkpoint
    from evmap.perception.train import TrainConfig, evaluate_frames, train

    from ..config import DEFAULT_CHECKPOINT
    from .plots import bar_table

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    base_ck = load_checkpoint(checkpoint or DEFAULT_CHECKPOINT)
    seg_only = out / "segmenter.pt"
    save_checkpoint(seg_only, base_ck.segmenter, None, base_ck.class_names, None,
                    int(base_ck.meta["width"]), base_ck.temperature)  # fmt: skip
    opts = {"n_frames": n_frames, "width": width, "height": height}
    models: dict[str, object] = {"baseline": None}
    for variant in variants:
        cfg = TrainConfig(sequence=sequence, sequence_options=opts, mode="alpha_only", init_checkpoint=str(seg_only),
                          alpha_variant=variant, epochs=epochs, lr=1e-2, corruption_probability=1.0,
                          severities=[3, 4, 5], seed=seed)  # fmt: skip
        train(cfg, out / f"alpha_{variant}.pt")
        models[variant] = load_checkpoint(out / f"alpha_{variant}.pt").alpha_net

    # Held-out frames: another seed of the same world
    test = open_sequence(sequence, **{**opts, "seed": seed + 101})
    frames = [test[i] for i in np.linspace(0, len(test) - 1, eval_frames).astype(int)]
    seg = base_ck.segmenter
    results: dict = {}
    for kind in TYPES:
        results[kind] = {}
        for sev in severities:
            bad = [
                corrupt(f, kind, sev, "patches", coverage, seed=1000 * sev + j)
                for j, f in enumerate(frames)
            ]
            row = {}
            for name, alpha_net in models.items():
                t0 = time.perf_counter()
                m = evaluate_frames(seg, alpha_net, bad, seg.input_kind)
                m["frames_per_s"] = len(bad) / (time.perf_counter() - t0)
                row[name] = m
            results[kind][str(sev)] = row

    def mean(values: list[float]) -> float:
        finite = [v for v in values if np.isfinite(v)]
        return float(np.mean(finite)) if finite else float("nan")

    summary = {name: {k: mean([results[t][s][name].get(k, np.nan) for t in TYPES for s in results[t]])
                      for k in KEYS} for name in models}  # fmt: skip
    report = {
        "sequence": sequence,
        "variants": list(models),
        "per_corruption": results,
        "mean": summary,
    }
    (out / "results.json").write_text(json.dumps(report, indent=2, default=float))
    (out / "report.md").write_text(_report(report))
    bar_table(
        out / "perception.png",
        summary,
        ["miou", "ece", "alpha_noise_iou"],
        "alpha-net variants (mean over corruptions)",
    )
    return report


def _report(r: dict) -> str:
    lines = ["# alpha-net variants under corruption (synthetic://room)", "",
             "Mean over corruption types and severities:", "",
             "| model | " + " | ".join(KEYS) + " |", "|" + "---|" * (len(KEYS) + 1)]  # fmt: skip
    for name, m in r["mean"].items():
        lines.append(f"| {name} | " + " | ".join(f"{m[k]:.4f}" for k in KEYS) + " |")
    lines += [
        "",
        "Per corruption (severity 5):",
        "",
        "| corruption | model | miou | ece | alpha_noise_iou |",
        "|---|---|---|---|---|",
    ]
    for kind, sev in r["per_corruption"].items():
        top = sev[max(sev, key=int)]
        for name, m in top.items():
            lines.append(
                f"| {kind} | {name} | {m['miou']:.4f} | {m['ece']:.4f} | {m.get('alpha_noise_iou', float('nan')):.4f} |"
            )
    return "\n".join(lines) + "\n"
