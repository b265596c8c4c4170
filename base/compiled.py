"""The numba switch: ``HAVE_NUMBA`` and, where it is True, the cached ``njit`` of
:mod:`evmap.base.jit`.

numba is a dependency; without it (or with ``EVMAP_NO_NUMBA`` set, the numpy path on request)
every compiled kernel falls back to its numpy twin.
"""

from __future__ import annotations

import os

try:
    if os.environ.get("EVMAP_NO_NUMBA", "") not in ("", "0"):
        raise ImportError("EVMAP_NO_NUMBA is set")
    from .jit import njit

    HAVE_NUMBA = True
except ImportError:  # pragma: no cover - exercised only without numba
    HAVE_NUMBA = False
    njit = None



def compiled_on_first_use(func, **options):
    """``get()`` returning ``func`` compiled by :func:`njit` with ``options``, built the first time
    it is called: a module defines its kernels at import without numba being needed or paying
    for the set-up of kernels a run never uses."""
    built = []

    def get():
        if not built:
            built.append(njit(**options)(func))
        return built[0]

    return get


__all__ = ["HAVE_NUMBA", "compiled_on_first_use", "njit"]
