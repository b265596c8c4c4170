"""Perception on the network's grid: the nearest cell of each pixel, the per-cell mean α, the
BPA of each cell against hand-computed values, the image arrays and the gathered rows agreeing,
the α-Net fed resized evidence features (torch and onnxruntime), and a real kitchen map built on
the ADE20K model's grid against the one built at image resolution."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from evmap.datasets.frame import Frame
from evmap.mapping import ds
from evmap.perception.perceiver import Perceiver, cell_index

from .test_tflite import tiny_model


def test_cell_index_by_hand():
    # 4×6 image on a 2×3 grid: each cell takes a 2×2 block of pixels
    cells = cell_index((4, 6), (2, 3))
    expect = np.array(
        [[0, 0, 1, 1, 2, 2], [0, 0, 1, 1, 2, 2], [3, 3, 4, 4, 5, 5], [3, 3, 4, 4, 5, 5]]
    )
    np.testing.assert_array_equal(cells, expect)
    # 5 pixels over 2 cells: pixel centres 0.5..4.5 → cell floor((v + ½)·2/5) = 0 0 1 1 1
    np.testing.assert_array_equal(cell_index((5, 1), (2, 1))[:, 0], [0, 0, 1, 1, 1])


def _frame(h: int, w: int, mask: np.ndarray | None = None) -> Frame:
    rng = np.random.default_rng(3)
    return Frame(index=0, timestamp_s=0.0, rgb=rng.integers(0, 256, (h, w, 3), dtype=np.uint8),
                 depth_m=np.ones((h, w), np.float32), K=np.eye(3), world_from_sensor=np.eye(4),
                 noise_mask=mask)  # fmt: skip


def test_cells_discounted_by_the_mean_alpha_of_their_pixels(tmp_path):
    from evmap.perception.tflite_runtime import load_tflite_segmenter

    path = tmp_path / "tiny.tflite"
    tiny_model(path, quantised=False)  # scores on a 4×4 grid
    seg, _, _ = load_tflite_segmenter(path, ("a", "b", "c", "d"), evidence="exp")
    mask = np.zeros((8, 12), bool)
    mask[0, 0] = mask[0, 1] = True  # cell 0 holds pixels (0..1, 0..2): α = (2·0.2 + 4·1) / 6
    mask[7, 11] = True  # cell 15: α = (0.2 + 5) / 6
    frame = _frame(8, 12, mask)
    perc = Perceiver(seg, None, "mask", alpha_noisy=0.2, alpha_clean=1.0, grid="network")
    obs = perc.perceive(frame)
    np.testing.assert_array_equal(obs.cells, cell_index((8, 12), (4, 4)))
    assert obs.cell_bpa.shape == (4, 4, 5) and obs.alpha.shape == (8, 12)
    x = torch.from_numpy(frame.rgb).permute(2, 0, 1)[None].float() / 255
    e = torch.exp(seg.net.scores(x)[0].clamp(-10, 10)).movedim(0, -1).numpy()  # (4, 4, K)
    a_cell = np.ones((4, 4), np.float32)
    a_cell[0, 0], a_cell[3, 3] = (2 * 0.2 + 4) / 6, (0.2 + 5) / 6
    ref = ds.evidence_to_bpa(e * a_cell[..., None])
    np.testing.assert_allclose(obs.cell_bpa, ref, rtol=1e-5, atol=1e-6)
    # the image's arrays are each pixel's cell; gather() gives the same rows without them
    np.testing.assert_array_equal(obs.bpa, obs.cell_bpa.reshape(16, 5)[obs.cells])
    np.testing.assert_array_equal(obs.labels, obs.cell_labels.reshape(16)[obs.cells])
    idx = np.array([0, 1, 13, 95, 50])
    rows, alpha = obs.gather(idx)
    np.testing.assert_array_equal(rows, obs.bpa.reshape(-1, 5)[idx])
    np.testing.assert_array_equal(
        alpha, np.where(mask.reshape(-1), np.float32(0.2), np.float32(1))[idx]
    )
    # the image grid: the scores resized to the image, one BPA per pixel
    full = Perceiver(seg, None, "mask", alpha_noisy=0.2, alpha_clean=1.0).perceive(frame)
    assert full.cells is None and full.bpa.shape == (8, 12, 5)
    np.testing.assert_array_equal(full.gather(idx)[0], full.bpa.reshape(-1, 5)[idx])


@pytest.mark.parametrize("runtime", ["torch", "onnx"])
def test_alpha_net_reads_resized_evidence_features(runtime):
    from evmap.perception.alpha_net import (
        EvidenceAlphaNet,
        alpha_on_image,
        evidence_features,
        predict_alpha,
    )
    from evmap.perception.onnx_runtime import OnnxAccelerated

    torch.manual_seed(0)
    net = EvidenceAlphaNet("cnn").eval()
    x = torch.rand(1, 3, 24, 32)
    coarse = torch.rand(1, 5, 6, 8) * 4
    feats = torch.nn.functional.interpolate(evidence_features(coarse), size=(24, 32),
                                            mode="bilinear", align_corners=False)  # fmt: skip
    ref = net.from_features(x, feats)
    use = OnnxAccelerated(net, "alpha", 5) if runtime == "onnx" else net
    with torch.no_grad():
        a = alpha_on_image(use, x, coarse)
        assert a.shape == (1, 24, 32)
        torch.testing.assert_close(a, ref, atol=1e-5, rtol=1e-4)
        # evidence already on the image's grid goes in as it is
        full = torch.rand(1, 5, 24, 32)
        torch.testing.assert_close(alpha_on_image(use, x, full), predict_alpha(net, x, full),
                                   atol=1e-5, rtol=1e-4)  # fmt: skip
    if runtime == "onnx":
        assert not use.notes  # onnxruntime ran both graphs


def test_kitchen_map_on_the_network_grid_matches_the_image_grid(
    tmp_path, shared_models, shared_data
):
    """3 real kitchen frames through the ADE20K model: the same voxels, and the labels of the
    map fused on the model's 128×128 grid agree with the one fused at 640×480 (measured 0.992 on
    30 frames; 0.97 asked here)."""
    from evmap.mapping.voxel_map import VoxelMap
    from evmap.tools.config import load_config
    from evmap.tools.pipeline import MapBuildPipeline

    saved = tmp_path / "predictions"
    off = {"geometry": "off"}  # the network's own grid against the image's (not the depth's source)
    runs = {
        "network": {"segmenter": "ade20k", "save_predictions": str(saved), "overlap": "off", **off},
        "image": {"segmenter": "ade20k", "grid": "image", "overlap": "off", **off},
        "overlap": {"segmenter": "ade20k", "overlap": "on", **off},
        "replay": {"predictions": str(saved), "evidence": "exp"},  # overlap on
    }
    views = {}
    for name, perception in runs.items():
        cfg = load_config(None, {"data": {"sequence": str(shared_data / "7scenes-redkitchen-seq01"),
                                          "max_frames": 3},
                                 "perception": perception,
                                 "output": {"out_dir": str(tmp_path / name)}})  # fmt: skip
        MapBuildPipeline(cfg).run()
        views[name] = VoxelMap.load(tmp_path / name / "map.npz").decode()
    a, b = views["network"], views["image"]
    np.testing.assert_array_equal(a.keys, b.keys)
    np.testing.assert_array_equal(a.n_obs, b.n_obs)
    assert (a.labels == b.labels).mean() >= 0.97
    assert np.abs(a.probs - b.probs).mean() < 0.01
    # perceiving ahead on a worker thread changes nothing
    c = views["overlap"]
    for field in ("keys", "n_obs", "probs", "masses", "conflict", "colors", "mean_alpha"):
        np.testing.assert_array_equal(getattr(c, field), getattr(a, field))
    # the saved evidence is the model's 128×128 grid; replaying it gives the same map
    with np.load(saved / "frame-000000.npz") as z:
        assert z["evidence"].shape == (128, 128, 32) and z["alpha"].shape == (480, 640)
    r = views["replay"]
    np.testing.assert_array_equal(r.keys, a.keys)
    np.testing.assert_allclose(r.probs, a.probs, atol=1e-6)
