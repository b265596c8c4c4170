"""The compiled kernels in fresh processes: under numba's bounds check, with concurrent processes
sharing a cold cache, and with a cache that is corrupt or was written by another build."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

from evmap.base import jit

# Fuses issue 27's frame (and its mirror) with the compiled path and with the numpy path and
# exits non-zero unless they agree; points in float32 or float64 (two signatures of each kernel).
SCRIPT = textwrap.dedent(
    """
    import sys, warnings
    import numpy as np
    from evmap.mapping import kernels, voxel_map
    from evmap.mapping.voxel_map import VoxelMap

    dtype = np.dtype(sys.argv[1])
    rng = np.random.default_rng(0)
    def half(n_vox, axis, z):
        ijk = np.zeros((130_000, 3)); ijk[:, axis] = rng.integers(0, n_vox, 130_000); ijk[:, 2] += z
        return ((ijk + 0.5) * 0.05).astype(dtype)
    frames = []
    for first, second in ((15_000, 3_400), (3_400, 15_000)):
        pts = np.concatenate([half(first, 0, 0), half(second, 1, 200)])
        frames.append((pts, rng.dirichlet(np.ones(7), len(pts)).astype(np.float32)))
    def build():
        vm = VoxelMap(0.05, 6)
        for f in frames:
            vm.integrate(*f)
        return vm.decode()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        fast = build()
    kernels.HAVE_NUMBA = voxel_map.HAVE_NUMBA = False
    slow = build()
    assert (fast.keys == slow.keys).all() and (fast.n_obs == slow.n_obs).all()
    assert np.abs(fast.probs - slow.probs).max() < 1e-5
    print("voxels", len(fast), "warnings", sum("numba cache" in str(w.message) for w in caught))
    """
)


def run(dtype: str, cache: Path, boundscheck: bool = True) -> subprocess.Popen:
    env = dict(os.environ, NUMBA_CACHE_DIR=str(cache))
    env["NUMBA_BOUNDSCHECK"] = "1" if boundscheck else "0"
    return subprocess.Popen([sys.executable, "-c", SCRIPT, dtype], env=env, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)  # fmt: skip


def finish(proc: subprocess.Popen) -> str:
    out, err = proc.communicate(timeout=600)
    assert proc.returncode == 0, err[-3000:]
    return out


def test_issue_case_under_the_bounds_check_and_concurrent_cold_cache(tmp_path):
    """Four processes (two signatures) start together on an empty cache with NUMBA_BOUNDSCHECK=1:
    none raises (before the fix: IndexError in _merge_half), all give the numpy path's map, and
    the cache they wrote serves a fifth process."""
    procs = [run(dt, tmp_path) for dt in ("float32", "float64", "float32", "float64")]
    outs = [finish(p) for p in procs]
    assert all(o.split()[:2] == ["voxels", outs[0].split()[1]] for o in outs)
    assert all(o.split()[-1] == "0" for o in outs)  # no unreadable cache entry
    tags = [p.name for p in (tmp_path / "evmap").iterdir()]
    assert len(tags) == 1 and "-bc-" in tags[0]  # one folder: this build, bounds-checked
    assert finish(run("float32", tmp_path)).split()[-1] == "0"


def test_corrupt_cache_entries_are_compiled_afresh(tmp_path):
    """Every index and data file of the cache overwritten with garbage: the run warns and gives
    the right map instead of crashing."""
    finish(run("float32", tmp_path, boundscheck=False))
    files = [f for f in (tmp_path / "evmap").rglob("*") if f.suffix in (".nbi", ".nbc")]
    assert files
    for f in files:
        f.write_bytes(b"\x80\x05not a numba cache entry")
    out = finish(run("float32", tmp_path, boundscheck=False))
    assert int(out.split()[-1]) >= 1


def test_cache_folder_is_keyed_by_the_source_and_bounds_check(tmp_path, monkeypatch):
    """Another build of a kernel file (other bytes, even with the same size and mtime, which is
    all numba's own cache compares) or the bounds check on gets its own folder."""
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(jit._numba_config, "BOUNDSCHECK", None)
    a, b = tmp_path / "a.py", tmp_path / "b.py"
    a.write_text("X = 1\n")
    b.write_text("X = 2\n")
    os.utime(b, (a.stat().st_atime, a.stat().st_mtime))
    da, db = jit.cache_dir_for(a), jit.cache_dir_for(b)
    assert da != db and da.parent == db.parent == tmp_path / "evmap" and da.is_dir()
    monkeypatch.setattr(jit._numba_config, "BOUNDSCHECK", 1)
    assert jit.cache_dir_for(a) != da and "-bc-" in jit.cache_dir_for(a).name
    monkeypatch.delenv("NUMBA_CACHE_DIR")
    assert jit.cache_root() == Path.home() / ".cache" / "evmap" / "numba"


def test_unusable_cache_root_compiles_without_cache(tmp_path, monkeypatch):
    """A cache root that cannot be a folder (here: a file): kernels compile per process."""
    blocker = tmp_path / "file"
    blocker.write_text("")
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(blocker))
    assert jit.cache_dir_for(__file__) is None

    @jit.njit(nogil=True)
    def twice(x):
        return 2 * x

    assert twice(21) == 42 and not twice._cache.__class__.__name__ == "FunctionCache"
