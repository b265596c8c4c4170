"""What every layer of evmap shares and that knows no frame, network or map: atomic file writes
(:mod:`evmap.base.files`) and the numba switch with its safely cached ``njit``
(:mod:`evmap.base.compiled`, :mod:`evmap.base.jit`). It imports nothing else of evmap."""
