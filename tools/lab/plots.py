"""PNG figures (matplotlib, headless Agg backend)."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def reliability_plot(
    path: str | Path, curves: dict[str, tuple[np.ndarray, np.ndarray]], n_bins: int = 15
) -> None:
    """Reliability diagram: accuracy against confidence per bin for each ``name: (probs, labels)``."""
    from evmap.mapping.metrics import expected_calibration_error, reliability_diagram

    plt = _plt()
    fig, ax = plt.subplots(figsize=(5, 5))
    ax.plot([0, 1], [0, 1], "k--", label="perfect calibration")
    for name, (p, y) in curves.items():
        d = reliability_diagram(p, y, n_bins)
        full = d.count > 0
        ece = expected_calibration_error(p, y, n_bins)
        ax.plot(d.confidence[full], d.accuracy[full], "o-", label=f"{name} (ECE {ece:.3f})")
    ax.set(
        xlabel="confidence",
        ylabel="accuracy",
        xlim=(0, 1),
        ylim=(0, 1),
        title="Reliability diagram",
    )
    ax.legend(loc="upper left")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def alpha_histogram(path: str | Path, groups: dict[str, np.ndarray]) -> None:
    """Histogram of α per region (e.g. clean vs noisy)."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 4))
    for name, a in groups.items():
        ax.hist(
            np.ravel(a), bins=50, range=(0, 1), alpha=0.6, label=f"{name} (mean {np.mean(a):.4f})"
        )
    ax.set(xlabel="alpha", ylabel="pixels", title="alpha by region", yscale="log")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def bar_table(
    path: str | Path, rows: dict[str, dict[str, float]], keys: list[str], title: str
) -> None:
    """Grouped bars: one group per key, one bar per row."""
    plt = _plt()
    fig, axes = plt.subplots(1, len(keys), figsize=(4 * len(keys), 4))
    axes = np.atleast_1d(axes)
    names = list(rows)
    for ax, key in zip(axes, keys):
        vals = [rows[n].get(key, np.nan) for n in names]
        ax.bar(range(len(names)), vals, color=plt.cm.tab10(np.arange(len(names)) % 10))
        ax.set_xticks(range(len(names)), names, rotation=45, ha="right", fontsize=8)
        ax.set_title(key)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
