"""Compiled (numba) per-frame grouping for ``VoxelMap.integrate``, with a numpy fallback.

The hot path of fusion is per point: find the point's voxel and add its BPA to that voxel's
frame-local sum. ``FrameGrouper.group`` does it in two passes over the points:

1. keys and group ids through a frame-local open-addressing hash table (no sort), with a one-entry
   cache for runs of neighbouring pixels in the same voxel; points are checked to be finite and in
   the key range;
2. per-group sums of the value blocks, in two halves on two threads (the kernels release the GIL;
   plain threads that sleep when idle, so they do not spin against torch's OpenMP pool), checking
   on the way that every BPA row is finite, within ``[0, 1]`` and sums to 1.

Nothing of the map is touched before both passes succeed. Everything per voxel (means, logarithms,
the global index) then runs on the few thousand groups only. Results equal the numpy fallback (a
stable sort) up to float32 summation order.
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

    @nb.njit(cache=True, nogil=True)
    def _assign_groups(
        points, voxel_size, table_keys, table_ids, shift, gid, uniq, err
    ):  # pragma: no cover
        n = points.shape[0]
        mask = table_keys.shape[0] - 1
        n_groups = 0
        lim = KEY_OFFSET
        last_key = np.int64(-1)
        last_gid = 0
        for i in range(n):
            x, y, z = np.float64(points[i, 0]), np.float64(points[i, 1]), np.float64(points[i, 2])
            if not (np.isfinite(x) and np.isfinite(y) and np.isfinite(z)):
                err[0], err[1] = 1, i
                return n_groups
            fx, fy, fz = (
                np.floor(x / voxel_size),
                np.floor(y / voxel_size),
                np.floor(z / voxel_size),
            )
            if fx < -lim or fx >= lim or fy < -lim or fy >= lim or fz < -lim or fz >= lim:
                err[0], err[1] = 2, i
                return n_groups
            key = ((np.int64(fx) + lim) << 42) | ((np.int64(fy) + lim) << 21) | (np.int64(fz) + lim)
            if key == last_key:
                gid[i] = last_gid
                continue
            g, inserted = _find_or_insert(table_keys, table_ids, key, shift, mask, n_groups)
            if inserted:
                uniq[n_groups] = key
                n_groups += 1
            gid[i] = g
            last_key, last_gid = key, g
        return n_groups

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
    def _merge_groups(
        table_keys, table_ids, shift, n_a, uniq_a, uniq_b, n_b, remap
    ):  # pragma: no cover
        """Map the groups of a second half (``uniq_b``) into the first half's table and ids."""
        mask = table_keys.shape[0] - 1
        n = n_a
        for gb in range(n_b):
            key = uniq_b[gb]
            g, inserted = _find_or_insert(table_keys, table_ids, key, shift, mask, n)
            remap[gb] = g
            if inserted:
                uniq_a[n] = key
                n += 1
        return n

    @nb.njit(cache=True, nogil=True, fastmath=True)
    def _sum_chunk(values, gid, lo_i, hi_i, acc, cnt, check, bad):  # pragma: no cover
        """Add rows ``lo_i:hi_i`` of ``values`` into ``acc[gid]``; flag the first invalid BPA row."""
        d = values.shape[1]
        lo_tol, hi_tol = np.float32(-MASS_TOL), np.float32(1.0 + MASS_TOL)
        for i in range(lo_i, hi_i):
            g = gid[i]
            row = acc[g]
            s = np.float32(0.0)
            lo = np.float32(0.0)
            hi = np.float32(0.0)
            for j in range(d):
                v = np.float32(values[i, j])
                s += v
                lo = min(lo, v)
                hi = max(hi, v)
                row[j] += v
            cnt[g] += 1
            # NaN/inf fail every comparison below (fastmath may not keep isfinite exact)
            if (
                check
                and bad[0] < 0
                and not (abs(s - 1.0) <= SUM_TOL and lo >= lo_tol and hi <= hi_tol)
            ):
                bad[0], bad[1] = 3, i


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


class FrameGrouper:
    """Reusable scratch (hash table) for grouping one frame's points by voxel."""

    def __init__(self, _nested: bool = False) -> None:
        self._keys = np.zeros(0, np.int64)
        self._ids = np.zeros(0, np.int32)
        self._shift = 64
        self._second = None if _nested else FrameGrouper(_nested=True)
        self._executor = None

    def _pool(self):
        if self._executor is None:
            from concurrent.futures import ThreadPoolExecutor

            self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="evmap-group")
        return self._executor

    def _sum(self, values, gid, n_groups, check, err):
        """Per-group sums ``(U, D)`` float64 and counts; two halves on two threads for large frames."""
        n, d = values.shape
        halves = [(0, n)] if n < 100_000 else [(0, n // 2), (n // 2, n)]
        accs = [np.zeros((n_groups, d), np.float32) for _ in halves]
        cnts = [np.zeros(n_groups, np.int64) for _ in halves]
        bads = [np.full(2, -1, np.int64) for _ in halves]
        jobs = [
            (values, gid, lo, hi, accs[c], cnts[c], check, bads[c])
            for c, (lo, hi) in enumerate(halves)
        ]
        fut = self._pool().submit(_sum_chunk, *jobs[1]) if len(jobs) > 1 else None
        _sum_chunk(*jobs[0])
        if fut is not None:
            fut.result()
        bad = next((b for b in bads if b[0] >= 0), None)
        if bad is not None:
            err[0], err[1] = bad
        out = accs[0].astype(np.float64)
        for a in accs[1:]:
            out += a
        return out, sum(cnts[1:], cnts[0])

    def _reserve(self, n: int) -> None:
        cap = 1 << max(10, int(np.ceil(np.log2(max(2 * n, 2)))))
        if len(self._keys) < cap:
            self._keys = np.full(cap, _EMPTY, np.int64)
            self._ids = np.zeros(cap, np.int32)
            self._shift = 64 - int(np.log2(cap))

    def group(
        self,
        points: npt.NDArray,
        voxel_size_m: float,
        blocks: list[npt.NDArray],
        check_first: bool = True,
    ) -> tuple[npt.NDArray[np.int64], list[npt.NDArray[np.float64]], npt.NDArray[np.int64]]:
        """Group ``points (N, 3)`` by voxel and sum each ``(N, D)`` block per voxel.

        ``check_first``: validate ``blocks[0]`` as BPA rows (finite, in ``[0, 1]``, summing to 1).

        Returns:
            ``(keys (U,), sums [(U, D) float64 per block], counts (U,))``, groups in first-seen
            order (numba) or key order (fallback).

        Raises:
            ValueError: a point is NaN/inf or outside the key range, or a BPA row is invalid.
        """
        if not HAVE_NUMBA:
            return _group_numpy(points, voxel_size_m, blocks, check_first)
        n = len(points)
        pts = points if points.dtype in (np.float32, np.float64) else points.astype(np.float64)
        gid = np.empty(n, np.int32)
        uniq = np.empty(n, np.int64)
        if (
            n >= 100_000
        ):  # two halves hashed on two threads (the kernels release the GIL), then merged
            half = n // 2
            self._reserve(n)
            self._second._reserve(n)
            uniq_b = np.empty(n - half, np.int64)
            err_b = np.full(2, -1, np.int64)
            fut = self._pool().submit(_assign_groups, pts[half:], float(voxel_size_m), self._second._keys,
                                      self._second._ids, self._second._shift, gid[half:], uniq_b, err_b)  # fmt: skip
            err = np.full(2, -1, np.int64)
            n_a = _assign_groups(
                pts[:half],
                float(voxel_size_m),
                self._keys,
                self._ids,
                self._shift,
                gid[:half],
                uniq,
                err,
            )
            n_b = fut.result()
            _clear(self._second._keys, uniq_b, n_b, self._second._shift)
            if err[0] < 0 and err_b[0] >= 0:
                err[0], err[1] = err_b[0], err_b[1] + half
            remap = np.empty(n_b, np.int32)
            n_groups = (
                n_a
                if err[0] >= 0
                else _merge_groups(
                    self._keys, self._ids, self._shift, n_a, uniq, uniq_b, n_b, remap
                )
            )
            if err[0] < 0:
                gid[half:] = remap[gid[half:]]
        else:
            self._reserve(n)
            err = np.full(2, -1, np.int64)
            n_groups = _assign_groups(
                pts, float(voxel_size_m), self._keys, self._ids, self._shift, gid, uniq, err
            )
        _clear(self._keys, uniq, n_groups, self._shift)
        if err[0] >= 0:
            _raise(int(err[0]), int(err[1]), "point", voxel_size_m)
        sums, counts = [], None
        for j, block in enumerate(blocks):
            out, cnt = self._sum(
                np.ascontiguousarray(block), gid, n_groups, j == 0 and check_first, err
            )
            if err[0] >= 0:
                _raise(int(err[0]), int(err[1]), "bpa row", voxel_size_m, block)
            sums.append(out)
            counts = cnt if counts is None else counts
        if counts is None:
            counts = np.bincount(gid, minlength=n_groups).astype(np.int64)
        return uniq[:n_groups].copy(), sums, counts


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
