"""map-build's options are the config's keys: declared once (tools/config.py), flag = key, every
key an option and every option a key, earlier spellings hidden and still working with a note."""

from __future__ import annotations

import dataclasses

import pytest
import yaml
from evmap.tools.cli import build_app
from evmap.tools.cli.build import COMMAND_ONLY
from evmap.tools.cli.options import option_fields
from evmap.tools.config import BuildConfig
from typer.testing import CliRunner

runner = CliRunner()
UNIVERSAL = {"--help", "--version"}


def _options():
    import typer

    cmd = typer.main.get_command(build_app)
    return [p for p in cmd.params if p.param_type_name == "option"]


def test_every_option_is_a_key_and_every_key_an_option():
    keys = {
        f"{s.name}.{f.name}"
        for s in dataclasses.fields(BuildConfig)
        for f in dataclasses.fields(s.default_factory())
    }
    by_flag = {o.flag: f"{o.section}.{o.key}" for o in option_fields() if o.key != "sequence"}
    shown = [p for p in _options() if not p.hidden]
    not_keys = sorted(p.opts[0] for p in shown if p.opts[0] not in by_flag)
    assert not_keys == sorted({*COMMAND_ONLY, *UNIVERSAL} - {"--help"})
    assert len(COMMAND_ONLY) <= 3
    assert set(by_flag.values()) == keys - {"data.sequence"}  # SEQUENCE is the argument
    for p in shown:
        if p.opts[0] in by_flag:
            assert p.opts[0] == "--" + by_flag[p.opts[0]].split(".")[1].replace("_", "-")
            assert p.help, p.opts[0]


def test_dump_config_reads_like_the_command_line_and_round_trips(tmp_path):
    args = ["synthetic://room", "--voxel-size-m", "0.2", "--image-every", "3", "--corruptions",
            "fog, dark", "--onnx-mean", "0.5,0.25,0", "--workers", "2", "--tile-size-m", "2.5",
            "--spawn", "-n", "4", "--dump-config"]  # fmt: skip
    res = runner.invoke(build_app, args)
    assert res.exit_code == 0, res.output
    d = yaml.safe_load(res.output)
    assert d["mapping"]["voxel_size_m"] == 0.2 and d["rerun"]["image_every"] == 3
    assert d["data"]["corruptions"] == ["fog", "dark"] and d["data"]["max_frames"] == 4
    assert d["perception"]["onnx_mean"] == [0.5, 0.25, 0.0] and d["rerun"]["spawn"] is True
    assert d["distributed"] == {**d["distributed"], "workers": 2, "tile_size_m": 2.5}
    (tmp_path / "c.yaml").write_text(res.output)
    again = runner.invoke(build_app, ["--config", str(tmp_path / "c.yaml"), "--dump-config"])
    assert again.exit_code == 0 and again.output == res.output


@pytest.mark.parametrize(
    "old, new, value",
    [
        ("--voxel-size", "--voxel-size-m", "0.3"),
        ("--rerun-every", "--image-every", "2"),
        ("--perception-grid", "--grid", "image"),
        ("--sync-tolerance", "--sync-tolerance-s", "0.5"),
        ("--corrupt", "--corruptions", "fog"),
        ("--tile-size", "--tile-size-m", "1.5"),
        ("--rerun-depth", "--log-depth", None),
    ],
)
def test_an_earlier_spelling_gives_the_same_config_and_a_note(old, new, value):
    tail = [value] if value is not None else []
    a = runner.invoke(build_app, ["synthetic://room", "--dump-config", old, *tail])
    b = runner.invoke(build_app, ["synthetic://room", "--dump-config", new, *tail])
    assert a.exit_code == 0 and b.exit_code == 0, a.output
    note = f"map-build: warning: {old} is now {new} (the old spelling goes in the next release)"
    assert note in a.output and "warning" not in b.output
    assert a.output.replace(note + "\n", "") == b.output
    assert old not in runner.invoke(build_app, ["--help"], terminal_width=200).output.split()


def test_settings_from_a_file_that_were_options_only_before(tmp_path):
    """Workers, shards and durability are config keys now: a YAML file sets them, and the
    command's checks see them (shards without workers is refused as from the command line)."""
    (tmp_path / "c.yaml").write_text("distributed:\n  shards: 2\noutput:\n  resume: true\n")
    res = runner.invoke(build_app, ["synthetic://room", "--config", str(tmp_path / "c.yaml")])
    assert res.exit_code == 2
    assert res.output.strip().splitlines()[-1] == (
        "map-build: error: --shards holds the map in Ray actors: give --workers N too"
    )
    bad = runner.invoke(build_app, ["synthetic://room", "--onnx-mean", "1,x"])
    assert bad.exit_code == 2
    assert bad.output.strip() == "map-build: error: --onnx-mean: expected comma-separated numbers, got '1,x'"


def test_unquoted_on_and_off_in_a_config_file_are_the_words(tmp_path):
    """YAML reads an unquoted ``off`` as False: a setting that takes words gets ``off`` back;
    a word the setting does not take is still refused by name."""
    from evmap.tools.config import ConfigError, load_config

    f = tmp_path / "c.yaml"
    f.write_text("perception:\n  auditor: off\n  overlap: off\n  geometry: on\n")
    cfg = load_config(f, {})
    assert (cfg.perception.auditor, cfg.perception.overlap, cfg.perception.geometry) == ("off", "off", "on")
    f.write_text("mapping:\n  fusion: off\n")
    with pytest.raises(ConfigError, match="mapping.fusion must be one of"):
        load_config(f, {})
