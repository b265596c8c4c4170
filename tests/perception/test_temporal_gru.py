"""The GRU α fusion layer: identity when untrained, warping of its state, training, files."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from evmap.mapping.map_files import MapFileError
from evmap.perception.temporal import warp_indices, warp_previous
from evmap.perception.temporal_gru import (
    AlphaGRU,
    AlphaGRUFilter,
    GRUStep,
    clip_loss,
    load_alpha_gru,
    save_alpha_gru,
    train_alpha_gru,
    warp_hidden,
)


def _static_frame(h=12, w=16):
    K = np.array([[20.0, 0, w / 2], [0, 20.0, h / 2], [0, 0, 1]])
    return np.full((h, w), 2.0), K, np.eye(4)


def test_untrained_layer_passes_alpha_through():
    rng = np.random.default_rng(0)
    alpha = rng.uniform(0.05, 0.95, (12, 16)).astype(np.float32)
    depth, K, pose = _static_frame()
    f = AlphaGRUFilter(AlphaGRU(hidden=4))
    for _ in range(3):  # the zero-initialised output makes every step the identity
        np.testing.assert_allclose(f.update(alpha, depth, K, pose), alpha, atol=1e-5)


def test_warp_indices_of_an_unmoved_camera_are_the_identity_and_hidden_state_follows():
    depth, K, pose = _static_frame()
    idx, ok = warp_indices(depth, K, pose, depth, K, pose)
    assert ok.all() and (idx == np.arange(depth.size).reshape(depth.shape)).all()
    # a camera moved by one pixel's worth to the side: values shift by one column
    shift = np.eye(4)
    shift[0, 3] = 2.0 / 20.0  # 1 px at 2 m depth with f = 20
    vals = np.arange(depth.size, dtype=np.float32).reshape(depth.shape)
    warped, ok = warp_previous(vals, depth, K, np.eye(4), depth, K, shift)
    assert ok[:, :-1].all() and not ok[:, -1].any()
    np.testing.assert_array_equal(warped[:, :-1], vals[:, 1:])
    idx, ok = warp_indices(depth, K, np.eye(4), depth, K, shift)
    h = torch.arange(2 * depth.size, dtype=torch.float32).reshape(2, *depth.shape)
    hw = warp_hidden(h, torch.as_tensor(idx), torch.as_tensor(ok))
    assert torch.equal(hw[:, :, :-1], h[:, :, 1:]) and float(hw[:, :, -1].abs().sum()) == 0


def test_training_learns_what_a_single_frame_cannot_know():
    """The segmenter is wrong on a fixed region; the α-Net's α there is pure per-frame noise
    around 0.5, so only memory across frames can tell. Trained, the layer beats the identity."""
    rng = np.random.default_rng(1)
    h, w = 10, 12
    wrong = np.zeros((h, w), bool)
    wrong[:, : w // 2] = True
    idx = np.arange(h * w).reshape(h, w)
    clips = []
    for _ in range(6):
        clip = []
        for t in range(6):
            a = np.where(wrong, rng.uniform(0.3, 0.7, (h, w)), rng.uniform(0.3, 0.7, (h, w)))
            a[wrong] = np.where(rng.uniform(size=wrong.sum()) < 0.5, a[wrong] * 0.6, a[wrong])
            clip.append(GRUStep(a.astype(np.float32), (~wrong).astype(np.float32), np.ones((h, w), bool),
                                idx, np.full((h, w), t > 0)))  # fmt: skip
        clips.append(clip)
    identity = AlphaGRU(hidden=4)
    with torch.no_grad():
        before = np.mean([float(clip_loss(identity, c, 0.0)) for c in clips])
    net = train_alpha_gru(clips, hidden=4, epochs=25, lr=3e-2, smooth_weight=0.0)
    with torch.no_grad():
        after = np.mean([float(clip_loss(net, c, 0.0)) for c in clips])
    assert after < 0.8 * before


def test_gru_file_round_trip_and_bad_files(tmp_path):
    net = AlphaGRU(hidden=3)
    with torch.no_grad():
        for p in net.parameters():
            p.normal_()
    save_alpha_gru(tmp_path / "g.pt", net, {"note": "test"})
    back = load_alpha_gru(tmp_path / "g.pt")
    x = torch.rand(1, 1, 6, 7)
    hprev, valid = torch.rand(1, 3, 6, 7), torch.ones(1, 1, 6, 7)
    assert torch.allclose(net(x, hprev, valid)[0], back(x, hprev, valid)[0])
    torch.save({"format": "something-else"}, tmp_path / "other.pt")
    with pytest.raises(MapFileError, match="not an evmap alpha-GRU"):
        load_alpha_gru(tmp_path / "other.pt")
    (tmp_path / "cut.pt").write_bytes((tmp_path / "g.pt").read_bytes()[:100])
    with pytest.raises(MapFileError, match="cut.pt"):
        load_alpha_gru(tmp_path / "cut.pt")


def test_shipped_gru_layer_loads_and_changes_alpha():
    from evmap.tools.config import DEFAULT_ALPHA_GRU

    net = load_alpha_gru(DEFAULT_ALPHA_GRU)
    depth, K, pose = _static_frame()
    f = AlphaGRUFilter(net)
    a = np.full(depth.shape, 0.9, np.float32)
    out = [f.update(a, depth, K, pose) for _ in range(3)]
    assert all(((o >= 0) & (o <= 1)).all() for o in out)
    assert not np.allclose(out[-1], a, atol=1e-3)  # trained: no longer the identity


def _static_clip(alphas, correct):
    h, w = correct[0].shape
    idx = np.arange(h * w).reshape(h, w)
    return [GRUStep(a.astype(np.float32), c.astype(np.float32), np.ones((h, w), bool), idx, np.full((h, w), t > 0))
            for t, (a, c) in enumerate(zip(alphas, correct))]  # fmt: skip


def test_ema_decay_fit_knows_when_memory_helps():
    from evmap.perception.temporal_gru import ema_clip_loss, fit_ema_decay

    rng = np.random.default_rng(5)
    truth = rng.uniform(size=(8, 8)) < 0.5
    # a fixed truth seen through per-frame noise: averaging over frames helps
    noisy = [_static_clip([np.clip(np.where(truth, 0.7, 0.3) + rng.normal(0, 0.25, truth.shape), 0.01, 0.99)
                           for _ in range(8)], [truth] * 8) for _ in range(3)]  # fmt: skip
    lam, losses = fit_ema_decay(noisy, smooth_weight=0.0)
    assert lam >= 0.5 and losses[lam] < losses[0.0]
    # a truth that changes every frame, seen exactly: memory only hurts
    flips = [rng.uniform(size=(8, 8)) < 0.5 for _ in range(8)]
    exact = [_static_clip([np.where(c, 0.9, 0.1) for c in flips], flips)]
    lam, _ = fit_ema_decay(exact, smooth_weight=0.0)
    assert lam == 0.0
    # with no fusion the loss is the plain mean BCE of α against correctness
    a, c = np.where(flips[0], 0.9, 0.1), flips[0].astype(float)
    bce = -np.mean(c * np.log(a) + (1 - c) * np.log(1 - a))
    assert ema_clip_loss(0.0, exact[0][:1], 0.0) == pytest.approx(bce)
