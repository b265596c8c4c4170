"""``map-export onnx``: evmap's networks (FastFCN + α-Net, ESPNet, the LiDAR model) as ONNX files
that ``map-build --segmenter onnx`` and ``--alpha-checkpoint`` read, or any onnxruntime user;
``map-export mesh``: a saved run's semantic mesh (``mesh.ply``) rebuilt from its map and TSDF."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from .common import VersionOption, _fail, guarded

export_app = typer.Typer(
    add_completion=False,
    rich_markup_mode=None,
    no_args_is_help=True,
    pretty_exceptions_enable=False,
)


def parse_sizes(text: str) -> list[tuple[int, int]]:
    """``"480x640,240x320"`` → ``[(480, 640), (240, 320)]`` (height × width)."""
    sizes = []
    for part in text.split(","):
        try:
            h, w = (int(v) for v in part.strip().lower().split("x"))
        except ValueError:
            raise ValueError(
                f"--size: expected HEIGHTxWIDTH[,HEIGHTxWIDTH…], got {text!r}"
            ) from None
        if h < 16 or w < 16:
            raise ValueError(f"--size: {h}x{w} is too small (at least 16x16)")
        sizes.append((h, w))
    return sizes


def export_onnx(segmenter: str, checkpoint: Path | None, out: Path, sizes: list[tuple[int, int]],
                lidar: bool = False, alpha_checkpoint: Path | None = None) -> list[Path]:  # fmt: skip
    """Write ``<name>_<H>x<W>.onnx`` (and ``alpha-<α name>_<H>x<W>.onnx`` when the α-Net
    applies: the segmenter's own, or ``alpha_checkpoint``'s) per size plus ``classes.txt`` into
    ``out``; returns the files written."""
    from evmap.base.files import atomic_write
    from evmap.perception.onnx_export import export_alpha_net, export_segmenter

    from ..perception_loader import SegmenterOptions, load_perception

    loaded = load_perception(
        segmenter,
        checkpoint,
        None if alpha_checkpoint is None else str(alpha_checkpoint),
        SegmenterOptions(backend="torch", lidar=lidar),
    )
    seg, alpha, names = loaded.segmenter, loaded.alpha_net, loaded.class_names
    kind = seg.input_kind
    if kind not in ("rgb", "range"):
        raise ValueError(
            f"{loaded.checkpoint}: input kind {kind!r} cannot be exported (rgb | range)"
        )
    stem = "espnet" if segmenter == "espnet" else Path(loaded.checkpoint).stem
    written = []
    for h, w in sizes:
        written.append(export_segmenter(seg, names, out / f"{stem}_{h}x{w}.onnx", (h, w),
                                        loaded.temperature, str(loaded.checkpoint)))  # fmt: skip
        if alpha is not None and not hasattr(
            alpha, "rgb"
        ):  # a dual α-Net has two inputs per branch
            c = 5 if kind == "range" else 3
            written.append(export_alpha_net(alpha, out / f"alpha-{Path(loaded.alpha_source).stem}_{h}x{w}.onnx", (h, w), len(names),
                                            c, loaded.alpha_source))  # fmt: skip
    with atomic_write(out / "classes.txt", "w") as fh:
        fh.write("\n".join(names) + "\n")
    return [*written, out / "classes.txt"]


@export_app.callback()
def _root(show_version: VersionOption = False) -> None:
    """Export evmap's networks."""


@export_app.command("onnx")
def onnx(
    out: Annotated[Path, typer.Option("--out", help="Output folder.")],
    segmenter: Annotated[str, typer.Option(help="evmap | espnet.")] = "evmap",
    checkpoint: Annotated[
        Path | None,
        typer.Option(help="evmap checkpoint (default: the shipped one) or ESPNet .pth weights."),
    ] = None,
    size: Annotated[
        str | None,
        typer.Option(
            help="Input size(s) HEIGHTxWIDTH, comma-separated (default 480x640; --lidar 64x2048)."
        ),
    ] = None,
    lidar: Annotated[
        bool, typer.Option("--lidar", help="The shipped LiDAR range model (64xW range images).")
    ] = False,
    int8: Annotated[
        str | None,
        typer.Option(
            "--int8",
            help="Also write <name>_<H>x<W>.int8.onnx, int8 static quantisation calibrated on "
            "frames of this camera sequence.",
        ),
    ] = None,
    int8_frames: Annotated[
        str, typer.Option(help="--int8: START:STOP[:STEP] calibration frames of the sequence.")
    ] = "0:100:10",
    alpha_checkpoint: Annotated[
        Path | None,
        typer.Option(
            help="Export this alpha checkpoint's alpha-net instead of the segmenter's own "
            "(e.g. tools/data/alpha_rgb_max.pt)."
        ),
    ] = None,
) -> None:
    """Write a segmenter (and its alpha-net) as ONNX with evmap metadata (classes, evidence rule,
    input normalisation, temperature).

    Example: map-export onnx --out onnx/ --size 240x320,480x640
    then: map-build SEQ --segmenter onnx --checkpoint onnx/room_rgb_cnn_480x640.onnx
          --alpha-checkpoint onnx/alpha-alpha_rgb_mask_480x640.onnx
    """
    if segmenter not in ("evmap", "espnet"):
        _fail("map-export", f"--segmenter must be evmap or espnet, got {segmenter!r}")
    if int8 and lidar:
        _fail("map-export", "--int8 calibrates on camera frames; drop --lidar")
    files = guarded(
        "map-export",
        lambda: export_onnx(
            segmenter,
            checkpoint,
            out,
            parse_sizes(size or ("64x2048" if lidar else "480x640")),
            lidar,
            alpha_checkpoint,
        ),
    )
    for f in files:
        typer.echo(f"map-export: wrote {f}")
    if int8:
        for q in guarded("map-export", lambda: quantize_exported(files, int8, int8_frames)):
            typer.echo(f"map-export: wrote {q['path']} (int8, {q['frames']} calibration frames; "
                       f"{q['bytes_float'] / 1e6:.1f} MB -> {q['bytes_int8'] / 1e6:.1f} MB)")  # fmt: skip


@export_app.command("mesh")
def mesh(
    map_path: Annotated[Path, typer.Argument(metavar="MAP", help="A run's map.npz (its tsdf.npz beside it).")],
    out: Annotated[Path | None, typer.Option("--out", help="The PLY to write (default: mesh.ply beside MAP).")] = None,
    tsdf: Annotated[Path | None, typer.Option(help="The TSDF (default: tsdf.npz beside MAP).")] = None,
    colors: Annotated[str, typer.Option(help="class | image: vertex colours.")] = "class",
    with_probs: Annotated[bool, typer.Option("--with-probs", help="Write every class probability.")] = False,
    min_weight: Annotated[float, typer.Option(help="Marching cubes over voxels integrated this often.")] = 1.0,
) -> None:
    """Rebuild mesh.ply from a run of map-build --mesh: marching cubes on its TSDF, each vertex
    carrying its map voxel's class, belief, ignorance, conflict, mean alpha and observations.

    Example: map-export mesh runs/kitchen/map.npz --colors image
    """
    from evmap.mapping.mesh import MESH_COLORS, mesh_from_files

    if colors not in MESH_COLORS:
        _fail("map-export", f"--colors must be one of {', '.join(MESH_COLORS)}, got {colors!r}")
    if min_weight <= 0:
        _fail("map-export", "--min-weight must be > 0")
    semantic = guarded("map-export", lambda: mesh_from_files(map_path, tsdf, min_weight))
    if len(semantic.triangles) == 0:
        _fail("map-export", f"{tsdf or map_path.with_name('tsdf.npz')}: the TSDF holds no surface; no mesh written")
    target = out or map_path.with_name("mesh.ply")
    guarded("map-export", lambda: semantic.to_ply(target, colors, with_probs))
    typer.echo(f"map-export: wrote {target} ({len(semantic)} vertices, {len(semantic.triangles)} triangles, "
               f"{semantic.observed.mean():.1%} of the vertices on a map voxel)")  # fmt: skip


def quantize_exported(files: list[Path], sequence: str, frames: str) -> list[dict]:
    """The int8 model beside each exported segmenter in ``files`` (α-Nets stay float), calibrated
    on ``frames`` (``START:STOP[:STEP]``) of the camera ``sequence``."""
    from evmap.datasets import open_sequence
    from evmap.perception.quantize import quantize_segmenter

    parts = frames.split(":")
    try:
        start, stop, step = (int(p) if p else None for p in (parts + ["", "", ""])[:3])
    except ValueError:
        raise ValueError(f"--int8-frames: expected START:STOP[:STEP], got {frames!r}") from None
    seq = open_sequence(sequence)
    picked = range(len(seq))[slice(start, stop, step)]
    if not picked:
        raise ValueError(f"--int8-frames {frames}: no frames of {sequence} ({len(seq)} frames)")
    if seq[picked[0]].rgb is None:
        raise ValueError(f"{sequence}: int8 calibration needs camera frames")
    out = []
    for f in files:
        if f.suffix == ".onnx" and not f.name.startswith("alpha-"):
            target = f.with_name(f"{f.stem}.int8.onnx")
            out.append(quantize_segmenter(f, target, (seq[i].rgb for i in picked),
                                          f"{sequence} frames {frames}"))  # fmt: skip
    return out


def main() -> None:
    """Console entry point of ``map-export``."""
    export_app()
