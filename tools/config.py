"""Typed run configuration: dataclass sections, an optional partial YAML file, CLI overrides.

Precedence: CLI options > YAML file > defaults. ``map-build --dump-config`` prints the defaults;
every run writes the resolved config next to its outputs.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

#: The checkpoint shipped with evmap (trained by map-train on synthetic://room, see docs/guide/networks.md).
DEFAULT_CHECKPOINT = Path(__file__).resolve().parent / "data" / "room_rgb_cnn.pt"
#: The LiDAR checkpoint shipped with evmap (range-image FastFCN + α-Net, 10 SemanticKITTI classes,
#: trained on synthetic://drive-lidar with LiDAR corruptions, then two self-training rounds on the
#: real KITTI scans; see docs/guide/lidar.md), used for scans.
DEFAULT_RANGE_CHECKPOINT = Path(__file__).resolve().parent / "data" / "drive_range_cnn.pt"
DEFAULT_ALPHA_GRU = Path(__file__).resolve().parent / "data" / "room_alpha_gru.pt"
#: The α-Net used on scans when no ``alpha_checkpoint`` is given (with the shipped range
#: checkpoint or any other range segmenter): a range-image ``context`` α-Net trained label-free
#: with the ``mask`` target on real KITTI scans (see docs/results.md).
DEFAULT_ALPHA_RANGE = Path(__file__).resolve().parent / "data" / "alpha_range_mask.pt"
#: ``--alpha-map``: map-aware trust off; ``on`` (the map, asking the eyes too); ``map-only`` (the
#: map alone: ``on`` before this release); ``eyes`` (the same as ``on``: its name in the release
#: that introduced it). See docs/guide/trust.md.
ALPHA_MAP = ("on", "off", "map-only", "eyes")
#: ``--alpha-scales``: every frame at its own size, or the eyes choose (docs/guide/trust.md).
ALPHA_SCALES = ("full", "eyes")
#: ``--alpha-reference``: the recording's own normal or the α as trained (docs/guide/trust.md).
ALPHA_REFERENCE = ("auto", "recording", "fixed")
ALPHA_STATISTICS = Path(__file__).resolve().parent / "data" / "alpha_statistics_kitchen.json"
"""The training camera's statistics of the shipped image α-Nets (7-Scenes kitchen frames 0–99,
every 5th; ``python -m evmap.perception.alpha_reference``), for ``--alpha-reference recording``."""

EYES_MARGIN = 0.05
"""``--alpha-map on``: appearance distrust above the recording's own (the 25th percentile of its
last 20 frames', ``MapTrust.eyes_quantile``) that starts to cost a frame its weight (chosen on
7-Scenes kitchen frames 50–99; docs/guide/trust.md)."""
#: The ``confidence`` evidence rule fitted label-free per softmax segmenter (map-train --mode
#: evidence_calibrate on 7-Scenes kitchen frames 0–99, each preset with its own input fit; see
#: docs/guide/networks.md), used unless ``evidence`` or ``evidence_calibration`` is given.
DEFAULT_EVIDENCE: dict[str, Path] = {
    name: Path(__file__).resolve().parent / "data" / f"evidence_{name}.json"
    for name in ("ade20k", "mosaic", "autoseg", "ade20k-150", "espnetv2-voc", "mininet3d")
}
#: The map calibration shipped per segmenter (``map-train --mode map_calibrate`` on the shared
#: labelled Replica frames 400–590 only; docs/results.md), used by ``map_calibration auto``.
DEFAULT_MAP_CALIBRATION: dict[str, Path] = {
    name: Path(__file__).resolve().parent / "data" / f"map_calibration_{name}.json"
    for name in ("mosaic", "ade20k", "autoseg", "ade20k-150", "espnetv2-voc", "mininet3d")
}
#: The set map of a preset whose classes are coarser than the ADE20K presets' 32, used when it is a
#: later network of an ensemble (``mosaic+espnetv2-voc``) in their classes (module doc of
#: :mod:`evmap.perception.sources`); ``--source-sets NAME=FILE`` overrides it.
DEFAULT_SET_MAPS: dict[str, Path] = {"espnetv2-voc": Path(__file__).resolve().parent / "data" / "sets_voc_ade20k.txt"}
#: The α-Net used per segmenter when no ``alpha_checkpoint`` is given (for evmap: only with the
#: shipped checkpoint; segmenters not named take evmap's). RGB-only nets trained label-free with
#: the ``mask`` target on real 7-Scenes frames (they do not look at the segmenter), each with an
#: operating point per segmenter: the lowest clean-frame trust (0.92, 0.95 or 0.97) whose clean
#: map still agrees with the undiscounted one on ≥ 99.5 % of the voxels of the training frames (see
#: docs/guide/networks.md). The room net takes the grey-level ``alpha_rgb_mask.pt``. ADE20K and
#: ESPNet take the per-pixel larger α of their grey-level net and ``alpha_rgb_dir.pt``, which also
#: reads colour noise and the gradient energy per direction (motion blur) and was trained with
#: dead-leaves images (see docs/guide/trust.md, *Colour and direction*).
DEFAULT_ALPHA: dict[str, Path] = {
    "evmap": Path(__file__).resolve().parent / "data" / "alpha_rgb_mask.pt",
    "ade20k": Path(__file__).resolve().parent / "data" / "alpha_rgb_max_dir.pt",
    # the other LiteRT presets read the same ADE20K frames: the α-Net reads only the image
    "mosaic": Path(__file__).resolve().parent / "data" / "alpha_rgb_max_dir.pt",
    "autoseg": Path(__file__).resolve().parent / "data" / "alpha_rgb_max_dir.pt",
    "ade20k-150": Path(__file__).resolve().parent / "data" / "alpha_rgb_max_dir.pt",
    "espnet": Path(__file__).resolve().parent / "data" / "alpha_rgb_max_dir_espnet.pt",
}


#: ``auto`` (map-build's default segmenter) picks one of :func:`segmenter_names` per run (see
#: :func:`evmap.tools.perception_loader.resolve_segmenter`).
AUTO = "auto"


def segmenter_names() -> tuple[str, ...]:
    """The values ``perception.segmenter`` takes besides ``auto``."""
    from evmap.perception.presets import PRESETS

    return ("evmap", "espnet", "onnx", "tflite", *PRESETS, "mininet3d", "predictions")


class ConfigError(ValueError):
    """A config file or option is invalid (one line, naming the key)."""


def setting(default: Any = None, *, help: str, panel: str, short: str | None = None,
            aliases: tuple[str, ...] = (), factory: Any = None) -> Any:
    """A config field that is also a ``map-build`` option (flag ``--key-with-dashes``).

    Args:
        default: the value when neither the YAML file nor the command line sets it.
        help: what it does, as ``map-build --help`` prints it.
        panel: the ``--help`` group it is listed in.
        short: a second flag besides ``--key`` (``-n``; ``--out``, which every command takes).
        aliases: earlier spellings, hidden, accepted for one release with a deprecation note.
        factory: a ``default_factory`` instead of ``default`` (lists).
    """
    meta = {"help": help, "panel": panel, "short": short, "aliases": tuple(aliases)}
    if factory is not None:
        return field(default_factory=factory, metadata=meta)
    return field(default=default, metadata=meta)


_IN, _BAGS = "Input", "Input: ROS bags and MCAP"
_NET, _ONNX, _PRED = "Network", "Network: ONNX files", "Network: saved predictions"
_TRUST, _FUSION, _OUT = "Trust", "Fusion", "Outputs"
_VIEW, _SCALE = "Viewer (rerun)", "Scale (Ray workers, shards)"
_MESH = "Mesh"


@dataclass
class DataConfig:
    """Where frames come from."""

    sequence: str = setting(
        "synthetic://room", panel=_IN,
        help="Sequence folder, bag, synthetic://… URI, or 'demo' (the embedded default); the "
        "command's SEQUENCE argument.")
    format: str | None = setting(panel=_IN, help="Reader name (default: guessed from the path).")
    max_frames: int | None = setting(panel=_IN, short="-n", help="Use at most N frames (default: all).")
    stride: int = setting(1, panel=_IN, short="-j", help="Use every N-th frame.")
    frames: str | None = setting(
        panel=_IN, help="START:STOP positions of the frames to use in the sequence (default: all; "
        "then --stride and --max-frames).")
    poses: str = setting(
        "auto", panel=_IN,
        help="auto | sequence | kiss-icp | FILE (KITTI format): auto = the sequence's own, or "
        "KISS-ICP odometry for LiDAR scans without any (written to OUT/poses.txt).")
    rgb_topic: str | None = setting(panel=_BAGS, help="Bags: colour image topic (default: the only one).")
    depth_topic: str | None = setting(panel=_BAGS, help="Bags: depth image topic.")
    camera_info_topic: str | None = setting(panel=_BAGS, help="Bags: CameraInfo topic.")
    pointcloud_topic: str | None = setting(panel=_BAGS, help="Bags: PointCloud2 topic.")
    pose_topic: str | None = setting(
        panel=_BAGS, help="Bags: Odometry / PoseStamped topic (default: the only one, else /tf).")
    world_frame: str | None = setting(panel=_BAGS, help="Bags: tf frame of the map (default: the tf root).")
    sensor_frame: str | None = setting(
        panel=_BAGS, help="Bags: tf frame of the sensor (default: the messages' frame_id).")
    sync_tolerance_s: float = setting(
        0.02, panel=_BAGS, aliases=("--sync-tolerance",),
        help="Bags: time association tolerance of depth and poses to a frame, seconds.")
    corruptions: list[str] = setting(
        panel=_IN, factory=list, aliases=("--corrupt",),
        help="Comma-separated corruptions applied on the fly (datasets/corruptions.py; default none).")
    corruption_probability: float = setting(0.5, panel=_IN, help="Probability that a frame is corrupted.")
    corruption_region: str = setting(
        "patches", panel=_IN, help="patches | full: where a corruption is applied in a frame.")
    corruption_seed: int = setting(0, panel=_IN, help="Seed of the corruptions' draws.")


@dataclass
class PerceptionConfig:
    """Segmenter, α-Net and discounting."""

    segmenter: str = setting(
        "auto", panel=_NET,
        help="auto | evmap | espnet | onnx | tflite | ade20k | mosaic | autoseg | ade20k-150 | espnetv2-voc | "
        "mininet3d | predictions, or presets joined by + (mosaic+ade20k: an ensemble). auto: the MOSAIC preset for real camera recordings and "
        "3D-MiniNet for real LiDAR scans when their models are found, else the shipped room / "
        "street nets (resolved and saved in the run's config); onnx and tflite: --checkpoint NET "
        "--classes names.txt; the presets' files: map-models list.")
    combination: str = setting(
        "dempster", panel=_NET,
        help="dempster | cumulative: how the networks of an ensemble (--segmenter mosaic+ade20k) "
        "combine their evidence (perception/sources.py); a pixel where they conflict is trusted "
        "less by --source-conflict-weight.")
    source_sets: list[str] = setting(
        panel=_NET, factory=list,
        help="An ensemble: NAME=FILE, comma-separated: network NAME's classes as sets of the first "
        "network's (a set map, perception/sources.py); default: the shipped map for espnetv2-voc "
        "in the ADE20K presets' classes, and by name for the others.")
    source_reliability: list[str] = setting(
        panel=_TRUST, factory=list,
        help="An ensemble: NAME=R, comma-separated: network NAME's reliability R in [0, 1] "
        "(Shafer's discount of its masses before they combine: it commits at most R; default 1).")
    source_conflict_weight: float = setting(
        1.0, panel=_TRUST,
        help="An ensemble: a pixel's trust times 1 - W x the networks' conflict there (0: off).")
    evidence_calibration: str | None = setting(
        panel=_NET,
        help="Fitted evidence rule (map-train --mode evidence_calibrate JSON) for the logits; "
        "default: the one shipped for the segmenter; 'none': the plain rule.")
    tflite_scores: str | None = setting(
        panel=_NET,
        help="tflite: name of the class-score tensor (default: the ArgMax input, or the 4-D output).")
    geometry: str = setting(
        "auto", panel=_NET,
        help="auto | on | off: the depth's geometry (floor level, ceiling level, vertical "
        "structure, objects; perception/geometry_source.py) as a second source of evidence on "
        "sets of classes, combined with the network's by Dempster's rule before discounting "
        "(camera frames with depth). auto: on for real camera recordings labelled by the ADE20K "
        "presets (it won the Replica benchmark), off otherwise (resolved and saved in the run's "
        "config).")
    geometry_mass: float = setting(0.5, panel=_NET, help="--geometry on: the geometry source's mass on its set of classes.")
    geometry_levels: list[float] | None = setting(
        panel=_NET,
        help="--geometry on: the recording references of the geometry source, 'UP_X,UP_Y,UP_Z,FLOOR_M,CEILING_M' "
        "(the world's up direction and the floor and ceiling heights along it); default: read off "
        "the whole recording before fusing (resolved and saved in the run's config and map).")
    references: str | None = setting(
        panel=_NET,
        help="A map.npz, config.yaml or references JSON of another run: use its recording "
        "references (the geometry source's levels, the alpha reference; a config.yaml holds the "
        "levels only) instead of reading them off this recording, "
        "so that parts of one recording mapped apart merge into the map of the whole.")
    lidar_sensor: str = setting(
        "auto", panel=_NET,
        help="auto | hdl-64e | os1-64 | vlp-32c | vlp-16: with mininet3d, the LiDAR whose "
        "geometry projects each scan (auto: read off each scan; the network's own, HDL-64E, when "
        "the scan fits it); a scan of another sensor than the network's is trusted less.")
    sensor_mismatch_alpha: float = setting(
        0.5, panel=_TRUST,
        help="Factor on the trust of every point of a scan whose sensor differs from the network's.")
    input_fit: str = setting(
        "auto", panel=_NET,
        help="auto | stretch | pad: how a frame meets a LiteRT network's fixed input — resized "
        "whatever its aspect, or resized by one factor and padded, its aspect kept (auto: pad for "
        "the presets, stretch for tflite files).")
    models: str | None = setting(
        panel=_NET,
        help="Pretrained models folder of the presets (default: $EVMAP_MODELS, the model cache "
        "of map-models fetch, then ../shared/models beside the checkout).")
    checkpoint: str | None = setting(
        panel=_NET,
        help="Segmenter (+ alpha-net) checkpoint (default: the shipped room model for camera "
        "frames, the street range model for LiDAR scans; required for espnet (the .pth), onnx "
        "and tflite).")
    backend: str = setting(
        "auto", panel=_NET,
        help="auto | torch | onnx: runtime of torch networks on CPU (auto: onnxruntime for "
        "ESPNet and the alpha-nets, torch for FastFCN; see map-bench).")
    classes: str | None = setting(
        panel=_NET,
        help="Class names, one per line (onnx networks without metadata, predictions; default: "
        "the model's metadata, or classes.txt in the predictions folder).")
    evidence: str | None = setting(
        panel=_NET,
        help="exp | softplus: logits to evidence (onnx, espnet, predictions; default: the "
        "model's metadata, else exp).")
    onnx_layout: str | None = setting(panel=_ONNX, help="nchw | nhwc (default: metadata, else nchw).")
    onnx_color: str | None = setting(panel=_ONNX, help="rgb | bgr (default: metadata, else rgb).")
    onnx_scale: float | None = setting(
        panel=_ONNX, help="The net sees (scale*x - mean)/std, x in [0, 1] (default: metadata, else 1).")
    onnx_mean: list[float] | None = setting(
        panel=_ONNX, help="Comma-separated channel means (default: metadata, else ImageNet's).")
    onnx_std: list[float] | None = setting(
        panel=_ONNX, help="Comma-separated channel stds (default: metadata, else ImageNet's).")
    onnx_output: str | None = setting(
        panel=_ONNX, help="logits | probabilities (default: metadata, else logits).")
    predictions: str | None = setting(
        panel=_PRED,
        help="Folder of precomputed per-frame predictions (.npy/.npz/.png) used instead of a network.")
    prediction_kind: str = setting(
        "auto", panel=_PRED,
        help="auto | evidence | logits | probabilities | labels: what .npy float arrays hold.")
    label_confidence: float = setting(
        0.9, panel=_PRED, help="Expected probability of a predicted label (label images, integer arrays).")
    save_predictions: str | None = setting(
        panel=_PRED, help="Write each frame's evidence and alpha here (a --predictions folder for a later run).")
    alpha_checkpoint: str | None = setting(
        panel=_TRUST,
        help="Take the alpha-net from this alpha or evmap checkpoint (default: the one shipped "
        "for the segmenter; for an evmap checkpoint other than the shipped one: its own).")
    alpha_map: str = setting(
        "off", panel=_TRUST,
        help="on | off | map-only | eyes: map-aware trust (perception/map_trust.py) — discount "
        "what contradicts a confident, well-observed map and, with on, weigh each frame by its "
        "appearance distrust against the recording's own (margin EYES_MARGIN); map-only: the map "
        "alone; eyes: the same as on.")
    alpha_scales: str = setting(
        "full", panel=_TRUST,
        help="full | eyes: with eyes, camera frames that look like the recording's normal "
        "(distrust within EYES_MARGIN of the 25th percentile of the last 20 frames') take the "
        "largest alpha of the image at 1, 1/2 and 1/4 of its size; other frames, and the first 20, "
        "the alpha at its own size (perception/scale_choice.py; image-only torch alpha-nets).")
    alpha_reference: str = setting(
        "auto", panel=_TRUST,
        help="auto | recording | fixed: recording: the image alpha-net reads this camera's texture "
        "statistics as the training camera's, matched to the recording's own normal (read off "
        "frames sampled over it; a burst, shorter than half its 301-frame window, is left out; "
        "perception/alpha_reference.py); fixed: as trained. auto: recording for real camera "
        "recordings with a shipped image alpha-net, fixed for LiDAR, rendered sequences and others "
        "(resolved in config.yaml).")
    alpha_working_scale: int = setting(
        0, panel=_TRUST,
        help="Run the alpha-net on camera frames shrunk (area averaging) until their shorter side is "
        "this many pixels, its alpha resized back: 240 costs a quarter at 640x480. 0: the frame's own size, as the "
        "shipped alpha-nets were trained and measured (a smaller scale finds fewer corrupted "
        "pixels; docs/results.md, Tried and not shipped).")
    auditor: str = setting(
        "off", panel=_TRUST,
        help="off | flip: a second opinion that does not vote: the network again on the mirrored "
        "image; the share of pixels where the two disagree is kept per voxel (source_conflict) "
        "for the map calibration to read; labels and trust unchanged (one more network run a frame).")
    overlap: str = setting(
        "on", panel=_NET,
        help="on | off: read the next frames on one worker thread and perceive and back-project "
        "the next one on another while this one is fused (the same map either way, bit for bit; "
        "map-bench's pipeline section measures both).")
    grid: str = setting(
        "network", panel=_NET, aliases=("--perception-grid",),
        help="network | image: per-class work on the grid the network scores on (TFLite "
        "models; each pixel takes its nearest cell) or at the image's resolution.")
    discount: str = setting(
        "scale", panel=_TRUST,
        help="none | global | mask | scale | shafer | linear: how trust alpha discounts the "
        "evidence (scale: e -> alpha*e, the paper's eq. 9).")
    temperature: float | None = setting(
        panel=_TRUST,
        help="Calibrates the per-pixel probabilities (e/T; default: the checkpoint's fitted temperature).")
    alpha_temporal: str = setting(
        "none", panel=_TRUST,
        help="none | ema | gru: fuse alpha over consecutive frames, warped by depth and pose (paper 4.9).")
    alpha_ema_decay: float = setting(0.6, panel=_TRUST, help="--alpha-temporal ema: the weight of the past.")
    alpha_gru_checkpoint: str | None = setting(
        panel=_TRUST,
        help="Trained GRU fusion layer of --alpha-temporal gru (default: the shipped one, "
        "trained with the shipped checkpoint).")
    global_alpha: float = setting(0.5, panel=_TRUST, help="--discount global: the one alpha of every pixel.")
    alpha_noisy: float = setting(0.1, panel=_TRUST, help="--discount mask: alpha of the corrupted pixels.")
    alpha_clean: float = setting(0.9, panel=_TRUST, help="--discount mask: alpha of the clean pixels.")
    device: str = setting("auto", panel=_NET, help="auto | cpu | cuda (auto: cuda when available).")


@dataclass
class MappingConfig:
    """The voxel map."""

    voxel_size_m: float = setting(0.05, panel=_FUSION, aliases=("--voxel-size",), help="Voxel edge in metres.")
    fusion: str = setting(
        "dempster", panel=_FUSION,
        help="dempster | cumulative | bayes | vote | recursive (paper 3.5, order-dependent).")
    policy: str = setting(
        "frame_mean", panel=_FUSION,
        help="frame_mean | per_point: one source per frame and voxel (the mean BPA of its "
        "points), or every point a source.")
    min_depth_m: float = setting(0.1, panel=_FUSION, help="Pixels nearer than this are not back-projected (m).")
    max_depth_m: float = setting(8.0, panel=_FUSION, help="Pixels farther than this are not back-projected (m).")
    pixel_stride: int = setting(1, panel=_FUSION, help="Back-project every N-th row and column.")
    max_voxels: int | None = setting(
        panel=_FUSION, help="Stop integrating (keeping the map) once it holds this many voxels.")
    map_calibration: str = setting(
        "auto", panel=_FUSION,
        help="auto | off | FILE: the map calibration that decodes each voxel's confidence (the "
        "probability that its label is right; map-train --mode map_calibrate). auto = the one "
        "shipped for the segmenter when it was fitted with this run's fusion rule and policy; off "
        "(or none found): uncalibrated, confidence = mean alpha x (1 - conflict) x belief.")


@dataclass
class RerunConfig:
    """Visual logging."""

    rrd: str | None = setting(panel=_VIEW, help="Save a rerun recording to this file (headless).")
    spawn: bool = setting(False, panel=_VIEW, help="Open a live rerun viewer.")
    map_every: int = setting(10, panel=_VIEW, help="Log the fused map (class layer) every N frames; every layer at the end.")
    image_every: int = setting(
        1, panel=_VIEW, aliases=("--rerun-every",),
        help="Log the per-frame images every N-th frame (lighter recordings).")
    log_depth: bool = setting(
        False, panel=_VIEW, aliases=("--rerun-depth",),
        help="Also log the depth images (rerun then shows them as a point cloud too).")
    mesh_every: int = setting(
        20, panel=_VIEW, help="--mesh: log the semantic mesh every N frames (and at the end).")
    map_points: str = setting(
        "auto", panel=_VIEW,
        help="Log the map's voxels as points: auto (unless the mesh is logged), on, off.")


@dataclass
class MeshConfig:
    """The TSDF beside the evidential map and its semantic mesh (``mesh.ply``; RGB-D input)."""

    mesh: bool = setting(
        False, panel=_MESH,
        help="Also integrate a TSDF from the depth and write mesh.ply: the surface, each vertex carrying "
        "its voxel's class, belief, ignorance and conflict.")
    mesh_voxel_size_m: float = setting(
        0.02, panel=_MESH, help="TSDF voxel edge in metres (finer than the map's: a 5 cm mesh is too coarse).")
    mesh_truncation_m: float = setting(
        0.08, panel=_MESH, help="TSDF truncation in metres (at least one TSDF voxel).")
    mesh_min_weight: float = setting(
        1.0, panel=_MESH, help="Marching cubes over the voxels integrated at least this many times.")
    mesh_colors: str = setting(
        "class", panel=_MESH, help="mesh.ply colours: class (the vertex's label) | image (the mean pixel colour).")
    mesh_with_probs: bool = setting(False, panel=_MESH, help="Write every class probability into mesh.ply.")


@dataclass
class OutputConfig:
    """Run outputs."""

    out_dir: str = setting("runs/latest", panel=_OUT, short="--out", help="Output folder.")
    ply_with_probs: bool = setting(False, panel=_OUT, help="Write every class probability into map.ply.")
    checkpoint_every: int = setting(0, panel=_OUT, help="Checkpoint map + cursor every N frames (0 = never).")
    resume: bool = setting(False, panel=_OUT, help="Continue from the output folder's checkpoint.")
    skip_bad_frames: bool = setting(False, panel=_OUT, help="Warn and skip unreadable frames.")
    quiet: bool = setting(False, panel="Options", short="-q", help="No progress bar.")


@dataclass
class DistributedConfig:
    """Ray workers and shards (``map-build --workers``)."""

    workers: int | None = setting(
        panel=_SCALE,
        help="Perceive and fuse chunks of frames on N Ray workers and merge the sub-maps exactly "
        "(default: one process).")
    ray_address: str | None = setting(panel=_SCALE, help="Ray cluster to join (default: a local one).")
    chunk_frames: int | None = setting(panel=_SCALE, help="Frames per chunk (default frames / (4 x workers)).")
    warmup_frames: int = setting(
        5, panel=_SCALE, help="Temporal alpha: frames perceived before each chunk, not fused.")
    threads_per_worker: int | None = setting(
        panel=_SCALE, help="torch threads of each worker (default: the machine's cores shared out).")
    shards: int = setting(
        0, panel=_SCALE,
        help="Hold the map in S shard actors owning spatial tiles; write a tiled map (OUT/tiles).")
    tile_size_m: float = setting(
        5.0, panel=_SCALE, aliases=("--tile-size",), help="--shards: tile edge in metres.")
    max_voxels_per_shard: int = setting(
        5_000_000, panel=_SCALE,
        help="--shards: voxels a shard keeps in memory before spilling tiles to disk.")


@dataclass
class BuildConfig:
    """Everything ``map-build`` depends on."""

    data: DataConfig = field(default_factory=DataConfig)
    perception: PerceptionConfig = field(default_factory=PerceptionConfig)
    mapping: MappingConfig = field(default_factory=MappingConfig)
    rerun: RerunConfig = field(default_factory=RerunConfig)
    mesh: MeshConfig = field(default_factory=MeshConfig)
    output: OutputConfig = field(default_factory=OutputConfig)
    distributed: DistributedConfig = field(default_factory=DistributedConfig)


def to_dict(cfg: Any) -> dict:
    """A config as plain nested dicts."""
    return dataclasses.asdict(cfg)


def _merge(obj: Any, values: dict, where: str) -> Any:
    if not isinstance(values, dict):
        raise ConfigError(f"{where}: expected a mapping, got {type(values).__name__}")
    known = {f.name: f for f in dataclasses.fields(obj)}
    changes = {}
    for key, value in values.items():
        if key not in known:
            raise ConfigError(f"{where}: unknown key {key!r} (known: {', '.join(known)})")
        current = getattr(obj, key)
        if dataclasses.is_dataclass(current):
            changes[key] = _merge(current, value or {}, f"{where}.{key}")
        else:
            changes[key] = _coerce(value, current, f"{where}.{key}")
    return dataclasses.replace(obj, **changes)


def _coerce(value: Any, current: Any, where: str) -> Any:
    if value is None or current is None:
        return value
    if isinstance(current, bool):
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true/false, got {value!r}")
        return value
    if isinstance(current, (int, float)) and not isinstance(current, bool):
        try:
            return (
                type(current)(value)
                if not (isinstance(current, int) and isinstance(value, float))
                else value
            )
        except (TypeError, ValueError):
            raise ConfigError(f"{where}: expected a number, got {value!r}") from None
    if isinstance(current, list) and not isinstance(value, list):
        raise ConfigError(f"{where}: expected a list, got {value!r}")
    if isinstance(current, str) and isinstance(value, bool):
        return "on" if value else "off"  # YAML 1.1 reads an unquoted on / off as a boolean
    if isinstance(current, str) and not isinstance(value, str):
        raise ConfigError(f"{where}: expected a string, got {value!r}")
    return value


def load_config(path: str | Path | None = None, overrides: dict | None = None) -> BuildConfig:
    """Defaults, then the YAML file (partial), then ``overrides`` (nested dict; None values skipped)."""
    cfg = BuildConfig()
    if path is not None:
        p = Path(path)
        if not p.is_file():
            raise ConfigError(f"{p}: config file not found")
        try:
            data = yaml.safe_load(p.read_text()) or {}
        except yaml.YAMLError as exc:
            raise ConfigError(f"{p}: invalid YAML ({str(exc).splitlines()[0]})") from None
        cfg = _merge(cfg, data, str(p))
    if overrides:
        clean = {s: {k: v for k, v in sec.items() if v is not None} for s, sec in overrides.items()}
        cfg = _merge(cfg, clean, "option")
    validate(cfg)
    return cfg


def validate(cfg: BuildConfig) -> None:
    """Check values and ranges (``ConfigError``)."""
    from evmap.mapping.fusion import FUSION_RULES
    from evmap.mapping.voxel_map import POLICIES
    from evmap.perception.perceiver import DISCOUNTS, GRIDS

    m, p, d = cfg.mapping, cfg.perception, cfg.distributed
    segmenters = (AUTO, *segmenter_names())
    checks = [
        (m.voxel_size_m > 0, "mapping.voxel_size_m must be > 0"),
        (m.fusion in FUSION_RULES, f"mapping.fusion must be one of {FUSION_RULES}"),
        (m.policy in POLICIES, f"mapping.policy must be one of {POLICIES}"),
        (0 <= m.min_depth_m < m.max_depth_m, "mapping.min_depth_m must be >= 0 and < max_depth_m"),
        (m.pixel_stride >= 1, "mapping.pixel_stride must be >= 1"),
        (m.max_voxels is None or m.max_voxels > 0, "mapping.max_voxels must be > 0"),
        (p.discount in DISCOUNTS, f"perception.discount must be one of {DISCOUNTS}"),
        (p.grid in GRIDS, f"perception.grid must be one of {', '.join(GRIDS)}"),
        (p.overlap in ("on", "off"), "perception.overlap must be on or off"),
        (p.alpha_map in ALPHA_MAP, f"perception.alpha_map must be one of {', '.join(ALPHA_MAP)}"),
        (p.alpha_reference in ALPHA_REFERENCE,
         f"perception.alpha_reference must be one of {', '.join(ALPHA_REFERENCE)}"),
        (
            p.alpha_working_scale == 0 or p.alpha_working_scale >= 16,
            "perception.alpha_working_scale must be 0 (off) or at least 16 rows",
        ),
        (
            p.alpha_scales in ALPHA_SCALES,
            f"perception.alpha_scales must be one of {', '.join(ALPHA_SCALES)}",
        ),
        (
            p.segmenter in segmenters or is_ensemble(p.segmenter),
            f"perception.segmenter must be one of {', '.join(segmenters)}, or presets joined by +",
        ),
        (p.combination in ("dempster", "cumulative"), "perception.combination must be dempster or cumulative"),
        (0.0 <= p.source_conflict_weight <= 1.0, "perception.source_conflict_weight must lie in [0, 1]"),
        (p.auditor in ("off", "flip"), "perception.auditor must be off or flip"),
        (
            p.segmenter != "tflite" or bool(p.checkpoint),
            "perception.segmenter tflite needs --checkpoint (the .tflite file)",
        ),
        (p.backend in ("auto", "torch", "onnx"), "perception.backend must be auto, torch or onnx"),
        (p.input_fit in ("auto", "stretch", "pad"), "perception.input_fit must be auto, stretch or pad"),
        (p.lidar_sensor in ("auto", *_sensor_names()), f"perception.lidar_sensor must be auto or one of {', '.join(_sensor_names())}"),
        (0.0 <= p.sensor_mismatch_alpha <= 1.0, "perception.sensor_mismatch_alpha must lie in [0, 1]"),
        (p.geometry in ("auto", "off", "on"), "perception.geometry must be auto, off or on"),
        (0.0 < p.geometry_mass < 1.0, "perception.geometry_mass must lie in (0, 1)"),
        (p.geometry_levels is None or geometry_levels_ok(p.geometry_levels),
         "perception.geometry_levels must be 5 finite numbers UP_X,UP_Y,UP_Z,FLOOR_M,CEILING_M with a "
         "non-zero up and the floor below the ceiling"),
        (
            p.segmenter != "onnx" or bool(p.checkpoint),
            "perception.segmenter onnx needs --checkpoint (the .onnx file)",
        ),
        (
            p.segmenter != "predictions" or bool(p.predictions),
            "perception.segmenter predictions needs --predictions DIR",
        ),
        (p.evidence in (None, "exp", "softplus"), "perception.evidence must be exp or softplus"),
        (
            p.prediction_kind in ("auto", "evidence", "logits", "probabilities", "labels"),
            "perception.prediction_kind must be auto, evidence, logits, probabilities or labels",
        ),
        (0 < p.label_confidence < 1, "perception.label_confidence must lie in (0, 1)"),
        (
            p.alpha_temporal in ("none", "ema", "gru"),
            "perception.alpha_temporal must be none, ema or gru",
        ),
        (0 <= p.alpha_ema_decay < 1, "perception.alpha_ema_decay must lie in [0, 1)"),
        (
            p.segmenter != "espnet" or bool(p.checkpoint),
            "perception.segmenter espnet needs --checkpoint (the .pth weights)",
        ),
        (p.temperature is None or p.temperature > 0, "perception.temperature must be > 0"),
        (
            0 <= p.global_alpha <= 1 and 0 <= p.alpha_noisy <= 1 and 0 <= p.alpha_clean <= 1,
            "alpha values must lie in [0, 1]",
        ),
        (
            p.device in ("auto", "cpu", "cuda") or p.device.startswith("cuda:"),
            "perception.device must be auto, cpu or cuda",
        ),
        (cfg.data.stride >= 1, "data.stride must be >= 1"),
        (cfg.data.max_frames is None or cfg.data.max_frames >= 1, "data.max_frames must be >= 1"),
        (cfg.rerun.map_every >= 1, "rerun.map_every must be >= 1"),
        (cfg.rerun.image_every >= 1, "rerun.image_every must be >= 1"),
        (cfg.rerun.mesh_every >= 1, "rerun.mesh_every must be >= 1"),
        (cfg.rerun.map_points in ("auto", "on", "off"), "rerun.map_points must be auto, on or off"),
        (cfg.mesh.mesh_colors in ("class", "image"), "mesh.mesh_colors must be class or image"),
        (cfg.mesh.mesh_voxel_size_m > 0, "mesh.mesh_voxel_size_m must be > 0"),
        (
            cfg.mesh.mesh_voxel_size_m <= cfg.mesh.mesh_truncation_m,
            f"mesh.mesh_voxel_size_m ({cfg.mesh.mesh_voxel_size_m:g} m) is larger than mesh.mesh_truncation_m "
            f"({cfg.mesh.mesh_truncation_m:g} m): the truncation must be at least one TSDF voxel",
        ),
        (cfg.mesh.mesh_min_weight > 0, "mesh.mesh_min_weight must be > 0"),
        (cfg.output.checkpoint_every >= 0, "output.checkpoint_every must be >= 0"),
        (d.workers is None or d.workers >= 1, "distributed.workers must be >= 1"),
        (d.chunk_frames is None or d.chunk_frames >= 1, "distributed.chunk_frames must be >= 1"),
        (d.warmup_frames >= 0, "distributed.warmup_frames must be >= 0"),
        (d.threads_per_worker is None or d.threads_per_worker >= 1, "distributed.threads_per_worker must be >= 1"),
        (d.shards >= 0, "distributed.shards must be >= 0"),
        (d.tile_size_m > 0, "distributed.tile_size_m must be > 0"),
        (d.max_voxels_per_shard >= 1, "distributed.max_voxels_per_shard must be >= 1"),
    ]
    for ok, msg in checks:
        if not ok:
            raise ConfigError(msg)


def is_ensemble(segmenter: str) -> bool:
    """``a+b…``: two or more different presets (:mod:`evmap.perception.presets`)."""
    from evmap.perception.presets import PRESETS

    parts = segmenter.split("+")
    return len(parts) >= 2 and len(set(parts)) == len(parts) and all(n in PRESETS for n in parts)


def _sensor_names() -> tuple[str, ...]:
    from evmap.datasets.lidar_presets import SENSORS

    return tuple(SENSORS)


def resolve_device(device: str) -> str:
    """``auto`` → ``cuda`` when torch sees a GPU, else ``cpu``."""
    if device != "auto":
        return device
    import torch

    return "cuda" if torch.cuda.is_available() else "cpu"


def alpha_statistics_for(alpha_source: str | Path) -> Path | None:
    """The training camera's statistics file of an α checkpoint: ``ALPHA.statistics.json``
    beside it, else :data:`ALPHA_STATISTICS` for the shipped α-Nets; None when it has none."""
    source = Path(str(alpha_source))
    beside = source.with_suffix(".statistics.json")
    if beside.is_file():
        return beside
    return ALPHA_STATISTICS if source.resolve().parent == ALPHA_STATISTICS.parent else None


def geometry_levels_ok(values) -> bool:
    """``values`` are geometry levels: 5 finite numbers, a non-zero up, floor below ceiling."""
    import math

    v = list(values)
    if len(v) != 5 or not all(isinstance(x, (int, float)) and math.isfinite(x) for x in v):
        return False
    return math.hypot(*v[:3]) > 0 and v[3] < v[4]


def dump_config(cfg: BuildConfig) -> str:
    """YAML text of a config."""
    return yaml.safe_dump(to_dict(cfg), sort_keys=False)
