"""Precomputed per-frame predictions (``map-build SEQ --predictions DIR``): any external network or
labelling tool feeds the map.

A folder holds one file per frame, named after the frame's source file (``frame-000000.npy`` for
7-Scenes' ``frame-000000.color.png``, ``000000.npz`` for a scan ``000000.bin``) or after its index
(``000012.npy`` or ``12.npy``). Files:

- ``.npy``: float ``(H, W, K)`` (images) or ``(N, K)`` (scans) of logits or probabilities, or an
  integer ``(H, W)`` / ``(N,)`` array of labels;
- ``.npz``: one of the keys ``evidence``, ``logits``, ``probabilities``, ``labels``, and optionally
  ``alpha`` (``(H, W)`` / ``(N,)`` trust in ``[0, 1]``, used instead of the α-Net);
- ``.png``: a label image (8- or 16-bit, one channel).

Scores become evidence as in :mod:`evmap.perception.onnx_runtime`: logits by the evidence rule
(``exp`` clamped, or ``softplus``), probabilities through their centred logarithm first. A label
``c`` with the stated ``confidence`` (the expected probability of the label) is the evidence
``E = (confidence·K − 1) / (1 − confidence)`` on ``c`` and 0 elsewhere, so ``p̂(c) = (E+1)/(E+K)``
equals the confidence; labels outside ``0..K−1`` (255, −1) carry no evidence (total ignorance).
An image prediction of another size than the frame is sampled at the frame's pixel centres
(nearest).
"""

from __future__ import annotations

import zipfile
from pathlib import Path
from typing import Final

import numpy as np
import numpy.typing as npt
import torch
from evmap.mapping.map_files import MapFileError

from .segmenter import logits_to_evidence

PREDICTION_KINDS: Final[tuple[str, ...]] = ("auto", "evidence", "logits", "probabilities", "labels")
SUFFIXES: Final[tuple[str, ...]] = (".npz", ".npy", ".png")
SCORE_KEYS: Final[tuple[str, ...]] = ("evidence", "logits", "probabilities", "labels")
"""The ``.npz`` keys of a prediction (exactly one of them)."""


def label_evidence(confidence: float, num_classes: int) -> float:
    """Evidence on the label of a label image stated ``confidence`` (``p̂(label)``)."""
    if not 1.0 / num_classes < confidence < 1.0:
        raise ValueError(
            f"label confidence must lie in (1/K, 1) = ({1 / num_classes:.3f}, 1), got {confidence}"
        )
    return (confidence * num_classes - 1.0) / (1.0 - confidence)


def looks_like_probabilities(scores: np.ndarray) -> bool:
    """True when every score is in ``[0, 1]`` and each row sums to 1 (within 1e-3)."""
    if scores.size == 0 or scores.min() < 0 or scores.max() > 1:
        return False
    return bool(np.abs(scores.sum(-1) - 1.0).max() < 1e-3)


def scores_to_evidence(scores: np.ndarray, kind: str, rule: str) -> npt.NDArray[np.float32]:
    """Evidence ``(..., K)`` from logits or probabilities ``(..., K)`` (``kind``) by ``rule``."""
    t = torch.from_numpy(np.ascontiguousarray(scores, dtype=np.float32))
    if kind == "probabilities":
        from .onnx_runtime import probabilities_to_logits

        t = probabilities_to_logits(t, -1)
    return logits_to_evidence(t, rule).numpy()


def frame_keys(frame) -> list[str]:
    """Candidate prediction file names (without suffix) of ``frame``, best first: its source
    file's name, that name up to the first dot, without its suffix, then its index."""
    keys = []
    source = frame.meta.get("source") if frame.meta else None
    if source:
        name = Path(str(source)).name
        keys += [name.split(".")[0], Path(name).stem, name]
    keys += [f"{frame.index:06d}", str(frame.index)]
    return list(dict.fromkeys(keys))


class PredictionFolder:
    """Reads the prediction of each frame from a folder (see the module docstring).

    Args:
        root: the folder.
        num_classes: K (the class names' count).
        kind: what the float arrays of ``.npy`` files hold (``.npz`` keys name it), or ``auto`` (probabilities when rows sum to 1 in
            ``[0, 1]``, else logits; integer arrays and PNGs are labels).
        evidence_rule: ``exp`` or ``softplus``.
        label_confidence: ``p̂`` of a label.
    """

    def __init__(
        self,
        root: str | Path,
        num_classes: int,
        kind: str = "auto",
        evidence_rule: str = "exp",
        label_confidence: float = 0.9,
    ) -> None:
        self.root = Path(root)
        if not self.root.is_dir():
            raise MapFileError(f"{self.root}: predictions folder not found")
        if kind not in PREDICTION_KINDS:
            raise ValueError(
                f"unknown prediction kind {kind!r}, expected one of {PREDICTION_KINDS}"
            )
        self.k, self.kind, self.rule = num_classes, kind, evidence_rule
        self.label_e = label_evidence(label_confidence, num_classes)
        self.files: dict[str, Path] = {}
        for f in sorted(self.root.iterdir()):
            if f.suffix.lower() in SUFFIXES and f.is_file():
                self.files.setdefault(f.name[: -len(f.suffix)], f)
        if not self.files:
            raise MapFileError(f"{self.root}: no prediction files (.npy, .npz, .png)")

    def path_for(self, frame) -> Path:
        for key in frame_keys(frame):
            if key in self.files:
                return self.files[key]
        raise MapFileError(
            f"frame {frame.index}: no prediction in {self.root} (looked for "
            f"{', '.join(k + '.*' for k in frame_keys(frame)[:3])})"
        )

    def read(
        self, frame, coarse: bool = False
    ) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32] | None]:
        """``(evidence grid + (K,), α grid or None)`` of ``frame``, on the frame's grid — or,
        with ``coarse``, evidence of an image on the coarser grid it was saved on (``h ≤ H``,
        ``w ≤ W``; the perception then takes each pixel's nearest cell)."""
        path = self.path_for(frame)
        grid = frame.shape
        try:
            arrays = self._load(path)
        except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as exc:
            raise MapFileError(
                f"{path}: unreadable prediction ({type(exc).__name__}: {exc})"
            ) from None
        kind, values = arrays["kind"], arrays["values"]
        # a coarse image prediction is kept on its own grid when it is no finer than the frame's
        keep = coarse and len(grid) == 2 and values.ndim >= 2
        keep = keep and values.shape[0] <= grid[0] and values.shape[1] <= grid[1]
        if kind == "labels":
            if values.ndim != len(grid):
                raise MapFileError(f"{path}: labels of shape {values.shape}, frame grid is {grid}")
            values = values if keep else _to_grid(values, grid, path)
            evidence = np.zeros((*values.shape, self.k), np.float32)
            lab = values.astype(np.int64)
            ok = (lab >= 0) & (lab < self.k)
            evidence.reshape(-1, self.k)[np.flatnonzero(ok), lab[ok]] = self.label_e
        else:
            if values.ndim != len(grid) + 1 or values.shape[-1] != self.k:
                raise MapFileError(
                    f"{path}: scores of shape {values.shape}, expected {grid} + ({self.k},)"
                )
            values = values if keep else _to_grid(values, grid, path)
            if not np.isfinite(values).all():
                raise MapFileError(f"{path}: NaN or inf in the prediction")
            if kind == "auto":
                kind = "probabilities" if looks_like_probabilities(values) else "logits"
            if kind == "evidence":
                if values.min() < 0:
                    raise MapFileError(f"{path}: negative evidence")
                evidence = values.astype(np.float32)
            else:
                evidence = scores_to_evidence(values, kind, self.rule)
        alpha = arrays.get("alpha")
        if alpha is not None:
            alpha = _to_grid(np.asarray(alpha, np.float32), grid, path)
            if not (np.isfinite(alpha).all() and alpha.min() >= 0 and alpha.max() <= 1):
                raise MapFileError(f"{path}: alpha must lie in [0, 1]")
        return evidence, alpha

    def _load(self, path: Path) -> dict:
        suffix = path.suffix.lower()
        if suffix == ".png":
            from PIL import Image

            with Image.open(path) as im:
                arr = np.asarray(im)
            if arr.ndim != 2:
                raise ValueError("a label image must have one channel")
            return {"kind": "labels", "values": arr}
        if suffix == ".npy":
            arr = np.load(path, allow_pickle=False)
            return self._classify(arr)
        z, members = read_npz_arrays(path, (*SCORE_KEYS, "alpha"))
        found = [k for k in SCORE_KEYS if k in z]
        if len(found) != 1:
            raise KeyError(
                f"expected exactly one of evidence/logits/probabilities/labels, found {found or members}"
            )
        out = {"kind": found[0], "values": z[found[0]]}
        if "alpha" in z:
            out["alpha"] = z["alpha"]
        return out

    def _classify(self, arr: np.ndarray) -> dict:
        if np.issubdtype(arr.dtype, np.integer):
            return {"kind": "labels", "values": arr}
        kind = "auto" if self.kind in ("auto", "labels") else self.kind
        return {"kind": kind, "values": arr.astype(np.float32)}


def _to_grid(values: np.ndarray, grid: tuple[int, ...], path: Path) -> np.ndarray:
    """``values`` on the frame grid: images of another size are sampled at pixel centres."""
    if values.shape[: len(grid)] == tuple(grid):
        return values
    if len(grid) == 1:
        raise MapFileError(f"{path}: {values.shape[0]} points predicted, the scan has {grid[0]}")
    from .perceiver import center_sample

    rows, cols = center_sample(values.shape[:2], grid)
    return values[rows[:, None], cols[None, :]]


def read_npz_arrays(path: Path, names: tuple[str, ...]) -> tuple[dict[str, np.ndarray], list[str]]:
    """The arrays among ``names`` that the ``.npz`` at ``path`` holds, and all its member names:
    ``({name: array}, [member names])``.

    Stored (uncompressed) members — what ``np.savez`` and ``--save-predictions`` write — are read
    straight from their offset in the file, without zipfile's CRC pass over every byte (a third
    of a replayed frame's read time); compressed members go through ``np.load``. The values are
    checked where they are used (finite, in range).

    Raises:
        OSError, ValueError, EOFError, zipfile.BadZipFile: an unreadable or truncated archive.
    """
    import struct

    arrays: dict[str, np.ndarray] = {}
    with zipfile.ZipFile(path) as zf, open(path, "rb") as fh:
        members = {info.filename.removesuffix(".npy"): info for info in zf.infolist()}
        deflated = []
        for name in (n for n in names if n in members):
            info = members[name]
            if info.compress_type != zipfile.ZIP_STORED:
                deflated.append(name)
                continue
            fh.seek(info.header_offset)
            local = fh.read(30)
            if len(local) != 30 or local[:4] != b"PK\x03\x04":
                raise zipfile.BadZipFile(f"member {info.filename}: bad local header")
            start = info.header_offset + 30 + sum(struct.unpack("<HH", local[26:30]))
            fh.seek(start)
            arrays[name] = np.lib.format.read_array(fh, allow_pickle=False)
            if fh.tell() != start + info.file_size:
                raise EOFError(f"member {info.filename}: the array does not fill its member")
    if deflated:
        with np.load(path, allow_pickle=False) as z:
            arrays.update({name: np.asarray(z[name]) for name in deflated})
    return arrays, list(members)


def write_prediction(
    path: str | Path, evidence: np.ndarray, alpha: np.ndarray | None = None
) -> None:
    """Save a frame's evidence (and α) as a predictions ``.npz`` (``map-build --save-predictions``)."""
    from evmap.mapping.map_files import save_npz

    arrays = {"evidence": np.asarray(evidence, np.float32)}
    if alpha is not None:
        arrays["alpha"] = np.asarray(alpha, np.float32)
    save_npz(path, arrays)
