"""``map-eval consistency``: a network that gives every pixel one class never disagrees with the
other views; a real one on the rendered room disagrees somewhere between; bad input is one line."""

from __future__ import annotations

import json

import torch
from evmap.tools.cli import eval_app
from typer.testing import CliRunner

runner = CliRunner()
ROOM = "synthetic://room?n_frames=4&width=64&height=48&seed=1&orbit_fraction=0.05"


class _OneClass(torch.nn.Module):
    """Logits ``(B, 3, H, W)`` that always say class 2."""

    def forward(self, x):
        out = torch.zeros(x.shape[0], 3, *x.shape[-2:])
        out[:, 2] = 5.0
        return out


def test_consistency_of_a_constant_and_of_a_real_network(tmp_path, monkeypatch):
    from evmap.tools import perception_loader

    res = runner.invoke(eval_app, ["consistency", ROOM, "--segmenter", "evmap", "--pixel-step", "1",
                                   "--json", str(tmp_path / "c.json")])  # fmt: skip
    assert res.exit_code == 0, res.output
    row = json.loads((tmp_path / "c.json").read_text())["rows"]["evmap"]
    assert row["pixels"] > 100 and 0.0 < row["disagree"] < 0.5
    real = perception_loader.load_segmenter
    monkeypatch.setattr(perception_loader, "load_segmenter",
                        lambda name, ck, opts: (_OneClass(), ("a", "b", "c")) if name == "one" else real(name, ck, opts))  # fmt: skip
    res = runner.invoke(eval_app, ["consistency", ROOM, "--segmenter", "one", "--pixel-step", "1"])
    assert res.exit_code == 0, res.output
    assert "one                      disagrees with the other views on 0.0 %" in res.output


def test_consistency_bad_input_is_one_line():
    res = runner.invoke(eval_app, ["consistency", ROOM, "--segmenter", "evmap", "--frames", "9:9"])
    assert res.exit_code == 2 and "--frames 9:9: no frames of the 4" in res.output
    res = runner.invoke(eval_app, ["consistency", ROOM, "--segmenter", "nosuchnet"])
    assert res.exit_code == 2 and "Traceback" not in res.output
