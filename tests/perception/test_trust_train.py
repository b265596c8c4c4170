"""Label-free α training: a consistency-trained α drops only where the segmenter's output flips;
α checkpoints round-trip; the Perceiver feeds evidence to α-Nets that use it."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from evmap.datasets import Frame
from evmap.mapping import ds
from evmap.perception.alpha_net import (
    ContextAlphaNet,
    EvidenceAlphaNet,
    evidence_features,
    predict_alpha,
)
from evmap.perception.checkpoint import load_alpha_net, save_alpha_checkpoint
from evmap.perception.perceiver import Perceiver
from evmap.perception.trust_train import (
    AlphaTrainConfig,
    alpha_figures,
    make_samples,
    sample_target,
    train_alpha,
)
from torch import nn


class DarkFlipSegmenter(nn.Module):
    """Two classes: 'bright' where the grey level is above 0.15, 'dark' below. On images whose grey
    level lies in [0.45, 0.95] only the ``dark`` corruption flips its labels (over-exposure keeps
    them: it only brightens)."""

    input_kind = "rgb"

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        g = x.mean(1)
        bright = (g > 0.15).float()
        return torch.stack([8 * bright, 8 * (1 - bright)], 1)


def _frames(n: int, seed: int) -> list[Frame]:
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        base = rng.uniform(0.45, 0.95, (6, 8, 1))
        img = np.kron(base, np.ones((8, 8, 1))) + rng.normal(0, 0.02, (48, 64, 1))
        rgb = np.clip(np.repeat(img, 3, -1) * 255, 0, 255).astype(np.uint8)
        out.append(Frame(index=i, timestamp_s=float(i), rgb=rgb))
    return out


def test_consistency_alpha_drops_only_under_the_flipping_corruption(tmp_path):
    cfg = AlphaTrainConfig(sequences=[], target="consistency", alpha_variant="context",
                           evidence_input=False, corruptions=["dark", "overexposure"], severities=[4, 5],
                           corruption_probability=1.0, full_frame_probability=0.0, coverage=(0.3, 0.4),
                           samples_per_frame=2, epochs=15, batch_size=8, crop=None, lr=1e-2, seed=0)  # fmt: skip
    seg = DarkFlipSegmenter()
    res = train_alpha(cfg, seg, tmp_path / "a.pt", "toy", frames=(_frames(24, 0), _frames(6, 1)))
    net, meta = load_alpha_net(tmp_path / "a.pt")
    assert meta["segmenter"] == "toy" and meta["train_config"]["target"] == "consistency"
    # fresh held-out draws of each corruption alone
    figures = {}
    for kind in ("dark", "overexposure"):
        one = AlphaTrainConfig(**{**cfg.__dict__, "corruptions": [kind], "seed": 5})
        samples = make_samples(seg, _frames(6, 2), one, salt=9)
        with torch.inference_mode():
            alpha_in = [float(net(torch.as_tensor(s.rgb).permute(2, 0, 1)[None].float() / 255)[0][torch.as_tensor(s.noise)].mean())
                        for s in samples]  # fmt: skip
        figures[kind] = (np.mean(alpha_in), np.mean([s.changed[s.noise].mean() for s in samples]))
    # the toy segmenter flips every dark pixel and no over-exposed one ...
    assert figures["dark"][1] > 0.95 and figures["overexposure"][1] == 0.0
    # ... and α learned exactly that: low in dark patches, high in over-exposed ones
    assert figures["dark"][0] < 0.2
    assert figures["overexposure"][0] > 0.8
    assert res["figures"]["val"]["auroc_label_changed"] > 0.95


def test_held_out_split_with_a_gap():
    from evmap.perception.trust_train import AlphaTrainConfig, split_frames

    cfg = AlphaTrainConfig(sequences=["synthetic://room?n_frames=10&width=32&height=24&seed=1"],
                           val_fraction=0.2, val_gap=3)  # fmt: skip
    train, val = split_frames(cfg)
    assert [f.index for f in train] == [0, 1, 2, 3, 4] and [f.index for f in val] == [8, 9]
    with pytest.raises(ValueError, match="leave none to train on"):
        split_frames(AlphaTrainConfig(sequences=cfg.sequences, val_fraction=0.2, val_gap=8))
    with pytest.raises(ValueError, match="val_gap must be 0 or more"):
        split_frames(AlphaTrainConfig(sequences=cfg.sequences, val_gap=-1))


def test_augmented_batches_keep_images_and_targets_together():
    from evmap.perception.trust_train import Sample, _batch

    h, w = 6, 8
    rgb = np.zeros((h, w, 3), np.uint8)
    rgb[:, :3] = 200  # the corrupted columns are the bright ones
    noise = np.zeros((h, w), bool)
    noise[:, :3] = True
    doubt = np.broadcast_to(np.arange(w, dtype=np.float16), (2, h, w)).copy()
    s = Sample(rgb, doubt, noise, noise, np.ones((h, w), np.float16), None, None, True)
    x, d, t, _ = _batch([s] * 64, "mask", rng=np.random.default_rng(0), augment=True)
    bright = x[:, 0] > 0
    assert torch.equal(bright, t == 0)  # each mirrored image with its own mask
    flipped = bright[:, 0, -1]
    assert 0 < int(flipped.sum()) < 64  # both orientations drawn
    assert torch.equal(d[flipped, 0, 0, 0], torch.full((int(flipped.sum()),), float(w - 1)))
    gains = x[:, 0][bright].reshape(64, -1)[:, 0] / (200 / 255)
    assert 0.8 - 1e-6 <= float(gains.min()) < 0.9 and 1.1 < float(gains.max()) <= 1.25 + 1e-6
    # without augment the batch is the samples as they are
    x0, _, t0, _ = _batch([s], "mask")
    assert torch.equal(x0[0, 0] > 0, torch.as_tensor(noise)) and torch.equal(
        t0[0] == 0, x0[0, 0] > 0
    )


def test_mask_target_is_the_corruption_mask():
    cfg = AlphaTrainConfig(sequences=[], target="mask", corruptions=["gaussian_noise"], severities=[3],
                           corruption_probability=1.0, full_frame_probability=0.0, samples_per_frame=1)  # fmt: skip
    for s in make_samples(DarkFlipSegmenter(), _frames(3, 0), cfg, salt=0):
        assert s.corrupted and s.noise.any()
        target, weight = sample_target(s, "mask")
        assert np.array_equal(target, (~s.noise).astype(np.float32)) and (weight == 1).all()
        target, _ = sample_target(s, "consistency")
        assert np.array_equal(target, (~s.changed).astype(np.float32))


def test_ignore_faint_leaves_unchanged_corrupted_pixels_unweighted():
    """Motion blur of a frame whose left half is flat grey and right half a fine checkerboard:
    the flat half of the patch is corrupted but unchanged, so with ignore_faint it gets no
    weight; the blurred checkerboard keeps its weight, and nothing else changes."""
    import dataclasses

    h, w = 48, 64
    rgb = np.full((h, w, 3), 120, np.uint8)
    board = ((np.arange(h)[:, None] + np.arange(w)[None]) % 2).astype(bool)
    rgb[:, w // 2 :][board[:, w // 2 :]] = 220
    frame = Frame(index=0, timestamp_s=0.0, rgb=rgb, K=np.eye(3), world_from_sensor=np.eye(4))
    cfg = AlphaTrainConfig(sequences=[], target="mask", corruptions=["motion_blur"], severities=[5],
                           corruption_probability=1.0, full_frame_probability=1.0, samples_per_frame=1,
                           ignore_faint=3.0)  # fmt: skip
    (s,) = make_samples(DarkFlipSegmenter(), [frame], cfg, salt=0)
    assert s.noise.all()  # the whole frame is corrupted
    _, weight = sample_target(s, "mask")
    # the flat half away from the board (farther than the blur and the 5x5 mean reach) is faint
    assert (weight[:, :8] == 0).all() and (weight[:, w // 2 + 8 :] == 1).all()
    off = make_samples(DarkFlipSegmenter(), [frame], dataclasses.replace(cfg, ignore_faint=0.0), 0)[
        0
    ]
    assert off.faint is None and (sample_target(off, "mask")[1] == 1).all()
    np.testing.assert_array_equal(off.rgb, s.rgb)


def test_correctness_needs_labels():
    cfg = AlphaTrainConfig(sequences=[], target="correctness")
    with pytest.raises(ValueError, match="labelled"):
        make_samples(DarkFlipSegmenter(), _frames(1, 0), cfg, salt=0)
    unlabelled = make_samples(
        DarkFlipSegmenter(), _frames(1, 0), AlphaTrainConfig(sequences=[]), salt=0
    )
    with pytest.raises(ValueError, match="labelled"):
        sample_target(unlabelled[0], "correctness")


def test_evidence_features_known_values():
    # classes × pixels: pixel 0 has evidence (0, 8), p = (1/10, 9/10); pixel 1 has (0, 0), p = (1/2, 1/2)
    e = torch.tensor([[0.0, 0.0], [8.0, 0.0]]).reshape(1, 2, 1, 2)
    f = evidence_features(e)
    p0 = np.array([0.1, 0.9])
    h0 = -(p0 * np.log(p0)).sum() / np.log(2)
    assert torch.allclose(f[0, :, 0, 0], torch.tensor([0.1, h0], dtype=torch.float32), atol=1e-6)
    assert torch.allclose(f[0, :, 0, 1], torch.tensor([0.5, 1.0]), atol=1e-6)


def test_alpha_checkpoint_round_trip_and_perceiver(tmp_path):
    torch.manual_seed(0)
    net = EvidenceAlphaNet("context").eval()
    save_alpha_checkpoint(tmp_path / "e.pt", net, "context", 3, {"segmenter": "toy"})
    again, meta = load_alpha_net(tmp_path / "e.pt")
    x = torch.rand(1, 3, 24, 32)
    e = torch.rand(1, 2, 24, 32) * 5
    with torch.inference_mode():
        assert torch.equal(net(x, e), again(x, e))
        # the Perceiver passes the segmenter's evidence to it: same α as calling it directly
        perc = Perceiver(DarkFlipSegmenter(), again, "scale")
        frame = Frame(
            index=0, timestamp_s=0.0, rgb=(x[0].permute(1, 2, 0).numpy() * 255).astype(np.uint8)
        )
        obs = perc.perceive(frame)
        xin = torch.as_tensor(frame.rgb).permute(2, 0, 1)[None].float() / 255
        expected = predict_alpha(again, xin, DarkFlipSegmenter()(xin))[0].numpy()
    np.testing.assert_allclose(obs.alpha, expected, atol=1e-6)
    # and discounts by it (scale: ê = α·e)
    np.testing.assert_allclose(
        obs.bpa, ds.evidence_to_bpa(obs.evidence * obs.alpha[..., None]), atol=1e-6
    )
    plain = ContextAlphaNet()
    save_alpha_checkpoint(tmp_path / "p.pt", plain, "context")
    assert not getattr(load_alpha_net(tmp_path / "p.pt")[0], "uses_evidence", False)


def test_alpha_figures_perfect_detector():
    cfg = AlphaTrainConfig(sequences=[], target="mask", corruptions=["dark"], severities=[5],
                           corruption_probability=1.0, full_frame_probability=0.0, samples_per_frame=1)  # fmt: skip
    samples = make_samples(DarkFlipSegmenter(), _frames(2, 0), cfg, salt=0)

    class Oracle(nn.Module):  # α = 0 on dark pixels, 1 elsewhere: a perfect detector here
        def forward(self, x):
            return (x.mean(1) > 0.15).float()

    fig = alpha_figures(Oracle(), samples)
    assert fig["auroc_corrupted"] == 1.0 and fig["auroc_label_changed"] == 1.0
    assert fig["mean_alpha_corrupted_pixels"] == 0.0


def test_operating_point_fit_known_answer():
    from evmap.perception.trust_train import fit_operating_point

    # clean α all 0.5 (logit 0): σ(s·0 + c) = 0.9 for every slope s, so c = logit 0.9; corrupted α 0.1
    # (logit −ln 9) then get σ(−s·ln 9 + ln 9), least at the largest slope tried
    fit = fit_operating_point(
        np.full(100, 0.5), np.full(50, 0.1), 0.9, scales=np.array([1.0, 2.0, 3.0])
    )
    assert fit["scale"] == 3.0
    assert fit["shift"] == pytest.approx(np.log(9), abs=1e-9)
    assert fit["mean_alpha_clean"] == pytest.approx(0.9, abs=1e-9)
    assert fit["mean_alpha_corrupted"] == pytest.approx(1 / (1 + np.exp(2 * np.log(9))), abs=1e-9)
    assert fit["before"] == {"mean_alpha_clean": 0.5, "mean_alpha_corrupted": pytest.approx(0.1)}
    # a spread of clean α: the mean constraint is met exactly whatever slope wins
    rng = np.random.default_rng(0)
    fit = fit_operating_point(rng.uniform(0.2, 1, 1000), rng.uniform(0, 0.5, 1000), 0.95)
    assert fit["mean_alpha_clean"] == pytest.approx(0.95, abs=1e-6)
    with pytest.raises(ValueError, match="clean_target"):
        fit_operating_point(np.ones(3), np.zeros(3), 1.0)


def test_operating_point_round_trip_keeps_ranking(tmp_path):
    from evmap.mapping.metrics import auroc
    from evmap.perception.alpha_net import OperatingPoint, apply_operating_point

    torch.manual_seed(1)
    inner = EvidenceAlphaNet("context").eval()
    save_alpha_checkpoint(tmp_path / "op.pt", OperatingPoint(inner, 2.5, 1.25), "context", 3)
    net, meta = load_alpha_net(tmp_path / "op.pt")
    assert isinstance(net, OperatingPoint) and net.uses_evidence
    assert meta["operating_point"] == {"scale": 2.5, "shift": 1.25}
    x, e = torch.rand(1, 3, 24, 32), torch.rand(1, 2, 24, 32) * 5
    with torch.inference_mode():
        raw = inner(x, e)
        a = predict_alpha(net, x, e)
    logit = torch.log(raw) - torch.log1p(-raw)
    torch.testing.assert_close(a, torch.sigmoid(2.5 * logit + 1.25), atol=1e-5, rtol=0)
    torch.testing.assert_close(
        apply_operating_point(torch.tensor([0.5]), 3.0, 0.0), torch.tensor([0.5])
    )
    # monotone: the AUROC of 1 − α for any labels is unchanged
    y = (torch.rand(raw.shape) > 0.5).numpy().reshape(-1)
    assert auroc(1 - a.numpy().reshape(-1), y) == pytest.approx(
        auroc(1 - raw.numpy().reshape(-1), y), abs=1e-9
    )
    with pytest.raises(ValueError, match="scale > 0"):
        OperatingPoint(inner, 0.0, 1.0)


def test_calibrate_alpha_checkpoint_meets_the_clean_target(tmp_path):
    from evmap.perception.alpha_net import OperatingPoint
    from evmap.perception.trust_train import calibrate_alpha_checkpoint, operating_point_pixels

    cfg = AlphaTrainConfig(sequences=[], target="mask", alpha_variant="context", evidence_input=False,
                           corruptions=["dark"], severities=[4], corruption_probability=0.8,
                           full_frame_probability=0.0, samples_per_frame=1, epochs=2, crop=None, seed=0)  # fmt: skip
    seg = DarkFlipSegmenter()
    train_alpha(cfg, seg, tmp_path / "a.pt", "toy", frames=(_frames(6, 0), _frames(2, 1)))
    fit_frames = _frames(4, 3)
    r = calibrate_alpha_checkpoint(
        tmp_path / "a.pt", tmp_path / "b.pt", seg, "toy", fit_frames, 0.93
    )
    net, meta = load_alpha_net(tmp_path / "b.pt")
    assert isinstance(net, OperatingPoint) and meta["operating_point_fit"]["frames"] == 4
    assert meta["train_config"]["target"] == "mask"  # what it was trained with is kept
    # on the frames it was fitted on, the written net's clean α averages the target
    clean, _ = operating_point_pixels(net, seg, fit_frames, cfg)
    assert clean.mean() == pytest.approx(0.93, abs=2e-3)
    assert r["mean_alpha_clean"] == pytest.approx(0.93, abs=1e-6)


def test_frame_context_known_answer_and_round_trip(tmp_path):
    from evmap.perception.alpha_net import FrameContext, OperatingPoint, apply_operating_point

    # α 0.5 everywhere (logit 0) through scale 1, shift 0: c = 0.5, and at center 0.5 the offset
    # is lift − weight/2, the same on every pixel of the frame
    ctx = FrameContext(weight=4.0, center=0.5, slope=40.0, lift=1.0)
    a = apply_operating_point(torch.full((2, 3, 5), 0.5), 1.0, 0.0, ctx)
    torch.testing.assert_close(a, torch.full((2, 3, 5), 1 / (1 + np.exp(1.0))))
    # each frame of a batch gets its own offset: a frame of α 0.99 is hardly moved
    both = torch.stack([torch.full((3, 5), 0.99), torch.full((3, 5), 0.5)])
    out = apply_operating_point(both, 1.0, 0.0, ctx)
    z = np.log(99) + 1.0 - 4.0 / (1 + np.exp(-40 * (0.01 - 0.5)))
    assert out[0, 0, 0].item() == pytest.approx(1 / (1 + np.exp(-z)), abs=1e-6)
    assert out[1, 0, 0].item() == pytest.approx(1 / (1 + np.exp(1.0)), abs=1e-6)
    torch.manual_seed(0)
    inner = ContextAlphaNet().eval()
    save_alpha_checkpoint(tmp_path / "f.pt", OperatingPoint(inner, 2.0, 0.5, ctx), "context", 3)
    net, meta = load_alpha_net(tmp_path / "f.pt")
    assert meta["operating_point"]["frame"] == {
        "weight": 4.0,
        "center": 0.5,
        "slope": 40.0,
        "lift": 1.0,
    }
    x = torch.rand(1, 3, 24, 32)
    with torch.inference_mode():
        torch.testing.assert_close(net(x), apply_operating_point(inner(x), 2.0, 0.5, ctx))
    # weight 0 is no frame context at all
    assert OperatingPoint(inner, 1.0, 0.0, FrameContext()).frame is None
    with pytest.raises(ValueError, match="weight >= 0"):
        FrameContext(weight=-1.0)


def _row(alpha, noise, changed, corrupted):
    from evmap.perception.trust_train import Sample

    h, w = alpha.shape
    z16 = np.zeros((2, h, w), np.float16)
    return alpha, Sample(
        np.zeros((h, w, 3), np.uint8), z16, noise, changed, z16[0], None, None, corrupted
    )


def test_frame_context_fit_known_answers():
    from evmap.perception.trust_train import fit_frame_context

    h, w = 16, 16
    patch = np.zeros((h, w), bool)
    patch[:8] = True  # half the frame corrupted
    clean = [_row(np.full((h, w), 0.95), np.zeros((h, w), bool), np.zeros((h, w), bool), False)] * 4
    bad_alpha = np.where(patch, 0.2, 0.95)
    # the segmenter changes every label of a corrupted frame, inside the patch and out: only a
    # frame-level drop can find the changed labels outside it
    spread = [_row(bad_alpha, patch, np.ones((h, w), bool), True)] * 4
    fit = fit_frame_context(clean + spread, 0.95, stride=1)
    assert fit["weight"] > 0 and fit["before"]["auroc_changed"] < 0.9
    assert fit["auroc_changed"] == pytest.approx(1.0)
    assert fit["auroc_corrupted"] >= fit["before"]["auroc_corrupted"]
    # labels change only inside the patch and α already ranks them perfectly: nothing to gain,
    # so no frame context
    local = [_row(bad_alpha, patch, patch, True)] * 4
    fit = fit_frame_context(clean + local, 0.95, stride=1)
    assert fit["weight"] == 0.0 and fit["lift"] == 0.0
    assert fit["auroc_corrupted"] == pytest.approx(1.0) and fit["auroc_changed"] == pytest.approx(
        1.0
    )
    with pytest.raises(ValueError, match="clean and corrupted"):
        fit_frame_context(spread, 0.95)


def test_range_alpha_learns_range_jitter_label_free(tmp_path):
    """LiDAR samples: the range image the range segmenter sees, the exact pixels of jittered
    points, and a mask-trained range α-Net that finds jitter on a scan it did not see."""
    from evmap.datasets import corrupt, open_sequence
    from evmap.datasets.range_image import spherical_projection
    from evmap.perception.checkpoint import load_checkpoint
    from evmap.tools.config import DEFAULT_RANGE_CHECKPOINT

    seg = load_checkpoint(DEFAULT_RANGE_CHECKPOINT).segmenter.eval()
    scans = open_sequence("synthetic://street-lidar?n_frames=3&seed=2")
    cfg = AlphaTrainConfig(sequences=[], target="mask", evidence_input=False, corruptions=["lidar_noise"],
                           severities=[4, 5], corruption_probability=0.75, full_frame_probability=0.0,
                           samples_per_frame=6, epochs=40, crop=192, seed=0)  # fmt: skip
    train = make_samples(seg, [scans[0], scans[1]], cfg, 0)
    # the noise pixels are exactly the pixels whose (nearest) point was jittered: redraw the
    # corruption of each sample of the first scan as make_samples draws it
    checked = 0
    for k, s in enumerate(train[: cfg.samples_per_frame]):
        assert s.rgb is None and s.inputs.shape == (5, 64, 2048) and s.valid.mean() > 0.3
        rng = np.random.default_rng([cfg.seed, 0, 0, k])
        if not rng.uniform() < cfg.corruption_probability:
            assert not s.corrupted and not s.noise.any()
            continue
        kind, sev = cfg.corruptions[rng.integers(1)], cfg.severities[rng.integers(2)]
        region = "full" if rng.uniform() < cfg.full_frame_probability else "patches"
        f = corrupt(scans[0], kind, sev, region, float(rng.uniform(*cfg.coverage)), rng)
        proj = spherical_projection(f.points, width=2048)
        full = proj.index >= 0
        want = np.zeros(full.shape, bool)
        want[full] = f.noise_mask[proj.index[full]]
        np.testing.assert_array_equal(s.noise, want)
        np.testing.assert_array_equal(s.valid, full)
        checked += 1
    assert checked > 0
    res = train_alpha(
        cfg, seg, tmp_path / "r.pt", "range", frames=([scans[0], scans[1]], [scans[2]])
    )
    val = res["figures"]["val"]
    assert val["auroc_corrupted"] > 0.95 and val["mean_alpha_clean_frames"] > 0.9
    net, meta = load_alpha_net(tmp_path / "r.pt")  # written as a range α-Net, read back as one
    assert net.range_input and meta["train_config"]["corruptions"] == ["lidar_noise"]
    x = torch.as_tensor(train[0].inputs)[None]
    with torch.inference_mode():
        assert net(x).shape == (1, 64, 2048)
    # its operating point can be fitted on scans too, and it stays a range α-Net
    from evmap.perception.trust_train import calibrate_alpha_checkpoint

    r = calibrate_alpha_checkpoint(
        tmp_path / "r.pt", tmp_path / "rc.pt", seg, "range", [scans[2]], 0.97, 2
    )
    cal, meta = load_alpha_net(tmp_path / "rc.pt")
    assert cal.inner.range_input and meta["image_channels"] == 5
    assert r["mean_alpha_clean"] == pytest.approx(0.97, abs=1e-6)


def test_operating_point_pixels_of_scans_count_only_points():
    """A scan's empty pixels are no evidence of trust: the clean pixels an operating point is
    fitted to are those that hold a point (the mask of a corrupted row is its own)."""
    import dataclasses

    from evmap.perception.trust_train import _split_pixels

    h, w = 4, 6
    valid = np.zeros((h, w), bool)
    valid[:, :2] = True  # 8 of 24 pixels hold a point
    alpha = np.where(valid, 0.9, 0.1)
    clean_row = _row(alpha, np.zeros((h, w), bool), np.zeros((h, w), bool), False)
    clean_row = (clean_row[0], dataclasses.replace(clean_row[1], valid=valid))
    noise = np.zeros((h, w), bool)
    noise[0, 0] = noise[1, 1] = True
    bad_row = _row(np.where(noise, 0.3, 0.9), noise, noise, True)
    bad_row = (bad_row[0], dataclasses.replace(bad_row[1], valid=valid))
    clean, bad = _split_pixels([clean_row, bad_row])
    np.testing.assert_array_equal(clean, np.full(8, 0.9))
    np.testing.assert_array_equal(bad, [0.3, 0.3])
    # camera rows (no valid mask) keep every pixel
    clean, _ = _split_pixels([_row(alpha, np.zeros((h, w), bool), np.zeros((h, w), bool), False)])
    assert clean.size == h * w and clean.mean() == pytest.approx((8 * 0.9 + 16 * 0.1) / 24)
