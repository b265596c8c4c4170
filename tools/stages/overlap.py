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
def frames_ahead(indices: list[int], overlap: bool, perceive: Callable[..., tuple],
                 fuse: Callable[..., None], process: Callable[[int], None],
                 bad_frame: Callable[[int, Exception], None],
                 load: Callable[[int], object] | None = None, depth: int = 2):  # fmt: skip
    """``step(pos)``: fuse the frame at ``pos`` of ``indices``. Without ``overlap``, ``process``
    perceives and fuses it; with it, a worker thread perceives the next frame while
    ``fuse(i, *perceived)`` runs here (LiteRT, onnxruntime, torch and the numba kernels release
    the GIL), and with ``load`` a second worker reads the frames up to ``depth`` ahead of the one
    perceived, in order (``perceive(i, load(i))``; without it ``perceive(i)`` loads). Frames are
    fused in order; a frame that fails goes to ``bad_frame`` after the frames before it are fused."""
    if not overlap:
        yield lambda pos: process(indices[pos])
        return
    from concurrent.futures import ThreadPoolExecutor

    pending: dict[int, object] = {}
    loads: dict[int, object] = {}

    with ThreadPoolExecutor(max_workers=1, thread_name_prefix="evmap-perceive") as pool, \
            ThreadPoolExecutor(max_workers=1, thread_name_prefix="evmap-load") as reader:  # fmt: skip

        def loaded(pos: int):
            if pos not in loads:
                loads[pos] = reader.submit(load, indices[pos])
            return loads[pos]

        def ahead(pos: int):
            with torch_inference():
                if load is None:
                    return perceive(indices[pos])
                return perceive(indices[pos], loads.pop(pos).result())

        def submit(pos: int):
            if load is not None:
                for q in range(pos, min(pos + depth + 1, len(indices))):
                    loaded(q)
            return pool.submit(ahead, pos)

        def step(pos: int) -> None:
            i = indices[pos]
            fut = pending.pop(pos, None) or submit(pos)
            if pos + 1 < len(indices):
                pending[pos + 1] = submit(pos + 1)
            try:
                fuse(i, *fut.result())
            except (DatasetError, ValueError) as exc:
                bad_frame(i, exc)

        try:
            yield step
        finally:
            for fut in [*pending.values(), *loads.values()]:  # a stop: what was read ahead is not fused
                fut.cancel()
