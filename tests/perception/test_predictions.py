"""Precomputed predictions: evidence from labels, probabilities and logits as defined; files
matched to frames by name or index; the map equals the in-process network's."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from evmap.datasets import Frame, open_sequence
from evmap.mapping import ds
from evmap.mapping.map_files import MapFileError
from evmap.mapping.voxel_map import VoxelMap
from evmap.perception.checkpoint import load_checkpoint
from evmap.perception.predictions import (
    PredictionFolder,
    frame_keys,
    label_evidence,
    read_npz_arrays,
)
from evmap.tools.cli import build_app
from evmap.tools.config import DEFAULT_CHECKPOINT
from evmap.tools.stages.fuse import label_lookup
from evmap.tools.stages.fuse import mapped as _mapped
from PIL import Image
from typer.testing import CliRunner

runner = CliRunner()
ROOM = "synthetic://room?n_frames=4&width=40&height=30&seed=3"


def _frame(index=0, source=None, shape=(3, 4)):
    return Frame(index, 0.0, rgb=np.zeros((*shape, 3), np.uint8),
                 meta={"source": source} if source else {})  # fmt: skip


def test_label_evidence_makes_the_label_probability_the_confidence():
    e = label_evidence(0.9, 6)
    assert e == pytest.approx(44.0)  # (0.9·6 − 1) / 0.1
    p = ds.expected_probability(np.array([e, 0, 0, 0, 0, 0]))
    assert p[0] == pytest.approx(0.9)
    with pytest.raises(ValueError, match=r"\(1/K, 1\)"):
        label_evidence(0.1, 6)


def test_frame_keys_by_source_name_then_index():
    assert frame_keys(_frame(7, "/d/seq/frame-000007.color.png"))[:2] == [
        "frame-000007",
        "frame-000007.color",
    ]
    assert frame_keys(_frame(12))[-2:] == ["000012", "12"]


def test_files_of_every_kind_become_the_defined_evidence(tmp_path):
    k = 3
    labels = np.array([[0, 1, 2, 255], [2, 2, 1, 0], [0, 0, 0, 0]], np.uint8)
    Image.fromarray(labels).save(tmp_path / "frame-a.png")
    probs = np.full((3, 4, k), 0.2, np.float32)
    probs[..., 0] = 0.6
    np.save(tmp_path / "000001.npy", probs)
    logits = np.arange(36, dtype=np.float32).reshape(3, 4, k) / 10
    alpha = np.full((3, 4), 0.25, np.float32)
    np.savez(tmp_path / "2.npz", logits=logits, alpha=alpha)
    folder = PredictionFolder(tmp_path, k, evidence_rule="exp", label_confidence=0.8)

    e, a = folder.read(_frame(0, "/x/frame-a.color.png"))
    big = (0.8 * 3 - 1) / 0.2  # = 7
    assert a is None
    np.testing.assert_allclose(e[0, 0], [big, 0, 0], rtol=1e-6)
    np.testing.assert_allclose(e[1, 2], [0, big, 0], rtol=1e-6)
    assert e[0, 3].tolist() == [0, 0, 0]  # 255: no label, total ignorance

    e, _ = folder.read(_frame(1))  # auto: rows sum to 1 → probabilities → centred log → exp
    lp = np.log(np.array([0.6, 0.2, 0.2]))
    np.testing.assert_allclose(e[2, 3], np.exp(lp - lp.mean()), rtol=1e-5)

    e, a = folder.read(_frame(2))
    np.testing.assert_allclose(e, np.exp(logits), rtol=1e-5)
    np.testing.assert_array_equal(a, alpha)


def test_bad_prediction_files_name_the_file_or_frame(tmp_path):
    np.save(tmp_path / "000000.npy", np.zeros((3, 4, 5), np.float32))
    np.save(tmp_path / "000001.npy", np.full((3, 4, 3), np.nan, np.float32))
    np.savez(tmp_path / "000002.npz", logits=np.zeros((3, 4, 3)), alpha=np.full((3, 4), 2.0))
    folder = PredictionFolder(tmp_path, 3)
    with pytest.raises(
        MapFileError, match=r"000000.npy: scores of shape \(3, 4, 5\), expected \(3, 4\) \+ \(3,\)"
    ):
        folder.read(_frame(0))
    with pytest.raises(MapFileError, match="000001.npy: NaN"):
        folder.read(_frame(1))
    with pytest.raises(MapFileError, match=r"000002.npz: alpha must lie in \[0, 1\]"):
        folder.read(_frame(2))
    with pytest.raises(MapFileError, match="frame 9: no prediction in"):
        folder.read(_frame(9))
    with pytest.raises(MapFileError, match="predictions folder not found"):
        PredictionFolder(tmp_path / "nope", 3)


def test_npz_members_are_read_as_np_load_reads_them(tmp_path):
    """Stored members are read from their offsets (no CRC pass): the same arrays as ``np.load``
    for every dtype and layout ``np.savez`` writes; compressed archives go through ``np.load``;
    a truncated or foreign file is a one-line error naming it."""
    rng = np.random.default_rng(0)
    arrays = {"evidence": rng.random((5, 7, 3), np.float32),
              "alpha": np.asfortranarray(rng.random((5, 7))),
              "labels": rng.integers(0, 9, (4, 3)).astype(np.uint16),
              "empty": np.zeros((0, 3), np.float32)}  # fmt: skip
    for save, name in ((np.savez, "a.npz"), (np.savez_compressed, "c.npz")):
        save(tmp_path / name, **arrays)
        got, members = read_npz_arrays(
            tmp_path / name, ("evidence", "alpha", "labels", "empty", "x")
        )
        assert sorted(members) == sorted(arrays) and set(got) == set(arrays)
        with np.load(tmp_path / name) as z:
            for key in arrays:
                assert got[key].dtype == z[key].dtype
                np.testing.assert_array_equal(got[key], z[key])
    whole = (tmp_path / "a.npz").read_bytes()
    (tmp_path / "000000.npz").write_bytes(whole[: len(whole) // 2])  # truncated
    (tmp_path / "000001.npz").write_bytes(b"not a zip archive at all")
    folder = PredictionFolder(tmp_path, 3)
    for i in (0, 1):
        with pytest.raises(MapFileError, match=rf"00000{i}.npz: unreadable prediction \("):
            folder.read(_frame(i))
    np.savez(tmp_path / "b.npz", evidence=arrays["evidence"], alpha=arrays["alpha"])
    e, a = PredictionFolder(tmp_path, 3).read(_frame(0, "/x/b.color.png", shape=(5, 7)))
    np.testing.assert_array_equal(e, arrays["evidence"])
    np.testing.assert_array_equal(a, arrays["alpha"].astype(np.float32))


def test_logits_written_by_an_external_tool_give_the_in_process_map(tmp_path):
    """The shipped segmenter's logits, dumped to .npy, with its evidence rule (softplus) and its
    α-Net run by map-build on the RGB: the same map as running the network in-process."""
    ck = load_checkpoint(DEFAULT_CHECKPOINT)
    pred = tmp_path / "pred"
    pred.mkdir()
    (pred / "classes.txt").write_text("\n".join(ck.class_names) + "\n")
    with torch.inference_mode():
        for f in open_sequence(ROOM):
            x = torch.tensor(f.rgb).permute(2, 0, 1)[None].float() / 255
            np.save(pred / f"{f.index:06d}.npy", ck.segmenter.logits(x)[0].permute(1, 2, 0).numpy())
    direct, external = tmp_path / "direct", tmp_path / "external"
    common = ["--backend", "torch", "--temperature", "1", "-q"]
    res = runner.invoke(build_app, [ROOM, "--out", str(direct), *common])
    assert res.exit_code == 0, res.output
    res = runner.invoke(build_app, [ROOM, "--out", str(external), "--predictions", str(pred),
                                    "--prediction-kind", "logits", "--evidence", "softplus", *common])  # fmt: skip
    assert res.exit_code == 0, res.output
    a, b = VoxelMap.load(direct / "map.npz").decode(), VoxelMap.load(external / "map.npz").decode()
    assert np.array_equal(a.keys, b.keys) and np.array_equal(a.n_obs, b.n_obs)
    np.testing.assert_allclose(a.probs, b.probs, atol=1e-5)
    np.testing.assert_allclose(a.ignorance, b.ignorance, atol=1e-5)
    ma, mb = (json.loads((d / "metrics.json").read_text()) for d in (direct, external))
    assert ma["mean_alpha"] == pytest.approx(mb["mean_alpha"], abs=1e-6)


def test_saved_predictions_replay_the_run_exactly_for_lidar(tmp_path):
    """--save-predictions then --predictions on LiDAR scans ((N, K) evidence + α): same map."""
    street = "synthetic://street-lidar?n_frames=2&azimuth_steps=256"
    first, replay, pred = tmp_path / "first", tmp_path / "replay", tmp_path / "pred"
    res = runner.invoke(
        build_app, [street, "--out", str(first), "--save-predictions", str(pred), "-q"]
    )
    assert res.exit_code == 0, res.output
    saved = np.load(pred / "000000.npz")
    assert saved["evidence"].ndim == 2 and saved["alpha"].shape == saved["evidence"].shape[:1]
    res = runner.invoke(build_app, [street, "--out", str(replay), "--predictions", str(pred), "-q"])
    assert res.exit_code == 0, res.output
    a, b = VoxelMap.load(first / "map.npz").decode(), VoxelMap.load(replay / "map.npz").decode()
    assert np.array_equal(a.keys, b.keys)
    np.testing.assert_allclose(a.probs, b.probs, atol=1e-6)
    m = json.loads((replay / "metrics.json").read_text())
    assert m["frames"] == 2 and "voxel_miou" in m["map_metrics"]


def test_label_lookup_maps_sequence_labels_to_model_classes_by_name():
    lut = label_lookup(("car", "road", "person", "building"), ("road", "building", "car"))
    labels = np.array([0, 1, 2, 3, -1, 255])
    assert _mapped(lut, labels).tolist() == [2, 0, -1, 1, -1, -1]
    # a model class the sequence lacks ("c") is never the truth; lists that only overlap: no lookup
    assert _mapped(label_lookup(("a",), ("a", "c")), np.array([0, 1])).tolist() == [0, -1]
    assert label_lookup(("a", "b"), ("a", "c")) is None and label_lookup((), ("a",)) is None


def test_replay_is_the_same_map_bit_for_bit_by_every_schedule(tmp_path):
    """Saved predictions replayed with the next frames read and perceived ahead (``overlap on``:
    a reader and a perceiving thread) and one frame at a time (``off``) give the map that the
    public API builds from the files by hand — discount by the saved α, fuse each frame's rows
    in order — to the last bit: the pipeline's threads and hand-offs add no arithmetic."""
    from evmap.mapping.backproject import backproject_depth

    pred = tmp_path / "pred"
    res = runner.invoke(build_app, [ROOM, "--out", str(tmp_path / "first"), "--save-predictions", str(pred), "-q"])
    assert res.exit_code == 0, res.output
    maps = {}
    for mode in ("on", "off"):
        out = tmp_path / mode
        res = runner.invoke(build_app, [ROOM, "--out", str(out), "--predictions", str(pred), "--overlap", mode, "-q"])
        assert res.exit_code == 0, res.output
        maps[mode] = VoxelMap.load(out / "map.npz")
    names = tuple((pred / "classes.txt").read_text().split())
    ref = VoxelMap(0.05, len(names), class_names=names, track_colors=True, track_alpha=True)
    for f in open_sequence(ROOM):
        saved = np.load(pred / f"{f.index:06d}.npz")
        e, a = torch.from_numpy(saved["evidence"]), torch.from_numpy(saved["alpha"])
        bpa = ds.evidence_to_bpa(ds.discount(e, a, "scale")).numpy().reshape(-1, len(names) + 1)
        bp = backproject_depth(f.depth_m, f.K, f.world_from_sensor, f.rgb, 1, 0.1, 8.0)
        ref.integrate(bp.points_world, bpa[bp.pixel_index], a.numpy().reshape(-1)[bp.pixel_index], bp.colors)
    for mode, vm in maps.items():
        got, want = vm.to_arrays(), ref.to_arrays()
        for key in ("keys", "state", "n_obs", "color", "alpha_sum"):
            assert np.array_equal(got[key], want[key]), (mode, key)
