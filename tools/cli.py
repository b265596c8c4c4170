"""Command-line entry points (typer). Heavy imports (torch, open3d) happen only after parsing."""

from __future__ import annotations

from importlib.metadata import PackageNotFoundError, version
from typing import Annotated

import typer

app = typer.Typer(add_completion=False, no_args_is_help=True, rich_markup_mode=None)


def _version() -> str:
    try:
        return version("evmap")
    except PackageNotFoundError:  # running from a source tree that is not installed
        return "0+unknown"


def _version_callback(value: bool) -> None:
    if value:
        typer.echo(f"evmap {_version()}")
        raise typer.Exit()


@app.command()
def build(
    sequence: Annotated[str | None, typer.Argument(help="Recorded sequence folder or URI.")] = None,
    show_version: Annotated[
        bool,
        typer.Option(
            "--version", callback=_version_callback, is_eager=True, help="Print the version."
        ),
    ] = False,
) -> None:
    """Build a fused evidential voxel map from a recorded sequence."""
    typer.echo(
        "map-build: building maps is not implemented yet in this version (see the mapping issue)",
        err=True,
    )
    raise typer.Exit(2)


def main() -> None:
    """Console-script entry point of ``map-build``."""
    app()
