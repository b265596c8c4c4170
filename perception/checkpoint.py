"""Checkpoints: segmenter + α-Net weights with everything needed to rebuild them.

A checkpoint is a plain dict (tensors, strings, numbers, lists) saved with ``torch.save`` and read
with ``torch.load(..., weights_only=True)``: no pickled code. It records the format and version,
class names, input kind, segmenter width and evidence function, α-Net variant, temperature, the
training config and the library versions.
"""

from __future__ import annotations

import io
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from evmap.base.files import atomic_write
from evmap.mapping.map_files import MapFileError
from torch import nn

from .alpha_net import ALPHA_VARIANTS, DualAlphaNet, make_alpha_net
from .dual import DualBranchSegmenter
from .segmenter import INPUT_CHANNELS, make_segmenter

CHECKPOINT_FORMAT = "evmap-checkpoint"
CHECKPOINT_VERSION = 1


@dataclass
class Checkpoint:
    """A loaded checkpoint: the rebuilt modules and their metadata."""

    segmenter: nn.Module
    alpha_net: nn.Module | None
    class_names: tuple[str, ...]
    temperature: float = 1.0
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def input_kind(self) -> str:
        return self.segmenter.input_kind

    @property
    def alpha_variant(self) -> str | None:
        return self.meta.get("alpha_variant")


def _write_payload(path: str | Path, payload: dict) -> None:
    """``torch.save`` a checkpoint dict to ``path`` atomically."""
    buf = io.BytesIO()
    torch.save(payload, buf)
    with atomic_write(path) as fh:
        fh.write(buf.getvalue())


def with_temperature(path: str | Path, out: str | Path, temperature: float, note: dict) -> None:
    """Copy the checkpoint ``path`` to ``out`` with a new (logit-scaling) temperature; ``note``
    (how it was fitted) goes into ``extra["calibration"]``."""
    ck = read_torch_file(Path(path), "checkpoint")
    if not isinstance(ck, dict) or ck.get("format") != CHECKPOINT_FORMAT:
        raise MapFileError(f"{path}: not an evmap checkpoint")
    ck = {**ck, "temperature": float(temperature), "temperature_scaling": "logit",
          "extra": {**ck.get("extra", {}), "calibration": note}}  # fmt: skip
    _write_payload(out, ck)


def save_checkpoint(
    path: str | Path,
    segmenter: nn.Module,
    alpha_net: nn.Module | None,
    class_names: tuple[str, ...] | list[str],
    alpha_variant: str | None,
    width: int,
    temperature: float = 1.0,
    extra: dict[str, Any] | None = None,
) -> None:
    """Write a checkpoint atomically."""
    import numpy
    import scipy

    payload = {
        "format": CHECKPOINT_FORMAT,
        "version": CHECKPOINT_VERSION,
        "class_names": list(class_names),
        "input_kind": segmenter.input_kind,
        "dual": isinstance(segmenter, DualBranchSegmenter),
        "evidence": segmenter.evidence,
        "width": int(width),
        "alpha_variant": alpha_variant,
        "temperature": float(temperature),
        "temperature_scaling": "logit",
        "segmenter": {k: v.detach().cpu() for k, v in segmenter.state_dict().items()},
        "alpha_net": None
        if alpha_net is None
        else {k: v.detach().cpu() for k, v in alpha_net.state_dict().items()},
        "versions": {
            "torch": str(torch.__version__),  # TorchVersion is not a plain str for weights_only
            "numpy": str(numpy.__version__),
            "scipy": str(scipy.__version__),
            "evmap": _evmap_version(),
        },  # fmt: skip
        "extra": extra or {},
    }
    _write_payload(path, payload)


def read_torch_file(path: Path, what: str, map_location: str = "cpu") -> Any:
    """``torch.load(path, weights_only=True)`` with one-line ``MapFileError``s naming the file."""
    if not path.is_file():
        raise MapFileError(f"{path}: {what} not found")
    try:
        return torch.load(path, map_location=map_location, weights_only=True)
    except (
        Exception
    ) as exc:  # truncated zip, pickle with code, wrong format: all the same to a user
        raise MapFileError(f"{path}: not a readable {what} ({type(exc).__name__})") from None


def load_checkpoint(
    path: str | Path, num_classes: int | None = None, map_location: str = "cpu"
) -> Checkpoint:
    """Read and rebuild a checkpoint (``MapFileError`` naming the file on any problem).

    Args:
        path: the ``.pt`` file.
        num_classes: if given, the checkpoint must have this many classes.
    """
    path = Path(path)
    ck = read_torch_file(path, "checkpoint", map_location)
    if not isinstance(ck, dict) or ck.get("format") != CHECKPOINT_FORMAT:
        raise MapFileError(
            f"{path}: not an evmap checkpoint (a plain state dict or another tool's file?)"
        )
    if ck.get("version") != CHECKPOINT_VERSION:
        raise MapFileError(
            f"{path}: checkpoint version {ck.get('version')}, this evmap reads {CHECKPOINT_VERSION}"
        )
    names = tuple(ck["class_names"])
    if num_classes is not None and len(names) != num_classes:
        raise MapFileError(f"{path}: checkpoint has {len(names)} classes, expected {num_classes}")
    if ck["input_kind"] not in INPUT_CHANNELS or (
        ck["alpha_variant"] not in (None, *ALPHA_VARIANTS)
    ):
        raise MapFileError(f"{path}: unknown input kind or alpha-net variant")
    dual = bool(ck.get("dual", False))
    if dual:
        seg = DualBranchSegmenter(len(names), ck["width"], ck["evidence"])
    else:
        seg = make_segmenter(ck["input_kind"], len(names), ck["width"], ck["evidence"])
    alpha = None
    try:
        seg.load_state_dict(ck["segmenter"], strict=True)
        if ck["alpha_variant"] is not None:
            if dual:
                alpha = DualAlphaNet(ck["alpha_variant"])
            else:
                alpha = make_alpha_net(ck["alpha_variant"], INPUT_CHANNELS[ck["input_kind"]])
            alpha.load_state_dict(ck["alpha_net"], strict=True)
    except (RuntimeError, KeyError, TypeError) as exc:
        first = str(exc).strip().splitlines()[0][:200]
        raise MapFileError(
            f"{path}: weights do not match the recorded architecture ({first})"
        ) from None
    seg.eval()
    if alpha is not None:
        alpha.eval()
    meta = {k: ck[k] for k in ("alpha_variant", "width", "evidence", "versions", "extra")}
    temperature = float(ck["temperature"])
    if ck.get("temperature_scaling") != "logit":
        # written before temperatures scaled the logits (they divided the evidence): not usable
        meta["temperature_note"] = (
            f"{path.name}: its temperature {temperature:g} divided the evidence (older evmap); "
            "ignored (T = 1): refit it with map-train --mode calibrate"
        )
        temperature = 1.0
    return Checkpoint(seg, alpha, names, temperature, meta)


def _evmap_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("evmap")
    except PackageNotFoundError:
        return "0+unknown"


ALPHA_FORMAT = "evmap-alpha"
ALPHA_VERSION = 1


def save_alpha_checkpoint(
    path: str | Path,
    alpha_net: nn.Module,
    variant: str,
    image_channels: int = 3,
    extra: dict[str, Any] | None = None,
) -> None:
    """Write an α-Net on its own (trained for a frozen segmenter that is not stored) atomically.

    ``extra`` records what it was trained for and how (segmenter, target, figures). An
    :class:`~evmap.perception.alpha_net.OperatingPoint` is stored as its inner net plus
    ``operating_point = {scale, shift[, frame]}``, and :func:`load_alpha_net` wraps it again; a
    :class:`~evmap.perception.alpha_net.WorkingScale` as ``work_size``; a
    :class:`~evmap.perception.alpha_net.RelativeScale` (outermost) as ``relative_scale``. A
    :class:`~evmap.perception.alpha_net.MaxAlpha` (``variant`` ``"max"``) is stored as its
    parts, each as above.
    """
    from .alpha_net import MaxAlpha

    if isinstance(alpha_net, MaxAlpha):
        payload = _alpha_header("max", image_channels, "rgb", False, extra)
        payload["parts"] = [_alpha_payload(p, v, image_channels, {})
                            for p, v in zip(alpha_net.parts, alpha_net.variants, strict=True)]  # fmt: skip
    else:
        payload = _alpha_payload(alpha_net, variant, image_channels, extra)
    _write_payload(path, payload)


def _alpha_header(variant: str, image_channels: int, input_kind: str, uses_evidence: bool,
                  extra) -> dict:  # fmt: skip
    """The fields every α checkpoint (and every part of an alpha max) carries."""
    return {
        "format": ALPHA_FORMAT,
        "version": ALPHA_VERSION,
        "alpha_variant": variant,
        "image_channels": int(image_channels),
        "input_kind": input_kind,
        "uses_evidence": uses_evidence,
        "versions": {"torch": str(torch.__version__), "evmap": _evmap_version()},
        "extra": extra or {},
    }


def _alpha_payload(alpha_net: nn.Module, variant: str, image_channels: int, extra) -> dict:
    """What :func:`save_alpha_checkpoint` writes for one α-Net."""
    from .alpha_net import EvidenceAlphaNet, OperatingPoint, RelativeScale, WorkingScale

    point = work_size = relative = None
    if isinstance(alpha_net, RelativeScale):
        relative = alpha_net.factor
        alpha_net = alpha_net.inner
    if isinstance(alpha_net, WorkingScale):
        work_size = alpha_net.short_side
        alpha_net = alpha_net.inner
    if isinstance(alpha_net, OperatingPoint):
        point = alpha_net.state()
        alpha_net = alpha_net.inner
    kind = "range" if getattr(alpha_net, "range_input", False) else "rgb"
    payload = _alpha_header(variant, image_channels, kind, isinstance(alpha_net, EvidenceAlphaNet),
                            extra)  # fmt: skip
    payload["alpha_net"] = {k: v.detach().cpu() for k, v in alpha_net.state_dict().items()}
    if point is not None:
        payload["operating_point"] = point
    if work_size is not None:
        payload["work_size"] = int(work_size)
    if relative is not None:
        payload["relative_scale"] = float(relative)
    return payload


def load_alpha_net(path: str | Path, map_location: str = "cpu") -> tuple[nn.Module, dict[str, Any]]:
    """The α-Net of an α checkpoint (``save_alpha_checkpoint``) or of a full evmap checkpoint,
    and its metadata. ``MapFileError`` naming the file on any problem."""
    path = Path(path)
    ck = read_torch_file(path, "alpha checkpoint", map_location)
    if isinstance(ck, dict) and ck.get("format") == CHECKPOINT_FORMAT:
        full = load_checkpoint(path, map_location=map_location)
        if full.alpha_net is None:
            raise MapFileError(f"{path}: this checkpoint has no alpha-net")
        return full.alpha_net, {"alpha_variant": full.alpha_variant, **full.meta.get("extra", {})}
    if not isinstance(ck, dict) or ck.get("format") != ALPHA_FORMAT:
        raise MapFileError(f"{path}: not an evmap alpha or evmap checkpoint")
    if ck.get("version") == ALPHA_VERSION and ck.get("alpha_variant") == "max":
        from .alpha_net import MaxAlpha

        parts = ck.get("parts")
        if not isinstance(parts, list) or len(parts) < 2:
            raise MapFileError(f"{path}: an alpha max needs two or more parts")
        loaded = [_alpha_from_payload(path, p, f"part {i}") for i, p in enumerate(parts)]
        try:
            net = MaxAlpha([n for n, _ in loaded], [m["alpha_variant"] for _, m in loaded])
        except ValueError as exc:
            raise MapFileError(f"{path}: {exc}") from None
        meta = {**ck.get("extra", {}), "alpha_variant": "max",
                "image_channels": int(ck.get("image_channels", 3)), "parts": [m for _, m in loaded]}  # fmt: skip
        return net.eval(), meta
    return _alpha_from_payload(path, ck)


def _alpha_from_payload(path: Path, ck: Any, what: str = "") -> tuple[nn.Module, dict[str, Any]]:
    """One α-Net of an α checkpoint's payload ``ck`` (``what`` names a part of an alpha max)."""
    from .alpha_net import (
        EvidenceAlphaNet,
        FrameContext,
        OperatingPoint,
        RelativeScale,
        WorkingScale,
    )

    where = f"{path}: {what}: " if what else f"{path}: "
    if not isinstance(ck, dict) or ck.get("format") != ALPHA_FORMAT:
        raise MapFileError(f"{where}not an evmap alpha checkpoint")
    if ck.get("version") != ALPHA_VERSION or ck.get("alpha_variant") not in ALPHA_VARIANTS:
        raise MapFileError(f"{where}unknown alpha checkpoint version or variant")
    c = int(ck["image_channels"])
    range_kind = ck.get("input_kind") == "range"
    net = (
        EvidenceAlphaNet(ck["alpha_variant"], c, range_kind)
        if ck.get("uses_evidence")
        else make_alpha_net(ck["alpha_variant"], c, range_input=range_kind)
    )
    try:
        net.load_state_dict(ck["alpha_net"], strict=True)
    except (RuntimeError, KeyError, TypeError) as exc:
        first = str(exc).strip().splitlines()[0][:200]
        raise MapFileError(f"{where}alpha-net weights do not match ({first})") from None
    meta = {"alpha_variant": ck["alpha_variant"], "image_channels": c, **ck.get("extra", {})}
    point = ck.get("operating_point")
    if point is not None:
        try:
            frame = point.get("frame")
            frame = (
                None if frame is None else FrameContext(**{k: float(v) for k, v in frame.items()})
            )
            net = OperatingPoint(net, float(point["scale"]), float(point["shift"]), frame)
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            raise MapFileError(f"{where}bad operating point {point!r} ({exc})") from None
        meta["operating_point"] = dict(point)
    if ck.get("work_size") is not None:
        try:
            net = WorkingScale(net, int(ck["work_size"]))
        except (TypeError, ValueError) as exc:
            raise MapFileError(f"{where}bad work_size {ck['work_size']!r} ({exc})") from None
        meta["work_size"] = int(ck["work_size"])
    if ck.get("relative_scale") is not None:
        try:
            net = RelativeScale(net, float(ck["relative_scale"]))
        except (TypeError, ValueError) as exc:
            raise MapFileError(
                f"{where}bad relative_scale {ck['relative_scale']!r} ({exc})"
            ) from None
        meta["relative_scale"] = float(ck["relative_scale"])
    return net.eval(), meta
