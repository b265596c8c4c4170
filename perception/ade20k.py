"""The ADE20K preset: DeepLabV3 + MobileNetV2 trained on ADE20K (32 classes), quantised for
LiteRT — a real indoor/outdoor segmenter (MLPerf Mobile v0.7 model files, Apache-2.0).

The preset fixes what a user would otherwise have to say: the file (found in a models folder),
the class names (index 0 = every ADE20K class not listed, then ADE20K's 31 most frequent classes
in ADE20K's order), the score tensor (the logits before the model's own upsampling), the input
normalisation (pixels to [−1, 1]) and ADE20K's palette.

Models folder, first found: ``--models DIR``, ``$EVMAP_MODELS``, the model cache (``map-models
fetch deeplabv3-ade20k``), ``../shared/models`` beside the checkout. The file goes to
``<models>/deeplabv3-ade20k/deeplabv3_mnv2_ade20k_int8.tflite``. The other presets:
:mod:`evmap.perception.presets`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Final

import numpy as np
from evmap.mapping.map_files import MapFileError
from evmap.mapping.voxel_map import ADE20K_NAMES, ADE20K_PALETTE

from . import model_registry

NAME: Final[str] = "ade20k"
FOLDER: Final[str] = "deeplabv3-ade20k"
FILES: Final[dict[str, str]] = {
    "int8": "deeplabv3_mnv2_ade20k_int8.tflite",
    "uint8": "deeplabv3_mnv2_ade20k_uint8.tflite",
}
DEFAULT_FILE: Final[str] = FILES["int8"]
SCORES: Final[str] = "logits/semantic/BiasAdd"
"""The score tensor: ``(1, 128, 128, 32)`` quantised logits, before ``ResizeBilinear_1``."""
CLASS_NAMES: Final[tuple[str, ...]] = ADE20K_NAMES
#: ADE20K's colours (the SceneParsing / MMSegmentation palette) for classes 1–31; black for other.
PALETTE: Final[np.ndarray] = ADE20K_PALETTE



def models_dirs(models: str | Path | None = None) -> list[Path]:
    """Where pretrained models are looked for, in order: ``models``, ``$EVMAP_MODELS``, the model
    cache, ``../shared/models`` beside the checkout (:func:`model_registry.models_dirs`)."""
    return model_registry.models_dirs(models)


def find_model(models: str | Path | None = None, file: str = DEFAULT_FILE) -> Path | None:
    """The preset's model file in the first models folder that holds it, or None."""
    return model_registry.find_file(f"{FOLDER}/{file}", models)


def require_model(models: str | Path | None = None, file: str = DEFAULT_FILE) -> Path:
    """:func:`find_model`, or ``MapFileError`` naming where it was looked and the fetch command."""
    path = find_model(models, file)
    if path is None:
        if file == DEFAULT_FILE:
            raise MapFileError(model_registry.missing_message("deeplabv3-ade20k", models))
        where = models_dirs(models)[0]
        raise MapFileError(
            f"the ADE20K model {file} was not found; put it at {where / FOLDER / file} "
            f"(or name its folder with --models DIR or $EVMAP_MODELS)"
        )
    return path
