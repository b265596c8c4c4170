"""Bad input through the CLI, durable runs (SIGTERM, SIGKILL + resume), hostile arrays."""

from __future__ import annotations

import json
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from evmap.datasets import DatasetError, open_sequence
from evmap.mapping import VoxelMap
from evmap.tools.cli import build_app
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from PIL import Image
from typer.testing import CliRunner

runner = CliRunner()
SEVEN = "7scenes-redkitchen-seq01"
ROOM = "synthetic://room?n_frames=12&width=64&height=48"


def _map_build():
    exe = Path(sys.executable).parent / "map-build"
    return str(exe) if exe.exists() else shutil.which("map-build")


def _one_line_error(res, code=2):
    assert res.exit_code == code, res.output
    text = res.output.strip()
    assert "Traceback" not in text and len(text.splitlines()) == 1, text
    return text


def _kitchen(shared_data, tmp_path, n=3):
    d = tmp_path / "seq"
    d.mkdir()
    for i in range(n):
        for suffix in ("color.jpg", "depth.png", "pose.txt"):
            shutil.copy(
                shared_data / SEVEN / f"frame-{i:06d}.{suffix}", d / f"frame-{i:06d}.{suffix}"
            )
    return d


@pytest.mark.parametrize(
    "damage, message",
    [
        (
            lambda d: (d / "frame-000001.color.jpg").write_bytes(b"\xff\xd8\xff\xe0 truncated"),
            "frame-000001.color.jpg: unreadable",
        ),
        (
            lambda d: (d / "frame-000002.depth.png").unlink(),
            "frame-000002.depth.png: file not found",
        ),
        (
            lambda d: Image.fromarray(np.zeros((10, 10), np.uint8)).save(
                d / "frame-000001.depth.png"
            ),
            "frame-000001.depth.png: depth must be a single-channel 16-bit PNG",
        ),
        (
            lambda d: np.savetxt(d / "frame-000001.pose.txt", np.diag([1.0, 1, 2, 1])),
            "frame-000001.pose.txt: pose is not rigid",
        ),
        (
            lambda d: (d / "frame-000001.pose.txt").write_text("1 2 3\nnan nan nan\n"),
            "frame-000001.pose.txt: expected a 4x4 matrix",
        ),
    ],
)
def test_bad_recording_files_fail_with_one_line(shared_data, tmp_path, damage, message):
    d = _kitchen(shared_data, tmp_path)
    damage(d)
    text = _one_line_error(runner.invoke(build_app, [str(d), "--out", str(tmp_path / "out"), "-q"]))
    assert message in text
    # the frames before the bad one were fused and kept
    fused = VoxelMap.load(tmp_path / "out" / "map.npz").n_integrations
    assert fused == int(message.split("frame-00000")[1][0]) and f"map of the {fused} frames" in text


def test_a_frame_perceived_ahead_still_stops_cleanly(shared_data, tmp_path):
    """--overlap: a worker perceives frame t+1 while t is fused; a bad frame 2 stops the run with
    frames 0 and 1 fused and kept, and with --skip-bad-frames the run goes on past it."""
    d = _kitchen(shared_data, tmp_path)
    (d / "frame-000002.depth.png").unlink()
    args = [str(d), "--out", str(tmp_path / "out"), "-q", "--overlap", "on"]
    text = _one_line_error(runner.invoke(build_app, args))
    assert "frame-000002.depth.png: file not found" in text and "map of the 2 frames" in text
    assert VoxelMap.load(tmp_path / "out" / "map.npz").n_integrations == 2
    res = runner.invoke(build_app, [*args, "--skip-bad-frames"])
    assert res.exit_code == 0, res.output
    metrics = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert metrics["frames"] == 2 and metrics["skipped_frames"] == 1


def test_skip_bad_frames_turns_errors_into_warnings(shared_data, tmp_path):
    d = _kitchen(shared_data, tmp_path)
    (d / "frame-000001.depth.png").unlink()
    res = runner.invoke(
        build_app, [str(d), "--out", str(tmp_path / "out"), "-q", "--skip-bad-frames"]
    )
    assert res.exit_code == 0, res.output
    metrics = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert metrics["frames"] == 2 and metrics["skipped_frames"] == 1
    assert any("frame-000001.depth.png" in w for w in metrics["warnings"])


def test_nan_and_negative_depth_are_dropped_and_counted(shared_data, tmp_path):
    from evmap.mapping.backproject import backproject_depth

    depth = np.full((4, 5), 2.0, np.float32)
    depth[0, 0], depth[1, 1], depth[2, 2], depth[3, 3] = np.nan, -1.0, np.inf, 0.0
    bp = backproject_depth(depth, np.array([[5.0, 0, 2], [0, 5, 2], [0, 0, 1]]), np.eye(4))
    assert len(bp.points_world) == 16 and bp.n_invalid == 4


def test_wrong_checkpoint_and_corrupt_resume(shared_data, tmp_path):
    import torch
    from evmap.perception.segmenter import make_segmenter

    torch.save(make_segmenter("rgb", 3).state_dict(), tmp_path / "plain.pt")
    text = _one_line_error(
        runner.invoke(
            build_app,
            [ROOM, "--checkpoint", str(tmp_path / "plain.pt"), "--out", str(tmp_path / "o")],
        )
    )
    assert "plain.pt: not an evmap checkpoint" in text
    out = tmp_path / "run"
    assert runner.invoke(build_app, [ROOM, "--out", str(out), "-n", "2", "-q"]).exit_code == 0
    raw = bytearray((out / "checkpoint" / "checkpoint.npz").read_bytes())
    raw[len(raw) // 3] ^= 0x55
    (out / "checkpoint" / "checkpoint.npz").write_bytes(bytes(raw))
    text = _one_line_error(runner.invoke(build_app, [ROOM, "--out", str(out), "--resume", "-q"]))
    assert "checkpoint/checkpoint.npz" in text and ("checksum" in text or "not a readable" in text)


def test_max_voxels_stops_and_keeps_the_map(tmp_path):
    res = runner.invoke(
        build_app, [ROOM, "--out", str(tmp_path / "o"), "--max-voxels", "500", "-q"]
    )
    assert res.exit_code == 0
    assert "max_voxels 500" in res.output
    metrics = json.loads((tmp_path / "o" / "metrics.json").read_text())
    assert metrics["frames"] < 12 and metrics["voxels"] >= 500


def _run_bg(args, env=None):
    return subprocess.Popen(
        [_map_build(), *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env
    )


def _wait_for_cursor(path: Path, at_least: int, proc, timeout_s=120):
    t0 = time.time()
    while time.time() - t0 < timeout_s:
        if path.is_file():
            try:
                if json.loads(path.read_text())["next_position"] >= at_least:
                    return
            except (json.JSONDecodeError, KeyError):
                pass
        if proc.poll() is not None:
            pytest.fail(f"map-build ended early: {proc.communicate()}")
        time.sleep(0.05)
    pytest.fail("no checkpoint appeared")


def test_sigkill_then_resume_equals_uninterrupted_run(tmp_path):
    seq = "synthetic://room?n_frames=16&width=96&height=72"
    common = ["--corruptions", "motion_blur,dark", "-q", "--checkpoint-every", "2"]
    full = subprocess.run(
        [_map_build(), seq, "--out", str(tmp_path / "full"), *common],
        capture_output=True,
        text=True,
    )
    assert full.returncode == 0, full.stderr
    proc = _run_bg([seq, "--out", str(tmp_path / "killed"), *common])
    _wait_for_cursor(tmp_path / "killed" / "checkpoint" / "cursor.json", 6, proc)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    # the last checkpoint is loadable whatever the kill interrupted
    from evmap.mapping.map_files import load_npz

    assert "cursor" in load_npz(tmp_path / "killed" / "checkpoint" / "checkpoint.npz")
    resumed = subprocess.run([_map_build(), seq, "--out", str(tmp_path / "killed"), *common, "--resume"],
                             capture_output=True, text=True)  # fmt: skip
    assert resumed.returncode == 0, resumed.stderr
    a = np.load(tmp_path / "full" / "map.npz")
    b = np.load(tmp_path / "killed" / "map.npz")
    np.testing.assert_array_equal(a["keys"], b["keys"])
    np.testing.assert_array_equal(a["state"], b["state"])
    np.testing.assert_array_equal(a["n_obs"], b["n_obs"])


def test_sigterm_saves_and_exits_cleanly(tmp_path):
    seq = "synthetic://room?n_frames=400&width=64&height=48"
    proc = _run_bg([seq, "--out", str(tmp_path / "t"), "-q", "--checkpoint-every", "1"])
    _wait_for_cursor(tmp_path / "t" / "checkpoint" / "cursor.json", 3, proc)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert "interrupted by signal" in err and "Traceback" not in err
    metrics = json.loads((tmp_path / "t" / "metrics.json").read_text())
    assert metrics["interrupted"] and 3 <= metrics["frames"] < 400
    assert VoxelMap.load(tmp_path / "t" / "map.npz").n_integrations == metrics["frames"]


# Property-based fuzzing --------------------------------------------------------------------------

FUZZ = settings(
    max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)


def _valid_frames():
    """Mostly valid frames: finite points anywhere in ±50 m (both signs), BPA rows on the simplex."""
    n = st.integers(1, 40)
    return n.flatmap(lambda k: st.tuples(
        hnp.arrays(np.float64, (k, 3), elements=st.floats(-50, 50, allow_nan=False, width=32)),
        hnp.arrays(np.float64, (k, 4), elements=st.floats(0.001, 1.0, allow_nan=False)),
    ))  # fmt: skip


@FUZZ
@given(frame=_valid_frames())
def test_integrate_valid_frames_fuses_every_point(frame):
    points, raw = frame
    masses = (raw / raw.sum(1, keepdims=True)).astype(np.float32)
    vm = VoxelMap(0.05, 3)
    vm.integrate(points, masses)  # must not reject a valid frame
    v = vm.decode()
    assert len(v) == len(np.unique(np.floor(points / 0.05).astype(np.int64), axis=0))
    assert v.n_obs.sum() == len(v)  # frame_mean: one source per voxel
    assert np.isfinite(v.probs).all() and np.allclose(v.masses.sum(1) + v.ignorance, 1, atol=1e-4)
    found, view = vm.query(points)
    assert found.all()
    assert (np.abs(view.centers - points) <= 0.025 + 1e-6).all()


@FUZZ
@given(
    points=hnp.arrays(
        np.float64,
        st.tuples(st.integers(1, 40), st.sampled_from([3, 2])),
        elements=st.floats(allow_nan=True, allow_infinity=True, width=32),
    ),  # fmt: skip
    masses=hnp.arrays(
        np.float32,
        st.tuples(st.integers(1, 40), st.sampled_from([4, 3])),
        elements=st.one_of(st.floats(-2, 2, width=32), st.just(float("nan"))),
    ),  # fmt: skip
)
def test_integrate_with_hostile_arrays(points, masses):
    """Mostly invalid frames: rejected in one line with the map unchanged, or — when they happen to
    be valid — fused consistently."""
    vm = VoxelMap(0.05, 3)
    vm.integrate(np.zeros((1, 3)), np.full((1, 4), 0.25))
    before = vm.to_arrays()
    valid = (
        points.shape[1] == 3 and masses.shape == (len(points), 4) and np.isfinite(points).all()
        and np.isfinite(masses).all() and (masses >= 0).all() and np.allclose(masses.sum(1), 1, atol=1e-3)
        and (np.abs(points) < 1e6).all()
    )  # fmt: skip
    try:
        vm.integrate(points, masses)
    except ValueError as exc:
        assert not valid, f"a valid frame was rejected: {exc}"
        assert str(exc) and "\n" not in str(exc)
        after = vm.to_arrays()
        for key in ("keys", "state", "n_obs"):
            np.testing.assert_array_equal(after[key], before[key])
        return
    assert valid, "an invalid frame was accepted"
    v = vm.decode()
    assert np.isfinite(v.probs).all() and np.isfinite(v.ignorance).all()
    assert np.allclose(v.masses.sum(1) + v.ignorance, 1, atol=1e-4)


@FUZZ
@given(data=st.binary(max_size=300), kind=st.sampled_from(["pose", "depth", "color", "intrinsics"]))
def test_sevenscenes_reader_with_hostile_files(data, kind, shared_data, tmp_path_factory):
    d = tmp_path_factory.mktemp("fuzz")
    for suffix in ("color.jpg", "depth.png", "pose.txt"):
        shutil.copy(shared_data / SEVEN / f"frame-000000.{suffix}", d / f"frame-000000.{suffix}")
    target = {"pose": "frame-000000.pose.txt", "depth": "frame-000000.depth.png",
              "color": "frame-000000.color.jpg", "intrinsics": "camera-intrinsics.txt"}[kind]  # fmt: skip
    (d / target).write_bytes(data)
    try:
        f = open_sequence(d)[0]
    except DatasetError as exc:
        assert "\n" not in str(exc) and str(d) in str(exc)
        return
    assert f.depth_m.shape == f.rgb.shape[:2] and np.isfinite(f.world_from_sensor).all()


@FUZZ
@given(n_bytes=st.integers(0, 200), label_bytes=st.integers(0, 80))
def test_semantickitti_reader_with_hostile_sizes(n_bytes, label_bytes, tmp_path_factory):
    d = tmp_path_factory.mktemp("kitti")
    rng = np.random.default_rng(n_bytes)
    (d / "000000.bin").write_bytes(rng.integers(0, 256, n_bytes, dtype=np.uint8).tobytes())
    (d / "000000.label").write_bytes(rng.integers(0, 256, label_bytes, dtype=np.uint8).tobytes())
    try:
        f = open_sequence(d, format="semantickitti")[0]
    except DatasetError as exc:
        assert "\n" not in str(exc) and "000000" in str(exc)
        return
    assert len(f.points) == len(f.labels) == n_bytes // 16 and np.isfinite(f.points).all()


def test_more_bad_inputs_through_the_cli(shared_data, tmp_path):
    # a truncated LiDAR scan
    d = tmp_path / "kitti"
    d.mkdir()
    (d / "000000.bin").write_bytes(np.zeros(10, np.float32).tobytes())
    text = _one_line_error(runner.invoke(build_app, [str(d), "--out", str(tmp_path / "o1"), "-q"]))
    assert "000000.bin: truncated scan" in text
    # a pose far outside the voxel key range (±52 km at 5 cm)
    k = _kitchen(shared_data, tmp_path, n=1)
    T = np.eye(4)
    T[0, 3] = 1e6
    np.savetxt(k / "frame-000000.pose.txt", T)
    text = _one_line_error(runner.invoke(build_app, [str(k), "--out", str(tmp_path / "o2"), "-q"]))
    assert "frame 0" in text and "outside the voxel key range" in text


def test_empty_frame_is_not_an_error(shared_data, tmp_path):
    k = _kitchen(shared_data, tmp_path, n=2)
    Image.fromarray(np.zeros((480, 640), np.uint16)).save(
        k / "frame-000001.depth.png"
    )  # no valid depth
    res = runner.invoke(build_app, [str(k), "--out", str(tmp_path / "o"), "-q"])
    assert res.exit_code == 0, res.output
    m = json.loads((tmp_path / "o" / "metrics.json").read_text())
    assert m["frames"] == 2 and m["invalid_depth_pixels"] >= 480 * 640
