"""``map-build``: a fused evidential voxel map from recorded sequences (one process or Ray workers)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from .common import (
    DEMO_CORRUPTIONS,
    DEMO_SEQUENCE,
    PanelledCommand,
    VersionOption,
    _fail,
    _floats,
    _Progress,
    guarded,
)

build_app = typer.Typer(add_completion=False, rich_markup_mode=None, pretty_exceptions_enable=False)


class _BuildCommand(PanelledCommand):
    """map-build's options in the groups of docs/guide/mapping.md."""

    panels = {
        "Data": "Input", "Bags": "Input: ROS bags and MCAP", "--poses": "Input",
        "Perception": "Network", "ONNX": "Network: ONNX files", "Predictions": "Network: saved predictions",
        "--discount": "Trust", "--alpha-map": "Trust", "--alpha-scales": "Trust", "--alpha-checkpoint": "Trust",
        "--alpha-temporal": "Trust", "--alpha-gru-checkpoint": "Trust",
        "Mapping": "Fusion",
        "--out": "Outputs", "--config": "Outputs", "--dump-config": "Outputs", "Durability": "Outputs",
        "--rrd": "Viewer (rerun)", "--spawn": "Viewer (rerun)", "Rerun": "Viewer (rerun)",
        "Distributed": "Scale (Ray workers, shards)",
    }  # fmt: skip
    order = ("Input", "Input: ROS bags and MCAP", "Network", "Network: ONNX files", "Network: saved predictions",
             "Trust", "Fusion", "Outputs", "Viewer (rerun)", "Scale (Ray workers, shards)")  # fmt: skip


@build_app.command(cls=_BuildCommand)
def build(
    sequences: Annotated[
        list[str] | None,
        typer.Argument(
            metavar="SEQUENCE",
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
    alpha_map: Annotated[
        str | None,
        typer.Option(
            help="on | off | map-only | eyes: map-aware trust — discount what contradicts a "
            "confident, well-observed map and weigh each frame by its appearance distrust against "
            "the recording's own; map-only: the map alone; eyes: the same as on (default off).",
            rich_help_panel="Perception",
        ),
    ] = None,
    alpha_scales: Annotated[
        str | None,
        typer.Option(
            help="full | eyes: with eyes, frames that look like the recording's normal take the "
            "largest alpha of the image at 1, 1/2 and 1/4 of its size, other frames the alpha at "
            "its own size (default full).",
            rich_help_panel="Perception",
        ),
    ] = None,
    overlap: Annotated[
        str | None,
        typer.Option(
            help="on | off: load and perceive the next frame on a worker thread while this one "
            "is fused (default on; the map is the same either way).",
            rich_help_panel="Perception",
        ),
    ] = None,
    perception_grid: Annotated[
        str | None,
        typer.Option(
            help="network | image: per-class work on the grid the network scores on (TFLite "
            "models; each pixel takes its nearest cell; default) or at the image's resolution.",
            rich_help_panel="Perception",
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
            help="auto | evmap | espnet | onnx | tflite | ade20k | mosaic | autoseg | ade20k-150 "
            "(auto: the default ADE20K preset for real camera recordings when its model is found, "
            "else the shipped room/street nets; onnx and tflite: --checkpoint NET --classes names.txt; "
            "the presets' files: map-models list).",
            rich_help_panel="Perception",
        ),
    ] = None,
    evidence_calibration: Annotated[
        str | None,
        typer.Option(
            help="Fitted evidence rule (map-train --mode evidence_calibrate JSON) for the logits; "
            "default: the one shipped for the segmenter (ade20k); 'none': the plain rule.",
            rich_help_panel="Perception",
        ),
    ] = None,
    tflite_scores: Annotated[
        str | None,
        typer.Option(
            help="tflite: name of the class-score tensor (default: the ArgMax input, or the 4-D output).",
            rich_help_panel="Perception",
        ),
    ] = None,
    geometry: Annotated[
        str | None,
        typer.Option(
            help="off | on: the depth's geometry (floor, ceiling, vertical structure, objects) as a "
            "second source of evidence, combined with the network's by Dempster's rule.",
            rich_help_panel="Perception",
        ),
    ] = None,
    lidar_sensor: Annotated[
        str | None,
        typer.Option(
            help="auto | hdl-64e | os1-64 | vlp-32c | vlp-16: the LiDAR whose geometry projects the "
            "scans (auto: read off each scan); a scan of another sensor than the network's is trusted less.",
            rich_help_panel="Perception",
        ),
    ] = None,
    input_fit: Annotated[
        str | None,
        typer.Option(
            help="auto | stretch | pad: how a frame meets a LiteRT network's square input — "
            "resized whatever its aspect, or resized and padded, its aspect kept (auto: pad for "
            "the presets, stretch for tflite files).",
            rich_help_panel="Perception",
        ),
    ] = None,
    models: Annotated[
        Path | None,
        typer.Option(
            help="Pretrained models folder of the presets (default: $EVMAP_MODELS, the model cache "
            "of map-models fetch, then ../shared/models beside the checkout).",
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
    from ..config import load_config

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
        "perception": {"discount": discount, "grid": perception_grid, "overlap": overlap, "alpha_map": alpha_map, "alpha_scales": alpha_scales, "checkpoint": str(checkpoint) if checkpoint else None, "segmenter": segmenter,
                       "alpha_checkpoint": str(alpha_checkpoint) if alpha_checkpoint else None,
                       "alpha_temporal": alpha_temporal,
                       "alpha_gru_checkpoint": str(alpha_gru_checkpoint) if alpha_gru_checkpoint else None,
                       "temperature": temperature, "device": device, "backend": backend,
                       "tflite_scores": tflite_scores, "input_fit": input_fit, "lidar_sensor": lidar_sensor, "geometry": geometry, "evidence_calibration": evidence_calibration, "models": str(models) if models else None,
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
        from ..config import dump_config as dump

        typer.echo(dump(cfg), nl=False)
        raise typer.Exit()
    if not cfg.data.sequence:
        _fail("map-build", "missing SEQUENCE (a folder, a synthetic://… URI, or 'demo')")

    from ..pipeline import MapBuildPipeline

    progress = _Progress(not quiet)
    if workers is not None:
        from ..distributed import DistributedOptions, build_distributed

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
