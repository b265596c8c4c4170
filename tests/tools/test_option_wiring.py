"""map-build's options change the map the way their definitions say, on a scene computed by hand:
two 2×2 RGB-D frames whose four pixels all land in one voxel, with precomputed evidence (and α) per
frame, so every fused number has a closed form."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from evmap.mapping.voxel_map import VoxelMap
from evmap.tools.cli import build_app
from tiny_scenes import write_tiny_scene
from typer.testing import CliRunner

runner = CliRunner()
E1 = np.array([4.0, 1.0, 0.0])  # frame 0 evidence, every pixel
E2 = np.array([0.0, 3.0, 1.0])  # frame 1
A = (0.5, 0.25)  # α of frame 0 and frame 1 in the files
K = 3


def _scene(tmp_path):
    """A 7-Scenes folder (2 frames of 2×2 pixels at 1 m, all in one 0.1 m voxel) + predictions."""
    return write_tiny_scene(tmp_path, [E1, E2], list(A))


def _run(tmp_path, *options, name="out"):
    seq, pred = (
        _scene(tmp_path)
        if not (tmp_path / "seq").exists()
        else (tmp_path / "seq", tmp_path / "pred")
    )
    out = tmp_path / name
    res = runner.invoke(build_app, [str(seq), "--predictions", str(pred), "--voxel-size-m", "0.1", "--out", str(out),
                                    "-q", *options])  # fmt: skip
    assert res.exit_code == 0, res.output
    v = VoxelMap.load(out / "map.npz").decode()
    assert len(v) == 1
    return v


def bpa(e):
    s = e.sum() + K
    return np.append(e / s, K / s)


def dempster_brute(*ms):
    """Dempster over the full power set of {0, 1, 2} (singletons and Θ carry the mass)."""
    sets = [frozenset([k]) for k in range(K)] + [frozenset(range(K))]
    acc = {s: m for s, m in zip(sets, ms[0])}
    conflicts = []
    for m in ms[1:]:
        new, c = {}, 0.0
        for (s1, w1), (s2, w2) in itertools.product(acc.items(), zip(sets, m)):
            inter = s1 & s2
            if inter:
                new[inter] = new.get(inter, 0.0) + w1 * w2
            else:
                c += w1 * w2
        acc = {s: w / (1 - c) for s, w in new.items()}
        conflicts.append(c)
    return np.array([acc.get(s, 0.0) for s in sets]), conflicts


def test_fusion_rules_give_their_closed_forms(tmp_path):
    m, (c,) = dempster_brute(bpa(E1), bpa(E2))
    v = _run(tmp_path, "--discount", "none", "--fusion", "dempster", name="dempster")
    np.testing.assert_allclose(v.masses[0], m[:K], atol=1e-5)
    np.testing.assert_allclose(v.ignorance[0], m[K], atol=1e-5)
    np.testing.assert_allclose(v.conflict[0], c, atol=1e-5)
    np.testing.assert_allclose(v.probs[0], m[:K] + m[K] / K, atol=1e-5)
    assert v.n_obs[0] == 2  # frame_mean: one source per frame

    v = _run(tmp_path, "--discount", "none", "--fusion", "cumulative", name="cumulative")
    E = E1 + E2
    np.testing.assert_allclose(v.probs[0], (E + 1) / (E.sum() + K), atol=1e-5)

    v = _run(tmp_path, "--discount", "none", "--fusion", "bayes", name="bayes")
    p = ((E1 + 1) / (E1.sum() + K)) * ((E2 + 1) / (E2.sum() + K))
    np.testing.assert_allclose(v.probs[0], p / p.sum(), atol=1e-5)

    v = _run(tmp_path, "--discount", "none", "--fusion", "vote", name="vote")
    np.testing.assert_allclose(v.probs[0], [0.5, 0.5, 0.0], atol=1e-6)  # argmax 0, then argmax 1


def test_per_point_policy_fuses_every_pixel(tmp_path):
    v = _run(tmp_path, "--discount", "none", "--policy", "per_point", name="pp")
    m, _ = dempster_brute(*([bpa(E1)] * 4 + [bpa(E2)] * 4))
    assert v.n_obs[0] == 8
    np.testing.assert_allclose(v.masses[0], m[:K], atol=1e-5)


@pytest.mark.parametrize("mode", ["scale", "shafer", "linear"])
def test_learned_discounts_apply_the_files_alpha_by_their_formula(tmp_path, mode):
    def discounted(e, a):
        if mode == "scale":
            return bpa(a * e)
        if mode == "linear":
            return bpa(a * e + (1 - a))
        b = bpa(e)  # shafer: m̂ = α m, û = 1 − α(1 − u)
        return np.append(a * b[:K], 1 - a * (1 - b[K]))

    v = _run(tmp_path, "--discount", mode, name=mode)
    m, _ = dempster_brute(discounted(E1, A[0]), discounted(E2, A[1]))
    np.testing.assert_allclose(v.masses[0], m[:K], atol=1e-5)
    np.testing.assert_allclose(v.mean_alpha[0], np.mean(A), atol=1e-6)


def test_global_discount_halves_the_evidence(tmp_path):
    (tmp_path / "g.yaml").write_text("perception:\n  global_alpha: 0.5\n")
    v = _run(tmp_path, "--discount", "global", "--config", str(tmp_path / "g.yaml"), name="global")
    m, _ = dempster_brute(bpa(E1 / 2), bpa(E2 / 2))
    np.testing.assert_allclose(v.masses[0], m[:K], atol=1e-5)
    assert abs(v.mean_alpha[0] - 0.5) < 1e-6


def test_temperature_override_scales_the_logits():
    """--temperature T: reported probabilities are softmax(log p̂ / T); the fused BPA is not tempered."""
    import torch
    from evmap.perception.perceiver import Perceiver

    e = torch.tensor([[4.0, 1.0, 0.0]])
    p_hat = (e + 1) / (e.sum() + K)
    obs = Perceiver(None, None, "none", temperature=2.0).observe(e, None, None)
    np.testing.assert_allclose(
        obs.probs[0], torch.softmax(torch.log(p_hat[0]) / 2, 0).numpy(), atol=1e-6
    )
    np.testing.assert_allclose(obs.bpa[0], bpa(e[0].numpy()), atol=1e-6)


def test_temperature_option_reaches_the_perceiver(tmp_path):
    from evmap.tools.config import load_config
    from evmap.tools.pipeline import MapBuildPipeline

    cfg = load_config(None, {"data": {"sequence": "synthetic://room?n_frames=1&width=32&height=24"},
                             "perception": {"temperature": 2.0}, "output": {"out_dir": str(tmp_path)}})  # fmt: skip
    pipe = MapBuildPipeline(cfg)
    pipe.run()
    assert pipe.perceiver.temperature == 2.0 and pipe.temperature == 2.0
