"""Command-line entry points: ``map-build``, ``map-train``, ``map-eval`` (typer).

Errors in the input are reported as one line (``map-build: error: …``) with exit code 2; torch and
open3d are imported only after the arguments are parsed.
"""

from __future__ import annotations

import json
import os
import sys

# The mapper's BLAS calls are tiny; OpenBLAS worker threads spinning after them slow torch's own
# threads down on small machines. Set before numpy is first imported (commands import it lazily).
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
from collections.abc import Callable
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Annotated

import typer

DEMO_SEQUENCE = "synthetic://room?n_frames=60&width=320&height=240&seed=7"
DEMO_CORRUPTIONS = ["gaussian_noise", "motion_blur", "fog", "dark", "overexposure"]

build_app = typer.Typer(add_completion=False, rich_markup_mode=None, pretty_exceptions_enable=False)
train_app = typer.Typer(add_completion=False, rich_markup_mode=None, pretty_exceptions_enable=False)
eval_app = typer.Typer(
    add_completion=False,
    rich_markup_mode=None,
    no_args_is_help=True,
    pretty_exceptions_enable=False,
)


def _version() -> str:
    try:
        return version("evmap")
    except PackageNotFoundError:
        return "0+unknown"


def _version_callback(value: bool) -> None:
    if value:
        typer.echo(f"evmap {_version()}")
        raise typer.Exit()


VersionOption = Annotated[
    bool,
    typer.Option(
        "--version", callback=_version_callback, is_eager=True, help="Print the version and exit."
    ),
]


def _fail(prog: str, msg: str, code: int = 2) -> None:
    typer.echo(f"{prog}: error: {msg}", err=True)
    raise typer.Exit(code)


def guarded(prog: str, fn: Callable[[], object]) -> object:
    """Run ``fn``; known input errors become one line and exit code 2, never a traceback."""
    from evmap.datasets import DatasetError
    from evmap.mapping.io import MapFileError

    from .config import ConfigError
    from .pipeline import Interrupted, PipelineError

    try:
        return fn()
    except Interrupted as exc:
        _fail(prog, str(exc), 130)
    except (
        DatasetError,
        MapFileError,
        ConfigError,
        PipelineError,
        ValueError,
        FileNotFoundError,
        OSError,
    ) as exc:
        text = " ".join(str(exc).split()) or type(exc).__name__
        _fail(prog, text)
    except KeyboardInterrupt:
        _fail(prog, "interrupted", 130)
    return None


class _Progress:
    """Progress on stderr: a rich bar with frames/s, map size and ETA on a terminal; a plain line
    every 5 % (with ETA) otherwise."""

    def __init__(self, enabled: bool = True) -> None:
        self.enabled = enabled
        self.tty = sys.stderr.isatty()
        self._last = -1
        self._bar = None

    def __call__(
        self, done: int, total: int, rate: float, map_mb: float = 0.0, detail: str = ""
    ) -> None:
        if not self.enabled or total <= 0:
            return
        eta = (total - done) / rate if rate > 0 else float("nan")
        if self.tty:
            self._rich(done, total, rate, map_mb, detail)
            return
        step = done * 20 // total
        if step == self._last and done != total:
            return
        self._last = step
        bar = "#" * step + "-" * (20 - step)
        eta_s = f"ETA {eta:.0f} s" if eta == eta else "ETA ?"
        size = f" map {map_mb:.1f} MB" if map_mb else ""
        sys.stderr.write(f"[{bar}] {done}/{total} frames {rate:.1f} frames/s{size} {eta_s}"
                         + (f" | {detail}" if detail else "") + "\n")  # fmt: skip
        sys.stderr.flush()

    def _rich(self, done: int, total: int, rate: float, map_mb: float, detail: str = "") -> None:
        from rich.console import Console
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeRemainingColumn,
        )

        if self._bar is None:
            self._bar = Progress(TextColumn("map-build"), BarColumn(), MofNCompleteColumn(),
                                 TextColumn("{task.fields[info]}"), TimeRemainingColumn(),
                                 console=Console(stderr=True), transient=False)  # fmt: skip
            self._bar.start()
            self._task = self._bar.add_task("frames", total=total, info="")
        info = f"{rate:.1f} frames/s" + (f", map {map_mb:.1f} MB" if map_mb else "")
        self._bar.update(self._task, completed=done, info=info + (f" | {detail}" if detail else ""))
        if done >= total:
            self.close()

    def close(self) -> None:
        if self._bar is not None:
            self._bar.stop()
            self._bar = None


# map-build ---------------------------------------------------------------------------------------


def _floats(option: str, text: str | None) -> list[float] | None:
    """``"0.485,0.456,0.406"`` → floats (one-line error otherwise)."""
    if text is None:
        return None
    try:
        return [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        _fail("map-build", f"{option}: expected comma-separated numbers, got {text!r}")


@build_app.command()
def build(
    sequences: Annotated[
        list[str] | None,
        typer.Argument(
            metavar="SEQUENCE...",
            help="Sequence folder, bag, synthetic://… URI, or 'demo' (the embedded default); "
            "several with --workers.",
        ),
    ] = None,
    out: Annotated[Path | None, typer.Option("--out", "--out-dir", help="Output folder.")] = None,
    config: Annotated[Path | None, typer.Option(help="YAML config (partial).")] = None,
    dump_config: Annotated[
        bool, typer.Option("--dump-config", help="Print the resolved config and exit.")
    ] = False,
    rrd: Annotated[Path | None, typer.Option(help="Save a rerun recording (headless).")] = None,
    spawn: Annotated[bool, typer.Option("--spawn", help="Open a live rerun viewer.")] = False,
    rerun_depth: Annotated[
        bool,
        typer.Option(
            "--rerun-depth", help="Also log depth images to rerun.", rich_help_panel="Rerun"
        ),
    ] = False,
    rerun_every: Annotated[
        int | None,
        typer.Option(
            help="Log the per-frame images every N-th frame (lighter recordings).",
            rich_help_panel="Rerun",
        ),
    ] = None,
    voxel_size: Annotated[
        float | None, typer.Option(help="Voxel edge in metres.", rich_help_panel="Mapping")
    ] = None,
    fusion: Annotated[
        str | None,
        typer.Option(
            help="dempster | cumulative | bayes | vote | recursive (paper 3.5, order-dependent).",
            rich_help_panel="Mapping",
        ),
    ] = None,
    policy: Annotated[
        str | None, typer.Option(help="frame_mean | per_point.", rich_help_panel="Mapping")
    ] = None,
    max_voxels: Annotated[
        int | None,
        typer.Option(help="Stop once the map holds this many voxels.", rich_help_panel="Mapping"),
    ] = None,
    discount: Annotated[
        str | None,
        typer.Option(
            help="none | global | mask | scale | shafer | linear.", rich_help_panel="Perception"
        ),
    ] = None,
    checkpoint: Annotated[
        Path | None,
        typer.Option(
            help="Segmenter + alpha-net checkpoint (ESPNet: the .pth).",
            rich_help_panel="Perception",
        ),
    ] = None,
    segmenter: Annotated[
        str | None,
        typer.Option(
            help="evmap | espnet | onnx (--checkpoint net.onnx --classes names.txt).",
            rich_help_panel="Perception",
        ),
    ] = None,
    backend: Annotated[
        str | None,
        typer.Option(
            help="auto | torch | onnx: runtime of torch networks on CPU (auto: the faster, see map-bench).",
            rich_help_panel="Perception",
        ),
    ] = None,
    classes: Annotated[
        Path | None,
        typer.Option(
            help="Class names, one per line (onnx networks without metadata, predictions).",
            rich_help_panel="Perception",
        ),
    ] = None,
    evidence: Annotated[
        str | None,
        typer.Option(
            help="exp | softplus: logits to evidence (onnx, espnet, predictions; default exp, or the model's).",
            rich_help_panel="Perception",
        ),
    ] = None,
    onnx_layout: Annotated[
        str | None,
        typer.Option(help="nchw | nhwc (default: metadata, else nchw).", rich_help_panel="ONNX"),
    ] = None,
    onnx_color: Annotated[
        str | None,
        typer.Option(help="rgb | bgr (default: metadata, else rgb).", rich_help_panel="ONNX"),
    ] = None,
    onnx_scale: Annotated[
        float | None,
        typer.Option(
            help="The net sees (scale*x - mean)/std, x in [0, 1] (default 1).",
            rich_help_panel="ONNX",
        ),
    ] = None,
    onnx_mean: Annotated[
        str | None,
        typer.Option(
            help="Comma-separated channel means (default: ImageNet's).", rich_help_panel="ONNX"
        ),
    ] = None,
    onnx_std: Annotated[
        str | None,
        typer.Option(
            help="Comma-separated channel stds (default: ImageNet's).", rich_help_panel="ONNX"
        ),
    ] = None,
    onnx_output: Annotated[
        str | None,
        typer.Option(help="logits | probabilities (default logits).", rich_help_panel="ONNX"),
    ] = None,
    predictions: Annotated[
        Path | None,
        typer.Option(
            help="Folder of precomputed per-frame predictions (.npy/.npz/.png) instead of a network.",
            rich_help_panel="Predictions",
        ),
    ] = None,
    prediction_kind: Annotated[
        str | None,
        typer.Option(
            help="auto | evidence | logits | probabilities | labels: what .npy float arrays hold.",
            rich_help_panel="Predictions",
        ),
    ] = None,
    label_confidence: Annotated[
        float | None,
        typer.Option(
            help="Expected probability of a predicted label (default 0.9).",
            rich_help_panel="Predictions",
        ),
    ] = None,
    save_predictions: Annotated[
        Path | None,
        typer.Option(
            help="Write each frame's evidence and alpha here (a --predictions folder).",
            rich_help_panel="Predictions",
        ),
    ] = None,
    alpha_checkpoint: Annotated[
        Path | None,
        typer.Option(help="Take the alpha-net from this checkpoint.", rich_help_panel="Perception"),
    ] = None,
    alpha_temporal: Annotated[
        str | None,
        typer.Option(
            help="none | ema | gru: fuse alpha over frames (warped by depth and pose).",
            rich_help_panel="Perception",
        ),
    ] = None,
    alpha_gru_checkpoint: Annotated[
        Path | None,
        typer.Option(
            help="Trained GRU fusion layer of --alpha-temporal gru (default: the shipped one).",
            rich_help_panel="Perception",
        ),
    ] = None,
    temperature: Annotated[
        float | None,
        typer.Option(help="Override the checkpoint's temperature.", rich_help_panel="Perception"),
    ] = None,
    device: Annotated[
        str | None, typer.Option(help="auto | cpu | cuda.", rich_help_panel="Perception")
    ] = None,
    max_frames: Annotated[
        int | None,
        typer.Option("--max-frames", "-n", help="Use at most N frames.", rich_help_panel="Data"),
    ] = None,
    stride: Annotated[
        int | None,
        typer.Option("--stride", "-j", help="Use every N-th frame.", rich_help_panel="Data"),
    ] = None,
    corrupt: Annotated[
        str | None,
        typer.Option(
            help="Comma-separated corruptions to apply on the fly.", rich_help_panel="Data"
        ),
    ] = None,
    rgb_topic: Annotated[
        str | None, typer.Option(help="Bags: colour image topic.", rich_help_panel="Bags")
    ] = None,
    depth_topic: Annotated[
        str | None, typer.Option(help="Bags: depth image topic.", rich_help_panel="Bags")
    ] = None,
    camera_info_topic: Annotated[
        str | None, typer.Option(help="Bags: CameraInfo topic.", rich_help_panel="Bags")
    ] = None,
    pointcloud_topic: Annotated[
        str | None, typer.Option(help="Bags: PointCloud2 topic.", rich_help_panel="Bags")
    ] = None,
    pose_topic: Annotated[
        str | None,
        typer.Option(
            help="Bags: Odometry/PoseStamped topic (default: /tf).", rich_help_panel="Bags"
        ),
    ] = None,
    world_frame: Annotated[
        str | None,
        typer.Option(
            help="Bags: tf frame of the map (default: the tf root).", rich_help_panel="Bags"
        ),
    ] = None,
    sensor_frame: Annotated[
        str | None,
        typer.Option(
            help="Bags: tf frame of the sensor (default: its frame_id).", rich_help_panel="Bags"
        ),
    ] = None,
    sync_tolerance: Annotated[
        float | None,
        typer.Option(help="Bags: time association tolerance in s (0.02).", rich_help_panel="Bags"),
    ] = None,
    list_topics: Annotated[
        bool,
        typer.Option(
            "--list-topics",
            help="Bags: print topics, types and counts, and exit.",
            rich_help_panel="Bags",
        ),
    ] = False,
    poses: Annotated[
        str | None,
        typer.Option(
            help="auto | sequence | kiss-icp | FILE (KITTI format): auto = the sequence's, or KISS-ICP "
            "for pose-less LiDAR (written to OUT/poses.txt).",
            rich_help_panel="Data",
        ),
    ] = None,
    checkpoint_every: Annotated[
        int | None,
        typer.Option(help="Checkpoint map + cursor every N frames.", rich_help_panel="Durability"),
    ] = None,
    resume: Annotated[
        bool,
        typer.Option(
            "--resume",
            help="Continue from the output folder's checkpoint.",
            rich_help_panel="Durability",
        ),
    ] = False,
    skip_bad_frames: Annotated[
        bool,
        typer.Option(
            "--skip-bad-frames",
            help="Warn and skip unreadable frames.",
            rich_help_panel="Durability",
        ),
    ] = False,
    workers: Annotated[
        int | None,
        typer.Option(
            help="Perceive and fuse chunks of frames on N Ray workers and merge the sub-maps exactly.",
            rich_help_panel="Distributed",
        ),
    ] = None,
    ray_address: Annotated[
        str | None,
        typer.Option(
            help="Ray cluster to join (default: a local one).", rich_help_panel="Distributed"
        ),
    ] = None,
    chunk_frames: Annotated[
        int | None,
        typer.Option(
            help="Frames per chunk (default frames / (4 x workers)).", rich_help_panel="Distributed"
        ),
    ] = None,
    warmup_frames: Annotated[
        int,
        typer.Option(
            help="Temporal alpha: frames perceived before each chunk, not fused.",
            rich_help_panel="Distributed",
        ),
    ] = 5,
    shards: Annotated[
        int,
        typer.Option(
            help="Hold the map in S shard actors owning spatial tiles; write a tiled map (OUT/tiles).",
            rich_help_panel="Distributed",
        ),
    ] = 0,
    tile_size: Annotated[
        float, typer.Option(help="--shards: tile edge in metres.", rich_help_panel="Distributed")
    ] = 5.0,
    max_voxels_per_shard: Annotated[
        int,
        typer.Option(
            help="--shards: voxels a shard keeps in memory before spilling tiles to disk.",
            rich_help_panel="Distributed",
        ),
    ] = 5_000_000,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No progress bar.")] = False,
    show_version: VersionOption = False,
) -> None:
    """Build a fused evidential voxel map from a recorded sequence.

    Examples:

      map-build demo                      # synthetic room with corruptions, shipped checkpoint

      map-build ../shared/data/7scenes-redkitchen-seq01 --out runs/kitchen --rrd runs/kitchen/run.rrd -n 30

      map-build synthetic://room --fusion cumulative --discount none --dump-config
    """
    from .config import load_config

    sequence = sequences[0] if sequences else None
    if sequences and len(sequences) > 1 and workers is None:
        _fail(
            "map-build",
            f"{len(sequences)} sequences: mapping several into one map needs --workers N",
        )
    if shards and workers is None:
        _fail("map-build", "--shards holds the map in Ray actors: give --workers N too")
    if workers is not None and checkpoint_every:
        _fail(
            "map-build",
            "--checkpoint-every is for one process; --workers writes every finished chunk",
        )
    if list_topics:
        if not sequence:
            _fail("map-build", "--list-topics needs a bag (SEQUENCE)")
        from evmap.datasets.rosbag import list_topics as topics

        for topic, msgtype, count in guarded("map-build", lambda: topics(sequence)):
            typer.echo(f"{topic}  {msgtype}  {count}")
        raise typer.Exit()
    demo = sequence == "demo"
    data = {
        "sequence": DEMO_SEQUENCE if demo else sequence,
        "max_frames": max_frames,
        "stride": stride,
        "poses": poses,
        "rgb_topic": rgb_topic,
        "depth_topic": depth_topic,
        "camera_info_topic": camera_info_topic,
        "pointcloud_topic": pointcloud_topic,
        "pose_topic": pose_topic,
        "world_frame": world_frame,
        "sensor_frame": sensor_frame,
        "sync_tolerance_s": sync_tolerance,
    }
    if demo:
        data.update(corruptions=DEMO_CORRUPTIONS, corruption_probability=0.5)
    if corrupt:
        data["corruptions"] = [c.strip() for c in corrupt.split(",") if c.strip()]
    out_dir = out or (Path("runs/demo") if demo else None)
    if predictions and segmenter not in (None, "predictions"):
        _fail("map-build", f"--predictions replaces the network; drop --segmenter {segmenter}")
    overrides = {
        "data": data,
        "perception": {"discount": discount, "checkpoint": str(checkpoint) if checkpoint else None, "segmenter": segmenter,
                       "alpha_checkpoint": str(alpha_checkpoint) if alpha_checkpoint else None,
                       "alpha_temporal": alpha_temporal,
                       "alpha_gru_checkpoint": str(alpha_gru_checkpoint) if alpha_gru_checkpoint else None,
                       "temperature": temperature, "device": device, "backend": backend,
                       "classes": str(classes) if classes else None, "evidence": evidence,
                       "onnx_layout": onnx_layout, "onnx_color": onnx_color, "onnx_scale": onnx_scale,
                       "onnx_mean": _floats("--onnx-mean", onnx_mean), "onnx_std": _floats("--onnx-std", onnx_std),
                       "onnx_output": onnx_output, "predictions": str(predictions) if predictions else None,
                       "prediction_kind": prediction_kind, "label_confidence": label_confidence,
                       "save_predictions": str(save_predictions) if save_predictions else None},
        "mapping": {"voxel_size_m": voxel_size, "fusion": fusion, "policy": policy, "max_voxels": max_voxels},
        "rerun": {"rrd": str(rrd) if rrd else (str(out_dir / "demo.rrd") if demo else None), "spawn": spawn or None,
                  "log_depth": rerun_depth or None, "image_every": rerun_every},
        "output": {"out_dir": str(out_dir) if out_dir else None, "checkpoint_every": checkpoint_every},
    }  # fmt: skip
    cfg = guarded("map-build", lambda: load_config(config, overrides))
    if dump_config:
        from .config import dump_config as dump

        typer.echo(dump(cfg), nl=False)
        raise typer.Exit()
    if not cfg.data.sequence:
        _fail("map-build", "missing SEQUENCE (a folder, a synthetic://… URI, or 'demo')")

    from .pipeline import MapBuildPipeline

    progress = _Progress(not quiet)
    if workers is not None:
        from .distributed import DistributedOptions, build_distributed

        opts = DistributedOptions(workers, ray_address, chunk_frames, warmup_frames, resume, skip_bad_frames,
                                  shards=shards, tile_size_m=tile_size, max_voxels_per_shard=max_voxels_per_shard)  # fmt: skip
        seqs = [cfg.data.sequence] + list(sequences[1:] if sequences else [])
        run = lambda: build_distributed(cfg, seqs, opts, progress)  # noqa: E731
    else:
        run = MapBuildPipeline(
            cfg, resume=resume, skip_bad_frames=skip_bad_frames, progress=progress
        ).run
    try:
        metrics = guarded("map-build", run)
    finally:
        progress.close()
    summary = (
        f"map-build: {metrics['frames']} frames, {metrics['voxels']} voxels, {metrics['frames_per_s']:.1f} frames/s, "
        f"mean alpha {metrics['mean_alpha']:.3f}, mean conflict {metrics['mean_conflict']:.3f} -> {cfg.output.out_dir}"
    )
    if "map_metrics" in metrics and "voxel_miou" in metrics["map_metrics"]:
        mm = metrics["map_metrics"]
        summary += f" (voxel mIoU {mm['voxel_miou']:.3f}, voxel ECE {mm['voxel_ece']:.3f})"
    typer.echo(summary)
    for warning in metrics["warnings"]:
        typer.echo(f"map-build: warning: {warning}", err=True)
    out_dir = Path(cfg.output.out_dir)
    files = [
        f
        for f in (
            "map.npz",
            "tiles/index.json",
            "map.ply",
            "metrics.json",
            "config.yaml",
            "poses.txt",
        )
        if (out_dir / f).is_file()
    ]
    typer.echo(f"map-build: wrote {', '.join(str(out_dir / f) for f in files)}")
    if cfg.rerun.rrd:
        typer.echo(f"map-build: open the recording with: rerun {cfg.rerun.rrd}")
    inspect = out_dir / ("map.npz" if (out_dir / "map.npz").is_file() else "tiles")
    typer.echo(f"map-build: inspect the map with: map-info {inspect}")


def main() -> None:
    """Console entry point of ``map-build``."""
    build_app()


# map-train ---------------------------------------------------------------------------------------


def _synthetic_options(sequence: str, n_frames: int, width: int, height: int) -> dict:
    """map-train's --n-frames/--width/--height, which apply to synthetic sequences only."""
    if sequence.startswith("synthetic://street-lidar"):
        return {"n_frames": n_frames}  # a scan's size is the LiDAR's (64 beams x azimuth steps)
    if sequence.startswith("synthetic://"):
        return {"n_frames": n_frames, "width": width, "height": height}
    return {}


@train_app.command()
def train(
    out: Annotated[Path, typer.Option("--out", help="Checkpoint file to write.")],
    sequence: Annotated[str, typer.Option(help="Training sequence.")] = "synthetic://room",
    n_frames: Annotated[int, typer.Option(help="Frames of a synthetic sequence.")] = 80,
    width: Annotated[int, typer.Option(help="Image width of a synthetic sequence.")] = 160,
    height: Annotated[int, typer.Option(help="Image height of a synthetic sequence.")] = 120,
    mode: Annotated[
        str,
        typer.Option(
            help="joint | alpha_only | segmenter | temporal_gru (the GRU alpha fusion layer on a frozen "
            "checkpoint) | temporal_ema (fit the EMA decay; writes a map-build config) | calibrate "
            "(refit --init-checkpoint's temperature on --sequence; writes a copy) | alpha_calibrate "
            "(fit --init-checkpoint alpha's operating point so that clean frames keep --clean-alpha; "
            "on its own held-out frames, or on --sequence/--also with --frames)."
        ),
    ] = "joint",
    alpha_variant: Annotated[
        str | None,
        typer.Option(
            help="logistic | cnn | attn | context (default: cnn; with --target: context)."
        ),
    ] = None,
    input_kind: Annotated[
        str, typer.Option(help="rgb | rgbd | dual (RGB and depth branches) | range (LiDAR).")
    ] = "rgb",
    init_checkpoint: Annotated[
        Path | None,
        typer.Option(
            help="Frozen segmenter for alpha_only; frozen segmenter + alpha-net for temporal_gru."
        ),
    ] = None,
    epochs: Annotated[int, typer.Option()] = 40,
    batch_size: Annotated[int, typer.Option()] = 8,
    lr: Annotated[float, typer.Option()] = 3e-3,
    corruptions: Annotated[
        str, typer.Option(help="Comma-separated corruptions drawn per frame.")
    ] = ",".join(DEMO_CORRUPTIONS),
    corruption_probability: Annotated[float, typer.Option()] = 0.8,
    severities: Annotated[str, typer.Option(help="Comma-separated severities 1..5.")] = "1,2,3,4,5",
    seed: Annotated[int, typer.Option()] = 0,
    gru_hidden: Annotated[int, typer.Option(help="temporal_gru: hidden channels.")] = 8,
    gru_clip_len: Annotated[
        int, typer.Option(help="temporal_gru/ema: frames per training clip.")
    ] = 6,
    gru_smooth_weight: Annotated[
        float, typer.Option(help="temporal_gru/ema: weight of |alpha_t - warp(alpha_t-1)|.")
    ] = 0.5,
    gru_lr: Annotated[float, typer.Option(help="temporal_gru: Adam learning rate.")] = 1e-2,
    target: Annotated[
        str | None,
        typer.Option(
            help="alpha_only: consistency (no labels: label kept under corruption) | mask (no labels: "
            "the corruption mask) | correctness (labels), or several comma-separated (one checkpoint "
            "each, OUT-TARGET.pt, from the same samples); writes alpha checkpoints for a frozen "
            "--segmenter. Without it alpha_only runs the joint loss on labelled frames.",
            rich_help_panel="Alpha targets",
        ),
    ] = None,
    segmenter: Annotated[
        str, typer.Option(help="--target: evmap | espnet.", rich_help_panel="Alpha targets")
    ] = "evmap",
    checkpoint: Annotated[
        Path | None,
        typer.Option(
            help="--target: the segmenter's weights (evmap default: shipped).",
            rich_help_panel="Alpha targets",
        ),
    ] = None,
    frames: Annotated[
        str | None,
        typer.Option(
            help="--target: START:STOP frames of each sequence.", rich_help_panel="Alpha targets"
        ),
    ] = None,
    extra_sequence: Annotated[
        list[str] | None,
        typer.Option(
            "--also",
            help="--target: more sequences to train on (repeatable).",
            rich_help_panel="Alpha targets",
        ),
    ] = None,
    evidence_input: Annotated[
        bool,
        typer.Option(
            help="--target: the alpha-net also sees the segmenter's doubt.",
            rich_help_panel="Alpha targets",
        ),
    ] = True,
    confidence_weight: Annotated[
        bool,
        typer.Option(
            help="--target consistency: weight pixels by the clean confidence.",
            rich_help_panel="Alpha targets",
        ),
    ] = False,
    samples_per_frame: Annotated[
        int,
        typer.Option(help="--target: corrupted draws per frame.", rich_help_panel="Alpha targets"),
    ] = 2,
    clean_alpha: Annotated[
        float,
        typer.Option(
            help="alpha_calibrate: mean alpha wanted on clean frames.",
            rich_help_panel="Alpha targets",
        ),
    ] = 0.95,
    quiet: Annotated[bool, typer.Option("--quiet", "-q")] = False,
    show_version: VersionOption = False,
) -> None:
    """Train the evidential segmenter and/or the alpha-net; fits and stores a temperature.

    Example (the shipped checkpoint is made by the two commands in README):

      map-train --out seg.pt --mode segmenter --corruption-probability 0.3
    """

    if alpha_variant is None:
        alpha_variant = "context" if target is not None else "cnn"
    if target is not None:
        if mode != "alpha_only":
            _fail(
                "map-train",
                f"--target trains an alpha-net on a frozen segmenter: use --mode alpha_only, not {mode}",
            )
        _train_alpha_target(out, [sequence, *(extra_sequence or [])], frames, target, segmenter,
                            checkpoint, alpha_variant, evidence_input, confidence_weight, corruptions,
                            corruption_probability, severities, samples_per_frame, epochs, batch_size,
                            lr, seed, quiet)  # fmt: skip
        return
    if mode == "alpha_calibrate":
        _calibrate_alpha(out, init_checkpoint, [sequence, *(extra_sequence or [])], frames, segmenter,
                         checkpoint, clean_alpha, samples_per_frame)  # fmt: skip
        return
    if mode == "calibrate":
        _calibrate(out, sequence, n_frames, width, height, init_checkpoint, corruptions,
                   corruption_probability, severities, seed)  # fmt: skip
        return
    if mode == "temporal_ema":
        _fit_ema(out, sequence, n_frames, width, height, init_checkpoint, corruptions,
                 corruption_probability, severities, seed, gru_clip_len, gru_smooth_weight)  # fmt: skip
        return
    if mode == "temporal_gru":
        gru = {
            "hidden": gru_hidden,
            "clip_len": gru_clip_len,
            "smooth_weight": gru_smooth_weight,
            "lr": gru_lr,
        }
        _train_gru(out, sequence, n_frames, width, height, init_checkpoint, epochs, corruptions,
                   corruption_probability, severities, seed, quiet, gru)  # fmt: skip
        return

    def run():
        from evmap.perception.train import TrainConfig
        from evmap.perception.train import train as run_train

        opts = _synthetic_options(sequence, n_frames, width, height)
        cfg = TrainConfig(sequence=sequence, sequence_options=opts, mode=mode, alpha_variant=None if mode == "segmenter" else alpha_variant,
                          input_kind=input_kind, init_checkpoint=str(init_checkpoint) if init_checkpoint else None,
                          epochs=epochs, batch_size=batch_size, lr=lr,
                          corruptions=[c for c in corruptions.split(",") if c],
                          corruption_probability=corruption_probability, seed=seed,
                          severities=[int(s) for s in severities.split(",")])  # fmt: skip

        def progress(epoch, total, record):
            if not quiet:
                vals = " ".join(f"{k}={v:.3f}" for k, v in record.items() if k != "epoch")
                typer.echo(f"epoch {epoch}/{total} {vals}", err=True)

        return run_train(cfg, out, progress)

    res = guarded("map-train", run)
    typer.echo(f"map-train: wrote {res.checkpoint} in {res.seconds:.0f} s; temperature {res.temperature:.4f}; "
               + ", ".join(f"val {k} {v:.4f}" for k, v in res.val.items()))  # fmt: skip


def _train_alpha_target(out, sequences, frames, target, segmenter, checkpoint, variant, evidence_input,
                        confidence_weight, corruptions, probability, severities, samples_per_frame,
                        epochs, batch_size, lr, seed, quiet) -> None:  # fmt: skip
    """``map-train --mode alpha_only --target …``: an alpha checkpoint for a frozen segmenter."""

    def run():
        import dataclasses

        from evmap.perception.trust_train import AlphaTrainConfig, train_alpha

        from .perception_loader import load_segmenter

        seg, names, _, _, path, _ = load_segmenter(segmenter, checkpoint)
        cfg = AlphaTrainConfig(sequences=list(sequences), frames=frames, target=target, alpha_variant=variant,
                               evidence_input=evidence_input, confidence_weight=confidence_weight,
                               corruptions=[c for c in corruptions.split(",") if c],
                               severities=[int(v) for v in severities.split(",")],
                               corruption_probability=probability, samples_per_frame=samples_per_frame,
                               epochs=epochs, batch_size=batch_size, lr=lr, seed=seed)  # fmt: skip

        def progress(what, i, n, record):
            if quiet:
                return
            if what == "epoch":
                typer.echo(f"epoch {i}/{n} loss={record['loss']:.4f}", err=True)
            elif i == n or i % 20 == 0:
                typer.echo(f"{what} {i}/{n}", err=True)

        targets = [t for t in target.split(",") if t]
        results, samples = [], None
        for t in targets:
            path_t = out if len(targets) == 1 else out.with_name(f"{out.stem}-{t}{out.suffix}")
            cfg_t = dataclasses.replace(cfg, target=t)
            res = train_alpha(
                cfg_t, seg, path_t, f"{segmenter}:{Path(path).name}", progress, samples=samples
            )
            samples = res.pop("samples")  # made once, shared by the next target
            results.append(res)
        return results

    for res in guarded("map-train", run):
        val = res["figures"]["val"] or res["figures"]["train"]
        figs = ", ".join(f"{k} {v:.3f}" for k, v in val.items())
        typer.echo(f"map-train: wrote the alpha checkpoint {res['path']} ({res['parameters']} parameters) in "
                   f"{res['seconds']:.0f} s; held-out {figs}")  # fmt: skip


def _calibrate_alpha(out, init_checkpoint, sequences, frames, segmenter, checkpoint, clean_alpha,
                     samples_per_frame) -> None:  # fmt: skip
    """``map-train --mode alpha_calibrate``: an α checkpoint's operating point (clean frames keep
    ``clean_alpha``, corrupted pixels get as little as the re-map allows)."""
    if init_checkpoint is None:
        _fail(
            "map-train",
            "--mode alpha_calibrate needs --init-checkpoint (the alpha checkpoint to calibrate)",
        )

    def run():
        from evmap.perception.trust_train import (
            AlphaTrainConfig,
            calibrate_alpha_checkpoint,
            split_frames,
        )

        from .perception_loader import load_segmenter

        seg, _, _, _, path, _ = load_segmenter(segmenter, checkpoint)
        # the user's frames (all of them: nothing is trained here), else the checkpoint's held-out ones
        chosen = (split_frames(AlphaTrainConfig(sequences=list(sequences), frames=frames, val_fraction=0.0))[0]
                  if frames else None)  # fmt: skip
        return calibrate_alpha_checkpoint(init_checkpoint, out, seg, f"{segmenter}:{Path(path).name}",
                                          chosen, clean_alpha, samples_per_frame)  # fmt: skip

    r = guarded("map-train", run)
    typer.echo(f"map-train: alpha operating point scale {r['scale']:.3f} shift {r['shift']:.3f} on {r['frames']} frames; "
               f"mean alpha on clean frames {r['before']['mean_alpha_clean']:.3f} -> {r['mean_alpha_clean']:.3f}, "
               f"on corrupted pixels {r['before']['mean_alpha_corrupted']:.3f} -> {r['mean_alpha_corrupted']:.3f}; wrote {out}")  # fmt: skip


def _calibrate(out, sequence, n_frames, width, height, init_checkpoint, corruptions, probability,
               severities, seed) -> None:  # fmt: skip
    """``map-train --mode calibrate``: the temperature (logit scaling) refitted on labelled frames."""
    if init_checkpoint is None:
        _fail("map-train", "--mode calibrate needs --init-checkpoint (the checkpoint to calibrate)")

    def run():
        from evmap.perception.train import recalibrate

        return recalibrate(init_checkpoint, out, sequence, _synthetic_options(sequence, n_frames, width, height),
                           [c for c in corruptions.split(",") if c], probability,
                           [int(v) for v in severities.split(",")], seed)  # fmt: skip

    r = guarded("map-train", run)
    typer.echo(f"map-train: temperature {r['temperature']:.4f} on {r['frames']} frames (ECE {r['ece_before']:.4f} "
               f"-> {r['ece_after']:.4f}); wrote {out}")  # fmt: skip


def _fit_ema(out, sequence, n_frames, width, height, init_checkpoint, corruptions, probability,
             severities, seed, clip_len, smooth_weight) -> None:  # fmt: skip
    """``map-train --mode temporal_ema``: pick the EMA decay on training clips (the GRU's
    objective) and write a map-build config that uses it."""

    def run():
        import yaml
        from evmap.mapping.io import atomic_write
        from evmap.perception.temporal_gru import fit_ema_decay, training_clips

        from .config import DEFAULT_CHECKPOINT

        opts = _synthetic_options(sequence, n_frames, width, height)
        clips = training_clips(init_checkpoint or DEFAULT_CHECKPOINT, sequence, opts,
                               tuple(c for c in corruptions.split(",") if c), probability,
                               tuple(int(s) for s in severities.split(",")), seed, clip_len)  # fmt: skip
        decay, losses = fit_ema_decay(clips, smooth_weight)
        text = yaml.safe_dump(
            {"perception": {"alpha_temporal": "ema", "alpha_ema_decay": float(decay)}}
        )
        with atomic_write(out, "w") as fh:
            fh.write("# map-train --mode temporal_ema: the decay with the lowest clip loss\n")
            fh.write(
                "# loss by decay: " + ", ".join(f"{k}: {v:.4f}" for k, v in losses.items()) + "\n"
            )
            fh.write(text)
        return decay, losses

    decay, losses = guarded("map-train", run)
    typer.echo(
        f"map-train: EMA decay {decay} (clip loss {losses[decay]:.4f}; no fusion {losses[0.0]:.4f}); "
        f"wrote {out} (use: map-build … --config {out})"
    )


def _train_gru(out, sequence, n_frames, width, height, init_checkpoint, epochs, corruptions,
               probability, severities, seed, quiet, gru: dict) -> None:  # fmt: skip
    """``map-train --mode temporal_gru``: fit the GRU α fusion layer and write it to ``out``."""

    def run():
        import time

        from evmap.perception.temporal_gru import fit_on_sequence, save_alpha_gru

        from .config import DEFAULT_CHECKPOINT

        opts = _synthetic_options(sequence, n_frames, width, height)

        def progress(epoch, total, loss):
            if not quiet:
                typer.echo(f"epoch {epoch}/{total} loss={loss:.4f}", err=True)

        t = time.perf_counter()
        net, meta = fit_on_sequence(init_checkpoint or DEFAULT_CHECKPOINT, sequence, opts,
                                    tuple(c for c in corruptions.split(",") if c), probability,
                                    tuple(int(s) for s in severities.split(",")), seed, epochs=epochs,
                                    progress=progress, **gru)  # fmt: skip
        save_alpha_gru(out, net, meta)
        return time.perf_counter() - t, meta

    seconds, meta = guarded("map-train", run)
    typer.echo(
        f"map-train: wrote the alpha GRU layer {out} in {seconds:.0f} s ({meta['frames']} frames)"
    )


def train_main() -> None:
    """Console entry point of ``map-train``."""
    train_app()


# map-eval ----------------------------------------------------------------------------------------


@eval_app.callback()
def _eval_root(show_version: VersionOption = False) -> None:
    """Experiments and evaluations (each writes JSON, a report and PNGs)."""


@eval_app.command("paper-synthetic")
def eval_paper(
    out: Annotated[Path, typer.Option("--out", help="Output folder.")] = Path(
        "runs/paper-synthetic"
    ),
    epochs: Annotated[int, typer.Option(help="alpha-net training epochs (paper: 120).")] = 120,
    lr: Annotated[
        float, typer.Option(help="alpha-net learning rate (paper: 1e-4; see the report).")
    ] = 5e-2,
    seed: Annotated[int, typer.Option()] = 0,
    seeds: Annotated[
        int, typer.Option(help="Repeat over N seeds; adds statistics.json (t-test, Cohen's d).")
    ] = 1,
) -> None:
    """Reproduce the paper's synthetic experiment (V1-V4, calibration, formulas, alpha statistics)."""
    if seeds < 1:
        _fail("map-eval", "--seeds must be >= 1")

    def run():
        from .eval_paper import PaperExperimentConfig, run_seeds
        from .eval_paper import run as run_paper

        cfg = PaperExperimentConfig(epochs=epochs, lr=lr, seed=seed)
        if seeds == 1:
            return run_paper(cfg, out)
        res = run_seeds(cfg, out, seeds)
        st = res["statistics"]["V4_vs_V1"]["ece"]
        typer.echo(f"map-eval: over {seeds} seeds ECE V1 {st['mean_baseline']:.4f} ± {st['std_baseline']:.4f}, "
                   f"V4 {st['mean_method']:.4f} ± {st['std_method']:.4f}, p = {st['p_value']:.3g}, d = {st['cohens_d']:.2f}")  # fmt: skip
        return res["per_seed"][0]

    r = guarded("map-eval", run)
    v1, v4 = r["variants"]["V1"], r["variants"]["V4"]
    typer.echo(f"map-eval: ECE V1 {v1['ece']:.4f} -> V4 {v4['ece']:.4f}; noisy ECE {v1['ece_noisy']:.4f} -> "
               f"{v4['ece_noisy']:.4f}; alpha-noise IoU {r['alpha']['noise_iou']:.4f} (seed {seed}); "
               f"wrote {out}/{'statistics.json and seed_*/' if seeds > 1 else ''}results.json")  # fmt: skip


def eval_main() -> None:
    """Console entry point of ``map-eval``."""
    eval_app()


EvalCheckpointOption = Annotated[
    Path | None, typer.Option(help="Segmenter + alpha-net checkpoint.")
]
MaxFramesOption = Annotated[int | None, typer.Option("--max-frames", "-n")]
CorruptionSeedOption = Annotated[int, typer.Option(help="Seed of the corruptions drawn per frame.")]
SeedsOption = Annotated[
    int,
    typer.Option(
        help="Repeat over N seeds (seed, seed+1, ...); writes statistics.json: mean ± std, "
        "paired t-test and Cohen's d against the baseline variant."
    ),
]


def _with_seeds(
    out: Path, seeds: int, seed: int, baseline: str | None, once, variants_of, metric: str
):
    """Run ``once(seed, out)`` or, for ``seeds > 1``, over seeds with statistics; returns
    ``(result of the single run or None, statistics or None)``."""
    if seeds < 1:
        _fail("map-eval", "--seeds must be >= 1")
    if seeds == 1:
        return guarded("map-eval", lambda: once(seed, out)), None
    from .seeds import run_seeds, summary_line

    stats = guarded(
        "map-eval",
        lambda: run_seeds(lambda s, d: variants_of(once(s, d)), out, seeds, baseline, seed),
    )
    typer.echo(
        f"map-eval: over {seeds} seeds: {summary_line(stats, metric)}; wrote {out}/statistics.json"
    )
    return None, stats


@eval_app.command("perception")
def eval_perception(
    out: Annotated[Path, typer.Option("--out", help="Output folder.")] = Path(
        "runs/eval-perception"
    ),
    sequence: Annotated[str, typer.Option(help="Rendered sequence.")] = "synthetic://room",
    checkpoint: Annotated[
        Path | None, typer.Option(help="Checkpoint whose segmenter is frozen.")
    ] = None,
    epochs: Annotated[int, typer.Option(help="alpha-net epochs per variant.")] = 15,
    eval_frames: Annotated[
        int, typer.Option(help="Held-out frames per corruption and severity.")
    ] = 12,
    seed: Annotated[int, typer.Option()] = 0,
    seeds: SeedsOption = 1,
) -> None:
    """alpha-net logistic vs cnn vs attn per corruption type and severity (Tables 3 and 6 in kind)."""

    def once(s, d):
        from .eval_perception import run as run_perception

        return run_perception(d, str(checkpoint) if checkpoint else None, sequence, epochs=epochs,
                              eval_frames=eval_frames, seed=s)  # fmt: skip

    r, _ = _with_seeds(out, seeds, seed, "baseline", once, lambda r: r["mean"], "ece")
    if r is None:
        return
    means = "; ".join(f"{n}: mIoU {m['miou']:.3f} ECE {m['ece']:.3f}" for n, m in r["mean"].items())
    typer.echo(f"map-eval: {means}; wrote {out}/results.json")


@eval_app.command("mapping")
def eval_mapping(
    out: Annotated[Path, typer.Option("--out", help="Output folder.")] = Path("runs/eval-mapping"),
    sequence: Annotated[
        str, typer.Option(help="Labelled sequence.")
    ] = "synthetic://room?n_frames=60&width=320&height=240&seed=11",
    checkpoint: EvalCheckpointOption = None,
    max_frames: MaxFramesOption = None,
    seed: CorruptionSeedOption = 0,
    seeds: SeedsOption = 1,
) -> None:
    """Maps of one corrupted sequence under each discount and fusion rule (voxel mIoU, ECE, conflict)."""

    def once(s, d):
        from .eval_mapping import run as run_mapping

        return run_mapping(
            d, sequence, str(checkpoint) if checkpoint else None, max_frames=max_frames, seed=s
        )

    r, _ = _with_seeds(
        out, seeds, seed, "none+dempster", once, lambda r: r["variants"], "voxel_ece"
    )
    if r is None:
        return
    rows = "; ".join(
        f"{n}: mIoU {v.get('voxel_miou', float('nan')):.3f}" for n, v in r["variants"].items()
    )
    typer.echo(f"map-eval: {rows}; wrote {out}/table.md")


@eval_app.command("robustness")
def eval_robustness(
    sequence: Annotated[
        str, typer.Argument(help="Any sequence the readers open (labels optional).")
    ],
    out: Annotated[Path, typer.Option("--out", help="Output folder.")] = Path("runs/robustness"),
    segmenter: Annotated[str, typer.Option(help="evmap | espnet.")] = "evmap",
    checkpoint: Annotated[
        Path | None, typer.Option(help="Segmenter weights (evmap default: shipped).")
    ] = None,
    alpha_checkpoint: Annotated[
        list[Path] | None,
        typer.Option(
            help="alpha-nets to compare (repeatable; default: the one shipped for the segmenter)."
        ),
    ] = None,
    frames: Annotated[
        str | None, typer.Option(help="START:STOP frames (e.g. held-out 100:150).")
    ] = None,
    kinds: Annotated[
        str | None, typer.Option(help="Comma-separated corruptions (default: all for the sensor).")
    ] = None,
    severities: Annotated[str, typer.Option(help="Comma-separated severities 1..5.")] = "3,4,5",
    region: Annotated[str, typer.Option(help="patches | full | mixed (per burst).")] = "patches",
    corrupted_fraction: Annotated[float, typer.Option(help="Share of frames inside bursts.")] = 0.3,
    burst_len: Annotated[int, typer.Option(help="Consecutive corrupted frames per burst.")] = 10,
    coverage: Annotated[float, typer.Option(help="Patch coverage of a corrupted frame.")] = 0.3,
    voxel_size: Annotated[float, typer.Option(help="Voxel edge in metres.")] = 0.05,
    discount: Annotated[
        str, typer.Option(help="scale | shafer | linear (how alpha discounts).")
    ] = "scale",
    ema_decay: Annotated[float, typer.Option(help="Decay of the alpha+ema variant.")] = 0.6,
    seed: Annotated[int, typer.Option(help="Seed of the burst schedule and corruptions.")] = 0,
    seeds: SeedsOption = 1,
    quiet: Annotated[bool, typer.Option("--quiet", "-q")] = False,
) -> None:
    """Maps of a sequence corrupted in bursts against its clean map: none / global / oracle mask /
    alpha-nets (+EMA); agreement, gap closed, voxel ECE, AUROC of 1 - alpha per pixel."""

    def once(s, d):
        from .eval_robustness import run as run_robustness

        def progress(i, n):
            if not quiet and (i == n or i % 10 == 0):
                typer.echo(f"frame {i}/{n}", err=True)

        return run_robustness(d, sequence, segmenter, str(checkpoint) if checkpoint else None,
                              [str(p) for p in alpha_checkpoint] if alpha_checkpoint else None, frames,
                              tuple(x for x in kinds.split(",") if x) if kinds else None,
                              tuple(int(x) for x in severities.split(",")), region, corrupted_fraction,
                              burst_len, coverage, voxel_size, discount, 0.5, ema_decay, s, progress)  # fmt: skip

    def variants_of(r):
        rows = {
            n: {k: v for k, v in row.items() if isinstance(v, (int, float))}
            for n, row in r["variants"].items()
        }
        for name, p in r["pixel"].items():
            rows.setdefault(f"alpha:{name}", {}).update(
                {k: v for k, v in p.items() if isinstance(v, float)}
            )
        return rows

    r, _ = _with_seeds(out, seeds, seed, "none", once, variants_of, "agreement_corrupted")
    if r is None:
        return
    v = r["variants"]
    parts = [f"{n}: agreement {row.get('agreement_corrupted', float('nan')):.3f}"
             + (f" (gap closed {row['gap_closed_corrupted']:.2f})" if n.startswith("alpha") and "gap_closed_corrupted" in row else "")
             for n, row in v.items() if n != "reference"]  # fmt: skip
    pix = "; ".join(f"{n}: AUROC corrupted {p.get('auroc_corrupted', float('nan')):.3f}, label changed "
                    f"{p.get('auroc_label_changed', float('nan')):.3f}, clean alpha {p.get('mean_alpha_clean_frames', float('nan')):.3f}"
                    for n, p in r["pixel"].items())  # fmt: skip
    typer.echo(f"map-eval: {'; '.join(parts)}; {pix}; wrote {out}/table.md")


# map-bench ---------------------------------------------------------------------------------------

bench_app = typer.Typer(add_completion=False, rich_markup_mode=None, pretty_exceptions_enable=False)


@bench_app.command()
def bench(
    quick: Annotated[bool, typer.Option("--quick", help="Fewer frames and repetitions.")] = False,
    json_out: Annotated[
        Path | None, typer.Option("--json", help="Write the results as JSON.")
    ] = None,
    png_dir: Annotated[
        Path | None, typer.Option("--png-dir", help="Write the linearity plot here.")
    ] = None,
    models: Annotated[
        Path | None,
        typer.Option(
            help="Pretrained models folder (ESPNet, ESPNetv2); default ../shared/models if present."
        ),
    ] = None,
    networks: Annotated[
        bool, typer.Option(help="Benchmark the real networks, torch vs onnxruntime.")
    ] = True,
    workers: Annotated[
        str | None,
        typer.Option(
            help="Only the distributed build: e.g. 1,2 worker counts against one process, same run.",
            rich_help_panel="Distributed",
        ),
    ] = None,
    sequence: Annotated[
        str | None,
        typer.Option(
            help="--workers: sequence (default: the 7-Scenes kitchen).",
            rich_help_panel="Distributed",
        ),
    ] = None,
    max_frames: Annotated[
        int | None, typer.Option(help="--workers: frames to map.", rich_help_panel="Distributed")
    ] = None,
    segmenter: Annotated[
        str, typer.Option(help="--workers: evmap | espnet | onnx.", rich_help_panel="Distributed")
    ] = "evmap",
    checkpoint: Annotated[
        str | None,
        typer.Option(help="--workers: the segmenter's weights.", rich_help_panel="Distributed"),
    ] = None,
    show_version: VersionOption = False,
) -> None:
    """Measure fusion, perception and end-to-end throughput against baselines run alongside."""
    from .bench import run, summary

    if workers is not None:
        from .bench import bench_workers, workers_summary

        try:
            counts = [int(w) for w in workers.split(",") if w.strip()]
        except ValueError:
            _fail(
                "map-bench",
                f"--workers {workers!r}: expected comma-separated worker counts such as 1,2",
            )
        if not counts or min(counts) < 1:
            _fail("map-bench", "--workers: counts must be >= 1")
        res = guarded(
            "map-bench", lambda: bench_workers(counts, sequence, max_frames, segmenter, checkpoint)
        )
        if json_out:
            json_out.parent.mkdir(parents=True, exist_ok=True)
            json_out.write_text(json.dumps(res, indent=2))
        typer.echo(workers_summary(res))
        return

    if models is None and Path("../shared/models").is_dir():
        models = Path("../shared/models")
    res = guarded("map-bench", lambda: run(quick, json_out, png_dir, models, networks))
    typer.echo(summary(res))


def bench_main() -> None:
    """Console entry point of ``map-bench``."""
    bench_app()


@eval_app.command("lidar")
def eval_lidar(
    sequence: Annotated[
        str,
        typer.Argument(
            help="A labelled LiDAR sequence (SemanticKITTI folder, synthetic://street-lidar)."
        ),
    ],
    out: Annotated[Path, typer.Option("--out", help="Output folder.")] = Path("runs/eval-lidar"),
    checkpoint: Annotated[
        Path | None, typer.Option(help="Range checkpoint (default: the shipped LiDAR one).")
    ] = None,
) -> None:
    """Per-point mIoU, ECE, IoU per class and alpha under LiDAR corruptions of a range checkpoint."""

    def once():
        from .eval_lidar import run

        return run(sequence, out, str(checkpoint) if checkpoint else None)

    r = guarded("map-eval", once)
    per = ", ".join(f"{n} {v:.2f}" for n, v in r["iou_per_class"].items() if v == v)
    typer.echo(f"map-eval: {r['points']} points, accuracy {r['point_accuracy']:.3f}, mIoU {r['miou']:.3f}, "
               f"ECE {r['ece']:.3f} (IoU: {per}); wrote {out}/results.json")  # fmt: skip
    for kind, c in r["corrupted"].items():
        typer.echo(f"map-eval: {kind} severity {c['severity']}: accuracy {c['point_accuracy']:.3f}, mean alpha "
                   f"{c['mean_alpha_altered']:.3f} on altered points vs {c['mean_alpha_other']:.3f}")  # fmt: skip


@eval_app.command("segmenter")
def eval_segmenter(
    checkpoint: Annotated[
        Path, typer.Option(help="Network weights (ESPNet .pth or an evmap checkpoint).")
    ],
    image: Annotated[Path, typer.Option(help="RGB image.")],
    labels: Annotated[Path, typer.Option(help="Label image (train ids, 255 = ignore).")],
    json_out: Annotated[Path, typer.Option("--json", help="Results file.")] = Path(
        "runs/eval-segmenter.json"
    ),
    segmenter: Annotated[str, typer.Option(help="espnet | evmap.")] = "espnet",
    alpha_checkpoint: Annotated[
        list[Path] | None,
        typer.Option(help="evmap checkpoints whose alpha-nets discount (repeatable)."),
    ] = None,
    width: Annotated[int, typer.Option(help="Working width (Cityscapes weights: 1024).")] = 1024,
    height: Annotated[int, typer.Option(help="Working height (512).")] = 512,
    seed: Annotated[int, typer.Option(help="Seed of the corruption patches.")] = 0,
    seeds: Annotated[
        int,
        typer.Option(
            help="Repeat over N seeds of the corruption patches (the network is fixed); "
            "writes statistics.json beside --json, tests against 'none'."
        ),
    ] = 1,
) -> None:
    """A pretrained segmenter made evidential on a real labelled image, clean and corrupted."""
    if segmenter not in ("espnet", "evmap"):
        _fail("map-eval", f"--segmenter must be espnet or evmap, got {segmenter!r}")

    def once(s, d):
        from .eval_segmenter import run as run_seg

        target = json_out if seeds == 1 else Path(d) / "results.json"
        return run_seg(checkpoint, image, labels, target, segmenter,
                       [str(p) for p in alpha_checkpoint] if alpha_checkpoint else None, (width, height), seed=s)  # fmt: skip

    def variants_of(r):
        from .eval_segmenter import corrupted_means

        return corrupted_means(r)

    r, _ = _with_seeds(json_out.with_suffix(""), seeds, seed, "none", once, variants_of, "ece")
    if r is None:
        return
    typer.echo(f"map-eval: pixel accuracy {r['pixel_accuracy']:.4f}, mIoU {r['miou']:.4f}, ECE {r['ece']:.4f} "
               f"(calibrated {r['calibrated']['ece']:.4f}, T {r['temperature']:.3f}); wrote {json_out}")  # fmt: skip


@eval_app.command("convergence")
def eval_convergence(
    out: Annotated[Path, typer.Option("--out", help="Output folder.")] = Path("runs/convergence"),
    alpha: Annotated[
        float, typer.Option(help="alpha_t of the recursive update (0 < alpha < 1).")
    ] = 0.5,
    steps: Annotated[int, typer.Option(help="Observations per voxel.")] = 40,
    seed: Annotated[int, typer.Option()] = 0,
    seeds: SeedsOption = 1,
) -> None:
    """The recursive update of paper 3.5: calibration error against t with the fitted exponential bound."""
    if not 0 < alpha < 1:
        _fail("map-eval", "--alpha must lie in (0, 1)")

    def once(s, out):
        import json

        import numpy as np
        from evmap.mapping.recursive import convergence_curve

        from .plots import _plt

        res = convergence_curve(steps=steps, alpha=alpha, seed=s)
        out.mkdir(parents=True, exist_ok=True)
        (out / "results.json").write_text(json.dumps(res, indent=2))
        plt = _plt()
        fig, ax = plt.subplots(figsize=(5, 4))
        t = res["t"]
        ax.plot(t, res["error"], "o", ms=3, label="measured E_t")
        tt = np.asarray(t)
        ax.plot(tt, res["C"] * np.exp(-res["gamma"] * tt) + res["floor"], "k--",
                label=f"C exp(-{res['gamma']:.3f} t) + {res['floor']:.3f}")  # fmt: skip
        ax.set(
            xlabel="t (observations)",
            ylabel="||m_t - p||^2",
            title=f"recursive update, alpha = {alpha}",
        )
        ax.legend()
        fig.tight_layout()
        fig.savefig(out / "convergence.png", dpi=110)
        plt.close(fig)
        return res

    def variants_of(r):
        return {
            "recursive": {
                "E_final": r["error"][-1],
                "gamma": r["gamma"],
                "C": r["C"],
                "floor": r["floor"],
            }
        }

    r, _ = _with_seeds(out, seeds, seed, None, once, variants_of, "gamma")
    if r is None:
        return
    typer.echo(f"map-eval: E_0 {r['error'][0]:.4f} -> E_{steps} {r['error'][-1]:.4f}; gamma {r['gamma']:.4f}; "
               f"monotone {r['monotone']}; wrote {out}/convergence.png")  # fmt: skip


@eval_app.command("uncertainty")
def eval_uncertainty(
    out: Annotated[Path, typer.Option("--out", help="Output folder.")] = Path("runs/uncertainty"),
    checkpoint: Annotated[
        Path | None, typer.Option(help="Evidential checkpoint (default: shipped).")
    ] = None,
    mc_passes: Annotated[int, typer.Option(help="MC-dropout passes.")] = 10,
    members: Annotated[
        int, typer.Option(help="Ensemble members (the checkpoint + trained ones).")
    ] = 3,
    member_epochs: Annotated[int, typer.Option(help="Training epochs per extra member.")] = 15,
    seed: Annotated[
        int, typer.Option(help="Seed of the held-out data, dropout masks and members.")
    ] = 0,
    seeds: SeedsOption = 1,
) -> None:
    """Evidential (with and without alpha-net) vs MC-dropout vs deep ensemble (Table 7 in kind)."""

    def once(s, d):
        from .eval_uncertainty import run as run_unc

        return run_unc(
            d, str(checkpoint) if checkpoint else None, mc_passes, members, member_epochs, seed=s
        )

    r, _ = _with_seeds(out, seeds, seed, "evidential", once, lambda r: r, "auroc_wrong")
    if r is None:
        return
    rows = "; ".join(
        f"{n}: ECE {m['ece']:.3f} AUROC {m['auroc_wrong']:.3f} {m['frames_per_s']:.1f} fps"
        for n, m in r.items()
    )
    typer.echo(f"map-eval: {rows}; wrote {out}/results.json")


@eval_app.command("temporal")
def eval_temporal(
    out: Annotated[Path, typer.Option("--out", help="Output folder.")] = Path("runs/eval-temporal"),
    sequence: Annotated[
        str, typer.Option(help="Labelled RGB-D sequence.")
    ] = "synthetic://room?n_frames=40&width=320&height=240&seed=21",
    checkpoint: EvalCheckpointOption = None,
    alpha_gru_checkpoint: Annotated[
        Path | None, typer.Option(help="GRU fusion layer (default: shipped).")
    ] = None,
    ema_decay: Annotated[
        float, typer.Option(help="lambda of the ema variant (0 <= lambda < 1).")
    ] = 0.6,
    max_frames: MaxFramesOption = None,
    seed: CorruptionSeedOption = 0,
    seeds: SeedsOption = 1,
) -> None:
    """Temporal alpha fusion none vs ema vs gru: tECE, alpha-Var, JIT, mIoU along tracks (Table 5 in kind)."""

    def once(s, d):
        from .eval_temporal import run as run_temporal

        return run_temporal(d, sequence, str(checkpoint) if checkpoint else None,
                            str(alpha_gru_checkpoint) if alpha_gru_checkpoint else None, seed=s, max_frames=max_frames,
                            ema_decay=ema_decay)  # fmt: skip

    r, _ = _with_seeds(out, seeds, seed, "none", once, lambda r: r["variants"], "tECE")
    if r is None:
        return
    rows = "; ".join(f"{n}: tECE {v['tECE']:.4f} alpha-Var {v['alpha_var']:.5f} JIT map {v['jit_map']:.4f}"
                     for n, v in r["variants"].items())  # fmt: skip
    typer.echo(f"map-eval: {rows}; wrote {out}/table.md")


@eval_app.command("interpret")
def eval_interpret(
    out: Annotated[Path, typer.Option("--out", help="Output folder.")] = Path("runs/interpret"),
    sequence: Annotated[
        str, typer.Option(help="Labelled RGB-D sequence.")
    ] = "synthetic://room?n_frames=40&width=320&height=240&seed=21",
    checkpoint: EvalCheckpointOption = None,
    max_frames: Annotated[int | None, typer.Option("--max-frames", "-n")] = None,
    worst: Annotated[int, typer.Option(help="Frames in the failure gallery.")] = 4,
    seed: Annotated[int, typer.Option(help="Seed of the corruptions drawn per frame.")] = 0,
    seeds: SeedsOption = 1,
) -> None:
    """alpha by per-pixel conflict with the map (Figure 11) and a failure-case gallery, as PNGs."""

    def once(s, d):
        from .eval_interpret import run_interpret

        return run_interpret(d, sequence, str(checkpoint) if checkpoint else None, seed=s,
                             max_frames=max_frames, n_worst=worst)  # fmt: skip

    def variants_of(r):
        row = {"spearman_alpha_conflict": r["spearman_alpha_conflict"]}
        row.update({f"mean_alpha_conflict_{b['conflict_from']:.2f}_{b['conflict_to']:.2f}": b["mean_alpha"]
                    for b in r["bins"]})  # fmt: skip
        return {"alpha_net": row}

    r, _ = _with_seeds(out, seeds, seed, None, once, variants_of, "spearman_alpha_conflict")
    if r is None:
        return
    means = ", ".join(
        f"{b['conflict_from']:.2f}-{b['conflict_to']:.2f}: {b['mean_alpha']:.3f}"
        for b in r["bins"]
        if b["pixels"]
    )
    typer.echo(
        f"map-eval: mean alpha by conflict {means}; Spearman {r['spearman_alpha_conflict']:.3f}; "
        f"wrote {out}/alpha_by_conflict.png and {out}/failure_gallery.png"
    )
