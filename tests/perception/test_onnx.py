"""ONNX networks: exported evmap networks give torch's evidence, α and map; the input spec
(layout, colour order, scale, normalisation, probabilities) is applied as defined; the real
ESPNetv2 model runs."""

from __future__ import annotations

import json

import numpy as np
import onnx
import pytest
import torch
from evmap.datasets import open_sequence
from evmap.mapping.map_files import MapFileError
from evmap.mapping.voxel_map import VoxelMap
from evmap.perception.alpha_net import predict_alpha
from evmap.perception.checkpoint import load_alpha_net, load_checkpoint
from evmap.perception.onnx_export import export_alpha_net, export_segmenter
from evmap.perception.onnx_runtime import (
    OnnxAccelerated,
    OnnxAlphaNet,
    OnnxInputSpec,
    OnnxLogits,
    load_onnx_segmenter,
)
from evmap.perception.segmenter import EXP_CLAMP
from evmap.tools.cli import build_app
from evmap.tools.config import DEFAULT_ALPHA, DEFAULT_CHECKPOINT
from onnx import TensorProto, helper
from typer.testing import CliRunner

H, W = 48, 64
ROOM = f"synthetic://room?n_frames=3&width={W}&height={H}&seed=4"


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    out = tmp_path_factory.mktemp("onnx")
    ck = load_checkpoint(DEFAULT_CHECKPOINT)
    alpha, _ = load_alpha_net(DEFAULT_ALPHA["evmap"])
    seg_path = export_segmenter(
        ck.segmenter, ck.class_names, out / "seg.onnx", (H, W), ck.temperature
    )
    alpha_path = export_alpha_net(alpha, out / "alpha.onnx", (H, W), len(ck.class_names))
    return ck, alpha, seg_path, alpha_path


def _room_input():
    f = open_sequence(ROOM)[1]
    return torch.as_tensor(f.rgb).permute(2, 0, 1)[None].float() / 255


def test_exported_fastfcn_and_alpha_match_torch(exported):
    ck, alpha, seg_path, alpha_path = exported
    seg, names, temperature, notes = load_onnx_segmenter(seg_path)
    assert names == ck.class_names and temperature == pytest.approx(ck.temperature) and notes == []
    x = _room_input()
    with torch.inference_mode():
        e_onnx, e_torch = seg(x), ck.segmenter(x)
        assert torch.allclose(e_onnx, e_torch, atol=1e-4, rtol=1e-4)
        a_onnx = predict_alpha(OnnxAlphaNet(alpha_path), x, e_onnx)
        a_torch = predict_alpha(alpha, x, e_torch)
    # the shipped α's operating point multiplies the inner net's logit by its slope, and with it
    # the float32 differences of the two runtimes (amplified by up to about the slope)
    slope = getattr(alpha, "scale", 1.0)
    assert float((a_onnx - a_torch).abs().max()) <= 1e-4 * slope
    meta = {p.key: p.value for p in onnx.load(str(seg_path)).metadata_props}
    assert (
        json.loads(meta["evmap.classes"]) == list(ck.class_names)
        and meta["evmap.evidence"] == "softplus"
    )


def test_exported_directional_alpha_matches_torch(tmp_path):
    """ADE20K's and ESPNet's shipped α (with the directional and colour statistics) through
    onnxruntime; each part's operating point has the slope 4."""
    for name in ("ade20k", "espnet"):
        alpha, _ = load_alpha_net(DEFAULT_ALPHA[name])
        path = export_alpha_net(alpha, tmp_path / f"{name}.onnx", (H, W), 32)
        x = _room_input()
        noise = torch.randn(x.shape, generator=torch.Generator().manual_seed(0))
        x[..., W // 2 :] = (x[..., W // 2 :] + 0.3 * noise[..., W // 2 :]).clamp(0, 1)
        with torch.inference_mode():
            a_onnx, a_torch = OnnxAlphaNet(path)(x), alpha(x)
        assert float((a_onnx.reshape(a_torch.shape) - a_torch).abs().max()) <= 4e-4
        # the noisy half (columns 40 on, clear of the blurred border) is distrusted
        assert (
            float(a_torch[..., : W // 2 - 8].mean()) > 0.8 > 0.2 > float(a_torch[..., 40:].mean())
        )


def test_onnx_map_equals_the_torch_map(exported, tmp_path):
    _, _, seg_path, alpha_path = exported
    runner = CliRunner()
    torch_run, onnx_run = tmp_path / "torch", tmp_path / "onnx"
    res = runner.invoke(build_app, [ROOM, "--out", str(torch_run), "--backend", "torch", "-q"])
    assert res.exit_code == 0, res.output
    res = runner.invoke(build_app, [ROOM, "--out", str(onnx_run), "--segmenter", "onnx", "--checkpoint", str(seg_path),
                                    "--alpha-checkpoint", str(alpha_path), "-q"])  # fmt: skip
    assert res.exit_code == 0, res.output
    a, b = (
        VoxelMap.load(torch_run / "map.npz").decode(),
        VoxelMap.load(onnx_run / "map.npz").decode(),
    )
    assert np.array_equal(a.keys, b.keys) and np.array_equal(a.n_obs, b.n_obs)
    # float32 kernels of onnxruntime and torch differ by ~1e-5 relative in the evidence
    np.testing.assert_allclose(a.probs, b.probs, atol=1e-4)
    np.testing.assert_allclose(a.ignorance, b.ignorance, atol=1e-4)


def test_onnx_backend_runs_the_torch_net_through_onnxruntime(exported):
    ck, alpha, _, _ = exported
    fast = OnnxAccelerated(ck.segmenter.net, "segmenter")
    fast_alpha = OnnxAccelerated(alpha, "alpha", len(ck.class_names))
    x = _room_input()
    with torch.inference_mode():
        assert torch.allclose(fast(x), ck.segmenter.net(x), atol=1e-4)
        # float32 runtime differences, amplified by the operating point's slope (see above)
        slope = getattr(alpha, "scale", 1.0)
        assert torch.allclose(fast_alpha(x), predict_alpha(alpha, x, None), atol=1e-4 * slope)
    assert isinstance(fast.sessions[(H, W)], OnnxLogits) and fast.notes == []


def test_onnx_cache_tells_operating_points_of_one_net_apart(exported):
    """Two α checkpoints that share their inner net but not their operating point are two
    exports: the runtime cache is keyed by the settings too, not by the weights alone."""
    from evmap.perception.alpha_net import FrameContext, OperatingPoint
    from evmap.perception.onnx_runtime import module_digest

    _, alpha, _, _ = exported
    inner = alpha.inner
    nets = [OperatingPoint(inner, 1.0, 0.0), OperatingPoint(inner, 1.0, 2.0),
            OperatingPoint(inner, 1.0, 2.0, FrameContext(4.0, 0.1, 40.0, 1.0))]  # fmt: skip
    assert len({module_digest(n) for n in nets}) == 3
    x = _room_input()
    with torch.inference_mode():
        for net in nets:
            torch.testing.assert_close(
                OnnxAccelerated(net, "alpha", 6)(x), net(x), atol=5e-4, rtol=0
            )


def _softmax_model(path, layout: str, k: int = 3) -> None:
    """A hand-made network: probabilities = softmax of the input over its channel axis."""
    axis = 1 if layout == "nchw" else 3
    shape = [1, k, 4, 5] if layout == "nchw" else [1, 4, 5, k]
    graph = helper.make_graph(
        [helper.make_node("Softmax", ["image"], ["probs"], axis=axis)], "softmax",
        [helper.make_tensor_value_info("image", TensorProto.FLOAT, shape)],
        [helper.make_tensor_value_info("probs", TensorProto.FLOAT, shape)],
    )  # fmt: skip
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])
    model.ir_version = 8
    onnx.save(model, str(path))


@pytest.mark.parametrize("layout", ["nchw", "nhwc"])
def test_input_spec_and_probability_outputs_by_hand(tmp_path, layout):
    _softmax_model(tmp_path / "m.onnx", layout)
    x = torch.rand(1, 3, 8, 10)  # another size than the model's 4 × 5: resized both ways
    spec = OnnxInputSpec(layout=layout, color="bgr", scale=255.0, mean=(10.0, 20.0, 30.0),
                         std=(50.0, 60.0, 70.0), output="probabilities", evidence="exp")  # fmt: skip
    seg = OnnxLogits(tmp_path / "m.onnx", spec)
    assert seg.size == (4, 5)
    small = torch.nn.functional.interpolate(x, size=(4, 5), mode="bilinear", align_corners=False)
    z = (small[:, [2, 1, 0]] * 255 - torch.tensor([10.0, 20, 30]).view(1, 3, 1, 1)) / torch.tensor(
        [50.0, 60, 70]
    ).view(1, 3, 1, 1)
    # centred log-softmax of z is z − mean(z) (softmax ignores the constant)
    expected = torch.nn.functional.interpolate(z - z.mean(1, keepdim=True), size=(8, 10),
                                               mode="bilinear", align_corners=False)  # fmt: skip
    with torch.inference_mode():
        got = seg(x)
    assert torch.allclose(got, expected, atol=1e-4)
    evid, names, _, _ = load_onnx_segmenter(tmp_path / "m.onnx", ("a", "b", "c"), spec.__dict__)
    with torch.inference_mode():
        e = evid(x)
    assert torch.allclose(e, torch.exp(expected.clamp(-EXP_CLAMP, EXP_CLAMP)), rtol=1e-3)


def test_bad_models_and_class_lists_fail_in_one_line(tmp_path, exported):
    _, _, seg_path, _ = exported
    with pytest.raises(MapFileError, match="not found"):
        load_onnx_segmenter(tmp_path / "missing.onnx")
    (tmp_path / "junk.onnx").write_bytes(b"not a model")
    with pytest.raises(MapFileError, match="junk.onnx: not a readable ONNX model"):
        load_onnx_segmenter(tmp_path / "junk.onnx")
    with pytest.raises(MapFileError, match="6 outputs but 2 class names"):
        load_onnx_segmenter(seg_path, ("a", "b"))
    with pytest.raises(MapFileError, match="takes 3 channels"):
        OnnxLogits(seg_path, OnnxInputSpec(input_kind="range", mean=(0,) * 5, std=(1,) * 5))
    with pytest.raises(MapFileError, match="not an evmap alpha-net"):
        OnnxAlphaNet(seg_path)


def test_espnetv2_voc_on_a_real_kitchen_frame(shared_models, shared_data):
    """The real pretrained ESPNetv2 (VOC) through the defaults (RGB, ImageNet mean/std, logits):
    its README reports ≈ 0.91 background and a mean max probability ≈ 0.81 on this frame."""
    path = shared_models / "espnetv2-voc" / "espnetv2_s2_voc_480x640.onnx"
    seg, names, _, notes = load_onnx_segmenter(path)
    assert len(names) == 21 and "no evmap metadata" in notes[0]
    frame = open_sequence(str(shared_data / "7scenes-redkitchen-seq01"))[60]
    x = torch.tensor(frame.rgb).permute(2, 0, 1)[None].float() / 255
    with torch.inference_mode():
        logits = seg.net(x)[0]
    p = torch.softmax(logits, 0)
    assert logits.shape == (21, 480, 640)
    assert 0.8 < float((p.argmax(0) == 0).float().mean()) < 0.97  # background dominates
    assert 0.7 < float(p.max(0).values.mean()) < 0.9


def test_exported_espnet_matches_torch(shared_models, tmp_path):
    from evmap.perception.espnet import load_espnet_segmenter

    seg, names = load_espnet_segmenter(shared_models / "espnet" / "espnet_p_2_q_8.pth")
    path = export_segmenter(seg, names, tmp_path / "espnet.onnx", (64, 128))
    onnx_seg, onnx_names, _, _ = load_onnx_segmenter(path)
    assert onnx_names == names and onnx_seg.evidence == "exp"
    x = torch.rand(1, 3, 64, 128)
    with torch.inference_mode():
        assert torch.allclose(onnx_seg.net(x), seg.net(x), atol=1e-4, rtol=1e-4)  # logits


def test_map_export_cli_writes_loadable_files(tmp_path):
    from evmap.tools.cli.export import export_app

    res = CliRunner().invoke(export_app, ["onnx", "--out", str(tmp_path), "--size", "32x48"])
    assert res.exit_code == 0, res.output
    seg, names, _, _ = load_onnx_segmenter(tmp_path / "room_rgb_cnn_32x48.onnx")
    assert names == tuple((tmp_path / "classes.txt").read_text().split())
    assert OnnxAlphaNet(tmp_path / "alpha-alpha_rgb_mask_32x48.onnx").size == (32, 48)
    res = CliRunner().invoke(export_app, ["onnx", "--out", str(tmp_path), "--size", "32by48"])
    assert res.exit_code == 2 and "HEIGHTxWIDTH" in res.output
    # a separate alpha checkpoint (the bundled max net) is exported in the segmenter's stead
    from evmap.perception.checkpoint import load_alpha_net
    from evmap.tools.config import DEFAULT_ALPHA

    max_net = DEFAULT_ALPHA["evmap"].with_name("alpha_rgb_max.pt")
    res = CliRunner().invoke(export_app, ["onnx", "--out", str(tmp_path / "m"), "--size", "48x64",
                                          "--alpha-checkpoint", str(max_net)])  # fmt: skip
    assert res.exit_code == 0, res.output
    onnx_alpha = OnnxAlphaNet(tmp_path / "m" / "alpha-alpha_rgb_max_48x64.onnx")
    x = torch.rand(1, 3, 48, 64)
    with torch.inference_mode():
        want = load_alpha_net(max_net)[0](x)
        assert torch.allclose(onnx_alpha(x).reshape(want.shape), want, atol=1e-5)
