"""ESPNet (Mehta et al., ECCV 2018; p = 2, q = 8), written from the architecture facts of
``shared/models/espnet/README.md``, loadable from the public weights with strict key matching.

``EspnetLogits`` wraps the network with the pre-processing the weights expect, so it takes the
library's standard input (RGB in ``[0, 1]``, ``(B, 3, H, W)``) and returns logits at the input size:
RGB → BGR, ``(255·x − mean) / std`` per channel, then ``/ 255``; padded to a multiple of 8.
``load_espnet_segmenter`` makes it an ``EvidentialSegmenter`` (evidence = clamped exp of the logits).
"""

from __future__ import annotations

from pathlib import Path

import torch
import torch.nn.functional as F
from evmap.mapping.map_files import MapFileError
from torch import nn

from .checkpoint import read_torch_file
from .segmenter import EvidentialSegmenter

BN_EPS = 1e-3
MEAN_BGR = (72.3923111, 82.90893555, 73.15840149)
STD_BGR = (45.3192215, 46.15289307, 44.91483307)
CITYSCAPES_CLASSES: tuple[str, ...] = (
    "road", "sidewalk", "building", "wall", "fence", "pole", "traffic light", "traffic sign", "vegetation",
    "terrain", "sky", "person", "rider", "car", "truck", "bus", "train", "motorcycle", "bicycle",
)  # fmt: skip
CAMVID_CLASSES: tuple[str, ...] = (
    "sky", "building", "pole", "road", "pavement", "tree", "sign symbol", "fence", "car", "pedestrian",
    "bicyclist", "unlabelled",
)  # fmt: skip


class CBR(nn.Module):
    """conv → BN → PReLU."""

    def __init__(self, cin: int, cout: int, k: int, stride: int = 1) -> None:
        super().__init__()
        self.conv = nn.Conv2d(cin, cout, k, stride, (k - 1) // 2, bias=False)
        self.bn = nn.BatchNorm2d(cout, eps=BN_EPS)
        self.act = nn.PReLU(cout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.act(self.bn(self.conv(x)))


class BR(nn.Module):
    """BN → PReLU."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.bn = nn.BatchNorm2d(channels, eps=BN_EPS)
        self.act = nn.PReLU(channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.act(self.bn(x))


class C(nn.Module):
    """Convolution only (``dilation`` > 1: the CDilated block)."""

    def __init__(self, cin: int, cout: int, k: int, stride: int = 1, dilation: int = 1) -> None:
        super().__init__()
        self.conv = nn.Conv2d(
            cin, cout, k, stride, (k - 1) // 2 * dilation, dilation=dilation, bias=False
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv(x)


class ESPBlock(nn.Module):
    """Efficient spatial pyramid: reduce, five dilated branches, hierarchical feature fusion.

    ``down=True`` is the down-sampling block (3x3 stride-2 reduction, separate ``bn`` + ``act``).
    """

    def __init__(self, cin: int, cout: int, residual: bool = False, down: bool = False) -> None:
        super().__init__()
        n = cout // 5
        n1 = cout - 4 * n
        self.c1 = C(cin, n, 3, 2) if down else C(cin, n, 1, 1)
        self.d1 = C(n, n1, 3, 1, 1)
        self.d2 = C(n, n, 3, 1, 2)
        self.d4 = C(n, n, 3, 1, 4)
        self.d8 = C(n, n, 3, 1, 8)
        self.d16 = C(n, n, 3, 1, 16)
        self.down, self.residual = down, residual
        if down:
            self.bn = nn.BatchNorm2d(cout, eps=BN_EPS)
            self.act = nn.PReLU(cout)
        else:
            self.bn = BR(cout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        r = self.c1(x)
        s1 = self.d2(r)
        s2 = s1 + self.d4(r)
        s3 = s2 + self.d8(r)
        s4 = s3 + self.d16(r)
        out = torch.cat([self.d1(r), s1, s2, s3, s4], 1)
        if self.residual:
            out = out + x
        return self.act(self.bn(out)) if self.down else self.bn(out)


class _Sample(nn.Module):
    """Input projection: average-pool the RGB input ``times`` times (3x3, stride 2, padding 1)."""

    def __init__(self, times: int) -> None:
        super().__init__()
        self.times = times

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for _ in range(self.times):
            x = F.avg_pool2d(x, 3, 2, 1)
        return x


class EspnetEncoder(nn.Module):
    """ESPNet-C."""

    def __init__(self, classes: int, p: int = 2, q: int = 8) -> None:
        super().__init__()
        self.level1 = CBR(3, 16, 3, 2)
        self.sample1, self.sample2 = _Sample(1), _Sample(2)
        self.b1 = BR(16 + 3)
        self.level2_0 = ESPBlock(16 + 3, 64, down=True)
        self.level2 = nn.ModuleList(ESPBlock(64, 64, residual=True) for _ in range(p))
        self.b2 = BR(128 + 3)
        self.level3_0 = ESPBlock(128 + 3, 128, down=True)
        self.level3 = nn.ModuleList(ESPBlock(128, 128, residual=True) for _ in range(q))
        self.b3 = BR(256)
        self.classifier = C(256, classes, 1, 1)

    def features(
        self, x: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """(level1 output, b1 output, b2 output, encoder logits)."""
        out0 = self.level1(x)
        out0_cat = self.b1(torch.cat([out0, self.sample1(x)], 1))
        out1_0 = self.level2_0(out0_cat)
        out1 = out1_0
        for layer in self.level2:
            out1 = layer(out1)
        out1_cat = self.b2(torch.cat([out1, out1_0, self.sample2(x)], 1))
        out2_0 = self.level3_0(out1_cat)
        out2 = out2_0
        for layer in self.level3:
            out2 = layer(out2)
        out2_cat = self.b3(torch.cat([out2_0, out2], 1))
        return out0, out0_cat, out1_cat, self.classifier(out2_cat)


class ESPNet(nn.Module):
    """ESPNet with its decoder; logits at the input resolution (sides divisible by 8).

    ``skip_channels``: the full-resolution skip into ``conv`` is the ``level1`` output (16 channels,
    the Cityscapes release) or the ``b1`` output (19 channels, the CamVid release).
    """

    def __init__(self, classes: int = 20, p: int = 2, q: int = 8, skip_channels: int = 16) -> None:
        super().__init__()
        if skip_channels not in (16, 19):
            raise ValueError(f"skip_channels must be 16 (level1) or 19 (b1), got {skip_channels}")
        self.skip_channels = skip_channels
        self.encoder = EspnetEncoder(classes, p, q)
        self.level3_C = C(128 + 3, classes, 1, 1)
        self.br = nn.BatchNorm2d(classes, eps=BN_EPS)
        self.conv = CBR(skip_channels + classes, classes, 3, 1)
        self.up_l3 = nn.Sequential(nn.ConvTranspose2d(classes, classes, 2, stride=2, bias=False))
        self.combine_l2_l3 = nn.Sequential(
            BR(2 * classes), ESPBlock(2 * classes, classes, residual=False)
        )
        self.up_l2 = nn.Sequential(
            nn.ConvTranspose2d(classes, classes, 2, stride=2, bias=False), BR(classes)
        )
        self.classifier = nn.ConvTranspose2d(classes, classes, 2, stride=2, bias=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out0, out0_cat, out1_cat, enc = self.encoder.features(x)
        up3 = self.up_l3(self.br(enc))
        comb = self.up_l2(self.combine_l2_l3(torch.cat([self.level3_C(out1_cat), up3], 1)))
        skip = out0 if self.skip_channels == 16 else out0_cat
        return self.classifier(self.conv(torch.cat([comb, skip], 1)))


class EspnetLogits(nn.Module):
    """ESPNet behind its pre-processing: input RGB in ``[0, 1]`` ``(B, 3, H, W)`` → logits ``(B, K, H, W)``.

    Args:
        net: the ESPNet.
        drop_void: drop the last output (Cityscapes' "ignore" class 19) so K = 19.
    """

    def __init__(self, net: ESPNet, drop_void: bool = False) -> None:
        super().__init__()
        self.net, self.drop_void = net, drop_void
        self.register_buffer("mean", torch.tensor(MEAN_BGR).reshape(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(STD_BGR).reshape(1, 3, 1, 1), persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        bgr = x[:, [2, 1, 0]] * 255.0
        z = (bgr - self.mean) / self.std / 255.0
        h, w = z.shape[-2:]
        ph, pw = (-h) % 8, (-w) % 8
        if ph or pw:
            z = F.pad(z, (0, pw, 0, ph), mode="replicate")
        out = self.net(z)[..., :h, :w]
        return out[:, :-1] if self.drop_void else out


def load_espnet(path: str | Path, map_location: str = "cpu") -> ESPNet:
    """Build ESPNet (p = 2, q = 8) for the class count in ``path`` and load it strictly.

    Raises:
        MapFileError: missing, unreadable or truncated file, or keys / shapes that do not match.
    """
    path = Path(path)
    state = read_torch_file(path, "PyTorch state dict", map_location)
    if not isinstance(state, dict) or "classifier.weight" not in state:
        raise MapFileError(f"{path}: not an ESPNet state dict (no 'classifier.weight')")
    state = {k.removeprefix("module."): v for k, v in state.items()}
    classes = int(state["classifier.weight"].shape[0])
    skip = int(state["conv.conv.weight"].shape[1]) - classes if "conv.conv.weight" in state else 16
    net = ESPNet(classes, skip_channels=skip if skip in (16, 19) else 16)
    try:
        net.load_state_dict(state, strict=True)
    except RuntimeError as exc:
        first = " ".join(str(exc).split())[:240]
        raise MapFileError(f"{path}: weights do not match ESPNet p=2 q=8 ({first})") from None
    return net.eval()


def load_espnet_segmenter(
    path: str | Path, drop_void: bool | None = None, evidence: str = "exp"
) -> tuple[EvidentialSegmenter, tuple[str, ...]]:
    """ESPNet weights as an evidential segmenter and its class names.

    Evidence defaults to ``exp`` of the (clamped) logits: for a network trained with softmax
    cross-entropy, ``p = (e^l + 1) / (Σ e^l + K)`` stays close to its softmax, whereas ``softplus``
    evidence of such logits is nearly flat (we measured ECE 0.63 with it on the Cityscapes frame).

    Cityscapes weights have 20 outputs (19 train ids + void): by default the void output is dropped
    so that K = 19 classes; CamVid weights (12 outputs) are used as they are.
    """
    net = load_espnet(path)
    k = net.classifier.weight.shape[0]
    if drop_void is None:
        drop_void = k == 20
    names = (
        CITYSCAPES_CLASSES
        if k == 20
        else (CAMVID_CLASSES if k == 12 else tuple(f"class_{i}" for i in range(k)))
    )
    if k == 20 and not drop_void:
        names = names + ("void",)
    logits = EspnetLogits(net, drop_void)
    return EvidentialSegmenter(logits, len(names), evidence, "rgb").eval(), names
