"""``map-eval trust-bounds SEQUENCE``: how far can a per-pixel trust go on patch corruptions?

Every frame of a camera sequence is corrupted once per corruption kind and severity, in patches
(exact masks), and run through the segmenter and an α-Net. Per kind and pooled:

- AUROC of ``1 − α`` for the corrupted pixels, over all pixels and with a band of ``band_px``
  pixels around the patch borders left out (what a blurred α border costs), and the share of the
  patch pixels whose appearance the corruption hardly moved (5×5 mean of the absolute grey-level
  change below ``faint_grey`` of 255: within camera noise, no detector of appearance can rank
  those above clean pixels);
- AUROC of ``1 − α`` for the pixels whose label the corruption changed.

Then the reference scores an α could at best approach for the changed labels, each knowing more
than an α-Net can: the segmenter's own doubt ``1 − max p`` on the corrupted frame, the *exact*
patch mask, the exact mask plus ``λ·doubt``, a spread of the exact mask ``exp(−d/τ)`` (``d`` the
distance to the patch in pixels) plus ``λ·doubt``, each with the best ``λ`` / ``τ`` of a grid on
these very pixels (an optimistic figure), and ``(1 − α) + λ·doubt`` with what it costs in finding
corrupted pixels.

Negatives of every AUROC: the pixels outside the patch of the corrupted copies and every pixel of
the clean frames. Pixels are taken every ``stride`` rows and columns.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

LAMBDAS = (0.25, 0.5, 1.0, 2.0, 4.0, 8.0, 16.0)
SPREADS_PX = (16, 32, 64, 128, 256)


def pixel_rows(
    clean_rgb: np.ndarray,
    rgb: np.ndarray,
    noise: np.ndarray,
    alpha: np.ndarray,
    changed: np.ndarray,
    doubt: np.ndarray,
    band_px: int,
    stride: int,
) -> dict[str, np.ndarray]:
    """The per-pixel columns of one corrupted copy (``noise`` all False for a clean frame),
    subsampled by ``stride``: ``score`` = 1 − α, ``noise``, ``changed``, ``doubt``, ``far``
    (outside the border band), ``dist`` (pixels to the patch; 0 inside, inf without one),
    ``delta`` (5×5 mean absolute grey-level change, 0–255)."""
    from evmap.perception.trust_train import faint_change
    from scipy import ndimage

    noise = np.asarray(noise, bool)
    delta = faint_change(clean_rgb, rgb)
    if noise.any():
        band = ndimage.binary_dilation(noise, iterations=band_px) & ~ndimage.binary_erosion(
            noise, iterations=band_px, border_value=1
        )
        dist = ndimage.distance_transform_edt(~noise) if not noise.all() else np.zeros(noise.shape)
    else:
        band, dist = np.zeros(noise.shape, bool), np.full(noise.shape, np.inf)
    cols = {"score": 1.0 - np.asarray(alpha, np.float64), "noise": noise, "changed": changed,
            "doubt": np.asarray(doubt, np.float64), "far": ~band, "dist": dist, "delta": delta}  # fmt: skip
    return {k: np.asarray(v)[::stride, ::stride].ravel() for k, v in cols.items()}


def _cat(rows: list[dict]) -> dict[str, np.ndarray]:
    return {k: np.concatenate([r[k] for r in rows]) for k in rows[0]}


def detection_figures(corrupted: list[dict], clean: list[dict], faint_grey: float) -> dict:
    """AUROCs of ``1 − α`` for the corrupted pixels of ``corrupted`` rows against every other
    pixel of them and of the ``clean`` rows (all and away from the borders), for changed labels,
    the share of faint patch pixels and the mean α there (see the module)."""
    from evmap.mapping.metrics import auroc

    c = _cat(corrupted + clean)
    bad = _cat(corrupted)
    far = c["far"]
    patch = bad["noise"]
    return {"auroc_corrupted": auroc(c["score"], c["noise"]),
            "auroc_corrupted_away_from_borders": auroc(c["score"][far], c["noise"][far]),
            "auroc_label_changed": auroc(c["score"], c["changed"]),
            "faint_patch_share": float((bad["delta"][patch] < faint_grey).mean()) if patch.any() else float("nan"),
            "mean_alpha_corrupted": float(1 - bad["score"][patch].mean()) if patch.any() else float("nan")}  # fmt: skip


def changed_label_references(corrupted: list[dict], clean: list[dict]) -> dict:
    """AUROCs for the changed labels of the reference scores of the module docstring (best of
    the grids :data:`LAMBDAS`, :data:`SPREADS_PX`), and the changed labels' share."""
    from evmap.mapping.metrics import auroc

    c = _cat(corrupted + clean)
    bad = _cat(corrupted)
    ch, m, d, s = c["changed"], c["noise"].astype(np.float64), c["doubt"], c["score"]
    mask_doubt = max((auroc(m + lam * d, ch), lam) for lam in LAMBDAS)
    spread = max(
        (auroc(np.exp(-c["dist"] / tau) + lam * d, ch), tau, lam)
        for tau in SPREADS_PX
        for lam in (0.0, *LAMBDAS)
    )
    alpha_doubt = {
        str(lam): {"label_changed": auroc(s + lam * d, ch), "corrupted": auroc(s + lam * d, c["noise"])}
        for lam in (1.0, 4.0)
    }  # fmt: skip
    n_changed = int(bad["changed"].sum())
    return {"changed_share_of_corrupted_pixels": float(bad["changed"].mean()),
            "changed_outside_patch_share": float((bad["changed"] & ~bad["noise"]).sum() / max(n_changed, 1)),
            "alpha": auroc(s, ch), "doubt": auroc(d, ch), "exact_mask": auroc(m, ch),
            "exact_mask_plus_doubt": {"auroc": mask_doubt[0], "lambda": mask_doubt[1]},
            "exact_mask_spread_plus_doubt": {"auroc": spread[0], "tau_px": spread[1], "lambda": spread[2]},
            "alpha_plus_doubt": alpha_doubt}  # fmt: skip


def run(
    out_dir: str | Path,
    sequence: str,
    segmenter: str = "evmap",
    checkpoint: str | None = None,
    alpha_checkpoint: str | None = None,
    frames: str | None = None,
    kinds: tuple[str, ...] | None = None,
    severities: tuple[int, ...] = (3, 4, 5),
    coverage: float = 0.3,
    band_px: int = 8,
    faint_grey: float = 3.0,
    stride: int = 4,
    seed: int = 0,
    progress=None,
) -> dict:
    """Run the analysis; write ``results.json`` and ``table.md`` to ``out_dir``."""
    import torch
    from evmap.datasets import FrameRange, corrupt, open_sequence, parse_frame_range
    from evmap.perception.alpha_net import evidence_features, predict_alpha
    from evmap.perception.perceiver import Perceiver
    from evmap.perception.trust_train import IMAGE_CORRUPTIONS

    from ..perception_loader import load_perception
    from ..stages.clock import finite as _finite

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    base = open_sequence(sequence)
    if frames:
        base = FrameRange(base, *parse_frame_range(frames))
    if base[0].rgb is None:
        raise ValueError(
            f"{sequence}: trust-bounds needs camera images (the patches are image regions)"
        )
    loaded = load_perception(segmenter, checkpoint, alpha_checkpoint)
    if loaded.alpha_net is None:
        raise ValueError("trust-bounds needs an alpha-net (--alpha-checkpoint)")
    kinds = tuple(kinds) if kinds else IMAGE_CORRUPTIONS
    seg = Perceiver(loaded.segmenter, None, "none")

    def perceive(frame):
        x = seg._input(frame, None)
        e = loaded.segmenter(x)
        return predict_alpha(loaded.alpha_net, x, e)[0].float().numpy(), e

    clean_rows, by_kind = [], {k: [] for k in kinds}
    n = len(base) * len(kinds) * len(severities)
    with torch.inference_mode():
        for i in range(len(base)):
            f = base[i]
            a0, e0 = perceive(f)
            labels0 = e0.argmax(1)[0].numpy()
            doubt0 = evidence_features(e0)[0, 0].float().numpy()
            none = np.zeros(labels0.shape, bool)
            clean_rows.append(pixel_rows(f.rgb, f.rgb, none, a0, none, doubt0, band_px, stride))
            for ki, kind in enumerate(kinds):
                for sev in severities:
                    rng = np.random.default_rng([seed, i, ki, sev])
                    g = corrupt(f, kind, sev, "patches", coverage, rng)
                    a, e = perceive(g)
                    by_kind[kind].append(pixel_rows(
                        f.rgb, g.rgb, g.noise_mask, a, e.argmax(1)[0].numpy() != labels0,
                        evidence_features(e)[0, 0].float().numpy(), band_px, stride))  # fmt: skip
                    if progress is not None:
                        progress(sum(map(len, by_kind.values())), n)
    everything = [r for rows in by_kind.values() for r in rows]
    result = {
        "sequence": sequence, "segmenter": segmenter, "alpha_checkpoint": loaded.alpha_source,
        "frames": len(base), "kinds": list(kinds), "severities": list(severities), "coverage": coverage,
        "band_px": band_px, "faint_grey": faint_grey, "stride": stride, "seed": seed,
        "per_kind": {k: detection_figures(rows, clean_rows, faint_grey) for k, rows in by_kind.items()},
        "pooled": detection_figures(everything, clean_rows, faint_grey),
        "changed_labels": changed_label_references(everything, clean_rows),
    }  # fmt: skip
    (out / "results.json").write_text(json.dumps(_finite(result), indent=2))
    (out / "table.md").write_text(table(result))
    return result


def table(r: dict) -> str:
    """Markdown tables of a :func:`run` result."""
    lines = [f"# map-eval trust-bounds: {r['sequence']} ({r['frames']} frames)", "",
             f"segmenter {r['segmenter']}, alpha {Path(r['alpha_checkpoint']).name}; patches covering "
             f"{r['coverage']:.0%}, severities {r['severities']}; every {r['stride']} rows and columns", "",
             "| kind | AUROC corrupted | away from borders | AUROC label changed | faint patch pixels | mean α corrupted |",
             "|---|---|---|---|---|---|"]  # fmt: skip
    for name, f in [*r["per_kind"].items(), ("pooled", r["pooled"])]:
        lines.append(f"| {name} | {f['auroc_corrupted']:.3f} | {f['auroc_corrupted_away_from_borders']:.3f} | "
                     f"{f['auroc_label_changed']:.3f} | {f['faint_patch_share']:.2f} | {f['mean_alpha_corrupted']:.3f} |")  # fmt: skip
    c = r["changed_labels"]
    md, sp = c["exact_mask_plus_doubt"], c["exact_mask_spread_plus_doubt"]
    lines += ["", f"Changed labels: {c['changed_share_of_corrupted_pixels']:.3f} of the corrupted copies' pixels, "
              f"{c['changed_outside_patch_share']:.2f} of them outside the patch.", "",
              "| score | AUROC label changed | AUROC corrupted |", "|---|---|---|",
              f"| 1 − α | {c['alpha']:.3f} | {r['pooled']['auroc_corrupted']:.3f} |",
              f"| doubt 1 − max p | {c['doubt']:.3f} | |",
              f"| exact mask | {c['exact_mask']:.3f} | 1.000 |",
              f"| exact mask + λ·doubt (best λ = {md['lambda']:g}) | {md['auroc']:.3f} | |",
              f"| exact mask spread + λ·doubt (best τ = {sp['tau_px']} px, λ = {sp['lambda']:g}) | {sp['auroc']:.3f} | |"]  # fmt: skip
    for lam, v in c["alpha_plus_doubt"].items():
        lines.append(
            f"| (1 − α) + {float(lam):g}·doubt | {v['label_changed']:.3f} | {v['corrupted']:.3f} |"
        )
    return "\n".join(lines) + "\n"
