"""Temperature scaling of the logits: the calibrate mode refits and stores it; checkpoints from
before (evidence-divided temperatures) load with T = 1 and say so."""

from __future__ import annotations

import io

import numpy as np
import pytest
import torch
from evmap.perception.calibration import fit_temperature, tempered_probability
from evmap.perception.checkpoint import load_checkpoint
from evmap.perception.train import recalibrate
from evmap.tools.config import DEFAULT_CHECKPOINT

ROOM = "synthetic://room"
OPTS = {"n_frames": 3, "width": 64, "height": 48, "seed": 4}


def test_recalibrate_stores_the_nll_optimum(tmp_path):
    out = tmp_path / "cal.pt"
    r = recalibrate(DEFAULT_CHECKPOINT, out, ROOM, OPTS, [], 0.0, [3])
    ck = load_checkpoint(out)
    assert ck.temperature == pytest.approx(r["temperature"]) and "temperature_note" not in ck.meta
    assert ck.meta["extra"]["calibration"]["frames"] == 3
    # the stored T minimises the NLL of softmax(log p̂ / T) on those frames: nudging it is worse
    from evmap.datasets import open_sequence
    from evmap.mapping import ds
    from evmap.perception.train import _Model, _tensors

    x, y = _tensors([f for f in open_sequence(ROOM, **OPTS)], "rgb")
    with torch.inference_mode():
        e = ds.bpa_to_evidence(_Model(ck.segmenter, ck.alpha_net).outputs(x)["bpa"]).numpy()
    assert fit_temperature(e, y.numpy()) == pytest.approx(ck.temperature, rel=1e-4)
    e, yy = e.reshape(-1, e.shape[-1]), y.numpy().reshape(-1)

    def nll(t):
        p = tempered_probability(e, t)
        return -np.log(p[np.arange(len(yy)), yy]).mean()

    t = ck.temperature
    assert nll(t) < nll(0.8 * t) and nll(t) < nll(1.25 * t)
    assert r["ece_after"] < r["ece_before"]


def test_old_checkpoint_temperature_is_ignored(tmp_path):
    raw = torch.load(DEFAULT_CHECKPOINT, weights_only=True)
    raw.pop("temperature_scaling")
    raw["temperature"] = 0.001
    buf = io.BytesIO()
    torch.save(raw, buf)
    old = tmp_path / "old.pt"
    old.write_bytes(buf.getvalue())
    ck = load_checkpoint(old)
    assert ck.temperature == 1.0 and "map-train --mode calibrate" in ck.meta["temperature_note"]
