"""map-bench --only-speed's arithmetic, on hand-made results: the ratios it judges, the README row
written from them, and the profile tables read from a py-spy raw file (no timing here)."""

from __future__ import annotations

import pytest
from evmap.tools.lab.bench_docs import speed_row
from evmap.tools.lab.bench_speed import profile_table, speed_targets


def _result(default_fps=10.0, rrd_fps=9.0):
    row = lambda fps, integrate=9.0: {"frames_per_s": fps, "median_ms": {"integrate": integrate}}  # noqa: E731
    return {"default": row(default_fps), "rrd": row(rrd_fps), "replay": row(80.0),
            "replay_sequential": row(60.0, integrate=6.0), "segmenter_alone": {"frames_per_s": 20.0},
            "kernel_ms": 5.0, "replay_kernel_ms": 5.0,
            "lidar": {"torch": {"network_knn_scans_per_s": 2.0}, "onnx": {"network_knn_scans_per_s": 4.0},
                      "map_build": {"frames_per_s": 3.6}}}  # fmt: skip


def test_speed_targets_are_the_ratios_of_one_run():
    t = {k: v for k, v in speed_targets(_result()).items()}
    fps = next(v for k, v in t.items() if k.endswith("frames/s"))
    assert fps["measured"] == pytest.approx(10.0) and not fps["met"]  # against 15 frames/s
    ratio = next(v for k, v in t.items() if "segmenter alone" in k)
    assert ratio["measured"] == pytest.approx(0.5) and not ratio["met"]
    assert next(v for k, v in t.items() if "--rrd" in k)["measured"] == pytest.approx(0.9)
    assert next(v for k, v in t.items() if "--rrd" in k)["met"]  # 0.9 >= 0.9
    assert next(v for k, v in t.items() if k.startswith("replay"))["measured"] == pytest.approx(0.4)  # 80 fps × 5 ms
    integrate = next(v for k, v in t.items() if k.startswith("integrate"))
    assert integrate["measured"] == pytest.approx(1.2) and integrate["met"]  # the sequential run's 6 / 5 ms
    lidar = next(v for k, v in t.items() if k.startswith("LiDAR"))
    assert lidar["measured"] == pytest.approx(0.9) and lidar["met"]  # 3.6 against the faster backend's 4.0


def test_readme_row_says_what_the_run_met():
    res = _result()
    res["targets"] = speed_targets(res)
    row = speed_row(res)
    assert row.startswith("| `map-build` end to end on the kitchen, 640×480 |")
    assert "10.0 frames/s, 0.50× MOSAIC alone" in row and "targets 15 and 0.8×: not met" in row
    assert "`--rrd` 0.90×" in row and "0.40× the fusion kernel" in row and "LiDAR 0.90×" in row
    fast = _result(default_fps=16.0, rrd_fps=15.0)
    fast["targets"] = speed_targets(fast)
    assert "targets 15 and 0.8×: met" in speed_row(fast)


def test_profile_tables_from_a_raw_file(tmp_path):
    raw = tmp_path / "p.txt"
    raw.write_text("main (build.py:3);fuse (tools/pipeline.py:10);integrate (mapping/voxel_map.py:20) 3\n"
                   "main (build.py:3);invoke (ai_edge_litert/interpreter.py:5) 1\n")  # fmt: skip
    text = profile_table(raw)
    assert text.startswith("4 samples")
    innermost, ours = text.split("% on the stack")
    assert "  75.0  integrate (mapping/voxel_map.py)" in innermost and "  25.0  invoke (ai_edge_litert/interpreter.py)" in innermost
    assert "  75.0  fuse (tools/pipeline.py)" in ours and "main (build.py)" not in ours and "invoke" not in ours
