"""One place that turns the perception options (segmenter kind, checkpoint, α checkpoint) into
modules, with the shipped defaults: used by map-build, map-train's α targets and map-eval."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from torch import nn

from .config import DEFAULT_ALPHA, DEFAULT_CHECKPOINT

SEGMENTERS = ("evmap", "espnet")


@dataclass
class LoadedPerception:
    """A segmenter, its α-Net (or None), class names, fitted temperature and provenance."""

    segmenter: nn.Module
    alpha_net: nn.Module | None
    class_names: tuple[str, ...]
    temperature: float
    checkpoint: Path
    alpha_source: str
    """The file the α-Net came from (``"none"`` without one)."""
    warnings: list[str]


def load_segmenter(
    kind: str, checkpoint: str | Path | None
) -> tuple[nn.Module, tuple[str, ...], float, nn.Module | None, Path]:
    """``(segmenter, class names, temperature, bundled α-Net or None, checkpoint path)``."""
    from evmap.perception.checkpoint import load_checkpoint

    if kind not in SEGMENTERS:
        raise ValueError(f"unknown segmenter {kind!r}, expected one of {SEGMENTERS}")
    if kind == "espnet":
        from evmap.perception.espnet import load_espnet_segmenter

        if checkpoint is None:
            raise ValueError("segmenter 'espnet' needs --checkpoint (ESPNet .pth weights)")
        seg, names = load_espnet_segmenter(checkpoint)
        return seg, names, 1.0, None, Path(checkpoint), []
    path = Path(checkpoint) if checkpoint else DEFAULT_CHECKPOINT
    ck = load_checkpoint(path)
    notes = [ck.meta["temperature_note"]] if "temperature_note" in ck.meta else []
    return ck.segmenter, ck.class_names, ck.temperature, ck.alpha_net, path, notes


def load_perception(
    kind: str, checkpoint: str | Path | None, alpha_checkpoint: str | Path | None
) -> LoadedPerception:
    """Segmenter and α-Net as map-build uses them.

    The α-Net is ``alpha_checkpoint``'s when given; otherwise the one shipped for ``kind``
    (:data:`DEFAULT_ALPHA`), except that a user's own evmap checkpoint keeps its bundled α-Net.
    """
    from evmap.perception.checkpoint import load_alpha_net

    seg, names, temperature, bundled, path, notes = load_segmenter(kind, checkpoint)
    if alpha_checkpoint:
        alpha, source = load_alpha_net(alpha_checkpoint)[0], str(alpha_checkpoint)
    elif kind == "evmap" and checkpoint and Path(checkpoint).resolve() != DEFAULT_CHECKPOINT:
        alpha, source = bundled, str(path) if bundled is not None else "none"
    elif DEFAULT_ALPHA[kind].is_file():
        alpha, source = load_alpha_net(DEFAULT_ALPHA[kind])[0], str(DEFAULT_ALPHA[kind])
    else:  # a source tree without the shipped α files
        alpha, source = load_alpha_net(DEFAULT_CHECKPOINT)[0], str(DEFAULT_CHECKPOINT)
    return LoadedPerception(seg, alpha, names, temperature, path, source, notes)
