"""Reader registry and ``open_sequence``: one class per format, picked explicitly or by guessing."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

from .frame import DatasetError, Sequence

#: Format name → reader class. Each class has ``__init__(data_dir, **options)`` and
#: ``can_read(path) -> bool``.
READERS: dict[str, type] = {}
#: ``synthetic://NAME`` → generator class, each ``__init__(**options)``.
SYNTHETIC: dict[str, type] = {}

T = TypeVar("T", bound=type)


def register(name: str) -> Callable[[T], T]:
    """Class decorator adding a reader to :data:`READERS` under ``name``."""

    def deco(cls: T) -> T:
        READERS[name] = cls
        return cls

    return deco


def register_synthetic(name: str) -> Callable[[T], T]:
    """Class decorator adding a generator to :data:`SYNTHETIC` under ``name``."""

    def deco(cls: T) -> T:
        SYNTHETIC[name] = cls
        return cls

    return deco


def guess_format(path: str | Path) -> str:
    """The name of the first registered reader that recognises ``path``."""
    path = Path(path)
    if not path.exists():
        raise DatasetError(f"{path}: no such file or folder")
    for name, cls in READERS.items():
        if cls.can_read(path):
            return name
    raise DatasetError(f"{path}: no reader recognises this layout (known: {', '.join(READERS)})")


def parse_uri_options(query: str) -> dict[str, object]:
    """``a=1&b=x`` → ``{"a": 1, "b": "x"}`` (ints, floats and true/false converted)."""
    out: dict[str, object] = {}
    for part in filter(None, query.split("&")):
        key, _, value = part.partition("=")
        out[key] = _convert(value)
    return out


def _convert(value: str) -> object:
    if value.lower() in ("true", "false"):
        return value.lower() == "true"
    for kind in (int, float):
        try:
            return kind(value)
        except ValueError:
            pass
    return value


def open_sequence(
    path_or_uri: str | Path, format: str | None = None, **options: object
) -> Sequence:
    """Open a recorded sequence folder or a ``synthetic://NAME?opt=value`` generator.

    Args:
        path_or_uri: a folder (or file) of a supported format, or ``synthetic://paper``,
            ``synthetic://room``, ``synthetic://street-lidar`` with options after ``?``.
        format: a key of :data:`READERS`; guessed from the path when omitted.
        options: passed to the reader (they override options in the URI, or after ``?`` in a
            folder's path: ``FOLDER?start=0&stop=5``).
    """
    from . import readers  # noqa: F401  (registers the readers)

    text = str(path_or_uri)
    if text.startswith("synthetic://"):
        name, _, query = text[len("synthetic://") :].partition("?")
        if name not in SYNTHETIC:
            raise DatasetError(f"{text}: unknown synthetic world (known: {', '.join(SYNTHETIC)})")
        return SYNTHETIC[name](**{**parse_uri_options(query), **options})
    base, sep, query = text.partition("?")
    if sep and not Path(text).exists() and Path(base).exists():  # FOLDER?start=0&stop=5
        text, options = base, {**parse_uri_options(query), **options}
    name = format or guess_format(text)
    if name not in READERS:
        raise DatasetError(f"unknown format {name!r} (known: {', '.join(READERS)})")
    return READERS[name](Path(text), **options)
