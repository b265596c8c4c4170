"""The model registry and map-models: checksummed fetches from a folder and from a local HTTP
server, nothing cached from a corrupt or cut download, and a user without ../shared."""

from __future__ import annotations

import hashlib
import http.server
import threading
from pathlib import Path

import pytest
from evmap.perception import model_registry as reg
from evmap.tools.cli.models import models_app
from typer.testing import CliRunner

runner = CliRunner()


@pytest.fixture
def isolated(tmp_path, monkeypatch):
    """No models anywhere but where a test puts them: cache in tmp, no ../shared, no env."""
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    monkeypatch.delenv("EVMAP_MODELS", raising=False)
    monkeypatch.setattr(reg, "_CHECKOUT_MODELS", tmp_path / "no-shared")
    return tmp_path / "xdg" / "evmap" / "models"


def _entry(tmp_path, payload: bytes = b"weights " * 1000) -> tuple[reg.ModelEntry, Path]:
    src = tmp_path / "src" / "toy"
    src.mkdir(parents=True)
    (src / "toy.bin").write_bytes(payload)
    f = reg.ModelFile("toy/toy.bin", len(payload), hashlib.sha256(payload).hexdigest(), "http://127.0.0.1:9/none")
    return reg.ModelEntry("toy", "test", (f,), "MIT", "a test"), src.parent


class _Server:
    """A static HTTP server on 127.0.0.1 over ``root``; ``cut`` serves a file's first half under
    its full Content-Length (a download that breaks off)."""

    def __init__(self, root: Path, cut: bool = False) -> None:
        class Handler(http.server.SimpleHTTPRequestHandler):
            def __init__(self, *a, **kw):
                super().__init__(*a, directory=str(root), **kw)

            def log_message(self, *a):
                pass

            def copyfile(self, source, outputfile):
                data = source.read()
                outputfile.write(data[: len(data) // 2] if cut else data)

        self.httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.url = f"http://127.0.0.1:{self.httpd.server_address[1]}"
        threading.Thread(target=self.httpd.serve_forever, daemon=True).start()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.httpd.shutdown()
        self.httpd.server_close()


def test_cache_dir_and_search_order(tmp_path, monkeypatch, isolated):
    assert reg.cache_dir() == isolated
    monkeypatch.delenv("XDG_CACHE_HOME")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert reg.cache_dir() == tmp_path / "home" / ".cache" / "evmap" / "models"
    monkeypatch.setenv("EVMAP_MODELS", str(tmp_path / "env"))
    assert reg.models_dirs(tmp_path / "cli") == [tmp_path / "cli", tmp_path / "env", reg.cache_dir(),
                                                 tmp_path / "no-shared"]  # fmt: skip


def test_fetch_over_http_and_from_a_folder(tmp_path, isolated):
    e, src = _entry(tmp_path)
    with _Server(src) as server:
        (path,) = reg.fetch(e, server.url)
    assert path == isolated / "toy" / "toy.bin" and path.read_bytes() == (src / "toy" / "toy.bin").read_bytes()
    stamp = path.stat().st_mtime_ns
    assert reg.fetch(e, str(tmp_path / "nowhere-needed")) == [path]  # a good copy is kept
    assert path.stat().st_mtime_ns == stamp
    path.write_bytes(b"rotten")  # a bad copy in the cache is replaced
    assert reg.fetch(e, str(src))[0].read_bytes() == (src / "toy" / "toy.bin").read_bytes()
    assert reg.find_file("toy/toy.bin") == path


@pytest.mark.parametrize("how", ["corrupt", "truncated", "cut off", "missing"])
def test_a_bad_download_caches_nothing(tmp_path, isolated, how):
    e, src = _entry(tmp_path)
    target = src / "toy" / "toy.bin"
    data = target.read_bytes()
    if how == "corrupt":
        target.write_bytes(data[:-1] + b"X")
    elif how == "truncated":
        target.write_bytes(data[:100])
    elif how == "missing":
        target.unlink()
    with _Server(src, cut=how == "cut off") as server:
        with pytest.raises(reg.ModelFetchError) as err:
            reg.fetch(e, server.url)
    msg = str(err.value)
    assert "\n" not in msg and "toy/toy.bin" in msg
    assert {"corrupt": "sha256", "truncated": "100 bytes, expected 8000",
            "cut off": "toy/toy.bin", "missing": "404"}[how] in msg  # fmt: skip
    assert not any(isolated.rglob("*")) or not any(p.is_file() for p in isolated.rglob("*"))


def test_map_models_cli(shared_models, isolated):
    res = runner.invoke(models_app, ["path", "mosaic-ade20k"])
    assert res.exit_code == 1 and "map-models fetch mosaic-ade20k" in res.output
    res = runner.invoke(models_app, ["fetch", "mosaic-ade20k", "--from", str(shared_models)])
    assert res.exit_code == 0, res.output
    cached = isolated / reg.entry("mosaic-ade20k").files[0].path
    assert cached.is_file() and reg.verify(cached, reg.entry("mosaic-ade20k").files[0]) is None
    res = runner.invoke(models_app, ["path", "mosaic-ade20k"])
    assert res.exit_code == 0 and res.output.strip() == str(cached)
    res = runner.invoke(models_app, ["list"])
    assert f"found: {cached}" in res.output and "not here: map-models fetch autoseg-edgetpu-xs-ade20k" in res.output
    for args, msg in ((["fetch", "nope"], "unknown model 'nope'"), (["fetch"], "name models or give --all"),
                      (["fetch", "espnet-cityscapes", "--from", str(isolated / "empty")], "no such folder")):  # fmt: skip
        res = runner.invoke(models_app, args)
        assert res.exit_code == 2 and len(res.output.strip().splitlines()) == 1 and msg in res.output
    # a model with no public upstream file (an ONNX export) is fetched --from a folder only
    assert "map-models fetch espnetv2-voc --from DIR|URL (it has no public upstream file)" in reg.missing_message("espnetv2-voc")
    res = runner.invoke(models_app, ["fetch", "espnetv2-voc"])
    assert res.exit_code == 2 and "espnetv2_s2_voc_240x320.onnx has no public upstream file" in res.output
    assert "upstream none (an ONNX export" in runner.invoke(models_app, ["list"]).output


def test_a_user_without_shared_fetches_and_maps_with_the_real_network(shared_models, shared_data,
                                                                      isolated, tmp_path):  # fmt: skip
    """``map-models fetch --all --from DIR``, then ``map-build REC`` labels with MOSAIC."""
    import json

    from evmap.tools.cli import build_app as app
    from evmap.tools.perception_loader import resolve_segmenter

    kind, note = resolve_segmenter("auto", None, "/data/kitchen", lidar=False)
    assert kind == "evmap" and "map-models fetch mosaic-ade20k" in note  # nothing yet
    res = runner.invoke(models_app, ["fetch", "--all", "--from", str(shared_models)])
    assert res.exit_code == 0, res.output
    assert len(res.output.strip().splitlines()) == sum(len(e.files) for e in reg.REGISTRY.values())
    out = tmp_path / "k"
    res = runner.invoke(app, [str(shared_data / "7scenes-redkitchen-seq01"), "--max-frames", "2",
                              "--out", str(out)])  # fmt: skip
    assert res.exit_code == 0, res.output
    m = json.loads((out / "metrics.json").read_text())
    assert m["segmenter"] == "mosaic" and m["checkpoint"].startswith(str(isolated))
    assert not any("not found" in w or "room net" in w for w in m["warnings"]), m["warnings"]
