"""``map-bench``: fusion, perception and end-to-end throughput, with baselines measured in the same run.

Every timing is a median over repetitions after a warm-up. Fusion frames are 640x480 depth renders
of ``synthetic://room`` along its moving camera (so the map grows), back-projected once before
timing; their BPAs come from random evidence. Baselines: a straightforward vectorised torch fusion
(unique + ``index_add_`` of per-point additive vectors), a per-point pairwise Dempster loop into a
dict (timed on a subsample), Open3D ``VoxelBlockGrid`` TSDF integration of the same depth frames at
the same voxel size, and the memory-bandwidth bound (measured copy bandwidth / bytes per point).
"""

from __future__ import annotations

import json
import os
import platform
import resource
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
from evmap.mapping import ds


def _median_time(fn, reps: int, warmup: int = 1) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def machine() -> dict:
    """What the numbers were measured on."""
    import torch

    return {"cpu": platform.processor() or platform.machine(), "cores": os.cpu_count(), "python": platform.python_version(),
            "torch": str(torch.__version__), "torch_threads": torch.get_num_threads(), "numpy": np.__version__}  # fmt: skip


def room_frames(n: int, width: int = 640, height: int = 480, seed: int = 3):
    """Depth frames of the synthetic room: (points_world (N, 3) float32, depth, K, pose) per frame."""
    from evmap.datasets import open_sequence
    from evmap.mapping.backproject import backproject_depth

    seq = open_sequence(
        "synthetic://room", n_frames=n, width=width, height=height, seed=seed, orbit_fraction=0.3
    )
    out = []
    for f in seq:
        bp = backproject_depth(
            f.depth_m, f.K, f.world_from_sensor, min_depth_m=0.05, max_depth_m=20
        )
        out.append((bp.points_world, f.depth_m, f.K, f.world_from_sensor))
    return out


def random_bpa(n: int, k: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    e = rng.gamma(0.7, 3.0, (n, k)).astype(np.float32)
    return ds.evidence_to_bpa(e).astype(np.float32)


# Fusion -----------------------------------------------------------------------------------------


def bench_fusion(frames, bpas, reps: int, voxel_size_m: float = 0.05) -> dict:
    """``VoxelMap.integrate`` over the frames into one growing map; per-frame median."""
    from evmap.mapping.voxel_map import VoxelMap

    k = bpas[0].shape[1] - 1
    per_frame: list[float] = []
    maps = []
    for _ in range(reps):
        vm = VoxelMap(voxel_size_m, k)
        vm.integrate(frames[0][0], bpas[0])  # warm-up (compilation, first allocation)
        vm = VoxelMap(voxel_size_m, k)
        for (pts, *_), m in zip(frames, bpas):
            t = time.perf_counter()
            vm.integrate(pts, m)
            per_frame.append(time.perf_counter() - t)
        maps.append(vm)
    dt = statistics.median(per_frame)
    n = len(frames[0][0])
    return {"frames_per_s": 1 / dt, "points_per_s": n / dt, "ms_per_frame": 1e3 * dt, "points_per_frame": n,
            "voxels": len(maps[-1]), "bytes_per_voxel": maps[-1].nbytes / max(len(maps[-1]), 1)}  # fmt: skip


def torch_naive_fusion(frames, bpas, voxel_size_m: float = 0.05) -> tuple[float, object]:
    """The baseline: torch unique + index_add_ of per-point additive vectors, merged by sort."""
    import torch

    keys_g = torch.zeros(0, dtype=torch.int64)
    state_g = torch.zeros((0, bpas[0].shape[1]), dtype=torch.float32)
    times = []
    for (pts, *_), m in zip(frames, bpas):
        t = time.perf_counter()
        p = torch.from_numpy(pts)
        mm = torch.from_numpy(m)
        ijk = torch.floor(p.double() / voxel_size_m).long() + (1 << 20)
        keys = (ijk[:, 0] << 42) | (ijk[:, 1] << 21) | ijk[:, 2]
        k = mm.shape[1] - 1
        u = mm[:, k:].clamp_min(ds.EPS_U)
        a = torch.cat([torch.log1p(mm[:, :k] / u), torch.log(u)], 1)  # per-point logarithms
        uniq, inv = torch.unique(keys, return_inverse=True)
        sums = torch.zeros((len(uniq), k + 1)).index_add_(0, inv, a)
        all_keys = torch.cat([keys_g, uniq])
        merged, inv2 = torch.unique(all_keys, return_inverse=True)
        new_state = torch.zeros((len(merged), k + 1)).index_add_(
            0, inv2, torch.cat([state_g, sums])
        )
        keys_g, state_g = merged, new_state
        times.append(time.perf_counter() - t)
    return statistics.median(times), (keys_g, state_g)


def pairwise_loop_fusion(pts, m, n_points: int, voxel_size_m: float = 0.05) -> float:
    """Seconds per point of the textbook per-point loop: pairwise Dempster into a dict."""
    store: dict[tuple[int, int, int], np.ndarray] = {}
    start = (
        len(pts) // 2 - n_points // 2
    )  # a contiguous run of pixels: voxels are revisited as in a frame
    idx = range(start, start + n_points)
    t = time.perf_counter()
    for i in idx:
        key = tuple(int(c) for c in np.floor(pts[i] / voxel_size_m))
        if key in store:
            store[key], _ = ds.dempster_combine(store[key], m[i])
        else:
            store[key] = m[i].astype(np.float64)
    return (time.perf_counter() - t) / n_points


def open3d_tsdf(frames, reps: int, voxel_size_m: float = 0.05) -> float:
    """Median seconds per frame of Open3D VoxelBlockGrid TSDF integration of the same depths."""
    import open3d as o3d
    import open3d.core as o3c

    def run():
        vbg = o3d.t.geometry.VoxelBlockGrid(("tsdf", "weight"), (o3c.float32, o3c.float32), ((1), (1)),
                                            voxel_size_m, 8, 100_000, o3c.Device("CPU:0"))  # fmt: skip
        times = []
        for _, depth, K, T in frames:
            d = o3d.t.geometry.Image(o3c.Tensor(np.round(depth * 1000).astype(np.uint16)))
            intr = o3c.Tensor(K)
            extr = o3c.Tensor(np.linalg.inv(T))
            t = time.perf_counter()
            blocks = vbg.compute_unique_block_coordinates(d, intr, extr, 1000.0, 20.0)
            vbg.integrate(blocks, d, intr, extr, 1000.0, 20.0)
            times.append(time.perf_counter() - t)
        return times

    run()
    return statistics.median([t for _ in range(reps) for t in run()])


def bandwidth_bound(k: int) -> dict:
    """Copy bandwidth of this machine and the points/s it allows at ``12 + 4(K+1)`` bytes per point."""
    a = np.ones(64 * 2**20 // 8)
    b = np.empty_like(a)
    dt = _median_time(lambda: np.copyto(b, a), 5)
    bw = 2 * a.nbytes / dt  # read + write
    per_point = 12 + 4 * (k + 1)
    return {"bandwidth_gb_per_s": bw / 1e9, "bytes_per_point": per_point, "points_per_s": bw / per_point,
            "frames_per_s": bw / per_point / (640 * 480)}  # fmt: skip


# Perception and end to end -----------------------------------------------------------------------


def bench_perception(k: int, reps: int) -> dict:
    """Segmenter (K classes, untrained weights) + the shipped α-Net frames/s at 320x240 and 640x480."""
    import torch
    from evmap.perception.checkpoint import load_alpha_net
    from evmap.perception.segmenter import make_segmenter

    from ..config import DEFAULT_ALPHA

    seg, alpha = make_segmenter("rgb", k).eval(), load_alpha_net(DEFAULT_ALPHA["evmap"])[0]
    out = {}
    for w, h in ((320, 240), (640, 480)):
        x = torch.rand(1, 3, h, w)

        def step(x=x):
            with torch.inference_mode():
                seg(x)
                alpha(x)

        dt = _median_time(step, reps, warmup=2)
        with torch.inference_mode():
            dt_alpha = _median_time(lambda x=x: alpha(x), reps, warmup=1)
        out[f"{w}x{h}"] = {
            "frames_per_s": 1 / dt,
            "ms_per_frame": 1e3 * dt,
            "alpha_net_ms": 1e3 * dt_alpha,
        }
    return out


def _network_list(models: Path | None, h: int, w: int) -> list[tuple[str, str, str | None]]:
    """``(name, segmenter kind, checkpoint)`` of the networks benchmarked at ``h × w``."""
    nets: list[tuple[str, str, str | None]] = [("fastfcn", "evmap", None)]
    if models is not None:
        espnet = models / "espnet" / "espnet_p_2_q_8.pth"
        v2 = models / "espnetv2-voc" / f"espnetv2_s2_voc_{h}x{w}.onnx"
        if espnet.is_file():
            nets.append(("espnet", "espnet", str(espnet)))
        if v2.is_file():
            nets.append(("espnetv2", "onnx", str(v2)))
        from evmap.perception.presets import PRESETS

        int8 = models / PRESETS["ade20k"].file  # LiteRT, the preset with each quantisation
        for quant, path in (("int8", int8), ("uint8", int8.with_name(int8.name.replace("int8", "uint8")))):
            if path.is_file():
                nets.append((f"ade20k-{quant}", "ade20k", str(path)))
    return nets


def bench_networks(models: Path | None, reps: int, n_frames: int) -> dict:
    """Real networks at 320x240 and 640x480, torch vs onnxruntime, in the same run.

    Per network, size and runtime: perception (segmenter + shipped α-Net + discounting, one
    ``Perceiver.perceive`` of a rendered frame) and end-to-end ``map-build`` (perceive,
    back-project, integrate) on a recorded RGB-D sequence of that size. ESPNetv2 exists only as
    ONNX (no torch row). ``auto`` (FastFCN only: torch segmenter, onnxruntime α-Net) is what
    map-build does by default; for ESPNet its default equals the ``onnx`` row.
    """
    from evmap.datasets import open_sequence
    from evmap.perception.perceiver import Perceiver

    from ..config import load_config
    from ..perception_loader import SegmenterOptions, load_perception
    from ..pipeline import MapBuildPipeline

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for w, h in ((320, 240), (640, 480)):
            seq_dir = Path(tmp) / f"seq{w}"
            write_recording(seq_dir, n_frames, w, h, 6)
            frame = open_sequence("synthetic://room", n_frames=2, width=w, height=h)[1]
            for name, kind, ck in _network_list(models, h, w):
                runtimes = {"fastfcn": ("torch", "onnx", "auto"), "espnet": ("torch", "onnx")}
                for runtime in runtimes.get(name, ("litert",) if kind == "ade20k" else ("onnx",)):
                    backend = "auto" if runtime == "litert" else runtime  # the α-Net's runtime
                    loaded = load_perception(kind, ck, None, SegmenterOptions(backend=backend))
                    perc = Perceiver(loaded.segmenter, loaded.alpha_net, "scale", device="cpu")
                    dt = _median_time(lambda p=perc, f=frame: p.perceive(f), reps, warmup=2)

                    def config(
                        out: str,
                        frames: int | None,
                        kind=kind,
                        ck=ck,
                        backend=backend,
                        seq_dir=seq_dir,
                    ):
                        return load_config(None, {"data": {"sequence": str(seq_dir), "max_frames": frames},
                                                  "perception": {"segmenter": kind, "checkpoint": ck, "device": "cpu",
                                                                 "backend": backend},
                                                  "output": {"out_dir": str(Path(tmp) / out)}})  # fmt: skip

                    MapBuildPipeline(config("warmup", 2)).run()
                    m = MapBuildPipeline(config("out", None)).run()
                    st = m["stage_seconds"]
                    core = st["perceive"] + st["backproject"] + st["integrate"]
                    rows.append({"network": name, "size": f"{w}x{h}", "runtime": runtime,
                                 "perception_frames_per_s": 1 / dt, "perception_ms": 1e3 * dt,
                                 "end_to_end_frames_per_s": m["frames"] / core,
                                 "end_to_end_ms_per_frame": m["stage_ms_per_frame"]})  # fmt: skip
    faster = {}
    for r in rows:
        key = (r["network"], r["size"])
        if (
            key not in faster
            or r["end_to_end_frames_per_s"] > faster[key]["end_to_end_frames_per_s"]
        ):
            faster[key] = r
    from ..perception_loader import default_runtime

    auto = {
        f"{n} {s}": {"fastest": r["runtime"], "default": default_runtime(n)}
        for (n, s), r in faster.items()
    }
    return {"rows": rows, "auto": auto, "models": str(models) if models else None}


PIPELINE_TARGETS = {"load": 5.0, "backproject": 4.0}
"""Stage budgets at 640×480 (ms a frame, median): the pipeline issue's targets."""
INTEGRATE_OVER_KERNEL = 1.5
"""The integrate stage's budget at 640×480: at most this many times the fusion kernel's own time
on the same points (:func:`kernel_ms`)."""
MAP_TRUST_SHARE = 0.15
"""Map-aware trust's budget at 640×480: its share of a frame's stage time (``--alpha-map on``)."""
E2E_TARGETS = {
    "ade20k-int8 overlap 640x480": 15.0,
    "mosaic overlap 640x480": 8.0,  # the default for real RGB-D (the real-classes issue)
    "fastfcn overlap 320x240": 25.0,
    "replay overlap 640x480": 60.0,
}
"""End-to-end frames/s targets of map-build, judged on its default (``overlap on``) runs."""


def kitchen_recording(folder: Path, n_frames: int, scale: int, source: Path) -> Path:
    """The first ``n_frames`` of a 7-Scenes folder at ``1/scale`` of its size (colour JPEG
    resized by Pillow, depth every ``scale``-th pixel, intrinsics scaled): real frames at 320×240."""
    from PIL import Image

    folder.mkdir(parents=True, exist_ok=True)
    K = np.loadtxt(source / "camera-intrinsics.txt")
    K[:2] /= scale
    np.savetxt(folder / "camera-intrinsics.txt", K)
    for i in range(n_frames):
        stem = f"frame-{i:06d}"
        with Image.open(source / f"{stem}.color.jpg") as im:
            im.resize((im.width // scale, im.height // scale), Image.Resampling.BILINEAR).save(
                folder / f"{stem}.color.jpg", quality=95
            )
        with Image.open(source / f"{stem}.depth.png") as im:
            Image.fromarray(np.asarray(im)[::scale, ::scale]).save(folder / f"{stem}.depth.png")
        (folder / f"{stem}.pose.txt").write_bytes((source / f"{stem}.pose.txt").read_bytes())
    return folder


def kernel_ms(pipe, n_frames: int = 5, repeats: int = 3) -> float:
    """Median ms of the fusion kernel alone on frames of a finished ``pipe`` run:
    :meth:`VoxelMap.integrate` of each frame's points with their BPA rows gathered beforehand,
    no table, colours or α (what ``map-bench``'s fusion section times), into the run's map."""
    times = []
    for i in pipe.source.indices[:n_frames]:  # the run's own frames
        frame, obs, _, (bp, *_) = pipe._perceive(i, keep=False)
        bpa, _ = obs.gather(bp.pixel_index)
        for _ in range(repeats):
            t = time.perf_counter()
            pipe.map.integrate(bp.points_world, bpa)
            times.append(1e3 * (time.perf_counter() - t))
    return float(np.median(times))


def bench_pipeline(models: Path | None, data: Path | None, n_frames: int) -> dict:
    """``map-build`` stage by stage on real RGB-D frames (the 7-Scenes kitchen, 640×480 and
    resized to 320×240; the rendered room when the kitchen is not there): each stage's median
    ms a frame, its share, and how many cores it kept busy (process CPU / wall), for the ADE20K
    int8 model (LiteRT), MOSAIC (the default preset), the room net, and the replay of saved
    predictions; each run once warm
    (JIT caches, first-call set-up), ``--overlap`` off and on; at 640×480 also with map-aware
    trust (``--alpha-map on``), whose share of the frame is judged, and its worst case
    (:func:`bench_map_trust_worst`)."""
    from evmap.perception.presets import PRESETS

    from ..config import load_config
    from ..pipeline import STAGES, MapBuildPipeline

    kitchen = data / "7scenes-redkitchen-seq01" if data is not None else None
    ade = models / PRESETS["ade20k"].file if models is not None else None
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        seqs = {}
        for w, h, scale in ((320, 240, 2), (640, 480, 1)):
            if kitchen is not None and (kitchen / "frame-000000.color.jpg").is_file():
                seqs[(w, h)] = kitchen_recording(Path(tmp) / f"k{w}", n_frames, scale, kitchen)
            else:
                seqs[(w, h)] = Path(tmp) / f"room{w}"
                write_recording(seqs[(w, h)], n_frames, w, h, 6)
        runs = []
        for w, h in seqs:
            nets = [("fastfcn", {"segmenter": "evmap"})]
            if ade is not None and ade.is_file():
                saved = Path(tmp) / f"pred{w}"
                nets[:0] = [("ade20k-int8", {"segmenter": "ade20k", "checkpoint": str(ade),
                                             "save_predictions": str(saved)}),
                            ("replay", {"predictions": str(saved)})]  # fmt: skip
            from evmap.perception.presets import PRESETS

            mosaic = models / PRESETS["mosaic"].file if models is not None else None
            if mosaic is not None and mosaic.is_file():  # the default for real camera recordings
                nets.insert(1, ("mosaic", {"segmenter": "mosaic", "checkpoint": str(mosaic)}))
            if (w, h) == (640, 480):  # map-aware trust, where its budget is set
                nets += [(f"{name} map trust", {k: v for k, v in p.items() if k != "save_predictions"}
                          | {"alpha_map": "on"}) for name, p in nets if name != "replay"]  # fmt: skip
            for name, perception in nets:
                for mode in ("off", "on"):
                    p = dict(perception, overlap=mode)
                    if mode == "on":
                        p.pop("save_predictions", None)
                    runs.append((name + (" overlap" if mode == "on" else ""), (w, h), p))
        for name, (w, h), perception in runs:

            def config(out: str, frames: int | None, seq=seqs[(w, h)], perception=perception):
                p = dict(perception, device="cpu")
                if out == "warmup":
                    p.pop("save_predictions", None)
                return load_config(None, {"data": {"sequence": str(seq), "max_frames": frames},
                                          "perception": p,
                                          "output": {"out_dir": str(Path(tmp) / out)}})  # fmt: skip

            if not name.startswith("replay"):  # a replay reads what the run before it saved
                MapBuildPipeline(config("warmup", 2)).run()
            pipe = MapBuildPipeline(config(f"out-{len(rows)}", None))
            m = pipe.run()
            per = {
                s: float(np.median([f.get(s, 0.0) for f in pipe.frame_stage_ms])) for s in STAGES
            }
            total = sum(per.values())
            rows.append({"run": name, "size": f"{w}x{h}", "frames": m["frames"],
                         "frames_per_s": m["frames_per_s"], "median_ms": per,
                         "share": {s: v / total for s, v in per.items()} if total else {},
                         "cores_busy": m["stage_cores_busy"], "voxels": m["voxels"],
                         "perceive_parts_ms": m.get("perceive_ms_per_frame", {}),
                         "kernel_ms": kernel_ms(pipe)})  # fmt: skip
        worst = bench_map_trust_worst(seqs[(640, 480)], n_frames)
    targets = {}
    for r in rows:
        key = f"{r['run']} {r['size']}"
        if key in E2E_TARGETS:
            targets[f"{key} >= {E2E_TARGETS[key]:g} frames/s"] = {
                "measured": r["frames_per_s"], "met": r["frames_per_s"] >= E2E_TARGETS[key]}  # fmt: skip
        if r["size"] == "640x480" and r["run"] in ("ade20k-int8 overlap", "fastfcn overlap"):
            for stage, budget in PIPELINE_TARGETS.items():
                targets[f"{key} {stage} <= {budget:g} ms"] = {
                    "measured": r["median_ms"][stage], "met": r["median_ms"][stage] <= budget}  # fmt: skip
        if r["run"].split(" overlap")[0].endswith("map trust"):
            share = r["share"].get("map_trust", 0.0)
            targets[f"{key} map_trust <= {100 * MAP_TRUST_SHARE:g} % of the frame"] = {
                "measured": 100 * share, "met": share <= MAP_TRUST_SHARE}  # fmt: skip
        # the kernel is timed alone after the run: the like-for-like ratio is the sequential
        # run's; overlapped, the network keeps the other core busy while the map fuses
        if r["size"] == "640x480" and r["run"].split(" overlap")[0] in ("ade20k-int8", "fastfcn"):
            ratio = r["median_ms"]["integrate"] / r["kernel_ms"]
            targets[f"{key} integrate <= {INTEGRATE_OVER_KERNEL:g}x kernel ({r['kernel_ms']:.1f} ms)"] = {
                "measured": ratio, "met": ratio <= INTEGRATE_OVER_KERNEL}  # fmt: skip
    return {"rows": rows, "targets": targets, "map_trust_worst": worst,
            "recording": "7-Scenes kitchen" if kitchen is not None else "rendered room"}  # fmt: skip


def bench_map_trust_worst(sequence: Path, n_frames: int, k: int = 32, reps: int = 3) -> dict:
    """Map-aware trust's worst case, a frame that contradicts the map everywhere (every block
    disagrees, so every pixel is rendered and its BPA tempered), with a row per pixel and ``k``
    classes, compiled against its numpy path (``HAVE_NUMBA`` off) in the same run. The map is
    built from the recording's first ``n_frames`` depth frames with labels fixed per voxel (no
    network: the cost does not depend on where the labels come from); each frame is then seen
    again with every label changed. Median ms a frame over ``reps`` passes."""
    import copy

    from evmap.datasets import open_sequence
    from evmap.mapping import kernels, voxel_map
    from evmap.mapping.backproject import backproject_depth
    from evmap.mapping.voxel_map import VoxelMap, voxel_keys
    from evmap.perception.map_trust import MapTrust, block_cells

    views = []
    seq = open_sequence(str(sequence))
    for i in range(min(n_frames, len(seq))):
        f = seq[i]
        bp = backproject_depth(f.depth_m, f.K, f.world_from_sensor)
        views.append((bp, f.depth_m.shape))
    rng = np.random.default_rng(0)

    def table(bp, shape, shift):
        """A BPA row per pixel: 0.6 on the class of the pixel's voxel (+ ``shift``), Θ 0.1."""
        h, w = shape
        labels = np.zeros(h * w, np.int64)
        labels[bp.pixel_index] = (voxel_keys(bp.points_world, 0.05) * 7919 + shift) % k
        m = np.full((h * w, k + 1), 0.3 / max(k - 1, 1), np.float32)
        m[np.arange(h * w), labels] = 0.6
        m[:, -1] = 0.1
        return m / m.sum(1, keepdims=True) + rng.uniform(0, 1e-7, m.shape).astype(np.float32)

    vm, trust = VoxelMap(0.05, k), MapTrust()
    for j in range(max(len(views), trust.warmup + trust.min_obs)):  # a reference, sure voxels
        bp, shape = views[j % len(views)]
        cells, n_cells = block_cells(shape, trust.block)
        out = trust.discount(
            vm, bp.points_world, table(bp, shape, 0), bp.pixel_index, cells, n_cells
        )
        vm.integrate(bp.points_world, out, rows=bp.pixel_index)
    bad = [table(bp, shape, 1) for bp, shape in views]
    times: dict[str, float] = {}
    alpha: dict[str, float] = {}
    for path in ("compiled", "numpy"):
        saved = kernels.HAVE_NUMBA, voxel_map.HAVE_NUMBA
        if path == "numpy":
            kernels.HAVE_NUMBA = voxel_map.HAVE_NUMBA = False
        try:
            per = []
            for _ in range(reps):
                for (bp, shape), m in zip(views, bad):
                    cells, n_cells = block_cells(shape, trust.block)
                    t_ = copy.deepcopy(trust)  # each contradicting frame meets the clean record
                    t0 = time.perf_counter()
                    t_.discount(vm, bp.points_world, m, bp.pixel_index, cells, n_cells)
                    per.append(1e3 * (time.perf_counter() - t0))
                    alpha[path] = t_.last["mean_alpha_map"]
            times[path] = float(np.median(per))
        finally:
            kernels.HAVE_NUMBA, voxel_map.HAVE_NUMBA = saved
    h, w = views[0][1]
    return {"size": f"{w}x{h}", "classes": k, "frames": len(views), "ms": times,
            "speedup": times["numpy"] / times["compiled"], "mean_map_trust": alpha}  # fmt: skip


def bench_mesh(models: Path | None, data: Path | None, n_frames: int = 40) -> dict | None:
    """``map-build --mesh`` on the 640×480 kitchen with the default network, against the same run
    without it (both warm): the TSDF's ms a frame and its share of the frame's time (target ≤ 25 %),
    and the extraction of the whole kitchen's mesh (all its frames; marching cubes and the
    vertices' voxels; target ≤ 2 s). None without the kitchen."""
    from evmap.datasets import open_sequence
    from evmap.mapping.backproject import backproject_depth
    from evmap.mapping.mesh import mesh_of
    from evmap.mapping.tsdf import TSDFVolume
    from evmap.mapping.voxel_map import VoxelMap

    from ..config import load_config
    from ..pipeline import MapBuildPipeline

    kitchen = data / "7scenes-redkitchen-seq01" if data is not None else None
    if kitchen is None or not (kitchen / "frame-000000.color.jpg").is_file():
        return None
    runs = {}
    with tempfile.TemporaryDirectory() as tmp:
        seq = kitchen_recording(Path(tmp) / "k", n_frames, 1, kitchen)
        for name, mesh in (("without", False), ("with", True)):
            def config(out: str, frames: int | None, mesh=mesh):
                p = {"device": "cpu"} | ({"models": str(models)} if models is not None else {})
                return load_config(None, {"data": {"sequence": str(seq), "max_frames": frames}, "perception": p,
                                          "mesh": {"mesh": mesh}, "output": {"out_dir": str(Path(tmp) / out)}})  # fmt: skip

            MapBuildPipeline(config("warmup", 2)).run()
            m = MapBuildPipeline(config(name, None)).run()
            runs[name] = {"frames_per_s": m["frames_per_s"], "segmenter": m["segmenter"], "mesh": m["mesh"]}
    mesh = runs["with"]["mesh"]
    frame_ms = 1e3 / runs["with"]["frames_per_s"]
    full = open_sequence(str(kitchen))
    volume, vm = TSDFVolume(0.02, 0.08), VoxelMap(0.05, 2, class_names=("a", "b"))
    for f in full:
        volume.integrate(f.depth_m, f.K, f.world_from_sensor, f.rgb)
        bp = backproject_depth(f.depth_m, f.K, f.world_from_sensor, None, 1, 0.1, 8.0)
        vm.integrate(bp.points_world, np.tile(np.float32([0.3, 0.2, 0.5]), (len(bp.points_world), 1)))
    t = time.perf_counter()
    whole = mesh_of(volume, vm)
    extract_s = time.perf_counter() - t
    share = mesh["integrate_ms_per_frame"] / frame_ms
    return {
        "frames": n_frames, "size": "640x480", "segmenter": runs["with"]["segmenter"], "runs": runs,
        "tsdf_ms_per_frame": mesh["integrate_ms_per_frame"], "frame_ms": frame_ms, "tsdf_share": share,
        # the frame loop's time a frame with --mesh over without (the TSDF's own time plus what it
        # takes from the perception running beside it)
        "frame_ms_increase": frame_ms - 1e3 / runs["without"]["frames_per_s"],
        "kitchen_frames": len(full), "kitchen_triangles": int(len(whole.triangles)), "kitchen_extract_s": extract_s,
        "targets": {"tsdf <= 25 % of a frame": share <= 0.25, "kitchen mesh extraction <= 2 s": extract_s <= 2.0},
    }  # fmt: skip


def mesh_lines(res: dict | None) -> list[str]:
    if not res:
        return []
    r = res["runs"]
    return [
        f"mesh ({res['segmenter']}, {res['size']}, {res['frames']} kitchen frames): {r['without']['frames_per_s']:.1f} "
        f"frames/s without --mesh, {r['with']['frames_per_s']:.1f} with; TSDF {res['tsdf_ms_per_frame']:.1f} ms a "
        f"frame = {100 * res['tsdf_share']:.1f} % of the frame's {res['frame_ms']:.0f} ms (the frame takes "
        f"{res['frame_ms_increase']:.1f} ms more)",
        f"  the whole kitchen's mesh ({res['kitchen_frames']} frames, {res['kitchen_triangles']} triangles) extracted "
        f"in {res['kitchen_extract_s']:.2f} s",
        "  targets: " + ", ".join(f"{k} {'met' if v else 'NOT met'}" for k, v in res["targets"].items()),
    ]  # fmt: skip


def pipeline_lines(pipe: dict | None) -> list[str]:
    """The stage table and the end-to-end targets, for the terminal."""
    if not pipe:
        return []
    from ..pipeline import STAGES

    lines = [f"pipeline on the {pipe['recording']} (median ms a frame per stage, share, cores busy):",
             f"  {'run':30s} {'size':8s} " + " ".join(f"{s:>17s}" for s in STAGES) + "  frames/s"]  # fmt: skip
    for r in pipe["rows"]:

        def busy(c):
            return "    -" if c is None else f"{c:4.2f}c"

        cells = " ".join(f"{r['median_ms'][s]:6.1f} {100 * r['share'].get(s, 0):3.0f}% {busy(r['cores_busy'][s])}"
                         for s in STAGES)  # fmt: skip
        lines.append(f"  {r['run']:30s} {r['size']:8s} {cells}  {r['frames_per_s']:6.1f}")
    for r in pipe["rows"]:  # where perceive's time went (mean ms a frame, metrics.json's)
        parts = ", ".join(f"{k} {v:.1f}" for k, v in r.get("perceive_parts_ms", {}).items() if v >= 0.05)
        if parts:
            lines.append(f"  perceive of {r['run']} {r['size']}: {parts} (ms a frame)")
    lines += [f"  {k}: {v['measured']:.1f} {'met' if v['met'] else 'NOT met'}"
              for k, v in pipe["targets"].items()]  # fmt: skip
    w = pipe.get("map_trust_worst")
    if w:
        lines.append(f"  map trust on a frame that contradicts the map everywhere ({w['size']}, a row "
                     f"per pixel, {w['classes']} classes): {w['ms']['compiled']:.1f} ms, numpy path "
                     f"{w['ms']['numpy']:.1f} ms (x{w['speedup']:.2f})")  # fmt: skip
    return lines


def bench_bag_reading(n_frames: int) -> dict:
    """ms to read one 640x480 RGB-D frame (raw rgb8 + 16UC1, poses by Odometry) from a ROS 1 bag,
    a ROS 2 sqlite3 bag and an MCAP bag, and from the same frames as a 7-Scenes folder (PNG)."""
    from evmap.datasets import open_sequence
    from evmap.datasets.bagwrite import write_rgbd_bag

    frames = list(open_sequence("synthetic://room", n_frames=n_frames, width=640, height=480))
    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        paths = {
            "ros1": Path(tmp) / "rec.bag",
            "sqlite3": Path(tmp) / "rec_db3",
            "mcap": Path(tmp) / "rec_mcap",
        }
        for storage, path in paths.items():
            write_rgbd_bag(path, storage, frames, poses="odometry")
        write_recording(Path(tmp) / "folder", n_frames, 640, 480, 6)
        for name, path in {**paths, "folder": Path(tmp) / "folder"}.items():
            seq = open_sequence(str(path))
            times = []
            for i in range(len(seq)):
                t = time.perf_counter()
                seq[i]
                times.append(time.perf_counter() - t)
            out[name] = {"ms_per_frame": 1e3 * statistics.median(times)}
            if hasattr(seq, "close"):
                seq.close()
    return out


def write_recording(folder: Path, n_frames: int, width: int, height: int, num_classes: int) -> None:
    """Render ``synthetic://room`` once and store it as a 7-Scenes recording (PNG colour, 16-bit mm depth)."""
    from evmap.datasets import open_sequence
    from PIL import Image

    folder.mkdir(parents=True, exist_ok=True)
    seq = open_sequence(
        "synthetic://room", n_frames=n_frames, width=width, height=height, num_classes=num_classes
    )
    for f in seq:
        stem = folder / f"frame-{f.index:06d}"
        Image.fromarray(f.rgb).save(f"{stem}.color.png")
        Image.fromarray(np.round(f.depth_m * 1000).astype(np.uint16)).save(f"{stem}.depth.png")
        np.savetxt(f"{stem}.pose.txt", f.world_from_sensor)
    np.savetxt(folder / "camera-intrinsics.txt", seq.K)


def bench_end_to_end(k: int, n_frames: int) -> dict:
    """``map-build`` on a recorded 320x240 RGB-D sequence with a K-class checkpoint (untrained weights)
    and the shipped α-Net.

    The sequence is rendered and written to disk first, so the run reads real files (PNG decoding
    included) and the renderer's own thread pool does not compete with the mapper.
    """
    from evmap.perception.alpha_net import make_alpha_net
    from evmap.perception.checkpoint import save_checkpoint
    from evmap.perception.segmenter import make_segmenter

    from ..config import DEFAULT_ALPHA, load_config
    from ..pipeline import MapBuildPipeline

    with tempfile.TemporaryDirectory() as tmp:
        names = [f"class_{i}" for i in range(k)]
        ck = Path(tmp) / "k.pt"
        save_checkpoint(ck, make_segmenter("rgb", k), make_alpha_net("cnn"), names, "cnn", 16)
        write_recording(Path(tmp) / "seq", n_frames, 320, 240, max(k, 6))

        def config(out: str, frames: int | None):
            return load_config(None, {"data": {"sequence": str(Path(tmp) / "seq"), "max_frames": frames},
                                      "perception": {"checkpoint": str(ck), "device": "cpu",
                                                     "alpha_checkpoint": str(DEFAULT_ALPHA["evmap"])},
                                      "output": {"out_dir": str(Path(tmp) / out)}})  # fmt: skip

        MapBuildPipeline(config("warmup", 3)).run()  # JIT caches, torch's first-call set-up
        m = MapBuildPipeline(config("out", None)).run()
    st = m["stage_seconds"]
    core = st["perceive"] + st["backproject"] + st["integrate"]
    return {"frames_per_s": m["frames"] / core, "frames_per_s_with_loading_and_logging": m["frames_per_s"],
            "ms_per_frame": m["stage_ms_per_frame"], "frames": m["frames"], "voxels": m["voxels"]}  # fmt: skip


def linearity(frames, k: int, out_png: Path | None) -> dict:
    """Fusion frames/s against points per frame (pixel subsampling of the same frames)."""
    from evmap.mapping.voxel_map import VoxelMap

    rows = []
    for stride in (4, 3, 2, 1):
        sub = [(p[:: stride * stride]) for p, *_ in frames]
        bp = [random_bpa(len(p), k, i) for i, p in enumerate(sub)]
        vm = VoxelMap(0.05, k)
        vm.integrate(sub[0], bp[0])
        vm = VoxelMap(0.05, k)
        times = []
        for p, m in zip(sub, bp):
            t = time.perf_counter()
            vm.integrate(p, m)
            times.append(time.perf_counter() - t)
        dt = statistics.median(times)
        rows.append(
            {
                "points_per_frame": len(sub[0]),
                "frames_per_s": 1 / dt,
                "points_per_s": len(sub[0]) / dt,
            }
        )
    if out_png is not None:
        from .plots import _plt

        plt = _plt()
        fig, ax = plt.subplots(figsize=(5, 4))
        x = [r["points_per_frame"] for r in rows]
        ax.plot(x, [r["frames_per_s"] for r in rows], "o-", label="measured")
        ax.plot(
            x,
            [rows[-1]["points_per_s"] / xi for xi in x],
            "k--",
            label="linear cost (from largest)",
        )
        ax.set(
            xlabel="points per frame",
            ylabel="frames/s",
            xscale="log",
            yscale="log",
            title=f"fusion cost, K={k}",
        )
        ax.legend()
        fig.tight_layout()
        Path(out_png).parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(out_png, dpi=110)
        plt.close(fig)
    return {"rows": rows}


def map_growth(frames, bpas, passes: int, out_png: Path | None = None) -> dict:
    """Per-frame fusion time while one map grows: every pass replays the frames shifted by 50 m,
    so each pass adds as many voxels again. Cost linear in frames means a flat curve."""
    from evmap.mapping.voxel_map import VoxelMap

    k = bpas[0].shape[1] - 1
    vm = VoxelMap(0.05, k)
    vm.integrate(frames[0][0], bpas[0])
    vm = VoxelMap(0.05, k)
    rows = []
    for q in range(passes):
        shift = np.array([50.0 * q, 0.0, 0.0], np.float32)
        times = []
        for (p, *_), m in zip(frames, bpas):
            pts = p + shift
            t = time.perf_counter()
            vm.integrate(pts, m)
            times.append(time.perf_counter() - t)
        rows.append({"voxels": len(vm), "ms_per_frame": 1e3 * statistics.median(times)})
    if out_png is not None:
        from .plots import _plt

        plt = _plt()
        fig, ax = plt.subplots(figsize=(5, 4))
        ax.plot([r["voxels"] / 1e6 for r in rows], [r["ms_per_frame"] for r in rows], "o-")
        ax.set(xlabel="voxels in the map (millions)", ylabel="ms per 640x480 frame (median of a pass)",
               ylim=(0, None), title=f"fusion cost as the map grows, K={k}")  # fmt: skip
        fig.tight_layout()
        Path(out_png).parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(out_png, dpi=110)
        plt.close(fig)
    first, last = rows[0]["ms_per_frame"], rows[-1]["ms_per_frame"]
    return {"rows": rows, "final_voxels": len(vm), "last_over_first": last / first}


def run(
    quick: bool = False, json_path: str | Path | None = None, png_dir: str | Path | None = None,
    models: Path | None = None, networks: bool = True, pipeline: bool = True,
    data: Path | None = None,
) -> dict:  # fmt: skip
    """Run everything; returns the JSON-shaped results."""
    n_frames = 6 if quick else 15
    reps = 2 if quick else 5
    frames = room_frames(n_frames)
    res: dict = {"machine": machine(), "fusion": {}, "baselines": {}}
    bpas = {k: [random_bpa(len(f[0]), k, i) for i, f in enumerate(frames)] for k in (10, 20)}
    for k in (10, 20):
        res["fusion"][f"K{k}"] = bench_fusion(frames, bpas[k], reps)
    from evmap.datasets import open_sequence
    from evmap.mapping.backproject import transform_points

    lidar = open_sequence("synthetic://street-lidar", n_frames=n_frames)
    scans = [(transform_points(f.points, f.world_from_sensor).points_world,) for f in lidar]
    res["fusion"]["lidar"] = bench_fusion(
        scans, [random_bpa(len(s[0]), 20, i) for i, s in enumerate(scans)], reps
    )
    n = len(frames[0][0])
    t_torch, _ = torch_naive_fusion(frames, bpas[20])
    res["baselines"]["torch_naive"] = {
        "frames_per_s": 1 / t_torch,
        "points_per_s": n / t_torch,
        "ms_per_frame": 1e3 * t_torch,
    }
    per_point = pairwise_loop_fusion(frames[0][0], bpas[20][0], 500 if quick else 3000)
    res["baselines"]["pairwise_loop"] = {"frames_per_s": 1 / (per_point * n), "points_per_s": 1 / per_point,
                                         "note": "timed on a contiguous run of pixels of one frame"}  # fmt: skip
    t_o3d = open3d_tsdf(frames, reps)
    res["baselines"]["open3d_tsdf"] = {
        "frames_per_s": 1 / t_o3d,
        "points_per_s": n / t_o3d,
        "ms_per_frame": 1e3 * t_o3d,
    }
    res["bound"] = bandwidth_bound(20)
    res["perception"] = bench_perception(20, reps)
    res["end_to_end"] = bench_end_to_end(20, 10 if quick else 30)
    res["bag_reading"] = bench_bag_reading(6 if quick else 15)
    for row in res["bag_reading"].values():
        row["of_fusion_time"] = row["ms_per_frame"] / res["fusion"]["K20"]["ms_per_frame"]
    if networks:
        res["networks"] = bench_networks(models, reps, 4 if quick else 10)
    if pipeline:
        res["pipeline"] = bench_pipeline(models, data, 6 if quick else 30)
        res["mesh"] = bench_mesh(models, data, 10 if quick else 40)
    if networks:
        res["lidar"] = bench_lidar(models, data, reps)
    res["linearity"] = linearity(
        frames[: max(3, n_frames // 2)],
        20,
        Path(png_dir) / "fusion_linearity.png" if png_dir else None,
    )
    res["map_growth"] = map_growth(
        frames,
        bpas[20],
        6 if quick else 30,
        Path(png_dir) / "fusion_map_growth.png" if png_dir else None,
    )
    from evmap.mapping.voxel_map import VoxelMap

    vm = VoxelMap(0.05, 20)
    for (p, *_), m in zip(frames, bpas[20]):
        vm.integrate(p, m)
    vm_full = VoxelMap(0.05, 20, track_colors=True, track_alpha=True)
    rng = np.random.default_rng(0)
    for (p, *_), m in zip(frames, bpas[20]):
        vm_full.integrate(
            p, m, rng.uniform(0, 1, len(p)), rng.integers(0, 255, (len(p), 3), dtype=np.uint8)
        )
    res["memory"] = {"bytes_per_voxel": vm.nbytes / len(vm), "bytes_per_voxel_with_color_alpha": vm_full.nbytes / len(vm_full),
                     "target_bytes_per_voxel": 4 * 21 + 16, "voxels": len(vm),
                     "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}  # fmt: skip
    k20 = res["fusion"]["K20"]
    res["ratios"] = {
        "vs_torch_naive": k20["points_per_s"] / res["baselines"]["torch_naive"]["points_per_s"],
        "vs_pairwise_loop": k20["points_per_s"] / res["baselines"]["pairwise_loop"]["points_per_s"],
        "vs_open3d_tsdf": k20["points_per_s"] / res["baselines"]["open3d_tsdf"]["points_per_s"],
        "of_bandwidth_bound": k20["points_per_s"] / res["bound"]["points_per_s"],
    }
    res["targets"] = {
        "fusion_150_fps_K20": k20["frames_per_s"] >= 150,
        "3.5x_torch_naive": res["ratios"]["vs_torch_naive"] >= 3.5,
        "300x_pairwise_loop": res["ratios"]["vs_pairwise_loop"] >= 300,
        "within_2x_open3d_tsdf": res["ratios"]["vs_open3d_tsdf"] >= 0.5,
        "memory_le_4(K+1)+16": res["memory"]["bytes_per_voxel"] <= 4 * 21 + 16,
        "end_to_end_15_fps_320x240_K20": res["end_to_end"]["frames_per_s"] >= 15,
        "bag_read_lt_10%_of_fusion": all(
            r["of_fusion_time"] < 0.1 for k, r in res["bag_reading"].items() if k != "folder"
        ),
    }
    if json_path:
        Path(json_path).parent.mkdir(parents=True, exist_ok=True)
        Path(json_path).write_text(json.dumps(res, indent=2))
    return res


def _network_lines(nets: dict | None) -> list[str]:
    if not nets:
        return []
    lines = ["networks (perception frames/s | end-to-end frames/s):"]
    for r in nets["rows"]:
        lines.append(f"  {r['network']:9s} {r['size']:8s} {r['runtime']:6s} {r['perception_frames_per_s']:6.1f} | "
                     f"{r['end_to_end_frames_per_s']:6.1f}")  # fmt: skip
    lines.append("  map-build default: " + ", ".join(f"{k} {v['default']} (fastest {v['fastest']})"
                                                  for k, v in nets["auto"].items()))  # fmt: skip
    return lines


def summary(res: dict) -> str:
    """Human-readable lines for the terminal."""
    f, b, r = res["fusion"], res["baselines"], res["ratios"]
    lines = [
        f"fusion K10: {f['K10']['frames_per_s']:.1f} frames/s ({f['K10']['points_per_s'] / 1e6:.1f} M points/s)",
        f"fusion K20: {f['K20']['frames_per_s']:.1f} frames/s ({f['K20']['points_per_s'] / 1e6:.1f} M points/s)",
        f"fusion LiDAR ({f['lidar']['points_per_frame']} points): {f['lidar']['frames_per_s']:.1f} scans/s",
        f"torch naive: {b['torch_naive']['frames_per_s']:.1f} frames/s -> ours x{r['vs_torch_naive']:.2f}",
        f"pairwise loop: {b['pairwise_loop']['points_per_s']:.0f} points/s -> ours x{r['vs_pairwise_loop']:.0f}",
        f"open3d TSDF: {b['open3d_tsdf']['frames_per_s']:.1f} frames/s -> ours x{r['vs_open3d_tsdf']:.2f}",
        f"bandwidth bound: {res['bound']['frames_per_s']:.0f} frames/s ({res['bound']['bandwidth_gb_per_s']:.1f} GB/s) -> ours at {100 * r['of_bandwidth_bound']:.1f} %",
        f"perception 320x240: {res['perception']['320x240']['frames_per_s']:.1f} frames/s; 640x480: {res['perception']['640x480']['frames_per_s']:.1f}",
        f"end to end 320x240 K20: {res['end_to_end']['frames_per_s']:.1f} frames/s (with rendering+logging {res['end_to_end']['frames_per_s_with_loading_and_logging']:.1f})",
        f"map growth: {res['map_growth']['rows'][0]['ms_per_frame']:.2f} ms/frame at {res['map_growth']['rows'][0]['voxels']} voxels -> "
        f"{res['map_growth']['rows'][-1]['ms_per_frame']:.2f} at {res['map_growth']['final_voxels']} (x{res['map_growth']['last_over_first']:.2f})",
        f"memory: {res['memory']['bytes_per_voxel']:.1f} bytes/voxel (target {res['memory']['target_bytes_per_voxel']}), peak RSS {res['memory']['peak_rss_mb']:.0f} MB",
        "reading a 640x480 RGB-D frame: " + ", ".join(
            f"{k} {r['ms_per_frame']:.2f} ms ({100 * r['of_fusion_time']:.0f} % of fusion)"
            for k, r in res["bag_reading"].items()
        ),
        *_network_lines(res.get("networks")),
        *pipeline_lines(res.get("pipeline")),
        *lidar_lines(res.get("lidar")),
        *mesh_lines(res.get("mesh")),
        "targets: " + ", ".join(f"{k} {'met' if v else 'NOT met'}" for k, v in res["targets"].items()),
    ]  # fmt: skip
    return "\n".join(lines)


def bench_workers(counts: list[int], sequence: str | None = None, max_frames: int | None = None,
                  segmenter: str = "evmap", checkpoint: str | None = None) -> dict:  # fmt: skip
    """``map-bench --workers 1,2``: the same map built by the one-process pipeline and by the
    distributed build with each worker count, end to end (the Ray cluster is started before the
    clock; worker start-up — imports, model load — is inside it), plus the merge cost per voxel
    (a tree merge of the run's chunk maps, timed in this process) and each worker's peak memory.

    The default run is perception-bound: the real 7-Scenes kitchen at 640×480 (150 frames) when
    ``../shared/data`` is there, else 60 rendered room frames at 640×480.
    """
    from evmap.mapping.map_files import load_npz

    from ..config import load_config
    from ..distributed import (
        DistributedOptions,
        build_distributed,
        init_ray,
        merge_results,
        pairwise,
    )
    from ..pipeline import MapBuildPipeline

    if sequence is None:
        real = Path("../shared/data/7scenes-redkitchen-seq01")
        sequence = (
            str(real) if real.is_dir() else "synthetic://room?n_frames=60&width=640&height=480"
        )
    t = time.perf_counter()
    init_ray(DistributedOptions(workers=max(counts)))
    ray_init_s = time.perf_counter() - t
    rows = []
    with tempfile.TemporaryDirectory() as tmp:

        def cfg(name):
            return load_config(None, {"data": {"sequence": sequence, "max_frames": max_frames},
                                      "perception": {"segmenter": segmenter, "checkpoint": checkpoint},
                                      "output": {"out_dir": str(Path(tmp) / name)}})  # fmt: skip

        t = time.perf_counter()
        one = MapBuildPipeline(cfg("one")).run()
        base = time.perf_counter() - t
        rows.append({"workers": 0, "label": "one process", "seconds": base, "frames": one["frames"],
                     "frames_per_s": one["frames"] / base, "voxels": one["voxels"], "speedup": 1.0})  # fmt: skip
        merge = None
        for w in counts:
            t = time.perf_counter()
            m = build_distributed(cfg(f"w{w}"), [sequence], DistributedOptions(workers=w))
            wall = time.perf_counter() - t
            d = m["distributed"]
            rows.append({"workers": w, "label": f"{w} worker(s)", "seconds": wall, "frames": m["frames"],
                         "frames_per_s": m["frames"] / wall, "voxels": m["voxels"], "speedup": base / wall,
                         "chunks": d["chunks"], "threads_per_worker": d["threads_per_worker"],
                         "worker_peak_rss_mb": d["worker_peak_rss_mb"], "worker_start_s": d["worker_start_s"],
                         "after_start_frames_per_s": m["frames"] / max(wall - d["worker_start_s"], 1e-9),
                         "worker_busy_frames_per_s": m["worker_frames_per_s"]})  # fmt: skip
            chunks = sorted((Path(tmp) / f"w{w}" / "chunks").glob("chunk-*.npz"))
            if merge is None and len(chunks) > 1:
                parts = [load_npz(c) for c in chunks]
                inputs = sum(len(p["map/keys"]) for p in parts)
                t = time.perf_counter()
                merged = pairwise(parts, merge_results)  # the same tree, in this process
                s = time.perf_counter() - t
                merge = {"chunk_maps": len(chunks), "input_voxels": inputs, "seconds": s,
                         "ns_per_input_voxel": 1e9 * s / max(inputs, 1), "output_voxels": len(merged["map/keys"])}  # fmt: skip
    return {"sequence": sequence, "segmenter": segmenter, "ray_init_s": ray_init_s, "rows": rows,
            "merge": merge, "cores": os.cpu_count()}  # fmt: skip


def workers_summary(res: dict) -> str:
    """Terminal lines of :func:`bench_workers`."""
    lines = [f"distributed map-build of {res['sequence']} ({res['segmenter']}; {res['cores']} cores; "
             f"Ray start {res['ray_init_s']:.1f} s, outside the times):"]  # fmt: skip
    for r in res["rows"]:
        extra = ""
        if r["workers"]:
            rss = ", ".join(f"{v:.0f}" for v in r["worker_peak_rss_mb"].values() if v)
            extra = (f"; {r['chunks']} chunks, {r['threads_per_worker']} torch threads/worker, workers started in "
                     f"{r['worker_start_s']:.1f} s, then {r['after_start_frames_per_s']:.2f} frames/s; busy "
                     f"{r['worker_busy_frames_per_s']:.1f} frames/s per worker, peak RSS/worker {rss} MB")  # fmt: skip
        lines.append(f"  {r['label']:13s} {r['seconds']:7.1f} s  {r['frames_per_s']:5.2f} frames/s  "
                     f"x{r['speedup']:.2f}  {r['voxels']} voxels{extra}")  # fmt: skip
    if res["merge"]:
        m = res["merge"]
        lines.append(f"  merge: {m['chunk_maps']} chunk maps, {m['input_voxels']} voxels in -> {m['output_voxels']} "
                     f"in {m['seconds'] * 1e3:.0f} ms ({m['ns_per_input_voxel']:.0f} ns per input voxel)")  # fmt: skip
    return "\n".join(lines)


LIDAR_SCANS_PER_S = 5.0
"""The LiDAR perception target: 3D-MiniNet-tiny + KNN on a 124k-point scan, two cores."""


def bench_lidar(models: Path | None, data: Path | None, reps: int = 5) -> dict | None:
    """LiDAR perception with the real network on a real 124k-point scan (SemanticKITTI): the
    network (its input built in the graph) in torch and in onnxruntime, the KNN post-processing,
    and the whole perception of map-build (network, evidence, α-Net) per runtime; median ms of
    ``reps`` after a warm-up; then map-build end to end on the three seq-00 scans (KISS-ICP poses).
    None when the model or the scans are not there."""
    from evmap.datasets import open_sequence
    from evmap.datasets.range_image import spherical_projection
    from evmap.perception import mininet3d as mn
    from evmap.perception.perceiver import Perceiver
    from evmap.perception.segmenter import scan_input

    from ..perception_loader import SegmenterOptions, load_perception
    from ..stages.overlap import torch_inference

    folder = models / "3d-mininet-tiny" if models is not None else None
    scan = data / "semantickitti-scan" if data is not None else None
    if folder is None or not (folder / "backbone").is_file() or scan is None or not scan.is_dir():
        return None
    f = open_sequence(str(scan))[0]
    proj = spherical_projection(f.points, width=2048)
    x = scan_input(f, proj)
    r = np.linalg.norm(f.points, axis=1).astype(np.float32)
    rows: dict = {"points": int(len(f.points))}
    for backend in ("torch", "onnx"):
        lp = load_perception("mininet3d", str(folder), None, SegmenterOptions(backend=backend, lidar=True))
        with torch_inference():
            net_ms = 1e3 * _median_time(lambda lp=lp: lp.segmenter.logits(x), reps, warmup=1)
            labels = lp.segmenter.logits(x)[0].argmax(0).numpy() + 1
            perc = Perceiver(lp.segmenter, lp.alpha_net, "scale", alpha_input_kind="range")
            perceive_ms = 1e3 * _median_time(lambda p=perc: p.perceive(f, proj), reps, warmup=1)
        knn_ms = 1e3 * _median_time(lambda lab=labels: mn.knn_labels(proj.range_m, r, lab, proj.rows, proj.cols, 20),
                                    reps, warmup=1)  # fmt: skip
        rows[backend] = {"network_ms": net_ms, "knn_ms": knn_ms, "network_knn_scans_per_s": 1e3 / (net_ms + knn_ms),
                         "perceive_ms": perceive_ms}  # fmt: skip
    seq = data / "semantickitti-seq00-3scans"
    if seq.is_dir():
        from ..config import load_config
        from ..pipeline import MapBuildPipeline

        with tempfile.TemporaryDirectory() as tmp:
            m = MapBuildPipeline(load_config(None, {"data": {"sequence": str(seq)},
                                                    "output": {"out_dir": tmp}})).run()  # fmt: skip
        rows["map_build"] = {"scans": m["frames"], "frames_per_s": m["frames_per_s"], "segmenter": m["segmenter"],
                             "stage_ms_per_frame": m["stage_ms_per_frame"]}  # fmt: skip
    best = max(rows[b]["network_knn_scans_per_s"] for b in ("torch", "onnx"))
    rows["target"] = {"scans_per_s": LIDAR_SCANS_PER_S, "measured": best, "met": best >= LIDAR_SCANS_PER_S}
    return rows


def lidar_lines(res: dict | None) -> list[str]:
    """Terminal lines of :func:`bench_lidar`."""
    if not res:
        return []
    out = [f"LiDAR perception, 3D-MiniNet-tiny on a real {res['points']}-point scan (median ms):"]
    for b in ("torch", "onnx"):
        r = res[b]
        out.append(f"  {b:5s} network {r['network_ms']:6.1f} + KNN {r['knn_ms']:5.1f} -> {r['network_knn_scans_per_s']:.1f} "
                   f"scans/s; map-build's perception {r['perceive_ms']:.1f} ms")  # fmt: skip
    if "map_build" in res:
        mb = res["map_build"]
        out.append(f"  map-build on {mb['scans']} real scans ({mb['segmenter']}): {mb['frames_per_s']:.1f} scans/s end to end")
    t = res["target"]
    out.append(f"  target >= {t['scans_per_s']:g} scans/s (network + KNN): {t['measured']:.1f}, {'met' if t['met'] else 'NOT met'}")
    return out
