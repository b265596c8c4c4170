"""Map-aware trust: the map checks the eyes before a frame is fused (``map-build --alpha-map on``;
``on`` gives ``eyes_margin`` 0.05, ``map-only`` none).

By the time a corruption burst starts most of the scene has been seen clean, and a frame whose
labels contradict a confident, well-observed map is the frame to trust less. Per frame:

1. **Render** the map into the frame by the frame's own back-projection (:func:`render`): for
   a sample of its back-projected pixels, the voxel each lands in — its label, the belief (mass)
   of that label, ignorance and observation count; pixels in voxels never seen get nothing.
2. **Confident disagreement** per sample: ``d = w · [frame label ≠ map label]`` where the
   voxel has at least ``min_obs`` observations, else 0 (a region seen for the first time is
   never discounted). ``w = belief · (1 − conflict)``: the belief of the voxel's label times one
   minus its mean conflict per fusion, so a voxel that clean views keep disagreeing on (a border,
   a class the segmenter wavers on) is no judge of a frame. Per trust cell (``block``×``block``
   pixel blocks of the image): the mean ``d`` of its samples; per frame: ``D = Σ d / Σ w`` over
   the confident samples.
3. **Trust** of a row of the BPA table (a pixel, or a network cell) in cell ``c``:
   ``α = (1 − (1 − floor_cell)·g_c·r) · f``. The cell's gate ``g_c = min(1, gain_cell · x_c)``
   comes from its excess ``x_c = max(0, d̄_c − D_ref) / (1 − D_ref)``; the row's own share
   ``r`` is the ``w``-weighted share of *all* its points (rendered only in cells with
   ``g_c > 0``) whose sure voxel carries another label, each counted with its voxel's release
   strength (below; 1 where none of the row's points lands in a sure voxel: it takes its cell's
   rate), so the rows of a disagreeing cell that agree with the map keep their weight. The frame factor is
   ``f = 1 − (1 − floor_frame)·min(1, gain_frame · max(0, D − D_ref) / (1 − D_ref))``.
   ``D_ref`` is the median ``D`` of the last ``history`` frames (label-free, from the recording
   itself, after ``warmup`` frames; nothing is discounted before), so the disagreement clean
   frames show anyway (segmentation noise, borders) costs nothing. With ``eyes_margin`` the
   frame is also weighted by what the eyes say of it against the recording's own normal: its
   appearance distrust ``1 − mean α`` above the 25th percentile of the last ``history`` frames'
   (after 3 of them) by more than the margin lowers the weight of all its rows (see
   :class:`MapTrust`).
4. **Weight** each row's BPA by ``α`` in Dempster's additive form (:func:`temper`: the frame
   counts ``α`` times in the map's log-plausibilities), on top of the appearance α that already
   scaled its evidence.

What keeps a real change from being locked out, and a long bad burst from locking the map into
its labels: only disagreement with voxels the map is *sure* of counts (``w``, seen ``min_obs``
times; a change raises the conflict of the voxels it contradicts, which lowers their ``w``);
a voxel contradicted frame after frame is released: each contradiction counts
``1 − count / span`` (:class:`Contradictions`; ``span = min(history, n_obs)`` frames, fixed when
the run starts), so a lasting change loses at most about ``(1 − floor_cell)·(span + 1)/2``
frames' weight — at most about half the frames the map needs to follow it without map trust,
which is of the order of ``n_obs``; and ``D_ref`` follows the recording — once a change (or a
burst) of the whole view has lasted half of the ``history`` window, its disagreement is the new
normal and the frame factor lets it in (the eyes' reference follows a lasting look too, once it
fills three quarters of the window). The price on a scene that changes is measured in the
tests and docs/guide/trust.md.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np
import numpy.typing as npt
from evmap.mapping import kernels
from evmap.mapping.kernels import rows_argmax


@dataclass(frozen=True)
class MapRender:
    """The map seen through a frame's pixels (one row per rendered point).

    Attributes:
        found: ``(N,)`` bool, the point's voxel is in the map.
        label: ``(N,)`` int32 map label (−1 where not found).
        belief: ``(N,)`` float32 mass of that label (0 where not found).
        ignorance: ``(N,)`` float32 (1 where not found).
        n_obs: ``(N,)`` int32 fused observations (0 where not found).
        conflict: ``(N,)`` float32 the voxel's mean conflict per fusion (0 where not found).
        keys: ``(U,)`` int64 the distinct packed voxel keys of the points (found or not), sorted.
        voxel: ``(N,)`` int64 each point's voxel, an index into ``keys``.
    """

    found: npt.NDArray[np.bool_]
    label: npt.NDArray[np.int32]
    belief: npt.NDArray[np.float32]
    ignorance: npt.NDArray[np.float32]
    n_obs: npt.NDArray[np.int32]
    conflict: npt.NDArray[np.float32]
    keys: npt.NDArray[np.int64]
    voxel: npt.NDArray[np.int64]


def render(voxel_map, points_world: npt.ArrayLike) -> MapRender:
    """The map's voxel under each of ``points_world (N, 3)`` (a frame's back-projected pixels,
    metres): label, belief, ignorance and observation count."""
    pts = np.asarray(points_world).reshape(-1, 3)
    n = len(pts)
    label = np.full(n, -1, np.int32)
    belief = np.zeros(n, np.float32)
    ignorance = np.ones(n, np.float32)
    n_obs = np.zeros(n, np.int32)
    conflict = np.zeros(n, np.float32)
    if n == 0:
        none = np.zeros(0, np.int64)
        return MapRender(np.zeros(0, bool), label, belief, ignorance, n_obs, conflict, none, none)
    from evmap.mapping.voxel_map import voxel_keys

    # neighbouring pixels share voxels: decode each voxel once
    keys, inverse = np.unique(voxel_keys(pts.astype(np.float64), voxel_map.voxel_size_m),
                              return_inverse=True)  # fmt: skip
    if len(voxel_map) == 0:
        return MapRender(
            np.zeros(n, bool), label, belief, ignorance, n_obs, conflict, keys, inverse
        )
    hit, view = voxel_map.query_summary(keys)
    at = np.full(len(keys), -1, np.int64)
    at[hit] = np.arange(int(hit.sum()))
    j = at[inverse]
    found = j >= 0
    jf = j[found]
    label[found] = view.labels[jf]
    belief[found] = view.belief[jf]
    ignorance[found] = np.where(np.isfinite(view.ignorance), view.ignorance, 0.0)[jf]
    n_obs[found] = view.n_obs[jf]
    conflict[found] = np.nan_to_num(view.conflict)[jf]
    return MapRender(found, label, belief, ignorance, n_obs, conflict, keys, inverse)


@dataclass
class Contradictions:
    """The sure voxels frames have contradicted, each with the frames in a row it has been
    (``count``) and the frames over which its discount is released (``span``, fixed when the
    run of contradictions starts: ``min(history, n_obs)``). Sorted by key; a voxel leaves when
    a frame agrees with it."""

    keys: npt.NDArray[np.int64] = field(default_factory=lambda: np.zeros(0, np.int64))
    count: npt.NDArray[np.int32] = field(default_factory=lambda: np.zeros(0, np.int32))
    span: npt.NDArray[np.int32] = field(default_factory=lambda: np.zeros(0, np.int32))

    def step(
        self,
        keys: npt.NDArray[np.int64],
        disagree: npt.NDArray[np.bool_],
        span: npt.NDArray[np.int64],
    ) -> npt.NDArray[np.float64]:
        """One frame's verdict on sure voxels ``keys (U,)`` (unique): ``disagree`` (else the
        frame agrees), ``span`` for runs that start now. Returns each voxel's strength before
        this frame, ``1 − min(1, count / span)`` (1 for a voxel not contradicted before)."""
        pos = np.minimum(np.searchsorted(self.keys, keys), max(len(self.keys) - 1, 0))
        hit = (self.keys[pos] == keys) if len(self.keys) else np.zeros(len(keys), bool)
        count = np.where(hit, self.count[pos] if len(self.keys) else 0, 0)
        spans = np.where(hit, self.span[pos] if len(self.keys) else 0, span)
        strength = 1.0 - np.minimum(1.0, count / np.maximum(spans, 1))
        self.count[pos[hit & disagree]] += 1
        keep = np.ones(len(self.keys), bool)
        keep[pos[hit & ~disagree]] = False
        new = ~hit & disagree
        k = np.concatenate([self.keys[keep], keys[new]])
        order = np.argsort(k, kind="stable")
        self.keys = k[order]
        self.count = np.concatenate([self.count[keep], np.ones(int(new.sum()), np.int32)])[order]
        self.span = np.concatenate([self.span[keep], span[new].astype(np.int32)])[order]
        return strength


@dataclass
class RecordingNormal:
    """What a recording's frames normally look like to the eyes: the ``quantile`` of the
    appearance distrust (``1 −`` mean α, in [0, 1]) of its last ``history`` frames, once
    ``warmup`` of them have been seen. The eyes of :class:`MapTrust` and the scale choice of
    :class:`~evmap.perception.scale_choice.ScaleChoice` judge a frame against it."""

    quantile: float = 0.25
    history: int = 20
    warmup: int = 3
    _past: deque = field(default_factory=deque, repr=False)

    def excess(self, distrust: float) -> float | None:
        """How far ``distrust`` lies above the reference of the frames before it (may be
        negative; None while fewer than ``warmup`` frames were seen); then it joins them."""
        past = self._past
        ref = float(np.quantile(past, self.quantile)) if len(past) >= self.warmup else None
        _push(past, float(distrust), self.history)
        return None if ref is None else float(distrust) - ref


@dataclass
class MapTrust:
    """The state and settings of map-aware trust (see the module docstring).

    Args:
        min_obs: observations a voxel needs before its label counts.
        floor_cell: the lowest trust a row gets for contradicting its voxels in a disagreeing
            cell, at the start of a run of contradictions (released over ``min(history,
            n_obs)`` frames: :class:`Contradictions`).
        floor_frame: the lowest frame factor (a frame that contradicts the map far more than the
            recording's recent frames do).
        gain_cell, gain_frame: how fast trust falls with a cell's / the frame's disagreement.
        tolerance_cell, tolerance_frame: disagreement above ``D_ref`` that costs nothing yet (a
            clean frame's rate wanders by a few hundredths as new views come in; a block's rate,
            from a few dozen samples, by more).
        history: frames whose median disagreement is the reference ``D_ref``; also the
            longest release of a contradicted voxel.
        samples: pixels rendered per frame (an even stride over the back-projected ones).
        block: pixel block of the trust cells (enough samples each for a disagreement rate).
        min_confident: confident samples a frame needs for its frame factor.
        warmup: frames of reference needed before anything is discounted.
        eyes_margin: the frame factor also asks the eyes: a frame whose appearance distrust
            (``1 −`` its mean appearance α, given to :meth:`discount`) exceeds the
            ``eyes_quantile`` of the recording's last ``history`` frames' by more than this is
            weighted by ``1 − (1 − floor_frame)·min(1, eyes_gain · excess)``. ``None``: not
            asked.
        eyes_gain: how fast that weight falls with the excess distrust.
        eyes_quantile: the quantile of the last ``history`` frames' distrust the eyes compare
            with. A low one (0.25) keeps a burst out of its own reference until it fills three
            quarters of the window (0.5, the median: half).
        eyes_warmup: frames of distrust the eyes need before they judge; a clean frame's
            distrust wanders little, so 3 let a burst that starts early be seen.
    """

    min_obs: int = 3
    floor_cell: float = 0.25
    floor_frame: float = 0.25
    gain_cell: float = 1.0
    gain_frame: float = 2.0
    tolerance_cell: float = 0.2
    tolerance_frame: float = 0.1
    history: int = 20
    samples: int = 8_000
    block: int = 32
    min_confident: int = 200
    warmup: int = 5
    eyes_margin: float | None = None
    eyes_gain: float = 10.0
    eyes_quantile: float = 0.25
    eyes_warmup: int = 3
    _past: deque = field(default_factory=deque, repr=False)
    _eyes: RecordingNormal = field(init=False, repr=False)
    _contradictions: Contradictions = field(default_factory=Contradictions, repr=False)
    last: dict = field(default_factory=dict, repr=False)
    """The last frame's figures: disagreement, reference, frame factor (the map's), eyes factor,
    mean map trust."""
    row_alpha: np.ndarray | None = field(default=None, repr=False)
    """The last frame's map trust per row of its BPA table ``(C,)``."""

    def __post_init__(self) -> None:
        self._eyes = RecordingNormal(self.eyes_quantile, self.history, self.eyes_warmup)

    def reference(self) -> float | None:
        """``D_ref``: the median disagreement of the last ``history`` frames (None before any)."""
        return float(np.median(self._past)) if self._past else None

    def discount(
        self,
        voxel_map,
        points_world: npt.NDArray,
        table: npt.NDArray[np.float32],
        rows: npt.NDArray[np.int64],
        trust_cells: npt.NDArray[np.int64],
        n_cells: int,
        distrust: float | None = None,
    ) -> npt.NDArray[np.float32]:
        """The BPA table ``(C, K+1)`` discounted by map trust before ``points_world (N, 3)`` are
        fused; point ``i`` takes row ``rows[i]``, which lies in trust cell ``trust_cells[r]``
        (``(C,)``, values in ``[0, n_cells)``). ``distrust``: the frame's appearance distrust in
        [0, 1], ``1 −`` its mean appearance α (read only with ``eyes_margin``). ``self.last``
        holds the frame's figures and ``self.row_alpha`` the map trust of every row. The table
        itself comes back where no row is discounted; otherwise a copy (rows no point takes are
        left as they were)."""
        n = len(points_world)
        step = max(1, n // self.samples)
        pick = np.arange(0, n, step)
        seen = render(voxel_map, points_world[pick])
        frame_label = rows_argmax(table, rows[pick], table.shape[1] - 1)
        sure = seen.found & (seen.n_obs >= self.min_obs)
        conf = np.where(sure, self._sureness(seen), 0.0)
        d = conf * (frame_label != seen.label)
        cell = trust_cells[rows[pick]]
        counts = np.bincount(cell, minlength=n_cells)
        d_cell = np.bincount(cell, weights=d, minlength=n_cells) / np.maximum(counts, 1)
        ref = self.reference() if len(self._past) >= self.warmup else None
        gate = np.zeros(n_cells)  # how far each cell's disagreement exceeds the reference
        factor = 1.0
        if ref is not None:  # the disagreement clean frames show anyway costs nothing
            gate = np.minimum(1.0, self.gain_cell * _excess(d_cell, ref + self.tolerance_cell))
        total = float(conf.sum())
        if int(sure.sum()) >= self.min_confident and total > 0:
            D = float(d.sum()) / total
            if ref is not None:
                excess = float(_excess(np.asarray(D), ref + self.tolerance_frame))
                factor = self._frame_weight(self.gain_frame * excess)
            _push(self._past, D, self.history)
        else:
            D = float("nan")
        eyes = self._eyes_factor(distrust)
        frame = factor * eyes  # the weight of every row before its cell's verdict
        a_rows = np.full(len(table), frame, np.float32)  # (C,)
        if gate.any():  # a cell that disagrees more than clean frames do: ask each row
            row_gate = gate[trust_cells]
            asked = np.flatnonzero(row_gate > 0)  # a row no sure voxel judges takes its cell's rate
            cut = np.float32(1.0 - self.floor_cell)
            a_rows[asked] *= 1.0 - cut * row_gate[asked]
            judged, share = self._row_disagreement(voxel_map, points_world, table, rows, row_gate)
            a_rows[judged] = frame * (1.0 - cut * row_gate[judged] * share)
        self.row_alpha = a_rows
        out = np.asarray(table, np.float32)  # most rows of a clean frame keep their BPA
        low = a_rows < 1.0
        if low.any():
            taken = np.zeros(len(table), bool)
            taken[rows] = True  # rows no point takes (pixels without depth) are not fused
            low = np.flatnonzero(low & taken)
            out = temper_rows(out, low, a_rows[low])
        self.last = {"disagreement": D, "reference": ref, "frame_factor": factor,
                     "mean_alpha_map": float(a_rows[rows[pick]].mean()) if n else 1.0,
                     "confident_samples": int(sure.sum()), "eyes_factor": eyes}  # fmt: skip
        return out

    def _eyes_factor(self, distrust: float | None) -> float:
        """The frame's weight from its appearance ``distrust`` against the ``eyes_quantile`` of
        the last ``history`` frames' (after ``eyes_warmup`` of them; 1 without ``eyes_margin``).
        Every frame's distrust joins that history: the reference follows the recording, as
        ``D_ref`` does."""
        if self.eyes_margin is None or distrust is None:
            return 1.0
        above = self._eyes.excess(distrust)
        if above is None:
            return 1.0
        return self._frame_weight(self.eyes_gain * max(0.0, above - self.eyes_margin))

    def _frame_weight(self, x: float) -> float:
        """A frame's weight for a scaled excess ``x ≥ 0`` (the map's or the eyes'):
        ``1 − (1 − floor_frame)·min(1, x)``."""
        return 1.0 - (1.0 - self.floor_frame) * min(1.0, x)

    @staticmethod
    def _sureness(seen: MapRender) -> npt.NDArray:
        """How much a voxel's label counts: its belief times ``1 − its mean conflict`` (a voxel
        that clean views disagree on is no judge of a frame)."""
        return seen.belief * (1.0 - seen.conflict)

    def _row_disagreement(
        self, voxel_map, points_world, table, rows, row_gate
    ) -> tuple[npt.NDArray[np.int64], npt.NDArray]:
        """``(rows (J,), share (J,))``: the rows of disagreeing cells (``row_gate > 0``) with a
        point in a sure voxel, and for each the sureness-weighted share of its points whose sure
        voxel carries another label than the row's, each counted with its voxel's release
        strength (the caller gives the other rows of those cells their cell's rate, and weighs
        each row by its gate). Updates the record of contradicted voxels."""
        take = np.flatnonzero(row_gate[rows] > 0)
        # rows of many points (a network's cells) need only a few of them: every 4th; where a
        # row is a pixel, every 4th is rendered and the 3 after it take its voxel (neighbouring
        # pixels lie millimetres apart, voxels are centimetres)
        every = 4 if len(rows) < 16 * len(table) else 1
        if every == 1:
            take = take[::4]
        led = render(voxel_map, points_world[take[::every]])
        lead = np.arange(len(take)) // every  # each point's rendered point
        sure_led = led.found & (led.n_obs >= self.min_obs)
        sure = sure_led[lead]
        conf = np.where(sure_led, self._sureness(led), 0.0)[lead]
        voxel = led.voxel[lead]
        r = rows[take]
        other = sure & (rows_argmax(table, r, table.shape[1] - 1) != led.label[lead])
        # a voxel contradicted frame after frame is released over min(history, n_obs) frames
        u = len(led.keys)
        points = np.bincount(voxel[sure], minlength=u)
        judged = points > 0
        n_obs = np.zeros(u, np.int64)
        n_obs[led.voxel[sure_led]] = led.n_obs[sure_led]
        disagree = np.bincount(voxel[sure], weights=other[sure], minlength=u) > 0.5 * points
        strength = np.zeros(u)
        strength[judged] = self._contradictions.step(
            led.keys[judged], disagree[judged], np.minimum(self.history, n_obs[judged])
        )
        d = conf * other * strength[voxel]
        if len(r) < 2 or (r[1:] > r[:-1]).all():  # a point per row (pixels): no sums needed
            judged = conf > 0
            return r[judged], d[judged] / conf[judged]
        conf_row = np.bincount(r, weights=conf, minlength=len(table))
        judged = np.flatnonzero(conf_row > 0)
        return judged, np.bincount(r, weights=d, minlength=len(table))[judged] / conf_row[judged]


def _push(window: deque, value: float, size: int) -> None:
    """Append ``value`` to ``window``, keeping its last ``size`` values."""
    window.append(value)
    while len(window) > size:
        window.popleft()


def _excess(d: npt.NDArray, base: float) -> npt.NDArray:
    """How far disagreement rates ``d`` exceed ``base``, scaled to [0, 1] (0 when ``base ≥ 1``)."""
    if base >= 1.0:
        return np.zeros_like(d, dtype=np.float64)
    return np.maximum(0.0, d - base) / (1.0 - base)


def temper(bpa: npt.NDArray, alpha: npt.NDArray) -> npt.NDArray[np.float32]:
    """BPAs ``(C, K+1)`` (singletons and Θ) weighted by ``alpha (C,)`` in Dempster's additive
    form: the commonalities raised to ``α`` (``q'(c) ∝ (m_c + m_Θ)^α``, ``q'(Θ) ∝ m_Θ^α``), so
    that fusing ``m'`` adds ``α`` times what fusing ``m`` adds to the map's log-plausibilities —
    ``α = 0.5`` makes a frame count half. ``α = 1`` is ``m``; ``α = 0`` the vacuous BPA."""
    m = np.asarray(bpa, np.float32)
    a = np.asarray(alpha, np.float32)
    q_theta = np.power(m[:, -1], a)
    out = np.empty_like(m)
    single = out[:, :-1]
    np.add(m[:, :-1], m[:, -1:], out=single)
    np.power(single, a[:, None], out=single)
    single -= q_theta[:, None]
    out[:, -1] = q_theta
    np.maximum(out, 0.0, out=out)
    out /= out.sum(1, keepdims=True)
    return out


def temper_rows(
    table: npt.NDArray, rows: npt.NDArray[np.int64], alpha: npt.NDArray
) -> npt.NDArray[np.float32]:
    """A float32 copy of the BPA table ``(C, K+1)`` whose rows ``rows (R,)`` (distinct) are
    weighted by ``alpha (R,)`` as :func:`temper` does, without gathering them (compiled where
    numba is there; equal to :func:`temper` to float32 rounding of the powers)."""
    out = np.array(table, np.float32, order="C")  # a copy
    if kernels.HAVE_NUMBA:
        kernels.temper_rows(out, rows, alpha)
    else:
        out[rows] = temper(out[rows], alpha)
    return out


@lru_cache(maxsize=8)
def block_cells(
    image_shape: tuple[int, int], block: int, grid: tuple[int, int] | None = None
) -> tuple[npt.NDArray[np.int64], int]:
    """The ``block``×``block`` pixel block of every row of a BPA table and the block count: the
    rows are the image's pixels (``grid`` None: ``(H·W,)``), or the cells of a coarser ``grid
    (h, w)`` spanning the image (``(h·w,)``; each cell in the block of its centre). Cached: the
    same few shapes come back every frame; the arrays returned are shared, not to be written."""
    h, w = image_shape
    bw = (w + block - 1) // block
    bh = (h + block - 1) // block
    if grid is None:
        v, u = np.divmod(np.arange(h * w), w)
    else:
        from .perceiver import center_sample

        rows, cols = center_sample(image_shape, grid)  # each cell's centre pixel
        v, u = np.repeat(rows, grid[1]), np.tile(cols, grid[0])
    out = (v // block) * bw + (u // block)
    out.flags.writeable = False
    return out, bh * bw
