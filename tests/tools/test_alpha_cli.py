"""map-train --target writes alpha checkpoints that map-build then uses: the map's mean alpha is
the alpha-net's own mean over the frames (computed here independently), not the default one's."""

from __future__ import annotations

import json

import torch
from evmap.datasets import open_sequence
from evmap.perception.alpha_net import predict_alpha
from evmap.perception.checkpoint import load_alpha_net
from evmap.tools.cli import build_app, train_app
from evmap.tools.config import DEFAULT_ALPHA, DEFAULT_CHECKPOINT
from evmap.tools.perception_loader import load_perception
from typer.testing import CliRunner

runner = CliRunner()
ROOM = "synthetic://room?n_frames=5&width=64&height=48&seed=2"


def test_map_train_target_then_map_build(tmp_path):
    out = tmp_path / "alpha.pt"
    res = runner.invoke(train_app, ["--out", str(out), "--mode", "alpha_only", "--target", "mask,consistency",
                                    "--sequence", ROOM, "--epochs", "2", "--samples-per-frame", "1", "-q"])  # fmt: skip
    assert res.exit_code == 0, res.output
    paths = {t: tmp_path / f"alpha-{t}.pt" for t in ("mask", "consistency")}
    assert (
        all(p.is_file() for p in paths.values())
        and res.output.count("wrote the alpha checkpoint") == 2
    )
    net, meta = load_alpha_net(paths["consistency"])
    assert (
        meta["train_config"]["target"] == "consistency"
        and meta["segmenter"] == "evmap:room_rgb_cnn.pt"
    )
    assert meta["train_frames"] == 4 and meta["val_frames"] == 1

    run = tmp_path / "run"
    res = runner.invoke(
        build_app, [ROOM, "--out", str(run), "--alpha-checkpoint", str(paths["consistency"]), "-q"]
    )
    assert res.exit_code == 0, res.output
    metrics = json.loads((run / "metrics.json").read_text())
    assert metrics["alpha_checkpoint"] == str(paths["consistency"])
    # the α the map-build run used is this α-Net's, on the shipped segmenter's evidence
    seg = load_perception("evmap", None, None).segmenter
    total, count = 0.0, 0
    with torch.inference_mode():
        for f in open_sequence(ROOM):
            x = torch.as_tensor(f.rgb).permute(2, 0, 1)[None].float() / 255
            a = predict_alpha(net, x, seg(x))
            total, count = total + float(a.sum()), count + a.numel()
    assert abs(metrics["mean_alpha"] - total / count) < 1e-5


def test_default_alpha_per_segmenter(tmp_path):
    shipped = load_perception("evmap", None, None)
    expected = DEFAULT_ALPHA["evmap"] if DEFAULT_ALPHA["evmap"].is_file() else DEFAULT_CHECKPOINT
    assert shipped.alpha_source == str(expected)
    # a user's own evmap checkpoint keeps its bundled α-Net
    import shutil

    own = tmp_path / "own.pt"
    shutil.copy(DEFAULT_CHECKPOINT, own)
    assert load_perception("evmap", own, None).alpha_source == str(own)


def test_espnet_and_ade20k_get_the_shipped_alpha(shared_data):
    from evmap.perception.alpha_net import MaxAlpha

    weights = shared_data.parent / "models" / "espnet" / "espnet_p_2_q_8.pth"
    loaded = load_perception("espnet", weights, None)
    assert loaded.alpha_source == str(DEFAULT_ALPHA["espnet"]) and loaded.class_names[0] == "road"
    ade = load_perception("ade20k", None, None)
    assert ade.alpha_source == str(DEFAULT_ALPHA["ade20k"]) and "wall" in ade.class_names
    data = DEFAULT_ALPHA["evmap"].parent
    grey, grey_meta = load_alpha_net(DEFAULT_ALPHA["evmap"])
    grey_espnet, espnet_meta = load_alpha_net(data / "alpha_rgb_mask_espnet.pt")
    direction, dir_meta = load_alpha_net(data / "alpha_rgb_dir.pt")
    # every part is RGB-only (it does not look at the segmenter) and was trained on the mask
    for meta in (grey_meta, espnet_meta, dir_meta):
        assert (
            meta["train_config"]["target"] == "mask" and not meta["train_config"]["evidence_input"]
        )
    # the grey-level net with ESPNet's own operating point (fitted with ESPNet); the directional
    # colour net at the rule's 0.92
    assert espnet_meta["operating_point_fit"]["segmenter"].startswith("espnet:")
    assert (
        espnet_meta["operating_point_fit"]["clean_target"],
        grey_meta["operating_point_fit"]["clean_target"],
        dir_meta["operating_point_fit"]["clean_target"],
    ) == (0.95, 0.92, 0.92)
    for a, b in zip(grey_espnet.inner.state_dict().values(), grey.inner.state_dict().values()):
        assert torch.equal(a, b)
    assert dir_meta["alpha_variant"] == "context_chroma_dir" and direction.inner.directional
    # ESPNet's and ADE20K's α: the per-pixel larger of its grey-level net and the directional net
    x = torch.rand(1, 3, 40, 56, generator=torch.Generator().manual_seed(0))
    x[..., 28:] = (x[..., 28:] * 0.2 + 0.4).clamp(0, 1)  # smooth half: the nets disagree more
    for name, part in (("espnet", grey_espnet), ("ade20k", grey)):
        net, meta = load_alpha_net(DEFAULT_ALPHA[name])
        assert isinstance(net, MaxAlpha) and not getattr(net, "uses_evidence", False)
        assert [m["alpha_variant"] for m in meta["parts"]] == ["context", "context_chroma_dir"]
        with torch.inference_mode():
            torch.testing.assert_close(net(x), torch.maximum(part(x), direction(x)))


def test_gru_filter_keeps_the_alpha_it_was_trained_on(tmp_path):
    run = tmp_path / "gru"
    res = runner.invoke(
        build_app, [ROOM, "--out", str(run), "--alpha-temporal", "gru", "-n", "2", "-q"]
    )
    assert res.exit_code == 0, res.output
    assert json.loads((run / "metrics.json").read_text())["alpha_checkpoint"] == str(
        DEFAULT_CHECKPOINT
    )


def test_map_train_alpha_calibrate_on_held_out_and_on_given_frames(tmp_path):
    from evmap.perception.alpha_net import OperatingPoint

    raw = tmp_path / "alpha.pt"
    res = runner.invoke(train_app, ["--out", str(raw), "--mode", "alpha_only", "--target", "mask",
                                    "--sequence", ROOM, "--epochs", "1", "--samples-per-frame", "1",
                                    "--val-gap", "2", "--augment", "--ignore-faint", "2.5", "-q"])  # fmt: skip
    assert res.exit_code == 0, res.output
    # --val-gap 2: frames 2 and 3 of the five are neither trained on nor held out
    _, raw_meta = load_alpha_net(raw)
    assert (raw_meta["train_frames"], raw_meta["val_frames"]) == (2, 1)
    tc = raw_meta["train_config"]
    assert tc["val_gap"] == 2 and tc["augment"] is True and tc["ignore_faint"] == 2.5
    # default: the checkpoint's own held-out frame (the last of ROOM's five)
    cal = tmp_path / "cal.pt"
    res = runner.invoke(train_app, ["--out", str(cal), "--mode", "alpha_calibrate", "--init-checkpoint", str(raw),
                                    "--clean-alpha", "0.9", "--samples-per-frame", "1"])  # fmt: skip
    assert res.exit_code == 0, res.output
    assert "on 1 frames" in res.output and "-> 0.900" in res.output
    net, meta = load_alpha_net(cal)
    assert isinstance(net, OperatingPoint) and meta["operating_point_fit"]["clean_target"] == 0.9
    # given frames: all of them (nothing is held out when nothing is trained)
    res = runner.invoke(train_app, ["--out", str(tmp_path / "cal2.pt"), "--mode", "alpha_calibrate",
                                    "--init-checkpoint", str(cal), "--sequence", ROOM, "--frames", "0:3",
                                    "--clean-alpha", "0.8", "--samples-per-frame", "1", "--frame-context"])  # fmt: skip
    assert res.exit_code == 0, res.output
    assert "on 3 frames" in res.output and "frame context weight" in res.output
    again, meta2 = load_alpha_net(tmp_path / "cal2.pt")
    assert isinstance(again.inner, type(net.inner))  # refitted on the raw net, not stacked
    frame = meta2["operating_point_fit"]["frame"]  # the fit is stored whatever weight it chose
    assert (again.frame is None) == (frame["weight"] == 0)
    # map-build's mean α on the fitting frames is the target
    run = tmp_path / "run"
    res = runner.invoke(
        build_app,
        [ROOM, "--out", str(run), "-n", "3", "--alpha-checkpoint", str(tmp_path / "cal2.pt"), "-q"],
    )
    assert res.exit_code == 0, res.output
    assert abs(json.loads((run / "metrics.json").read_text())["mean_alpha"] - 0.8) < 2e-3
    res = runner.invoke(train_app, ["--out", str(cal), "--mode", "alpha_calibrate"])
    assert res.exit_code == 2 and "needs --init-checkpoint" in res.output
