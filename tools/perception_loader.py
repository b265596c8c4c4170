"""One place that turns the perception options (segmenter kind, checkpoint, α checkpoint, runtime)
into modules, with the shipped defaults: used by map-build, map-train's α targets and map-eval.

Defaults: for real recordings the pretrained networks the model registry finds (MOSAIC for camera
frames, 3D-MiniNet-tiny for LiDAR scans, :func:`resolve_segmenter`); the shipped room checkpoint
and street range checkpoint (``lidar=True``) otherwise; per segmenter the α-Net of
:data:`DEFAULT_ALPHA`. ``backend`` ``auto`` runs ESPNet, 3D-MiniNet-tiny and the α-Nets through
onnxruntime (exported once into the cache; measured faster on CPU by ``map-bench``) and FastFCN
in torch.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from evmap.mapping.voxel_map import ADE20K_NAMES
from evmap.perception.presets import PRESETS
from evmap.perception.sources import read_set_map
from torch import nn

from .config import (
    AUTO,
    DEFAULT_ALPHA,
    DEFAULT_ALPHA_RANGE,
    DEFAULT_CHECKPOINT,
    DEFAULT_EVIDENCE,
    DEFAULT_RANGE_CHECKPOINT,
    DEFAULT_SET_MAPS,
    is_ensemble,
    segmenter_names,
)

#: The LiteRT presets (:mod:`evmap.perception.presets`): ade20k, mosaic, autoseg, ade20k-150.
PRESET_NAMES = tuple(PRESETS)
SEGMENTERS = segmenter_names()
#: The registered model of ``--segmenter mininet3d`` (3D-MiniNet-tiny, real SemanticKITTI
#: weights), ``auto``'s choice for LiDAR scans when it is found.
LIDAR_MODEL = "3d-mininet-tiny"
#: The preset ``auto`` labels real camera recordings with when its model is found (chosen on the
#: Replica benchmark, docs/results.md).
DEFAULT_RGB_PRESET = "mosaic"
BACKENDS = ("auto", "torch", "onnx")


@dataclass
class SegmenterOptions:
    """What the user said about the network beyond its kind and file."""

    backend: str = "auto"
    """auto | torch | onnx: the runtime of torch networks on CPU (ONNX files always use onnxruntime)."""
    classes: str | None = None
    """Class-name file (one per line) of an ONNX network or of precomputed predictions."""
    evidence: str | None = None
    """exp | softplus: overrides the evidence rule (ONNX networks, predictions)."""
    onnx: dict = field(default_factory=dict)
    """:class:`evmap.perception.onnx_runtime.OnnxInputSpec` fields given as options."""
    lidar: bool = False
    """The frames are LiDAR scans (picks the shipped range checkpoint)."""
    tflite_scores: str | None = None
    """Name of a TFLite model's class-score tensor (None = the ArgMax input, or the 4-D output)."""
    models: str | None = None
    """Pretrained models folder of the presets (None = ``$EVMAP_MODELS``, ``../shared/models``)."""
    evidence_calibration: str | None = None
    """A fitted evidence rule file (None = the one shipped for the segmenter, ``none`` = off)."""
    input_fit: str = "auto"
    """LiteRT networks: stretch | pad | auto (the preset's fit; stretch for tflite files)."""
    combination: str = "dempster"
    """An ensemble (``mosaic+ade20k``): how its sources combine (:data:`evmap.perception.sources.RULES`)."""
    source_sets: tuple[str, ...] = ()
    """An ensemble: ``NAME=FILE`` set maps of its later networks (:data:`DEFAULT_SET_MAPS` otherwise)."""
    source_reliability: tuple[str, ...] = ()
    """An ensemble: ``NAME=R`` reliabilities of its networks (Shafer's discount; 1 otherwise)."""


@dataclass
class LoadedPerception:
    """A segmenter (None for precomputed predictions), its α-Net (or None), class names, fitted
    temperature and provenance."""

    segmenter: nn.Module | None
    alpha_net: nn.Module | None
    class_names: tuple[str, ...]
    temperature: float
    checkpoint: Path
    alpha_source: str
    """The file the α-Net came from (``"none"`` without one)."""
    warnings: list[str]


def default_runtime(network: str) -> str:
    """The map-bench row ``backend auto`` corresponds to: ``auto`` for FastFCN (torch segmenter,
    onnxruntime α-Net), ``onnx`` for ESPNet, ONNX files and presets (everything in onnxruntime),
    ``litert`` for the LiteRT presets."""
    pre = next((PRESETS[p] for p in PRESET_NAMES if network.startswith(p)), None)
    if pre is not None:
        return pre.runtime
    return "auto" if network == "fastfcn" else "onnx"


def _use_onnx(backend: str, default: bool) -> bool:
    if backend not in BACKENDS:
        raise ValueError(f"unknown backend {backend!r}, expected one of {BACKENDS}")
    return backend == "onnx" or (backend == "auto" and default)


def load_segmenter(
    kind: str, checkpoint: str | Path | None, options: SegmenterOptions | None = None
) -> tuple[nn.Module | None, tuple[str, ...], float, nn.Module | None, Path, list[str]]:
    """``(segmenter, class names, temperature, bundled α-Net or None, checkpoint path, notes)``,
    with the fitted evidence rule of ``options.evidence_calibration`` (or the shipped one) set."""
    if "+" in kind:
        return _load_ensemble(kind, checkpoint, options)
    out = _load_segmenter(kind, checkpoint, options)
    opts = options or SegmenterOptions()
    seg = out[0]
    calib = opts.evidence_calibration
    if calib is None and not opts.evidence and kind in DEFAULT_EVIDENCE:
        calib = str(DEFAULT_EVIDENCE[kind]) if DEFAULT_EVIDENCE[kind].is_file() else None
    if calib and calib != "none" and seg is not None and hasattr(seg, "evidence_map"):
        from evmap.perception.evidence_calibration import EvidenceMap

        seg.evidence_map = EvidenceMap.load(calib)
        seg.evidence_source = str(calib)
    return out


def _load_ensemble(kind: str, checkpoint, options: SegmenterOptions | None):
    """``mosaic+ade20k…``: the presets as one :class:`EnsembleSegmenter` (each with its own shipped
    evidence rule), in the first one's classes."""
    import dataclasses

    from evmap.perception.sources import EnsembleSegmenter

    names = kind.split("+")
    if not is_ensemble(kind):
        raise ValueError(f"segmenter {kind!r}: an ensemble joins two or more different presets "
                         f"({', '.join(PRESETS)}) by '+'")  # fmt: skip
    opts = options or SegmenterOptions()
    if checkpoint or opts.evidence_calibration:
        raise ValueError(f"segmenter {kind!r}: each preset of an ensemble takes its own file and "
                         "evidence rule; drop --checkpoint and --evidence-calibration")  # fmt: skip
    files = {n: Path(f) for n, f in _name_values(opts.source_sets, names[1:], "--source-sets", "FILE").items()}
    reliability = {}
    for n, v in _name_values(opts.source_reliability, names, "--source-reliability", "R").items():
        try:
            reliability[n] = float(v)
        except ValueError:
            raise ValueError(f"--source-reliability {n}={v}: not a number") from None
    parts, notes, paths, set_maps = [], [], [], {}
    for name in names:
        seg, classes, _, _, path, part_notes = load_segmenter(name, None, dataclasses.replace(opts, evidence_calibration=None))
        parts.append((name, seg, classes))
        notes += part_notes
        paths.append(Path(path).name)
        default = DEFAULT_SET_MAPS.get(name) if tuple(parts[0][2]) == ADE20K_NAMES else None
        if name != names[0] and name in DEFAULT_SET_MAPS and default is None and name not in files:
            raise ValueError(f"{name}'s classes are sets of the ADE20K presets' 32 (its shipped set map); in "
                             f"{names[0]}'s classes give its set map: --source-sets {name}=FILE")  # fmt: skip
        if name != names[0] and (f := files.get(name, default)) is not None:
            set_maps[name] = read_set_map(f, classes, parts[0][2], name)
    ens = EnsembleSegmenter(parts, opts.combination, set_maps, reliability)
    return ens, ens.class_names, 1.0, None, Path("+".join(paths)), notes


def _name_values(specs, allowed: list[str], option: str, what: str) -> dict[str, str]:
    """``NAME=VALUE`` items of ``option`` (commas also split) as ``{name: value}``, each name one
    of ``allowed`` (ValueError naming the item otherwise)."""
    out = {}
    for item in (x.strip() for spec in specs for x in spec.split(",") if x.strip()):
        name, sep, value = (x.strip() for x in item.partition("="))
        if not sep or not value:
            raise ValueError(f"{option} {item!r}: expected NAME={what}")
        if name not in allowed:
            raise ValueError(f"{option} {item!r}: {name!r} is not one of {', '.join(allowed)}")
        out[name] = value
    return out


def _load_segmenter(
    kind: str, checkpoint: str | Path | None, options: SegmenterOptions | None = None
) -> tuple[nn.Module | None, tuple[str, ...], float, nn.Module | None, Path, list[str]]:
    from evmap.perception.checkpoint import load_checkpoint

    opts = options or SegmenterOptions()
    if kind not in SEGMENTERS:
        raise ValueError(f"unknown segmenter {kind!r}, expected one of {SEGMENTERS}")
    if kind == "predictions":
        names = _class_file(opts.classes)
        return None, names, 1.0, None, Path(opts.classes or "-"), []
    if kind == "onnx":
        from evmap.perception.onnx_runtime import load_onnx_segmenter

        if checkpoint is None:
            raise ValueError("segmenter 'onnx' needs --checkpoint (the .onnx file)")
        names = _class_file(opts.classes) or None
        overrides = {**opts.onnx, "evidence": opts.evidence}
        seg, names, t, notes = load_onnx_segmenter(checkpoint, names, overrides)
        return seg, names, t, None, Path(checkpoint), notes
    if kind in PRESETS and PRESETS[kind].runtime == "onnx":
        from evmap.perception.onnx_runtime import load_onnx_segmenter

        pre = PRESETS[kind]
        if opts.classes:
            raise ValueError(f"segmenter {kind!r} has its own classes; drop --classes")
        path = Path(checkpoint) if checkpoint else pre.require(opts.models)
        seg, names, t, _ = load_onnx_segmenter(path, pre.class_names, {"evidence": opts.evidence}, grid=True)
        return seg, names, t, None, path, []
    if kind == "tflite" or kind in PRESETS:
        from evmap.perception.tflite_runtime import (
            MOBILENET_MEAN,
            MOBILENET_STD,
            load_tflite_segmenter,
        )

        if kind == "tflite" and checkpoint is None:
            raise ValueError("segmenter 'tflite' needs --checkpoint (the .tflite file)")
        mean, std, fit = MOBILENET_MEAN, MOBILENET_STD, "stretch"
        if kind in PRESETS:  # the preset: its file, classes, score tensor and normalisation
            pre = PRESETS[kind]
            path = Path(checkpoint) if checkpoint else pre.require(opts.models)
            if opts.classes:
                raise ValueError(f"segmenter {kind!r} has its own classes; drop --classes")
            names, scores, mean, std = pre.class_names, opts.tflite_scores or pre.scores, pre.mean, pre.std
            fit = pre.fit
        else:
            path, names, scores = (
                Path(checkpoint),
                _class_file(opts.classes) or None,
                opts.tflite_scores,
            )
        fit = fit if opts.input_fit == "auto" else opts.input_fit
        seg, names, notes = load_tflite_segmenter(path, names, scores, opts.evidence or "exp",
                                                  mean=mean, std=std, fit=fit)  # fmt: skip
        return seg, names, 1.0, None, path, notes
    if kind == "mininet3d":
        from evmap.perception.mininet3d import load_mininet3d_segmenter

        folder = _mininet3d_folder(checkpoint, opts.models)
        seg, names = load_mininet3d_segmenter(folder, opts.evidence or "exp")
        _accelerate(seg, opts.backend, default=True)  # onnxruntime: 62 ms a scan against torch's 94
        return seg, names, 1.0, None, folder, []
    if kind == "espnet":
        from evmap.perception.espnet import load_espnet_segmenter

        if checkpoint is None:
            raise ValueError("segmenter 'espnet' needs --checkpoint (ESPNet .pth weights)")
        seg, names = load_espnet_segmenter(checkpoint, evidence=opts.evidence or "exp")
        _accelerate(seg, opts.backend, default=True)
        return seg, names, 1.0, None, Path(checkpoint), []
    default = DEFAULT_RANGE_CHECKPOINT if opts.lidar else DEFAULT_CHECKPOINT
    path = Path(checkpoint) if checkpoint else default
    ck = load_checkpoint(path)
    notes = [ck.meta["temperature_note"]] if "temperature_note" in ck.meta else []
    _accelerate(ck.segmenter, opts.backend, default=False)
    return ck.segmenter, ck.class_names, ck.temperature, ck.alpha_net, path, notes


def resolve_segmenter(
    kind: str, checkpoint: str | None, sequence: str, lidar: bool, models: str | None = None
) -> tuple[str, str | None]:
    """The segmenter ``auto`` stands for, and a note when the choice needs one.

    ``auto``: by the checkpoint when one is given (``.tflite`` → tflite, ``.onnx`` → onnx, a
    folder holding ``backbone`` → mininet3d, else an evmap checkpoint); else, when its files are
    found, the preset :data:`DEFAULT_RGB_PRESET` for real camera recordings (any reader, bags) and
    3D-MiniNet-tiny (:data:`LIDAR_MODEL`) for real LiDAR scans; the shipped room / street nets for
    synthetic sequences and when those files are missing (the note then names the fetch command).
    """
    if kind != AUTO:
        return kind, None
    if checkpoint:
        if (Path(checkpoint) / "backbone").is_file():  # a folder of 3D-MiniNet-tiny state dicts
            return "mininet3d", None
        suffix = Path(checkpoint).suffix.lower()
        return {".tflite": "tflite", ".onnx": "onnx"}.get(suffix, "evmap"), None
    from evmap.perception import model_registry

    if lidar and not str(sequence).startswith("synthetic://"):
        if model_registry.path_of(LIDAR_MODEL, models) is not None:
            return "mininet3d", None
        return "evmap", (
            f"{model_registry.missing_message(LIDAR_MODEL, models)}: labelling with the range net "
            "trained on generated streets instead (see --segmenter mininet3d)"
        )
    if lidar or str(sequence).startswith("synthetic://"):
        return "evmap", None

    pre = PRESETS[DEFAULT_RGB_PRESET]
    if pre.find(models) is not None:
        return pre.name, None
    return "evmap", (
        f"{model_registry.missing_message(pre.model, models)}: labelling with the room net "
        f"trained on rendered rooms instead (or name another preset: --segmenter {'|'.join(PRESETS)})"
    )


def _mininet3d_folder(checkpoint: str | Path | None, models: str | None) -> Path:
    """The folder of 3D-MiniNet-tiny's state dicts: ``checkpoint`` (the folder, or one of its
    files), else where the registry finds them (``MapFileError`` naming the fetch command)."""
    from evmap.mapping.map_files import MapFileError
    from evmap.perception import model_registry

    if checkpoint:
        p = Path(checkpoint)
        return p if p.is_dir() else p.parent
    found = model_registry.path_of(LIDAR_MODEL, models)
    if found is None:
        raise MapFileError(model_registry.missing_message(LIDAR_MODEL, models))
    return found.parent


def _class_file(path: str | None) -> tuple[str, ...]:
    if not path:
        return ()
    from evmap.perception.onnx_runtime import read_class_names

    return read_class_names(path)


def _accelerate(seg: nn.Module, backend: str, default: bool) -> None:
    """Run ``seg``'s logit network through onnxruntime when the backend asks for it."""
    from evmap.perception.onnx_runtime import OnnxAccelerated
    from evmap.perception.segmenter import EvidentialSegmenter

    if _use_onnx(backend, default) and isinstance(seg, EvidentialSegmenter):
        seg.net = OnnxAccelerated(seg.net, "segmenter")


def _alpha_file(path: str | Path) -> nn.Module:
    from evmap.perception.checkpoint import load_alpha_net

    if str(path).endswith(".onnx"):
        from evmap.perception.onnx_runtime import OnnxAlphaNet

        return OnnxAlphaNet(path)
    return load_alpha_net(path)[0]


def load_perception(
    kind: str,
    checkpoint: str | Path | None,
    alpha_checkpoint: str | Path | None,
    options: SegmenterOptions | None = None,
) -> LoadedPerception:
    """Segmenter and α-Net as map-build uses them.

    The α-Net is ``alpha_checkpoint``'s when given (an evmap α or full checkpoint, or an ``.onnx``
    α-Net); otherwise the shipped range α-Net :data:`DEFAULT_ALPHA_RANGE` for scans, the one
    shipped for ``kind`` (:data:`DEFAULT_ALPHA`) for images, except that a user's own evmap
    checkpoint keeps its bundled α-Net.
    """
    opts = options or SegmenterOptions()
    seg, names, temperature, bundled, path, notes = load_segmenter(kind, checkpoint, opts)
    kind = kind.split("+")[0]  # an ensemble's α-Net is its first network's (they read the image only)
    shipped_ck = Path(path).resolve() in (DEFAULT_CHECKPOINT, DEFAULT_RANGE_CHECKPOINT)
    own = kind == "evmap" and checkpoint and not shipped_ck
    if alpha_checkpoint:
        alpha, source = _alpha_file(alpha_checkpoint), str(alpha_checkpoint)
    elif own:
        alpha, source = bundled, str(path) if bundled is not None else "none"
    elif opts.lidar and DEFAULT_ALPHA_RANGE.is_file():  # label-free, finds range jitter
        alpha, source = _alpha_file(DEFAULT_ALPHA_RANGE), str(DEFAULT_ALPHA_RANGE)
    elif opts.lidar:  # a source tree without it: the shipped range checkpoint's own α-Net
        from evmap.perception.checkpoint import load_checkpoint

        alpha = load_checkpoint(DEFAULT_RANGE_CHECKPOINT).alpha_net
        source = str(DEFAULT_RANGE_CHECKPOINT)
    else:
        shipped = DEFAULT_ALPHA.get(kind, DEFAULT_ALPHA["evmap"])
        if not shipped.is_file():  # a source tree without the shipped α files
            shipped = DEFAULT_CHECKPOINT
        alpha, source = _alpha_file(shipped), str(shipped)
    from evmap.perception.alpha_net import DualAlphaNet, WorkingScale
    from evmap.perception.onnx_runtime import OnnxAccelerated, OnnxAlphaNet

    scaled = isinstance(alpha, WorkingScale)  # onnxruntime runs the net at its working scale
    net = alpha.inner if scaled else alpha
    plain = net is not None and not isinstance(net, (DualAlphaNet, OnnxAlphaNet))
    if plain and _use_onnx(opts.backend, True):
        net = OnnxAccelerated(net, "alpha", len(names))
        alpha = WorkingScale(net, alpha.short_side) if scaled else net
    return LoadedPerception(seg, alpha, names, temperature, path, source, notes)
