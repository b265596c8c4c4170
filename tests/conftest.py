"""Shared fixtures: the real data in ../shared (overridable by EVMAP_SHARED_DATA); the helper
modules beside this file (``tiny_scenes``) importable from any test module."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
if str(Path(__file__).parent) not in sys.path:  # --import-mode=importlib adds no test folder itself
    sys.path.append(str(Path(__file__).parent))


def shared_data_dir() -> Path:
    """``../shared/data`` beside the repository, or ``$EVMAP_SHARED_DATA``."""
    env = os.environ.get("EVMAP_SHARED_DATA")
    return Path(env) if env else REPO_ROOT.parent / "shared" / "data"


@pytest.fixture(scope="session")
def shared_data() -> Path:
    path = shared_data_dir()
    if not path.is_dir():
        pytest.skip(f"real data folder {path} is absent (set EVMAP_SHARED_DATA)")
    return path


@pytest.fixture(params=["numpy", "torch"])
def backend(request):
    """Convert float64 numpy arrays to the backend under test, and back."""
    if request.param == "numpy":
        return (lambda x: x), (lambda x: x)
    import torch

    return (lambda x: torch.as_tensor(x)), (lambda x: x.detach().numpy())


@pytest.fixture(scope="session", autouse=True)
def _onnx_cache(tmp_path_factory):
    """Networks exported for onnxruntime go to a per-session folder, not the user's cache."""
    if "EVMAP_CACHE_DIR" not in os.environ:
        os.environ["EVMAP_CACHE_DIR"] = str(tmp_path_factory.mktemp("onnx-cache"))
    yield


@pytest.fixture(scope="session")
def shared_models() -> Path:
    path = shared_data_dir().parent / "models"
    if not path.is_dir():
        pytest.skip(f"pretrained models folder {path} is absent")
    return path
