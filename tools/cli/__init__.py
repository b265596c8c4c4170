"""Command-line entry points (typer), one module per command: ``map-build`` (:mod:`.build`, its
options generated from the config by :mod:`.options`), ``map-train`` (:mod:`.train`),
``map-eval`` (:mod:`.evaluate`) and ``map-bench`` (:mod:`.bench`), the two commands over the lab
(:mod:`evmap.tools.lab`), ``map-export`` (:mod:`.export`), ``map-info`` (:mod:`.info`),
``map-merge`` (:mod:`.merge`) and ``map-models`` (:mod:`.models`); what they share (one-line
errors with exit code 2, ``--version``, progress) is in :mod:`.common`.
"""

import os

# OpenMP threads (torch's) that spin after each parallel region keep both cores busy while
# LiteRT, onnxruntime and the compiled fusion kernels want them; passive waiting gave map-build
# 1.7x the frames/s on a loaded two-core machine and the same on a quiet one (docs/results.md).
# A user's setting wins.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

from .bench import bench_app, bench_main
from .build import build_app, main
from .common import DEMO_CORRUPTIONS, DEMO_SEQUENCE, VersionOption, _fail, guarded
from .evaluate import eval_app, eval_main
from .train import train_app, train_main

__all__ = ["DEMO_CORRUPTIONS", "DEMO_SEQUENCE", "VersionOption", "_fail", "bench_app", "bench_main",
           "build_app", "eval_app", "eval_main", "guarded", "main", "train_app", "train_main"]  # fmt: skip
