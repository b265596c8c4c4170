"""What every evmap command shares: the version option, one-line errors (exit 2), progress.

Errors in the input are reported as one line (``map-build: error: …``) with exit code 2; torch and
open3d are imported only after the arguments are parsed.
"""

from __future__ import annotations

import json
import os
import sys

# The mapper's BLAS calls are tiny; OpenBLAS worker threads spinning after them slow torch's own
# threads down on small machines. Set before numpy is first imported (commands import it lazily).
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
from collections.abc import Callable
from importlib.metadata import PackageNotFoundError, version
from typing import Annotated

import typer

DEMO_SEQUENCE = "synthetic://room?n_frames=60&width=320&height=240&seed=7"
DEMO_CORRUPTIONS = ["gaussian_noise", "motion_blur", "fog", "dark", "overexposure"]


def _version() -> str:
    try:
        return version("evmap")
    except PackageNotFoundError:
        return "0+unknown"


def _version_callback(value: bool) -> None:
    if value:
        typer.echo(f"evmap {_version()}")
        raise typer.Exit()


VersionOption = Annotated[
    bool,
    typer.Option(
        "--version", callback=_version_callback, is_eager=True, help="Print the version and exit."
    ),
]


def _fail(prog: str, msg: str, code: int = 2) -> None:
    typer.echo(f"{prog}: error: {msg}", err=True)
    raise typer.Exit(code)


def write_json(path, data: dict) -> None:
    """``--json PATH``: ``data`` as indented JSON (its folder made)."""
    from pathlib import Path

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=2))


def guarded(prog: str, fn: Callable[[], object]) -> object:
    """Run ``fn``; known input errors become one line and exit code 2, never a traceback."""
    from evmap.datasets import DatasetError
    from evmap.mapping.map_files import MapFileError

    from ..config import ConfigError
    from ..pipeline import Interrupted, PipelineError

    try:
        return fn()
    except Interrupted as exc:
        _fail(prog, str(exc), 130)
    except (
        DatasetError,
        MapFileError,
        ConfigError,
        PipelineError,
        ValueError,
        FileNotFoundError,
        OSError,
    ) as exc:
        text = " ".join(str(exc).split()) or type(exc).__name__
        _fail(prog, text)
    except KeyboardInterrupt:
        _fail(prog, "interrupted", 130)
    return None


class _Progress:
    """Progress on stderr: a rich bar with frames/s, map size and ETA on a terminal; a plain line
    every 5 % (with ETA) otherwise."""

    def __init__(self, enabled: bool = True) -> None:
        self.enabled = enabled
        self.tty = sys.stderr.isatty()
        self._last = -1
        self._bar = None

    def __call__(
        self, done: int, total: int, rate: float, map_mb: float = 0.0, detail: str = ""
    ) -> None:
        if not self.enabled or total <= 0:
            return
        eta = (total - done) / rate if rate > 0 else float("nan")
        if self.tty:
            self._rich(done, total, rate, map_mb, detail)
            return
        step = done * 20 // total
        if step == self._last and done != total:
            return
        self._last = step
        bar = "#" * step + "-" * (20 - step)
        eta_s = f"ETA {eta:.0f} s" if eta == eta else "ETA ?"
        size = f" map {map_mb:.1f} MB" if map_mb else ""
        sys.stderr.write(f"[{bar}] {done}/{total} frames {rate:.1f} frames/s{size} {eta_s}"
                         + (f" | {detail}" if detail else "") + "\n")  # fmt: skip
        sys.stderr.flush()

    def _rich(self, done: int, total: int, rate: float, map_mb: float, detail: str = "") -> None:
        from rich.console import Console
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeRemainingColumn,
        )

        if self._bar is None:
            self._bar = Progress(TextColumn("map-build"), BarColumn(), MofNCompleteColumn(),
                                 TextColumn("{task.fields[info]}"), TimeRemainingColumn(),
                                 console=Console(stderr=True), transient=False)  # fmt: skip
            self._bar.start()
            self._task = self._bar.add_task("frames", total=total, info="")
        info = f"{rate:.1f} frames/s" + (f", map {map_mb:.1f} MB" if map_mb else "")
        self._bar.update(self._task, completed=done, info=info + (f" | {detail}" if detail else ""))
        if done >= total:
            self.close()

    def close(self) -> None:
        if self._bar is not None:
            self._bar.stop()
            self._bar = None


class PanelledCommand(typer.core.TyperCommand):
    """A command whose plain-text ``--help`` lists its options in groups (each option's
    ``rich_help_panel``, renamed by :attr:`panels`), so that fifty options can be scanned.

    ``panels`` maps an option's first name or its declared panel to the group shown; options in
    no group come last under "Options".
    """

    panels: dict[str, str] = {}
    order: tuple[str, ...] = ()
    """Groups shown first, in this order (the rest as they come, "Options" last)."""

    def format_options(self, ctx, formatter) -> None:
        args, groups = [], {}
        for param in self.get_params(ctx):
            rv = param.get_help_record(ctx)
            if rv is None:
                continue
            if param.param_type_name == "argument":
                args.append(rv)
                continue
            name = param.opts[0] if param.opts else param.name
            declared = getattr(param, "rich_help_panel", None)
            group = declared or "Options"
            panel = self.panels.get(name) or self.panels.get(group) or group
            groups.setdefault(panel, []).append(rv)
        if args:
            with formatter.section("Arguments"):
                formatter.write_dl(args)
        rank = {p: i for i, p in enumerate(self.order)}
        for panel in sorted(groups, key=lambda p: (p == "Options", rank.get(p, len(rank)))):
            with formatter.section(panel):
                formatter.write_dl(groups[panel])
