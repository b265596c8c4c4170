"""``synthetic://paper`` — the synthetic protocol of the paper's §4.1, with exact ground truth.

Per image (default 200 images of 64x64, K = 4, 30 % noisy pixels):

- labels: K smooth random fields, argmax per pixel → contiguous class regions;
- noise mask: a smooth random field thresholded at its ``1 − noise_fraction`` quantile, so exactly
  ``round(noise_fraction · H · W)`` pixels are noisy, in contiguous blobs;
- evidence, clean pixels: correct class ~ U(4, 6), every other class ~ U(0.5, 1.5);
- evidence, noisy pixels: one wrong class (uniformly chosen) ~ U(3, 5), the correct class
  ~ U(0.5, 2.0), the remaining classes ~ U(0.5, 1.5) (the paper does not state these; we use the
  clean "other" range);
- RGB: clean ~ U(0.7, 1.0), noisy ~ U(0.0, 0.3) per channel, stored as uint8 (``round(255 v)``).

Deterministic per ``(seed, index)``; frames are generated on demand.
"""

from __future__ import annotations

import numpy as np
from scipy.ndimage import gaussian_filter

from .corruptions import blob_mask
from .frame import BaseSequence, DatasetError, Frame
from .registry import register_synthetic


@register_synthetic("paper")
class PaperSyntheticDataset(BaseSequence):
    """The paper's §4.1 synthetic evidence dataset.

    Args:
        n_frames: number of images (200).
        size: image side in pixels (64).
        num_classes: K (4).
        noise_fraction: fraction of noisy pixels per image (0.3).
        seed: base random seed.
        smoothness_px: Gaussian sigma of the random fields (region size).
    """

    def __init__(
        self,
        n_frames: int = 200,
        size: int = 64,
        num_classes: int = 4,
        noise_fraction: float = 0.3,
        seed: int = 0,
        smoothness_px: float = 4.0,
    ) -> None:
        if num_classes < 2:
            raise DatasetError(f"synthetic://paper: num_classes must be >= 2, got {num_classes}")
        if not 0 <= noise_fraction <= 1:
            raise DatasetError(
                f"synthetic://paper: noise_fraction must lie in [0, 1], got {noise_fraction}"
            )
        self.n_frames, self.size, self.num_classes = int(n_frames), int(size), int(num_classes)
        self.noise_fraction, self.seed, self.smoothness_px = (
            float(noise_fraction),
            int(seed),
            smoothness_px,
        )
        self.name = "synthetic-paper"
        self.class_names = tuple(f"class_{k}" for k in range(self.num_classes))

    def __len__(self) -> int:
        return self.n_frames

    def _load(self, i: int) -> Frame:
        return self.view(i, 0)

    def view(self, i: int, v: int = 0) -> Frame:
        """View ``v`` of image ``i``: the same label layout with an independent draw of the noise
        mask, evidence and RGB values — a second, pixel-aligned "frame" of the same scene."""
        h = w = self.size
        k = self.num_classes
        rng = np.random.default_rng([self.seed, i])
        sigma = (0, self.smoothness_px, self.smoothness_px)
        labels = gaussian_filter(rng.standard_normal((k, h, w)), sigma, mode="wrap").argmax(axis=0)
        labels = labels.astype(np.int32)
        if v:
            rng = np.random.default_rng([self.seed, i, v])
        noisy = blob_mask((h, w), self.noise_fraction, rng, self.smoothness_px)

        # Evidence: every class starts at U(0.5, 1.5); then the clean / noisy rules
        evidence = rng.uniform(0.5, 1.5, (h, w, k))
        rows, cols = np.indices((h, w))
        clean_true = rng.uniform(4.0, 6.0, (h, w))
        noisy_true = rng.uniform(0.5, 2.0, (h, w))
        wrong = (labels + rng.integers(1, k, (h, w))) % k
        evidence[rows, cols, labels] = np.where(noisy, noisy_true, clean_true)
        wrong_value = rng.uniform(3.0, 5.0, (h, w))
        evidence[rows[noisy], cols[noisy], wrong[noisy]] = wrong_value[noisy]

        rgb01 = np.where(
            noisy[..., None], rng.uniform(0.0, 0.3, (h, w, 3)), rng.uniform(0.7, 1.0, (h, w, 3))
        )
        return Frame(
            index=i,
            timestamp_s=float(i),
            rgb=np.round(rgb01 * 255).astype(np.uint8),
            labels=labels,
            noise_mask=noisy,
            evidence=evidence.astype(np.float32),
            meta={"generator": "synthetic://paper", "seed": self.seed, "view": v},
        )
