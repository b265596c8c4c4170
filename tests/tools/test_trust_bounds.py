"""map-eval trust-bounds: the per-pixel columns (border band, faint pixels, distances) and the
AUROCs of the reference scores against a brute-force pairwise count; one end-to-end run."""

from __future__ import annotations

import json

import numpy as np
import pytest
from evmap.tools.lab.eval_trust_bounds import (
    changed_label_references,
    detection_figures,
    pixel_rows,
)


def _pairwise_auroc(score, positive):
    """P(score of a positive > score of a negative), ties half: every pair counted."""
    s, p = np.asarray(score, float), np.asarray(positive, bool)
    diff = s[p][:, None] - s[~p][None, :]
    return float(((diff > 0) + 0.5 * (diff == 0)).mean())


def _frames():
    h, w = 8, 8
    clean = np.full((h, w, 3), 100, np.uint8)
    noise = np.zeros((h, w), bool)
    noise[:, :4] = True  # the left half is the patch
    rgb = clean.copy()
    rgb[:4, :4] = 200  # the top of the patch visibly changed, its bottom not at all (faint)
    alpha = np.where(noise, 0.2, 0.9)
    alpha[4:, :4] = 0.8  # the faint pixels keep a high alpha
    changed = np.zeros((h, w), bool)
    changed[:2, :6] = True  # labels changed in the patch's top and just right of it
    doubt = np.where(changed, 0.6, 0.1)
    return clean, rgb, noise, alpha, changed, doubt


def test_pixel_columns_known_answers():
    clean, rgb, noise, alpha, changed, doubt = _frames()
    r = pixel_rows(clean, rgb, noise, alpha, changed, doubt, band_px=1, stride=1)
    far = r["far"].reshape(8, 8)
    # the band is one column each side of the border (columns 3 and 4); the image edge is no border
    assert (~far[:, 3:5]).all() and far[:, [0, 1, 2, 5, 6, 7]].all()
    dist = r["dist"].reshape(8, 8)
    np.testing.assert_array_equal(dist[0], [0, 0, 0, 0, 1, 2, 3, 4])
    delta = r["delta"].reshape(8, 8)
    assert delta[0, 0] == pytest.approx(100.0) and delta[7, 0] == 0.0
    np.testing.assert_allclose(r["score"], 1 - alpha.ravel())
    sub = pixel_rows(clean, rgb, noise, alpha, changed, doubt, band_px=1, stride=4)
    np.testing.assert_array_equal(sub["noise"], noise[::4, ::4].ravel())


def test_figures_equal_brute_force_pairwise_counts():
    clean, rgb, noise, alpha, changed, doubt = _frames()
    none = np.zeros_like(noise)
    bad = pixel_rows(clean, rgb, noise, alpha, changed, doubt, 1, 1)
    good = pixel_rows(clean, clean, none, np.full((8, 8), 0.85), none, np.full((8, 8), 0.1), 1, 1)
    f = detection_figures([bad], [good], faint_grey=3.0)
    score = np.concatenate([bad["score"], good["score"]])
    pos = np.concatenate([bad["noise"], good["noise"]])
    ch = np.concatenate([bad["changed"], good["changed"]])
    far = np.concatenate([bad["far"], good["far"]])
    assert f["auroc_corrupted"] == pytest.approx(_pairwise_auroc(score, pos))
    assert f["auroc_corrupted_away_from_borders"] == pytest.approx(
        _pairwise_auroc(score[far], pos[far])
    )
    assert f["auroc_label_changed"] == pytest.approx(_pairwise_auroc(score, ch))
    # rows 0-3 of the patch changed by 100 grey levels; the 5x5 mean carries that two rows
    # down, so only rows 6 and 7 (8 of 32 patch pixels) are faint
    assert f["faint_patch_share"] == pytest.approx(8 / 32)
    assert f["mean_alpha_corrupted"] == pytest.approx((16 * 0.2 + 16 * 0.8) / 32)
    refs = changed_label_references([bad], [good])
    d = np.concatenate([bad["doubt"], good["doubt"]])
    assert refs["doubt"] == pytest.approx(1.0)  # this doubt marks exactly the changed labels
    assert refs["exact_mask"] == pytest.approx(_pairwise_auroc(pos.astype(float), ch))
    assert refs["exact_mask_plus_doubt"]["auroc"] == pytest.approx(
        max(_pairwise_auroc(pos + lam * d, ch) for lam in (0.25, 0.5, 1, 2, 4, 8, 16))
    )
    assert refs["changed_share_of_corrupted_pixels"] == pytest.approx(12 / 64)
    assert refs["changed_outside_patch_share"] == pytest.approx(4 / 12)


def test_trust_bounds_cli_end_to_end(tmp_path):
    from evmap.tools.cli import eval_app
    from typer.testing import CliRunner

    runner = CliRunner()
    seq = "synthetic://room?n_frames=2&width=160&height=120&seed=3"
    res = runner.invoke(eval_app, ["trust-bounds", seq, "--kinds", "gaussian_noise", "--severities", "5",
                                   "--stride", "2", "--out", str(tmp_path), "-q"])  # fmt: skip
    assert res.exit_code == 0, res.output
    r = json.loads((tmp_path / "results.json").read_text())
    assert list(r["per_kind"]) == ["gaussian_noise"] and r["frames"] == 2
    assert r["alpha_checkpoint"].endswith("alpha_rgb_mask.pt")
    # heavy noise is plain to the shipped alpha away from the patch borders; its blurred border
    # is what the band leaves out
    f = r["per_kind"]["gaussian_noise"]
    assert f["auroc_corrupted_away_from_borders"] > max(0.98, f["auroc_corrupted"])
    assert f["faint_patch_share"] == 0.0  # noise of sigma 0.38 moves every pixel
    assert r["pooled"] == f  # one kind: pooled is that kind
    assert "| pooled |" in (tmp_path / "table.md").read_text()
    bad = runner.invoke(
        eval_app, ["trust-bounds", seq, "--severities", "x", "--out", str(tmp_path)]
    )
    assert bad.exit_code == 2 and "error" in bad.output and "Traceback" not in bad.output
