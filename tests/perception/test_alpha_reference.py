"""The recording's own normal (perception/alpha_reference.py): the statistics map by hand, each
guard of the reference on a synthetic recording whose reference is known, the identity on a
recording that looks like the training camera, and map-build's resolution and warnings."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from evmap.perception.alpha_reference import (
    DEPARTURE,
    MAPPED,
    QUANTILES,
    RecordingReference,
    ReferencedAlpha,
    StatisticsMap,
    banded,
    frame_quantiles,
    load_training_statistics,
    sample_positions,
)
from evmap.tools.cli import build_app
from evmap.tools.config import ALPHA_STATISTICS, DEFAULT_ALPHA
from typer.testing import CliRunner

Q = len(QUANTILES)
BASE = np.linspace(0.01, 0.5, Q)  # a clean frame's quantiles of one energy channel


def _recording(frames, scale_of) -> RecordingReference:
    """A reference whose sample at frame f has every channel's quantiles ``BASE * scale_of(f)``."""
    qs = np.stack([np.tile(BASE * scale_of(f), (len(MAPPED), 1)) for f in frames])
    return RecordingReference(np.asarray(frames), qs, MAPPED)


def test_the_map_by_hand():
    r = np.stack([BASE, BASE])
    m = StatisticsMap(r, np.stack([2 * BASE, BASE**2]), [3, 5])
    v = np.array([0.001, BASE[0], 0.5 * (BASE[3] + BASE[4]), BASE[-1], 1.0])
    # row 0, a gain of 2: twice every value, inside, below and above the quantiles
    np.testing.assert_allclose(m.map_values(0, v), 2 * v, rtol=1e-6)
    # row 1, t = r²: the knots exactly, linear between them, beyond them by the end ratios
    want = [0.001 * BASE[0], BASE[0] ** 2, 0.5 * (BASE[3] ** 2 + BASE[4] ** 2), BASE[-1] ** 2,
            BASE[-1] ** 2 + (1.0 - BASE[-1]) * BASE[-1]]  # fmt: skip
    np.testing.assert_allclose(m.map_values(1, v), want, rtol=1e-6)
    pooled = torch.rand(1, 6, 4, 5)
    out = m.apply(pooled)
    assert torch.equal(out[:, [0, 1, 2, 4]], pooled[:, [0, 1, 2, 4]])  # other channels untouched
    np.testing.assert_allclose(out[0, 3].numpy(), 2 * pooled[0, 3].numpy(), rtol=1e-6)


def test_the_training_cameras_own_spread_is_left_alone():
    """Within a channel's band (log ratio) nothing is mapped; beyond it, the rest of the ratio."""
    r = BASE
    np.testing.assert_array_equal(banded(r, 1.25 * r, np.log(1.3)), r)  # inside the band
    lifted = banded(r, 2.0 * r, 0.3)  # a factor 2, less the band's e^0.3
    np.testing.assert_allclose(lifted + 1e-4, (r + 1e-4) * np.exp(np.log((2 * r + 1e-4) / (r + 1e-4)) - 0.3))
    np.testing.assert_allclose(banded(r, 0.25 * r, 0.0), 0.25 * r)  # no band: the training quantiles
    ref = RecordingReference(np.array([0]), np.tile(r, (len(MAPPED), 1))[None], MAPPED)
    training = {**{n: 1.25 * r for n in MAPPED}, **{f"band:{n}": np.array([np.log(1.3)]) for n in MAPPED}}
    m = ref.map_at(0, training, ["red", "green", "blue", *MAPPED])
    v = np.array([0.0, 0.02, 0.3, 0.9])
    np.testing.assert_allclose(m.map_values(0, v), v, rtol=1e-6)  # the identity


def test_a_burst_at_the_start_is_left_out():
    frames = list(range(0, 120, 10))
    ref = _recording(frames, lambda f: 10.0 if f < 40 else 1.0)  # 4 of 12 samples: a noise burst
    assert ref.departed() == [0, 10, 20, 30]
    for f in (0, 35, 119):
        normal, departed = ref.normal(f)
        np.testing.assert_array_equal(normal, np.tile(BASE, (len(MAPPED), 1)))
        assert sorted(ref.frames[departed].tolist()) == [0, 10, 20, 30]


def test_a_burst_longer_than_half_the_window_becomes_the_normal():
    """The case it cannot handle: 8 of 12 samples corrupted alike are the recording's normal."""
    ref = _recording(list(range(0, 120, 10)), lambda f: 10.0 if f < 80 else 1.0)
    np.testing.assert_array_equal(ref.normal(100)[0], np.tile(10 * BASE, (len(MAPPED), 1)))
    assert ref.departed() == [80, 90, 100, 110]


def test_the_normal_follows_a_slow_change_of_lighting():
    frames = list(range(0, 1001, 10))
    ref = _recording(frames, lambda f: 1.0 + 0.0005 * f)  # contrast up by half over 1000 frames
    assert ref.departed() == []
    for f in (300, 500, 850):  # a window of ±150 frames, symmetric: its median is the centre's
        np.testing.assert_allclose(ref.normal(f)[0], np.tile(BASE * (1 + 0.0005 * f), (len(MAPPED), 1)))
    assert sorted(ref.window_of(500).tolist()) == list(range(35, 66))  # frames 350 … 650
    # a step of 2× is a departure; one just under it is not
    step = _recording(frames, lambda f: 2.05 if f == 500 else 1.0)
    assert step.departed() == [500] and np.log(2.05) > DEPARTURE
    assert _recording(frames, lambda f: 1.95 if f == 500 else 1.0).departed() == []


def test_sample_positions():
    assert sample_positions(0) == [] and sample_positions(1) == [0]
    assert sample_positions(6) == [0, 1, 2, 3, 4, 5]
    assert sample_positions(50) == [*range(0, 50, 3), 49]  # ≥ 16 samples
    assert sample_positions(1000)[:3] == [0, 10, 20] and sample_positions(1000)[-1] == 999
    assert len(sample_positions(100_000)) <= 257


def test_round_trip_and_bad_references():
    ref = _recording([0, 10, 20], lambda f: 1.0 + f / 100)
    back = RecordingReference.from_json(json.loads(json.dumps(ref.to_json())))
    assert np.array_equal(back.quantiles, ref.quantiles) and back.frames.tolist() == [0, 10, 20]
    with pytest.raises(ValueError, match="not an alpha reference"):
        RecordingReference.from_json({"frames": [0], "channels": ["high_pass"], "quantiles": [[1.0, 2.0]]})
    with pytest.raises(ValueError, match="not an alpha reference"):
        RecordingReference.from_json({**ref.to_json(), "channels": ["red"] * len(MAPPED)})


@pytest.fixture(scope="module")
def shipped_net():
    from evmap.perception.checkpoint import load_alpha_net

    return load_alpha_net(DEFAULT_ALPHA["mosaic"])[0].eval()


def test_a_recording_that_looks_like_the_training_camera_keeps_its_alpha(shipped_net):
    """Training quantiles = the recording's own: the map is the identity, α the fixed α."""
    rng = np.random.default_rng(3)
    base = rng.uniform(0.2, 0.8, (1, 3, 1, 1)).astype(np.float32)
    x = torch.from_numpy(np.clip(base + 0.1 * rng.standard_normal((1, 3, 60, 84)).astype(np.float32), 0, 1))
    ra = ReferencedAlpha(shipped_net, {n: BASE for n in MAPPED})
    with pytest.raises(ValueError, match="name none of the channels"):
        ReferencedAlpha(shipped_net, {"red": BASE})
    q = frame_quantiles(ra.statistics(x), ra.plan)
    training = {n: np.round(q[j], 7) for j, n in enumerate(MAPPED)}
    ra = ReferencedAlpha(shipped_net, training)
    with torch.inference_mode():
        ref = ra.build([(7, x)], 1)
        fixed = shipped_net(x)
        np.testing.assert_allclose(ra(x, 7).numpy(), fixed.numpy(), atol=1e-5)
    assert ref.alpha_fixed == pytest.approx(float(fixed.mean()), abs=1e-5)
    assert ref.alpha_referenced == pytest.approx(ref.alpha_fixed, abs=1e-5)


def test_a_smoother_camera_is_read_as_the_training_one(shipped_net):
    """A camera whose energies are all half the training camera's: each energy channel of the
    pooled statistics is doubled before the net (the colour channels are not touched)."""
    rng = np.random.default_rng(4)
    x = torch.from_numpy(rng.uniform(0, 1, (1, 3, 48, 64)).astype(np.float32))
    ra = ReferencedAlpha(shipped_net, {n: BASE for n in MAPPED})
    pooled = ra.statistics(x)
    q = frame_quantiles(pooled, ra.plan)
    ra = ReferencedAlpha(shipped_net, {n: 2 * q[j] for j, n in enumerate(MAPPED)})
    ra.reference = RecordingReference(np.array([0]), q[None], MAPPED)
    mapped = ra._map(0).apply(pooled)
    energies = [3, 4, 5, 6, 7, 8]
    np.testing.assert_allclose(mapped[0, energies].numpy(), 2 * pooled[0, energies].numpy(), rtol=1e-5)
    assert torch.equal(mapped[0, [0, 1, 2, 9, 10]], pooled[0, [0, 1, 2, 9, 10]])


def test_the_shipped_training_statistics():
    stats = load_training_statistics(ALPHA_STATISTICS)
    assert set(MAPPED) <= set(stats)
    for n in MAPPED:  # quantile functions of energies: non-negative, increasing; a band each
        assert np.all(stats[n] >= 0) and np.all(np.diff(stats[n]) >= 0)
        assert 0.1 < stats[f"band:{n}"][0] < 0.5  # a kitchen frame strays 1.1–1.6× from the pool


runner = CliRunner()
ROOM = "synthetic://room?n_frames=8&width=64&height=48&seed=2"


def _build(out, *extra):
    res = runner.invoke(build_app, [ROOM, "--out", str(out), "--backend", "torch", "-q", *extra])
    assert res.exit_code == 0, res.output
    return json.loads((out / "metrics.json").read_text()), (out / "config.yaml").read_text()


def test_map_build_resolves_and_warns(tmp_path):
    # auto: a rendered sequence keeps the α as trained (the α-Nets trained on evmap's renders)
    metrics, config = _build(tmp_path / "auto")
    assert "alpha_reference: fixed" in config and "alpha_reference" not in metrics["references"]
    # a recording corrupted throughout is its own normal, and the run says so
    metrics, config = _build(tmp_path / "dark", "--alpha-reference", "recording", "--corruptions", "dark", "--corruption-region", "full",
                             "--corruption-probability", "1")  # fmt: skip
    assert "alpha_reference: recording" in config
    ref = metrics["references"]["alpha_reference"]
    assert ref["frames"] == list(range(8)) and ref["mean_alpha_fixed"] < 0.5
    assert any("distrusts this recording's normal" in w and "--alpha-reference fixed" in w
               for w in metrics["warnings"]), metrics["warnings"]  # fmt: skip
    # an option that cannot take a reference resolves to fixed, with a warning
    metrics, config = _build(tmp_path / "global", "--alpha-reference", "recording", "--discount", "global")
    assert "alpha_reference: fixed" in config
    assert any("learns no alpha" in w for w in metrics["warnings"]), metrics["warnings"]


@pytest.mark.parametrize("shape", [(1, 11, 121, 163), (2, 6, 7, 1), (1, 6, 1, 300)])
def test_the_compiled_map_equals_numpys(shape, monkeypatch):
    """The numba kernel against np.interp with the tails, on skewed energies with exact knots,
    zeros, NaN and values far beyond the quantiles (run under NUMBA_BOUNDSCHECK=1 in CI)."""
    import evmap.perception.alpha_reference as ar

    rng = np.random.default_rng(sum(shape))
    p = rng.gamma(0.4, 0.05, shape).astype(np.float32)
    c = [3, 5] if shape[1] == 6 else list(range(3, 9))
    r = np.quantile(p[:, c].reshape(len(c), -1) if shape[0] == 1 else p[0, c].reshape(len(c), -1), QUANTILES, axis=1).T
    flat = p.reshape(-1)
    flat[: min(6, flat.size)] = np.array([0.0, r[0, 0], r[0, -1], 50.0, np.nan, r[0, 7]], np.float32)[: min(6, flat.size)]
    m = StatisticsMap(r, 3 * r**1.2 + 0.01, c)
    fast = m.apply(torch.from_numpy(p)).numpy()
    monkeypatch.setattr(ar, "HAVE_NUMBA", False)
    slow = m.apply(torch.from_numpy(p)).numpy()
    np.testing.assert_allclose(fast, slow, rtol=1e-6, atol=1e-9)
    assert np.isnan(fast).sum() == np.isnan(slow).sum()
    inplace = torch.from_numpy(p.copy())
    monkeypatch.setattr(ar, "HAVE_NUMBA", True)
    assert m.apply(inplace, in_place=True).data_ptr() == inplace.data_ptr()
