"""``map-eval interpret``: what α looks at (Figure 11 in kind) and where the maps fail.

``alpha_by_conflict.png``: α of each pixel against its conflict mass with the current belief of its
voxel in the map being built; ``failure_gallery.png``: the worst frames side by side.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .eval_temporal import DEFAULT_CORRUPTIONS, DEFAULT_SEQUENCE, load_frames, perceiver_for


def run_interpret(out_dir: str | Path, sequence: str = DEFAULT_SEQUENCE, checkpoint: str | None = None,
                  corruptions=DEFAULT_CORRUPTIONS, probability: float = 0.8, seed: int = 0,
                  max_frames: int | None = None, n_worst: int = 4, voxel_size_m: float = 0.05) -> dict:  # fmt: skip
    """α against the per-pixel conflict with the map (Figure 11) and the worst frames side by side.

    The conflict of a pixel is ``K = Σ_{i≠j} m_i · b_j`` between its BPA ``m`` (α-discounted) and
    the current belief ``b`` of its voxel in the α-Net map, before the frame is fused. Two maps
    are built, without discounting (V1) and with the α-Net; the gallery shows, for the frames where
    the V1 map's labels rendered at the pixels are most often wrong: RGB, α, ground truth, both
    maps' labels and the per-pixel ignorance of the discounted evidence.
    """
    from evmap.mapping import ds
    from evmap.mapping.backproject import backproject_depth
    from evmap.mapping.voxel_map import VoxelMap

    frames, names = load_frames(sequence, corruptions, probability, seed, max_frames)
    k = len(names)
    perceiver = perceiver_for(checkpoint, len(names))
    maps = {"V1": VoxelMap(voxel_size_m, k), "alpha": VoxelMap(voxel_size_m, k)}
    conflicts, alphas, noisy = [], [], []
    kept = []
    for f in frames:
        o = perceiver.perceive(f)
        bp = backproject_depth(
            f.depth_m, f.K, f.world_from_sensor, min_depth_m=0.1, max_depth_m=8.0
        )
        m = o.bpa.reshape(-1, k + 1)[bp.pixel_index]
        a = o.alpha.reshape(-1)[bp.pixel_index]
        found, view = maps["alpha"].query(bp.points_world)
        if found.any():
            conflicts.append(ds.pairwise_conflict(m[found, :k], view.masses))
            alphas.append(a[found])
            nm = (
                f.noise_mask.reshape(-1)[bp.pixel_index][found]
                if f.noise_mask is not None
                else np.zeros(int(found.sum()), bool)
            )
            noisy.append(nm)
        maps["alpha"].integrate(bp.points_world, m)
        v1 = ds.evidence_to_bpa(o.evidence.reshape(-1, k)[bp.pixel_index]).astype(np.float32)
        maps["V1"].integrate(bp.points_world, v1)
        kept.append((f, o, bp))
    c, a, nz = np.concatenate(conflicts), np.concatenate(alphas), np.concatenate(noisy)
    edges = np.array([0.0, 0.05, 0.1, 0.2, 0.3, 0.5, 1.0 + 1e-9])
    bins = []
    for lo, hi in zip(edges[:-1], edges[1:]):
        sel = (c >= lo) & (c < hi)
        bins.append({"conflict_from": float(lo), "conflict_to": float(min(hi, 1.0)), "pixels": int(sel.sum()),
                     "mean_alpha": float(a[sel].mean()) if sel.any() else float("nan"),
                     "median_alpha": float(np.median(a[sel])) if sel.any() else float("nan"),
                     "noisy_fraction": float(nz[sel].mean()) if sel.any() else float("nan")})  # fmt: skip
    from scipy.stats import spearmanr

    rho = float(spearmanr(c, a).statistic) if len(c) > 2 else float("nan")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    _plot_alpha_by_conflict(out / "alpha_by_conflict.png", c, a, edges)
    worst = _gallery(out / "failure_gallery.png", kept, maps, k, n_worst)
    result = {"sequence": sequence, "seed": seed, "bins": bins, "spearman_alpha_conflict": rho,
              "pixels": int(len(c)), "gallery_frames": worst}  # fmt: skip
    (out / "interpret.json").write_text(json.dumps(result, indent=2))
    return result


def _plot_alpha_by_conflict(path: Path, c, a, edges) -> None:
    from .plots import _plt

    plt = _plt()
    groups = [a[(c >= lo) & (c < hi)] for lo, hi in zip(edges[:-1], edges[1:])]
    labels = [
        f"{lo:.2f}-{min(hi, 1):.2f}\n(n={len(g)})"
        for (lo, hi), g in zip(zip(edges[:-1], edges[1:]), groups)
    ]
    fig, ax = plt.subplots(figsize=(7, 4))
    ax.boxplot([g if len(g) else [np.nan] for g in groups], showfliers=False)
    ax.set_xticks(range(1, len(labels) + 1), labels, fontsize=7)
    ax.set(xlabel="per-pixel conflict with the map", ylabel="alpha", title="alpha by conflict mass")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _gallery(path: Path, kept, maps, k: int, n_worst: int) -> list[dict]:
    from evmap.mapping.voxel_map import class_palette

    from .plots import _plt

    pal = class_palette(k)
    scored = []
    for f, o, bp in kept:
        y = f.labels.reshape(-1)[bp.pixel_index]
        _, v1 = maps["V1"].query(bp.points_world)
        lab = y >= 0
        err = float((v1.labels[lab] != y[lab]).mean()) if lab.any() else 0.0
        scored.append((err, f, o, bp))
    scored.sort(key=lambda s: -s[0])
    rows = scored[:n_worst]
    plt = _plt()
    cols = ("RGB", "alpha", "ground truth", "V1 map labels", "alpha-net map labels", "ignorance u")
    fig, axes = plt.subplots(
        len(rows), len(cols), figsize=(2.4 * len(cols), 1.9 * len(rows)), squeeze=False
    )
    info = []
    for r, (err, f, o, bp) in enumerate(rows):
        h, w = f.depth_m.shape

        def render(vm, bp=bp, h=h, w=w):
            img = np.zeros((h * w, 3), np.uint8)
            found, view = vm.query(bp.points_world)
            img[bp.pixel_index[found]] = pal[view.labels]
            return img.reshape(h, w, 3), found, view

        gt = np.where((f.labels >= 0)[..., None], pal[np.clip(f.labels, 0, k - 1)], 0).astype(
            np.uint8
        )
        v1_img, _, _ = render(maps["V1"])
        al_img, found, view = render(maps["alpha"])
        y = f.labels.reshape(-1)[bp.pixel_index[found]]
        lab = y >= 0
        err_alpha = float((view.labels[lab] != y[lab]).mean()) if lab.any() else 0.0
        panels = (f.rgb, o.alpha, gt, v1_img, al_img, o.bpa[..., -1])
        for c_, (img, title) in enumerate(zip(panels, cols)):
            ax = axes[r, c_]
            ax.imshow(img, vmin=0, vmax=1, cmap="viridis") if img.ndim == 2 else ax.imshow(img)
            ax.set_xticks([])
            ax.set_yticks([])
            if r == 0:
                ax.set_title(title, fontsize=8)
        axes[r, 0].set_ylabel(
            f"frame {f.index}\nV1 err {err:.2f}\nalpha err {err_alpha:.2f}", fontsize=7
        )
        info.append({"frame": int(f.index), "v1_map_error": err, "alpha_map_error": err_alpha,
                     "mean_alpha": float(o.alpha.mean())})  # fmt: skip
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return info
