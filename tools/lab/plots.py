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



def mesh_picture(path: str | Path, vertices: np.ndarray, triangles: np.ndarray, colors: np.ndarray,
                 up: np.ndarray, elev: float = 35.0, azim: float = -60.0, size: tuple[int, int] = (960, 640),
                 distance: float = 1.6, scale: tuple[str, float, float] | None = None) -> None:  # fmt: skip
    """A shaded picture of a triangle mesh, rasterised on the CPU with a z-buffer (no GPU, no
    display): ``vertices (V, 3)`` metres, ``triangles (F, 3)``, per-vertex ``colors (V, 3)`` uint8;
    ``up (3,)`` the world's up; a pinhole camera ``distance`` × the mesh's extent from its centre,
    ``elev`` degrees above the horizon at azimuth ``azim``; faces lit from the camera (Lambert, 35 %
    ambient), white background; ``scale = (name, low, high)`` adds a viridis colour bar on the
    right that says which colour is ``low`` and which ``high``."""
    from PIL import Image

    up = np.asarray(up, float) / np.linalg.norm(up)
    x = np.cross(up, [1.0, 0.0, 0.0] if abs(up[0]) < 0.9 else [0.0, 1.0, 0.0])
    x /= np.linalg.norm(x)
    world = np.stack([x, np.cross(up, x), up])  # rows: a frame with z up
    v = (np.asarray(vertices, float) - np.asarray(vertices, float).mean(0)) @ world.T
    e, a = np.radians(elev), np.radians(azim)
    back = np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])  # centre → camera
    eye = back * distance * float(np.ptp(v, 0).max())
    fwd = -back
    right = np.cross(fwd, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(fwd, right)
    cam = (v - eye) @ np.stack([right, down, fwd]).T  # OpenCV axes
    w, h = size
    f = 0.9 * w
    tri = np.asarray(triangles, np.int64)
    p = cam[tri]
    n = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    view = p.mean(1) / np.maximum(np.linalg.norm(p.mean(1), axis=1, keepdims=True), 1e-12)
    shade = 0.35 + 0.65 * np.abs((n * view).sum(1))
    face = np.clip(np.asarray(colors, float)[tri].mean(1) * shade[:, None], 0, 255)
    uv = np.stack([f * cam[:, 0] / cam[:, 2] + w / 2, f * cam[:, 1] / cam[:, 2] + h / 2, cam[:, 2]], 1)
    image = _rasteriser()(uv, tri, face, w, h)
    if scale is not None:
        image = colour_bar(image, *scale)
    Image.fromarray(image).save(path)


def colour_bar(image: np.ndarray, name: str, low: float, high: float) -> np.ndarray:
    """``image (H, W, 3)`` uint8 with a vertical viridis bar at its right edge, ``high`` at the top
    and ``low`` at the bottom, labelled with ``name`` and both values."""
    from PIL import Image, ImageDraw

    from ..rerun_logger import viridis

    h, w = image.shape[:2]
    bar_h, bar_w = int(0.6 * h), max(12, w // 48)
    x0, y0 = w - bar_w - 70, (h - bar_h) // 2
    values = np.linspace(high, low, bar_h)
    out = image.copy()
    out[y0 : y0 + bar_h, x0 : x0 + bar_w] = viridis(values, low, high)[:, None, :]
    pic = Image.fromarray(out)
    draw = ImageDraw.Draw(pic)
    draw.rectangle([x0 - 1, y0 - 1, x0 + bar_w, y0 + bar_h], outline=(0, 0, 0))
    draw.text((x0 + bar_w + 6, y0 - 6), f"{high:g} (high)", fill=(0, 0, 0))
    draw.text((x0 + bar_w + 6, y0 + bar_h - 6), f"{low:g} (low)", fill=(0, 0, 0))
    draw.text((x0 - 10, y0 - 24), name, fill=(0, 0, 0))
    return np.asarray(pic)


def _rasteriser():
    import numba

    @numba.njit(cache=False)
    def raster(uv, tri, face, w, h):
        depth = np.full((h, w), np.inf)
        out = np.full((h, w, 3), 255, np.uint8)
        for t in range(tri.shape[0]):
            a, b, c = tri[t, 0], tri[t, 1], tri[t, 2]
            if uv[a, 2] <= 0.05 or uv[b, 2] <= 0.05 or uv[c, 2] <= 0.05:
                continue
            x0, y0, x1, y1, x2, y2 = uv[a, 0], uv[a, 1], uv[b, 0], uv[b, 1], uv[c, 0], uv[c, 1]
            area = (x1 - x0) * (y2 - y0) - (x2 - x0) * (y1 - y0)
            if abs(area) < 1e-12:
                continue
            lo_x, hi_x = max(int(min(x0, x1, x2)), 0), min(int(max(x0, x1, x2)) + 1, w - 1)
            lo_y, hi_y = max(int(min(y0, y1, y2)), 0), min(int(max(y0, y1, y2)) + 1, h - 1)
            for yy in range(lo_y, hi_y + 1):
                for xx in range(lo_x, hi_x + 1):
                    px, py = xx + 0.5, yy + 0.5
                    l0 = ((x1 - px) * (y2 - py) - (x2 - px) * (y1 - py)) / area
                    l1 = ((x2 - px) * (y0 - py) - (x0 - px) * (y2 - py)) / area
                    l2 = 1.0 - l0 - l1
                    if l0 < 0 or l1 < 0 or l2 < 0:
                        continue
                    z = l0 * uv[a, 2] + l1 * uv[b, 2] + l2 * uv[c, 2]
                    if z < depth[yy, xx]:
                        depth[yy, xx] = z
                        for k in range(3):
                            out[yy, xx, k] = np.uint8(face[t, k])
        return out

    return raster
