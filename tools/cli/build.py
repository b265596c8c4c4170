"""``map-build``: a fused evidential voxel map from recorded sequences (one process or Ray workers)."""

from __future__ import annotations

import inspect
from pathlib import Path
from typing import Annotated, Any

import typer

from .common import (
    DEMO_CORRUPTIONS,
    DEMO_SEQUENCE,
    PanelledCommand,
    VersionOption,
    _fail,
    _Progress,
    guarded,
)
from .options import option_fields, parameters
from .options import overrides as option_overrides

build_app = typer.Typer(add_completion=False, rich_markup_mode=None, pretty_exceptions_enable=False)


class _BuildCommand(PanelledCommand):
    """map-build's options in the groups of docs/guide/mapping.md (each field's ``panel``)."""

    panels = {"--config": "Outputs", "--dump-config": "Outputs", "--list-topics": "Input: ROS bags and MCAP"}
    order = ("Input", "Input: ROS bags and MCAP", "Network", "Network: ONNX files", "Network: saved predictions",
             "Trust", "Fusion", "Mesh", "Outputs", "Viewer (rerun)", "Scale (Ray workers, shards)")  # fmt: skip


FIELDS = option_fields()
#: The options that are no config key: what to read, what to print, and a bag's topic list.
COMMAND_ONLY = ("--config", "--dump-config", "--list-topics")
_FIXED = [
    inspect.Parameter("sequences", inspect.Parameter.KEYWORD_ONLY, default=None, annotation=Annotated[
        list[str] | None,
        typer.Argument(metavar="SEQUENCE", help="Sequence folder, bag, synthetic://… URI, or 'demo' "
                       "(the embedded default); several with --workers."),
    ]),
    inspect.Parameter("config", inspect.Parameter.KEYWORD_ONLY, default=None, annotation=Annotated[
        Path | None, typer.Option(help="YAML config (partial; the options override it).")]),
    inspect.Parameter("dump_config", inspect.Parameter.KEYWORD_ONLY, default=False, annotation=Annotated[
        bool, typer.Option("--dump-config", help="Print the resolved config and exit.")]),
    inspect.Parameter("list_topics", inspect.Parameter.KEYWORD_ONLY, default=False, annotation=Annotated[
        bool, typer.Option("--list-topics", help="Bags: print topics, types and counts, and exit.",
                           rich_help_panel="Input: ROS bags and MCAP")]),
    inspect.Parameter("show_version", inspect.Parameter.KEYWORD_ONLY, default=False, annotation=VersionOption),
]  # fmt: skip


def build(**values: Any) -> None:
    """Build a fused evidential voxel map from a recorded sequence.

    Every option is a key of the config (map-build --dump-config): a YAML file sets any of them,
    the command line overrides it.

    Examples:

      map-build demo                      # synthetic room with corruptions, shipped checkpoint

      map-build ../shared/data/7scenes-redkitchen-seq01 --out-dir runs/kitchen --rrd runs/kitchen/run.rrd -n 30

      map-build synthetic://room --fusion cumulative --discount none --dump-config
    """
    from ..config import load_config

    sequences = values.pop("sequences") or []
    if values["list_topics"]:
        _list_topics(sequences)
    overrides, notes = guarded("map-build", lambda: option_overrides(values, FIELDS))
    for note in notes:
        typer.echo(f"map-build: warning: {note}", err=True)
    _demo_defaults(sequences, overrides)
    perception = overrides["perception"]
    if perception["predictions"] and perception["segmenter"] not in (None, "predictions"):
        _fail("map-build", f"--predictions replaces the network; drop --segmenter {perception['segmenter']}")
    cfg = guarded("map-build", lambda: load_config(values["config"], overrides))
    _check_scale(cfg, sequences)
    if values["dump_config"]:
        from ..config import dump_config as dump

        typer.echo(dump(cfg), nl=False)
        raise typer.Exit()
    if not cfg.data.sequence:
        _fail("map-build", "missing SEQUENCE (a folder, a synthetic://… URI, or 'demo')")
    metrics = _run(cfg, [cfg.data.sequence, *sequences[1:]])
    _report(cfg, metrics)


build.__signature__ = inspect.Signature([*_FIXED, *parameters(FIELDS, skip=("sequence",))])
build_app.command(cls=_BuildCommand)(build)


def _list_topics(sequences: list[str]) -> None:
    if not sequences:
        _fail("map-build", "--list-topics needs a bag (SEQUENCE)")
    from evmap.datasets.rosbag import list_topics as topics

    for topic, msgtype, count in guarded("map-build", lambda: topics(sequences[0])):
        typer.echo(f"{topic}  {msgtype}  {count}")
    raise typer.Exit()


def _demo_defaults(sequences: list[str], overrides: dict) -> None:
    """SEQUENCE into ``data.sequence``; ``demo``: the embedded room with corruptions, its
    recording and its output folder (each unless given)."""
    data, out = overrides["data"], overrides["output"]
    data["sequence"] = sequences[0] if sequences else None
    if data["sequence"] != "demo":
        return
    data["sequence"] = DEMO_SEQUENCE
    data["corruptions"] = data["corruptions"] or DEMO_CORRUPTIONS
    data["corruption_probability"] = data["corruption_probability"] or 0.5
    out["out_dir"] = out["out_dir"] or "runs/demo"
    overrides["rerun"]["rrd"] = overrides["rerun"]["rrd"] or str(Path(out["out_dir"]) / "demo.rrd")


def _check_scale(cfg, sequences: list[str]) -> None:
    d = cfg.distributed
    if len(sequences) > 1 and d.workers is None:
        _fail("map-build", f"{len(sequences)} sequences: mapping several into one map needs --workers N")
    if d.shards and d.workers is None:
        _fail("map-build", "--shards holds the map in Ray actors: give --workers N too")
    if d.workers is not None and cfg.output.checkpoint_every:
        _fail("map-build", "--checkpoint-every is for one process; --workers writes every finished chunk")
    if d.shards and cfg.mesh.mesh:
        _fail("map-build", "--mesh with --shards: the shards hold tiles of the map, not a TSDF; drop --shards "
                           "(--workers alone merges the chunks' TSDFs)")


def _run(cfg, sequences: list[str]) -> dict:
    from ..pipeline import MapBuildPipeline

    progress = _Progress(not cfg.output.quiet)
    o, d = cfg.output, cfg.distributed
    if d.workers is not None:
        from ..distributed import DistributedOptions, build_distributed

        opts = DistributedOptions(d.workers, d.ray_address, d.chunk_frames, d.warmup_frames, o.resume,
                                  o.skip_bad_frames, d.threads_per_worker, shards=d.shards,
                                  tile_size_m=d.tile_size_m, max_voxels_per_shard=d.max_voxels_per_shard)  # fmt: skip
        run = lambda: build_distributed(cfg, sequences, opts, progress)  # noqa: E731
    else:
        run = MapBuildPipeline(cfg, resume=o.resume, skip_bad_frames=o.skip_bad_frames, progress=progress).run
    try:
        return guarded("map-build", run)
    finally:
        progress.close()


def _report(cfg, metrics: dict) -> None:
    summary = (
        f"map-build: {metrics['frames']} frames, {metrics['voxels']} voxels, {metrics['frames_per_s']:.1f} frames/s, "
        f"mean alpha {metrics['mean_alpha']:.3f}, mean conflict {metrics['mean_conflict']:.3f} -> {cfg.output.out_dir}"
    )
    if "map_metrics" in metrics and "voxel_miou" in metrics["map_metrics"]:
        mm = metrics["map_metrics"]
        summary += f" (voxel mIoU {mm['voxel_miou']:.3f}, voxel ECE {mm['voxel_ece']:.3f})"
    typer.echo(summary)
    for warning in metrics["warnings"]:
        typer.echo(f"map-build: warning: {warning}", err=True)
    out_dir = Path(cfg.output.out_dir)
    mesh = metrics.get("mesh") or {}
    if mesh.get("triangles"):
        typer.echo(f"map-build: mesh {mesh['vertices']} vertices, {mesh['triangles']} triangles (TSDF "
                   f"{100 * mesh['tsdf_voxel_size_m']:g} cm, {mesh['integrate_ms_per_frame'] or 0:.1f} ms a frame; "
                   f"extracted in {mesh['extract_s']:.2f} s)")  # fmt: skip
    names = ("map.npz", "tiles/index.json", "map.ply", "metrics.json", "config.yaml", "poses.txt")
    names += ("tsdf.npz", "mesh.ply")[: 2 if mesh.get("triangles") else 1 if mesh else 0]
    files = [f for f in names if (out_dir / f).is_file()]
    typer.echo(f"map-build: wrote {', '.join(str(out_dir / f) for f in files)}")
    if cfg.rerun.rrd:
        typer.echo(f"map-build: open the recording with: rerun {cfg.rerun.rrd}")
    inspect_path = out_dir / ("map.npz" if (out_dir / "map.npz").is_file() else "tiles")
    typer.echo(f"map-build: inspect the map with: map-info {inspect_path}")


def main() -> None:
    """Console entry point of ``map-build``."""
    build_app()
