"""map-eval robustness: gap closed is 0 for none and 1 for the oracle by construction; without
corruption every variant's map is the reference's; the outputs are written."""

from __future__ import annotations

import functools
import json

import numpy as np
import pytest
from evmap.perception import scale_choice
from evmap.tools.lab.eval_robustness import gap_closed, run

ROOM = "synthetic://room?n_frames=14&width=64&height=48&seed=3"


def test_gap_closed_formula():
    assert gap_closed(0.9, 0.8, 1.0) == pytest.approx(0.5)
    assert gap_closed(0.8, 0.8, 1.0) == 0.0 and gap_closed(1.0, 0.8, 1.0) == 1.0
    assert np.isnan(gap_closed(0.9, 0.8, 0.8))


@pytest.fixture(scope="module")
def burst_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("rob")
    with (
        pytest.MonkeyPatch.context() as mp
    ):  # 14 frames: the scale choice waits 3, not a window of 20
        mp.setattr(
            scale_choice, "ScaleChoice", functools.partial(scale_choice.ScaleChoice, warmup=3)
        )
        return out, run(out, ROOM, kinds=("gaussian_noise", "dark"), severities=(5,), corrupted_fraction=0.5,
                        burst_len=4, coverage=0.4, seed=1, eyes_margin=0.05, scale_choice=True,
                        working_scale=24)  # fmt: skip


def test_burst_run(burst_run):
    out, r = burst_run
    v = r["variants"]
    assert r["schedule"]["corrupted_frames"] == 7
    assert v["none"]["gap_closed_corrupted"] == 0.0 and v["oracle"]["gap_closed_corrupted"] == 1.0
    assert v["none"]["gap_closed_miou"] == 0.0 and v["oracle"]["gap_closed_miou"] == 1.0
    # every variant is scored on the same voxels
    assert len({row["common_voxels"] for name, row in v.items() if name != "reference"}) == 1
    net = next(iter(r["pixel"]))
    p = r["pixel"][net]
    # --alpha-working-scale 24: the same net on frames shrunk to 32x24, scored beside it
    assert f"{net}@24" in r["pixel"] and f"alpha:{net}@24" in v
    assert r["alpha_nets"][f"{net}@24"] == f"{r['alpha_nets'][net]} at a shorter side of 24"
    assert r["pixel"][f"{net}@24"]["mean_alpha_clean_frames"] != p["mean_alpha_clean_frames"]
    assert 0.0 <= p["auroc_corrupted"] <= 1.0 and 0.0 < p["mean_alpha_clean_frames"] <= 1.0
    assert set(json.loads((out / "results.json").read_text())["variants"]) == set(v)
    table = (out / "table.md").read_text()
    assert (
        "| oracle |" in table and f"| alpha:{net} |" in table and f"| clean+alpha:{net} |" in table
    )
    assert (out / "by_kind.png").is_file() and (out / "worst_frames.png").is_file()
    # the map-aware variants: scored like the others, with their own pixel figures
    assert {f"alpha:{net}+map", f"clean+alpha:{net}+map"} <= set(v) and f"{net}+map" in r["pixel"]
    assert 0 < r["pixel"][f"{net}+map"]["mean_alpha_clean_frames"] <= p["mean_alpha_clean_frames"]
    assert f"| alpha:{net}+map |" in table
    # map trust frame by frame: the corrupted and the clean run see the same frames, maps and
    # trust until the first corrupted frame, so their figures agree exactly up to there
    written = json.loads((out / "results.json").read_text())  # NaN written as null
    f = written["map_trust_frames"][f"{net}+map"]
    first_bad = r["schedule"]["per_frame"].index(next(e for e in r["schedule"]["per_frame"] if e))
    assert len(f["corrupted_run"]) == len(f["clean_run"]) == r["schedule"]["frames"]
    assert f["corrupted_run"][:first_bad] == f["clean_run"][:first_bad]
    # D_ref is the median of the frames' disagreements before it (5 needed, the last 20 kept), and
    # the frame factor 1 − 0.75·min(1, 2·excess) of the disagreement above D_ref + 0.1
    for run_ in (f["corrupted_run"], f["clean_run"]):
        past = []
        for x in run_:
            if len(past) < 5:
                assert x["reference"] is None and x["frame_factor"] == 1.0
            else:
                assert x["reference"] == pytest.approx(np.median(past[-20:]))
                excess = max(0.0, x["disagreement"] - x["reference"] - 0.1) / (0.9 - x["reference"])
                assert x["frame_factor"] == pytest.approx(1 - 0.75 * min(1.0, 2 * excess), abs=1e-6)
            if x["disagreement"] is not None:
                past.append(x["disagreement"])
    s = f["summary"]
    assert 0 <= s["frames_judged"] <= len(f["corrupted_run"]) - 5
    factors = np.array([x["frame_factor"] for x in f["clean_run"]])
    assert s["mean_frame_factor_clean_run"] == pytest.approx(factors.mean())
    assert s["clean_run_frames_discounted"] == pytest.approx((factors < 1).mean())
    assert f"| {net}+map | 0" in table or f"| {net}+map | n/a" in table
    # with eyes_margin, the variant whose frames the eyes also weigh: scored beside the others;
    # the plain variant never reads the eyes
    assert {f"alpha:{net}+map+eyes", f"clean+alpha:{net}+map+eyes"} <= set(v)
    eyes = written["map_trust_frames"][f"{net}+map+eyes"]
    assert all(x["eyes_factor"] == 1.0 for x in f["corrupted_run"] + f["clean_run"])
    assert all(0.25 <= x["eyes_factor"] <= 1.0 for x in eyes["corrupted_run"])
    assert min(x["eyes_factor"] for x in eyes["corrupted_run"]) < 1.0  # a corrupted frame looks it
    # the eyes choose the scale: a frame is seen smaller exactly when, after the 3 frames of
    # warm-up (the fixture's), its eyes (which judge its own-size alpha) find it within their margin
    scaled = f"{net}+map+eyes+scales"
    assert {f"alpha:{scaled}", f"clean+alpha:{scaled}"} <= set(v) and scaled in r["pixel"]
    smaller, frames = written["frames_seen_smaller"][scaled], written["map_trust_frames"][scaled]
    for run_ in ("corrupted_run", "clean_run"):
        assert smaller[run_] == [i >= 3 and x["eyes_factor"] == 1.0
                                 for i, x in enumerate(frames[run_])]  # fmt: skip
    assert smaller["corrupted_run"][:first_bad] == smaller["clean_run"][:first_bad]
    s = smaller["summary"]
    assert 0 < s["clean_run_frames_seen_smaller"] <= r["schedule"]["frames"] - 3
    assert s["corrupted_frames_seen_smaller"] < s["corrupted_frames"] == 7


def test_no_corruption_every_map_is_the_reference(tmp_path):
    r = run(tmp_path, ROOM, kinds=("dark",), corrupted_fraction=0.0, seed=0)
    v = r["variants"]
    assert r["schedule"]["corrupted_frames"] == 0
    for name in ("none", "oracle"):
        assert v[name]["agreement_all"] == 1.0
        assert v[name]["voxel_ece_vs_reference"] == pytest.approx(
            v["none"]["voxel_ece_vs_reference"]
        )
    assert v["none"]["voxel_miou"] == v["reference"]["voxel_miou"]
