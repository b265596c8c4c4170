"""``map-models``: the pretrained models evmap knows, fetched into the cache on request.

    map-models list                          # every model: name, task, bytes, licence, where found
    map-models fetch mosaic-ade20k           # from its public upstream URL into the cache
    map-models fetch --all --from DIR|URL    # offline from a folder, or from a mirror
    map-models path mosaic-ade20k            # where the file is found (exit 1 when it is not)

The cache is ``$XDG_CACHE_HOME/evmap/models`` (else ``~/.cache/evmap/models``); every fetched
file is checked against its registered size and sha256 before it lands there
(:mod:`evmap.perception.model_registry`).
"""

from __future__ import annotations

from typing import Annotated

import typer

from .common import VersionOption, guarded

models_app = typer.Typer(
    add_completion=False, rich_markup_mode=None, no_args_is_help=True, pretty_exceptions_enable=False
)


@models_app.callback()
def _root(show_version: VersionOption = False) -> None:
    """The pretrained models evmap knows: list them, fetch them into the cache, find them."""


@models_app.command("list")
def list_models(
    models: Annotated[str | None, typer.Option(help="Also look in this models folder first.")] = None,
) -> None:
    """Every registered model: name, task, size, licence and where it is found (or 'not here')."""
    from evmap.perception import model_registry as reg

    for e in reg.REGISTRY.values():
        where = reg.path_of(e.name, models)
        typer.echo(f"{e.name:28s} {e.bytes / 1e6:5.2f} MB  {e.task}")
        typer.echo(f"    licence {e.licence}; upstream {e.files[0].url or 'none (' + e.source + ')'}")
        typer.echo(f"    {'found: ' + str(where) if where else 'not here: ' + reg.fetch_command(e.name)}")
    typer.echo(f"cache: {reg.cache_dir()}")


@models_app.command("fetch")
def fetch(
    names: Annotated[list[str] | None, typer.Argument(help="Model names (see map-models list).")] = None,
    all_models: Annotated[bool, typer.Option("--all", help="Every registered model.")] = False,
    source: Annotated[
        str | None,
        typer.Option("--from", help="A models folder (offline) or a base URL laid out like one; "
                     "default: each file's upstream URL."),
    ] = None,
    force: Annotated[bool, typer.Option(help="Fetch again even when the cache holds a good copy.")] = False,
) -> None:
    """Copy models into the cache, each file checked against its size and sha256."""
    from evmap.perception import model_registry as reg

    if all_models == bool(names):
        typer.echo("map-models: error: name models or give --all (not both)", err=True)
        raise typer.Exit(2)

    def run():
        wanted = list(reg.REGISTRY) if all_models else [reg.entry(n).name for n in names]
        if all_models and source is None:  # the upstream URLs: only the models that have them
            for n in [n for n in wanted if not all(f.url for f in reg.entry(n).files)]:
                typer.echo(f"map-models: {n} skipped: {reg.fetch_command(n)}", err=True)
                wanted.remove(n)
        return [(n, reg.fetch(n, source, force=force)) for n in wanted]

    for name, paths in guarded("map-models", run):
        for p in paths:
            typer.echo(f"{name}: {p}")


@models_app.command("path")
def path(
    name: Annotated[str, typer.Argument(help="Model name (see map-models list).")],
    models: Annotated[str | None, typer.Option(help="Also look in this models folder first.")] = None,
) -> None:
    """Print where the model's file is found; exit 1 with the fetch command when it is not."""
    from evmap.perception import model_registry as reg

    p = guarded("map-models", lambda: reg.path_of(name, models))
    if p is None:
        typer.echo(f"map-models: {reg.missing_message(name, models)}", err=True)
        raise typer.Exit(1)
    typer.echo(str(p))


def main() -> None:
    """Console entry point of ``map-models``."""
    models_app()
