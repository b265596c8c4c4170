"""Write evmap's networks as ONNX (``map-export onnx``), self-described by ``evmap.*`` metadata.

A segmenter is exported as its logit network at one fixed input size (the pyramid pooling of
FastFCN does not export with symbolic sizes); :class:`evmap.perception.onnx_runtime.OnnxLogits`
resizes other frames to it. The metadata carries the class names, the evidence rule, the input
kind and normalisation (identity: the exported graph takes evmap's own input, RGB in ``[0, 1]``
or the range image, with any network-specific pre-processing inside it) and the fitted
temperature. An α-Net is exported with ``evmap.kind = alpha`` and one input per tensor it reads.
"""

from __future__ import annotations

import contextlib
import io
import json
import logging
import os
import warnings
from pathlib import Path

import torch
from evmap.base.files import atomic_write
from torch import nn

from .alpha_net import predict_alpha
from .segmenter import INPUT_CHANNELS, EvidentialSegmenter

OPSET = 18


def _export(
    module: nn.Module, args: tuple, names: list[str], path: Path, meta: dict[str, str]
) -> None:
    import onnx

    module = module.eval()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.export")  # one per process
    quiet = io.StringIO()  # the exporter reports its steps on stdout/stderr and its logger
    logger = logging.getLogger("torch.onnx")
    level = logger.level
    try:
        logger.setLevel(logging.ERROR)
        with warnings.catch_warnings(), torch.inference_mode(False), torch.no_grad(), \
                contextlib.redirect_stdout(quiet), contextlib.redirect_stderr(quiet):  # fmt: skip
            warnings.simplefilter("ignore")
            torch.onnx.export(module, args, str(tmp), input_names=names, output_names=["out"],
                              dynamo=True, opset_version=OPSET, external_data=False, verbose=False,
                              report=False)  # fmt: skip
    finally:
        logger.setLevel(level)
    try:
        model = onnx.load(str(tmp))
    finally:
        tmp.unlink(missing_ok=True)
    for key, value in meta.items():
        entry = model.metadata_props.add()
        entry.key, entry.value = key, value
    onnx.checker.check_model(model)
    with atomic_write(path) as fh:
        fh.write(model.SerializeToString())


def export_segmenter(
    segmenter: EvidentialSegmenter,
    class_names: tuple[str, ...],
    path: str | Path,
    size: tuple[int, int],
    temperature: float = 1.0,
    source: str = "",
) -> Path:
    """Export ``segmenter``'s logit network at input ``size = (H, W)`` to ``path``."""
    kind = segmenter.input_kind
    if kind not in ("rgb", "range"):
        raise ValueError(f"input kind {kind!r} cannot be exported (rgb | range)")
    c = INPUT_CHANNELS[kind]
    x = torch.rand(1, c, *size)
    meta = {
        "evmap.kind": "segmenter",
        "evmap.classes": json.dumps(list(class_names)),
        "evmap.input_kind": kind,
        "evmap.layout": "nchw",
        "evmap.color": "rgb",
        "evmap.scale": "1.0",
        "evmap.mean": json.dumps([0.0] * c),
        "evmap.std": json.dumps([1.0] * c),
        "evmap.output": "logits",
        "evmap.evidence": segmenter.evidence,
        "evmap.temperature": repr(float(temperature)),
        "evmap.source": source,
    }
    path = Path(path)
    _export(segmenter.net, (x,), ["image"], path, meta)
    return path


def export_logits(
    net: nn.Module, path: str | Path, size: tuple[int, int], in_channels: int
) -> Path:
    """Export a bare logit network (no class metadata) at input ``size`` (the runtime cache)."""
    path = Path(path)
    _export(net, (torch.rand(1, in_channels, *size),), ["image"], path, {"evmap.kind": "logits"})
    return path


def export_pooled_alpha(tail: nn.Module, path: str | Path, size: tuple[int, int], source: str = "") -> Path:
    """Export a :class:`~evmap.perception.alpha_features.PooledAlpha` for images of ``size =
    (H, W)``: input the pooled statistics ``(1, C, ⌈H/4⌉·2, ⌈W/4⌉·2)``, output α ``(1, H, W)``."""
    h, w = size
    f = torch.rand(1, tail.plan.channels, (h + (-h) % 4) // 2, (w + (-w) % 4) // 2)
    meta = {"evmap.kind": "alpha-pooled", "evmap.source": source}
    path = Path(path)
    _export(_PooledGraph(tail, (int(h), int(w))), (f,), ["pooled"], path, meta)
    return path


class _PooledGraph(nn.Module):
    """A pooled α tail at one image size, for export."""

    def __init__(self, tail: nn.Module, size: tuple[int, int]) -> None:
        super().__init__()
        self.tail, self.size = tail, size

    def forward(self, pooled: torch.Tensor) -> torch.Tensor:
        return self.tail(pooled, self.size)


class _AlphaGraph(nn.Module):
    """An α-Net with a fixed argument list for export."""

    def __init__(self, net: nn.Module) -> None:
        super().__init__()
        self.net = net

    def forward(self, x: torch.Tensor, evidence: torch.Tensor | None = None) -> torch.Tensor:
        return predict_alpha(self.net, x, evidence)


def export_alpha_net(
    alpha_net: nn.Module, path: str | Path, size: tuple[int, int], num_classes: int,
    in_channels: int = 3, source: str = "",
) -> Path:  # fmt: skip
    """Export an α-Net at input ``size = (H, W)``; nets that read the evidence get a second input
    ``evidence (1, num_classes, H, W)``."""
    x = torch.rand(1, in_channels, *size)
    uses = bool(getattr(alpha_net, "uses_evidence", False))
    args = (x, torch.rand(1, num_classes, *size) * 5) if uses else (x,)
    names = ["image", "evidence"] if uses else ["image"]
    meta = {"evmap.kind": "alpha", "evmap.uses_evidence": str(uses).lower(), "evmap.source": source}
    path = Path(path)
    _export(_AlphaGraph(alpha_net), args, names, path, meta)
    return path
