"""The LiteRT segmenter on hand-made TFLite graphs (values computed by hand), the ADE20K preset's
resolution and errors, and ``auto``'s choice of segmenter."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from evmap.mapping.map_files import MapFileError

schema = pytest.importorskip("ai_edge_litert.schema_py_generated")

# A 1x1 convolution: scores_k = Σ_c W[k, c]·x_c + b_k at every pixel, x = the model's real input
W = np.array([[1.0, 0.0, 0.0], [0.0, 2.0, 0.0], [-1.0, -1.0, 1.0], [0.5, 0.5, 0.5]], np.float32)
B = np.array([0.0, -0.5, 0.25, 0.0], np.float32)
IN_Q = (1 / 127.5, 127)  # uint8 input: real = (q − 127)/127.5
OUT_Q = (0.05, 3)  # int8 scores: real = 0.05·(q − 3)


def tiny_model(path, quantised: bool, h: int = 4, w: int = 4, argmax: bool = True) -> None:
    """``input (1, h, w, 3)`` [→ DEQUANTIZE] → CONV_2D 1×1 (W, B) [→ QUANTIZE int8] = scores
    ``(1, h, w, 4)`` [→ DEQUANTIZE → RESIZE_BILINEAR ×2 → ARG_MAX] written to ``path``."""
    import flatbuffers

    S = schema
    buffers = [S.BufferT()]

    def buffer(arr=None):
        b = S.BufferT()
        if arr is not None:
            b.data = list(np.ascontiguousarray(arr).tobytes())
        buffers.append(b)
        return len(buffers) - 1

    tensors = []

    def tensor(name, shape, ttype, data=None, q=None):
        t = S.TensorT()
        t.name, t.shape, t.type = name, list(shape), ttype
        t.buffer = buffer(data)
        if q is not None:
            qp = S.QuantizationParametersT()
            qp.scale, qp.zeroPoint = [float(q[0])], [int(q[1])]
            t.quantization = qp
        tensors.append(t)
        return len(tensors) - 1

    codes, ops = [], []

    def op(code, inputs, outputs, opt_type=0, opts=None):
        if code not in [c.builtinCode for c in codes]:
            c = S.OperatorCodeT()
            c.builtinCode, c.deprecatedBuiltinCode, c.version = code, min(code, 127), 1
            codes.append(c)
        o = S.OperatorT()
        o.opcodeIndex = [c.builtinCode for c in codes].index(code)
        o.inputs, o.outputs = list(inputs), list(outputs)
        o.builtinOptionsType, o.builtinOptions = opt_type, opts
        ops.append(o)

    T, BO, OPT = S.TensorType, S.BuiltinOperator, S.BuiltinOptions
    if quantised:
        x_q = tensor("input", (1, h, w, 3), T.UINT8, q=IN_Q)
        x = tensor("input_float", (1, h, w, 3), T.FLOAT32)
        op(BO.DEQUANTIZE, [x_q], [x])
        inp = x_q
    else:
        inp = x = tensor("input", (1, h, w, 3), T.FLOAT32)
    wt = tensor("weights", (4, 1, 1, 3), T.FLOAT32, W.reshape(4, 1, 1, 3))
    bt = tensor("bias", (4,), T.FLOAT32, B)
    conv_out = tensor("logits/conv;fused" if quantised else "logits/conv", (1, h, w, 4), T.FLOAT32)
    conv = S.Conv2DOptionsT()
    conv.padding, conv.strideW, conv.strideH = S.Padding.VALID, 1, 1
    op(BO.CONV_2D, [x, wt, bt], [conv_out], OPT.Conv2DOptions, conv)
    scores = conv_out
    if quantised:
        scores = tensor("scores_q", (1, h, w, 4), T.INT8, q=OUT_Q)
        op(BO.QUANTIZE, [conv_out], [scores], OPT.QuantizeOptions, S.QuantizeOptionsT())
    outputs = [scores]
    if argmax:
        last = scores
        if quantised:
            last = tensor("scores_float", (1, h, w, 4), T.FLOAT32)
            op(BO.DEQUANTIZE, [scores], [last])
        size = tensor("size", (2,), T.INT32, np.array([2 * h, 2 * w], np.int32))
        up = tensor("scores_up", (1, 2 * h, 2 * w, 4), T.FLOAT32)
        op(BO.RESIZE_BILINEAR, [last, size], [up], OPT.ResizeBilinearOptions,
           S.ResizeBilinearOptionsT())  # fmt: skip
        axis = tensor("axis", (1,), T.INT32, np.array([3], np.int32))
        lab = tensor("ArgMax", (1, 2 * h, 2 * w), T.INT32)
        am = S.ArgMaxOptionsT()
        am.outputType = T.INT32
        op(BO.ARG_MAX, [up, axis], [lab], OPT.ArgMaxOptions, am)
        outputs = [lab]
    sub = S.SubGraphT()
    sub.tensors, sub.inputs, sub.outputs, sub.operators = tensors, [inp], outputs, ops
    model = S.ModelT()
    model.version, model.operatorCodes, model.subgraphs, model.buffers = 3, codes, [sub], buffers
    model.description = "evmap test model"
    b = flatbuffers.Builder(1024)
    b.Finish(model.Pack(b), file_identifier=b"TFL3")
    path.write_bytes(bytes(b.Output()))


def by_hand(pixels: np.ndarray, quantised: bool) -> np.ndarray:
    """Scores ``(K, H, W)`` of ``pixels (H, W, 3)`` uint8 as the model computes them."""
    real_x = (pixels.astype(np.float64) - 127.5) / 127.5  # the preset normalisation
    if quantised:  # the input quantised as evmap does, then dequantised by the model
        q = np.clip(np.floor(real_x / IN_Q[0] + IN_Q[1] + 0.5), 0, 255)
        assert (q == pixels).all()  # this quantisation takes raw pixel values
        real_x = (q - IN_Q[1]) * IN_Q[0]
    s = np.einsum("hwc,kc->khw", real_x, W.astype(np.float64)) + B[:, None, None]
    if quantised:
        q = np.clip(np.round(s / OUT_Q[0]) + OUT_Q[1], -128, 127)
        s = (q - OUT_Q[1]) * OUT_Q[0]
    return s


@pytest.mark.parametrize("quantised", [False, True])
def test_scores_equal_the_hand_computed_values(tmp_path, quantised):
    from evmap.perception.tflite_runtime import TFLiteLogits

    path = tmp_path / "tiny.tflite"
    tiny_model(path, quantised)
    rng = np.random.default_rng(0)
    pixels = rng.integers(0, 256, (4, 4, 3), dtype=np.uint8)
    net = TFLiteLogits(path, num_classes=4)  # scores found behind the ArgMax, before the resize
    assert net.score_info.shape == (1, 4, 4, 4) and net.size == (4, 4)
    x = torch.from_numpy(pixels).permute(2, 0, 1)[None].float() / 255.0
    y = net(x)[0].numpy()
    ref = by_hand(pixels, quantised)
    # quantised: LiteRT's float32 convolution lands a tie (k + 0.5 steps) on either side
    tol = OUT_Q[0] + 1e-6 if quantised else 1e-5
    np.testing.assert_allclose(y, ref, atol=tol, rtol=0)
    assert np.mean(np.abs(y - ref) < 1e-5) > 0.8
    # a frame twice the model's size: resized in (bilinear), scores resized back out; the same
    # whatever torch's thread count (quantised nets amplify a one-level pixel change)
    big = torch.nn.functional.interpolate(x, scale_factor=2, mode="nearest")
    y2 = net(big)[0]
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        assert torch.equal(net(big)[0], y2)
    finally:
        torch.set_num_threads(threads)
    assert y2.shape == (4, 8, 8)
    from PIL import Image

    seen = np.asarray(
        Image.fromarray(pixels.repeat(2, 0).repeat(2, 1)).resize((4, 4), Image.Resampling.BILINEAR)
    )
    ref2 = torch.nn.functional.interpolate(torch.from_numpy(by_hand(seen, quantised)).float()[None],
                                           size=(8, 8), mode="bilinear", align_corners=False)[0]  # fmt: skip
    assert (y2 - ref2).abs().max() <= tol


def test_scores_named_and_errors(tmp_path):
    from evmap.perception.tflite_runtime import TFLiteLogits, load_tflite_segmenter

    plain = tmp_path / "plain.tflite"
    tiny_model(plain, quantised=True, argmax=False)  # no ArgMax: the one 4-D output
    assert TFLiteLogits(plain).score_info.name == "scores_q"
    named = tmp_path / "named.tflite"
    tiny_model(named, quantised=True)
    net = TFLiteLogits(named, scores="logits/conv")  # the first part of a fused name
    assert net.score_info.name == "logits/conv;fused" and net.score_info.dtype == "float32"
    with pytest.raises(MapFileError, match="no tensor named 'nope'"):
        TFLiteLogits(named, scores="nope")
    with pytest.raises(MapFileError, match="has shape \\(1, 8, 8\\), not 4-D"):
        TFLiteLogits(named, scores="ArgMax")
    with pytest.raises(MapFileError, match="4 channels but 5 class names"):
        load_tflite_segmenter(named, tuple("abcde"))
    bad = tmp_path / "bad.tflite"
    bad.write_bytes(b"\x00" * 64)
    with pytest.raises(MapFileError, match="bad.tflite: not a TFLite model"):
        TFLiteLogits(bad)
    truncated = tmp_path / "truncated.tflite"
    truncated.write_bytes(named.read_bytes()[:200])
    with pytest.raises(MapFileError, match="truncated.tflite: corrupt TFLite model"):
        TFLiteLogits(truncated)
    with pytest.raises(MapFileError, match="missing.tflite: cannot read"):
        TFLiteLogits(tmp_path / "missing.tflite")


def test_segmenter_evidence_and_cli_errors(tmp_path):
    from evmap.tools.cli import build_app
    from typer.testing import CliRunner

    path = tmp_path / "tiny.tflite"
    tiny_model(path, quantised=True)
    classes = tmp_path / "classes.txt"
    classes.write_text("a\nb\nc\n")
    res = CliRunner().invoke(build_app, ["synthetic://room?n_frames=1", "--segmenter", "tflite",
                                         "--checkpoint", str(path), "--classes", str(classes),
                                         "--out", str(tmp_path / "o")])  # fmt: skip
    assert res.exit_code == 2
    assert "4 channels but 3 class names are given" in res.output.strip().splitlines()[-1]


def test_ade20k_preset_resolution(tmp_path, monkeypatch):
    from evmap.perception import model_registry
    from evmap.perception.presets import PRESETS
    from evmap.tools.perception_loader import resolve_segmenter

    ade20k = PRESETS["ade20k"]
    model = tmp_path / "models" / ade20k.file
    folder = model.parent
    folder.mkdir(parents=True)
    monkeypatch.setattr(model_registry, "_CHECKOUT_MODELS", tmp_path / "none")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    monkeypatch.delenv("EVMAP_MODELS", raising=False)
    assert ade20k.find() is None
    with pytest.raises(MapFileError, match="get it with: map-models fetch deeplabv3-ade20k"):
        ade20k.require(tmp_path / "x")
    kind, note = resolve_segmenter("auto", None, "/data/kitchen", lidar=False)
    assert kind == "evmap" and "was not found" in note and "map-models fetch" in note
    model.write_bytes(b"")
    monkeypatch.setenv("EVMAP_MODELS", str(tmp_path / "models"))
    assert ade20k.find() == model
    assert ade20k.find(tmp_path / "elsewhere") == model  # env next
    # the default preset is MOSAIC: without its file, auto still falls back and names the fetch
    kind, note = resolve_segmenter("auto", None, "/data/kitchen", lidar=False)
    assert kind == "evmap" and "map-models fetch mosaic-ade20k" in note
    mosaic = tmp_path / "models" / PRESETS["mosaic"].file
    mosaic.parent.mkdir(parents=True)
    mosaic.write_bytes(b"")
    assert resolve_segmenter("auto", None, "/data/kitchen", lidar=False) == ("mosaic", None)
    assert resolve_segmenter("auto", None, "synthetic://room", lidar=False)[0] == "evmap"
    assert resolve_segmenter("auto", None, "/data/scans", lidar=True)[0] == "evmap"
    assert resolve_segmenter("auto", "net.onnx", "/data/kitchen", lidar=False)[0] == "onnx"
    assert resolve_segmenter("auto", "m.tflite", "/data/kitchen", lidar=False)[0] == "tflite"
    assert resolve_segmenter("auto", "my.pt", "/data/kitchen", lidar=False)[0] == "evmap"
    (tmp_path / "mn").mkdir()
    (tmp_path / "mn" / "backbone").write_bytes(b"")
    assert resolve_segmenter("auto", str(tmp_path / "mn"), "/data/scans", lidar=True)[0] == "mininet3d"
    assert resolve_segmenter("espnet", None, "/data/kitchen", lidar=False)[0] == "espnet"


def test_ade20k_on_a_real_kitchen_frame(shared_models, shared_data):
    """The real int8 model on a 7-Scenes kitchen frame names the kitchen's classes."""
    from evmap.datasets import open_sequence
    from evmap.perception.presets import PRESETS
    from evmap.tools.perception_loader import load_segmenter

    seg, names, _, _, path, _ = load_segmenter("ade20k", None)
    assert names == PRESETS["ade20k"].class_names and path.name == Path(PRESETS["ade20k"].file).name
    frame = open_sequence(str(shared_data / "7scenes-redkitchen-seq01"))[0]
    x = torch.from_numpy(np.array(frame.rgb)).permute(2, 0, 1)[None].float() / 255
    with torch.no_grad():
        labels = seg.logits(x).argmax(1)[0].numpy()
    share = np.bincount(labels.ravel(), minlength=32) / labels.size
    top = {names[i] for i in np.argsort(share)[::-1][:5]}
    assert {"wall", "floor", "cabinet"} <= top, {
        names[i]: round(float(share[i]), 3) for i in np.argsort(share)[::-1][:6]
    }


def test_quantised_input_by_hand(tmp_path):
    """The exact integers a quantised LiteRT model receives: with MobileNet's 127.5 / 127.5 and the
    usual uint8 scale 1/127.5, zero point 127, q = pixel for every pixel value; an int8 input of
    scale 1/128, zero point 0 gives q = clip(⌊(p − 127.5)/127.5·128 + ½⌋, −128, 127), e.g. p = 0 →
    −128, 127 → −1, 128 → 1, 255 → 127 (128 clipped); the pad fit fills with round(127.5) = 128."""
    from evmap.perception.tflite_runtime import TensorInfo, TFLiteLogits, input_lut

    path = tmp_path / "q.tflite"
    tiny_model(path, quantised=True)
    net = TFLiteLogits(path, num_classes=4)
    pixels = np.arange(48, dtype=np.uint8).reshape(4, 4, 3) * 5 + 10
    x = torch.from_numpy(pixels).permute(2, 0, 1)[None].float() / 255.0
    q = net.quantised_input(x)
    assert q.dtype == np.uint8 and q.shape == (1, 4, 4, 3)
    assert np.array_equal(q[0], pixels)
    every = input_lut(TensorInfo(0, "in", (1, 4, 4, 3), "uint8", 1 / 127.5, 127), [127.5] * 3, [127.5] * 3)
    assert np.array_equal(every, np.tile(np.arange(256), (3, 1)))
    # the scale as a model stores it (float32, a hair above 1/127.5), and the zero points of the
    # real ADE20K models (127, 128; int8: −1): their raw bytes, not a table that jumps at 128
    s32 = float(np.float32(1 / 127.5))
    for dtype, zp, shift in (("uint8", 127, 0), ("uint8", 128, 0), ("int8", -1, -128)):
        t = input_lut(TensorInfo(0, "in", (1, 4, 4, 3), dtype, s32, zp), [127.5] * 3, [127.5] * 3)
        assert np.array_equal(t.astype(int), np.tile(np.arange(256) + shift, (3, 1))), (dtype, zp)
    lut = input_lut(TensorInfo(0, "in", (1, 4, 4, 3), "int8", 1 / 128, 0), [127.5] * 3, [127.5] * 3)
    assert lut.dtype == np.int8
    assert [int(lut[0, p]) for p in (0, 127, 128, 255)] == [-128, -1, 1, 127]
    padded = TFLiteLogits(path, num_classes=4, fit="pad")
    wide = torch.from_numpy(np.full((3, 2, 4), 1.0, np.float32))[None]  # 2×4 white frame
    qp = padded.quantised_input(wide)[0]
    assert (qp[1:3] == 255).all() and (qp[0] == 128).all() and (qp[3] == 128).all()
