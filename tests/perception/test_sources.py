"""Several networks as sources (perception/sources.py): the closed-form combination against
Dempster over the whole power set, the coarsening of a finer vocabulary by hand, the grids, and
map-build with an ensemble of the real presets (its conflict used and reported, bad input)."""

from __future__ import annotations

import itertools
import json

import numpy as np
import pytest
import torch
from evmap.perception.sources import EnsembleSegmenter, combine, fold_matrix
from torch import nn


def _bpa(e: np.ndarray) -> dict[frozenset, float]:
    """Singletons and Θ of evidence ``e (K,)``: ``m_k = e_k / S``, ``m(Θ) = K / S``."""
    k = len(e)
    s = e.sum() + k
    out = {frozenset([j]): e[j] / s for j in range(k)}
    out[frozenset(range(k))] = k / s
    return out


def _dempster_power_set(m1: dict, m2: dict) -> tuple[dict, float]:
    """Dempster's rule over every pair of focal sets (any subsets), normalised."""
    out: dict[frozenset, float] = {}
    conflict = 0.0
    for (a, wa), (b, wb) in itertools.product(m1.items(), m2.items()):
        if a & b:
            out[a & b] = out.get(a & b, 0.0) + wa * wb
        else:
            conflict += wa * wb
    return {s: w / (1 - conflict) for s, w in out.items()}, conflict


@pytest.mark.parametrize("seed", range(5))
def test_dempster_in_evidence_equals_the_power_set_rule(seed):
    rng = np.random.default_rng(seed)
    k = 3
    e1, e2 = rng.gamma(0.7, 3.0, k), rng.gamma(0.7, 3.0, k)
    e, c = combine(torch.tensor(e1), torch.tensor(e2), "dempster")
    ref, ref_c = _dempster_power_set(_bpa(e1), _bpa(e2))
    got = _bpa(e.numpy())
    assert set(ref) <= set(got)  # singletons and Θ only: nothing lands on a pair
    for s, w in ref.items():
        assert got[s] == pytest.approx(w, abs=1e-12)
    assert float(c) == pytest.approx(ref_c, abs=1e-12)
    cum, c2 = combine(torch.tensor(e1), torch.tensor(e2), "cumulative")
    np.testing.assert_allclose(cum.numpy(), e1 + e2)
    assert float(c2) == pytest.approx(ref_c, abs=1e-12)  # the conflict is the sources', either rule


def test_hand_computed_conflict_and_a_vacuous_source():
    """K = 2, e₁ = (8, 0), e₂ = (0, 8): m₁ = (0.8, 0, 0.2), m₂ = (0, 0.8, 0.2), conflict 0.64; a
    source with no evidence leaves the other as it is, with no conflict."""
    e, c = combine(torch.tensor([8.0, 0.0]), torch.tensor([0.0, 8.0]))
    assert float(c) == pytest.approx(0.64)
    np.testing.assert_allclose(e.numpy(), [8.0, 8.0])  # m = (0.16, 0.16, 0.04) / 0.36
    e, c = combine(torch.tensor([3.0, 1.0]), torch.zeros(2))
    np.testing.assert_allclose(e.numpy(), [3.0, 1.0])
    assert float(c) == 0.0
    with pytest.raises(ValueError, match="unknown combination rule"):
        combine(torch.ones(2), torch.ones(2), "yager")


def test_a_finer_vocabulary_is_coarsened_exactly():
    """Fine (other, wall, sofa, armchair) into coarse (other, wall, sofa): armchair goes to other.
    e_f = (1, 2, 3, 4), K_f = 4, S = 14: m = (1, 2, 3, 4) / 14 and Θ 4/14. The coarse BPA keeps Θ
    and adds the masses that meet: (1 + 4, 2, 3) / 14, Θ 4/14."""
    fine, coarse = ("other", "wall", "sofa", "armchair"), ("other", "wall", "sofa")
    m = fold_matrix(fine, coarse, "net")
    assert m.tolist() == [[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 0, 0]]
    e_f = np.array([1.0, 2.0, 3.0, 4.0])
    e_c = (e_f @ m) * len(coarse) / len(fine)
    s = e_c.sum() + len(coarse)
    np.testing.assert_allclose(np.append(e_c, len(coarse)) / s, np.array([5, 2, 3, 4]) / 14)
    assert fold_matrix(coarse, coarse, "net") is None
    with pytest.raises(ValueError, match="net2: class 'other' has no class of the same name"):
        fold_matrix(fine, ("wall", "sofa", "floor"), "net2")


class _Fixed(nn.Module):
    """A segmenter whose coarse evidence is a fixed grid ``(1, K, h, w)``."""

    def __init__(self, ev: torch.Tensor) -> None:
        super().__init__()
        self.ev = ev

    def coarse_evidence(self, x):
        return self.ev

    def forward(self, x):
        return torch.nn.functional.interpolate(self.ev, size=x.shape[-2:], mode="nearest")


def test_the_ensemble_reads_the_other_grids_at_the_first_ones_cell_centres():
    """Source 1 on 2×2 cells, source 2 (a finer vocabulary) on 4×4: cell (0, 1) of the first grid
    reads the second at its centre (rows, columns ⌊(i + ½)·4/2⌋ = 1, 3), fine cell (1, 3)."""
    k = 2
    e1 = torch.zeros(1, k, 2, 2)
    e1[0, 0] = 4.0
    fine = torch.zeros(1, 3, 4, 4)
    fine[0, :, 1, 3] = torch.tensor([0.0, 6.0, 3.0])  # (other, wall, chair) at fine cell (1, 3)
    ens = EnsembleSegmenter([("a", _Fixed(e1), ("other", "wall")), ("b", _Fixed(fine), ("other", "wall", "chair"))])
    out = ens.coarse_evidence(torch.zeros(1, 3, 8, 8))
    assert out.shape == (1, k, 2, 2)
    e2 = torch.tensor([3.0, 6.0]) * k / 3  # chair → other, then K_c / K_f
    want, c = combine(torch.tensor([4.0, 0.0]), e2)
    torch.testing.assert_close(out[0, :, 0, 1], want.float())
    assert float(ens.last_conflict[0, 1]) == pytest.approx(float(c), abs=1e-6)
    assert ens.calls == 1 and set(ens.mean_ms()) == {"a", "b", "combination"}
    with pytest.raises(ValueError, match="two or more"):
        EnsembleSegmenter([("a", _Fixed(e1), ("other", "wall"))])
    # a network that fails on a frame is named (map-build then stops or skips that frame)
    broken = torch.full((1, 3, 4, 4), float("nan"))
    bad = EnsembleSegmenter([("a", _Fixed(e1), ("other", "wall")), ("b", _Fixed(broken), ("other", "wall", "chair"))])
    with pytest.raises(ValueError, match="network b of the ensemble produced NaN or inf evidence"):
        bad.coarse_evidence(torch.zeros(1, 3, 8, 8))


def test_map_build_with_an_ensemble_of_real_presets(shared_data, shared_models, tmp_path):
    """Two Replica frames labelled by MOSAIC + ADE20K: the networks' conflict is reported, and it
    lowers the trust (the same run with --source-conflict-weight 0 keeps the eyes' α)."""
    from evmap.tools.cli import build_app
    from typer.testing import CliRunner

    seq = str(shared_data / "replica-office0-sem")
    runs = {}
    for w in ("1", "0"):
        out = tmp_path / f"w{w}"
        res = CliRunner().invoke(build_app, [seq, "--segmenter", "mosaic+ade20k", "-n", "2", "--source-conflict-weight",
                                             w, "--out", str(out), "-q", "--overlap", "off"])  # fmt: skip
        assert res.exit_code == 0, res.output
        runs[w] = json.loads((out / "metrics.json").read_text())
    one, zero = runs["1"], runs["0"]
    assert 0.0 < one["mean_source_conflict"] < 1.0
    assert one["mean_source_conflict"] == pytest.approx(zero["mean_source_conflict"], abs=1e-6)
    assert one["mean_alpha"] < zero["mean_alpha"]
    assert set(one["source_ms_per_frame"]) == {"mosaic", "ade20k", "combination"}
    assert one["segmenter"] == "mosaic+ade20k" and one["labelled_by"].startswith("mosaic+ade20k ")
    from evmap.mapping.voxel_map import VoxelMap

    view = VoxelMap.load(tmp_path / "w1" / "map.npz").decode()  # per voxel, beside the frames' conflict
    assert view.mean_source_conflict is not None and 0.0 < float(view.mean_source_conflict.mean()) < 1.0
    for bad, why in ((["--segmenter", "mosaic+nope"], "presets joined by +"),
                     (["--segmenter", "mosaic+ade20k", "--checkpoint", "x.tflite"], "drop --checkpoint")):  # fmt: skip
        res = CliRunner().invoke(build_app, [seq, *bad, "-n", "1", "--out", str(tmp_path / "bad"), "-q"])
        assert res.exit_code == 2, res.output
        assert why in res.output.strip().splitlines()[-1] and "Traceback" not in res.output


@pytest.mark.parametrize("seed", range(4))
def test_sets_meet_singletons_as_dempster_over_the_power_set(seed):
    """K = 4 and a source on overlapping sets {0, 1}, {1, 2}, {3} and Θ: the closed form gives the
    power set's masses on every singleton, set and Θ, and its conflict."""
    from evmap.perception.set_evidence import combine_sets

    rng = np.random.default_rng(seed)
    member = np.array([[1, 1, 0, 0], [0, 1, 1, 0], [0, 0, 0, 1], [1, 1, 1, 1]], bool)
    sets = [frozenset(np.flatnonzero(r)) for r in member]
    e1, e2 = rng.gamma(0.7, 3.0, 4), rng.gamma(0.7, 3.0, 4)
    m1 = _bpa(e1)
    s2 = e2.sum() + 4
    m2 = {frozenset(range(4)): 4 / s2}
    for a, x in zip(sets, e2 / s2):
        m2[a] = m2.get(a, 0.0) + x
    ref, ref_c = _dempster_power_set(m1, m2)
    single, on_sets, theta, c = combine_sets((e1 / (e1.sum() + 4))[None], np.array([4 / (e1.sum() + 4)]),
                                             (e2 / s2)[None], np.array([4 / s2]), member)  # fmt: skip
    for k in range(4):  # the set {3} is the singleton 3
        extra = on_sets[0, 2] if k == 3 else 0.0
        assert single[0, k] + extra == pytest.approx(ref.get(frozenset([k]), 0.0), abs=1e-12)
    for j in (0, 1):
        assert on_sets[0, j] == pytest.approx(ref[sets[j]], abs=1e-12)
    assert on_sets[0, 3] == 0.0 and theta[0] == pytest.approx(ref[frozenset(range(4))], abs=1e-12)
    assert c[0] == pytest.approx(ref_c, abs=1e-12)
    assert set(ref) <= {frozenset([k]) for k in range(4)} | set(sets)
    assert single.sum() + on_sets.sum() + theta.sum() == pytest.approx(1.0)


def test_the_set_refinement_by_hand():
    """Frame (wall, sofa, chair); the source's classes furniture = {sofa, chair}, background =
    {wall}. e₁ = (2, 1, 0): m₁ = (1/3, 1/6, 0), u₁ = 1/2; e₂ = (2, 0): m₂(furniture) = 1/2,
    u₂ = 1/2. Conflict = 1/2·1/2 − 1/6·1/2 = 1/6; normalised singletons (1/5, 1/5, 0),
    m(furniture) = 3/10, m(Θ) = 3/10; furniture goes to the sofa (the chair has no mass):
    m = (1/5, 1/2, 0), e = 3 m / m(Θ) = (2, 5, 0). With e₁ = (2, 0, 0) (m₁ = (2/5, 0, 0), u₁ = 3/5)
    the conflict is 1/5 and the set is shared evenly: (1/4, 3/16, 3/16), m(Θ) = 3/8 → e = (2, 1.5, 1.5)."""
    from evmap.perception.set_evidence import refine

    member = np.array([[0, 1, 1], [1, 0, 0]], bool)
    e, c = refine(np.array([[2.0, 1.0, 0.0], [2.0, 0.0, 0.0]]), np.array([[2.0, 0.0], [2.0, 0.0]]), member)
    np.testing.assert_allclose(e, [[2.0, 5.0, 0.0], [2.0, 1.5, 1.5]], atol=1e-12)
    np.testing.assert_allclose(c, [1 / 6, 1 / 5], atol=1e-12)
    # sets that are singletons: the closed-form singleton rule, exactly
    rng = np.random.default_rng(3)
    e1, e2 = rng.gamma(0.7, 3.0, (5, 3)), rng.gamma(0.7, 3.0, (5, 3))
    got, got_c = refine(e1, e2, np.eye(3, dtype=bool))
    want, want_c = combine(torch.tensor(e1), torch.tensor(e2))
    np.testing.assert_allclose(got, want.numpy(), rtol=1e-12)
    np.testing.assert_allclose(got_c, want_c.numpy(), atol=1e-12)


def test_a_set_map_file_and_its_refusals(tmp_path):
    from evmap.perception.sources import read_set_map

    frame, src = ("other", "wall", "floor", "chair", "armchair"), ("background", "chair", "bottle")
    f = tmp_path / "sets.txt"
    f.write_text("# VOC-like\nchair: chair, armchair\nbottle: other\nbackground: *, other  # the rest\n")
    m = read_set_map(f, src, frame, "voc")
    assert m.astype(int).tolist() == [[1, 1, 1, 0, 0], [0, 0, 0, 1, 1], [1, 0, 0, 0, 0]]
    for text, why in (("chair: chair\nbottle: other\n", "voc class 'background' is left unmapped"),
                      ("chair: chair\nchair: armchair\n", "voc class 'chair' is mapped twice"),
                      ("sofa: chair\n", "'sofa' is not one of voc's 3 classes"),
                      ("chair: stool\n", "'stool' is not one of the first network's 5 classes"),
                      ("chair chair\n", "expected 'source class: frame classes'"),
                      ("background: *\nchair: other, wall, floor, chair, armchair\nbottle: other\n", "covers no class")):  # fmt: skip
        f.write_text(text)
        with pytest.raises(ValueError, match=why) as exc:
            read_set_map(f, src, frame, "voc")
        assert str(f) in str(exc.value) and "\n" not in str(exc.value)
    with pytest.raises(ValueError, match="cannot read the set map of voc"):
        read_set_map(tmp_path / "none.txt", src, frame, "voc")


def test_the_ensemble_meets_a_set_mapped_source_on_its_sets():
    """Source b (background = {other, wall}, chair = {chair}) on a 1×1 grid: the ensemble's
    evidence and conflict are :func:`refine`'s; the same map with singleton sets is the fold."""
    from evmap.perception.set_evidence import refine

    e1 = torch.tensor([1.0, 3.0, 0.5]).reshape(1, 3, 1, 1)
    e2 = torch.tensor([4.0, 1.0]).reshape(1, 2, 1, 1)
    frame = ("other", "wall", "chair")
    member = np.array([[1, 1, 0], [0, 0, 1]], bool)
    ens = EnsembleSegmenter([("a", _Fixed(e1), frame), ("b", _Fixed(e2), ("background", "chair"))],
                            set_maps={"b": member})  # fmt: skip
    out = ens.coarse_evidence(torch.zeros(1, 3, 4, 4))
    want, c = refine(e1.reshape(1, 3).double().numpy(), e2.reshape(1, 2).double().numpy(), member)
    np.testing.assert_allclose(out.reshape(3).numpy(), want[0], rtol=1e-6)
    assert float(ens.last_conflict[0, 0]) == pytest.approx(float(c[0]), abs=1e-6)
    single = EnsembleSegmenter([("a", _Fixed(e1), frame), ("b", _Fixed(e2), ("background", "chair"))],
                               set_maps={"b": np.array([[0, 1, 0], [0, 0, 1]], bool)})  # fmt: skip
    e2c = torch.tensor([0.0, 4.0, 1.0]) * 3 / 2
    torch.testing.assert_close(single.coarse_evidence(torch.zeros(1, 3, 4, 4)).reshape(3), combine(e1.reshape(3), e2c)[0])
    with pytest.raises(ValueError, match="not a later network"):
        EnsembleSegmenter([("a", _Fixed(e1), frame), ("b", _Fixed(e2), ("background", "chair"))], set_maps={"a": member})
    with pytest.raises(ValueError, match="the set map of b is 2×2, expected 2×3"):
        EnsembleSegmenter([("a", _Fixed(e1), frame), ("b", _Fixed(e2), ("background", "chair"))], set_maps={"b": member[:, :2]})


def test_shafer_discount_by_hand():
    """K = 2, e = (8, 0): m = (0.8, 0), u = 0.2; reliability 0.5 gives m' = (0.4, 0), u' = 0.6,
    e' = 2 · 0.4 / 0.6 = 4/3 — however large e grows, m' stays below 0.5. In an ensemble the
    source is discounted in its own classes before it meets the others."""
    from evmap.perception.sources import shafer_discount

    torch.testing.assert_close(shafer_discount(torch.tensor([8.0, 0.0]), 0.5), torch.tensor([4 / 3, 0.0]))
    big = shafer_discount(torch.tensor([1e9, 0.0]), 0.5)
    assert float(big[0] / (big.sum() + 2)) == pytest.approx(0.5, abs=1e-6)
    torch.testing.assert_close(shafer_discount(torch.tensor([3.0, 1.0]), 1.0), torch.tensor([3.0, 1.0]))
    assert float(shafer_discount(torch.tensor([3.0, 1.0]), 0.0).sum()) == 0.0
    e1 = torch.tensor([1.0, 3.0]).reshape(1, 2, 1, 1)
    e2 = torch.tensor([8.0, 0.0]).reshape(1, 2, 1, 1)
    names = ("other", "wall")
    ens = EnsembleSegmenter([("a", _Fixed(e1), names), ("b", _Fixed(e2), names)], reliability={"b": 0.5})
    want = combine(torch.tensor([1.0, 3.0]), torch.tensor([4 / 3, 0.0]))[0]
    torch.testing.assert_close(ens.coarse_evidence(torch.zeros(1, 3, 2, 2)).reshape(2), want)
    for bad, why in (({"c": 0.5}, "not a network of the ensemble"), ({"b": 1.5}, r"must lie in \[0, 1\]")):
        with pytest.raises(ValueError, match=why):
            EnsembleSegmenter([("a", _Fixed(e1), names), ("b", _Fixed(e2), names)], reliability=bad)


def test_map_build_with_a_coarser_network_on_sets(shared_data, shared_models, tmp_path):
    """MOSAIC + ESPNetv2-VOC (VOC's 21 classes as sets of ADE20K's 32, the shipped set map) on two
    Replica frames: it runs on its own grid, its conflict is reported; bad set maps and
    reliabilities are refused in one line."""
    from evmap.tools.cli import build_app
    from evmap.tools.config import DEFAULT_SET_MAPS
    from evmap.tools.perception_loader import SegmenterOptions, load_segmenter
    from typer.testing import CliRunner

    ens = load_segmenter("mosaic+espnetv2-voc", None, SegmenterOptions(models=str(shared_models)))[0]
    member = ens.sets[1]  # background covers the room's surfaces and 'other'; chair the two chairs
    assert member.shape == (21, 32) and ens.folds[1] is None
    ade = ens.class_names
    assert {ade[k] for k in np.flatnonzero(member[0])} >= {"wall", "floor", "ceiling", "rug", "other"}
    assert {ade[k] for k in np.flatnonzero(member[9])} == {"chair", "armchair"}
    assert not member[0, [ade.index(n) for n in ("chair", "armchair", "sofa", "table", "person", "plant", "car")]].any()
    assert DEFAULT_SET_MAPS["espnetv2-voc"].is_file()
    voc = ens.parts[1]  # scored on its file's own 240×320 grid, at the image's size when asked
    assert tuple(voc.coarse_evidence(torch.rand(1, 3, 480, 640)).shape) == (1, 21, 240, 320)
    assert tuple(voc(torch.rand(1, 3, 120, 160)).shape) == (1, 21, 120, 160)

    seq = str(shared_data / "replica-office0-sem")
    out = tmp_path / "voc"
    res = CliRunner().invoke(build_app, [seq, "--segmenter", "mosaic+espnetv2-voc", "-n", "2", "--source-reliability",
                                         "espnetv2-voc=0.5", "--out", str(out), "-q", "--overlap", "off"])  # fmt: skip
    assert res.exit_code == 0, res.output
    m = json.loads((out / "metrics.json").read_text())
    assert set(m["source_ms_per_frame"]) == {"mosaic", "espnetv2-voc", "combination"}
    assert 0.0 < m["mean_source_conflict"] < 0.5  # a reliability of 0.5 commits at most half the mass
    bad_map = tmp_path / "sets.txt"
    bad_map.write_text("background: *\n")
    for bad, why in ((["--source-sets", f"espnetv2-voc={bad_map}"], "class 'aeroplane' is left unmapped (and 19 more)"),
                     (["--source-sets", "mosaic=x.txt"], "'mosaic' is not one of espnetv2-voc"),
                     (["--source-reliability", "espnetv2-voc=2"], "must lie in [0, 1]"),
                     (["--source-reliability", "espnetv2-voc=high"], "not a number"),
                     (["--segmenter", "ade20k-150+espnetv2-voc"], "give its set map: --source-sets espnetv2-voc=FILE")):  # fmt: skip
        res = CliRunner().invoke(build_app, [seq, "--segmenter", "mosaic+espnetv2-voc", *bad, "-n", "1",
                                             "--out", str(tmp_path / "bad"), "-q"])  # fmt: skip
        assert res.exit_code == 2, res.output
        assert why in res.output.strip().splitlines()[-1] and "Traceback" not in res.output
