"""``map-eval segmenter``: a pretrained network made evidential, on a real labelled image.

The image is resized to the network's working size (bilinear), evidence = softplus(logits) is
sampled at the label grid's pixel centres (nearest), and compared with the labels (255 ignored):
pixel accuracy, mIoU over the classes present in the labels, ECE (uniform and adaptive), Brier,
NLL, and the mean ignorance on correct vs wrong pixels. Then the same under each RGB corruption at
5 severities (random patches; the noise mask marks the corrupted pixels), undiscounted, with a
temperature fitted on the clean frame, and discounted with α from α-Nets trained on synthetic
corruptions — does discounting lower the ECE on really corrupted pixels?
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from evmap.mapping import ds, metrics


def scores(evidence: np.ndarray, labels: np.ndarray, alpha: np.ndarray | None = None, temperature: float = 1.0,
           region: np.ndarray | None = None) -> dict[str, float]:  # fmt: skip
    """Metrics of (discounted, tempered) evidence ``(H, W, K)`` against labels ``(H, W)``."""
    from evmap.perception.calibration import tempered_probability

    e = ds.discount(evidence, alpha, "scale") if alpha is not None else evidence
    bpa = ds.evidence_to_bpa(e)
    p = tempered_probability(e, temperature)
    k = p.shape[-1]
    pred = p.argmax(-1)
    valid = (labels != 255) & (labels >= 0)
    correct = (pred == labels) & valid
    out = {
        "pixel_accuracy": float(correct.sum() / valid.sum()),
        "miou": metrics.mean_iou(pred, labels, k, present="gt")[0],
        "ece": metrics.expected_calibration_error(p, labels),
        "ece_adaptive": metrics.expected_calibration_error(p, labels, binning="adaptive"),
        "brier": metrics.brier_score(p, labels),
        "nll": metrics.negative_log_likelihood(p, labels),
        "mean_ignorance_correct": float(bpa[..., k][correct].mean())
        if correct.any()
        else float("nan"),
        "mean_ignorance_wrong": float(bpa[..., k][valid & ~correct].mean())
        if (valid & ~correct).any()
        else float("nan"),
        # does ignorance find the wrong pixels (1 = all above every right one, 0.5 = chance)
        "auroc_ignorance_wrong": metrics.auroc(bpa[..., k][valid], ~correct[valid]),
    }
    if region is not None:
        sel = region & valid
        out["ece_corrupted"] = (
            metrics.expected_calibration_error(p[sel], labels[sel]) if sel.any() else float("nan")
        )
        out["accuracy_corrupted"] = float(correct[sel].sum() / max(sel.sum(), 1))
        if alpha is not None:
            out["mean_alpha_corrupted"] = float(alpha[sel].mean()) if sel.any() else float("nan")
            out["mean_alpha_clean"] = (
                float(alpha[valid & ~region].mean()) if (valid & ~region).any() else float("nan")
            )
    return out


def run(
    checkpoint: str | Path,
    image: str | Path,
    labels: str | Path,
    out_json: str | Path,
    segmenter: str = "espnet",
    alpha_checkpoints: list[str] | None = None,
    work_size: tuple[int, int] = (1024, 512),
    severities: tuple[int, ...] = (1, 2, 3, 4, 5),
    coverage: float = 0.35,
    seed: int = 0,
) -> dict:
    """Evaluate; writes ``out_json`` and returns the results."""
    import torch
    import torch.nn.functional as F
    from evmap.datasets import Frame, corrupt
    from evmap.datasets.corruptions import RGB_CORRUPTIONS
    from evmap.datasets.frame_files import read_rgb
    from evmap.perception.calibration import fit_temperature
    from evmap.perception.checkpoint import load_checkpoint
    from evmap.perception.perceiver import center_sample
    from evmap.perception.segmenter import make_input

    from ..config import DEFAULT_CHECKPOINT

    if segmenter == "espnet":
        from evmap.perception.espnet import load_espnet_segmenter

        seg, names = load_espnet_segmenter(checkpoint, drop_void=False)
    elif segmenter == "onnx":  # e.g. an exported ESPNet, float or int8 (map-export onnx --int8)
        from evmap.perception.onnx_runtime import load_onnx_segmenter

        seg, names, _, _ = load_onnx_segmenter(checkpoint)
    else:
        ck = load_checkpoint(checkpoint)
        seg, names = ck.segmenter, ck.class_names
    rgb_full = read_rgb(Path(image))
    y = np.asarray(_read_labels(Path(labels))).astype(np.int64)
    w, h = work_size
    x = torch.tensor(rgb_full).permute(2, 0, 1)[None].float()
    x = F.interpolate(x, size=(h, w), mode="bilinear", align_corners=False)
    rgb = x[0].permute(1, 2, 0).round().clamp(0, 255).to(torch.uint8).numpy()
    rows, cols = center_sample((h, w), y.shape)
    alphas = {}
    for path in alpha_checkpoints or [str(DEFAULT_CHECKPOINT)]:
        ck = load_checkpoint(path)
        if ck.alpha_net is None:
            raise ValueError(f"{path}: checkpoint has no alpha-net")
        alphas[f"alpha_{ck.alpha_variant}_{Path(path).stem}"] = ck.alpha_net.eval()

    def infer(img: np.ndarray) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        with torch.inference_mode():
            inp = make_input(torch.tensor(img)[None], None, "rgb")
            e = seg(inp)[0].movedim(0, -1).numpy()[rows][:, cols].astype(np.float64)
            a = {
                n: net(inp)[0].numpy()[rows][:, cols].astype(np.float64)
                for n, net in alphas.items()
            }
        return e, a

    e_clean, a_clean = infer(rgb)
    t = fit_temperature(e_clean, y)
    result = {"segmenter": segmenter, "checkpoint": str(checkpoint), "classes": list(names), "work_size": list(work_size),
              **scores(e_clean, y), "temperature": t, "temperature_note": "fitted on this (only) labelled frame",
              "calibrated": scores(e_clean, y, temperature=t),
              "alpha": {n: scores(e_clean, y, alpha=a) for n, a in a_clean.items()}, "corruptions": {}}  # fmt: skip
    frame = Frame(index=0, timestamp_s=0.0, rgb=rgb)
    for kind in RGB_CORRUPTIONS:
        result["corruptions"][kind] = {}
        for sev in severities:
            bad = corrupt(frame, kind, sev, "patches", coverage, seed=seed * 100 + sev)
            region = bad.noise_mask[rows][:, cols]
            e, a = infer(bad.rgb)
            row = {
                "none": scores(e, y, region=region),
                "temperature": scores(e, y, temperature=t, region=region),
            }
            row.update({n: scores(e, y, alpha=al, region=region) for n, al in a.items()})
            result["corruptions"][kind][str(sev)] = row
    Path(out_json).parent.mkdir(parents=True, exist_ok=True)
    Path(out_json).write_text(json.dumps(result, indent=2))
    return result


def _read_labels(path: Path) -> np.ndarray:
    from evmap.datasets import DatasetError
    from PIL import Image

    try:
        with Image.open(path) as img:
            return np.asarray(img)
    except FileNotFoundError:
        raise DatasetError(f"{path}: file not found") from None
    except OSError as exc:
        raise DatasetError(f"{path}: unreadable label image ({exc})") from None


def corrupted_means(result: dict) -> dict[str, dict[str, float]]:
    """Per variant (``none``, ``temperature``, each α-Net), the mean of every metric over the
    corruption types and severities (on the corrupted regions)."""
    rows = [row for sev in result["corruptions"].values() for row in sev.values()]
    out: dict[str, dict[str, float]] = {}
    for variant in rows[0]:
        keys = [k for k, v in rows[0][variant].items() if isinstance(v, float)]
        out[variant] = {k: float(np.nanmean([r[variant][k] for r in rows])) for k in keys}
    return out
