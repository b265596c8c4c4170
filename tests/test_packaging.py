"""The install exposes one import package `evmap` and no top-level folders of ours."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from importlib.metadata import distribution
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]


def test_installed_package_is_evmap_only(tmp_path):
    # Run outside the repository so the working directory cannot provide `mapping` or `datasets`.
    code = (
        "import importlib.util, json, evmap.mapping.ds, evmap.datasets, evmap.perception, evmap.tools; "
        "print(json.dumps({n: (s.origin if (s := importlib.util.find_spec(n)) else None) "
        "for n in ('datasets', 'mapping', 'perception', 'tools')}))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, check=True
    )
    found = json.loads(out.stdout)
    for name, origin in found.items():
        assert origin is None or str(REPO_ROOT) not in origin, f"top-level {name!r} leaks: {origin}"
    files = [str(f) for f in distribution("evmap").files or []]
    assert not any(f.split("/")[0] in {"datasets", "mapping", "perception", "tools"} for f in files)


def test_map_build_version_and_help():
    # the console script of the interpreter running the tests, whatever environment that is
    exe = shutil.which("map-build", path=str(Path(sys.executable).parent)) or shutil.which(
        "map-build"
    )
    assert exe, "map-build console script is not installed"
    out = subprocess.run([exe, "--version"], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == f"evmap {distribution('evmap').version}"
    helped = subprocess.run([exe, "--help"], capture_output=True, text=True, check=True)
    assert "Usage: map-build" in helped.stdout
