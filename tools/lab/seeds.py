"""``--seeds N`` for the ``map-eval`` experiments (paper Table 4): repeat an experiment over seeds,
report mean ± std of every metric of every variant, and test each variant against the baseline.

An experiment is a function ``(seed, out_dir) -> {variant: {metric: value}}``; seed ``s`` runs into
``out/seed_s``. ``statistics.json`` holds, per variant and metric, the values per seed, their mean
and sample std, and (for variants other than the baseline) the paired t-test over seeds and
Cohen's d of the paired differences (:func:`evmap.mapping.temporal.paired_comparison`).
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from pathlib import Path

import numpy as np
from evmap.mapping.temporal import paired_comparison

from ..stages.clock import finite as _finite

Experiment = Callable[[int, Path], dict[str, dict[str, float]]]


def _numeric(row: dict) -> dict[str, float]:
    return {
        k: float(v)
        for k, v in row.items()
        if isinstance(v, (int, float)) and not isinstance(v, bool)
    }


def seed_statistics(per_seed: list[dict[str, dict[str, float]]], baseline: str | None) -> dict:
    """Mean ± std per variant and metric over seeds, with paired tests against ``baseline``."""
    variants = list(per_seed[0])
    out: dict[str, dict] = {}
    for v in variants:
        metrics = _numeric(per_seed[0][v])
        out[v] = {}
        for m in metrics:
            vals = np.array([_numeric(run[v]).get(m, math.nan) for run in per_seed])
            entry = {"values": vals.tolist(), "mean": float(np.mean(vals)),
                     "std": float(np.std(vals, ddof=1)) if len(vals) > 1 else math.nan}  # fmt: skip
            if baseline is not None and v != baseline and m in _numeric(per_seed[0][baseline]):
                base = np.array([_numeric(run[baseline]).get(m, math.nan) for run in per_seed])
                if len(vals) >= 2 and np.isfinite(base).all() and np.isfinite(vals).all():
                    cmp = paired_comparison(base, vals)
                    entry.update(
                        vs_baseline={
                            "t": cmp["t"],
                            "p_value": cmp["p_value"],
                            "cohens_d": cmp["cohens_d"],
                        }
                    )
            out[v][m] = entry
    return out


def run_seeds(experiment: Experiment, out_dir: str | Path, seeds: int, baseline: str | None,
              first_seed: int = 0) -> dict:  # fmt: skip
    """Run ``experiment`` for seeds ``first_seed … first_seed + seeds − 1``; write and return the
    statistics (``out_dir/statistics.json``)."""
    if seeds < 1:
        raise ValueError("--seeds must be >= 1")
    out = Path(out_dir)
    runs = [experiment(first_seed + s, out / f"seed_{first_seed + s}") for s in range(seeds)]
    stats = {"seeds": [first_seed + s for s in range(seeds)], "baseline": baseline,
             "variants": seed_statistics(runs, baseline)}  # fmt: skip
    out.mkdir(parents=True, exist_ok=True)
    (out / "statistics.json").write_text(json.dumps(_finite(stats), indent=2))
    return stats


def summary_line(stats: dict, metric: str) -> str:
    """``variant metric mean ± std (p vs baseline)`` for one metric, all variants."""
    parts = []
    for v, ms in stats["variants"].items():
        if metric not in ms:
            continue
        e = ms[metric]
        p = e.get("vs_baseline", {}).get("p_value")
        parts.append(
            f"{v} {metric} {e['mean']:.4f} ± {e['std']:.4f}"
            + (f" (p {p:.3g})" if p is not None else "")
        )
    return "; ".join(parts)
