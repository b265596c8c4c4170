"""Segmenter presets: real pretrained networks a user names instead of describing them.

A preset fixes what a user would otherwise have to say about a LiteRT segmentation network: its
registered model (:mod:`evmap.perception.model_registry`: file, checksum, where it is looked
for), its class names, the tensor its per-class scores are read from, and the input
normalisation. The ADE20K presets run through LiteRT (:mod:`evmap.perception.tflite_runtime`),
which cuts the graph at the score tensor, so a model whose argmax is fused into its graph still
gives scores (found for all four: none gives labels only); ``espnetv2-voc`` runs its ONNX file
through onnxruntime (:mod:`evmap.perception.onnx_runtime`, RGB in ``[0, 1]`` with ImageNet's mean
and std, logits at 240×320).

| preset | network | classes | scores read from |
|---|---|---|---|
| ``ade20k`` | DeepLabV3-MobileNetV2, int8 | 32 | ``logits/semantic/BiasAdd`` (128×128) |
| ``mosaic`` | MOSAIC R3, uint8 | 32 | ``decoder/add`` (128×128) |
| ``autoseg`` | AutoSeg-EdgeTPU-XS, int8 | 32 | ``seg-class-predict/BiasAdd`` (64×64), before the fused argmax |
| ``ade20k-150`` | DeepLabV3-MobileNetV2, 150 classes | 151 | ``tfl.conv_2d40`` (129×129) |
| ``espnetv2-voc`` | ESPNetv2 (s = 2), PASCAL VOC, ONNX | 21 | the logits (240×320) |

The 32-class presets share ADE20K's 31 most frequent classes (index 0 = every other class); the
150-class preset's first 32 names are the same, so class maps written for one fit the other.
VOC's classes are coarser: in an ensemble (``mosaic+espnetv2-voc``) each is the set of ADE20K
classes it covers (``tools/data/sets_voc_ade20k.txt``, :func:`evmap.perception.sources.read_set_map`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Final

from evmap.mapping.map_files import MapFileError
from evmap.mapping.voxel_map import ADE20K_NAMES

from . import model_registry

#: ADE20K's 150 classes (SceneParsing ``objectInfo150``, first name of each), 0 = other. The
#: model's ``labels.txt`` shortens multi-word names to their first word; the ones that would
#: be ambiguous or unreadable (three "screen"s, "coffee", "swivel", …) are spelled out here.
ADE20K_150_NAMES: Final[tuple[str, ...]] = (
    "other", "wall", "building", "sky", "floor", "tree", "ceiling", "road", "bed", "windowpane",
    "grass", "cabinet", "sidewalk", "person", "earth", "door", "table", "mountain", "plant",
    "curtain", "chair", "car", "water", "painting", "sofa", "shelf", "house", "sea", "mirror",
    "rug", "field", "armchair", "seat", "fence", "desk", "rock", "wardrobe", "lamp", "bathtub",
    "railing", "cushion", "base", "box", "column", "signboard", "chest", "counter", "sand",
    "sink", "skyscraper", "fireplace", "refrigerator", "grandstand", "path", "stairs", "runway",
    "display-case", "pool", "pillow", "screen-door", "stairway", "river", "bridge", "bookcase",
    "blind", "coffee-table", "toilet", "flower", "book", "hill", "bench", "countertop", "stove",
    "palm", "kitchen-island", "computer", "swivel-chair", "boat", "bar", "arcade", "hovel", "bus",
    "towel", "light", "truck", "tower", "chandelier", "awning", "streetlight", "booth",
    "television", "airplane", "dirt", "apparel", "pole", "land", "bannister", "escalator",
    "ottoman", "bottle", "buffet", "poster", "stage", "van", "ship", "fountain", "conveyer",
    "canopy", "washer", "plaything", "swimming-pool", "stool", "barrel", "basket", "waterfall",
    "tent", "bag", "minibike", "cradle", "oven", "ball", "food", "step", "tank", "trade-name",
    "microwave", "pot", "animal", "bicycle", "lake", "dishwasher", "projection-screen", "blanket",
    "sculpture", "hood", "sconce", "vase", "traffic-light", "tray", "ashcan", "fan", "pier",
    "crt-screen", "plate", "monitor", "bulletin-board", "shower", "radiator", "glass", "clock",
    "flag",
)  # fmt: skip

#: PASCAL VOC 2012's 21 classes, 0 = background (every class VOC lacks).
VOC_NAMES: Final[tuple[str, ...]] = (
    "background", "aeroplane", "bicycle", "bird", "boat", "bottle", "bus", "car", "cat", "chair",
    "cow", "diningtable", "dog", "horse", "motorbike", "person", "pottedplant", "sheep", "sofa",
    "train", "tvmonitor",
)  # fmt: skip


@dataclass(frozen=True)
class SegmenterPreset:
    """One preset (module doc).

    Attributes:
        name: the ``--segmenter`` name.
        model: the :data:`~evmap.perception.model_registry.REGISTRY` entry holding the file.
        class_names: K names, in the network's output order.
        scores: the score tensor (a name :meth:`TFLiteGraph.find` resolves).
        mean, std: input normalisation in pixel units: the network sees ``(pixel − mean) / std``,
            quantised with its input tensor's own scale and zero point.
        fit: how a frame meets the input size by default (``stretch`` | ``pad``, see
            :data:`evmap.perception.tflite_runtime.FITS`).
        description: one line for ``--help`` and ``map-models list``.
        runtime: ``litert`` (``scores``, ``mean``, ``std`` and ``fit`` apply) or ``onnx`` (the
            file's own input size, RGB in ``[0, 1]`` with ImageNet's normalisation, its logits).
    """

    name: str
    model: str
    class_names: tuple[str, ...]
    scores: str
    mean: tuple[float, float, float] = (127.5, 127.5, 127.5)
    std: tuple[float, float, float] = (127.5, 127.5, 127.5)
    fit: str = "pad"
    description: str = ""
    runtime: str = "litert"

    @property
    def file(self) -> str:
        """The model's path inside a models folder (``<folder>/<file>``)."""
        return model_registry.entry(self.model).files[0].path

    def find(self, models: str | Path | None = None) -> Path | None:
        """The model file where it is found (:func:`model_registry.find_file`), or None."""
        return model_registry.find_file(self.file, models)

    def require(self, models: str | Path | None = None) -> Path:
        """:meth:`find`, or ``MapFileError`` naming where it was looked for and the fetch command."""
        path = self.find(models)
        if path is None:
            raise MapFileError(model_registry.missing_message(self.model, models))
        return path


PRESETS: Final[dict[str, SegmenterPreset]] = {
    p.name: p
    for p in (
        # stretch: the fit its shipped evidence rule, α operating point and figures were made with
        SegmenterPreset("ade20k", "deeplabv3-ade20k", ADE20K_NAMES, "logits/semantic/BiasAdd",
                        fit="stretch", description="DeepLabV3-MobileNetV2, ADE20K 32 classes, int8 (MLPerf Mobile)"),
        # raw RGB: the uint8 input (scale 1/127.5, zero point 128) takes the pixel as it is
        SegmenterPreset("mosaic", "mosaic-ade20k", ADE20K_NAMES, "decoder/add",
                        mean=(128.0, 128.0, 128.0),
                        description="MOSAIC R3, ADE20K 32 classes, uint8 (MLPerf Mobile v2)"),
        # int8 input (scale 1/127.5, zero point −1): pixel − 128, i.e. (pixel − 127) / 127.5
        SegmenterPreset("autoseg", "autoseg-edgetpu-xs-ade20k", ADE20K_NAMES,
                        "model/autoseg_edge_tpu/seg_class_net/seg-class-predict/BiasAdd",
                        mean=(127.0, 127.0, 127.0),
                        description="AutoSeg-EdgeTPU-XS, ADE20K 32 classes, int8 (TF Model Garden)"),
        SegmenterPreset("ade20k-150", "deeplabv3-ade20k-150", ADE20K_150_NAMES, "tfl.conv_2d40",
                        description="DeepLabV3-MobileNetV2, ADE20K 150 classes, int8 weights (TF Hub)"),
        SegmenterPreset("espnetv2-voc", "espnetv2-voc", VOC_NAMES, "logits", fit="stretch", runtime="onnx",
                        description="ESPNetv2, PASCAL VOC 21 classes, ONNX (EdgeNets)"),
    )
}  # fmt: skip


def preset(name: str) -> SegmenterPreset:
    """The preset called ``name`` (``ValueError`` listing the presets otherwise)."""
    if name not in PRESETS:
        raise ValueError(f"unknown segmenter preset {name!r}; presets: {', '.join(PRESETS)}")
    return PRESETS[name]
