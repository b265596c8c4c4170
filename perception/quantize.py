"""Int8 static quantisation of an exported segmenter (onnxruntime's ``quantize_static``).

The convolutions' weights become int8 per output channel and their input activations uint8 with
ranges calibrated on frames of the recording the model will map (MinMax over their activations),
in the QDQ format that onnxruntime's CPU kernels fuse into integer convolutions. Only
convolutions: on ESPNet, quantising its many additions and concatenations as well made it no
faster and less accurate (docs/results.md, *int8 ESPNet*). The evmap metadata of the float model
(classes, evidence rule, input normalisation, temperature) is copied, with where the ranges came
from, so ``map-build --segmenter onnx --checkpoint MODEL.int8.onnx`` reads it as it reads the
float file.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Iterable
from pathlib import Path

import numpy as np
import torch

from .segmenter import make_input


class _Frames:
    """onnxruntime's calibration reader over the network inputs of RGB frames."""

    def __init__(self, logits, frames: Iterable[np.ndarray]) -> None:
        self.logits, self.frames = logits, iter(frames)
        self.count = 0

    def get_next(self) -> dict[str, np.ndarray] | None:
        rgb = next(self.frames, None)
        if rgb is None:
            return None
        self.count += 1
        x = make_input(torch.as_tensor(np.ascontiguousarray(rgb))[None])
        return {self.logits.input_name: self.logits.preprocess(x)}


def quantize_segmenter(
    float_path: str | Path, out_path: str | Path, frames: Iterable[np.ndarray], source: str = ""
) -> dict:
    """Write the int8 model of the float ONNX segmenter ``float_path`` to ``out_path``.

    Args:
        float_path: an ONNX segmenter (``map-export onnx``), fixed input size.
        out_path: the int8 model.
        frames: calibration images ``(H, W, 3)`` uint8 RGB, any size (resized as the runtime
            resizes its input).
        source: where the frames came from (stored as ``evmap.quantization``).

    Returns:
        ``{"path", "frames", "bytes_float", "bytes_int8"}``.
    """
    import onnx
    from evmap.base.files import atomic_write
    from onnxruntime.quantization import (
        CalibrationMethod,
        QuantFormat,
        QuantType,
        quantize_static,
    )

    from .onnx_runtime import OnnxLogits, make_session, model_metadata, spec_from_metadata

    float_path, out_path = Path(float_path), Path(out_path)
    session = make_session(float_path)
    logits = OnnxLogits(float_path, spec_from_metadata(model_metadata(session)), session=session)
    reader = _Frames(logits, frames)
    tmp = out_path.with_name(f".{out_path.name}.{os.getpid()}.int8")
    root = logging.getLogger()
    level = root.level
    try:
        root.setLevel(logging.ERROR)  # the quantiser warns on the root logger per 1-D weight
        quantize_static(str(float_path), str(tmp), reader, quant_format=QuantFormat.QDQ,
                        per_channel=True, weight_type=QuantType.QInt8, op_types_to_quantize=["Conv"],
                        activation_type=QuantType.QUInt8,
                        calibrate_method=CalibrationMethod.MinMax)  # fmt: skip
        if reader.count == 0:
            raise ValueError("int8 calibration needs at least one frame")
        model = onnx.load(str(tmp))
    finally:
        root.setLevel(level)
        tmp.unlink(missing_ok=True)
    keep = {p.key: p.value for p in onnx.load(str(float_path)).metadata_props}
    keep["evmap.quantization"] = (
        f"int8 static convolutions (QDQ, per-channel weights), {reader.count} frames"
        + (f" of {source}" if source else "")
    )
    del model.metadata_props[:]
    for key, value in keep.items():
        entry = model.metadata_props.add()
        entry.key, entry.value = key, value
    with atomic_write(out_path) as fh:
        fh.write(model.SerializeToString())
    return {"path": str(out_path), "frames": reader.count,
            "bytes_float": float_path.stat().st_size, "bytes_int8": out_path.stat().st_size}  # fmt: skip
