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

__all__ = ["HAVE_NUMBA", "njit"]
