"""Per-frame perception: evidence → trust α → discounted BPA, packaged as an ``Observation``."""

from __future__ import annotations

import functools
import time
from typing import Final

import numpy as np
import numpy.typing as npt
import torch
from evmap.base.compiled import HAVE_NUMBA, compiled_on_first_use
from evmap.mapping import ds
from torch import nn

from .alpha_net import alpha_on_image, predict_alpha
from .calibration import tempered_probability
from .segmenter import EvidentialSegmenter, make_input, scan_input

DISCOUNTS: Final[tuple[str, ...]] = ("none", "global", "mask", "scale", "shafer", "linear")
GRIDS: Final[tuple[str, ...]] = ("image", "network")


class Observation:
    """What perception says about one frame (grid ``(H, W)`` for images, ``(N,)`` for scans).

    The per-class arrays may live on a coarser *cell grid* ``(h, w)`` — the grid a network
    computes its scores on (the ADE20K model: 128×128) — with ``cells`` saying which cell each
    image pixel takes (nearest). Fusion then reads the rows of the pixels it back-projects from
    the cell table (:meth:`table`) and never builds ``(H, W, K)`` arrays; the attributes below are
    the image's and are built (once, nearest cell) only when something reads them.

    Attributes:
        bpa: discounted BPA ``grid + (K+1,)`` float32.
        alpha: trust α ``grid`` float32 in ``[0, 1]`` (always at image resolution).
        probs: calibrated probabilities ``grid + (K,)``: ``softmax(log p̂ / T)`` of the expected
            probability ``p̂`` of the discounted evidence (the BPA itself is not tempered).
        labels: ``argmax probs`` ``grid`` int32.
        evidence: raw evidence before discounting ``grid + (K,)`` float32, or None.
        cells: ``(H, W)`` int64 flat cell index of each pixel, or None (the arrays are the image's).
        cell_bpa, cell_probs, cell_labels, cell_evidence: the arrays on the cell grid
            (``(h, w, ·)``; the image's own arrays when ``cells`` is None).
        eyes_distrust: with a scale choice, ``1 −`` the mean α the α-Net gave the frame at its
            own size (what the eyes of map trust judge, whichever α the frame took); else None.
    """

    eyes_distrust: float | None = None
    source_conflict: np.ndarray | None = None
    """An ensemble's: its networks' conflict ``(H, W)`` (:mod:`evmap.perception.sources`)."""

    def __init__(self, bpa, alpha, probs, labels, evidence=None, cells=None) -> None:
        self.cell_bpa, self.cell_evidence, self.alpha, self.cells = bpa, evidence, alpha, cells
        # probs and labels may be given as functions that compute them: fusion never reads them
        self._cell_arrays = {"probs": probs, "labels": labels}
        self._image: dict[str, np.ndarray] = {}

    def _cell(self, name: str) -> np.ndarray:
        value = self._cell_arrays[name]
        if callable(value):
            value = self._cell_arrays[name] = value()
        return value

    cell_probs = property(lambda self: self._cell("probs"))
    cell_labels = property(lambda self: self._cell("labels"))

    def _on_image(self, name: str) -> np.ndarray | None:
        cell = getattr(self, f"cell_{name}")
        if self.cells is None or cell is None:
            return cell
        if name not in self._image:
            flat = cell.reshape(-1, *cell.shape[2:])
            self._image[name] = flat[self.cells.reshape(-1)].reshape(
                *self.cells.shape, *cell.shape[2:]
            )
        return self._image[name]

    bpa = property(lambda self: self._on_image("bpa"))
    probs = property(lambda self: self._on_image("probs"))
    labels = property(lambda self: self._on_image("labels"))
    evidence = property(lambda self: self._on_image("evidence"))

    @property
    def ignorance(self) -> npt.NDArray[np.float32]:
        """Ignorance ``u = m(Θ)`` per pixel / point (from the cell grid: the image's whole BPA is
        not built for it)."""
        if self.cells is None or self.cell_bpa is None:
            return self.bpa[..., -1]
        return self.cell_bpa[..., -1].reshape(-1)[self.cells]

    @property
    def uncertainty(self) -> npt.NDArray[np.float32]:
        """Deprecated name of :attr:`ignorance` (kept for one release)."""
        import warnings

        warnings.warn(
            "Observation.uncertainty is now Observation.ignorance", DeprecationWarning, stacklevel=2
        )
        return self.ignorance

    def table(self, index: npt.NDArray[np.int64]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """What :meth:`evmap.mapping.VoxelMap.integrate` takes for the pixels at flat ``index``
        without gathering their rows: ``(BPA table (C, K+1), rows (N,) into it, α (N,))``."""
        k1 = self.cell_bpa.shape[-1]
        rows = index if self.cells is None else self.cells.reshape(-1)[index]
        return self.cell_bpa.reshape(-1, k1), rows, self.alpha.reshape(-1)[index]

    def gather(self, index: npt.NDArray[np.int64]) -> tuple[np.ndarray, np.ndarray]:
        """BPA rows ``(N, K+1)`` and α ``(N,)`` of the pixels (or points) at flat ``index``."""
        table, rows, alpha = self.table(index)
        return table[rows], alpha


def _cell_mean(alpha: torch.Tensor, cells: np.ndarray, e: torch.Tensor) -> torch.Tensor:
    """Mean of an image's α over the pixels of each cell, ``(h, w, 1)`` (1 for a cell no pixel
    takes: it is never gathered)."""
    n = e.shape[0] * e.shape[1]
    flat = cells.reshape(-1)
    a = alpha.reshape(-1).numpy()
    if HAVE_NUMBA and a.dtype == np.float32 and flat.dtype == np.int64 and len(a) == len(flat):
        total = _cell_sums_compiled()(flat, a, n)  # bincount's sums, in its order, without a float64 copy
    else:
        total = np.bincount(flat, weights=a.astype(np.float64), minlength=n)
    grid = _cell_grid(tuple(cells.shape), (e.shape[0], e.shape[1]))
    count = grid[1] if grid[0] is cells else np.bincount(flat, minlength=n)
    mean = np.where(count > 0, total / np.maximum(count, 1), 1.0)
    return torch.from_numpy(mean.astype(np.float32)).reshape(e.shape[0], e.shape[1], 1)


def _cell_sums_loop(flat, values, n):  # pragma: no cover - compiled
    """``np.bincount(flat, values.astype(float64), minlength=n)`` for ``flat`` in ``[0, n)``
    (callers pass cell indices of a grid of ``n`` cells: :func:`cell_index`)."""
    total = np.zeros(n)
    for i in range(len(flat)):
        total[flat[i]] += np.float64(values[i])
    return total


_cell_sums_compiled = compiled_on_first_use(_cell_sums_loop, nogil=True)
"""The compiled per-cell sum of :func:`_cell_mean` (built on first use)."""


def _finite(t: torch.Tensor) -> bool:
    """All of ``t`` finite (numpy on a CPU tensor: torch's ``isfinite`` costs a millisecond on a
    128×128×32 grid, where numpy takes a tenth of one)."""
    if t.device.type == "cpu":
        return bool(np.isfinite(t.detach().numpy()).all())
    return bool(torch.isfinite(t).all())


def center_sample(
    shape_from: tuple[int, int], shape_to: tuple[int, int]
) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.int64]]:
    """Row and column indices of the ``shape_from`` pixels at the centres of a ``shape_to`` grid
    spanning the same image (nearest: ``floor((i + ½) · n_from / n_to)``, as ``align_corners=False``)."""
    (h0, w0), (h1, w1) = shape_from, shape_to
    rows = np.minimum(((np.arange(h1) + 0.5) * h0 / h1).astype(np.int64), h0 - 1)
    cols = np.minimum(((np.arange(w1) + 0.5) * w0 / w1).astype(np.int64), w0 - 1)
    return rows, cols


def cell_index(image: tuple[int, int], grid: tuple[int, int]) -> npt.NDArray[np.int64]:
    """``(H, W)`` flat index ``gy · w + gx`` of the nearest cell of a ``grid (h, w)`` that spans
    the image (:func:`center_sample` of the grid at the pixel centres); read-only, computed once
    per sizes."""
    return _cell_grid(tuple(image), tuple(grid))[0]


@functools.lru_cache(maxsize=16)
def _cell_grid(
    image: tuple[int, int], grid: tuple[int, int]
) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.int64]]:
    """:func:`cell_index` and the pixels of each cell ``(h·w,)``, both read-only."""
    gy, gx = center_sample(grid, image)
    cells = gy[:, None] * grid[1] + gx[None, :]
    counts = np.bincount(cells.reshape(-1), minlength=grid[0] * grid[1])
    cells.flags.writeable = counts.flags.writeable = False
    return cells, counts


class PartClock:
    """Wall time spent in each part of perception, summed over frames (``ns``: part → ns), so a
    run can say where a frame's perceive time goes (``metrics.json → perceive_ms_per_frame``)."""

    def __init__(self) -> None:
        self.ns: dict[str, int] = {}

    def add(self, name: str, since_ns: int) -> int:
        """Count the time from ``since_ns`` (``time.perf_counter_ns()``) to now as ``name``'s;
        returns now."""
        now = time.perf_counter_ns()
        self.ns[name] = self.ns.get(name, 0) + now - since_ns
        return now

    def ms_per_frame(self, frames: int) -> dict[str, float]:
        """Each part's milliseconds a frame over ``frames`` frames."""
        return {k: v / 1e6 / max(frames, 1) for k, v in self.ns.items()}


class Perceiver:
    """Runs the evidential segmenter and the α-Net on a frame and discounts the evidence.

    Args:
        segmenter: an ``EvidentialSegmenter`` (or None to use ``frame.evidence``).
        alpha_net: an α-Net (needed by ``scale``/``shafer``/``linear``).
        discount: one of :data:`DISCOUNTS`; ``none`` (V1), ``global`` (V2), ``mask`` (V3, α from
            the frame's noise mask), or a formula applied with the learned α (V4).
        temperature: divides the logits ``log p̂`` for the calibrated ``probs`` (1 = off); the BPA
            that is fused keeps its evidential strength, so ignorance stays meaningful.
        global_alpha: α of ``global``.
        alpha_noisy, alpha_clean: α of ``mask``.
        device: torch device.
        alpha_input_kind: the α-Net's input kind when there is no segmenter (precomputed
            evidence): ``rgb`` or ``range``.
        grid: ``image`` (every per-class array at the image's resolution) or ``network``:
            segmenters that compute their scores on a coarser grid (TFLite models such as the
            ADE20K one) are evaluated, discounted and fused on that grid — each pixel takes its
            nearest cell, α of a cell is the mean α of its pixels — which skips the ``(H, W, K)``
            arrays (see :class:`Observation`).
        scale_choice: a :class:`~evmap.perception.scale_choice.ScaleChoice` of ``alpha_net``:
            camera frames that look like the recording's normal are also seen smaller
            (``--alpha-scales eyes``); frames must then come in the recording's order.
    """

    def __init__(
        self,
        segmenter: nn.Module | None,
        alpha_net: nn.Module | None = None,
        discount: str = "scale",
        temperature: float = 1.0,
        global_alpha: float = 0.5,
        alpha_noisy: float = 0.1,
        alpha_clean: float = 0.9,
        device: str = "cpu",
        alpha_input_kind: str = "rgb",
        grid: str = "image",
        scale_choice=None,
    ) -> None:
        if grid not in GRIDS:
            raise ValueError(f"unknown perception grid {grid!r}, expected one of {GRIDS}")
        self.grid = grid
        if discount not in DISCOUNTS:
            raise ValueError(f"unknown discount {discount!r}, expected one of {DISCOUNTS}")
        if discount in ("scale", "shafer", "linear") and alpha_net is None:
            raise ValueError(
                f"discount {discount!r} needs an alpha-net (use 'none', 'global' or 'mask' without one)"
            )
        self.device = torch.device(device)
        self.segmenter = segmenter.to(self.device).eval() if segmenter is not None else None
        self.alpha_net = alpha_net.to(self.device).eval() if alpha_net is not None else None
        self.discount, self.temperature = discount, float(temperature)
        self.alpha_input_kind = alpha_input_kind
        self.scale_choice = scale_choice
        self.alpha_reference = None
        """A :class:`~evmap.perception.alpha_reference.ReferencedAlpha` with its recording's
        reference (``--alpha-reference recording``): camera frames take its α; None: the α-Net's."""
        from .dual import DualBranchSegmenter

        self.dual = isinstance(segmenter, DualBranchSegmenter)
        self.clock = PartClock()
        self.global_alpha, self.alpha_noisy, self.alpha_clean = (
            global_alpha,
            alpha_noisy,
            alpha_clean,
        )

    @property
    def input_kind(self) -> str:
        """What the networks read: the segmenter's input kind, else ``alpha_input_kind``."""
        if self.segmenter is not None:
            return getattr(self.segmenter, "input_kind", "rgb")
        return self.alpha_input_kind

    @torch.inference_mode()
    def perceive(self, frame, range_projection=None) -> Observation:
        """Observation of one ``Frame``; LiDAR frames need their ``RangeProjection``.

        Without a segmenter the frame's ``evidence`` is used (precomputed predictions); a frame's
        ``trust`` replaces the α-Net's α.
        """
        learned_mode = self.discount in ("scale", "shafer", "linear")
        needs_net = self.segmenter is not None or (
            learned_mode and frame.trust is None and self.alpha_net is not None
        )
        clock, t = self.clock, time.perf_counter_ns()
        x = self._input(frame, range_projection) if needs_net else None
        t = clock.add("input", t)
        if self.dual:
            return self._perceive_dual(x, frame)
        on_image = self.segmenter is not None  # evidence on the range image, not per point
        cells = None
        if self.segmenter is not None and range_projection is None and self.grid == "network":
            if isinstance(self.segmenter, EvidentialSegmenter) and self.input_kind == "rgb" and frame.rgb is not None:
                evidence = self.segmenter.coarse_evidence(x, np.asarray(frame.rgb)[None])  # (1, K, h, w)
            else:
                evidence = self.segmenter.coarse_evidence(x)  # (1, K, h, w), h <= H and w <= W
            if evidence.shape[-2:] != x.shape[-2:]:
                cells = cell_index(tuple(x.shape[-2:]), tuple(evidence.shape[-2:]))
            coarse = evidence
            evidence = evidence[0].movedim(0, -1)
        elif self.segmenter is not None:
            evidence = self.segmenter(x)[0].movedim(0, -1)  # (H, W, K)
            coarse = None
        elif frame.evidence is not None:
            evidence = torch.as_tensor(frame.evidence, device=self.device)
            image = frame.shape
            if evidence.ndim == 3 and len(image) == 2 and tuple(evidence.shape[:2]) != image:
                cells = cell_index(image, tuple(evidence.shape[:2]))  # saved on a coarser grid
                coarse = evidence.movedim(-1, 0)[None]
        else:
            raise ValueError(f"frame {frame.index}: no segmenter and no evidence in the frame")
        t = clock.add("network", t)
        learned = None
        if learned_mode and frame.trust is not None:
            learned = torch.as_tensor(frame.trust, device=self.device)
        elif learned_mode and self.alpha_reference is not None and range_projection is None:
            learned = self.alpha_reference(x, frame.index)[0]  # the recording's own normal
        elif learned_mode and self.alpha_net is not None and cells is not None:
            learned = alpha_on_image(self.alpha_net, x, coarse)[0]
        elif learned_mode and self.alpha_net is not None:
            ev = evidence
            if range_projection is not None and not on_image:  # per-point evidence onto the image
                ev = self._points_to_image(evidence, range_projection)
            learned = predict_alpha(self.alpha_net, x, ev.movedim(-1, 0)[None])[0]
            if range_projection is not None:
                learned = learned[self._rows_cols(range_projection)]
        distrust = None
        chooses = self.scale_choice is not None and learned is not None and frame.trust is None
        if chooses and range_projection is None:  # camera frames: the eyes choose the scale
            learned, distrust, _ = self.scale_choice.choose(x, learned)
        t = clock.add("alpha", t)
        if range_projection is not None and on_image:
            evidence = evidence[self._rows_cols(range_projection)]
        obs = self.observe(
            evidence.float().cpu(),
            frame.noise_mask,
            None if learned is None else learned.float().cpu(),
            cells,
        )
        clock.add("evidence_rule", t)
        obs.eyes_distrust = distrust
        return obs

    def _rows_cols(self, proj) -> tuple[torch.Tensor, torch.Tensor]:
        return (
            torch.as_tensor(proj.rows, device=self.device),
            torch.as_tensor(proj.cols, device=self.device),
        )

    def _points_to_image(self, evidence: torch.Tensor, proj) -> torch.Tensor:
        """Per-point evidence ``(N, K)`` on the range image ``(H, W, K)`` (0 where no point)."""
        img = torch.zeros(
            (*proj.index.shape, evidence.shape[-1]), dtype=evidence.dtype, device=self.device
        )
        img[self._rows_cols(proj)] = evidence
        return img

    def _perceive_dual(self, x: torch.Tensor, frame) -> Observation:
        """Two branches, each discounted (learned α per branch, or the global / mask α for both),
        combined by Dempster's rule (paper §4.12)."""
        from .dual import fuse_dual

        e_rgb, e_d = self.segmenter(x)
        grid = e_rgb.shape[-2:]
        if self.discount == "none":
            a_rgb = a_d = None
        elif self.discount == "global":
            a_rgb = a_d = torch.full((1, *grid), self.global_alpha)
        elif self.discount == "mask":
            mask = (
                torch.zeros((1, *grid), dtype=torch.bool)
                if frame.noise_mask is None
                else torch.as_tensor(frame.noise_mask)[None]
            )
            a_rgb = a_d = torch.where(mask, self.alpha_noisy, self.alpha_clean).float()
        else:
            a_rgb, a_d = self.alpha_net(x[:, :3], x[:, 3:4])
        mode = self.discount if self.discount in ("scale", "shafer", "linear") else "scale"
        bpa, _ = fuse_dual(e_rgb, e_d, a_rgb, a_d, mode)
        bpa = bpa[0].float().cpu().numpy()
        if not np.isfinite(bpa).all():
            raise ValueError("the segmenter produced NaN or inf evidence")
        e_hat = ds.bpa_to_evidence(bpa)
        probs = (
            tempered_probability(e_hat, self.temperature)
            if self.temperature != 1.0
            else ds.expected_probability(e_hat)
        ).astype(np.float32)
        alpha = (
            np.ones(bpa.shape[:2], np.float32) if a_rgb is None else a_rgb[0].float().cpu().numpy()
        )
        return Observation(
            bpa.astype(np.float32), alpha, probs, probs.argmax(-1).astype(np.int32), None
        )

    def reobserve(self, obs: Observation, evidence, noise_mask, alpha) -> Observation:
        """``obs`` discounted again, from ``evidence`` on its grid and the image's ``alpha``
        (a second source joined, trust scaled or fused over time), keeping what it says of the
        frame as a whole (``eyes_distrust``, ``source_conflict``)."""
        out = self.observe(evidence, noise_mask, alpha, obs.cells)
        out.eyes_distrust, out.source_conflict = obs.eyes_distrust, obs.source_conflict
        return out

    def observe(self, evidence, noise_mask, learned_alpha, cells=None) -> Observation:
        """Discount raw evidence ``grid + (K,)`` into an :class:`Observation`.

        Inputs may be numpy arrays or torch tensors; the arithmetic runs in torch (multi-threaded)
        and the observation holds numpy arrays. With ``cells`` (:func:`cell_index`, ``(H, W)``)
        the evidence is on a cell grid ``(h, w, K)`` while ``noise_mask`` and ``learned_alpha``
        are the image's; each cell is discounted by the mean α of its pixels.
        """
        e = torch.as_tensor(
            evidence, dtype=torch.float32
        ).contiguous()  # (H, W, K) views are slow to scan
        grid = e.shape[:-1] if cells is None else cells.shape
        if not _finite(e) or (e.numel() and float(e.numpy().min() if e.device.type == "cpu" else e.min()) < 0):
            raise ValueError("the segmenter produced NaN, inf or negative evidence")
        mode = self.discount
        if mode == "none":
            alpha = torch.ones(grid)
        elif mode == "global":
            alpha = torch.full(grid, float(self.global_alpha))
        elif mode == "mask":
            mask = (
                torch.zeros(grid, dtype=torch.bool)
                if noise_mask is None
                else torch.as_tensor(np.asarray(noise_mask, bool))
            )
            alpha = torch.where(
                mask, torch.tensor(float(self.alpha_noisy)), torch.tensor(float(self.alpha_clean))
            )
        else:
            a = (
                None
                if learned_alpha is None
                else torch.as_tensor(learned_alpha, dtype=torch.float32)
            )
            if a is None or not _finite(a):
                raise ValueError("the alpha-net produced no or non-finite trust values")
            alpha = a.clamp(0, 1)
        if mode == "none":
            e_hat = e
        elif mode in ("global", "mask"):
            e_hat = e * (alpha[..., None] if cells is None else _cell_mean(alpha, cells, e))
        else:
            a_e = alpha if cells is None else _cell_mean(alpha, cells, e)[..., 0]
            e_hat = ds.discount(e, a_e, mode, validate=False)
        bpa = ds.evidence_to_bpa(e_hat, validate=False)
        temperature = self.temperature

        def probs() -> np.ndarray:
            if temperature != 1.0:
                return tempered_probability(e_hat, temperature).numpy()
            return ds.expected_probability(e_hat, validate=False).numpy()

        def labels() -> np.ndarray:  # softmax(log p̂ / T) keeps the argmax of ê
            return e_hat.argmax(-1).to(torch.int32).numpy()

        return Observation(bpa.numpy(), alpha.float().numpy(), probs, labels, e.numpy(), cells)

    def _input(self, frame, range_projection) -> torch.Tensor:
        if self.input_kind == "range":
            if range_projection is None or frame.points is None:
                raise ValueError(
                    f"frame {frame.index}: a range segmenter needs LiDAR points and their projection"
                )
            return scan_input(frame, range_projection, self.device)
        if frame.rgb is None:
            raise ValueError(f"frame {frame.index}: the segmenter needs an RGB image")
        rgb = torch.tensor(frame.rgb, device=self.device)[None]
        depth = (
            torch.as_tensor(frame.depth_m, device=self.device)[None]
            if frame.depth_m is not None
            else None
        )
        return make_input(rgb, depth, self.input_kind)
