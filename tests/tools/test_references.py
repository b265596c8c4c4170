"""Recording references travel with the map: the geometry source's levels (saved in config.yaml,
map.npz and metrics.json) and the α reference (``--alpha-reference recording``: map.npz and
metrics.json) are handed to another run by --references, and two halves of a recording built
apart with the whole's references merge into the whole's map; map-merge says when maps were
built with different references; malformed references fail in one line."""

from __future__ import annotations

import json

import numpy as np
import pytest
import yaml
from evmap.mapping.voxel_map import VoxelMap
from evmap.tools.cli import build_app
from evmap.tools.cli.merge import merge_app
from evmap.tools.stages.clock import PipelineError
from evmap.tools.stages.references import read_references
from typer.testing import CliRunner

runner = CliRunner()
ROOM = "synthetic://room?n_frames=6&width=48&height=36&seed=5"
COMMON = ["--geometry", "on", "--alpha-reference", "recording", "--backend", "torch", "-q"]


def _build(out, *extra):
    res = runner.invoke(build_app, [ROOM, "--out", str(out), *COMMON, *extra])
    assert res.exit_code == 0, res.output
    return VoxelMap.load(out / "map.npz")


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """The whole recording, and its two halves with and without the whole's references."""
    root = tmp_path_factory.mktemp("refs")
    out = {"whole": _build(root / "whole")}
    for half, frames in (("a", "0:3"), ("b", "3:6")):
        out[f"own-{half}"] = _build(root / f"own-{half}", "--frames", frames)
        out[f"shared-{half}"] = _build(root / f"shared-{half}", "--frames", frames,
                                       "--references", str(root / "whole" / "map.npz"))  # fmt: skip
    return root, out


def test_the_levels_are_saved_in_config_map_and_metrics(runs):
    root, maps = runs
    config = yaml.safe_load((root / "whole" / "config.yaml").read_text())["perception"]
    levels = config["geometry_levels"]
    assert config["alpha_reference"] == "recording"
    assert len(levels) == 5 and np.linalg.norm(levels[:3]) == pytest.approx(1.0) and levels[3] < levels[4]
    refs = maps["whole"].references
    assert refs["geometry_levels"] == levels and set(refs) == {"geometry_levels", "alpha_reference"}
    assert refs["alpha_reference"]["frames"] == list(range(6))  # 6 frames: every one is sampled
    assert json.loads((root / "whole" / "metrics.json").read_text())["references"] == refs
    for path in ("map.npz", "metrics.json"):  # each hands the same references over
        assert read_references(root / "whole" / path) == refs
    assert read_references(root / "whole" / "config.yaml") == {"geometry_levels": levels}
    # a half reads its own references off its own frames; handed the whole's, it keeps them bit for bit
    for key in refs:
        assert maps["own-a"].references[key] != refs[key]
    assert maps["own-a"].references["alpha_reference"]["frames"] == [0, 1, 2]
    assert maps["shared-a"].references == maps["shared-b"].references == refs


def test_halves_with_the_wholes_references_merge_into_the_whole(runs):
    root, maps = runs
    for kind in ("shared", "own"):
        res = runner.invoke(merge_app, [str(root / f"{kind}-a" / "map.npz"), str(root / f"{kind}-b" / "map.npz"),
                                        "--out", str(root / f"merged-{kind}")])  # fmt: skip
        assert res.exit_code == 0, res.output
        assert ("different recording references" in res.output) == (kind == "own"), res.output
    whole = maps["whole"].to_arrays()
    shared = VoxelMap.load(root / "merged-shared" / "map.npz").to_arrays()
    own = VoxelMap.load(root / "merged-own" / "map.npz").to_arrays()
    assert np.array_equal(shared["keys"], whole["keys"]) and np.array_equal(shared["n_obs"], whole["n_obs"])
    np.testing.assert_allclose(shared["state"], whole["state"], rtol=0, atol=1e-5)  # float32 sums, other order
    assert VoxelMap.load(root / "merged-shared" / "map.npz").references == maps["whole"].references
    # without them the halves' geometry differs from the whole's somewhere
    same_keys = np.array_equal(own["keys"], whole["keys"])
    assert not same_keys or np.abs(own["state"] - whole["state"]).max() > 1e-4


def test_given_levels_and_bad_references(tmp_path, runs):
    root, maps = runs
    levels = maps["whole"].references["geometry_levels"]
    alpha_only = tmp_path / "alpha.json"  # the levels by flag, the α reference from a JSON file
    alpha_only.write_text(json.dumps({"alpha_reference": maps["whole"].references["alpha_reference"]}))
    given = _build(tmp_path / "given", "--frames", "0:3", "--geometry-levels", ",".join(repr(v) for v in levels),
                   "--references", str(alpha_only))  # fmt: skip
    assert given.to_arrays()["state"].tobytes() == maps["shared-a"].to_arrays()["state"].tobytes()
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"geometry_levels": [0, 0, 0, 1, 2]}))
    with pytest.raises(PipelineError, match="bad.json: geometry_levels must be 5 numbers"):
        read_references(bad)
    res = runner.invoke(build_app, [ROOM, "--out", str(tmp_path / "x"), *COMMON, "--references", str(tmp_path / "none.npz")])
    assert res.exit_code != 0 and "none.npz: references file not found" in res.output
    res = runner.invoke(build_app, [ROOM, "--out", str(tmp_path / "y"), *COMMON, "--geometry-levels", "0,0,1,3,2"])
    assert res.exit_code != 0 and "geometry_levels must be 5 finite numbers" in res.output
    assert read_references(root / "whole" / "config.yaml")  # (still readable after the refusals)
    bad.write_text(json.dumps({"alpha_reference": {"frames": [0, 1], "channels": ["high_pass"], "quantiles": [[1, 2]]}}))
    with pytest.raises(PipelineError, match=r"bad.json: alpha_reference: not an alpha reference"):
        read_references(bad)
    # references a run cannot use are named in a warning, not dropped in silence
    res = runner.invoke(build_app, [ROOM, "--out", str(tmp_path / "off"), "--geometry", "off", "--backend", "torch",
                                    "-q", "--references", str(root / "whole" / "map.npz")])  # fmt: skip
    assert res.exit_code == 0, res.output
    warnings = json.loads((tmp_path / "off" / "metrics.json").read_text())["warnings"]
    assert any("no geometry source; its levels are not used" in w for w in warnings), warnings
    assert any("fuses the alpha as trained; its alpha reference is not used" in w for w in warnings), warnings
    empty = tmp_path / "empty.json"
    empty.write_text("{}")
    res = runner.invoke(build_app, [ROOM, "--out", str(tmp_path / "e"), *COMMON, "--frames", "0:2", "--references", str(empty)])
    assert res.exit_code == 0, res.output
    warnings = json.loads((tmp_path / "e" / "metrics.json").read_text())["warnings"]
    assert any("it holds none; this run reads its own" in w for w in warnings), warnings
