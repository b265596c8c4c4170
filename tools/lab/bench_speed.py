"""``map-bench --only-speed``: the default real pipeline against the networks it runs, in one run.

Each ratio compares two rates measured on the same frames in the same process, so a slower or
busier machine moves both sides:

* **camera** — default ``map-build`` on the 7-Scenes kitchen at 640×480 (frames 100–139, which no
  α-Net was trained on; MOSAIC, its α-Net, the depth's geometry, ``overlap on``), after a warm-up
  run, against the segmenter alone on the same frames (its LiteRT interpreter's ``invoke`` on the
  letterboxed frames, the input prepared beforehand); and the same run writing ``--rrd``.
* **a lever** — the same run with ``--alpha-working-scale 240`` (not the default: it finds fewer
  corrupted pixels), for what the α-Net's size costs.
* **replay** — ``--predictions`` of the predictions that run saved, against the fusion kernel
  alone (:func:`evmap.tools.lab.bench.kernel_ms`) on the same frames.
* **integrate** — the stage that wraps the kernel (its median ms a frame in a replay with
  ``overlap off``, so that nothing runs beside it) against the kernel alone on the same frames.
* **lidar** — :func:`evmap.tools.lab.bench.bench_lidar`: map-build on real scans against the
  network + KNN.

With ``profile_to``, map-build's default run is also sampled by py-spy (where it is installed) and
the raw stacks and a table of the functions that take the most of it are written there.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

SPEED_TARGETS = {"frames_per_s": 15.0, "of_segmenter": 0.8, "rrd_of_plain": 0.9, "replay_of_kernel": 0.5,
                 "integrate_over_kernel": 1.3, "lidar_of_network": 0.8}  # fmt: skip
"""Issue 56's targets: end-to-end frames/s on the kitchen, and the ratios above."""
FRAMES = (100, 140)
"""The kitchen frames timed (positions; none of them trained an α-Net)."""


def segmenter_alone(perceiver, frames) -> dict:
    """The LiteRT segmenter's own rate on ``frames``: its input prepared (letterboxed, quantised)
    beforehand, then ``invoke`` alone, each frame once after a warm-up of two."""
    logits = perceiver.segmenter.net
    inputs = [logits.quantised_input(None, f.rgb) for f in frames]
    it = logits.interpreter
    for q in inputs[:2]:
        it.set_tensor(logits.input_index, q)
        it.invoke()
    t = time.perf_counter()
    for q in inputs:
        it.set_tensor(logits.input_index, q)
        it.invoke()
    wall = time.perf_counter() - t
    return {"network": logits.path.name, "frames": len(inputs), "ms_per_frame": 1e3 * wall / len(inputs),
            "frames_per_s": len(inputs) / wall}  # fmt: skip


def _build(seq: Path, out: Path, perception: dict, rerun: dict | None = None, cache: dict | None = None):
    """One ``map-build`` run of ``FRAMES`` of ``seq`` (the default options plus ``perception``)."""
    from ..config import load_config
    from ..pipeline import MapBuildPipeline

    cfg = load_config(None, {"data": {"sequence": str(seq), "frames": f"{FRAMES[0]}:{FRAMES[1]}"},
                             "perception": dict(perception), "rerun": rerun or {},
                             "output": {"out_dir": str(out)}})  # fmt: skip
    pipe = MapBuildPipeline(cfg, perception_cache=cache)
    return pipe, pipe.run()


def _row(pipe, m: dict) -> dict:
    from ..pipeline import STAGES

    per = {s: float(np.median([f.get(s, 0.0) for f in pipe.frame_stage_ms])) for s in STAGES}
    return {"frames": m["frames"], "frames_per_s": m["frames_per_s"], "median_ms": per,
            "perceive_parts_ms": m.get("perceive_ms_per_frame", {}), "cores_busy": m["stage_cores_busy"]}  # fmt: skip


def bench_speed(models: Path | None, data: Path | None, lidar: bool = True, profile_to: Path | None = None) -> dict | None:
    """The figures of issue 56 (module doc); None without the kitchen or MOSAIC."""
    from evmap.perception.presets import PRESETS

    from .bench import bench_lidar, kernel_ms

    kitchen = data / "7scenes-redkitchen-seq01" if data is not None else None
    mosaic = models / PRESETS["mosaic"].file if models is not None else None
    if kitchen is None or not kitchen.is_dir() or mosaic is None or not mosaic.is_file():
        return None
    res: dict = {"recording": f"7-Scenes kitchen frames {FRAMES[0]}-{FRAMES[1] - 1}, 640x480"}
    default = {"models": str(models)}  # the default segmenter (auto: MOSAIC) found in the models folder
    cache: dict = {}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        _build(kitchen, tmp / "warmup", default | {"save_predictions": str(tmp / "pred")}, cache=cache)
        pipe, m = _build(kitchen, tmp / "plain", default, cache=cache)
        res["segmenter"] = m["segmenter"]
        res["default"] = _row(pipe, m)
        res["kernel_ms"] = kernel_ms(pipe)
        frames = [pipe.source.load(i) for i in pipe.source.indices]
        res["segmenter_alone"] = segmenter_alone(pipe.perceiver, frames)
        pipe_r, m_r = _build(kitchen, tmp / "rrd", default, {"rrd": str(tmp / "rrd" / "run.rrd")}, cache)
        res["rrd"] = _row(pipe_r, m_r)
        # a lever, not the default: the α-Net on frames shrunk to 240 rows (it finds fewer corruptions)
        pipe_w, m_w = _build(kitchen, tmp / "ws240", default | {"alpha_working_scale": 240}, cache=cache)
        res["alpha_working_scale_240"] = _row(pipe_w, m_w) | {"mean_alpha": m_w["mean_alpha"]}
        pipe_p, m_p = _build(kitchen, tmp / "replay", {"predictions": str(tmp / "pred")})
        res["replay"] = _row(pipe_p, m_p)
        res["replay_kernel_ms"] = kernel_ms(pipe_p)
        # the stage around the kernel like for like: one thread at a time, nothing beside it
        pipe_s, m_s = _build(kitchen, tmp / "replay-sequential", {"predictions": str(tmp / "pred"), "overlap": "off"})
        res["replay_sequential"] = _row(pipe_s, m_s)
        if profile_to is not None:
            res["profile"] = profile_run(kitchen, models, tmp / "profiled", profile_to)
    if lidar:
        res["lidar"] = bench_lidar(models, data, 5)
    res["targets"] = speed_targets(res)
    return res


def speed_targets(res: dict) -> dict:
    """Each target of :data:`SPEED_TARGETS` with its measured value."""
    t = SPEED_TARGETS
    d = res["default"]
    out = {
        f"map-build >= {t['frames_per_s']:g} frames/s": d["frames_per_s"],
        f"map-build >= {t['of_segmenter']:g}x the segmenter alone": d["frames_per_s"] / res["segmenter_alone"]["frames_per_s"],
        f"with --rrd >= {t['rrd_of_plain']:g}x without": res["rrd"]["frames_per_s"] / d["frames_per_s"],
        f"replay >= {t['replay_of_kernel']:g}x the kernel alone": res["replay"]["frames_per_s"] * res["replay_kernel_ms"] / 1e3,
        f"integrate <= {t['integrate_over_kernel']:g}x the kernel (replay, overlap off)":
            res["replay_sequential"]["median_ms"]["integrate"] / res["replay_kernel_ms"],
    }  # fmt: skip
    lid = res.get("lidar")
    if lid and "map_build" in lid:
        net = max(lid[b]["network_knn_scans_per_s"] for b in ("torch", "onnx"))
        out[f"LiDAR map-build >= {t['lidar_of_network']:g}x network + KNN"] = lid["map_build"]["frames_per_s"] / net
    bounds = [t["frames_per_s"], t["of_segmenter"], t["rrd_of_plain"], t["replay_of_kernel"], t["integrate_over_kernel"],
              t["lidar_of_network"]]  # fmt: skip
    return {k: {"measured": v, "met": (v <= b) if "<=" in k else (v >= b)} for (k, v), b in zip(out.items(), bounds)}


def profile_run(seq: Path, models: Path, out_dir: Path, profile_to: Path) -> dict:
    """``map-build`` of ``FRAMES`` of ``seq`` under py-spy (100 samples a second, every thread):
    the raw stacks (``profile_to/map-build.pyspy.txt``) and the functions holding the most samples
    (``profile_to/map-build.pyspy-top.txt``: share of samples in which a function is on the
    stack, and in which it is the innermost); ``{"skipped": why}`` without py-spy."""
    spy = shutil.which("py-spy") or str(Path(sys.executable).with_name("py-spy"))
    if not Path(spy).is_file():
        return {"skipped": "py-spy is not installed (pip install -e '.[bench]')"}
    build = shutil.which("map-build") or str(Path(sys.executable).with_name("map-build"))
    profile_to.mkdir(parents=True, exist_ok=True)
    raw = profile_to / "map-build.pyspy.txt"
    cmd = [spy, "record", "--format", "raw", "--rate", "100", "--threads", "--nonblocking", "-o", str(raw), "--",
           build, str(seq), "--out", str(out_dir), "--frames", f"{FRAMES[0]}:{FRAMES[1]}", "--models", str(models)]  # fmt: skip
    done = subprocess.run(cmd, capture_output=True, text=True)
    if done.returncode != 0 or not raw.is_file():
        last = (done.stderr.strip().splitlines() or ["no output"])[-1][:200]
        return {"skipped": f"py-spy failed ({last})"}
    top = profile_table(raw)
    (profile_to / "map-build.pyspy-top.txt").write_text(top + "\n")
    return {"raw": str(raw), "top": str(profile_to / "map-build.pyspy-top.txt")}


def profile_table(raw: Path, rows: int = 25) -> str:
    """Two tables of a py-spy ``raw`` profile: the functions innermost in the most samples (where
    the time is spent, any library), and evmap's own functions on the stack in the most samples
    (which of its stages spends it, callees included)."""
    import collections
    import re

    own_dirs = ("tools/", "perception/", "mapping/", "datasets/", "base/")
    total, inclusive, own = 0, collections.Counter(), collections.Counter()
    for line in raw.read_text().splitlines():
        stack, _, n = line.rpartition(" ")
        if not n.isdigit():
            continue
        count = int(n)
        total += count
        names = [re.sub(r":\d+\)$", ")", f) for f in stack.split(";")]
        for name in set(names):
            inclusive[name] += count
        own[names[-1]] += count

    def pct(n: int) -> str:
        return f"{100 * n / max(total, 1):6.1f}"

    ours = [(k, v) for k, v in inclusive.most_common() if re.search(r"\((?:%s)" % "|".join(own_dirs), k)]
    lines = [f"{total} samples (100 a second, every thread)", "", "% innermost  function (file)"]
    lines += [f"{pct(n)}  {name}" for name, n in own.most_common(rows)]
    lines += ["", "% on the stack  evmap function (file)"]
    lines += [f"{pct(n)}  {name}" for name, n in ours[:rows]]
    return "\n".join(lines)


def speed_lines(res: dict | None) -> list[str]:
    """Terminal lines of :func:`bench_speed`."""
    if not res:
        return []
    from ..pipeline import STAGES

    seg = res["segmenter_alone"]
    out = [f"speed on the {res['recording']} ({res['segmenter']}):",
           f"  segmenter alone ({seg['network']}, invoke only): {seg['frames_per_s']:.1f} frames/s ({seg['ms_per_frame']:.1f} ms)"]  # fmt: skip
    for name in ("default", "rrd", "alpha_working_scale_240", "replay", "replay_sequential"):
        if name not in res:
            continue
        r = res[name]
        stages = ", ".join(f"{s} {r['median_ms'][s]:.1f}" for s in STAGES if r["median_ms"][s] >= 0.05)
        out.append(f"  map-build {name:23s} {r['frames_per_s']:6.1f} frames/s; median ms a frame: {stages}")
        parts = ", ".join(f"{k} {v:.1f}" for k, v in r["perceive_parts_ms"].items() if v >= 0.05)
        if parts:
            out.append(f"    perceive's parts (mean ms a frame): {parts}")
    out.append(f"  fusion kernel alone: {res['kernel_ms']:.2f} ms a frame (default run), {res['replay_kernel_ms']:.2f} (replay)")
    lid = res.get("lidar")
    if lid and "map_build" in lid:
        net = max(lid[b]["network_knn_scans_per_s"] for b in ("torch", "onnx"))
        out.append(f"  LiDAR: network + KNN {net:.1f} scans/s, map-build {lid['map_build']['frames_per_s']:.1f} scans/s "
                   f"({lid['map_build']['scans']} scans)")  # fmt: skip
    for k, v in res["targets"].items():
        out.append(f"  {k}: {v['measured']:.2f} {'met' if v['met'] else 'NOT met'}")
    prof = res.get("profile")
    if prof:
        out.append(f"  profile: {prof.get('top') or prof.get('skipped')}")
    return out
