"""TFLite segmentation networks through LiteRT (``ai-edge-litert``) as evidential segmenters.

Any ``.tflite`` segmentation model: its input tensor's shape, layout and quantisation are read
from the model; the frame is resized to the input size (bilinear), normalised to what the model
expects (``(pixel − mean) / std``, MobileNet's ``127.5 / 127.5`` unless told) and quantised with
the input's own scale and zero point. The per-class scores are taken from a named tensor, or found
as the input of the model's ``ARG_MAX`` (then followed back through resizes to the grid the network
computes them on), and dequantised with that tensor's scale and zero point; evmap resizes them to
the frame. Intermediate tensors are not kept by LiteRT, so the graph is *cut* there: the model is
rewritten (in memory) with only the operators the scores need and the scores as its one output —
the upsampling and arg-max the model would do after them never run.

Runs on LiteRT's CPU kernels with XNNPACK and the process's thread budget (torch's thread count).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Final

import numpy as np
import torch
import torch.nn.functional as F
from evmap.mapping.map_files import MapFileError
from torch import nn

from .segmenter import EvidentialSegmenter

MOBILENET_MEAN: Final[tuple[float, float, float]] = (127.5, 127.5, 127.5)
MOBILENET_STD: Final[tuple[float, float, float]] = (127.5, 127.5, 127.5)
"""Default normalisation, in pixel units (0–255): maps pixels to [−1, 1] (MobileNet / DeepLab)."""
FITS: Final[tuple[str, ...]] = ("stretch", "pad")
"""How a frame meets the network's fixed input size: ``stretch`` (resized to it, whatever its
aspect) or ``pad`` (resized by one factor to fit, centred on a canvas of the normalisation's zero
value; the scores of the canvas are cut away again, so the grid covers the frame alone)."""


def fit_box(frame_hw: tuple[int, int], input_hw: tuple[int, int], fit: str) -> tuple[int, int, int, int]:
    """``(top, left, height, width)`` of the frame inside the network's input (input pixels)."""
    (h, w), (hn, wn) = frame_hw, input_hw
    if fit == "stretch":
        return 0, 0, hn, wn
    if fit != "pad":
        raise ValueError(f"unknown input fit {fit!r}, expected one of {FITS}")
    s = min(hn / h, wn / w)
    nh, nw = min(hn, max(1, round(h * s))), min(wn, max(1, round(w * s)))
    return (hn - nh) // 2, (wn - nw) // 2, nh, nw


def crop_scores(y: torch.Tensor, box: tuple[int, int, int, int], input_hw: tuple[int, int]) -> torch.Tensor:
    """The part ``(B, K, oh, ow)`` of scores ``y (B, K, hg, wg)`` (computed on the whole input
    of size ``input_hw``) that lies over ``box``, at the grid's own density: cell centres sampled
    bilinearly (``align_corners=False``: the grid's cells tile the input)."""
    top, left, nh, nw = box
    (hn, wn), (hg, wg) = input_hw, y.shape[-2:]
    if (top, left, nh, nw) == (0, 0, hn, wn):
        return y
    oh, ow = max(1, round(nh * hg / hn)), max(1, round(nw * wg / wn))
    py = top + (torch.arange(oh, dtype=torch.float32) + 0.5) * nh / oh
    px = left + (torch.arange(ow, dtype=torch.float32) + 0.5) * nw / ow
    gy, gx = torch.meshgrid(py / hn * 2 - 1, px / wn * 2 - 1, indexing="ij")
    grid = torch.stack([gx, gy], -1)[None].expand(y.shape[0], oh, ow, 2)
    return F.grid_sample(y, grid, mode="bilinear", padding_mode="border", align_corners=False)


def _litert(module: str):
    """``ai_edge_litert.<module>``, or one line saying how to install LiteRT."""
    import importlib

    try:
        return importlib.import_module(f"ai_edge_litert.{module}")
    except ImportError:  # pragma: no cover - a dependency
        raise MapFileError("LiteRT is not installed: pip install ai-edge-litert") from None


@dataclass(frozen=True)
class TensorInfo:
    """One tensor of the model's (first) subgraph."""

    index: int
    name: str
    shape: tuple[int, ...]
    dtype: str
    scale: float
    zero_point: int


class TFLiteGraph:
    """The parsed graph of a ``.tflite`` file: tensors, operators and their producers.

    Raises:
        MapFileError: the file is missing, unreadable or not a TFLite model (one line naming it).
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        try:
            data = self.path.read_bytes()
        except OSError as exc:
            raise MapFileError(
                f"{self.path}: cannot read the TFLite model ({exc.strerror or exc})"
            ) from None
        if len(data) < 8 or data[4:8] != b"TFL3":
            raise MapFileError(f"{self.path}: not a TFLite model (no TFL3 identifier)")
        schema = _litert("schema_py_generated")
        try:
            self.model = schema.ModelT.InitFromPackedBuf(bytearray(data), 0)
            sub = self.model.subgraphs[0]
            self.ops = list(sub.operators or [])
            self.tensors = list(sub.tensors or [])
        except Exception as exc:  # flatbuffers raises struct/index errors on a corrupt file
            raise MapFileError(
                f"{self.path}: corrupt TFLite model ({type(exc).__name__})"
            ) from None
        self.inputs = [int(i) for i in sub.inputs]
        self.outputs = [int(i) for i in sub.outputs]
        codes = self.model.operatorCodes or []
        self.op_codes = [max(int(codes[op.opcodeIndex].builtinCode),
                             int(codes[op.opcodeIndex].deprecatedBuiltinCode)) for op in self.ops]  # fmt: skip
        self.producer = {
            int(t): i
            for i, op in enumerate(self.ops)
            for t in (op.outputs if op.outputs is not None else [])
        }
        self.builtin = schema.BuiltinOperator
        self._type_names = {
            v: k.lower() for k, v in vars(schema.TensorType).items() if not k.startswith("_")
        }

    def info(self, index: int) -> TensorInfo:
        t = self.tensors[index]
        q = t.quantization
        scale = float(q.scale[0]) if q is not None and q.scale is not None and len(q.scale) else 0.0
        zp = (
            int(q.zeroPoint[0])
            if q is not None and q.zeroPoint is not None and len(q.zeroPoint)
            else 0
        )
        name = t.name.decode() if isinstance(t.name, bytes) else str(t.name)
        shape = tuple(int(s) for s in (t.shape if t.shape is not None else []))
        return TensorInfo(index, name, shape, self._type_names.get(t.type, str(t.type)), scale, zp)

    def find(self, name: str) -> TensorInfo | None:
        """The tensor called ``name``, else one whose fused name (``a;b;c``) starts with
        ``name;`` (a 4-D one first: a layer's bias may share its name's first part)."""
        infos = [self.info(i) for i in range(len(self.tensors))]
        exact = [t for t in infos if t.name == name]
        fused = sorted((t for t in infos if t.name.split(";")[0] == name),
                       key=lambda t: len(t.shape) != 4)  # fmt: skip
        return (exact + fused)[0] if exact or fused else None

    def scores(self, num_classes: int | None, name: str | None = None) -> TensorInfo:
        """The per-class score tensor (``(1, h, w, K)``, TFLite's channels-last layout):
        ``name``'s, else the input of the last ``ARG_MAX`` followed back through resizes that
        keep the channels, else the one 4-D output.

        Raises:
            MapFileError: no such tensor, not 4-D, or its channels are not ``num_classes``.
        """
        if name:
            info = self.find(name)
            if info is None:
                raise MapFileError(f"{self.path}: no tensor named {name!r} (--tflite-scores)")
            return self._check_scores(info, num_classes, f"tensor {name!r}")
        argmax = [i for i, c in enumerate(self.op_codes) if c == self.builtin.ARG_MAX]
        if argmax:
            info = self.info(int(self.ops[argmax[-1]].inputs[0]))
            resizes = (self.builtin.RESIZE_BILINEAR, self.builtin.RESIZE_NEAREST_NEIGHBOR)
            while (
                info.index in self.producer and self.op_codes[self.producer[info.index]] in resizes
            ):
                before = self.info(int(self.ops[self.producer[info.index]].inputs[0]))
                if len(before.shape) != 4 or before.shape[-1] != info.shape[-1]:
                    break
                info = before  # evmap resizes the scores itself, from the grid they come on
            return self._check_scores(info, num_classes, f"the ArgMax input {info.name!r}")
        outs = [self.info(i) for i in self.outputs if len(self.info(i).shape) == 4]
        if len(outs) == 1:
            return self._check_scores(outs[0], num_classes, f"the output {outs[0].name!r}")
        raise MapFileError(
            f"{self.path}: no usable class scores (no ArgMax, {len(outs)} 4-D outputs); name the "
            "score tensor with --tflite-scores"
        )

    def _check_scores(self, info: TensorInfo, k: int | None, what: str) -> TensorInfo:
        if len(info.shape) != 4:
            raise MapFileError(f"{self.path}: {what} has shape {info.shape}, not 4-D class scores")
        if k is not None and info.shape[-1] != k:
            raise MapFileError(
                f"{self.path}: {what} has {info.shape[-1]} channels but {k} class names are given"
            )
        if info.dtype not in ("float32", "int8", "uint8", "int16"):
            raise MapFileError(f"{self.path}: {what} holds {info.dtype}, not class scores")
        return info

    def cut(self, tensor: int) -> bytes:
        """The model rewritten to compute only ``tensor``, its one output (a ``.tflite`` buffer)."""
        import flatbuffers

        need: set[int] = set()
        stack = [tensor]
        while stack:
            t = stack.pop()
            op = self.producer.get(t)
            if op is not None and op not in need:
                need.add(op)
                stack.extend(int(x) for x in self.ops[op].inputs if x >= 0)
        sub = self.model.subgraphs[0]
        sub.operators = [op for i, op in enumerate(self.ops) if i in need]
        sub.outputs = [tensor]
        builder = flatbuffers.Builder(1 << 20)
        builder.Finish(self.model.Pack(builder), file_identifier=b"TFL3")
        sub.operators, sub.outputs = self.ops, self.outputs  # the parsed graph stays as read
        return bytes(builder.Output())


def input_lut(info: TensorInfo, mean, std) -> np.ndarray | None:
    """``(3, 256)`` table from pixel value to the quantised input per channel, or None for a
    float input.

    The exact quantised value of a pixel ``p`` is ``v = (p − mean) / std / scale + zero_point``.
    Quantised image models are built to take the raw bytes (``q = p`` for a uint8 input,
    ``p − 128`` for int8), and with the usual ``127.5 / 127.5`` normalisation ``v`` lies exactly
    half a step from them (scale ``1/127.5``, zero point 127: ``v = p − ½``); the scale stored as
    float32 then puts ``v`` a hair above the tie for some pixels and below it for others, which
    would map two neighbouring pixels to one value. So: where the raw bytes lie within half a step
    of ``v`` for every pixel (up to float32 error) the table is the raw bytes; otherwise
    ``q = clip(⌊v + ½⌋)``, a near-tie counted as a tie (half up)."""
    if info.dtype == "float32":
        return None
    lo, hi = {"uint8": (0, 255), "int8": (-128, 127), "int16": (-32768, 32767)}[info.dtype]
    if not info.scale > 0:
        raise MapFileError(f"input {info.name!r} is {info.dtype} without a quantisation scale")
    tol = 1e-4  # of a step: float32 scales are off by < 1e-7 relative
    p = np.arange(256, dtype=np.float64)[None]
    real = (p - np.asarray(mean, np.float64)[:, None]) / np.asarray(std, np.float64)[:, None]
    v = real / info.scale + info.zero_point
    raw = p + {"uint8": 0, "int8": -128, "int16": 0}[info.dtype]
    if info.dtype != "int16" and np.abs(v - raw).max() <= 0.5 + tol:
        q = np.broadcast_to(raw, v.shape)
    else:
        q = np.clip(np.floor(v + 0.5 + tol), lo, hi)
    return q.astype({"uint8": np.uint8, "int8": np.int8, "int16": np.int16}[info.dtype])


class TFLiteLogits(nn.Module):
    """A TFLite segmentation network as a logit module: RGB ``(B, 3, H, W)`` in ``[0, 1]`` →
    dequantised scores ``(B, K, H, W)`` at the input size.

    Args:
        path: the ``.tflite`` file.
        num_classes: K (checked against the score tensor; None = take the model's).
        scores: the score tensor's name (None = found, see :meth:`TFLiteGraph.scores`).
        threads: LiteRT threads (None = torch's thread count).
        mean, std: per-channel normalisation in pixel units (see module doc).
        fit: how a frame meets the input size, one of :data:`FITS`.
    """

    def __init__(self, path: str | Path, num_classes: int | None = None, scores: str | None = None,
                 threads: int | None = None, mean=MOBILENET_MEAN, std=MOBILENET_STD,
                 fit: str = "stretch") -> None:  # fmt: skip
        super().__init__()
        fit_box((1, 1), (1, 1), fit)  # an unknown fit fails before the model is read
        self.fit = fit
        graph = TFLiteGraph(path)
        self.path = graph.path
        if len(graph.inputs) != 1:
            raise MapFileError(f"{path}: expected one input tensor, found {len(graph.inputs)}")
        inp = graph.info(graph.inputs[0])
        if len(inp.shape) != 4 or 3 not in (inp.shape[1], inp.shape[3]):
            raise MapFileError(
                f"{path}: expected a (1, H, W, 3) or (1, 3, H, W) image input, found {inp.shape}"
            )
        self.nchw = inp.shape[1] == 3 and inp.shape[3] != 3
        self.size = (inp.shape[2], inp.shape[3]) if self.nchw else (inp.shape[1], inp.shape[2])
        self.score_info = graph.scores(num_classes, scores)
        self.num_classes = self.score_info.shape[-1]
        self.lut = input_lut(inp, mean, std)
        # the usual uint8 input takes the pixel values as they are: no table to look up
        self.identity_lut = self.lut is not None and bool(
            (self.lut.astype(np.int64) == np.arange(256)).all()
        )
        self.mean = np.asarray(mean, np.float32)
        self.std = np.asarray(std, np.float32)
        self.input_dtype = inp.dtype
        interpreter = _litert("interpreter").Interpreter
        try:
            self.interpreter = interpreter(model_content=graph.cut(self.score_info.index),
                                           num_threads=int(threads or torch.get_num_threads()))  # fmt: skip
            self.interpreter.allocate_tensors()
        except (ValueError, RuntimeError) as exc:
            first = (str(exc).strip().splitlines() or [type(exc).__name__])[0][:200]
            raise MapFileError(f"{path}: LiteRT cannot run the model ({first})") from None
        self.input_index = self.interpreter.get_input_details()[0]["index"]
        self.output_index = self.interpreter.get_output_details()[0]["index"]
        s = self.score_info
        self.out_scale = s.scale if s.dtype != "float32" and s.scale > 0 else 1.0
        self.out_zero = s.zero_point if s.dtype != "float32" else 0

    def extra_repr(self) -> str:
        return (f"{self.path.name}, input {self.size} {self.input_dtype}, scores "
                f"{self.score_info.name.split(';')[0]!r}, fit {self.fit}")  # fmt: skip

    reads_pixels = True
    """:meth:`scores` also takes the 8-bit pixels ``x`` was made from (no conversion back)."""

    def quantised_input(self, x: torch.Tensor, pixels: np.ndarray | None = None) -> np.ndarray:
        """The model's input ``(1, H, W, 3)`` (or NCHW) for one image ``x (1, 3, h, w)`` in [0, 1]
        (``pixels``: the ``(h, w, 3)`` uint8 RGB that ``x`` is ``/ 255`` of, read instead of ``x``).

        The frame is resized as 8-bit pixels by Pillow (bilinear, fixed-point arithmetic): a
        quantised network turns a one-level change of a pixel into a visible change of its
        scores, so the resize must give the same pixels whatever torch's thread count (torch's
        float resize does not, and one worker's map would then differ from two workers')."""
        if pixels is not None:
            pix = np.ascontiguousarray(pixels, np.uint8)
        else:
            pix = (x[0].float() * 255.0).round_().clamp_(0, 255).to(torch.uint8)
            pix = pix.permute(1, 2, 0).contiguous().numpy()  # (h, w, 3) uint8
        top, left, nh, nw = fit_box(pix.shape[:2], self.size, self.fit)
        if pix.shape[:2] != (nh, nw):
            from PIL import Image

            pix = np.asarray(Image.fromarray(pix).resize((nw, nh), Image.Resampling.BILINEAR))
        if (nh, nw) != self.size:  # pad: the canvas takes the value the network sees as 0
            canvas = np.empty((*self.size, 3), np.uint8)
            canvas[:] = np.clip(np.round(self.mean), 0, 255).astype(np.uint8)
            canvas[top : top + nh, left : left + nw] = pix
            pix = canvas
        if self.identity_lut:
            z = pix
        elif self.lut is None:
            z = (pix.astype(np.float32) - self.mean) / self.std
        else:
            z = self.lut[np.arange(3), pix]  # (H, W, 3): each channel through its own table
        return np.ascontiguousarray(z.transpose(2, 0, 1)[None] if self.nchw else z[None])

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Scores ``(B, K, H, W)`` at the input's size (bilinear from :meth:`scores`)."""
        y = self.scores(x)
        if tuple(y.shape[-2:]) != tuple(x.shape[-2:]):
            y = F.interpolate(y, size=tuple(x.shape[-2:]), mode="bilinear", align_corners=False)
        return y

    def scores(self, x: torch.Tensor, pixels: np.ndarray | None = None) -> torch.Tensor:
        """Dequantised scores ``(B, K, h, w)`` on the grid the model computes them on
        (``pixels``: the ``(B, h, w, 3)`` uint8 RGB of ``x``, see :meth:`quantised_input`)."""
        if pixels is not None and tuple(pixels.shape) != (len(x), *x.shape[-2:], 3):
            raise ValueError(f"pixels {tuple(pixels.shape)} do not match the input {tuple(x.shape)}")
        outs = []
        for i in range(len(x)):
            pix = None if pixels is None else pixels[i]
            self.interpreter.set_tensor(self.input_index, self.quantised_input(x[i : i + 1], pix))
            self.interpreter.invoke()
            q = self.interpreter.get_tensor(self.output_index)
            outs.append((q.astype(np.float32) - self.out_zero) * np.float32(self.out_scale))
        y = torch.from_numpy(np.concatenate(outs)).permute(0, 3, 1, 2)
        y = crop_scores(y, fit_box(tuple(x.shape[-2:]), self.size, self.fit), self.size)
        return y.to(x.device)


def load_tflite_segmenter(path: str | Path, class_names: tuple[str, ...] | None,
                          scores: str | None = None, evidence: str = "exp",
                          threads: int | None = None, mean=MOBILENET_MEAN, std=MOBILENET_STD,
                          fit: str = "stretch") -> tuple[EvidentialSegmenter, tuple[str, ...], list[str]]:  # fmt: skip
    """A TFLite network as an evidential segmenter: ``(segmenter, class names, notes)``;
    ``mean``, ``std``, ``fit``: the input normalisation in pixel units and how a frame meets the
    input size (:class:`TFLiteLogits`).

    Raises:
        MapFileError: file, graph, score tensor or class count problems (one line naming the file).
    """
    logits = TFLiteLogits(path, len(class_names) if class_names else None, scores, threads, mean, std, fit)
    notes = []
    if not class_names:
        class_names = tuple(f"class_{i}" for i in range(logits.num_classes))
        notes.append(
            f"{path}: no class names given (--classes); calling them class_0 … class_{logits.num_classes - 1}"
        )
    seg = EvidentialSegmenter(logits, len(class_names), evidence, "rgb")
    return seg.eval(), tuple(class_names), notes
