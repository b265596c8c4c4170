"""``map-bench``: throughput against baselines measured in the same run; ``--workers`` for the distributed build."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from .common import (
    VersionOption,
    _fail,
    guarded,
    write_json,
)

# map-bench ---------------------------------------------------------------------------------------

bench_app = typer.Typer(add_completion=False, rich_markup_mode=None, pretty_exceptions_enable=False)


# bench's options, one alias each (its signature then lists one per line)

_Quick = Annotated[bool, typer.Option("--quick", help="Fewer frames and repetitions.")]

_JsonOut = Annotated[
        Path | None, typer.Option("--json", help="Write the results as JSON.")
    ]

_PngDir = Annotated[
        Path | None, typer.Option("--png-dir", help="Write the linearity plot here.")
    ]

_Models = Annotated[
        Path | None,
        typer.Option(
            help="Pretrained models folder (ESPNet, ESPNetv2); default ../shared/models if present."
        ),
    ]

_Networks = Annotated[
        bool, typer.Option(help="Benchmark the real networks, torch vs onnxruntime.")
    ]

_Pipeline = Annotated[
        bool, typer.Option(help="Benchmark map-build stage by stage on real RGB-D frames.")
    ]

_OnlyPipeline = Annotated[
        bool, typer.Option("--only-pipeline", help="Only the stage-by-stage pipeline section.")
    ]

_OnlyLidar = Annotated[
        bool, typer.Option("--only-lidar", help="Only LiDAR perception with the real network (3D-MiniNet-tiny).")
    ]

_Data = Annotated[
        Path | None,
        typer.Option(
            help="Recordings folder of the pipeline section (the 7-Scenes kitchen); "
            "default ../shared/data if present."
        ),
    ]

_Workers = Annotated[
        str | None,
        typer.Option(
            help="Only the distributed build: e.g. 1,2 worker counts against one process, same run.",
            rich_help_panel="Distributed",
        ),
    ]

_Sequence = Annotated[
        str | None,
        typer.Option(
            help="--workers: sequence (default: the 7-Scenes kitchen).",
            rich_help_panel="Distributed",
        ),
    ]

_MaxFrames = Annotated[
        int | None, typer.Option(help="--workers: frames to map.", rich_help_panel="Distributed")
    ]

_Segmenter = Annotated[
        str, typer.Option(help="--workers: evmap | espnet | onnx.", rich_help_panel="Distributed")
    ]

_Checkpoint = Annotated[
        str | None,
        typer.Option(help="--workers: the segmenter's weights.", rich_help_panel="Distributed"),
    ]

_DocsFrom = Annotated[
        Path | None,
        typer.Option(
            "--docs-from",
            help="Measure nothing: rewrite the benchmark tables of README.md and docs/results.md "
            "from this map-bench --json file (the docs quote docs/data/map-bench.json).",
        ),
    ]


@bench_app.command()
def bench(
    quick: _Quick = False,
    json_out: _JsonOut = None,
    png_dir: _PngDir = None,
    models: _Models = None,
    networks: _Networks = True,
    pipeline: _Pipeline = True,
    only_pipeline: _OnlyPipeline = False,
    only_lidar: _OnlyLidar = False,
    only_mesh: Annotated[bool, typer.Option("--only-mesh", help="Only map-build --mesh on the 640x480 kitchen.")] = False,
    only_speed: Annotated[bool, typer.Option(
        "--only-speed", help="Only the default pipeline against the networks it runs (kitchen 640x480, replay, "
        "LiDAR), with a py-spy profile beside --json. Each --only section updates its key of an existing --json file.")] = False,  # fmt: skip
    data: _Data = None,
    workers: _Workers = None,
    sequence: _Sequence = None,
    max_frames: _MaxFrames = None,
    segmenter: _Segmenter = "evmap",
    checkpoint: _Checkpoint = None,
    docs_from: _DocsFrom = None,
    show_version: VersionOption = False,
) -> None:
    """Measure fusion, perception and end-to-end throughput against baselines run alongside."""
    from ..lab.bench import run, summary

    if docs_from is not None:
        from ..lab.bench_docs import write_docs

        try:
            res = json.loads(docs_from.read_text())
        except (OSError, ValueError) as exc:
            _fail("map-bench", f"{docs_from}: not a readable map-bench --json file ({exc})")
        repo = Path(__file__).resolve().parents[2]
        try:
            changed = write_docs(res, repo)
        except KeyError as exc:
            _fail("map-bench", f"{docs_from}: not a full map-bench --json run (no {exc} in it)")
        except ValueError as exc:
            _fail("map-bench", f"{docs_from}: cannot write the docs' tables from it ({exc})")
        except OSError as exc:  # an installed copy without the repository's pages
            _fail("map-bench", f"--docs-from rewrites the pages of a source checkout: {exc}")
        typer.echo(f"map-bench: rewrote {len(changed)} page(s) from {docs_from}: "
                   + (", ".join(str(p.relative_to(repo)) for p in changed) or "none changed"))  # fmt: skip
        return

    if workers is not None:
        from ..lab.bench import bench_workers, workers_summary

        try:
            counts = [int(w) for w in workers.split(",") if w.strip()]
        except ValueError:
            _fail(
                "map-bench",
                f"--workers {workers!r}: expected comma-separated worker counts such as 1,2",
            )
        if not counts or min(counts) < 1:
            _fail("map-bench", "--workers: counts must be >= 1")
        res = guarded(
            "map-bench", lambda: bench_workers(counts, sequence, max_frames, segmenter, checkpoint)
        )
        if json_out:
            write_json(json_out, res)
        typer.echo(workers_summary(res))
        return

    if models is None and Path("../shared/models").is_dir():
        models = Path("../shared/models")
    if data is None and Path("../shared/data").is_dir():
        data = Path("../shared/data")
    if only_lidar:
        from ..lab.bench import bench_lidar, lidar_lines

        _one_section("lidar", lambda: bench_lidar(models, data, 3 if quick else 7), lidar_lines, json_out,
                     "--only-lidar needs MODELS/3d-mininet-tiny and DATA/semantickitti-scan (--models, --data)")  # fmt: skip
        return
    if only_mesh:
        from ..lab.bench import bench_mesh, mesh_lines

        _one_section("mesh", lambda: bench_mesh(models, data, 10 if quick else 40), mesh_lines, json_out,
                     "--only-mesh needs DATA/7scenes-redkitchen-seq01 (--data)")  # fmt: skip
        return
    if only_speed:
        from ..lab.bench_speed import bench_speed, speed_lines

        profile = json_out.parent / f"{json_out.stem}-profile" if json_out else None
        _one_section("speed", lambda: bench_speed(models, data, profile_to=profile), speed_lines, json_out,
                     "--only-speed needs DATA/7scenes-redkitchen-seq01 and MODELS/mosaic-ade20k (--data, --models)")  # fmt: skip
        return
    if only_pipeline:
        from ..lab.bench import bench_pipeline, pipeline_lines

        _one_section("pipeline", lambda: bench_pipeline(models, data, 6 if quick else 30), pipeline_lines, json_out)
        return
    res = guarded(
        "map-bench", lambda: run(quick, json_out, png_dir, models, networks, pipeline, data)
    )
    typer.echo(summary(res))


def _one_section(key: str, compute, lines, json_out: Path | None, missing: str | None = None) -> None:
    """``map-bench --only-KEY``: run one section, fail with ``missing`` when it finds no data,
    write ``{KEY: result}`` to ``json_out`` and print its lines."""
    res = guarded("map-bench", lambda: {key: compute()})
    if missing is not None and res[key] is None:
        _fail("map-bench", missing)
    if json_out:  # a map-bench run already there keeps its other sections (the docs' file)
        try:
            earlier = json.loads(json_out.read_text()) if json_out.is_file() else {}
        except (OSError, ValueError):
            earlier = {}
        write_json(json_out, (earlier if isinstance(earlier, dict) else {}) | res)
    typer.echo("\n".join(lines(res[key])))


def bench_main() -> None:
    """Console entry point of ``map-bench``."""
    bench_app()
