"""Command-line options generated from the config's fields: each setting is declared once, in
:mod:`evmap.tools.config` (:func:`~evmap.tools.config.setting`: default, help, ``--help`` group,
earlier spellings), and its flag is its key (``mapping.voxel_size_m`` → ``--voxel-size-m``), so
``map-build --dump-config`` reads like the command line a user typed.
"""

from __future__ import annotations

import dataclasses
import inspect
import types
import typing
from dataclasses import dataclass
from typing import Annotated, Any

import typer

from ..config import BuildConfig

#: The kinds of value an option takes on the command line (lists: comma-separated).
KINDS = (str, int, float, bool, "list[str]", "list[float]")


@dataclass(frozen=True)
class OptionField:
    """One config key as a command-line option."""

    section: str
    key: str
    kind: Any
    """One of :data:`KINDS`."""
    default: Any
    help: str
    panel: str
    short: str | None
    aliases: tuple[str, ...]

    @property
    def flag(self) -> str:
        return "--" + self.key.replace("_", "-")

    def alias_param(self, alias: str) -> str:
        """The callback parameter a hidden alias fills (``--voxel-size`` → ``alias_voxel_size``)."""
        return "alias_" + alias.lstrip("-").replace("-", "_")


def _kind(hint: Any) -> Any:
    base = hint
    if typing.get_origin(hint) in (typing.Union, types.UnionType):  # X | None
        base = next(a for a in typing.get_args(hint) if a is not type(None))
    if typing.get_origin(base) is list:
        return f"list[{typing.get_args(base)[0].__name__}]"
    if base not in KINDS:
        raise TypeError(f"config type {hint!r} has no command-line form")
    return base


def option_fields(cfg_cls: type = BuildConfig) -> list[OptionField]:
    """Every key of ``cfg_cls``'s sections that is declared with ``setting``, in order."""
    out = []
    for section in dataclasses.fields(cfg_cls):
        sec_cls = typing.get_type_hints(cfg_cls)[section.name]
        hints = typing.get_type_hints(sec_cls)
        for f in dataclasses.fields(sec_cls):
            if "help" not in f.metadata:
                continue
            default = f.default_factory() if f.default is dataclasses.MISSING else f.default
            m = f.metadata
            out.append(OptionField(section.name, f.name, _kind(hints[f.name]), default, m["help"],
                                   m["panel"], m["short"], m["aliases"]))  # fmt: skip
    keys = [o.key for o in out]
    if len(set(keys)) != len(keys):
        raise ValueError(f"config keys must be unique across sections to be flags: {keys}")
    return out


def _help(o: OptionField) -> str:
    shown = not (o.default is None or o.default is False or o.default == []) and "default" not in o.help
    if not shown:
        return o.help
    value = ",".join(map(str, o.default)) if isinstance(o.default, list) else o.default
    return f"{o.help} [default: {value}]"


def _annotation(o: OptionField, names: tuple[str, ...], hidden: bool) -> Any:
    kind = o.kind if o.kind in (int, float, bool) else str
    info = typer.Option(*names, help=None if hidden else _help(o), rich_help_panel=o.panel,
                        hidden=hidden, show_default=False)  # fmt: skip
    return Annotated[bool if kind is bool else kind | None, info]


def parameters(fields: list[OptionField], skip: tuple[str, ...] = ()) -> list[inspect.Parameter]:
    """Keyword parameters of a typer callback: one per field (flag = key, plus its short flag),
    one hidden per earlier spelling."""
    params = []
    kw = inspect.Parameter.KEYWORD_ONLY
    for o in fields:
        if o.key in skip:
            continue
        default = False if o.kind is bool else None
        names = (o.flag, o.short) if o.short else (o.flag,)
        params.append(inspect.Parameter(o.key, kw, default=default, annotation=_annotation(o, names, False)))
        for alias in o.aliases:
            params.append(inspect.Parameter(o.alias_param(alias), kw, default=default,
                                            annotation=_annotation(o, (alias,), True)))  # fmt: skip
    return params


def _given(o: OptionField, value: Any) -> bool:
    """An option was given (a flag's False, like None, leaves the YAML file's value or the default)."""
    return value is not None and not (o.kind is bool and value is False)


def _parse(o: OptionField, value: Any) -> Any:
    if not _given(o, value):
        return None
    if o.kind == "list[str]":
        return [v.strip() for v in value.split(",") if v.strip()]
    if o.kind == "list[float]":
        try:
            return [float(v) for v in value.split(",") if v.strip()]
        except ValueError:
            raise ValueError(f"{o.flag}: expected comma-separated numbers, got {value!r}") from None
    return value


def overrides(values: dict[str, Any], fields: list[OptionField]) -> tuple[dict, list[str]]:
    """The nested override dict of ``load_config`` from a callback's ``values``, and one
    deprecation note per earlier spelling used (its value counts unless the new flag is given)."""
    out: dict[str, dict] = {}
    notes = []
    for o in fields:
        value = values.get(o.key)
        for alias in o.aliases:
            old = values.get(o.alias_param(alias))
            if not _given(o, old):
                continue
            notes.append(f"{alias} is now {o.flag} (the old spelling goes in the next release)")
            if not _given(o, value):
                value = old
        out.setdefault(o.section, {})[o.key] = _parse(o, value)
    return out, notes
