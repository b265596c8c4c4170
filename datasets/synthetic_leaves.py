"""``synthetic://leaves`` — clean images with the statistics of natural photographs (dead leaves).

The dead-leaves model (Matheron; Lee, Mumford & Huang 2001, "Occlusion models for natural
images") drops opaque shapes whose sizes follow a power law ``p(r) ∝ r⁻³``, each hiding the ones
below it. Its images share what makes photographs photographs: a power spectrum that falls as a
power of the frequency (here as steeply as the ADE20K photos' in ``../shared``:
``tests/datasets/test_leaves.py``), the same statistics at every scale (an image and its
half-size copy look alike), and flat regions bounded by sharp occlusion edges. Baradad et al. (NeurIPS 2021, "Learning to see by
looking at noise") show that such images teach low-level vision that carries over to real photos.

Here they are clean *negatives* for label-free trust: thousands of images in which the things the
``dark``, ``fog``, ``overexposure``, ``gaussian_noise`` and ``motion_blur`` corruptions are easily
confused with occur cleanly — near-black and near-white surfaces, soft shading and shadows,
fine spatially correlated texture (fractal ``1/f^β`` grain, stripes), every object size. Each
image is rendered at twice its size and area-averaged (anti-aliased edges), then blurred by a
small optical point-spread function and given a faint sensor noise (mostly in brightness), as a
camera records a scene.

Frames carry ``rgb`` only (no depth, poses or labels): they feed ``map-train --target mask``
(``--also synthetic://leaves?n_frames=…``) and nothing that maps. Deterministic per ``seed``
and frame index.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
from scipy import ndimage

from .frame import BaseSequence, DatasetError, Frame, require_image_size
from .registry import register_synthetic

SHAPES = ("disk", "ellipse", "rectangle")
TEXTURES = ("flat", "shading", "fractal", "stripes")
TEXTURE_P = (0.3, 0.25, 0.3, 0.15)
"""How often a leaf is flat, shaded by a linear gradient, grained or striped."""
SENSOR_NOISE = (0.3, 1.5)
"""Range of the sensor noise's standard deviation, in grey levels of 255 (the ``gaussian_noise``
corruption starts at 20)."""
EXPOSURE = (0.7, 1.4)
"""``saturate``: the range of an image's exposure, a factor on its brightness (log-uniform)."""
CHROMA_NOISE = 0.25
"""The sensor noise of each colour channel on its own, relative to the noise all three share."""


def fractal_field(shape: tuple[int, int], beta: float, rng: np.random.Generator) -> np.ndarray:
    """``(H, W)`` Gaussian noise with power spectrum ``∝ 1/f^β``, zero mean and unit std."""
    h, w = shape
    fy = np.fft.fftfreq(h)[:, None]
    fx = np.fft.rfftfreq(w)[None, :]
    f = np.sqrt(fx**2 + fy**2)
    f[0, 0] = 1.0
    spectrum = (rng.normal(size=f.shape) + 1j * rng.normal(size=f.shape)) * f ** (-beta / 2)
    spectrum[0, 0] = 0.0
    field = np.fft.irfft2(spectrum, s=(h, w))
    return field / max(float(field.std()), 1e-12)


def leaf_color(rng: np.random.Generator) -> np.ndarray:
    """An RGB colour in ``[0, 1]`` ``(3,)`` (an image draws a palette of them): a quarter
    near-black, a quarter near-white, the rest in between; mostly weak saturation, as surfaces in
    photographs have."""
    u = rng.uniform()
    if u < 0.25:
        lum = rng.uniform(0.02, 0.15)
    elif u < 0.5:
        lum = rng.uniform(0.7, 0.97)
    else:
        lum = rng.uniform(0.15, 0.7)
    hue = rng.uniform(0, 2 * np.pi)
    sat = rng.uniform(0, 1) ** 2 * 0.7
    tint = np.cos(hue + np.array([0.0, 2 * np.pi / 3, 4 * np.pi / 3]))
    return np.clip(lum * (1 + sat * tint), 0, 1)


def _shape_mask(kind: str, yy: np.ndarray, xx: np.ndarray, r: float, rng) -> np.ndarray:
    if kind == "disk":
        return yy**2 + xx**2 <= r**2
    theta = rng.uniform(0, np.pi)
    c, s = np.cos(theta), np.sin(theta)
    u, v = c * xx + s * yy, -s * xx + c * yy
    aspect = rng.uniform(0.25, 1.0)
    if kind == "ellipse":
        return (u / r) ** 2 + (v / (r * aspect)) ** 2 <= 1
    return (np.abs(u) <= r) & (np.abs(v) <= r * aspect)


def _texture(kind: str, yy, xx, r, fields, rng) -> np.ndarray:
    """Multiplicative luminance factor of a leaf over its box ``(h, w)`` (1 = flat)."""
    if kind == "flat":
        return np.ones(yy.shape)
    if kind == "shading":
        theta = rng.uniform(0, 2 * np.pi)
        g = rng.uniform(0.1, 0.6)
        return np.clip(1 + g * (np.cos(theta) * xx + np.sin(theta) * yy) / max(r, 1.0), 0.2, 2.0)
    if kind == "fractal":
        field = fields[rng.integers(len(fields))]
        return np.exp(rng.uniform(0.05, 0.4) * field)
    theta = rng.uniform(0, np.pi)  # stripes: a period of 3-40 output pixels (6-80 here)
    period = rng.uniform(6, 80)
    phase = (np.cos(theta) * xx + np.sin(theta) * yy) * 2 * np.pi / period
    wave = np.sin(phase)
    if rng.uniform() < 0.5:  # square stripes, softened
        wave = np.tanh(4 * wave)
    return 1 + rng.uniform(0.1, 0.4) * wave


def render_leaves(
    height: int,
    width: int,
    rng: np.random.Generator,
    n_leaves: int | None = None,
    saturate: bool = False,
) -> npt.NDArray[np.uint8]:
    """One clean dead-leaves image ``(height, width, 3)`` uint8 (see the module). ``saturate``:
    the camera saturates as a sensor does: the scene's brightness is not cut at white before the
    optics and the noise, the image's exposure is drawn in :data:`EXPOSURE`, and what exceeds white
    clips to exactly 255 after the noise (flat, noiseless white, as in photographs of lamps,
    windows and white walls in strong light)."""
    ss = 2  # supersampling
    top = np.inf if saturate else 1.0  # the brightness cut before the camera
    h, w = height * ss, width * ss
    img = np.empty((h, w, 3))
    img[:] = leaf_color(rng)
    # shared by all grained leaves (each cut at its own place)
    fields = [fractal_field((h, w), rng.uniform(1.6, 2.8), rng) for _ in range(2)]
    # the smallest leaf: 2 (a busy view) to 40 output pixels (a few large surfaces)
    rmin, rmax = ss * float(np.exp(rng.uniform(np.log(2), np.log(40)))), 0.6 * min(h, w)
    palette = [leaf_color(rng) for _ in range(int(rng.integers(3, 8)))]
    # r ~ r^-3 on [rmin, rmax] (inverting its distribution function), in random order: each new
    # leaf lies on top, so once the view is covered it is a dead-leaves image
    if n_leaves is None:
        mean_area = 2 * np.pi * rmin**2 * np.log(rmax / rmin)
        n_leaves = int(rng.uniform(2.0, 4.0) * h * w / mean_area)
    u = rng.uniform(size=n_leaves)
    radii = 1 / np.sqrt(u / rmax**2 + (1 - u) / rmin**2)
    for r in radii:
        cy, cx = rng.uniform(-0.1 * h, 1.1 * h), rng.uniform(-0.1 * w, 1.1 * w)
        y0, y1 = max(int(cy - r), 0), min(int(cy + r) + 1, h)
        x0, x1 = max(int(cx - r), 0), min(int(cx + r) + 1, w)
        if y0 >= y1 or x0 >= x1:
            continue
        yy, xx = np.mgrid[y0:y1, x0:x1].astype(np.float64)
        yy -= cy
        xx -= cx
        mask = _shape_mask(SHAPES[rng.integers(len(SHAPES))], yy, xx, r, rng)
        if not mask.any():
            continue
        kind = TEXTURES[rng.choice(len(TEXTURES), p=TEXTURE_P)]
        tex = _texture(kind, yy, xx, r, [f[y0:y1, x0:x1] for f in fields], rng)
        color = palette[rng.integers(len(palette))] * np.exp(rng.normal(0, 0.15, 3))
        img[y0:y1, x0:x1][mask] = np.clip(color[None, :] * tex[mask][:, None], 0, top)
    if rng.uniform() < 0.5:  # illumination: soft shadows and light over the whole view
        light = fractal_field((h, w), 3.5, rng)
        img *= np.exp(rng.uniform(0.1, 0.5) * light)[..., None]
    img = np.clip(img, 0, top).reshape(height, ss, width, ss, 3).mean(axis=(1, 3))
    sigma = rng.uniform(0.3, 0.8)  # optics
    img = ndimage.gaussian_filter(img, (sigma, sigma, 0), mode="nearest")
    if saturate:
        img = img * float(np.exp(rng.uniform(*np.log(EXPOSURE))))
    # sensor noise, mostly in brightness (a camera's demosaicing and compression smooth colour)
    sigma_noise = rng.uniform(*SENSOR_NOISE) / 255
    img = img + rng.normal(0, sigma_noise, img.shape[:2])[..., None]
    img = img + rng.normal(0, CHROMA_NOISE * sigma_noise, img.shape)
    return np.clip(np.round(img * 255), 0, 255).astype(np.uint8)


@register_synthetic("leaves")
class LeavesDataset(BaseSequence):
    """Clean dead-leaves images (see the module), one per frame.

    Args:
        n_frames: number of images (200).
        width, height: image size in pixels (320 x 240).
        seed: the images' seed; frame ``i`` is the same image for every ``n_frames``.
        saturate: the camera saturates (see :func:`render_leaves`; False: white is cut before
            the optics and the noise, so no region is exactly flat white).
    """

    def __init__(
        self,
        n_frames: int = 200,
        width: int = 320,
        height: int = 240,
        seed: int = 0,
        saturate: bool = False,
    ):
        if not isinstance(saturate, bool):
            raise DatasetError(
                f"synthetic://leaves: saturate must be true or false, got {saturate!r}"
            )
        require_image_size("synthetic://leaves", n_frames, width, height)
        self.n_frames, self.width, self.height, self.seed = (
            int(n_frames),
            int(width),
            int(height),
            int(seed),
        )
        self.saturate = saturate
        self.name = "synthetic-leaves"

    def __len__(self) -> int:
        return self.n_frames

    def _load(self, i: int) -> Frame:
        rng = np.random.default_rng([self.seed, i])
        rgb = render_leaves(self.height, self.width, rng, saturate=self.saturate)
        return Frame(index=i, timestamp_s=float(i), rgb=rgb, meta={"source": f"leaves {i}"})
