"""Compiled (numba) per-frame grouping for ``VoxelMap.integrate``, with a numpy fallback.

The hot path of fusion is per point: find the point's voxel and add its BPA to that voxel's
frame-local sum. ``FrameGrouper.group`` does it in one pass over the points (two halves of the
frame on two threads), chunk by chunk so that the working set stays in cache:

1. the chunk's voxel keys in a branch-free loop that vectorises, with the check that every point
   is finite and inside the key range;
2. per point, the frame-local group id from an open-addressing hash table (no sort; a one-entry
   cache skips the lookup for runs of neighbouring pixels in the same voxel), and the BPA row added
   into that group's sum while its row sum is checked (colour and α, when tracked, ride along);
3. a vectorised scan of the chunk for negative masses (rows are re-read one by one only when a
   check failed, to name the first bad row).

The second half's groups are then added into the first's, and the groups are sorted by key. The
table and sums are sized from the previous frame and grown (the frame redone) when a frame has
more voxels. Nothing of the map is touched before all checks pass. Everything per voxel (means,
the encoding's per-element work, the sorted global index, the scatter into the map) is compiled
too and runs on the few thousand groups only; numpy keeps the logarithms, which it vectorises.
Results equal the numpy fallback (a stable sort) up to float32 summation order.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

try:  # numba is a dependency; the fallback keeps evmap usable where it cannot be installed
    import numba as nb

    HAVE_NUMBA = True
except ImportError:  # pragma: no cover - exercised only without numba
    HAVE_NUMBA = False

KEY_BITS = 21
KEY_OFFSET = 1 << (KEY_BITS - 1)
_EMPTY = np.int64(-1)  # valid keys are >= 0 (coordinates are offset)
MASS_TOL = 1e-4  # masses may exceed [0, 1] by this much (float rounding)
# reassociation lets the row sums vectorise; no nnan/ninf: the NaN tests must stay exact
_FAST = {"nsz", "arcp", "contract", "reassoc"}
_CHUNK = 2048  # points per chunk of the accumulation pass (keys buffer and rows stay in cache)
SUM_TOL = 1e-3  # rows may miss a total of 1 by this much

if HAVE_NUMBA:

    @nb.njit(cache=True, nogil=True, inline="always")
    def _slot(key, shift, mask):  # pragma: no cover
        """Multiplicative (Fibonacci) hash of a key into the table."""
        return np.int64((np.uint64(key) * np.uint64(0x9E3779B97F4A7C15)) >> np.uint64(shift)) & mask

    @nb.njit(cache=True, nogil=True, inline="always")
    def _find_or_insert(table_keys, table_ids, key, shift, mask, new_id):  # pragma: no cover
        """The id stored for ``key``, inserting ``new_id`` when absent; returns ``(id, inserted)``."""
        h = _slot(key, shift, mask)
        while True:
            k = table_keys[h]
            if k == key:
                return table_ids[h], False
            if k == -1:
                table_keys[h] = key
                table_ids[h] = new_id
                return new_id, True
            h = (h + 1) & mask

    @nb.njit(cache=True, nogil=True, fastmath=_FAST)
    def _point_keys(points, voxel_size, c0, c1, buf):  # pragma: no cover
        """Keys of points ``c0:c1`` into ``buf``; the first point not finite or out of range, or −1.

        Branch-free (``&``, not ``and``) so that the loop vectorises.
        """
        lim = np.float64(KEY_OFFSET)
        n_out = 0
        for i in range(c0, c1):
            fx = np.floor(np.float64(points[i, 0]) / voxel_size) + lim
            fy = np.floor(np.float64(points[i, 1]) / voxel_size) + lim
            fz = np.floor(np.float64(points[i, 2]) / voxel_size) + lim
            # NaN fails every comparison, so it is caught here too (told apart by the caller)
            ok = (
                (fx >= 0) & (fx < 2 * lim) & (fy >= 0) & (fy < 2 * lim) & (fz >= 0) & (fz < 2 * lim)
            )
            n_out += not ok
            buf[i - c0] = (np.int64(fx) << 42) | (np.int64(fy) << 21) | np.int64(fz)
        if n_out:
            for i in range(c0, c1):
                fx = np.floor(np.float64(points[i, 0]) / voxel_size) + lim
                fy = np.floor(np.float64(points[i, 1]) / voxel_size) + lim
                fz = np.floor(np.float64(points[i, 2]) / voxel_size) + lim
                if not (
                    (fx >= 0)
                    & (fx < 2 * lim)
                    & (fy >= 0)
                    & (fy < 2 * lim)
                    & (fz >= 0)
                    & (fz < 2 * lim)
                ):
                    return i
        return -1

    @nb.njit(cache=True, nogil=True, fastmath=_FAST)
    def _first_bad_row(values, c0, c1):  # pragma: no cover
        """The first row of ``c0:c1`` that is not a BPA (a mass below −tol, or a sum off 1), or −1."""
        d = values.shape[1]
        for i in range(c0, c1):
            s = np.float32(0.0)
            neg = False
            for j in range(d):
                s += values[i, j]
                neg |= values[i, j] < np.float32(-MASS_TOL)
            if neg or not (abs(s - np.float32(1.0)) <= np.float32(SUM_TOL)):
                return i
        return -1

    @nb.njit(cache=True, nogil=True, fastmath=_FAST)
    def _accumulate(
        points, voxel_size, values, extra1, extra2, lo_i, hi_i, table_keys, table_ids, shift,
        acc, cnt, uniq, check, err,
    ):  # pragma: no cover  # fmt: skip
        """One pass over points ``lo_i:hi_i``, in chunks that stay in cache: voxel keys, the
        frame-local group id, and the per-group sum of that point's ``values`` row (validated as a
        BPA when ``check``: masses ``>= −tol`` and summing to 1 within tol; NaN/inf fail the sum),
        followed in ``acc`` by the sums of the rows of ``extra1`` and ``extra2`` (``(N, w)`` of any
        numeric type, or ``(0, 0)`` when absent) as float32.

        Groups are numbered in first-seen order, at most ``len(acc)`` of them; ``err`` gets
        ``(2, i)`` for a point not finite or out of range (and returns), ``(3, i)`` for the first
        invalid row, ``(4, i)`` when the group storage is full (the caller grows it and retries).
        """
        d = values.shape[1]
        w1 = extra1.shape[1] if extra1.shape[0] else 0
        w2 = extra2.shape[1] if extra2.shape[0] else 0
        width = d + w1 + w2
        mask = table_keys.shape[0] - 1
        limit = acc.shape[0]
        sum_tol = np.float32(SUM_TOL)
        n_groups = 0
        last_key = np.int64(-1)
        g = 0
        first_bad = -1
        buf = np.empty(_CHUNK, np.int64)
        for c0 in range(lo_i, hi_i, _CHUNK):
            c1 = min(c0 + _CHUNK, hi_i)
            bad_point = _point_keys(points, voxel_size, c0, c1, buf)
            if bad_point >= 0:
                err[0], err[1] = 2, bad_point
                return n_groups
            n_bad = 0
            for i in range(c0, c1):
                key = buf[i - c0]
                if key != last_key:  # runs of neighbouring pixels share a voxel: skip the lookup
                    if n_groups == limit:
                        err[0], err[1] = 4, i
                        return n_groups
                    g, inserted = _find_or_insert(table_keys, table_ids, key, shift, mask, n_groups)
                    if inserted:
                        uniq[n_groups] = key
                        for j in range(width):
                            acc[n_groups, j] = 0.0
                        cnt[n_groups] = 0
                        n_groups += 1
                    last_key = key
                row = acc[g]
                s = np.float32(0.0)
                for j in range(d):
                    v = values[i, j]
                    row[j] += v
                    s += v
                for j in range(w1):
                    row[d + j] += np.float32(extra1[i, j])
                for j in range(w2):
                    row[d + w1 + j] += np.float32(extra2[i, j])
                cnt[g] += 1
                n_bad += not (abs(s - np.float32(1.0)) <= sum_tol)
            if check and first_bad < 0 and (n_bad or _has_negative(values, c0, c1)):
                first_bad = _first_bad_row(values, c0, c1)
        if first_bad >= 0:
            err[0], err[1] = 3, first_bad
        return n_groups

    @nb.njit(cache=True, nogil=True, fastmath=_FAST)
    def _has_negative(values, c0, c1):  # pragma: no cover
        flat = values[c0:c1].reshape(-1)
        neg = 0
        for t in range(flat.shape[0]):  # vectorises
            neg += flat[t] < np.float32(-MASS_TOL)
        return neg > 0

    @nb.njit(cache=True, nogil=True)
    def _clear(table_keys, uniq, n_groups, shift):  # pragma: no cover
        mask = table_keys.shape[0] - 1
        for g in range(n_groups):
            key = uniq[g]
            h = _slot(key, shift, mask)
            while table_keys[h] != key:
                h = (h + 1) & mask
            table_keys[h] = -1

    @nb.njit(cache=True, nogil=True)
    def _merge_half(
        table_keys, table_ids, shift, n_a, uniq_a, acc_a, cnt_a, n_b, uniq_b, acc_b, cnt_b
    ):  # pragma: no cover
        """Add the groups of a second half into the first half's table, sums and counts."""
        mask = table_keys.shape[0] - 1
        d = acc_a.shape[1]
        n = n_a
        for gb in range(n_b):
            key = uniq_b[gb]
            g, inserted = _find_or_insert(table_keys, table_ids, key, shift, mask, n)
            if inserted:
                uniq_a[n] = key
                for j in range(d):
                    acc_a[n, j] = acc_b[gb, j]
                cnt_a[n] = cnt_b[gb]
                n += 1
            else:
                for j in range(d):
                    acc_a[g, j] += acc_b[gb, j]
                cnt_a[g] += cnt_b[gb]
        return n

    @nb.njit(cache=True, nogil=True)
    def _gather_rows(acc, cnt, order, mean_cols, out, out_cnt):  # pragma: no cover
        """``out[t] = acc[order[t]]``, its first ``mean_cols`` columns divided by its count;
        counts likewise."""
        d = acc.shape[1]
        for t in range(order.shape[0]):
            g = order[t]
            c = cnt[g]
            out_cnt[t] = c
            scale = np.float32(1.0) / np.float32(c)
            for j in range(mean_cols):
                out[t, j] = acc[g, j] * scale
            for j in range(mean_cols, d):
                out[t, j] = acc[g, j]

    @nb.njit(cache=True, nogil=True, fastmath=_FAST)
    def _dempster_ratios(m, eps_u, out):  # pragma: no cover
        """``out[:, :K] = max(m_k, 0) / u`` and ``out[:, K] = Σ_k out[:, k]`` (``u`` clamped at
        ``eps_u``): ``log1p`` of them is the additive encoding, ``a_k`` and ``−log u'`` where
        ``u' = u / (u + Σ max(m_k, 0))`` is the renormalised ignorance."""
        k = m.shape[1] - 1
        for i in range(m.shape[0]):
            inv_u = np.float32(1.0) / max(m[i, k], eps_u)
            total = np.float32(0.0)
            for j in range(k):
                v = max(m[i, j], np.float32(0.0)) * inv_u
                total += v
                out[i, j] = v
            out[i, k] = total

    @nb.njit(cache=True, nogil=True)
    def _sorted_lookup(sorted_keys, size, keys, pos, found):  # pragma: no cover
        """Positions of the *sorted* ``keys`` in ``sorted_keys[:size]`` (galloping merge walk)."""
        lo = 0
        n_new = 0
        for t in range(keys.shape[0]):
            key = keys[t]
            step = 1
            hi = lo
            while hi < size and sorted_keys[hi] < key:  # gallop, then bisect [lo, hi]
                lo = hi + 1
                hi = lo + step
                step *= 2
            hi = min(hi, size)
            while lo < hi:
                mid = (lo + hi) >> 1
                if sorted_keys[mid] < key:
                    lo = mid + 1
                else:
                    hi = mid
            pos[t] = lo
            found[t] = lo < size and sorted_keys[lo] == key
            n_new += not found[t]
        return n_new

    @nb.njit(cache=True, nogil=True)
    def _sorted_insert(
        sorted_keys, sorted_slots, size, keys, pos, found, slots, first_slot, out_keys, out_slots
    ):  # pragma: no cover
        """Merge the new ones of the sorted ``keys`` into the index (one pass), giving them slots
        ``first_slot, first_slot + 1, …``; fills ``slots`` for every key."""
        src = 0
        dst = 0
        nxt = first_slot
        for t in range(keys.shape[0]):
            if found[t]:
                slots[t] = sorted_slots[pos[t]]
                continue
            p = pos[t]
            while src < p:
                out_keys[dst] = sorted_keys[src]
                out_slots[dst] = sorted_slots[src]
                src += 1
                dst += 1
            out_keys[dst] = keys[t]
            out_slots[dst] = nxt
            slots[t] = nxt
            nxt += 1
            dst += 1
        while src < size:
            out_keys[dst] = sorted_keys[src]
            out_slots[dst] = sorted_slots[src]
            src += 1
            dst += 1

    @nb.njit(cache=True, nogil=True)
    def _scatter_add(state, n_obs, slots, inc, obs):  # pragma: no cover
        """``state[slots] += inc``, ``n_obs[slots] += obs`` (slots are distinct)."""
        d = state.shape[1]
        for t in range(slots.shape[0]):
            s = slots[t]
            for j in range(d):
                state[s, j] += inc[t, j]
            n_obs[s] += obs[t]


def _raise(
    code: int, index: int, what: str, voxel_size_m: float, rows: npt.NDArray | None = None
) -> None:
    if (
        code == 3 and rows is not None
    ):  # the kernel flags a bad row; say exactly what is wrong with it
        r = rows[index].astype(np.float64)
        code = (
            1
            if not np.isfinite(r).all()
            else (2 if (r < -MASS_TOL).any() or (r > 1 + MASS_TOL).any() else 3)
        )
    if code == 1:
        raise ValueError(f"{what} {index} contains NaN or inf")
    if code == 2 and what == "point":
        raise ValueError(
            f"point {index} lies outside the voxel key range ±{KEY_OFFSET * voxel_size_m:.0f} m per axis"
        )
    if code == 2:
        raise ValueError(f"bpa row {index}: masses must lie in [0, 1]")
    raise ValueError(f"bpa row {index}: masses must sum to 1")


class _Half:
    """Scratch of one thread: a frame-local hash table and per-group sums, grown on demand."""

    def __init__(self) -> None:
        self.keys = np.zeros(0, np.int64)
        self.ids = np.zeros(0, np.int32)
        self.shift = 64
        self.width = -1
        self.acc = np.zeros((0, 0), np.float32)
        self.cnt = np.zeros(0, np.int64)
        self.uniq = np.zeros(0, np.int64)
        self.err = np.full(2, -1, np.int64)

    def reserve(self, n_groups: int, width: int) -> None:
        """Room for ``n_groups`` groups of ``width`` values (table at most half full)."""
        if n_groups <= len(self.acc) and width == self.width:
            return
        n_groups = 1 << max(10, int(np.ceil(np.log2(max(n_groups, 2)))))
        cap = 2 * n_groups
        self.keys = np.full(cap, _EMPTY, np.int64)
        self.ids = np.zeros(cap, np.int32)
        self.shift = 64 - int(np.log2(cap))
        self.acc = np.empty((n_groups, width), np.float32)
        self.cnt = np.empty(n_groups, np.int64)
        self.uniq = np.empty(n_groups, np.int64)
        self.width = width

    def run(self, points, voxel_size_m, values, extra1, extra2, lo, hi, check) -> int:
        self.err[:] = -1
        return _accumulate(points, voxel_size_m, values, extra1, extra2, lo, hi, self.keys, self.ids,
                           self.shift, self.acc, self.cnt, self.uniq, check, self.err)  # fmt: skip


class FrameGrouper:
    """Groups one frame's points by voxel and sums per-point rows per voxel (reusable scratch).

    Large frames are split in two halves accumulated on two threads (the kernels release the GIL;
    a plain worker thread that sleeps when idle, so it does not spin against torch's OpenMP
    pool), then the second half's groups are added into the first's.
    """

    SPLIT = 100_000  # points from which the frame is split over two threads

    def __init__(self) -> None:
        self._halves = (_Half(), _Half())
        self._expected = 4096  # groups per half expected, from the last frame
        self._executor = None

    def _pool(self):
        if self._executor is None:
            from concurrent.futures import ThreadPoolExecutor

            self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="evmap-group")
        return self._executor

    def group(
        self,
        points: npt.NDArray,
        voxel_size_m: float,
        blocks: list[npt.NDArray],
        check_first: bool = True,
        mean_first: bool = False,
    ) -> tuple[npt.NDArray[np.int64], list[npt.NDArray], npt.NDArray[np.int64]]:
        """Group ``points (N, 3)`` by voxel and sum each ``(N, D)`` block per voxel.

        All blocks are summed in the same pass (up to two besides the first, e.g. colours and α;
        accumulated in float32, exact for integer sums below 2²⁴).
        ``check_first``: validate ``blocks[0]`` as BPA rows (finite, in ``[0, 1]``, summing to 1).
        ``mean_first``: return the per-voxel mean of ``blocks[0]`` instead of its sum.

        Returns:
            ``(keys (U,), sums [(U, D) per block: float32 for the first, float64 for the
            others], counts (U,))``, in key order.

        Raises:
            ValueError: a point is NaN/inf or outside the key range, or a BPA row is invalid.
        """
        if not HAVE_NUMBA:
            keys, sums, counts = _group_numpy(points, voxel_size_m, blocks, check_first)
            first = sums[0] / counts[:, None] if mean_first else sums[0]
            return keys, [first.astype(np.float32), *sums[1:]], counts
        n = len(points)
        pts = points if points.dtype in (np.float32, np.float64) else points.astype(np.float64)
        first = np.ascontiguousarray(blocks[0], dtype=np.float32)
        if len(blocks) > 3:
            raise ValueError("at most two blocks besides the first")
        extras = [np.ascontiguousarray(b).reshape(n, -1) for b in blocks[1:]]
        widths = [e.shape[1] for e in extras]
        extras += [np.zeros((0, 0), np.float32)] * (2 - len(extras))
        width = first.shape[1] + sum(widths)
        two = n >= self.SPLIT
        cuts = [(0, n // 2), (n // 2, n)] if two else [(0, n)]
        vs = float(voxel_size_m)
        while True:
            a, b = self._halves
            per_half = min(max(self._expected * 2, 1024), max(hi - lo for lo, hi in cuts))
            a.reserve(2 * per_half if two else per_half, width)  # a also takes b's groups
            if two:
                b.reserve(per_half, width)
                fut = self._pool().submit(b.run, pts, vs, first, *extras, *cuts[1], check_first)
            n_a = a.run(pts, vs, first, *extras, *cuts[0], check_first)
            n_b = fut.result() if two else 0
            if two:
                _clear(b.keys, b.uniq, n_b, b.shift)
            errs = [h.err for h in (self._halves if two else self._halves[:1])]
            bad = [e for e in errs if e[0] >= 0]
            if bad:
                _clear(a.keys, a.uniq, n_a, a.shift)
            if any(e[0] == 4 for e in errs):  # more voxels than expected: grow and redo the frame
                self._expected = max(hi - lo for lo, hi in cuts)
                continue
            break
        if bad:  # the first failing check of the earliest half
            code, idx = int(bad[0][0]), int(bad[0][1])
            if code == 3:
                _raise(3, idx, "bpa row", vs, first)
            _raise(
                1 if not np.isfinite(np.asarray(pts[idx], np.float64)).all() else 2,
                idx,
                "point",
                vs,
            )
        n_groups = n_a
        if two:
            n_groups = _merge_half(a.keys, a.ids, a.shift, n_a, a.uniq, a.acc, a.cnt,
                                   n_b, b.uniq, b.acc, b.cnt)  # fmt: skip
        _clear(a.keys, a.uniq, n_groups, a.shift)
        self._expected = max(n_a, n_b, 1024)
        order = np.argsort(a.uniq[:n_groups])
        out = np.empty((n_groups, width), np.float32)
        counts = np.empty(n_groups, np.int64)
        d = first.shape[1]
        _gather_rows(a.acc, a.cnt, order, d if mean_first else 0, out, counts)
        sums, col = [out[:, :d]], d
        for w in widths:
            sums.append(out[:, col : col + w].astype(np.float64))
            col += w
        return a.uniq[order], sums, counts


def dempster_encode(m: npt.NDArray[np.float32]) -> npt.NDArray[np.float32]:
    """``fusion.encode("dempster", m)`` for ``m (G, K+1)`` float32, with the per-element work
    compiled and only the logarithms left to numpy's vectorised ufuncs."""
    if not HAVE_NUMBA:
        from .fusion import encode

        return encode("dempster", m)
    from .ds import EPS_U

    m = np.ascontiguousarray(m, dtype=np.float32)
    k = m.shape[1] - 1
    out = np.empty_like(m)
    _dempster_ratios(m, np.float32(EPS_U), out)
    np.log1p(out, out=out)  # one contiguous pass
    np.negative(out[:, k], out=out[:, k])
    return out


def check_bpa_rows(m: npt.NDArray) -> None:
    """Raise ``ValueError`` naming the first BPA row that is not finite, in ``[0, 1]`` and summing to 1."""
    s = m.sum(axis=1)
    for code, bad in ((1, ~np.isfinite(s)), (3, np.abs(s - 1) > SUM_TOL),
                      (2, ((m < -MASS_TOL) | (m > 1 + MASS_TOL)).any(axis=1))):  # fmt: skip
        if bad.any():
            _raise(code, int(np.flatnonzero(bad)[0]), "bpa row", 1.0)


def _group_numpy(points, voxel_size_m, blocks, check_first):
    """Fallback: the same checks, a stable sort by key, then ``reduceat``."""
    p = np.asarray(points, np.float64)
    finite = np.isfinite(p).all(axis=1)
    if not finite.all():
        _raise(1, int(np.flatnonzero(~finite)[0]), "point", voxel_size_m)
    ijk = np.floor(p / voxel_size_m)
    out_of = ((ijk < -KEY_OFFSET) | (ijk >= KEY_OFFSET)).any(axis=1)
    if out_of.any():
        _raise(2, int(np.flatnonzero(out_of)[0]), "point", voxel_size_m)
    if check_first and blocks:
        check_bpa_rows(blocks[0])
    u = ijk.astype(np.int64) + KEY_OFFSET
    keys = (u[:, 0] << 42) | (u[:, 1] << 21) | u[:, 2]
    order = np.argsort(keys, kind="stable")
    sk = keys[order]
    starts = (
        np.flatnonzero(np.concatenate([[True], sk[1:] != sk[:-1]]))
        if len(sk)
        else np.zeros(0, np.int64)
    )
    counts = np.diff(np.append(starts, len(sk))).astype(np.int64)
    sums = [np.add.reduceat(b[order].astype(np.float64), starts, axis=0) if len(sk) else np.zeros((0, b.shape[1]))
            for b in blocks]  # fmt: skip
    return sk[starts], sums, counts
