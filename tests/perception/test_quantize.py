"""Int8 static quantisation of an exported segmenter: integer convolutions calibrated on the
recording's frames, evmap metadata kept, labels close to the float model's; bad options end in
one line."""

from __future__ import annotations

import pytest
import torch
from typer.testing import CliRunner

pytest.importorskip("onnxruntime")

ROOM = "synthetic://room?n_frames=6&width=64&height=48&seed=4"


def test_map_export_int8_is_an_integer_model_with_the_float_models_labels(tmp_path):
    import onnx
    from evmap.datasets import open_sequence
    from evmap.perception.onnx_runtime import load_onnx_segmenter
    from evmap.tools.cli.export import export_app

    res = CliRunner().invoke(export_app, ["onnx", "--out", str(tmp_path), "--size", "48x64",
                                          "--int8", ROOM, "--int8-frames", "0:6:2"])  # fmt: skip
    assert res.exit_code == 0, res.output
    assert "room_rgb_cnn_48x64.int8.onnx (int8, 3 calibration frames" in res.output
    q = tmp_path / "room_rgb_cnn_48x64.int8.onnx"
    model = onnx.load(str(q))
    ops = {n.op_type for n in model.graph.node}
    assert {"QuantizeLinear", "DequantizeLinear"} <= ops
    meta = {p.key: p.value for p in model.metadata_props}
    float_meta = {
        p.key: p.value for p in onnx.load(str(tmp_path / "room_rgb_cnn_48x64.onnx")).metadata_props
    }
    assert {k: meta[k] for k in float_meta} == float_meta  # classes, evidence rule, normalisation
    assert meta["evmap.quantization"].endswith(f"3 frames of {ROOM} frames 0:6:2")
    seg_f, names_f, t_f, _ = load_onnx_segmenter(tmp_path / "room_rgb_cnn_48x64.onnx")
    seg_q, names_q, t_q, notes = load_onnx_segmenter(q)
    assert (names_q, t_q, notes) == (names_f, t_f, [])
    agree = []
    for i in (1, 5):  # a calibration frame's neighbour and an uncalibrated frame
        x = torch.as_tensor(open_sequence(ROOM)[i].rgb).permute(2, 0, 1)[None].float() / 255
        with torch.inference_mode():
            ef, eq = seg_f(x), seg_q(x)
        assert eq.shape == ef.shape and bool((eq >= 0).all())
        agree.append(float((ef.argmax(1) == eq.argmax(1)).float().mean()))
    assert min(agree) > 0.9, agree


def test_map_export_int8_bad_options(tmp_path):
    from evmap.tools.cli.export import export_app

    res = CliRunner().invoke(export_app, ["onnx", "--out", str(tmp_path), "--size", "48x64",
                                          "--int8", ROOM, "--int8-frames", "a:b"])  # fmt: skip
    assert res.exit_code == 2 and "--int8-frames: expected START:STOP[:STEP]" in res.output
    res = CliRunner().invoke(export_app, ["onnx", "--out", str(tmp_path), "--size", "48x64",
                                          "--int8", ROOM, "--int8-frames", "10:20"])  # fmt: skip
    assert res.exit_code == 2 and "no frames of" in res.output
    res = CliRunner().invoke(
        export_app, ["onnx", "--out", str(tmp_path), "--lidar", "--int8", ROOM]
    )
    assert res.exit_code == 2 and "drop --lidar" in res.output
