"""The rerun recording explains the map: a blueprint, trust maps as values, voxels of radius
voxel/2, one layer per tab, a legend, no depth unless asked, and a small file."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from evmap.datasets import open_sequence
from evmap.perception.perceiver import Perceiver
from evmap.tools.cli import build_app
from evmap.tools.perception_loader import load_perception
from evmap.tools.rerun_logger import _half
from rerun.chunk import RrdReader
from typer.testing import CliRunner

ROOM = "synthetic://room?n_frames=10&width=320&height=240&seed=7"


def _chunks(rrd):
    out: dict[str, list] = {}
    for chunk in RrdReader(str(rrd)).stream():
        out.setdefault(chunk.entity_path, []).append(chunk.to_record_batch())
    return out


def test_recording_layout_values_and_size(tmp_path):
    rrd = tmp_path / "run.rrd"
    res = CliRunner().invoke(build_app, [ROOM, "--out", str(tmp_path), "--rrd", str(rrd), "-q"])
    assert res.exit_code == 0, res.output
    assert {e.kind for e in RrdReader(str(rrd)).blueprints()} == {
        "blueprint"
    }  # default + the top-down one
    ch = _chunks(rrd)
    assert "/world/camera/image/depth" not in ch  # no depth cloud unless asked
    # α as values: the first frame's α-map, 2×2-pooled, quantised to 1/255, meter 255
    batch = ch["/trust/alpha"][0]
    fmt = batch.column("DepthImage:format")[0].as_py()[0]
    assert (fmt["width"], fmt["height"]) == (160, 120)
    assert batch.column("DepthImage:meter")[0].as_py()[0] == 255.0
    logged = np.asarray(batch.column("DepthImage:buffer")[0].as_py()[0], np.uint8).reshape(120, 160)
    loaded = load_perception("evmap", None, None)
    frame = open_sequence(ROOM)[0]
    with torch.inference_mode():
        obs = Perceiver(loaded.segmenter, loaded.alpha_net, "scale", loaded.temperature).perceive(
            frame
        )
    expected = np.round(np.clip(_half(obs.alpha), 0, 1) * 255)
    assert (
        np.abs(logged.astype(int) - expected).max() <= 1 and logged.std() > 2
    )  # structure, not flat
    # voxels of radius voxel/2; every layer at the end, with the value attached
    radii = ch["/world/map/class"][-1].column("Points3D:radii")[0].as_py()
    assert np.allclose(radii, 0.025)
    assert "ignorance" in ch["/world/map/ignorance"][-1].schema.names
    # the confidence tab: the finished map's confidence attached to each voxel, as map.npz decodes it
    from evmap.mapping.voxel_map import VoxelMap

    logged_conf = np.asarray(ch["/world/map/confidence"][-1].column("confidence")[0].as_py(), np.float32).reshape(-1)
    np.testing.assert_allclose(np.sort(logged_conf), np.sort(VoxelMap.load(tmp_path / "map.npz").decode().confidence))
    # the finished map is logged at the last frame fused (frame 9 of 10)
    assert ch["/world/map/ignorance"][-1].column("frame").to_pylist() == [9]
    assert "Image:buffer" in ch["/legend"][0].schema.names
    # per-frame logging (images, trust maps, pose, scalars; uncompressed) ≤ 0.15 MiB a 320×240
    # frame; the map snapshots and the static legend image come on top (the 60-frame demo file: ≈ 0.12 MiB a frame in all)
    per_frame = sum(b.nbytes for path, batches in ch.items()
                    if not path.startswith(("/world/map", "/legend")) for b in batches)  # fmt: skip
    assert per_frame / 10 / 2**20 <= 0.15


def test_map_trust_is_logged_with_its_view(tmp_path):
    """``--alpha-map on`` over a room with corrupted frames: each frame's map-trust image under
    ``trust/map`` (values at half resolution, like α), its mean as a scalar whose frames average
    to metrics.json's mean map trust. Before the warm-up (3 frames for the eyes, 5 for the map)
    nothing is discounted, so those images read 1 everywhere; a later frame is discounted
    somewhere. Without map trust there is neither."""
    import json

    room = "synthetic://room?n_frames=12&width=320&height=240&seed=7"
    rrd = tmp_path / "run.rrd"
    args = [room, "--corruptions", "gaussian_noise,fog,dark", "--alpha-map", "on", "--out",
            str(tmp_path), "--rrd", str(rrd), "-q"]  # fmt: skip
    res = CliRunner().invoke(build_app, args)
    assert res.exit_code == 0, res.output
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    assert metrics["mean_alpha_map"] < 1.0  # the map did discount something
    ch = _chunks(rrd)
    logged = {}
    for b in ch["/trust/map"]:
        for f, fmt, buf in zip(b.column("frame").to_pylist(), b.column("DepthImage:format").to_pylist(),
                               b.column("DepthImage:buffer").to_pylist(), strict=True):  # fmt: skip
            assert (fmt[0]["width"], fmt[0]["height"]) == (160, 120)
            logged[f] = np.asarray(buf[0], np.uint8)
    assert sorted(logged) == list(range(12))
    assert all((logged[f] == 255).all() for f in range(3))
    assert any((logged[f] < 255).any() for f in range(3, 12))
    means = [
        v for b in ch["/metrics/mean_alpha_map"] for v in b.column("Scalars:scalars").to_pylist()
    ]
    assert len(means) == 12
    assert np.mean(np.ravel(means)) == pytest.approx(metrics["mean_alpha_map"], abs=1e-6)
    plain = tmp_path / "plain"
    res = CliRunner().invoke(
        build_app, [ROOM, "--out", str(plain), "--rrd", str(plain / "r.rrd"), "-q"]
    )
    assert res.exit_code == 0, res.output
    off = _chunks(plain / "r.rrd")
    assert "/trust/map" not in off and "/metrics/mean_alpha_map" not in off
