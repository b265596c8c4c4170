"""3D-MiniNet-tiny (Alonso et al., RA-L/IROS 2020): LiDAR semantic segmentation from a learned 2D
representation of point groups, written here from the paper and the published architecture so
that the released SemanticKITTI weights load strictly (``../shared/models/3d-mininet-tiny/``).

Data flow for one scan projected to a 64×2048 spherical range image (HDL-64E: 3° up, −25° down):

1. **Input** (:func:`network_input`): the 5 channels range, x, y, z, remission, normalised by the
   training set's means and stds (0 where no point fell), and, for each 4×4 block of the image
   (16 × 512 blocks), its 16 pixels as a *point group* with 11 features: the 5 normalised
   channels, the 5 raw channels minus the group's mean over its valid points, and the distance
   of x, y, z to that mean (all 0 for an empty pixel).
2. **Projection module** (:class:`PointGroupProjection`, keys ``proj.*``): per point a 1×1 MLP
   11 → 12 → 24 → 48 → 96 max-pooled over the group (local features); the 24-channel features
   max-pooled per group, gathered from the 3×3 neighbouring groups at dilations 1, 2 and 3, each
   through a 1×1 layer and max-pooled over the 9 (context, 48 + 24 + 24); a (16, 1) convolution
   across the group's points (spatial, 96); their 288 channels weighted by a squeeze-excitation
   gate and projected to 96: a 16×512 feature image.
3. **Backbone** (``enc1``: the normalised image through a strided depthwise-separable layer to
   32×1024, the skip at 1/2; ``enc2``: 7 residual depthwise-separable blocks on the projection,
   the skip at 1/4; ``enc3``: a strided layer to 8×256 and 5 blocks of two-branch (plain and
   dilated) depthwise convolutions, dilations cycling 2, (2, 8)).
4. **Decoder** (``dec4``, ``dec3``): bilinear ×2 (corner-aligned), add the skip, blocks; ×2 again
   to 64×2048; **head**: a 3×3 convolution 48 → 20 logits (SemanticKITTI's 19 classes + 0 =
   unlabelled).
5. **KNN post-processing** (:func:`knn_labels`): each point takes the majority label of the k
   nearest pixels in range within a search window around its pixel (the points the image did not
   keep — several fall on one pixel — get their own label this way).
"""

from __future__ import annotations

from collections import OrderedDict
from pathlib import Path
from typing import Final

import numpy as np
import numpy.typing as npt
import torch
import torch.nn.functional as F
from evmap.mapping.map_files import MapFileError
from torch import nn

HEIGHT: Final[int] = 64
WIDTH: Final[int] = 2048
FOV_UP_DEG: Final[float] = 3.0
FOV_DOWN_DEG: Final[float] = -25.0
GROUP: Final[int] = 4
"""Point groups are the pixels of a GROUP × GROUP block of the range image."""
MEANS: Final[tuple[float, ...]] = (12.12, 10.88, 0.23, -1.04, 0.21)
"""Training-set means of range, x, y, z, remission (``arch_cfg.yaml``)."""
STDS: Final[tuple[float, ...]] = (12.32, 11.47, 6.91, 0.86, 0.16)
FILES: Final[tuple[str, ...]] = ("backbone", "segmentation_decoder", "segmentation_head")
NETWORK_CLASSES: Final[int] = 20
"""The head's outputs: 0 = unlabelled (ignored in training), then SemanticKITTI's 19 classes in
the order of :data:`evmap.datasets.semantickitti.CLASS_NAMES`."""


def _bn(c: int, eps: float = 1e-3) -> nn.BatchNorm2d:
    return nn.BatchNorm2d(c, eps=eps)


class PointGroupProjection(nn.Module):
    """Point groups ``(B, 11, 16, G)`` → a feature image ``(B, 96, h, w)``, ``G = h·w`` groups in
    row-major order (module doc, step 2)."""

    def __init__(self, cin: int = 11, cout: int = 96, grid: tuple[int, int] = (16, 512)) -> None:
        super().__init__()
        c = [cout // 8, cout // 4, cout // 2, cout]  # 12, 24, 48, 96
        self.grid = grid
        chain = [cin, *c]
        for i in range(4):  # the per-point MLP
            setattr(self, f"conv_fc{i + 1}", nn.Conv2d(chain[i], chain[i + 1], 1, bias=False))
            setattr(self, f"bn{i + 1}", _bn(chain[i + 1]))
        for i, co in enumerate((c[2], c[1], c[1]), 1):  # context at dilations 1, 2, 3
            setattr(self, f"conv_fc_context_{i}", nn.Conv2d(c[1], co, 1, bias=False))
            setattr(self, f"bn_context_{i}", _bn(co))
        self.conv = nn.Conv2d(cin, cout, (GROUP * GROUP, 1), bias=False)  # across a group's points
        self.bn_conv = _bn(cout)
        width = c[3] + cout + (c[2] + 2 * c[1])
        self.conv_atten = nn.Conv2d(width, width, 1, bias=True)
        self.conv_out = nn.Conv2d(width, cout, 1, bias=False)
        self.bn_out = _bn(cout)

    def _layer(self, x: torch.Tensor, conv: str, bn: str) -> torch.Tensor:
        return F.relu(getattr(self, bn)(getattr(self, conv)(x)))

    def forward(self, groups: torch.Tensor) -> torch.Tensor:
        b = groups.shape[0]
        h, w = self.grid
        x = self._layer(groups, "conv_fc1", "bn1")
        x24 = self._layer(x, "conv_fc2", "bn2")
        local = self._layer(self._layer(x24, "conv_fc3", "bn3"), "conv_fc4", "bn4").amax(2)  # (B, 96, G)
        group24 = x24.amax(2).reshape(b, -1, h, w)
        context = []
        for d in (1, 2, 3):  # the 3×3 neighbouring groups at dilation d: (B, 24, 9, G)
            nb = F.unfold(group24.reshape(-1, 1, h, w), 3, dilation=d, padding=d).reshape(b, -1, 9, h * w)
            context.append(self._layer(nb, f"conv_fc_context_{d}", f"bn_context_{d}").amax(2))
        spatial = self._layer(groups, "conv", "bn_conv")[:, :, 0]  # (B, 96, G)
        x = torch.cat([local, spatial, *context], 1).reshape(b, -1, h, w)
        x = x * torch.sigmoid(self.conv_atten(x.mean((2, 3), keepdim=True)))
        return self._layer(x, "conv_out", "bn_out")


class SeparableBlock(nn.Module):
    """Depthwise 3×3 → BN → LeakyReLU → pointwise → BN → LeakyReLU, plus the input when the
    channels agree; ``dilation`` adds a second, dilated depthwise branch (keys ``conv2``, ``bn2``)
    summed with the first before the pointwise layer."""

    def __init__(self, cin: int, cout: int, dilation: tuple[int, int] | None = None) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cin, 3, padding=1, groups=cin, bias=False)
        if dilation is not None:
            self.conv2 = nn.Conv2d(cin, cin, 3, padding=dilation, dilation=dilation, groups=cin, bias=False)
        self.pointwise = nn.Conv2d(cin, cout, 1, bias=False)
        self.bn1 = _bn(cin)
        if dilation is not None:
            self.bn2 = _bn(cin)
        self.bn = _bn(cout)
        self.two = dilation is not None

    def forward(self, inputs: torch.Tensor) -> torch.Tensor:
        x = F.leaky_relu(self.bn1(self.conv1(inputs)), 0.1)
        if self.two:
            x = x + F.leaky_relu(self.bn2(self.conv2(inputs)), 0.1)
        x = F.leaky_relu(self.bn(self.pointwise(x)), 0.1)
        return x + inputs if x.shape[1] == inputs.shape[1] else x


class _Pair(nn.Module):
    """Two separable blocks (keys ``conv1``, ``conv2``)."""

    def __init__(self, cin: int, cout: int, dilations: tuple | None = None) -> None:
        super().__init__()
        d1, d2 = dilations if dilations is not None else (None, None)
        self.conv1 = SeparableBlock(cin, cin, d1)
        self.conv2 = SeparableBlock(cin, cout, d2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv2(self.conv1(x))


class _One(nn.Module):
    """One separable block (key ``conv1``): a decoder stage."""

    def __init__(self, cin: int, cout: int) -> None:
        super().__init__()
        self.conv1 = SeparableBlock(cin, cout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv1(x)


def _down(prefix: str, cin: int, cout: int) -> list[tuple[str, nn.Module]]:
    """A strided depthwise 3×3 and a 1×1 layer, each with BN (eps 1e-5) and LeakyReLU."""
    return [(f"conv{prefix}", nn.Conv2d(cin, cin, 3, stride=2, padding=1, groups=cin, bias=False)),
            (f"bn{prefix}", nn.BatchNorm2d(cin)), (f"relu{prefix}", nn.LeakyReLU(0.1)),
            ("conv01", nn.Conv2d(cin, cout, 1, bias=False)), ("bn01", nn.BatchNorm2d(cout)),
            ("relu01", nn.LeakyReLU(0.1))]  # fmt: skip


def _enc3_dilations(blocks: int) -> list[tuple[tuple[int, int], tuple[int, int]]]:
    """Per block of ``enc3`` the (rows, columns) dilations of its two blocks' second branch: the
    column dilation grows ×4 from block to block and starts again once it would pass 8."""
    out, d = [], 1
    for _ in range(blocks):
        out.append(((1, d), (2, 2 * d)))
        d = d * 4 if d * 4 <= 8 else 1
    return out


class MiniNet3DBackbone(nn.Module):
    """The backbone (module doc, steps 2–3): ``(image (B, 5, 64, 2048), groups (B, 11, 16,
    8192))`` → ``(features (B, 96, 8, 256), skips {2: (B, 96, 32, 1024), 4: (B, 96, 16, 512)})``."""

    def __init__(self, features: int = 96, blocks_1: int = 7, blocks_2: int = 5) -> None:
        super().__init__()
        self.proj = PointGroupProjection(11, features, (HEIGHT // GROUP, WIDTH // GROUP))
        self.enc1 = nn.Sequential(OrderedDict(_down("0", 5, features)))
        self.enc2 = nn.Sequential(OrderedDict(
            (f"residual_{i}", _Pair(features, features)) for i in range(blocks_1)))  # fmt: skip
        self.enc3 = nn.Sequential(OrderedDict(
            _down("00", features, features)
            + [(f"residual_{i}", _Pair(features, features, d)) for i, d in enumerate(_enc3_dilations(blocks_2))]
        ))  # fmt: skip

    def forward(self, image: torch.Tensor, groups: torch.Tensor):
        skip2 = self.enc1(image)
        skip4 = self.enc2(self.proj(groups))
        return self.enc3(skip4), {2: skip2, 4: skip4}


class MiniNet3DDecoder(nn.Module):
    """``dec4`` (2 blocks, 96) and ``dec3`` (1 block, 96 → 48) on the upsampled features plus the
    skips; the result upsampled once more to the full image."""

    def __init__(self, features: int = 96) -> None:
        super().__init__()
        self.dec4 = nn.Sequential(OrderedDict([("residual", _One(features, features)),
                                               ("residual0", _One(features, features))]))  # fmt: skip
        self.dec3 = nn.Sequential(OrderedDict([("residual", _One(features, features // 2))]))

    @staticmethod
    def _up(x: torch.Tensor) -> torch.Tensor:
        return F.interpolate(x, scale_factor=2, mode="bilinear", align_corners=True)

    def forward(self, x: torch.Tensor, skips: dict) -> torch.Tensor:
        x = self.dec4(self._up(x) + skips[4])
        x = self.dec3(self._up(x) + skips[2])
        return self._up(x)


class MiniNet3D(nn.Module):
    """3D-MiniNet-tiny: ``(image, groups)`` of :func:`network_input` → logits ``(B, 20, 64, 2048)``."""

    def __init__(self, num_classes: int = NETWORK_CLASSES) -> None:
        super().__init__()
        self.backbone = MiniNet3DBackbone()
        self.decoder = MiniNet3DDecoder()
        self.head = nn.Sequential(nn.Conv2d(48, num_classes, 3, padding=1))

    def forward(self, image: torch.Tensor, groups: torch.Tensor) -> torch.Tensor:
        x, skips = self.backbone(image, groups)
        return self.head(self.decoder(x, skips))


def load_mininet3d(folder: str | Path) -> MiniNet3D:
    """The network with the three released state dicts of ``folder`` loaded strictly, in eval mode.

    Raises:
        MapFileError: a file is missing or unreadable, or its tensors do not fit the architecture
            (one line naming the file and the first missing, unexpected or misshapen key).
    """
    folder = Path(folder)
    net = MiniNet3D()
    for name, part in zip(FILES, (net.backbone, net.decoder, net.head)):
        path = folder / name
        try:
            sd = torch.load(path, map_location="cpu", weights_only=True)
        except FileNotFoundError:
            raise MapFileError(f"{path}: no such file (3D-MiniNet-tiny needs {', '.join(FILES)})") from None
        except Exception as exc:  # a corrupt pickle raises many kinds
            raise MapFileError(f"{path}: not a readable state dict ({type(exc).__name__})") from None
        if not isinstance(sd, dict):
            raise MapFileError(f"{path}: holds a {type(sd).__name__}, not a state dict")
        own = part.state_dict()
        missing = [k for k in own if k not in sd]
        extra = [k for k in sd if k not in own]
        wrong = [k for k in own if k in sd and tuple(sd[k].shape) != tuple(own[k].shape)]
        if missing or extra or wrong:
            what = (f"missing key {missing[0]!r}" if missing else f"unexpected key {extra[0]!r}" if extra
                    else f"key {wrong[0]!r} has shape {tuple(sd[wrong[0]].shape)}, expected {tuple(own[wrong[0]].shape)}")  # fmt: skip
            raise MapFileError(f"{path}: not 3D-MiniNet-tiny's {name} ({what}; {len(missing)} missing, "
                               f"{len(extra)} unexpected, {len(wrong)} misshapen)")  # fmt: skip
        part.load_state_dict(sd, strict=True)
    return net.eval()


def network_input(channels: np.ndarray | torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``channels (5, 64, 2048)`` raw range, x, y, z, remission (0 where no point) → the network's
    ``(image (1, 5, 64, 2048), groups (1, 11, 16, 8192))`` (module doc, step 1). Torch operations
    only, so that the network and its input export to ONNX as one graph."""
    raw = torch.as_tensor(channels, dtype=torch.float32)
    valid = (raw[0:1] > 0).to(raw.dtype)  # (1, H, W)
    mean = torch.tensor(MEANS, dtype=raw.dtype).view(5, 1, 1)
    std = torch.tensor(STDS, dtype=raw.dtype).view(5, 1, 1)
    norm = (raw - mean) / std * valid
    raw = raw * valid
    k = GROUP
    # (5, 16, G): each channel's 16 pixels per block, blocks in row-major order
    pts = F.unfold(raw[:, None], k, stride=k)
    mask = F.unfold(valid[None], k, stride=k)  # (1, 16, G)
    count = mask.sum(1, keepdim=True)
    centre = pts.sum(1, keepdim=True) / count.clamp(min=1.0)  # 0 for an empty block
    rel = (pts - centre) * mask
    dist = torch.sqrt((rel[1:4] ** 2).sum(0, keepdim=True))
    groups = torch.cat([F.unfold(norm[:, None], k, stride=k), rel, dist], 0)
    return norm[None], groups[None]


def _gauss_weights(search: int, sigma: float) -> np.ndarray:
    """``1 −`` a normalised search × search Gaussian (row-major): pixels near the centre weigh
    their range difference less, so they are the nearer neighbours."""
    c = np.arange(search) - (search - 1) / 2
    g = np.exp(-(c[None] ** 2 + c[:, None] ** 2) / (2 * sigma**2))
    return (1.0 - g / g.sum()).reshape(-1)


def knn_labels(range_image: np.ndarray, point_range: np.ndarray, image_labels: np.ndarray,
               rows: np.ndarray, cols: np.ndarray, num_classes: int, k: int = 7, search: int = 7,
               sigma: float = 1.0, cutoff: float = 2.0) -> npt.NDArray[np.int64]:  # fmt: skip
    """Each point's label by a vote of its ``k`` nearest pixels in range (module doc, step 5).

    Args:
        range_image: ``(H, W)`` range of the pixel's kept point (≤ 0 where none).
        point_range: ``(N,)`` each point's own range; ``rows``, ``cols``: its pixel.
        image_labels: ``(H, W)`` network labels.
        num_classes: K (label 0 is unlabelled and never voted for).

    The distance of a neighbour is ``|its range − the point's| · (1 − Gaussian(offset))`` (the
    window's centre takes the point's own range); neighbours past ``cutoff`` metres do not vote.
    Returns ``(N,)`` labels in ``1 … K − 1``.
    """
    if search % 2 == 0:
        raise ValueError(f"the KNN search window must be odd, got {search}")
    h, w = range_image.shape
    p = search // 2
    rng = np.pad(np.where(range_image > 0, range_image, np.inf).astype(np.float32), p, constant_values=np.inf)
    lab = np.pad(image_labels.astype(np.int64), p)
    dy, dx = np.divmod(np.arange(search * search), search)
    r = rows[:, None] + dy[None]
    c = cols[:, None] + dx[None]
    nb = rng[r, c]  # (N, S²)
    centre = (search * search) // 2
    nb[:, centre] = point_range
    dist = np.abs(nb - point_range[:, None]) * _gauss_weights(search, sigma)[None].astype(np.float32)
    idx = np.argpartition(dist, k - 1, axis=1)[:, :k]
    votes = np.take_along_axis(lab[r, c], idx, 1)
    votes[np.take_along_axis(dist, idx, 1) > cutoff] = num_classes  # past the cutoff: no vote
    counts = np.zeros((len(rows), num_classes + 1), np.int64)
    np.add.at(counts, (np.repeat(np.arange(len(rows)), k), votes.reshape(-1)), 1)
    return counts[:, 1:num_classes].argmax(1) + 1


class MiniNet3DLogits(nn.Module):
    """3D-MiniNet-tiny as evmap's range logit network: the range input of
    :func:`evmap.perception.segmenter.scan_input` ``(B, 5, 64, 2048)`` → logits ``(B, 19, 64,
    2048)`` of SemanticKITTI's 19 classes (the head's *unlabelled* output dropped; it was never a
    training target)."""

    def __init__(self, net: MiniNet3D) -> None:
        super().__init__()
        self.net = net

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        from .segmenter import RANGE_NORM_M

        if tuple(x.shape[-2:]) != (HEIGHT, WIDTH) or x.shape[1] != 5:
            raise ValueError(f"3D-MiniNet-tiny takes a (B, 5, {HEIGHT}, {WIDTH}) range image, got {tuple(x.shape)}")
        scale = torch.tensor([RANGE_NORM_M] * 4 + [1.0], dtype=torch.float32, device=x.device).view(5, 1, 1)
        out = [self.net(*network_input(one.float() * scale))[:, 1:] for one in x]  # metres again
        return torch.cat(out)


def load_mininet3d_segmenter(folder: str | Path, evidence: str = "exp"):
    """``(segmenter, class names)``: :class:`MiniNet3DLogits` of ``folder``'s weights as an
    evidential range segmenter (:class:`evmap.perception.segmenter.EvidentialSegmenter`)."""
    from evmap.datasets.semantickitti import CLASS_NAMES

    from .segmenter import EvidentialSegmenter

    seg = EvidentialSegmenter(MiniNet3DLogits(load_mininet3d(folder)), len(CLASS_NAMES), evidence, "range")
    return seg.eval(), CLASS_NAMES
