"""The pretrained models evmap knows by name, where they are looked for, and how a user gets them.

Every entry names its files by a path relative to a *models folder* (``<folder>/<file>``, the
layout of ``../shared/models``), with their size in bytes, sha256, licence and the public URL of
the upstream file. A models folder is looked for, first found:

1. ``--models DIR`` (``models=`` here),
2. ``$EVMAP_MODELS``,
3. the cache (:func:`cache_dir`: ``$XDG_CACHE_HOME/evmap/models``, else ``~/.cache/evmap/models``),
4. ``../shared/models`` beside the checkout.

:func:`fetch` copies an entry's files into the cache from a folder (offline, ``--from
../shared/models``) or over HTTP(S) (``--from URL`` = a base URL laid out like a models folder,
or the upstream URLs when no source is given). Each file is streamed into a temporary file beside
its destination, checked against its size and sha256, and only then renamed into place, so an
interrupted, truncated or corrupt download leaves nothing in the cache. Nothing is ever fetched
unasked: presets only *look* (:func:`find_file`).
"""

from __future__ import annotations

import hashlib
import http.client
import os
import shutil
import tempfile
import urllib.error
import urllib.request
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from evmap.mapping.map_files import MapFileError

_CHECKOUT_MODELS = Path(__file__).resolve().parents[2] / "shared" / "models"


class ModelFetchError(MapFileError):
    """A model cannot be fetched or verified (one line naming the file)."""


@dataclass(frozen=True)
class ModelFile:
    """One file of a registered model.

    Attributes:
        path: relative path inside a models folder, ``<folder>/<file>``.
        bytes: exact size.
        sha256: hex digest of the whole file.
        url: the public upstream location of this exact file ("" when there is none: the file
            is fetched only ``--from`` a folder or a mirror).
    """

    path: str
    bytes: int
    sha256: str
    url: str


@dataclass(frozen=True)
class ModelEntry:
    """A registered model: ``name`` (what ``map-models`` and presets call it), ``task``, its
    ``files``, ``licence`` and a one-line ``source``."""

    name: str
    task: str
    files: tuple[ModelFile, ...]
    licence: str
    source: str

    @property
    def bytes(self) -> int:
        return sum(f.bytes for f in self.files)


_MLC = "https://github.com/mlcommons"

REGISTRY: dict[str, ModelEntry] = {
    e.name: e
    for e in (
        ModelEntry(
            "deeplabv3-ade20k", "RGB segmentation, ADE20K 32 classes (LiteRT int8)",
            (ModelFile("deeplabv3-ade20k/deeplabv3_mnv2_ade20k_int8.tflite", 2_937_616,
                       "3960571f5e2de1cec771a8f7a15b86f31b94cceccac8d993addbc1e29829de6a",
                       f"{_MLC}/mobile_models/raw/562065f917c78513f1134ae397456cca3f0ba62f/v0_7/tflite/"
                       "deeplabv3_mnv2_ade20k_int8.tflite"),),
            "Apache-2.0", "MLPerf Mobile v0.7 model files (mlcommons/mobile_models, v0_7/tflite/)",
        ),
        ModelEntry(
            "mosaic-ade20k", "RGB segmentation, ADE20K 32 classes (LiteRT uint8, MOSAIC R3)",
            (ModelFile("mosaic-ade20k/mobile_segmenter_r3_quant_argmax_uint8.tflite", 1_978_152,
                       "53a2151e0868d32c91139756efac2569e4e073d831aeb3e6232eceb52e134ef3",
                       f"{_MLC}/mobile_open/raw/86a873714efd/vision/mosaic/models_and_checkpoints/R3/"
                       "mobile_segmenter_r3_quant_argmax_uint8.tflite"),),
            "Apache-2.0 (MLCommons)", "mlcommons/mobile_open at 86a873714efd, vision/mosaic/models_and_checkpoints/R3/",
        ),
        ModelEntry(
            "autoseg-edgetpu-xs-ade20k", "RGB segmentation, ADE20K 32 classes (LiteRT int8)",
            (ModelFile("autoseg-edgetpu-xs-ade20k/lite-model_edgetpu_vision_autoseg-edgetpu_fused_argmax_xs_1.tflite",
                       3_050_448, "9b32c61b0d0bdf2fef8bc390aab44d62fef797f62a853e1466c46ef3a2a552b1",
                       "https://github.com/com5036/Document-scan-app/raw/926e569ea2d7/assets/"
                       "lite-model_edgetpu_vision_autoseg-edgetpu_fused_argmax_xs_1.tflite"),),
            "Apache-2.0 (TF Hub; the hosting repository states none)",
            "TF Model Garden AutoSeg-EdgeTPU-XS (TF Hub edgetpu/vision/autoseg-edgetpu/fused_argmax/xs/1)",
        ),
        ModelEntry(
            "deeplabv3-ade20k-150", "RGB segmentation, ADE20K 150 classes (LiteRT, int8 weights)",
            (ModelFile("deeplabv3-ade20k-150/lite-model_deeplabv3-mobilenetv2-ade20k_1_default_1.tflite",
                       2_415_896, "9476784566f88bf0bdc3169f0012fb7d08857b325811d8c1aaf5ada1c0d4e4f9",
                       "https://github.com/ucalyptus/SIH-Stargazers/raw/34dc5cb5d4ef/models/segmentation/"
                       "lite-model_deeplabv3-mobilenetv2-ade20k_1_default_1.tflite"),),
            "Apache-2.0 (TF Hub)", "TF Hub sayakpaul/deeplabv3-mobilenetv2-ade20k",
        ),
        ModelEntry(
            "3d-mininet-tiny", "LiDAR segmentation, SemanticKITTI 19 classes (torch state dicts)",
            tuple(ModelFile(f"3d-mininet-tiny/{name}", size, digest,
                            "https://github.com/Shathe/3D-MiniNet/raw/21a27838f3a4/pytorch_code/lidar-bonnetal/"
                            f"train/tasks/semantic/models/3D-MiniNet-tiny/{name}")
                  for name, size, digest in (
                      ("backbone", 1_772_843, "e9a36ae69c420a9533addbb17160ec9d3f21a611fa3f7e293f54e37ff3c4a5d1"),
                      ("segmentation_decoder", 117_689, "67f118b5ba9777177bb6e31b48a49021ce4835f8f9189c83d0323b531c74810c"),
                      ("segmentation_head", 35_184, "ed5edc184e16d5d1566ac0a0642cea4ea491693008bd577e00e6da48423e4c7c"))),
            "MIT", "Shathe/3D-MiniNet at 21a27838f3a4 (Alonso et al., RA-L/IROS 2020)",
        ),
        ModelEntry(
            "espnetv2-voc", "RGB segmentation, PASCAL VOC 21 classes (ONNX, 240×320)",
            (ModelFile("espnetv2-voc/espnetv2_s2_voc_240x320.onnx", 5_516_945,
                       "355df4d6ff8ac8648eef01d8201edb5173dc7dc442116f3d220edd2b32d9e7cf", ""),),
            "MIT", "an ONNX export of the public EdgeNets release's espnetv2_s_2.0_pascal_384x384.pth "
            "(Mehta et al., CVPR 2019); no upstream file of the export: fetch it --from a folder",
        ),
        ModelEntry(
            "espnet-cityscapes", "RGB segmentation, Cityscapes 19 classes (torch state dict)",
            (ModelFile("espnet/espnet_p_2_q_8.pth", 1_501_621,
                       "343b0e77e8545d36113c4f3efbf1ee349256f25c97c9f9d5ddefe45f2f49763e",
                       "https://github.com/sacmehta/ESPNet/raw/f35e34e4fa03b0bfb97464263ae38c6236ddb5c1/pretrained/"
                       "decoder/espnet_p_2_q_8.pth"),),
            "MIT", "the public ESPNet release (Mehta et al., ECCV 2018)",
        ),
    )
}  # fmt: skip


def cache_dir() -> Path:
    """``$XDG_CACHE_HOME/evmap/models``, else ``~/.cache/evmap/models``."""
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "evmap" / "models"


def models_dirs(models: str | Path | None = None) -> list[Path]:
    """The models folders looked in, in order (module doc)."""
    out = [Path(models)] if models else []
    if os.environ.get("EVMAP_MODELS"):
        out.append(Path(os.environ["EVMAP_MODELS"]))
    out += [cache_dir(), _CHECKOUT_MODELS]
    return list(dict.fromkeys(out))


def find_file(rel_path: str, models: str | Path | None = None) -> Path | None:
    """``rel_path`` (``<folder>/<file>``) in the first models folder holding it — at that path or,
    in a folder of loose files, by its file name — or None."""
    name = Path(rel_path).name
    for d in models_dirs(models):
        for p in (d / rel_path, d / name):
            if p.is_file():
                return p
    return None


def entry(name: str) -> ModelEntry:
    """The registered model ``name`` (``ValueError`` listing the names otherwise)."""
    if name not in REGISTRY:
        raise ValueError(f"unknown model {name!r}; known: {', '.join(REGISTRY)}")
    return REGISTRY[name]


def fetch_command(name: str) -> str:
    """The command line that puts model ``name`` into the cache."""
    if not all(f.url for f in entry(name).files):
        return f"map-models fetch {name} --from DIR|URL (it has no public upstream file)"
    return f"map-models fetch {name} (or map-models fetch {name} --from DIR|URL)"


def missing_message(name: str, models: str | Path | None = None) -> str:
    """One line: which model is missing, where it was looked for, the exact fetch command."""
    e = entry(name)
    where = ", ".join(str(d) for d in models_dirs(models))
    return (
        f"the model {name} ({Path(e.files[0].path).name}) was not found in {where}; get it with: "
        f"{fetch_command(name)}"
    )


def path_of(name: str, models: str | Path | None = None) -> Path | None:
    """The first file of ``name`` where it is found, or None."""
    return find_file(entry(name).files[0].path, models)


def is_url(source: str) -> bool:
    return source.split(":", 1)[0].lower() in ("http", "https", "file")


def _open_source(f: ModelFile, source: str | None) -> tuple[Callable[[], object], str]:
    """A function opening ``f``'s bytes as a binary stream from ``source``, and its name."""
    if source is None and not f.url:
        raise ModelFetchError(f"{f.path} has no public upstream file; fetch it --from a models folder or a mirror URL")
    if source is None or is_url(source):
        url = f.url if source is None else source.rstrip("/") + "/" + f.path
        return (lambda: urllib.request.urlopen(url, timeout=60)), url
    folder = Path(source)
    if not folder.is_dir():
        raise ModelFetchError(f"{folder}: no such folder (--from)")
    for p in (folder / f.path, folder / Path(f.path).name):
        if p.is_file():
            return (lambda p=p: p.open("rb")), str(p)
    raise ModelFetchError(f"{folder}: holds no {f.path} (nor {Path(f.path).name})")


def verify(path: Path, f: ModelFile) -> str | None:
    """None when ``path`` is ``f`` (size and sha256), else what is wrong (a short phrase)."""
    size = path.stat().st_size
    if size != f.bytes:
        return f"{size} bytes, expected {f.bytes}"
    digest = _sha256(path)
    return None if digest == f.sha256 else f"sha256 {digest[:12]}…, expected {f.sha256[:12]}…"


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def fetch(e: ModelEntry | str, source: str | None = None, cache: Path | None = None,
          force: bool = False) -> list[Path]:  # fmt: skip
    """Copy model ``e``'s files into ``cache`` (default :func:`cache_dir`) from ``source``.

    A file already in the cache with the right checksum is kept (unless ``force``).

    Returns:
        The cached paths, one per file.

    Raises:
        ModelFetchError: the source lacks a file, cannot be read, or gives bytes whose size or
            sha256 differ from the registry's (one line naming the file); the cache then holds
            nothing of that file.
    """
    e = entry(e) if isinstance(e, str) else e
    root = Path(cache) if cache is not None else cache_dir()
    out = []
    for f in e.files:
        dest = root / f.path
        if dest.is_file() and not force and verify(dest, f) is None:
            out.append(dest)
            continue
        opener, where = _open_source(f, source)
        dest.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{dest.name}.", suffix=".part", dir=dest.parent)
        try:
            with os.fdopen(fd, "wb") as out_fh:
                try:
                    with opener() as src:
                        shutil.copyfileobj(src, out_fh, 1 << 20)
                except (OSError, urllib.error.URLError, http.client.HTTPException, ValueError) as exc:
                    reason = getattr(exc, "reason", None) or getattr(exc, "strerror", None) or exc
                    if isinstance(exc, urllib.error.HTTPError):
                        reason = f"HTTP {exc.code} {exc.reason}"
                    elif isinstance(exc, http.client.IncompleteRead):
                        reason = f"the download broke off after {len(exc.partial)} bytes"
                    raise ModelFetchError(f"{where}: cannot read {f.path} ({reason})") from None
            problem = verify(Path(tmp), f)
            if problem is not None:
                raise ModelFetchError(f"{where}: {f.path} is corrupt or truncated ({problem}); nothing cached")
            os.replace(tmp, dest)
        finally:
            if os.path.exists(tmp):
                os.unlink(tmp)
        out.append(dest)
    return out
