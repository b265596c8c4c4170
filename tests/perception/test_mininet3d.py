"""3D-MiniNet-tiny: the network input of a hand-built scan, every key and shape of the released
state dicts, one-line refusals of other architectures, the KNN vote by hand, and the network's
labels on the three real seq-00 scans against the reference run's figures."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from evmap.mapping.map_files import MapFileError
from evmap.perception import mininet3d as mn


def test_network_input_of_a_hand_built_scan():
    ch = np.zeros((5, 64, 2048), np.float32)
    # block (0, 0): two points; pixel (0, 0) range 2, xyz (2, 0, 0), remission 0.5; pixel (1, 1)
    # range 4, xyz (0, 4, 0), remission 0.1; the other 14 pixels empty
    ch[:, 0, 0] = (2, 2, 0, 0, 0.5)
    ch[:, 1, 1] = (4, 0, 4, 0, 0.1)
    image, groups = mn.network_input(ch)
    assert image.shape == (1, 5, 64, 2048) and groups.shape == (1, 11, 16, 16 * 512)
    mean, std = np.array(mn.MEANS), np.array(mn.STDS)
    np.testing.assert_allclose(image[0, :, 0, 0], (np.array([2, 2, 0, 0, 0.5]) - mean) / std, rtol=1e-6)
    assert float(image[0, :, 0, 1].abs().max()) == 0.0  # an empty pixel is 0, not −mean/std
    g = groups[0, :, :, 0]  # the block's 16 pixels, row-major: (0, 0) is 0, (1, 1) is 5
    centre = np.array([3, 1, 2, 0, 0.3])
    np.testing.assert_allclose(g[5:10, 0], np.array([2, 2, 0, 0, 0.5]) - centre, atol=1e-6)
    np.testing.assert_allclose(g[5:10, 5], np.array([4, 0, 4, 0, 0.1]) - centre, atol=1e-6)
    assert g[10, 0] == pytest.approx(np.sqrt(1 + 4)) and g[10, 5] == pytest.approx(np.sqrt(1 + 4))
    np.testing.assert_allclose(g[:5, 5], (np.array([4, 0, 4, 0, 0.1]) - mean) / std, rtol=1e-6)
    assert float(g[:, 1].abs().max()) == 0.0 and float(groups[0, :, :, 1].abs().max()) == 0.0


def test_enc3_dilations_cycle():
    assert mn._enc3_dilations(5) == [((1, 1), (2, 2)), ((1, 4), (2, 8)), ((1, 1), (2, 2)),
                                     ((1, 4), (2, 8)), ((1, 1), (2, 2))]  # fmt: skip


@pytest.fixture(scope="module")
def weights(shared_models):
    return shared_models / "3d-mininet-tiny"


def test_every_released_key_and_shape_is_used(weights):
    net = mn.load_mininet3d(weights)
    for name, part in zip(mn.FILES, (net.backbone, net.decoder, net.head)):
        sd = torch.load(weights / name, map_location="cpu", weights_only=True)
        own = part.state_dict()
        assert list(own) == list(sd) or set(own) == set(sd)
        assert all(tuple(own[k].shape) == tuple(v.shape) for k, v in sd.items())
        assert all(torch.equal(own[k], v) for k, v in sd.items())
    assert sum(p.numel() for p in net.parameters()) == 445_431  # the model README's count


@pytest.mark.parametrize("how", ["missing", "unexpected", "shape", "corrupt", "absent"])
def test_another_architecture_is_one_line(weights, tmp_path, how):
    for name in mn.FILES:
        (tmp_path / name).write_bytes((weights / name).read_bytes())
    sd = torch.load(weights / "backbone", map_location="cpu", weights_only=True)
    if how == "missing":  # the shipped arch_cfg's six blocks: enc2.residual_6 absent
        sd = {k: v for k, v in sd.items() if not k.startswith("enc2.residual_6.")}
    elif how == "unexpected":
        sd["enc2.residual_7.conv1.conv1.weight"] = torch.zeros(96, 1, 3, 3)
    elif how == "shape":
        sd["proj.conv.weight"] = torch.zeros(96, 11, 9, 1)
    torch.save(sd, tmp_path / "backbone")
    if how == "corrupt":
        (tmp_path / "backbone").write_bytes(b"not a pickle")
    if how == "absent":
        (tmp_path / "segmentation_head").unlink()
    with pytest.raises(MapFileError) as err:
        mn.load_mininet3d(tmp_path)
    msg = str(err.value)
    assert "\n" not in msg
    assert {"missing": "missing key 'enc2.residual_6.conv1.conv1.weight'",
            "unexpected": "unexpected key 'enc2.residual_7.conv1.conv1.weight'",
            "shape": "key 'proj.conv.weight' has shape (96, 11, 9, 1), expected (96, 11, 16, 1)",
            "corrupt": "backbone: not a readable state dict", "absent": "segmentation_head: no such file"}[how] in msg  # fmt: skip


def test_knn_vote_by_hand():
    """A 1×5 strip: ranges 10, 10.1, 30, 10.2, -; labels 1, 1, 2, 2, 0 (search 3, k 3, cutoff
    1 m); the rows above and below are padding (no point)."""
    rng = np.array([[10.0, 10.1, 30.0, 10.2, 0.0]], np.float32)
    lab = np.array([[1, 1, 2, 2, 0]])
    rows, cols = np.zeros(2, np.int64), np.array([2, 2])
    out = mn.knn_labels(rng, np.array([10.05, 30.0], np.float32), lab, rows, cols, num_classes=3,
                        k=3, search=3, sigma=1.0, cutoff=1.0)  # fmt: skip
    # point 0: neighbours (row 0) 10.1 (label 1, |d| 0.05), 30 (own pixel replaced by its own
    # range 10.05: label 2, d 0), 10.2 (label 2, 0.15) and ∞ rows above/below → k = 3: two votes
    # 2 (its pixel's label and 10.2), one vote 1 → 2; point 1 at 30 m: only its own pixel is near
    assert out.tolist() == [2, 2]
    out = mn.knn_labels(rng, np.array([10.05], np.float32), lab, rows[:1], np.array([1]), 3, k=3,
                        search=3, sigma=1.0, cutoff=1.0)  # fmt: skip
    assert out.tolist() == [1]  # at pixel 1: 10 (1) and its own 10.05 (1); 30 m is past the cutoff


def _miou(pred, y):
    ious = [((pred == c) & (y == c)).sum() / ((pred == c) | (y == c)).sum() for c in np.unique(y)]
    return float(np.mean(ious))


def test_labels_on_the_three_seq00_scans(weights, shared_data):
    """Per-scan mIoU over the classes present (unlabelled left out) within 0.02 of the reference
    run of the original code (the model's README): 0.669 / 0.704 / 0.644, with KNN 0.710 / 0.763
    / 0.679. Sequence 00 is in the network's training split: this checks the implementation."""
    from evmap.datasets import open_sequence
    from evmap.datasets.range_image import range_image_channels, spherical_projection

    net = mn.load_mininet3d(weights)
    seq = open_sequence(str(shared_data / "semantickitti-seq00-3scans"))
    for i, (ref, ref_knn) in enumerate(((0.669, 0.710), (0.704, 0.763), (0.644, 0.679))):
        f = seq[i]
        proj = spherical_projection(f.points, width=2048)
        with torch.inference_mode():
            logits = net(*mn.network_input(range_image_channels(f.points, f.intensity, proj)))
        image = logits[0].argmax(0).numpy()
        y = f.labels + 1  # the sequence's 19 classes, −1 ignored → 0..19 as the network's
        keep = y > 0
        assert abs(_miou(image[proj.rows, proj.cols][keep], y[keep]) - ref) < 0.02
        r = np.linalg.norm(f.points, axis=1).astype(np.float32)
        knn = mn.knn_labels(proj.range_m, r, image, proj.rows, proj.cols, mn.NETWORK_CLASSES)
        assert abs(_miou(knn[keep], y[keep]) - ref_knn) < 0.02


def test_map_eval_lidar_with_the_real_network(shared_data, shared_models, tmp_path):
    """map-eval lidar on the three seq-00 scans (KISS-ICP poses): map-build's evidence path keeps
    the network's labels (the reference figures), ignorance ranks its wrong points, and the fused
    map read back at the scans' points scores at least each scan alone."""
    import json

    from evmap.tools.cli import eval_app
    from typer.testing import CliRunner

    res = CliRunner().invoke(eval_app, ["lidar", str(shared_data / "semantickitti-seq00-3scans"),
                                        "--out", str(tmp_path)])  # fmt: skip
    assert res.exit_code == 0, res.output
    r = json.loads((tmp_path / "results.json").read_text())
    assert r["segmenter"] == "mininet3d" and len(r["scans"]) == 3
    for scan, ref, ref_knn in zip(r["scans"], (0.669, 0.704, 0.644), (0.710, 0.763, 0.679)):
        assert abs(scan["miou"] - ref) < 0.02 and abs(scan["knn_miou"] - ref_knn) < 0.02
    assert r["auroc_ignorance_wrong"] > 0.7 and r["mean_alpha"] > 0.95
    assert r["fused"]["frames"] == 3 and r["fused"]["point_miou_mean"] >= r["scan_miou_mean"]
    assert "fused map of 3 scans" in res.output
