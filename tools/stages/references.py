"""Recording references: what map-build reads off the whole recording before it fuses a frame.

They are the geometry source's levels (the world's up direction and the floor and ceiling
heights along it, :func:`evmap.perception.geometry_source.scene_levels`) and the image α-Net's
recording reference (``--alpha-reference recording``,
:class:`evmap.perception.alpha_reference.RecordingReference`). Two parts of one
recording mapped apart would read their own levels off their own frames, and their merged map
would not be the whole's; handed the whole's references (``--references``), they merge into it.

A run's references are written into its ``map.npz`` (``references``, JSON) and ``metrics.json``,
the geometry levels also into its ``config.yaml`` (``perception.geometry_levels``); :func:`read_references` reads them back
from any of the three, or from a JSON file ``{"geometry_levels": [ux, uy, uz, floor_m, ceiling_m]}``.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .clock import PipelineError

KEYS = ("geometry_levels", "alpha_reference")
"""The references a run can hold (each optional)."""


def read_references(path: str | Path) -> dict:
    """The references saved in a ``map.npz``, a run's ``config.yaml`` or ``metrics.json``, or a
    references JSON; ``{}`` when the file holds none.

    Raises:
        PipelineError: the file is missing, unreadable or holds malformed references (one line
            naming it).
    """
    from ..config import geometry_levels_ok

    p = Path(path)
    if not p.is_file():
        raise PipelineError(f"{p}: references file not found (--references: a map.npz, config.yaml or JSON)")
    try:
        if p.suffix == ".npz":
            from evmap.mapping.map_files import load_npz

            z = load_npz(p)
            refs = json.loads(str(z["references"])) if "references" in z else {}
        elif p.suffix in (".yaml", ".yml"):
            import yaml

            doc = yaml.safe_load(p.read_text()) or {}
            levels = (doc.get("perception") or {}).get("geometry_levels") if isinstance(doc, dict) else None
            refs = {} if levels is None else {"geometry_levels": levels}
        else:
            doc = json.loads(p.read_text())
            refs = doc.get("references", doc) if isinstance(doc, dict) else None
    except Exception as exc:  # yaml, json, npz and OS errors: one line naming the file
        raise PipelineError(f"{p}: cannot read references ({type(exc).__name__}: {str(exc)[:120]})") from None
    if not isinstance(refs, dict):
        raise PipelineError(f"{p}: references must be a mapping")
    refs = {k: v for k, v in refs.items() if k in KEYS and v is not None}
    levels = refs.get("geometry_levels")
    if levels is not None and not (isinstance(levels, list) and geometry_levels_ok(levels)):
        raise PipelineError(f"{p}: geometry_levels must be 5 numbers UP_X,UP_Y,UP_Z,FLOOR_M,CEILING_M "
                            "(non-zero up, floor below ceiling)")  # fmt: skip
    alpha = refs.get("alpha_reference")
    if alpha is not None:
        from evmap.perception.alpha_reference import RecordingReference

        try:
            RecordingReference.from_json(alpha)
        except (ValueError, AttributeError) as exc:
            raise PipelineError(f"{p}: alpha_reference: {exc}") from None
    return refs


def levels_values(levels) -> list[float]:
    """A :class:`~evmap.perception.geometry_source.SceneLevels` as the 5 numbers of
    ``geometry_levels`` (floats as JSON and YAML write them back exactly)."""
    return [float(x) for x in np.asarray(levels.up, np.float64)] + [float(levels.floor_m), float(levels.ceiling_m)]


def scene_levels_of(values):
    """The :class:`~evmap.perception.geometry_source.SceneLevels` of 5 ``geometry_levels``
    numbers (the up direction normalised)."""
    from evmap.perception.geometry_source import SceneLevels

    up = np.asarray(values[:3], np.float64)
    norm = float(np.linalg.norm(up))
    if abs(norm - 1.0) > 1e-12:  # a unit up (as saved) is used bit for bit
        up = up / norm
    return SceneLevels(up, float(values[3]), float(values[4]))


def differ_note(maps, names) -> str | None:
    """One line when maps to merge were built with different recording references, else None."""
    refs = [json.dumps(getattr(m, "references", {}) or {}, sort_keys=True) for m in maps]
    if len(set(refs)) == 1:
        return None
    odd = next(n for n, r in zip(names, refs) if r != refs[0])
    return (f"{names[0]} and {odd} were built with different recording references "
            f"({refs[0]} against {refs[names.index(odd)]}); the merged map is not the map of the "
            "whole recording (build the parts with --references of one run); it keeps the first's")  # fmt: skip
