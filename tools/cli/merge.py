"""``map-merge A.npz B.npz … --out DIR``: maps of separate recordings or robots merged into one.

Maps in one world frame merge exactly (additive states are summed, in any order); ``--transform
MAP=FILE`` first moves a map by a rigid 4×4 matrix (text file, 4 rows of 4 numbers; FILE maps that
map's frame into the first map's), re-binning its voxels by centre (approximate; see
:mod:`evmap.mapping.merge`). Runs of ``map-build --mesh`` (a ``tsdf.npz`` beside each map) merge
their TSDFs too, exactly (weighted sums), and get ``mesh.ply``; a moved map's TSDF, or a set where
some maps have none, is not merged (``merge.json → mesh`` says why).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import numpy as np
import typer

from .common import VersionOption, _fail, guarded

merge_app = typer.Typer(add_completion=False, rich_markup_mode=None, pretty_exceptions_enable=False)


def read_transform(path: str | Path) -> np.ndarray:
    """A rigid 4×4 matrix from a text file (``MapFileError``/``DatasetError`` naming it otherwise)."""
    from evmap.datasets.frame_files import check_rigid
    from evmap.mapping.map_files import MapFileError

    try:
        T = np.loadtxt(path, dtype=np.float64, ndmin=2)
    except (OSError, ValueError) as exc:
        raise MapFileError(
            f"{path}: not a readable 4x4 matrix ({' '.join(str(exc).split())[:120]})"
        ) from None
    return check_rigid(T, str(path))


def merge_files(
    paths: list[Path], out: Path, transforms: dict[str, str], with_probs: bool = False
) -> dict:
    """Load, check, merge and write ``out/map.npz``, ``out/map.ply`` and ``out/merge.json``."""
    from evmap.mapping.merge import merge_maps
    from evmap.mapping.voxel_map import VoxelMap

    names = [str(p) for p in paths]
    unknown = set(transforms) - set(names)
    if unknown:
        raise ValueError(
            f"--transform names {sorted(unknown)[0]!r}, which is not one of the maps to merge"
        )
    maps = [VoxelMap.load(p) for p in paths]
    moved = {names.index(k): read_transform(v) for k, v in transforms.items()}
    merged = merge_maps(maps, names, moved)
    out.mkdir(parents=True, exist_ok=True)
    merged.save(out / "map.npz")
    merged.to_ply(out / "map.ply", with_probs=with_probs)
    report = {"inputs": [{"path": n, "voxels": len(m), "transform": transforms.get(n)} for n, m in zip(names, maps)],
              "voxels": len(merged), "voxel_size_m": merged.voxel_size_m, "fusion": merged.fusion,
              "exact": not moved}  # fmt: skip
    cals = [m.calibration.to_json() if m.calibration is not None else None for m in maps]
    report["calibration_note"] = (None if len(set(cals)) == 1 else
                                  f"the maps were decoded with different map calibrations; the merged map "
                                  f"takes {names[0]}'s ({'none' if cals[0] is None else 'calibrated'})")  # fmt: skip
    from evmap.base.files import atomic_write

    from ..stages.references import differ_note

    report["references_note"] = differ_note(maps, names)
    report["mesh"] = merge_meshes(paths, out, merged, bool(moved), with_probs)
    with atomic_write(out / "merge.json", "w") as fh:
        json.dump(report, fh, indent=2)
    return report


def merge_meshes(paths: list[Path], out: Path, merged, moved: bool, with_probs: bool) -> dict:
    """The maps' TSDFs merged into ``out/tsdf.npz`` and ``out/mesh.ply`` of ``merged``;
    ``{"merged": False, "reason": …}`` when they cannot be (no error: the map is merged)."""
    from evmap.mapping.map_files import load_npz, save_npz
    from evmap.mapping.mesh import mesh_of
    from evmap.mapping.tsdf import TSDFVolume, merge_arrays

    have = [p.with_name("tsdf.npz") for p in paths if p.with_name("tsdf.npz").is_file()]
    if not have:
        return {"merged": False, "reason": "no map has a tsdf.npz beside it"}
    if len(have) < len(paths):
        return {"merged": False, "reason": f"only {len(have)} of the {len(paths)} maps have a tsdf.npz beside them"}
    if moved:
        return {"merged": False, "reason": "--transform: a moved TSDF would need its frames integrated again"}
    parts = [load_npz(p) for p in have]
    volumes = [TSDFVolume.from_arrays(a, str(p)) for a, p in zip(parts, have)]
    if any(not v.same_settings(volumes[0]) for v in volumes[1:]):
        return {"merged": False, "reason": "the TSDFs differ in voxel size, truncation or depth range"}
    volume = TSDFVolume.from_arrays(merge_arrays(parts), "merged TSDF")
    save_npz(out / "tsdf.npz", volume.to_arrays())
    mesh = mesh_of(volume, merged)
    if len(mesh.triangles):
        mesh.to_ply(out / "mesh.ply", "class", with_probs)
    return {"merged": True, "vertices": len(mesh), "triangles": int(len(mesh.triangles))}


@merge_app.command()
def merge(
    maps: Annotated[
        list[Path], typer.Argument(help="Maps (map.npz) to merge; the first sets the frame.")
    ],
    out: Annotated[
        Path, typer.Option("--out", help="Output folder (map.npz, map.ply, merge.json).")
    ],
    transform: Annotated[
        list[str] | None,
        typer.Option(
            help="MAP=FILE: move MAP by the 4x4 rigid matrix in FILE first (re-binned by voxel centre; approximate)."
        ),
    ] = None,
    ply_with_probs: Annotated[
        bool, typer.Option(help="Write class probabilities into the PLY.")
    ] = False,
    show_version: VersionOption = False,
) -> None:
    """Merge evmap maps of separate recordings or robots (exact in one frame).

    Example: map-merge runs/a/map.npz runs/b/map.npz --transform runs/b/map.npz=b_to_a.txt --out runs/ab
    """
    pairs = {}
    for item in transform or []:
        if "=" not in item:
            _fail("map-merge", f"--transform {item!r}: expected MAP=FILE")
        key, value = item.split("=", 1)
        pairs[key] = value
    r = guarded("map-merge", lambda: merge_files(list(maps), out, pairs, ply_with_probs))
    sizes = " + ".join(str(i["voxels"]) for i in r["inputs"])
    typer.echo(f"map-merge: {len(r['inputs'])} maps ({sizes} voxels) -> {r['voxels']} voxels"
               f"{'' if r['exact'] else ' (re-binned: approximate)'}; wrote {out / 'map.npz'}, {out / 'map.ply'}, "
               f"{out / 'merge.json'}")  # fmt: skip
    if r["calibration_note"]:
        typer.echo(f"map-merge: note: {r['calibration_note']}")
    if r["references_note"]:
        typer.echo(f"map-merge: note: {r['references_note']}")
    mesh = r["mesh"]
    if mesh["merged"]:
        typer.echo(f"map-merge: TSDFs merged: {mesh['triangles']} triangles; wrote {out / 'tsdf.npz'}, {out / 'mesh.ply'}")
    elif mesh["reason"] != "no map has a tsdf.npz beside it":
        typer.echo(f"map-merge: note: no mesh: {mesh['reason']}")


def main() -> None:
    """Console entry point of ``map-merge``."""
    merge_app()
