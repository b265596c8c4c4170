"""Class maps: a network's vocabulary and a label set's vocabulary, met in a shared set of
evaluation classes.

File format (UTF-8 text, one evaluation class a line; ``#`` starts a comment)::

    # evaluation class: network classes | label classes
    sofa: sofa, armchair | sofa
    cabinet: cabinet | cabinet, base-cabinet, wall-cabinet

Each line names an evaluation class, the network's classes that mean it and the label set's
classes that mean it (names as the network and the labels' ``classes.txt`` spell them). A name
may appear once on each side. When scoring:

- a **label** class named on no line is *unmapped*: pixels and voxels it labels are left out (and
  listed in the output);
- a **network** class named on no line is a wrong answer wherever a mapped label says otherwise
  (the network said something the evaluation does not count as any of its classes).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt

from .map_files import MapFileError

OTHER = -1
"""A network class outside every evaluation class (a wrong answer on any mapped voxel)."""
UNMAPPED = -1
"""A label class outside every evaluation class (left out)."""


class ClassMapError(MapFileError):
    """A class-map file is malformed or names classes the network or the labels lack (one line)."""


@dataclass(frozen=True)
class ClassMap:
    """Evaluation classes and, for each, the network's and the labels' class names.

    Attributes:
        names: the E evaluation classes, in file order.
        network: per evaluation class, the network class names it covers.
        labels: per evaluation class, the label class names it covers.
        source: where it was read from (for messages and results.json).
    """

    names: tuple[str, ...]
    network: tuple[tuple[str, ...], ...]
    labels: tuple[tuple[str, ...], ...]
    source: str = "-"

    @classmethod
    def read(cls, path: str | Path) -> ClassMap:
        """Parse a class-map file (module doc).

        Raises:
            ClassMapError: missing file, a line without ``name: … | …``, an empty side, or a
                name given twice (naming the file and line).
        """
        path = Path(path)
        try:
            text = path.read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as exc:
            raise ClassMapError(f"{path}: cannot read the class map ({getattr(exc, 'strerror', None) or exc})") from None
        names, net, lab = [], [], []
        seen: dict[str, set[str]] = {"class": set(), "network": set(), "label": set()}
        for no, raw in enumerate(text.splitlines(), 1):
            line = raw.split("#", 1)[0].strip()
            if not line:
                continue
            where = f"{path}:{no}"
            if ":" not in line or "|" not in line:
                raise ClassMapError(f"{where}: expected 'class: network classes | label classes', got {raw.strip()!r}")
            name, rest = (s.strip() for s in line.split(":", 1))
            left, right = rest.split("|", 1)
            sides = [tuple(x.strip() for x in side.split(",") if x.strip()) for side in (left, right)]
            if not name or not sides[0] or not sides[1]:
                raise ClassMapError(f"{where}: a class needs a name, network classes and label classes")
            for kind, items in (("class", (name,)), ("network", sides[0]), ("label", sides[1])):
                for item in items:
                    if item in seen[kind]:
                        raise ClassMapError(f"{where}: {kind} class {item!r} is named twice")
                    seen[kind].add(item)
            names.append(name)
            net.append(sides[0])
            lab.append(sides[1])
        if not names:
            raise ClassMapError(f"{path}: the class map names no class")
        return cls(tuple(names), tuple(net), tuple(lab), str(path))

    @classmethod
    def shared(cls, network_names, label_names) -> ClassMap:
        """Every class name the network and the labels share, each its own evaluation class."""
        lab = set(label_names)
        common = tuple(n for n in network_names if n in lab)
        return cls(common, tuple((n,) for n in common), tuple((n,) for n in common), "shared names")

    def network_lut(self, network_names) -> npt.NDArray[np.int64]:
        """``(K,)`` evaluation class of each network class (:data:`OTHER` for none).

        Raises:
            ClassMapError: a network class the map names is not one of ``network_names``.
        """
        index = {n: i for i, n in enumerate(network_names)}
        lut = np.full(len(network_names), OTHER, np.int64)
        return self._fill(lut, self.network, index, f"one of the network's {len(index)} classes", "network")

    def label_lut(self, label_classes: dict[int, str]) -> npt.NDArray[np.int64]:
        """``(256,)`` evaluation class of each label id (:data:`UNMAPPED` for none) from the
        labels' ``{id: name}``.

        Raises:
            ClassMapError: a label class the map names is not in ``label_classes``.
        """
        by_name = {n: i for i, n in label_classes.items()}
        lut = np.full(max([255, *label_classes]) + 1, UNMAPPED, np.int64)
        return self._fill(lut, self.labels, by_name, f"in the labels' {len(by_name)} classes", "label")

    def _fill(self, lut: np.ndarray, sides, index: dict[str, int], where: str, kind: str) -> np.ndarray:
        for e, items in enumerate(sides):
            for item in items:
                if item not in index:
                    raise ClassMapError(f"{self.source}: {kind} class {item!r} (for {self.names[e]!r}) is not {where}")
                lut[index[item]] = e
        return lut

    def unmapped_labels(self, label_classes: dict[int, str]) -> list[str]:
        """The label classes no evaluation class covers."""
        covered = {n for items in self.labels for n in items}
        return [n for _, n in sorted(label_classes.items()) if n not in covered]

    def unmapped_network(self, network_names) -> list[str]:
        """The network classes no evaluation class covers (wrong answers on mapped voxels)."""
        covered = {n for items in self.network for n in items}
        return [n for n in network_names if n not in covered]


def read_label_classes(path: str | Path) -> dict[int, str]:
    """``{id: name}`` of a labels' ``classes.txt``: ``id name`` per line (or one name per line,
    the line number from 0 being the id).

    Raises:
        ClassMapError: missing or empty file, or an id given twice.
    """
    path = Path(path)
    try:
        lines = [ln.strip() for ln in path.read_text(encoding="utf-8").splitlines()]
    except (OSError, UnicodeDecodeError) as exc:
        raise ClassMapError(f"{path}: cannot read the label classes ({getattr(exc, 'strerror', None) or exc})") from None
    lines = [ln for ln in lines if ln and not ln.startswith("#")]
    if not lines:
        raise ClassMapError(f"{path}: no label classes")
    out: dict[int, str] = {}
    numbered = all(ln.split(None, 1)[0].isdigit() and len(ln.split(None, 1)) == 2 for ln in lines)
    for i, ln in enumerate(lines):
        cid, name = (int(ln.split(None, 1)[0]), ln.split(None, 1)[1].strip()) if numbered else (i, ln)
        if cid in out:
            raise ClassMapError(f"{path}: label id {cid} is given twice")
        out[cid] = name
    return out
