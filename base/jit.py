"""numba's ``njit`` with a cache that an older build or a concurrent process can never break.

numba's own on-disk cache (``cache=True``) is keyed by the source file's modification time and
size, by each function's bytecode and by the CPU — not by the code of the functions it calls, the
module constants it froze in (buffer sizes such as ``kernels._CHUNK``), nor by
``NUMBA_BOUNDSCHECK``. A stale entry that passes those checks runs old machine code against new
capacity arithmetic; a bounds-checked run can load unchecked code. And two processes compiling
different signatures of one function at once (Ray workers, parallel test runs) can leave its index
pointing at the other signature's data file.

:func:`njit` closes all three:

* **where**: ``$NUMBA_CACHE_DIR/evmap`` when the user set numba's variable, else
  ``~/.cache/evmap/numba``; below it one folder per build, named by the numba and Python versions,
  the bounds-check setting and the SHA-256 of the source file that defines the kernel. Any change
  of the source gives a fresh folder, so an older build's entries are never read (delete the
  folder to reclaim their space).
* **concurrency**: a process takes an exclusive ``flock`` on that folder's ``.lock`` while it
  loads-or-compiles-and-saves a signature, so the index and data files are always written whole
  and in agreement.
* **corruption**: an entry that cannot be read (truncated, or written by a foreign tool) makes
  that one kernel compile afresh without the cache, with one warning; it never stops a run.

Where the folder cannot be created, caching is off (compiled once per process).
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import sys
import threading
import warnings
from collections.abc import Callable
from pathlib import Path

import numba as nb
from numba.core import config as _numba_config

try:  # POSIX; elsewhere compiles are not serialised across processes
    import fcntl
except ImportError:  # pragma: no cover
    fcntl = None

_lock = threading.RLock()
_held: dict[str, tuple[int, int]] = {}  # lock path -> (fd, depth), this process


def cache_root() -> Path:
    """``$NUMBA_CACHE_DIR/evmap`` if numba's variable is set, else ``~/.cache/evmap/numba``."""
    user = os.environ.get("NUMBA_CACHE_DIR")
    return Path(user) / "evmap" if user else Path.home() / ".cache" / "evmap" / "numba"


def build_tag(source: bytes) -> str:
    """The folder name of one build of a source file: numba, Python, bounds check, source hash."""
    checked = "bc" if _numba_config.BOUNDSCHECK else "nobc"
    py = f"py{sys.version_info[0]}{sys.version_info[1]}"
    return f"numba{nb.__version__}-{py}-{checked}-{hashlib.sha256(source).hexdigest()[:16]}"


def cache_dir_for(py_file: str | Path) -> Path | None:
    """The cache folder for the kernels of ``py_file`` (created), or None where it cannot be."""
    try:
        path = cache_root() / build_tag(Path(py_file).read_bytes())
        path.mkdir(parents=True, exist_ok=True)
        if not os.access(path, os.W_OK):
            return None
        return path
    except OSError:
        return None


@contextlib.contextmanager
def _exclusive(lock_path: str):
    """Re-entrant (per process) exclusive lock on ``lock_path`` across processes."""
    with _lock:
        fd, depth = _held.get(lock_path, (-1, 0))
        if depth == 0 and fcntl is not None:
            try:
                fd = os.open(lock_path, os.O_CREAT | os.O_RDWR, 0o644)
                fcntl.flock(fd, fcntl.LOCK_EX)
            except OSError:  # a read-only or lock-less file system: numba's atomic writes remain
                fd = -1
        _held[lock_path] = (fd, depth + 1)
        try:
            yield
        finally:
            fd, depth = _held[lock_path]
            if depth == 1:
                del _held[lock_path]
                if fd >= 0:
                    os.close(fd)  # releases the flock
            else:
                _held[lock_path] = (fd, depth - 1)


def _guard(dispatcher, lock_path: str) -> None:
    """Make ``dispatcher.compile`` hold the folder's lock and survive an unreadable cache entry."""
    compile_ = dispatcher.compile
    name = dispatcher.py_func.__name__

    def compile(sig):
        with _exclusive(lock_path):
            try:
                return compile_(sig)
            except Exception as exc:  # an unreadable entry; a real compile error repeats below
                from numba.core.caching import NullCache
                from numba.core.errors import NumbaError

                if isinstance(exc, NumbaError) or isinstance(dispatcher._cache, NullCache):
                    raise
                warnings.warn(
                    f"evmap: numba cache entry of {name} unreadable ({type(exc).__name__}: {exc}); "
                    f"compiling it without the cache",
                    RuntimeWarning,
                    stacklevel=2,
                )
                dispatcher._cache = NullCache()
                return compile_(sig)

    dispatcher.compile = compile


def njit(**options) -> Callable:
    """``numba.njit(cache=True, **options)`` with evmap's build-keyed, locked cache (see module doc)."""

    def wrap(func):
        folder = cache_dir_for(func.__code__.co_filename)
        if folder is None:
            return nb.njit(cache=False, **options)(func)
        with _lock:  # numba reads CACHE_DIR when the dispatcher is made, not later
            saved = _numba_config.CACHE_DIR
            _numba_config.CACHE_DIR = str(folder)
            try:
                dispatcher = nb.njit(cache=True, **options)(func)
            finally:
                _numba_config.CACHE_DIR = saved
        _guard(dispatcher, str(folder / ".lock"))
        return dispatcher

    return wrap
