"""Perceiving the next frame while this one is fused (``perception.overlap``)."""

from __future__ import annotations

import contextlib
from collections.abc import Callable

from evmap.datasets import DatasetError


def torch_inference():
    """torch's inference mode (thread-local: a worker thread enters it itself)."""
    import torch

    return torch.inference_mode()


@contextlib.contextmanager
def frames_ahead(indices: list[int], overlap: bool, perceive: Callable[[int], tuple],
                 fuse: Callable[..., None], process: Callable[[int], None],
                 bad_frame: Callable[[int, Exception], None]):  # fmt: skip
    """``step(pos)``: fuse the frame at ``pos`` of ``indices``. Without ``overlap``, ``process``
    perceives and fuses it; with it, a worker thread loads and perceives (``perceive(i)``) the
    next frame while ``fuse(i, *perceived)`` runs here (LiteRT, onnxruntime, torch and the numba
    kernels release the GIL). Frames are fused in order; a frame that fails goes to ``bad_frame``
    after the frames before it are fused."""
    if not overlap:
        yield lambda pos: process(indices[pos])
        return
    from concurrent.futures import ThreadPoolExecutor

    pending: dict[int, object] = {}

    def ahead(i: int):
        with torch_inference():
            return perceive(i)

    with ThreadPoolExecutor(max_workers=1, thread_name_prefix="evmap-perceive") as pool:

        def step(pos: int) -> None:
            i = indices[pos]
            fut = pending.pop(pos, None) or pool.submit(ahead, i)
            if pos + 1 < len(indices):
                pending[pos + 1] = pool.submit(ahead, indices[pos + 1])
            try:
                fuse(i, *fut.result())
            except (DatasetError, ValueError) as exc:
                bad_frame(i, exc)

        try:
            yield step
        finally:
            for fut in pending.values():  # a stop: the frame perceived ahead is not fused
                fut.cancel()
