"""``map-info map.npz``: what a saved map holds — voxels, bounds, classes, ignorance, conflict, α,
confidence (and what its calibration was fitted on),
and the config it was built with (``config.yaml`` beside it, when there is one)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import numpy as np
import typer

from .common import VersionOption, guarded

info_app = typer.Typer(add_completion=False, rich_markup_mode=None, pretty_exceptions_enable=False)


def map_summary(path: str | Path) -> dict:
    """The figures ``map-info`` prints, as a dict."""
    from evmap.mapping.voxel_map import VoxelMap

    vm = VoxelMap.load(path)
    v = vm.decode()
    k = vm.num_classes
    counts = np.bincount(v.labels, minlength=k) if len(v) else np.zeros(k, int)

    def mean(a):
        a = np.asarray(a, float) if a is not None else np.zeros(0)
        return float(np.nanmean(a)) if a.size and np.isfinite(a).any() else None

    out = {
        "path": str(path),
        "voxels": len(v),
        "voxel_size_m": vm.voxel_size_m,
        "fusion": vm.fusion,
        "policy": vm.policy,
        "labelled_by": vm.labelled_by,
        "bounds_m": None
        if not len(v)
        else {"min": v.centers.min(0).round(4).tolist(), "max": v.centers.max(0).round(4).tolist()},
        "classes": {name: int(c) for name, c in zip(vm.class_names, counts)},
        "mean_ignorance": mean(v.ignorance),
        "mean_confidence": mean(v.confidence),
        "calibration": vm.calibration.fitted_with if vm.calibration is not None else None,
        "mean_conflict": mean(v.conflict[v.n_obs > 1]) if len(v) else None,
        "mean_alpha": mean(v.mean_alpha),
        "mean_observations": mean(v.n_obs),
        "bytes": vm.nbytes,
    }
    config = Path(path).parent / "config.yaml"
    out["config"] = config.read_text() if config.is_file() else None
    return out


def compare_maps(a: str | Path, b: str | Path) -> dict:
    """How two maps differ: voxel sets, observation counts, and the largest difference of the
    class probabilities, ignorance and conflict over their common voxels."""
    from evmap.mapping.voxel_map import VoxelMap

    va, vb = VoxelMap.load(a).decode(), VoxelMap.load(b).decode()
    common, ia, ib = np.intersect1d(va.keys, vb.keys, return_indices=True)

    def worst(x, y):
        return float(np.abs(x[ia] - y[ib]).max()) if len(common) else 0.0

    return {"voxels": [len(va), len(vb)], "common_voxels": len(common),
            "same_voxels": len(common) == len(va) == len(vb),
            "same_n_obs": bool(len(common) and np.array_equal(va.n_obs[ia], vb.n_obs[ib])),
            "max_abs_diff_probs": worst(va.probs, vb.probs),
            "max_abs_diff_ignorance": worst(va.ignorance, vb.ignorance),
            "max_abs_diff_conflict": worst(np.nan_to_num(va.conflict), np.nan_to_num(vb.conflict)),
            "same_labels": float(np.mean(va.labels[ia] == vb.labels[ib])) if len(common) else 0.0}  # fmt: skip


@info_app.command()
def info(
    path: Annotated[
        Path, typer.Argument(help="A map.npz written by map-build (or VoxelMap.save).")
    ],
    compare: Annotated[
        Path | None, typer.Option(help="Another map.npz: print how the two differ, and exit.")
    ] = None,
    show_version: VersionOption = False,
) -> None:
    """Print voxels, bounds, class histogram, mean ignorance / conflict / alpha and the build config."""
    if compare is not None:
        c = guarded("map-info", lambda: compare_maps(path, compare))
        typer.echo(f"{path} vs {compare}: {c['voxels'][0]} and {c['voxels'][1]} voxels, {c['common_voxels']} common "
                   f"(same voxels: {'yes' if c['same_voxels'] else 'no'}; same n_obs: {'yes' if c['same_n_obs'] else 'no'}); "
                   f"max |diff| probabilities {c['max_abs_diff_probs']:.2e}, ignorance {c['max_abs_diff_ignorance']:.2e}, "
                   f"conflict {c['max_abs_diff_conflict']:.2e}; same label on {100 * c['same_labels']:.2f} % of common voxels")  # fmt: skip
        return
    s = guarded("map-info", lambda: map_summary(path))
    typer.echo(f"{s['path']}: {s['voxels']} voxels of {s['voxel_size_m']:g} m, fusion {s['fusion']} "
               f"({s['policy']}), {s['bytes'] / 2**20:.1f} MiB")  # fmt: skip
    if s["labelled_by"]:
        typer.echo(f"labelled by {s['labelled_by']}")
    if s["bounds_m"]:
        lo, hi = s["bounds_m"]["min"], s["bounds_m"]["max"]
        typer.echo(
            f"bounds (m): x {lo[0]:.2f} .. {hi[0]:.2f}, y {lo[1]:.2f} .. {hi[1]:.2f}, z {lo[2]:.2f} .. {hi[2]:.2f}"
        )
    total = max(s["voxels"], 1)
    for name, c in sorted(s["classes"].items(), key=lambda kv: -kv[1]):
        if c:
            typer.echo(f"  {name:20s} {c:9d}  {100 * c / total:5.1f} %")

    def fmt(x):
        return "n/a" if x is None else f"{x:.3f}"

    typer.echo(f"mean ignorance {fmt(s['mean_ignorance'])}, mean conflict {fmt(s['mean_conflict'])} "
               f"(voxels seen twice or more), mean alpha {fmt(s['mean_alpha'])}, "
               f"mean observations {fmt(s['mean_observations'])}")  # fmt: skip
    from evmap.mapping.confidence import UNCALIBRATED

    cal = s["calibration"]
    how = (f"calibrated P(label right), fitted on {cal.get('segmenter', '?')} {cal.get('sequence', '?')} frames "
           f"{cal.get('frames', '?')}" if cal else f"uncalibrated: {UNCALIBRATED}")  # fmt: skip
    typer.echo(f"mean confidence {fmt(s['mean_confidence'])} ({how})")
    if s["config"]:
        typer.echo("built with (config.yaml):")
        typer.echo("  " + s["config"].rstrip().replace("\n", "\n  "))
    else:
        typer.echo("no config.yaml beside the map")


def main() -> None:
    """Console entry point of ``map-info``."""
    info_app()
