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
EYES_MARGIN = 0.05
"""``--alpha-map on``: appearance distrust above the recording's own (the 25th percentile of its
last 20 frames', ``MapTrust.eyes_quantile``) that starts to cost a frame its weight (chosen on
7-Scenes kitchen frames 50–99; docs/guide/trust.md)."""
#: The ``confidence`` evidence rule fitted label-free per softmax segmenter (map-train --mode
#: evidence_calibrate on 7-Scenes kitchen frames 0–99, each preset with its own input fit; see
#: docs/guide/networks.md), used unless ``evidence`` or ``evidence_calibration`` is given.
DEFAULT_EVIDENCE: dict[str, Path] = {
    name: Path(__file__).resolve().parent / "data" / f"evidence_{name}.json"
    for name in ("ade20k", "mosaic", "autoseg", "ade20k-150", "mininet3d")
}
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


class ConfigError(ValueError):
    """A config file or option is invalid (one line, naming the key)."""


@dataclass
class DataConfig:
    """Where frames come from."""

    sequence: str = "synthetic://room"
    """Sequence folder or ``synthetic://…`` URI."""
    format: str | None = None
    """Reader name (guessed from the path when None)."""
    max_frames: int | None = None
    """Stop after this many frames (None = all)."""
    stride: int = 1
    """Use every ``stride``-th frame."""
    poses: str = "auto"
    """auto | sequence | kiss-icp | a KITTI-format pose file: auto = the sequence's own poses,
    or KISS-ICP odometry for LiDAR scans without any (the poses are written to OUT/poses.txt)."""
    rgb_topic: str | None = None
    """Bags: colour image topic (None = the only one)."""
    depth_topic: str | None = None
    camera_info_topic: str | None = None
    pointcloud_topic: str | None = None
    pose_topic: str | None = None
    """Bags: Odometry / PoseStamped topic (None = the only one, else /tf)."""
    world_frame: str | None = None
    """Bags: tf frame of the map (None = the root of the tf tree)."""
    sensor_frame: str | None = None
    """Bags: tf frame of the sensor (None = the messages' frame_id)."""
    sync_tolerance_s: float = 0.02
    """Bags: time association tolerance of depth and poses to a frame."""
    corruptions: list[str] = field(default_factory=list)
    """Corruptions applied on the fly (empty = none)."""
    corruption_probability: float = 0.5
    corruption_region: str = "patches"
    corruption_seed: int = 0


@dataclass
class PerceptionConfig:
    """Segmenter, α-Net and discounting."""

    segmenter: str = "auto"
    """auto | evmap (a map-train checkpoint) | espnet (pretrained ESPNet weights given as
    checkpoint) | onnx (any segmentation network as an .onnx checkpoint) | tflite (any TFLite
    segmentation network, through LiteRT) | ade20k (the ADE20K DeepLabV3 preset, LiteRT) |
    predictions (set by ``predictions``). auto = ade20k for real camera recordings when its model
    is found, else the shipped evmap nets (resolved and saved in the run's config)."""
    evidence_calibration: str | None = None
    """A fitted evidence rule (map-train --mode evidence_calibrate JSON) for the segmenter's logits;
    None = the one shipped for the segmenter (ade20k), 'none' = the plain evidence rule."""
    tflite_scores: str | None = None
    """tflite: name of the class-score tensor (None = the ArgMax input, or the 4-D output)."""
    geometry: str = "off"
    """off | on: the depth's geometry as a second source of evidence on sets of classes (floor
    level, ceiling level, vertical structure, objects; perception/geometry_source.py), combined
    with the network's by Dempster's rule before discounting. Camera frames with depth only."""
    geometry_mass: float = 0.5
    """The geometry source's mass on its set of classes (``geometry on``)."""
    lidar_sensor: str = "auto"
    """auto | hdl-64e | os1-64 | vlp-32c | vlp-16: with the real LiDAR network (mininet3d), the
    sensor whose geometry projects each scan (auto: the sensor read off each scan; the network's
    own, HDL-64E, when the scan fits it). A scan from another sensor than the network's has its
    trust scaled by ``sensor_mismatch_alpha`` (datasets/lidar_presets.py)."""
    sensor_mismatch_alpha: float = 0.5
    """Factor on α of every point of a scan whose sensor differs from the network's training one."""
    input_fit: str = "auto"
    """auto | stretch | pad: how a frame meets a LiteRT network's fixed input size — resized to
    it whatever its aspect (stretch), or resized by one factor and padded (pad, the frame's
    aspect kept); auto = the preset's own choice (pad for the presets), stretch for tflite."""
    models: str | None = None
    """Folder of pretrained models for the presets (None = $EVMAP_MODELS, ../shared/models)."""
    checkpoint: str | None = None
    """Segmenter (+ α-Net) checkpoint (None = the shipped one: the room model for camera frames,
    the street range model for LiDAR scans; required for espnet and onnx)."""
    backend: str = "auto"
    """auto | torch | onnx: runtime of the torch networks on CPU (auto = onnxruntime for ESPNet
    and the α-Nets, torch for FastFCN; see map-bench)."""
    classes: str | None = None
    """Class-name file (one per line) of an onnx network or of predictions (None = the model's
    metadata, or ``classes.txt`` in the predictions folder)."""
    evidence: str | None = None
    """exp | softplus: evidence rule of onnx / espnet logits and of predictions (None = the
    model's metadata, else exp)."""
    onnx_layout: str | None = None
    """nchw | nhwc (None = the model's metadata, else nchw)."""
    onnx_color: str | None = None
    """rgb | bgr (None = metadata, else rgb)."""
    onnx_scale: float | None = None
    """The network sees (scale·x − mean)/std, x in [0, 1] (None = metadata, else 1)."""
    onnx_mean: list[float] | None = None
    """Per-channel mean (None = metadata, else ImageNet's)."""
    onnx_std: list[float] | None = None
    """Per-channel std (None = metadata, else ImageNet's)."""
    onnx_output: str | None = None
    """logits | probabilities (None = metadata, else logits)."""
    predictions: str | None = None
    """Folder of precomputed per-frame predictions (.npy/.npz/.png) used instead of a network."""
    prediction_kind: str = "auto"
    """auto | evidence | logits | probabilities | labels: what .npy float arrays hold."""
    label_confidence: float = 0.9
    """Expected probability of a predicted label (label images and integer arrays)."""
    save_predictions: str | None = None
    """Write each frame's evidence and α to this folder (a predictions folder for a later run)."""
    alpha_checkpoint: str | None = None
    """Take the α-Net from this α or evmap checkpoint (None = the one shipped for the segmenter;
    for an evmap checkpoint other than the shipped one: its own α-Net)."""
    alpha_map: str = "off"
    """on | off | map-only | eyes: map-aware trust — discount what contradicts a confident,
    well-observed map (:mod:`evmap.perception.map_trust`) and, with ``on``, also weigh each frame
    by its appearance distrust against the recording's own (``MapTrust.eyes_margin``
    :data:`EYES_MARGIN`); ``map-only``: the map alone; ``eyes``: the same as ``on``."""
    alpha_scales: str = "full"
    """full | eyes: with ``eyes``, camera frames that look like the recording's normal to the
    eyes (distrust within :data:`EYES_MARGIN` of the 25th percentile of the last 20 frames') take
    the largest α of the image at 1, ½ and ¼ of its size; other frames, and the first 20, the α
    at its own size (:mod:`evmap.perception.scale_choice`; image-only torch α-Nets)."""
    overlap: str = "on"
    """on | off: load and perceive the next frame on a worker thread while this one is fused
    (the same map either way; map-bench's pipeline section measures both)."""
    grid: str = "network"
    """network | image: where per-class work runs — on the grid a network computes its scores on
    (TFLite models: each pixel takes its nearest cell) or at the image's resolution."""
    discount: str = "scale"
    """none | global | mask | scale | shafer | linear."""
    temperature: float | None = None
    """Calibrates the per-pixel probabilities (ê/T); None = the checkpoint's fitted temperature."""
    alpha_temporal: str = "none"
    """none | ema | gru: fuse α over consecutive frames, warped by depth and pose (§4.9)."""
    alpha_ema_decay: float = 0.6
    alpha_gru_checkpoint: str | None = None
    """The trained GRU fusion layer of ``gru`` (None = the shipped one, trained with the shipped
    checkpoint)."""
    global_alpha: float = 0.5
    alpha_noisy: float = 0.1
    alpha_clean: float = 0.9
    device: str = "auto"
    """auto | cpu | cuda (auto = cuda when available)."""


@dataclass
class MappingConfig:
    """The voxel map."""

    voxel_size_m: float = 0.05
    fusion: str = "dempster"
    policy: str = "frame_mean"
    min_depth_m: float = 0.1
    max_depth_m: float = 8.0
    pixel_stride: int = 1
    """Back-project every ``pixel_stride``-th row and column."""
    max_voxels: int | None = None
    """Stop integrating (keeping the map) once the map holds this many voxels."""


@dataclass
class RerunConfig:
    """Visual logging."""

    rrd: str | None = None
    """Save a recording to this file (headless)."""
    spawn: bool = False
    """Open a live viewer."""
    map_every: int = 10
    """Log the fused map (class layer) every N frames; every layer at the end."""
    image_every: int = 1
    """Log the per-frame images every N-th frame (lighter recordings)."""
    log_depth: bool = False
    """Also log the depth images (rerun then shows them as a point cloud too)."""


@dataclass
class OutputConfig:
    """Run outputs."""

    out_dir: str = "runs/latest"
    ply_with_probs: bool = False
    checkpoint_every: int = 0
    """Save map + cursor every N frames (0 = never)."""


@dataclass
class BuildConfig:
    """Everything ``map-build`` depends on."""

    data: DataConfig = field(default_factory=DataConfig)
    perception: PerceptionConfig = field(default_factory=PerceptionConfig)
    mapping: MappingConfig = field(default_factory=MappingConfig)
    rerun: RerunConfig = field(default_factory=RerunConfig)
    output: OutputConfig = field(default_factory=OutputConfig)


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
    from evmap.perception.observation import DISCOUNTS, GRIDS

    from .perception_loader import AUTO, SEGMENTERS

    m, p = cfg.mapping, cfg.perception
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
        (
            p.alpha_scales in ALPHA_SCALES,
            f"perception.alpha_scales must be one of {', '.join(ALPHA_SCALES)}",
        ),
        (
            p.segmenter in (AUTO, *SEGMENTERS),
            f"perception.segmenter must be one of {', '.join((AUTO, *SEGMENTERS))}",
        ),
        (
            p.segmenter != "tflite" or bool(p.checkpoint),
            "perception.segmenter tflite needs --checkpoint (the .tflite file)",
        ),
        (p.backend in ("auto", "torch", "onnx"), "perception.backend must be auto, torch or onnx"),
        (p.input_fit in ("auto", "stretch", "pad"), "perception.input_fit must be auto, stretch or pad"),
        (p.lidar_sensor in ("auto", *_sensor_names()), f"perception.lidar_sensor must be auto or one of {', '.join(_sensor_names())}"),
        (0.0 <= p.sensor_mismatch_alpha <= 1.0, "perception.sensor_mismatch_alpha must lie in [0, 1]"),
        (p.geometry in ("off", "on"), "perception.geometry must be off or on"),
        (0.0 < p.geometry_mass < 1.0, "perception.geometry_mass must lie in (0, 1)"),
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
        (cfg.output.checkpoint_every >= 0, "output.checkpoint_every must be >= 0"),
    ]
    for ok, msg in checks:
        if not ok:
            raise ConfigError(msg)


def _sensor_names() -> tuple[str, ...]:
    from evmap.datasets.lidar_presets import SENSORS

    return tuple(SENSORS)


def resolve_device(device: str) -> str:
    """``auto`` → ``cuda`` when torch sees a GPU, else ``cpu``."""
    if device != "auto":
        return device
    import torch

    return "cuda" if torch.cuda.is_available() else "cpu"


def dump_config(cfg: BuildConfig) -> str:
    """YAML text of a config."""
    return yaml.safe_dump(to_dict(cfg), sort_keys=False)
