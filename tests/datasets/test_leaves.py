"""synthetic://leaves: clean images with the statistics of photographs (dead leaves)."""

from __future__ import annotations

import numpy as np
import pytest
from evmap.datasets import DatasetError, open_sequence
from evmap.datasets.frame_files import read_rgb
from evmap.datasets.synthetic_leaves import fractal_field, render_leaves
from scipy import ndimage


def spectral_slope(img: np.ndarray, lo: float = 0.02, hi: float = 0.25) -> float:
    """Log-log slope of the grey image's power spectrum between ``lo`` and ``hi`` cycles/pixel."""
    g = img.astype(np.float64)
    g = (g.mean(-1) if g.ndim == 3 else g) - g.mean()
    power = np.abs(np.fft.fft2(g)) ** 2
    h, w = g.shape
    f = np.sqrt(np.fft.fftfreq(w)[None, :] ** 2 + np.fft.fftfreq(h)[:, None] ** 2)
    sel = (f > lo) & (f < hi)
    return float(np.polyfit(np.log(f[sel]), np.log(power[sel]), 1)[0])


@pytest.mark.parametrize("beta", [1.6, 2.0, 2.8])
def test_fractal_field_has_the_asked_spectrum(beta):
    field = fractal_field((256, 256), beta, np.random.default_rng(3))
    assert field.mean() == pytest.approx(0.0, abs=1e-9)
    assert field.std() == pytest.approx(1.0)
    assert spectral_slope(field) == pytest.approx(-beta, abs=0.12)


def test_frames_are_deterministic_and_independent_of_the_sequence_length():
    short = open_sequence("synthetic://leaves?n_frames=3&width=64&height=48&seed=4")
    long = open_sequence("synthetic://leaves?n_frames=9&width=64&height=48&seed=4")
    other = open_sequence("synthetic://leaves?n_frames=3&width=64&height=48&seed=5")
    f = short[2]
    assert f.rgb.shape == (48, 64, 3) and f.rgb.dtype == np.uint8
    assert f.depth_m is None and f.K is None and f.labels is None
    np.testing.assert_array_equal(f.rgb, long[2].rgb)
    assert not np.array_equal(f.rgb, other[2].rgb)
    assert not np.array_equal(f.rgb, short[1].rgb)


def test_bad_options_name_the_generator():
    with pytest.raises(DatasetError, match="synthetic://leaves"):
        open_sequence("synthetic://leaves?width=4")
    with pytest.raises(DatasetError, match="saturate must be true or false"):
        open_sequence("synthetic://leaves?saturate=yes")


def test_images_hold_clean_dark_and_bright_flat_surfaces_and_little_noise():
    """What the corruptions are confused with occurs cleanly: flat near-black and near-white
    surfaces; and the sensor noise lies far below the mildest ``gaussian_noise`` (20 levels)."""
    dark = bright = 0.0
    for i in range(12):
        img = render_leaves(120, 160, np.random.default_rng([0, i])).astype(np.float64)
        y = img.mean(-1)
        local_std = np.sqrt(
            np.maximum(ndimage.uniform_filter(y**2, 5) - ndimage.uniform_filter(y, 5) ** 2, 0)
        )
        flat = local_std < 3
        dark += float((flat & (y < 40)).mean()) / 12
        bright += float((flat & (y > 215)).mean()) / 12
        # noise on flat pixels: the residual of a 3x3 median, in grey levels
        residual = img - ndimage.median_filter(img, size=(3, 3, 1))
        assert residual[flat].std() < 4.0
    assert dark > 0.03 and bright > 0.03


def test_spectrum_lies_within_that_of_real_photographs(shared_data):
    """The power-spectrum slope of the images (the 1/f statistics of natural images) lies in the
    range of the ten real ADE20K photographs."""
    photos = sorted((shared_data / "ade20k-tiny").glob("*.jpg"))
    if not photos:
        pytest.skip("no ADE20K photos")
    real = [spectral_slope(read_rgb(p)) for p in photos]
    leaves = [
        spectral_slope(render_leaves(240, 320, np.random.default_rng([0, i]))) for i in range(8)
    ]
    assert min(real) <= np.mean(leaves) <= max(real)
    assert min(real) - 0.5 <= min(leaves) and max(leaves) <= max(real) + 0.5


def test_a_saturating_camera_clips_bright_surfaces_to_flat_white():
    """``saturate``: what exceeds white after the optics and the noise is exactly 255 over whole
    regions (3x3 windows all white); without it, white is cut before the noise and such regions
    all but vanish."""

    def flat_white_share(saturate: bool) -> float:
        share = 0.0
        for i in range(12):
            img = render_leaves(120, 160, np.random.default_rng([0, i]), saturate=saturate)
            white = (img == 255).all(-1)
            share += float(ndimage.binary_erosion(white, np.ones((3, 3))).mean()) / 12
        return share

    assert flat_white_share(True) > 0.01
    assert flat_white_share(False) < 0.001
    seq = open_sequence("synthetic://leaves?n_frames=2&width=64&height=48&saturate=true")
    assert seq.saturate and seq[1].rgb.shape == (48, 64, 3)
