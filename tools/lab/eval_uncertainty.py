"""``map-eval uncertainty``: uncertainty baselines of the paper's Table 7 on the same data.

On held-out corrupted frames of ``synthetic://room``: the evidential segmenter (ignorance u as the
uncertainty), the same with the α-Net (u after discounting), MC-dropout of the same segmenter
(N stochastic passes, predictive entropy) and a deep ensemble (M members trained with different
seeds, predictive entropy). Metrics: mIoU, ECE, Brier, NLL, AUROC of the uncertainty for
detecting wrong pixels, and frames/s (one batched pass over the frames after a warm-up; indicative,
not a benchmark) — so the cost of each is on the table.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
from evmap.mapping import ds, metrics


def _entropy(p: np.ndarray) -> np.ndarray:
    return -(p * np.log(np.clip(p, 1e-12, 1))).sum(-1)


def _scores(
    probs: np.ndarray, unc: np.ndarray, labels: np.ndarray, seconds: float, n_frames: int
) -> dict:
    k = probs.shape[-1]
    valid = labels >= 0
    wrong = (probs.argmax(-1) != labels) & valid
    return {
        "miou": metrics.mean_iou(probs.argmax(-1), labels, k)[0],
        "ece": metrics.expected_calibration_error(probs, labels),
        "brier": metrics.brier_score(probs, labels),
        "nll": metrics.negative_log_likelihood(probs, labels),
        "auroc_wrong": metrics.auroc(unc[valid], wrong[valid]),
        "frames_per_s": n_frames / seconds,
    }


def run(
    out_dir: str | Path,
    checkpoint: str | None = None,
    mc_passes: int = 10,
    members: int = 3,
    member_epochs: int = 15,
    eval_frames: int = 10,
    seed: int = 0,
) -> dict:
    """Evaluate the four methods; writes ``results.json`` and returns it."""
    import torch
    from evmap.datasets import CorruptedSequence, open_sequence
    from evmap.perception.calibration import tempered_probability
    from evmap.perception.checkpoint import load_checkpoint
    from evmap.perception.segmenter import make_input
    from evmap.perception.train import TrainConfig, train

    from ..config import DEFAULT_CHECKPOINT

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    ck = load_checkpoint(checkpoint or DEFAULT_CHECKPOINT)
    base = open_sequence("synthetic://room", n_frames=60, width=320, height=240, seed=seed + 101)
    test = CorruptedSequence(base, probability=1.0, severities=(3, 4, 5), seed=seed + 7)
    frames = [test[int(i)] for i in np.linspace(0, len(test) - 1, eval_frames)]
    x = make_input(torch.tensor(np.stack([f.rgb for f in frames])), None, "rgb")
    y = np.stack([f.labels for f in frames]).astype(np.int64)

    def evidential(seg, alpha_net):
        with torch.inference_mode():
            seg(x[:1]), alpha_net(x[:1]) if alpha_net is not None else None  # warm-up
            t = time.perf_counter()
            e = seg(x).movedim(1, -1)
            if alpha_net is not None:
                e = e * alpha_net(x)[..., None]
            dt = time.perf_counter() - t
        e = e.numpy().astype(np.float64)
        return tempered_probability(e, ck.temperature), ds.evidence_to_bpa(e)[..., -1], dt

    results = {}
    p, u, dt = evidential(ck.segmenter, None)
    results["evidential"] = _scores(p, u, y, dt, len(frames))
    p, u, dt = evidential(ck.segmenter, ck.alpha_net)
    results["evidential+alpha"] = _scores(p, u, y, dt, len(frames))

    # MC-dropout: the segmenter's dropout layers stay active, N passes averaged
    seg = ck.segmenter
    seg.eval()
    for m in seg.modules():
        if isinstance(m, torch.nn.Dropout):
            m.train()
    torch.manual_seed(seed)
    with torch.inference_mode():
        seg(x[:1])  # warm-up
        t = time.perf_counter()
        probs = [
            tempered_probability(seg(x).movedim(1, -1), ck.temperature).numpy()
            for _ in range(mc_passes)
        ]
        dt = time.perf_counter() - t
    seg.eval()
    p = np.mean(probs, axis=0).astype(np.float64)
    results["mc_dropout"] = {**_scores(p, _entropy(p), y, dt, len(frames)), "passes": mc_passes}

    # Deep ensemble: the checkpoint's segmenter plus members trained with other seeds
    segs = [(ck.segmenter, ck.temperature)]
    for mbr in range(1, members):
        cfg = TrainConfig(sequence_options={"n_frames": 60, "width": 320, "height": 240}, mode="segmenter",
                          alpha_variant=None, epochs=member_epochs, corruption_probability=0.3, seed=seed + mbr)  # fmt: skip
        train(cfg, out / f"member_{mbr}.pt")
        member = load_checkpoint(out / f"member_{mbr}.pt")
        segs.append((member.segmenter, member.temperature))  # each member with its own temperature
    with torch.inference_mode():
        for s, _ in segs:
            s(x[:1])  # warm-up
        t = time.perf_counter()
        probs = [tempered_probability(s(x).movedim(1, -1), temp).numpy() for s, temp in segs]
        dt = time.perf_counter() - t
    p = np.mean(probs, axis=0).astype(np.float64)
    results["ensemble"] = {**_scores(p, _entropy(p), y, dt, len(frames)), "members": members}
    (out / "results.json").write_text(json.dumps(results, indent=2))
    return results
