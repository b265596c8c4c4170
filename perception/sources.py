"""Several networks as sources of evidence on one class frame (``--segmenter mosaic+ade20k``).

Each network's evidence ``e_i (K_i,)`` per cell is a BPA on singletons and Θ (``m_k = e_k / S``,
``u = K / S``, ``S = Σ e + K``). Two such BPAs combine in closed form, in evidence:

- **Dempster's rule** (``dempster``): ``e = e₁ + e₂ + e₁ ⊙ e₂ / K`` — the normalised product of the
  two BPAs, written back as evidence (``e_k = K · m_k / m(Θ)``; the normaliser cancels). Tested
  against Dempster over the whole power set.
- **the cumulative rule** (``cumulative``): ``e = e₁ + e₂`` (subjective logic's fusion of
  independent opinions).

Either way the sources' **conflict** per cell, ``C = Σ_{j≠k} m₁(j) m₂(k) = (E₁E₂ − Σ_k e₁ₖe₂ₖ) /
(S₁S₂)`` (``E = Σ e``), is kept (:attr:`EnsembleSegmenter.last_conflict`): map-build lowers the
trust of a pixel by it (``α ← α · (1 − C)``), logs it, and reports its mean.

**Vocabularies.** Every network speaks in the first network's classes. A network whose classes
are finer (ADE20K-150 against the presets' 32) is *coarsened*: each of its classes goes to the
first network's class of the same name, or to its ``other`` class, and the masses of the classes
that meet add up (``m(c) = Σ m(j)``, Θ unchanged: exact, as evidence ``e_c = K_c / K_f · Σ e_j``).
A class with no home (no same name and no ``other``) is refused with the class named.

A network whose classes are *coarser* (PASCAL VOC's 21 against ADE20K's 32) takes a **set map**
(:func:`read_set_map`): each of its classes is the set of the first network's classes it covers
(VOC ``background`` = every ADE20K class VOC lacks). Its evidence is then met by Dempster's rule
on those sets and shared back to singletons (:func:`evmap.perception.set_evidence.refine`, the
stated approximation); a set map whose sets are all singletons is the exact coarsening above.

**Grids.** Each network scores on its own grid (128×128, 64×64, …) spanning the frame; the others
are read at the first network's cell centres (nearest), so the combination runs on the first
network's grid.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Final

import numpy as np
import numpy.typing as npt
import torch
from torch import nn

from .set_evidence import refine

RULES: Final[tuple[str, ...]] = ("dempster", "cumulative")


def combine(e1: torch.Tensor, e2: torch.Tensor, rule: str = "dempster") -> tuple[torch.Tensor, torch.Tensor]:
    """``(evidence, conflict)`` of two sources' evidence ``(..., K)`` (K on the last axis): the
    combined evidence ``(..., K)`` and the conflict ``(...)`` in ``[0, 1)``."""
    if rule not in RULES:
        raise ValueError(f"unknown combination rule {rule!r}, expected one of {', '.join(RULES)}")
    k = e1.shape[-1]
    s1, s2 = e1.sum(-1) + k, e2.sum(-1) + k
    agree = (e1 * e2).sum(-1)
    conflict = ((s1 - k) * (s2 - k) - agree) / (s1 * s2)
    e = e1 + e2 + e1 * e2 / k if rule == "dempster" else e1 + e2
    return e, conflict.clamp_(0.0, 1.0)


def shafer_discount(e: torch.Tensor, r: float) -> torch.Tensor:
    """Evidence ``e (..., K)`` of a source of reliability ``r ∈ [0, 1]`` after Shafer's discount
    of its BPA (``m'(A) = r · m(A)`` for A ≠ Θ, ``m'(Θ) = 1 − r + r · m(Θ)``), in evidence:
    ``e' = r K e / (K + (1 − r) Σ e)``. Unlike the α scaling ``α e``, it caps the source's
    committed mass at ``r`` however sure the source is."""
    if not 0.0 <= r <= 1.0:
        raise ValueError(f"a source's reliability must lie in [0, 1], got {r}")
    k = e.shape[-1]
    return r * k * e / (k + (1.0 - r) * e.sum(-1, keepdim=True))


def fold_matrix(fine: tuple[str, ...], coarse: tuple[str, ...], source: str) -> np.ndarray | None:
    """``(K_f, K_c)`` 0/1 matrix sending each of ``fine``'s classes to ``coarse``'s class of the same
    name, else to its ``other`` class; None when the two class lists are the same.

    Raises:
        ValueError: a class of ``fine`` that has no home in ``coarse`` (named, with ``source``).
    """
    if tuple(fine) == tuple(coarse):
        return None
    index = {name: j for j, name in enumerate(coarse)}
    other = index.get("other")
    m = np.zeros((len(fine), len(coarse)), np.float32)
    for i, name in enumerate(fine):
        j = index.get(name, other)
        if j is None:
            raise ValueError(f"{source}: class {name!r} has no class of the same name, nor an 'other' "
                             f"class, among the first network's {len(coarse)}")  # fmt: skip
        m[i, j] = 1.0
    return m


def read_set_map(path: str | Path, source_names: tuple[str, ...], frame_names: tuple[str, ...],
                 source: str) -> npt.NDArray[np.bool_]:  # fmt: skip
    """``(J, K)`` membership of each of a source's J classes in the frame's K classes, from a set
    map file.

    Format (UTF-8, one source class a line, ``#`` starts a comment)::

        # source class: the frame classes it covers ('*' = every frame class no other line names)
        chair: chair, armchair
        background: *, other

    Every source class must have exactly one line, and every name must be one of the source's or
    the frame's classes.

    Raises:
        ValueError: a missing or unreadable file, a malformed line, an unknown or repeated name,
            an empty set, or a source class left unmapped (one line naming the file and ``source``).
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ValueError(f"{path}: cannot read the set map of {source} ({getattr(exc, 'strerror', None) or exc})") from None
    frame = {n: k for k, n in enumerate(frame_names)}
    rows: dict[str, tuple[list[str], bool, str]] = {}
    for no, raw in enumerate(text.splitlines(), 1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        where = f"{path}:{no}"
        name, sep, rest = (x.strip() for x in line.partition(":"))
        items = [x.strip() for x in rest.split(",") if x.strip()]
        if not sep or not name or not items:
            raise ValueError(f"{where}: expected 'source class: frame classes', got {raw.strip()!r}")
        if name not in source_names:
            raise ValueError(f"{where}: {name!r} is not one of {source}'s {len(source_names)} classes")
        if name in rows:
            raise ValueError(f"{where}: {source} class {name!r} is mapped twice")
        for item in items:
            if item != "*" and item not in frame:
                raise ValueError(f"{where}: {item!r} is not one of the first network's {len(frame)} classes")
        rows[name] = ([x for x in items if x != "*"], "*" in items, where)
    missing = [n for n in source_names if n not in rows]
    if missing:
        raise ValueError(f"{path}: {source} class {missing[0]!r} is left unmapped"
                         + (f" (and {len(missing) - 1} more)" if len(missing) > 1 else ""))  # fmt: skip
    named = {x for names, _, _ in rows.values() for x in names}
    member = np.zeros((len(source_names), len(frame_names)), bool)
    for j, n in enumerate(source_names):
        names, rest, where = rows[n]
        member[j, [frame[x] for x in names]] = True
        if rest:
            member[j] |= ~np.isin(frame_names, list(named))
        if not member[j].any():
            raise ValueError(f"{where}: {source} class {n!r} covers no class ('*' is empty here)")
    return member


def _nearest(e: torch.Tensor, grid: tuple[int, int]) -> torch.Tensor:
    """``e (B, K, h, w)`` read at the cell centres of a ``grid`` spanning the same frame."""
    from .perceiver import center_sample

    if tuple(e.shape[-2:]) == tuple(grid):
        return e
    rows, cols = center_sample(tuple(e.shape[-2:]), grid)
    return e[:, :, torch.as_tensor(rows)][:, :, :, torch.as_tensor(cols)]


class EnsembleSegmenter(nn.Module):
    """Evidential segmenters as one: the same interface (``forward``, ``coarse_evidence``) with the
    sources combined by ``rule`` in the first source's classes, on its grid.

    Args:
        parts: ``(name, segmenter, class names)`` of two or more sources, the first the frame.
        rule: one of :data:`RULES`.
        set_maps: per source name (not the first), its classes as sets of the first one's
            (``(J, K)`` membership, :func:`read_set_map`); the others are coarsened by name. A
            source with sets that are not all singletons is met by Dempster's rule on its sets
            (:func:`evmap.perception.set_evidence.refine`) whatever ``rule`` says.
        reliability: per source name, its reliability ``r`` (:func:`shafer_discount`, applied to
            its evidence in its own classes before anything else; 1 when not named).

    Attributes:
        last_conflict: the sources' conflict ``(h, w)`` of the last call (pairwise, accumulated
            ``1 − Π(1 − C)`` over the sources after the second).
        ms: milliseconds each source and the combination took, summed over the calls.
    """

    def __init__(self, parts: list[tuple[str, nn.Module, tuple[str, ...]]], rule: str = "dempster",
                 set_maps: dict[str, np.ndarray] | None = None,
                 reliability: dict[str, float] | None = None) -> None:  # fmt: skip
        super().__init__()
        if len(parts) < 2:
            raise ValueError("an ensemble needs two or more segmenters")
        if rule not in RULES:
            raise ValueError(f"unknown combination rule {rule!r}, expected one of {', '.join(RULES)}")
        self.names = [n for n, _, _ in parts]
        self.parts = nn.ModuleList([s for _, s, _ in parts])
        self.class_names = tuple(parts[0][2])
        self.num_classes = len(self.class_names)
        self.rule = rule
        set_maps = dict(set_maps or {})
        if unknown := set(set_maps) - set(self.names[1:]):
            raise ValueError(f"a set map for {sorted(unknown)[0]!r}, which is not a later network of the ensemble")
        self.reliability = {n: 1.0 for n in self.names} | dict(reliability or {})
        if unknown := set(self.reliability) - set(self.names):
            raise ValueError(f"a reliability for {sorted(unknown)[0]!r}, which is not a network of the ensemble")
        for n, r in self.reliability.items():
            if not 0.0 <= r <= 1.0:
                raise ValueError(f"the reliability of {n} must lie in [0, 1], got {r}")
        self.folds: list[torch.Tensor | None] = []
        self.sets: list[np.ndarray | None] = []
        """Per source, its ``(J, K)`` membership when it is met on sets (None: singletons)."""
        for n, _, c in parts:
            member = set_maps.get(n)
            if member is not None and member.shape != (len(c), self.num_classes):
                raise ValueError(f"the set map of {n} is {member.shape[0]}×{member.shape[1]}, "
                                 f"expected {len(c)}×{self.num_classes}")  # fmt: skip
            singletons = member is not None and bool((member.sum(1) == 1).all())
            fold = member.astype(np.float32) if singletons else None
            if member is None:
                fold = fold_matrix(c, self.class_names, n)
            self.folds.append(None if fold is None else torch.from_numpy(fold) * (self.num_classes / len(c)))
            self.sets.append(None if member is None or singletons else np.asarray(member, bool))
        self.evidence_source = "; ".join(f"{n}: {getattr(s, 'evidence_source', None)}" for n, s, _ in parts)
        self.last_conflict: torch.Tensor | None = None
        self.ms = dict.fromkeys([*self.names, "combination"], 0.0)
        self.calls = 0

    @property
    def input_kind(self) -> str:
        return getattr(self.parts[0], "input_kind", "rgb")

    def _run(self, x: torch.Tensor, coarse: bool) -> torch.Tensor:
        evs = []
        for name, part, fold in zip(self.names, self.parts, self.folds, strict=True):
            t = time.perf_counter()
            try:
                e = part.coarse_evidence(x) if coarse else part(x)
            except (RuntimeError, ValueError) as exc:  # the frame fails, naming the network
                first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
                raise ValueError(f"network {name} of the ensemble: {first}") from None
            if not torch.isfinite(e).all():
                raise ValueError(f"network {name} of the ensemble produced NaN or inf evidence")
            if self.reliability[name] != 1.0:
                e = shafer_discount(e.float().movedim(1, -1), self.reliability[name]).movedim(-1, 1)
            if fold is not None:
                e = torch.einsum("bkhw,kc->bchw", e.float(), fold)
            evs.append(e.float())
            self.ms[name] += 1e3 * (time.perf_counter() - t)
        t = time.perf_counter()
        grid = tuple(evs[0].shape[-2:])
        total = evs[0].movedim(1, -1)
        agree = torch.ones(total.shape[:-1])
        for e, member in zip(evs[1:], self.sets[1:], strict=True):
            e = _nearest(e, grid).movedim(1, -1)
            if member is None:
                total, c = combine(total, e, self.rule)
            else:
                flat, c = refine(total.reshape(-1, self.num_classes).double().numpy(),
                                 e.reshape(-1, e.shape[-1]).double().numpy(), member)  # fmt: skip
                total = torch.from_numpy(flat).float().reshape(total.shape)
                c = torch.from_numpy(c).float().reshape(total.shape[:-1])
            agree = agree * (1 - c)
        self.last_conflict = (1 - agree)[0]
        self.ms["combination"] += 1e3 * (time.perf_counter() - t)
        self.calls += 1
        return total.movedim(-1, 1).contiguous()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Combined evidence ``(B, K, H, W)`` at the image's resolution."""
        return self._run(x, coarse=False)

    def coarse_evidence(self, x: torch.Tensor) -> torch.Tensor:
        """Combined evidence ``(B, K, h, w)`` on the first source's grid."""
        return self._run(x, coarse=True)

    def mean_ms(self) -> dict[str, float]:
        """Milliseconds a frame per source and for the combination."""
        return {k: v / max(self.calls, 1) for k, v in self.ms.items()}
