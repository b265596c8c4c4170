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

Memory safety. numba compiles without bounds checks, so every indexed write below states the
size that bounds its index and who guarantees it, next to the write (``# capacity:``). Where the
guarantee comes from a caller, the kernel enforces it itself with a cheap check — an early return
with a status, never a write — and :func:`_invariant` turns that status into a
:class:`KernelInvariantError` naming the invariant. The test suite runs these kernels with
``NUMBA_BOUNDSCHECK=1`` (CI does too, on a fresh cache) and fuzzes them against the numpy path on
large, skewed frames.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
from evmap.base.compiled import HAVE_NUMBA, njit  # njit is None without numba

KEY_BITS = 21
KEY_OFFSET = 1 << (KEY_BITS - 1)
_EMPTY = np.int64(-1)  # valid keys are >= 0 (coordinates are offset)
MASS_TOL = 1e-4  # masses may exceed [0, 1] by this much (float rounding)
# reassociation lets the row sums vectorise; no nnan/ninf: the NaN tests must stay exact
_FAST = {"nsz", "arcp", "contract", "reassoc"}
_NO_ROWS = np.zeros(0, np.int64)  # FrameGrouper.group without a row table
_CHUNK = 2048  # points per chunk of the accumulation pass (keys buffer and rows stay in cache)
SUM_TOL = 1e-3  # rows may miss a total of 1 by this much

if HAVE_NUMBA:

    @njit(nogil=True)
    def _all_below(idx, limit):  # pragma: no cover
        """Every ``idx[t]`` lies in ``[0, limit)`` (the check a kernel makes before its writes)."""
        for t in range(idx.shape[0]):
            if idx[t] < 0 or idx[t] >= limit:
                return False
        return True

    @njit(nogil=True, inline="always")
    def _slot(key, shift, mask):  # pragma: no cover
        """Multiplicative (Fibonacci) hash of a key into the table."""
        return np.int64((np.uint64(key) * np.uint64(0x9E3779B97F4A7C15)) >> np.uint64(shift)) & mask

    @njit(nogil=True, inline="always")
    def _find_or_insert(table_keys, table_ids, key, shift, mask, new_id):  # pragma: no cover
        """The id stored for ``key``, inserting ``new_id`` when absent; returns ``(id, inserted)``.

        capacity: ``h`` is masked into ``[0, len(table))`` (a power of two, ``mask = len − 1``);
        the probe ends because the table is never full: callers insert at most
        ``len(table) // 2`` keys (``_group_limit``), so an empty slot always exists.
        """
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

    @njit(nogil=True, fastmath=_FAST)
    def _point_keys(points, voxel_size, c0, c1, buf):  # pragma: no cover
        """Keys of points ``c0:c1`` into ``buf``; the first point not finite or out of range, or −1.

        Branch-free (``&``, not ``and``) so that the loop vectorises.
        capacity: writes ``buf[0 : c1 − c0]`` and reads ``points[c0:c1]``; the only caller,
        :func:`_accumulate`, passes chunks of at most ``len(buf) = _CHUNK`` points with
        ``c1 ≤ len(points)`` (checked there).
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

    @njit(nogil=True, fastmath=_FAST)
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

    @njit(nogil=True)  # no fastmath: reassociation folds isfinite's ``s - s == 0`` to true
    def _bad_bpa_rows(values, first):  # pragma: no cover
        """One pass over ``values (N, D)``: in ``first`` (3 entries, −1 when none), the first row
        whose sum is not finite, the first whose sum misses 1 by more than ``SUM_TOL``, and the
        first with a mass outside ``[−MASS_TOL, 1 + MASS_TOL]`` (the checks of
        :func:`check_bpa_rows`). capacity: ``first`` has 3 entries, checked below."""
        if first.shape[0] < 3:
            return
        first[0], first[1], first[2] = -1, -1, -1
        d = values.shape[1]
        for i in range(values.shape[0]):
            s = 0.0
            out = False
            for j in range(d):
                v = values[i, j]
                s += v
                out |= (v < -MASS_TOL) | (v > 1.0 + MASS_TOL)
            if not np.isfinite(s):
                if first[0] < 0:
                    first[0] = i
            elif not (abs(s - 1.0) <= SUM_TOL) and first[1] < 0:
                first[1] = i
            if out and first[2] < 0:
                first[2] = i

    @njit(nogil=True, inline="always")
    def _group_limit(limit, table_keys, acc, cnt, uniq):  # pragma: no cover
        """How many groups may be stored: ``limit``, but never more than the rows of ``acc``,
        ``cnt`` and ``uniq``, nor half the hash table (so that a probe always meets an empty slot)."""
        return max(
            0, min(limit, acc.shape[0], cnt.shape[0], uniq.shape[0], table_keys.shape[0] // 2)
        )

    @njit(nogil=True, fastmath=_FAST)
    def _accumulate(
        points, voxel_size, values, rows, extra1, extra2, lo_i, hi_i, table_keys, table_ids, shift,
        acc, cnt, uniq, limit, check, err,
    ):  # pragma: no cover  # fmt: skip
        """One pass over points ``lo_i:hi_i``, in chunks that stay in cache: voxel keys, the
        frame-local group id, and the per-group sum of that point's ``values`` row — row
        ``rows[i]`` of the table ``values`` when ``rows`` is not empty (then ``check`` validates
        the table rows the points take, each when its run of points is added; rows no point takes
        are never read), else row ``i`` — (validated as a
        BPA when ``check``: masses ``>= −tol`` and summing to 1 within tol; NaN/inf fail the sum),
        followed in ``acc`` by the sums of the rows of ``extra1`` and ``extra2`` (``(N, w)`` of any
        numeric type, or ``(0, 0)`` when absent) as float32.

        Groups are numbered in first-seen order, at most ``limit`` of them (the caller's share of
        the storage, see :meth:`FrameGrouper.group`); ``err`` gets ``(2, i)`` for a point not
        finite or out of range (and returns), ``(3, i)`` for the first invalid row (a table row
        with ``rows``: the first met, not the lowest), ``(4, i)`` when
        ``limit`` groups are stored and point ``i`` opens another (the caller grows the storage and
        retries), ``(5, 0)`` when the arrays disagree in size (nothing is written).

        capacity: ``acc[g]``, ``cnt[g]``, ``uniq[g]`` for ``g < n_groups ≤ limit``, clamped by
        :func:`_group_limit` to their rows and half the table; the row writes ``acc[g, j]`` for
        ``j < width``, checked against ``acc.shape[1]`` below; reads of ``points``, ``values``
        and the extras for ``i < hi_i``, checked against their rows below (with ``rows``: its
        length, and each ``rows[i]`` against the table's rows before it is read); ``err`` has 2
        entries.
        """
        d = values.shape[1]
        indirect = rows.shape[0] > 0
        n_values = values.shape[0]
        w1 = extra1.shape[1] if extra1.shape[0] else 0
        w2 = extra2.shape[1] if extra2.shape[0] else 0
        width = d + w1 + w2
        if (
            width > acc.shape[1] or lo_i < 0 or hi_i > points.shape[0]
            or (hi_i > rows.shape[0] if indirect else hi_i > values.shape[0])
            or (w1 and hi_i > extra1.shape[0]) or (w2 and hi_i > extra2.shape[0])
            or points.shape[1] < 3 or err.shape[0] < 2
        ):  # fmt: skip
            if err.shape[0] >= 2:
                err[0], err[1] = 5, 0
            return 0
        mask = table_keys.shape[0] - 1
        limit = _group_limit(limit, table_keys, acc, cnt, uniq)
        sum_tol = np.float32(SUM_TOL)
        n_groups = 0
        last_key = np.int64(-1)
        g = 0
        first_bad = -1
        buf = np.empty(_CHUNK, np.int64)
        # with rows: a run of points in one group taking one table row (neighbouring pixels of
        # one network cell) adds count × that row once; capacity: pend_g < n_groups, pend_src
        # checked against the table's rows when it was read
        pend_g, pend_src, pend_n = -1, -1, 0
        for c0 in range(lo_i, hi_i, _CHUNK):
            c1 = min(c0 + _CHUNK, hi_i)  # capacity: c1 − c0 ≤ _CHUNK = len(buf)
            bad_point = _point_keys(points, voxel_size, c0, c1, buf)
            if bad_point >= 0:
                err[0], err[1] = 2, bad_point
                return n_groups
            n_bad = 0
            for i in range(c0, c1):
                key = buf[i - c0]
                if key != last_key:  # runs of neighbouring pixels share a voxel: skip the lookup
                    if n_groups >= limit:  # capacity: a new group would be row ``limit``
                        err[0], err[1] = 4, i
                        return n_groups
                    g, inserted = _find_or_insert(table_keys, table_ids, key, shift, mask, n_groups)
                    if g >= n_groups and not inserted:  # capacity: a stale table entry (never
                        err[0], err[1] = 6, i  # cleared) would index past the stored groups
                        return n_groups
                    if inserted:  # capacity: g = n_groups < limit
                        uniq[n_groups] = key
                        for j in range(width):
                            acc[n_groups, j] = 0.0
                        cnt[n_groups] = 0
                        n_groups += 1
                    last_key = key
                row = acc[g]
                s = np.float32(1.0)
                if indirect:
                    src = rows[i]
                    if src < 0 or src >= n_values:  # capacity: a table row that is not there
                        err[0], err[1] = 5, i
                        return n_groups
                    if g == pend_g and src == pend_src:
                        pend_n += 1
                    else:
                        if pend_n:
                            _add_scaled(acc, pend_g, values, pend_src, pend_n, d)
                            if check and first_bad < 0 and not _row_ok(values, pend_src, d):
                                first_bad = pend_src
                        pend_g, pend_src, pend_n = g, src, 1
                else:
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
            if (
                check
                and not indirect
                and first_bad < 0
                and (n_bad or _has_negative(values, c0, c1))
            ):
                first_bad = _first_bad_row(values, c0, c1)
        if pend_n:
            _add_scaled(acc, pend_g, values, pend_src, pend_n, d)
            if check and first_bad < 0 and not _row_ok(values, pend_src, d):
                first_bad = pend_src
        if first_bad >= 0:
            err[0], err[1] = 3, first_bad
        return n_groups

    @njit(nogil=True, fastmath=_FAST, inline="always")
    def _add_scaled(acc, g, values, src, n, d):  # pragma: no cover
        """``acc[g, :d] += n · values[src, :d]`` (float32; exact for ``n = 1``).

        capacity: ``g`` and ``src`` are rows the caller stored or checked; ``d`` is at most
        ``acc.shape[1]`` and ``values.shape[1]`` (checked on entry to :func:`_accumulate`)."""
        f = np.float32(n)
        for j in range(d):
            acc[g, j] += f * values[src, j]

    @njit(nogil=True, fastmath=_FAST, inline="always")
    def _row_ok(values, src, d):  # pragma: no cover
        """Row ``src`` of a table is a BPA: no mass below −tol, a sum within tol of 1 (NaN and inf
        fail the sum; the criteria of :func:`_first_bad_row`). capacity: as :func:`_add_scaled`."""
        s = np.float32(0.0)
        neg = False
        for j in range(d):
            v = values[src, j]
            s += v
            neg |= v < np.float32(-MASS_TOL)
        return not neg and abs(s - np.float32(1.0)) <= np.float32(SUM_TOL)

    @njit(nogil=True, fastmath=_FAST)
    def _has_negative(values, c0, c1):  # pragma: no cover
        flat = values[c0:c1].reshape(-1)
        neg = 0
        for t in range(flat.shape[0]):  # vectorises
            neg += flat[t] < np.float32(-MASS_TOL)
        return neg > 0

    @njit(nogil=True)
    def _clear(table_keys, uniq, n_groups, shift):  # pragma: no cover
        """Empty the table slots of keys ``uniq[:n_groups]``; returns False if one was missing.

        capacity: ``h`` is masked into the table; a probe visits each slot at most once, so it
        ends even if a key is absent (an invariant broken upstream, reported, not looped on).
        """
        mask = table_keys.shape[0] - 1
        n_groups = min(n_groups, uniq.shape[0])
        ok = True
        for g in range(n_groups):
            key = uniq[g]
            h = _slot(key, shift, mask)
            probes = 0
            while table_keys[h] != key and probes <= mask:
                h = (h + 1) & mask
                probes += 1
            if table_keys[h] == key:
                table_keys[h] = -1
            else:
                ok = False
        return ok

    @njit(nogil=True)
    def _merge_half(
        table_keys, table_ids, shift, n_a, uniq_a, acc_a, cnt_a, n_b, uniq_b, acc_b, cnt_b
    ):  # pragma: no cover
        """Add the groups of a second half into the first half's table, sums and counts.

        Returns the number of merged groups, or −1 when they would not fit (nothing written past
        the storage; the caller raises).
        capacity: new groups go to row ``n < n_a + n_b``; :meth:`FrameGrouper.group` sizes the
        first half so that ``n_a + n_b ≤ _group_limit(...)`` (its own limit plus the second half's
        storage); checked per insertion here. Reads ``uniq_b``, ``acc_b``, ``cnt_b`` below
        ``n_b ≤`` their rows (checked), with equal widths (checked).
        """
        mask = table_keys.shape[0] - 1
        d = acc_a.shape[1]
        if (
            acc_b.shape[1] != d or n_b > acc_b.shape[0] or n_b > uniq_b.shape[0]
            or n_b > cnt_b.shape[0] or n_a < 0
        ):  # fmt: skip
            return -1
        cap = _group_limit(acc_a.shape[0], table_keys, acc_a, cnt_a, uniq_a)
        n = n_a
        for gb in range(n_b):
            key = uniq_b[gb]
            if n >= cap:  # capacity: no room for a new group (and the table must keep a hole)
                return -1
            g, inserted = _find_or_insert(table_keys, table_ids, key, shift, mask, n)
            if inserted:  # capacity: n < cap ≤ rows of uniq_a, acc_a, cnt_a
                uniq_a[n] = key
                for j in range(d):
                    acc_a[n, j] = acc_b[gb, j]
                cnt_a[n] = cnt_b[gb]
                n += 1
            elif g < n:  # capacity: ids in the table are groups already stored
                for j in range(d):
                    acc_a[g, j] += acc_b[gb, j]
                cnt_a[g] += cnt_b[gb]
            else:
                return -1
        return n

    @njit(nogil=True)
    def _gather_rows(acc, cnt, order, mean_cols, out, out_cnt):  # pragma: no cover
        """``out[t] = acc[order[t]]``, its first ``mean_cols`` columns divided by its count;
        counts likewise. Returns False (having written nothing) if the shapes disagree.

        capacity: writes ``out[t]``, ``out_cnt[t]`` for ``t < len(order)``, and reads ``acc[g]``,
        ``cnt[g]`` for ``g = order[t]``; checked up front: ``out`` and ``out_cnt`` have
        ``len(order)`` rows, ``out`` the width of ``acc``, and every ``order[t]`` indexes ``acc``
        and ``cnt``.
        """
        d = acc.shape[1]
        n = order.shape[0]
        if out.shape[0] != n or out_cnt.shape[0] != n or out.shape[1] != d or mean_cols > d:
            return False
        if not _all_below(order, min(acc.shape[0], cnt.shape[0])):
            return False
        for t in range(n):
            g = order[t]
            c = cnt[g]
            out_cnt[t] = c
            scale = np.float32(1.0) / np.float32(c)
            for j in range(mean_cols):
                out[t, j] = acc[g, j] * scale
            for j in range(mean_cols, d):
                out[t, j] = acc[g, j]
        return True

    @njit(nogil=True, fastmath=_FAST)
    def _dempster_ratios(m, eps_u, out):  # pragma: no cover
        """``out[:, :K] = max(m_k, 0) / u`` and ``out[:, K] = Σ_k out[:, k]`` (``u`` clamped at
        ``eps_u``): ``log1p`` of them is the additive encoding, ``a_k`` and ``−log u'`` where
        ``u' = u / (u + Σ max(m_k, 0))`` is the renormalised ignorance.

        capacity: ``out[i, j]`` for ``i < len(m)``, ``j ≤ K``: ``out`` has ``m``'s shape (its
        caller, :func:`dempster_encode`, makes it with ``empty_like``; checked here, returns False).
        """
        k = m.shape[1] - 1
        if out.shape[0] != m.shape[0] or out.shape[1] != m.shape[1] or k < 0:
            return False
        for i in range(m.shape[0]):
            inv_u = np.float32(1.0) / max(m[i, k], eps_u)
            total = np.float32(0.0)
            for j in range(k):
                v = max(m[i, j], np.float32(0.0)) * inv_u
                total += v
                out[i, j] = v
            out[i, k] = total
        return True

    @njit(nogil=True)
    def _sorted_lookup(sorted_keys, size, keys, pos, found):  # pragma: no cover
        """Positions of the *strictly increasing* ``keys`` in ``sorted_keys[:size]`` (galloping
        merge walk); returns how many are absent, or −1 (nothing usable written) when ``keys`` is
        not strictly increasing or the arrays disagree in size.

        capacity: reads ``sorted_keys[i]`` only for ``i < size ≤ len(sorted_keys)``; writes
        ``pos[t]``, ``found[t]`` for ``t < len(keys) ≤`` their lengths (both checked). Strict
        order makes ``pos`` non-decreasing and the count exact, which :func:`_sorted_insert`'s
        output size relies on.
        """
        if (
            size < 0
            or size > sorted_keys.shape[0]
            or pos.shape[0] < keys.shape[0]
            or found.shape[0] < keys.shape[0]
        ):
            return -1
        lo = 0
        n_new = 0
        for t in range(keys.shape[0]):
            key = keys[t]
            if t and key <= keys[t - 1]:
                return -1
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

    @njit(nogil=True)
    def _sorted_insert(
        sorted_keys, sorted_slots, size, keys, pos, found, slots, first_slot, out_keys, out_slots
    ):  # pragma: no cover
        """Merge the new ones of the sorted ``keys`` into the index (one pass), giving them slots
        ``first_slot, first_slot + 1, …``; fills ``slots`` for every key. Returns False when an
        invariant below fails (the output is then unusable; the map is not touched by it).

        capacity: ``out_keys``/``out_slots`` receive the ``size`` old entries plus one per absent
        key, so they need ``size + n_new`` rows, where ``n_new`` is the count of ``not found``
        (from :func:`_sorted_lookup`); each write checks ``dst`` against their length and each
        ``pos[t]`` against ``size``. ``slots[t]`` for ``t < len(keys) ≤ len(slots)`` (checked).
        """
        n_out = min(out_keys.shape[0], out_slots.shape[0])
        nk = keys.shape[0]
        if (
            size > sorted_keys.shape[0] or size > sorted_slots.shape[0] or slots.shape[0] < nk
            or pos.shape[0] < nk or found.shape[0] < nk
        ):  # fmt: skip
            return False
        src = 0
        dst = 0
        nxt = first_slot
        for t in range(nk):
            p = pos[t]
            if p < src or p > size:  # pos must be non-decreasing and inside the index
                return False
            if found[t]:
                if p >= size:
                    return False
                slots[t] = sorted_slots[p]
                continue
            while src < p:
                if dst >= n_out:
                    return False
                out_keys[dst] = sorted_keys[src]
                out_slots[dst] = sorted_slots[src]
                src += 1
                dst += 1
            if dst >= n_out:
                return False
            out_keys[dst] = keys[t]
            out_slots[dst] = nxt
            slots[t] = nxt
            nxt += 1
            dst += 1
        while src < size:
            if dst >= n_out:
                return False
            out_keys[dst] = sorted_keys[src]
            out_slots[dst] = sorted_slots[src]
            src += 1
            dst += 1
        return dst == n_out

    @njit(nogil=True)
    def _scatter_add(state, n_obs, slots, inc, obs):  # pragma: no cover
        """``state[slots] += inc``, ``n_obs[slots] += obs`` (slots are distinct). Returns False,
        having written nothing, when a slot or a shape is out of range.

        capacity: ``state[s]`` and ``n_obs[s]`` for every ``s = slots[t]``: the map's slots are
        below its size, which :meth:`VoxelMap._reserve` keeps within the allocated rows; checked
        for all slots before the first write, with ``inc``/``obs`` having a row per slot and
        ``inc`` the state's width.
        """
        d = state.shape[1]
        n = slots.shape[0]
        if inc.shape[0] != n or obs.shape[0] != n or inc.shape[1] != d:
            return False
        if not _all_below(slots, min(state.shape[0], n_obs.shape[0])):
            return False
        for t in range(n):
            s = slots[t]
            for j in range(d):
                state[s, j] += inc[t, j]
            n_obs[s] += obs[t]
        return True

    @njit(nogil=True)
    def _temper_gather(m, rows, q):  # pragma: no cover
        """``q[t] = (m_c + m_Θ for each class c, m_Θ)`` of BPA row ``m[rows[t]]`` (``K+1`` columns,
        Θ last): the commonalities :func:`temper_rows` raises to α. Returns False, having written
        nothing, when a shape or a row is out of range.

        capacity: writes ``q[t, j]`` for ``t < len(rows)``, ``j ≤ K`` and reads ``m[rows[t], j]``;
        checked up front: ``q`` has ``len(rows)`` rows and ``m``'s width, every row indexes ``m``.
        """
        n = rows.shape[0]
        d = m.shape[1]
        if q.shape[0] != n or q.shape[1] != d or d < 1 or not _all_below(rows, m.shape[0]):
            return False
        k = d - 1
        for t in range(n):
            i = rows[t]
            th = m[i, k]
            for j in range(k):
                q[t, j] = m[i, j] + th
            q[t, k] = th
        return True

    @njit(nogil=True, error_model="numpy")  # a row of zeros gives NaN, as numpy does
    def _temper_scatter(q, rows, alpha, out):  # pragma: no cover
        """``out[rows[t]]``: the BPA of the tempered commonalities ``q[t]`` (``q_c^α``, ``q_Θ^α``):
        ``m'_c ∝ max(q_c^α − q_Θ^α, 0)``, ``m'_Θ ∝ q_Θ^α``, normalised; the vacuous BPA where
        ``alpha[t] == 0``. Returns False, having written nothing, when a shape or a row is out of
        range.

        capacity: writes ``out[rows[t], j]`` and ``q[t, j]`` for ``t < len(rows)``, ``j ≤ K``;
        checked up front: ``q`` and ``alpha`` have ``len(rows)`` rows, ``q`` the width of ``out``,
        every row indexes ``out``.
        """
        n = rows.shape[0]
        d = out.shape[1]
        if q.shape[0] != n or alpha.shape[0] != n or q.shape[1] != d or d < 1:
            return False
        if not _all_below(rows, out.shape[0]):
            return False
        k = d - 1
        for t in range(n):
            i = rows[t]
            if alpha[t] == 0.0:  # x^0 = 1 for every x: all commonalities equal, vacuous
                for j in range(k):
                    out[i, j] = 0.0
                out[i, k] = 1.0
                continue
            qt = q[t, k]
            total = qt
            for j in range(k):
                v = max(q[t, j] - qt, np.float32(0.0))
                q[t, j] = v
                total += v
            for j in range(k):
                out[i, j] = q[t, j] / total
            out[i, k] = qt / total
        return True

    @njit(nogil=True)
    def _dempster_summary(
        state, n_obs, slots, labels, belief, ignorance, conflict
    ):  # pragma: no cover
        """Per slot ``slots[t]`` of a Dempster map's additive state ``(S, K+1)`` (``A_k``, then
        ``L = Σ log u``) and counts ``(S,)``: what ``fusion.decode`` gives of it for the label
        (first argmax of the masses), its mass, the ignorance and the mean conflict per fusion,
        by the same formulas (``ds.log_normaliser``, ``ds.from_additive``,
        ``ds.fused_conflict``), without the class distribution. Returns False, having written
        nothing, when a shape or a slot is out of range.

        capacity: writes ``labels``, ``belief``, ``ignorance``, ``conflict`` at ``t <
        len(slots)`` and reads ``state[s, j]``, ``n_obs[s]`` at ``s = slots[t]``, ``j ≤ K``;
        checked up front: the outputs have ``len(slots)`` entries, every slot indexes ``state``
        and ``n_obs``, and the state has at least two columns.
        """
        n = slots.shape[0]
        if (
            labels.shape[0] != n or belief.shape[0] != n or ignorance.shape[0] != n
            or conflict.shape[0] != n or state.shape[1] < 2
        ):  # fmt: skip
            return False
        if not _all_below(slots, min(state.shape[0], n_obs.shape[0])):
            return False
        k = state.shape[1] - 1
        for t in range(n):
            s = slots[t]
            c = np.float32(0.0)
            for j in range(k):
                c = max(c, state[s, j])
            inner = np.exp(-c)
            for j in range(k):
                a = state[s, j]
                inner += np.exp(a - c) * -np.expm1(-a)
            d = c + np.log(inner)
            best = 0
            top = np.float32(-1.0)
            for j in range(k):
                a = state[s, j]
                b = np.exp(a - d) * -np.expm1(-a)
                if b > top:
                    top = b
                    best = j
            labels[t] = best
            belief[t] = top
            ignorance[t] = np.exp(-d)
            log_nc = min(state[s, k] + d, np.float32(0.0))
            obs = n_obs[s]
            conflict[t] = -np.expm1(log_nc / np.float32(obs - 1)) if obs > 1 else np.float32(0.0)
        return True

    @njit(nogil=True)
    def _rows_argmax(m, rows, cols, out):  # pragma: no cover
        """``out[t]``: the first column ``< cols`` of the largest value in row ``m[rows[t]]``.
        Returns False, having written nothing, when a shape or a row is out of range.

        capacity: writes ``out[t]`` for ``t < len(rows)`` and reads ``m[rows[t], j]``, ``j <
        cols``; checked up front: ``out`` has ``len(rows)`` entries, ``1 ≤ cols ≤`` the width of
        ``m``, every row indexes ``m``.
        """
        n = rows.shape[0]
        if out.shape[0] != n or cols < 1 or cols > m.shape[1] or not _all_below(rows, m.shape[0]):
            return False
        for t in range(n):
            i = rows[t]
            best = 0
            top = m[i, 0]
            for j in range(1, cols):
                if m[i, j] > top:
                    top = m[i, j]
                    best = j
            out[t] = best
        return True


class KernelInvariantError(RuntimeError):
    """A compiled kernel refused to write outside its storage: a capacity invariant is broken
    (a bug in evmap, never bad input); the map is left as it was before the call."""


def _invariant(ok: bool, what: str) -> None:
    """Raise :class:`KernelInvariantError` naming the broken invariant ``what`` unless ``ok``."""
    if not ok:
        raise KernelInvariantError(f"evmap kernel invariant broken: {what}")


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
    """Scratch of one thread: a frame-local hash table and per-group sums, grown on demand.

    Storage: ``acc (G, width)``, ``cnt (G,)``, ``uniq (G,)`` with ``G = capacity`` a power of two,
    and a hash table of ``2·G`` slots (``keys``, ``ids``), so that storing at most ``G`` groups
    keeps it at most half full. Between frames the table is empty; ``dirty`` marks the time in
    between a run and its :meth:`clear`, and a dirty table is wiped before it is used again (an
    exception in between must not leave stale ids that point past the next frame's groups).
    """

    def __init__(self) -> None:
        self.keys = np.zeros(0, np.int64)
        self.ids = np.zeros(0, np.int32)
        self.shift = 64
        self.width = -1
        self.acc = np.zeros((0, 0), np.float32)
        self.cnt = np.zeros(0, np.int64)
        self.uniq = np.zeros(0, np.int64)
        self.err = np.full(2, -1, np.int64)
        self.dirty = False

    @property
    def capacity(self) -> int:
        """Groups the storage holds (``G``)."""
        return len(self.acc)

    def reserve(self, n_groups: int, width: int, dtype=np.float32) -> None:
        """Room for at least ``n_groups`` groups of ``width`` values of ``dtype`` (table at most
        half full)."""
        if n_groups <= len(self.acc) and width == self.width and self.acc.dtype == dtype:
            return
        n_groups = 1 << max(10, int(np.ceil(np.log2(max(n_groups, 2)))))
        cap = 2 * n_groups
        self.keys = np.full(cap, _EMPTY, np.int64)
        self.ids = np.zeros(cap, np.int32)
        self.shift = 64 - int(np.log2(cap))
        self.acc = np.empty((n_groups, width), dtype)
        self.cnt = np.empty(n_groups, np.int64)
        self.uniq = np.empty(n_groups, np.int64)
        self.width = width
        self.dirty = False

    def run(self, points, voxel_size_m, values, rows, extra1, extra2, lo, hi, limit, check) -> int:
        """Accumulate points ``lo:hi``, storing at most ``limit`` groups (see :func:`_accumulate`)."""
        if self.dirty:
            self.wipe()
        self.err[:] = -1
        self.dirty = True
        return _accumulate(points, voxel_size_m, values, rows, extra1, extra2, lo, hi, self.keys, self.ids,
                           self.shift, self.acc, self.cnt, self.uniq, limit, check, self.err)  # fmt: skip

    def clear(self, n_groups: int) -> None:
        """Empty the table of the ``n_groups`` groups stored (cheaper than wiping it)."""
        if not _clear(self.keys, self.uniq, n_groups, self.shift):
            self.wipe()
            _invariant(False, "every stored group's key is in its hash table")
        self.dirty = False

    def wipe(self) -> None:
        """Empty the whole table (after a broken invariant, when the stored keys are not known)."""
        self.keys.fill(_EMPTY)
        self.dirty = False


class FrameGrouper:
    """Groups one frame's points by voxel and sums per-point rows per voxel (reusable scratch).

    Large frames are split in two halves accumulated on two threads (the kernels release the GIL;
    a plain worker thread that sleeps when idle, so it does not spin against torch's OpenMP
    pool), then the second half's groups are added into the first's.

    Capacity of the two-thread path (the arithmetic that must hold for ``_merge_half``): the
    second half ``b`` stores at most ``limit_b = b.capacity`` groups; the first half ``a`` is
    reserved for ``limit_a + limit_b`` groups and accumulates at most ``limit_a`` of its own, so
    ``n_a + n_b ≤ a.capacity`` whatever the two halves hold — the merged groups always fit, and
    ``a``'s table (``2·a.capacity`` slots) stays at most half full. A half that fills its limit
    reports it (``err 4``) and the frame is redone with room for every point.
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
        rows: npt.NDArray[np.int64] | None = None,
    ) -> tuple[npt.NDArray[np.int64], list[npt.NDArray], npt.NDArray[np.int64]]:
        """Group ``points (N, 3)`` by voxel and sum each ``(N, D)`` block per voxel.

        ``rows``: point ``i`` takes row ``rows[i]`` of ``blocks[0]`` (a table, e.g. one BPA per
        network cell), so the ``(N, D)`` rows are never gathered; ``check_first`` then validates
        the rows the points take (a bad one: the first of them is named, by its table row) and
        never reads the others.

        All blocks are summed in the same pass (up to two besides the first, e.g. colours and α),
        accumulated in float32 for means (``mean_first``: exact for integer sums below 2²⁴) and in
        float64 for sums (the per-point additive encodings grow without bound: float32 sums of a
        few hundred of them would already drift by 1e-4 in probability).
        ``check_first``: validate ``blocks[0]`` as BPA rows (finite, in ``[0, 1]``, summing to 1).
        ``mean_first``: return the per-voxel mean of ``blocks[0]`` instead of its sum.

        Returns:
            ``(keys (U,), sums [(U, D) per block: float32 for the first, float64 for the
            others], counts (U,))``, in key order.

        Raises:
            ValueError: a point is NaN/inf or outside the key range, or a BPA row is invalid.
        """
        if not HAVE_NUMBA:
            table = blocks[0]
            if rows is not None:
                blocks = [np.asarray(blocks[0])[rows], *blocks[1:]]
            try:
                keys, sums, counts = _group_numpy(points, voxel_size_m, blocks, check_first)
            except ValueError as exc:
                if rows is not None and str(exc).startswith("bpa row"):
                    check_bpa_rows(table, rows)  # name the table's row, as the compiled path does
                raise
            first = sums[0] / counts[:, None] if mean_first else sums[0]
            return keys, [first.astype(np.float32), *sums[1:]], counts
        n = len(points)
        pts = points if points.dtype in (np.float32, np.float64) else points.astype(np.float64)
        first = np.ascontiguousarray(blocks[0], dtype=np.float32)
        if len(blocks) > 3:
            raise ValueError("at most two blocks besides the first")
        rows_ = _NO_ROWS if rows is None else np.ascontiguousarray(rows, dtype=np.int64)
        extras = [np.ascontiguousarray(b).reshape(n, -1) for b in blocks[1:]]
        widths = [e.shape[1] for e in extras]
        extras += [np.zeros((0, 0), np.float32)] * (2 - len(extras))
        width = first.shape[1] + sum(widths)
        two = n >= self.SPLIT
        cuts = [(0, n // 2), (n // 2, n)] if two else [(0, n)]
        vs = float(voxel_size_m)
        a, b = self._halves
        dtype = np.float32 if mean_first else np.float64
        while True:
            per_half = min(max(self._expected * 2, 1024), max(hi - lo for lo, hi in cuts))
            if two:  # see the class docstring: n_a ≤ limit_a, n_b ≤ limit_b, a holds both
                b.reserve(per_half, width, dtype)
                limit_b = b.capacity
                a.reserve(per_half + limit_b, width, dtype)
                limit_a = a.capacity - limit_b
                fut = self._pool().submit(b.run, pts, vs, first, rows_, *extras, *cuts[1], limit_b,
                                          check_first)  # fmt: skip
            else:
                a.reserve(per_half, width, dtype)
                limit_a = a.capacity
            try:
                n_a = a.run(pts, vs, first, rows_, *extras, *cuts[0], limit_a, check_first)
            finally:
                n_b = fut.result() if two else 0
            if two:
                b.clear(n_b)
            errs = [h.err for h in (self._halves if two else self._halves[:1])]
            _invariant(all(e[0] not in (5, 6) for e in errs),
                       "the grouping arrays agree in size and its hash tables start empty")  # fmt: skip
            bad = [e for e in errs if e[0] >= 0]
            if bad:
                a.clear(n_a)
            if any(e[0] == 4 for e in errs):  # more voxels than expected: grow and redo the frame
                self._expected = max(hi - lo for lo, hi in cuts)
                continue
            break
        if bad:  # the first failing check of the earliest half
            code, idx = int(bad[0][0]), int(bad[0][1])
            if code == 3:
                if rows is not None:  # a row some point takes is bad: name the first such row
                    check_bpa_rows(first, rows_)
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
            if n_groups < 0:
                a.wipe()
                _invariant(False, f"both halves' groups fit the first half's storage "
                                  f"({n_a} + {n_b} <= {a.capacity})")  # fmt: skip
        a.clear(n_groups)
        self._expected = max(n_a, n_b, 1024)
        order = np.argsort(a.uniq[:n_groups])
        out = np.empty((n_groups, width), np.float32)
        counts = np.empty(n_groups, np.int64)
        d = first.shape[1]
        _invariant(_gather_rows(a.acc, a.cnt, order, d if mean_first else 0, out, counts),
                   "the gathered rows lie inside the group storage")  # fmt: skip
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
    _invariant(_dempster_ratios(m, np.float32(EPS_U), out), "the encoding has the BPA's shape")
    np.log1p(out, out=out)  # one contiguous pass
    # not np.negative(out[:, k], out=out[:, k]): numpy 2.4's in-place SIMD negative of a float32
    # column 16 bytes apart (K = 3) writes wrong values to every row but the first
    out[:, k] = -out[:, k]
    return out


def temper_rows(
    out: npt.NDArray[np.float32], rows: npt.NDArray[np.int64], alpha: npt.NDArray
) -> None:
    """Temper rows ``rows (R,)`` (distinct) of the BPA table ``out (C, K+1)`` float32, C-contiguous,
    in place, by ``alpha (R,)``: ``perception.map_trust.temper`` on those rows, with the gather,
    the per-row arithmetic and the scatter compiled and the powers left to numpy's vectorised
    ``log`` and ``exp`` (``x^α = exp(α·log x)``; equal to ``np.power`` to a few float32 ulps of
    the exponent). Needs numba (:data:`HAVE_NUMBA`)."""
    rows = np.ascontiguousarray(rows, dtype=np.int64)
    a = np.ascontiguousarray(alpha, dtype=np.float32)
    _invariant(
        out.dtype == np.float32 and out.flags.c_contiguous,
        "the tempered table is float32, C-contiguous",
    )
    q = np.empty((len(rows), out.shape[1]), np.float32)
    _invariant(_temper_gather(out, rows, q), "tempered rows index the table")
    with np.errstate(divide="ignore", invalid="ignore"):  # log 0 = −inf → exp → 0; α = 0 below
        np.log(q, out=q)
        q *= a[:, None]
        np.exp(q, out=q)
    _invariant(_temper_scatter(q, rows, a, out), "tempered rows index the table, one α each")


def dempster_summary(
    state: npt.NDArray[np.float32], n_obs: npt.NDArray, slots: npt.NDArray
) -> tuple[
    npt.NDArray[np.int32], npt.NDArray[np.float32], npt.NDArray[np.float32], npt.NDArray[np.float32]
]:
    """``(labels, belief, ignorance, mean conflict)``, each ``(N,)``, of the Dempster voxels at
    ``slots (N,)`` of an additive ``state (S, K+1)`` float32 with counts ``n_obs (S,)``: as
    :func:`evmap.mapping.fusion.decode` gives them, compiled, without the class distribution.
    Needs numba (:data:`HAVE_NUMBA`)."""
    n = len(slots)
    labels = np.empty(n, np.int32)
    belief, ignorance, conflict = (np.empty(n, np.float32) for _ in range(3))
    ok = _dempster_summary(state, n_obs, np.ascontiguousarray(slots, dtype=np.int64), labels,
                           belief, ignorance, conflict)  # fmt: skip
    _invariant(ok, "summarised slots index the map's state")
    return labels, belief, ignorance, conflict


def rows_argmax(m: npt.NDArray, rows: npt.NDArray[np.int64], cols: int) -> npt.NDArray[np.int64]:
    """``m[rows, :cols].argmax(1)`` for a table ``m (C, D)`` without gathering the rows ``(N,)``."""
    if not HAVE_NUMBA:
        return m[rows, :cols].argmax(1)
    out = np.empty(len(rows), np.int64)
    rows = np.ascontiguousarray(rows, dtype=np.int64)
    _invariant(_rows_argmax(m, rows, cols, out), "argmax rows index the table")
    return out


def check_bpa_rows(m: npt.NDArray, taken: npt.NDArray | None = None) -> None:
    """Raise ``ValueError`` naming the first BPA row that is not finite, in ``[0, 1]`` and summing to 1
    (checked in that order: a non-finite row is named before one that misses 1 elsewhere).
    ``taken``: check only the rows ``rows`` of a table takes (``(N,)`` indices into ``m``; the
    message still names the table's row). Compiled, one pass, when numba is there (a 640×480
    table: about 2 ms instead of 15)."""
    index = None
    if taken is not None:
        index = np.flatnonzero(np.bincount(np.asarray(taken, np.int64), minlength=len(m)))
        m = m[index]
    found = _first_bad_bpa_row(m)
    if found is not None:
        code, row = found
        _raise(code, int(row if index is None else index[row]), "bpa row", 1.0)


def _first_bad_bpa_row(m: npt.NDArray) -> tuple[int, int] | None:
    """``(code, row)`` of :func:`check_bpa_rows`'s first complaint (1 non-finite, 3 sum, 2 range), or None."""
    if HAVE_NUMBA and m.ndim == 2 and m.dtype in (np.float32, np.float64):
        first = np.empty(3, np.int64)
        _bad_bpa_rows(m, first)
        for code, row in zip((1, 3, 2), first, strict=True):
            if row >= 0:
                return code, int(row)
        return None
    s = m.sum(axis=1)
    for code, bad in ((1, ~np.isfinite(s)), (3, np.abs(s - 1) > SUM_TOL),
                      (2, ((m < -MASS_TOL) | (m > 1 + MASS_TOL)).any(axis=1))):  # fmt: skip
        if bad.any():
            return code, int(np.flatnonzero(bad)[0])
    return None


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
