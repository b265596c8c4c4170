"""ONNX networks through onnxruntime: any segmentation network as an evidential segmenter, and
evmap's own α-Nets.

A segmentation ``.onnx`` takes one image tensor and returns per-pixel class scores. How to feed it
(:class:`OnnxInputSpec`) is read from the model's metadata (the ``evmap.*`` keys written by
:func:`evmap.perception.onnx_export.export_segmenter`), else from the options, else from the
defaults of the torchvision convention (RGB, NCHW, ``[0, 1]`` then ImageNet mean / std). The
input size is the model's when its input shape is static (the frame is resized to it, bilinear,
and the scores are resized back to the frame), else the frame's.

Scores become evidence by a named rule (:data:`evmap.perception.segmenter.EVIDENCE_FUNCTIONS`):
logits directly; probabilities through their centred logarithm ``log p − mean_k log p`` (the
logits up to the constant that softmax ignores), so ``exp`` evidence keeps the probability ratios.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Final

import numpy as np
import torch
import torch.nn.functional as F
from evmap.mapping.map_files import MapFileError
from torch import nn

from .segmenter import EVIDENCE_FUNCTIONS, INPUT_CHANNELS, EvidentialSegmenter

IMAGENET_MEAN: Final[tuple[float, float, float]] = (0.485, 0.456, 0.406)
IMAGENET_STD: Final[tuple[float, float, float]] = (0.229, 0.224, 0.225)
OUTPUT_KINDS: Final[tuple[str, ...]] = ("logits", "probabilities")
PROB_FLOOR: Final[float] = 1e-6
"""Probabilities are clipped to this before the logarithm (a zero would give −inf logits)."""


@dataclass(frozen=True)
class OnnxInputSpec:
    """How a network wants its input and what it returns.

    Attributes:
        input_kind: ``rgb`` (3 channels) or ``range`` (evmap's 5-channel LiDAR range image).
        layout: ``nchw`` or ``nhwc``.
        color: ``rgb`` or ``bgr`` (channel order of an RGB input).
        scale: the network sees ``(scale · x − mean) / std`` with ``x`` in ``[0, 1]``.
        mean, std: per-channel normalisation (length = channels).
        output: ``logits`` or ``probabilities`` (over the class axis, 1 for NCHW, last for NHWC).
        evidence: ``exp`` (clamped; for softmax-trained nets) or ``softplus`` (EDL-trained nets).
    """

    input_kind: str = "rgb"
    layout: str = "nchw"
    color: str = "rgb"
    scale: float = 1.0
    mean: tuple[float, ...] = IMAGENET_MEAN
    std: tuple[float, ...] = IMAGENET_STD
    output: str = "logits"
    evidence: str = "exp"

    def check(self, where: str) -> OnnxInputSpec:
        """``self``, or ``MapFileError`` naming ``where`` for an invalid value."""
        c = INPUT_CHANNELS.get(self.input_kind)
        problems = [
            (
                c is None or self.input_kind == "rgbd",
                f"input kind {self.input_kind!r} (rgb | range)",
            ),
            (self.layout not in ("nchw", "nhwc"), f"layout {self.layout!r} (nchw | nhwc)"),
            (self.color not in ("rgb", "bgr"), f"colour order {self.color!r} (rgb | bgr)"),
            (not self.scale > 0, f"scale {self.scale} (> 0)"),
            (len(self.mean) != c or len(self.std) != c, f"mean/std of length {c}"),
            (any(s <= 0 for s in self.std), "std values must be > 0"),
            (self.output not in OUTPUT_KINDS, f"output {self.output!r} (logits | probabilities)"),
            (
                self.evidence not in EVIDENCE_FUNCTIONS,
                f"evidence {self.evidence!r} (exp | softplus)",
            ),
        ]
        for bad, what in problems:
            if bad:
                raise MapFileError(f"{where}: invalid ONNX input spec: {what}")
        return self


def make_session(path: str | Path, threads: int | None = None):
    """An onnxruntime session on the CUDA provider when present, else the CPU.

    ``threads`` sets the intra-op threads (None = torch's thread count, so one setting governs
    both runtimes). ``MapFileError`` naming the file when it is missing or not a valid model.
    """
    import onnxruntime as ort

    path = Path(path)
    if not path.is_file():
        raise MapFileError(f"{path}: ONNX model not found")
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = int(threads or torch.get_num_threads())
    opts.log_severity_level = 3
    # no busy-waiting between runs: torch runs on the same cores right after each call
    opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
    wanted = ("CUDAExecutionProvider", "CPUExecutionProvider")
    providers = [p for p in wanted if p in ort.get_available_providers()]
    try:
        return ort.InferenceSession(str(path), opts, providers=providers)
    except Exception as exc:  # onnxruntime raises its own exception types
        first = str(exc).strip().splitlines()[0][:200] if str(exc).strip() else type(exc).__name__
        raise MapFileError(f"{path}: not a readable ONNX model ({first})") from None


def model_metadata(session) -> dict[str, str]:
    """The model's ``metadata_props`` (string → string)."""
    return dict(session.get_modelmeta().custom_metadata_map)


def spec_from_metadata(meta: dict[str, str], base: OnnxInputSpec | None = None) -> OnnxInputSpec:
    """``base`` (default: the defaults) updated with the ``evmap.*`` keys of ``meta``."""
    spec = base or OnnxInputSpec()
    changes: dict = {}
    for key in ("input_kind", "layout", "color", "output", "evidence"):
        if f"evmap.{key}" in meta:
            changes[key] = meta[f"evmap.{key}"]
    if "evmap.scale" in meta:
        changes["scale"] = float(meta["evmap.scale"])
    for key in ("mean", "std"):
        if f"evmap.{key}" in meta:
            changes[key] = tuple(float(v) for v in json.loads(meta[f"evmap.{key}"]))
    return replace(spec, **changes)


def read_class_names(path: str | Path) -> tuple[str, ...]:
    """Class names from a text file: one per line (blank lines and ``#`` comments skipped)."""
    p = Path(path)
    try:
        lines = p.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise MapFileError(f"{p}: cannot read class names ({type(exc).__name__})") from None
    names = tuple(s.strip() for s in lines if s.strip() and not s.strip().startswith("#"))
    if not names:
        raise MapFileError(f"{p}: no class names")
    if len(set(names)) != len(names):
        raise MapFileError(f"{p}: repeated class names")
    return names


def _static_hw(shape, layout: str) -> tuple[int, int] | None:
    h, w = (shape[2], shape[3]) if layout == "nchw" else (shape[1], shape[2])
    return (h, w) if isinstance(h, int) and isinstance(w, int) and h > 0 and w > 0 else None


class OnnxLogits(nn.Module):
    """An ONNX segmentation network as a logit module: ``(B, C, H, W)`` evmap input (RGB in
    ``[0, 1]``, or a range image) → logits ``(B, K, H, W)`` at the input size.

    Args:
        path: the ``.onnx`` file.
        spec: how to feed it (see :class:`OnnxInputSpec`).
        threads: onnxruntime intra-op threads (None = torch's).
        session: an onnxruntime session of ``path`` already made (None = make one).
    """

    def __init__(self, path: str | Path, spec: OnnxInputSpec, threads: int | None = None,
                 session=None) -> None:  # fmt: skip
        super().__init__()
        self.path, self.spec = Path(path), spec.check(str(path))
        self.session = session if session is not None else make_session(path, threads)
        inputs, outputs = self.session.get_inputs(), self.session.get_outputs()
        if len(inputs) != 1:
            raise MapFileError(f"{path}: expected one input tensor, found {len(inputs)}")
        self.input_name = inputs[0].name
        shape = inputs[0].shape
        if len(shape) != 4:
            raise MapFileError(f"{path}: expected a 4-D image input, found shape {shape}")
        c = shape[1] if spec.layout == "nchw" else shape[3]
        if isinstance(c, int) and c != INPUT_CHANNELS[spec.input_kind]:
            raise MapFileError(
                f"{path}: the model takes {c} channels, input kind {spec.input_kind!r} has "
                f"{INPUT_CHANNELS[spec.input_kind]} (layout {spec.layout})"
            )
        self.size = _static_hw(shape, spec.layout)
        """``(H, W)`` the model was exported at, or None (any size)."""
        self.output_name = outputs[0].name
        k = outputs[0].shape[1 if spec.layout == "nchw" else -1]
        self.num_classes = k if isinstance(k, int) else None
        self.register_buffer("mean", torch.tensor(spec.mean).reshape(1, -1, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(spec.std).reshape(1, -1, 1, 1), persistent=False)

    def preprocess(self, x: torch.Tensor) -> np.ndarray:
        """The network's input array for evmap input ``x (B, C, H, W)``."""
        x = x.float()
        if self.size is not None and tuple(x.shape[-2:]) != self.size:
            x = F.interpolate(x, size=self.size, mode="bilinear", align_corners=False)
        if self.spec.input_kind == "rgb" and self.spec.color == "bgr":
            x = x[:, [2, 1, 0]]
        z = (x * self.spec.scale - self.mean) / self.std
        if self.spec.layout == "nhwc":
            z = z.permute(0, 2, 3, 1)
        return np.ascontiguousarray(z.cpu().numpy(), dtype=np.float32)

    def _run(self, z: np.ndarray) -> torch.Tensor:
        """Logits ``(B, K, h, w)`` the model returns for its input array ``z``."""
        out = np.concatenate(
            [self.session.run([self.output_name], {self.input_name: z[i : i + 1]})[0]
             for i in range(len(z))]
        )  # fmt: skip
        y = torch.from_numpy(out).float()
        if self.spec.layout == "nhwc" and y.ndim == 4:
            y = y.permute(0, 3, 1, 2)
        if y.ndim != 4:
            raise ValueError(
                f"{self.path}: the model returned shape {tuple(out.shape)}, expected 4-D"
            )
        if self.spec.output == "probabilities":
            y = probabilities_to_logits(y, dim=1)
        return y

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        size = x.shape[-2:]
        y = self._run(self.preprocess(x)).to(x.device)
        if tuple(y.shape[-2:]) != tuple(size):
            y = F.interpolate(y, size=tuple(size), mode="bilinear", align_corners=False)
        return y


class OnnxGridLogits(OnnxLogits):
    """:class:`OnnxLogits` that also give their scores on the grid the file computes them on
    (``scores``: ``(B, K, h, w)`` at the file's fixed input size), so that
    ``EvidentialSegmenter.coarse_evidence`` reads them there instead of at every pixel."""

    def scores(self, x: torch.Tensor) -> torch.Tensor:
        """Logits ``(B, K, h, w)`` on the file's grid (the input's size for a dynamic file)."""
        return self._run(self.preprocess(x)).to(x.device) if self.size is not None else self(x)


def probabilities_to_logits(p: torch.Tensor, dim: int = -1) -> torch.Tensor:
    """Centred log-probabilities ``log p − mean log p`` along ``dim`` (p clipped to ``PROB_FLOOR``)."""
    lp = torch.log(p.clamp_min(PROB_FLOOR))
    return lp - lp.mean(dim, keepdim=True)


def load_onnx_segmenter(
    path: str | Path,
    class_names: tuple[str, ...] | None = None,
    overrides: dict | None = None,
    threads: int | None = None,
    grid: bool = False,
) -> tuple[EvidentialSegmenter, tuple[str, ...], float, list[str]]:
    """An ONNX segmentation network as an evidential segmenter.

    Args:
        path: the ``.onnx`` file.
        class_names: names of the K outputs (None = the model's ``evmap.classes`` metadata).
        overrides: :class:`OnnxInputSpec` fields given by the user (None values skipped); they win
            over the model's metadata.
        threads: onnxruntime intra-op threads.
        grid: coarse evidence on the file's own output grid (:class:`OnnxGridLogits`; the
            presets) instead of at every pixel.

    Returns:
        ``(segmenter, class names, temperature, notes)``: the temperature is the model's
        ``evmap.temperature`` (1 without), notes are warnings for the run's log.
    """
    session = make_session(path, threads)  # one load: its metadata says how to feed it
    meta = model_metadata(session)
    spec = spec_from_metadata(meta)
    notes: list[str] = []
    given = {k: v for k, v in (overrides or {}).items() if v is not None}
    if not any(k.startswith("evmap.") for k in meta) and not given.keys() - {"evidence"}:
        notes.append(
            f"{path}: no evmap metadata; feeding RGB, NCHW, [0, 1] with ImageNet mean/std and "
            "reading logits (set the --onnx-* options if the network wants otherwise)"
        )
    spec = replace(spec, **given)
    logits = (OnnxGridLogits if grid else OnnxLogits)(path, spec, threads, session)
    k = logits.num_classes
    if class_names is None and "evmap.classes" in meta:
        class_names = tuple(json.loads(meta["evmap.classes"]))
    if class_names is None:
        if k is None:
            raise MapFileError(
                f"{path}: the class count is dynamic; give the class names (--classes)"
            )
        class_names = tuple(f"class_{i}" for i in range(k))
        notes.append(
            f"{path}: no class names given (--classes); calling them class_0 … class_{k - 1}"
        )
    if k is not None and k != len(class_names):
        raise MapFileError(
            f"{path}: the model has {k} outputs but {len(class_names)} class names are given"
        )
    temperature = float(meta.get("evmap.temperature", 1.0))
    seg = EvidentialSegmenter(logits, len(class_names), spec.evidence, spec.input_kind)
    return seg.eval(), tuple(class_names), temperature, notes


class OnnxAlphaNet(nn.Module):
    """An α-Net exported by :func:`evmap.perception.onnx_export.export_alpha_net`:
    ``(B, C, H, W)`` input (and evidence ``(B, K, H, W)`` when it uses it) → α ``(B, H, W)``."""

    def __init__(self, path: str | Path, threads: int | None = None) -> None:
        super().__init__()
        self.path = Path(path)
        self.session = make_session(path, threads)
        meta = model_metadata(self.session)
        if meta.get("evmap.kind") != "alpha":
            raise MapFileError(f"{path}: not an evmap alpha-net ONNX model (evmap.kind != alpha)")
        self.names = [i.name for i in self.session.get_inputs()]
        self.uses_evidence = len(self.names) == 2
        self.size = _static_hw(self.session.get_inputs()[0].shape, "nchw")

    def forward(self, x: torch.Tensor, evidence: torch.Tensor | None = None) -> torch.Tensor:
        size = x.shape[-2:]
        if self.size is not None and tuple(size) != self.size:
            x = F.interpolate(x.float(), size=self.size, mode="bilinear", align_corners=False)
            if evidence is not None:
                evidence = F.interpolate(
                    evidence.float(), size=self.size, mode="bilinear", align_corners=False
                )
        outs = []
        for i in range(len(x)):
            feed = {self.names[0]: x[i : i + 1].float().cpu().numpy()}
            if self.uses_evidence:
                if evidence is None:
                    raise ValueError(f"{self.path}: this alpha-net needs the segmenter's evidence")
                feed[self.names[1]] = evidence[i : i + 1].float().cpu().numpy()
            outs.append(self.session.run(None, feed)[0])
        a = torch.from_numpy(np.concatenate(outs)).to(x.device).float()
        if tuple(a.shape[-2:]) != tuple(size):
            a = F.interpolate(a[:, None], size=tuple(size), mode="bilinear", align_corners=False)[
                :, 0
            ]
        return a.clamp(0, 1)


def cache_dir() -> Path:
    """Where exported models are kept: ``$EVMAP_CACHE_DIR``, else ``~/.cache/evmap/onnx``."""
    import os

    root = os.environ.get("EVMAP_CACHE_DIR")
    return Path(root) if root else Path.home() / ".cache" / "evmap" / "onnx"


def module_digest(module: nn.Module) -> str:
    """A digest of a module's class, structure (``repr``: every submodule's settings, e.g. an
    :class:`~evmap.perception.alpha_net.OperatingPoint`'s scale and shift) and weights (names,
    shapes, values)."""
    import hashlib

    h = hashlib.sha256(type(module).__qualname__.encode())
    h.update(repr(module).encode())
    for name, t in module.state_dict().items():
        h.update(name.encode())
        h.update(str(tuple(t.shape)).encode())
        h.update(t.detach().cpu().contiguous().numpy().tobytes())
    h.update(torch.__version__.encode())
    return h.hexdigest()[:20]


POOLED_FORMAT: Final[int] = 1
"""Version of the pooled α tail's graph (:mod:`evmap.perception.alpha_features`) in the names of
its cached exports: a change of that code gets a fresh file (the digest names the weights)."""


class OnnxAccelerated(nn.Module):
    """A torch network run by onnxruntime: exported once per input size into :func:`cache_dir`
    (atomic writes; a later run reuses the file), the torch module kept as the fallback.

    ``forward`` has the wrapped module's signature for image networks ``net(x)`` and α-Nets
    (``net(x, evidence)`` when ``uses_evidence``). When the export fails (an operator onnxruntime
    lacks, no ``onnxscript``), the torch module runs and ``notes`` says why.

    Args:
        net: a logit network ``(B, C, H, W) → (B, K, H, W)`` or an α-Net ``→ (B, H, W)``.
        role: ``segmenter`` or ``alpha``.
        num_classes: K (α-Nets that read the evidence are exported with a K-channel input).
    """

    def __init__(
        self, net: nn.Module, role: str, num_classes: int = 0, threads: int | None = None
    ) -> None:
        super().__init__()
        if role not in ("segmenter", "alpha"):
            raise ValueError(f"unknown role {role!r}")
        self.net, self.role, self.k, self.threads = net.eval(), role, num_classes, threads
        self.uses_evidence = bool(getattr(net, "uses_evidence", False))
        self.digest = module_digest(net)
        self.sessions: dict[tuple[int, int], nn.Module | None] = {}
        self.notes: list[str] = []
        # an image α-Net of context nets: its statistics compiled, the rest in onnxruntime
        from .alpha_features import split_alpha

        self.pooled = split_alpha(net) if role == "alpha" and not self.uses_evidence else None
        self.pooled_sessions: dict[tuple[int, int], object] = {}

    def _runner(self, x: torch.Tensor, features: bool = False) -> nn.Module | None:
        size = (int(x.shape[-2]), int(x.shape[-1]))
        key = (*size, "features") if features else size
        if key not in self.sessions:
            role = f"{self.role}-features" if features else self.role
            path = cache_dir() / f"{role}-{self.digest}-{size[0]}x{size[1]}.onnx"
            try:
                if not path.is_file():
                    from .onnx_export import export_alpha_net, export_logits

                    if features:  # the α-Net behind its evidence features: image + 2 channels
                        export_alpha_net(self.net.inner, path, size, 0, int(x.shape[1]))
                    elif self.role == "alpha":
                        export_alpha_net(self.net, path, size, self.k, int(x.shape[1]))
                    else:
                        export_logits(self.net, path, size, int(x.shape[1]))
                spec = OnnxInputSpec(
                    input_kind="range" if x.shape[1] == 5 else "rgb",
                    mean=(0.0,) * int(x.shape[1]), std=(1.0,) * int(x.shape[1]),
                )  # fmt: skip
                runner = (
                    OnnxAlphaNet(path, self.threads)
                    if self.role == "alpha"
                    else OnnxLogits(path, spec, self.threads)
                )
            except Exception as exc:  # export or runtime failure: keep the torch module
                self._not_used(size, exc)
                runner = None
            self.sessions[key] = runner
        return self.sessions[key]

    def _not_used(self, size: tuple[int, int], exc: Exception) -> None:
        """Note, once per size, why onnxruntime does not run the net at ``size`` (torch does)."""
        first = (str(exc).strip().splitlines() or [type(exc).__name__])[0][:160]
        self.notes.append(f"onnxruntime not used for the {self.role} at {size}: {first}")

    def from_features(self, x: torch.Tensor, features: torch.Tensor) -> torch.Tensor:
        """α of an evidence-reading α-Net from the image and its evidence features
        (:meth:`evmap.perception.alpha_net.EvidenceAlphaNet.from_features`)."""
        xf = torch.cat([x, features.to(x.dtype)], 1)
        runner = self._runner(xf, features=True) if x.device.type == "cpu" else None
        return runner(xf) if runner is not None else self.net.from_features(x, features)

    def _pooled_session(self, size: tuple[int, int]):
        """The onnxruntime session of :attr:`pooled` for images of ``size``, or None (the torch
        tail runs; the export's failure is in :attr:`notes`)."""
        if size not in self.pooled_sessions:
            path = cache_dir() / f"alpha-pooled{POOLED_FORMAT}-{self.digest}-{size[0]}x{size[1]}.onnx"
            try:
                if not path.is_file():
                    from .onnx_export import export_pooled_alpha

                    export_pooled_alpha(self.pooled, path, size)
                session = make_session(path, self.threads)
            except Exception as exc:  # export or runtime failure: keep the torch tail
                self._not_used(size, exc)
                session = None
            self.pooled_sessions[size] = session
        return self.pooled_sessions[size]

    def _pooled_alpha(self, x: torch.Tensor) -> torch.Tensor:
        """α ``(B, H, W)`` of ``x`` by the compiled statistics and the pooled tail."""
        from .alpha_features import pooled_statistics

        size = (int(x.shape[-2]), int(x.shape[-1]))
        return self.alpha_from_pooled(pooled_statistics(x, self.pooled.plan), size)

    def alpha_from_pooled(self, pooled: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
        """α ``(B, H, W)`` of images of ``size`` from their pooled statistics (:attr:`pooled`'s
        input), by the onnxruntime tail where it runs."""
        session = self._pooled_session(size)
        if session is None:
            return self.pooled(pooled, size).clamp(0, 1)
        name = session.get_inputs()[0].name
        outs = [session.run(None, {name: pooled[i : i + 1].numpy()})[0] for i in range(len(pooled))]
        return torch.from_numpy(np.concatenate(outs)).float().clamp(0, 1)

    def forward(self, x: torch.Tensor, evidence: torch.Tensor | None = None) -> torch.Tensor:
        if self.pooled is not None and x.device.type == "cpu" and x.shape[1] == 3:
            return self._pooled_alpha(x)
        runner = self._runner(x) if x.device.type == "cpu" else None
        if self.role == "alpha":
            from .alpha_net import predict_alpha

            return (
                runner(x, evidence) if runner is not None else predict_alpha(self.net, x, evidence)
            )
        return runner(x) if runner is not None else self.net(x)
