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

#: The slowest tests on two cores (each over about 2.5 s: end-to-end builds, Ray clusters, ONNX
#: exports, training); ``pytest -m quick`` runs everything else (about a minute and a half), the
#: loop for editing; ``pytest`` runs both. Whole modules are named by their path.
SLOW = (
    "tests/tools/test_distributed.py",
    "tests/perception/test_sources.py::test_map_build_with_a_coarser_network_on_sets",
    "tests/tools/test_mesh_build.py::test_mesh_build_recording_and_export",
    "tests/tools/test_mesh_build.py::test_resume_and_merge_equal_one_uninterrupted_run",
    "tests/mapping/test_mesh.py::test_tsdf_resume_and_merge_equal_one_volume",
    "tests/datasets/test_lidar_presets.py::test_map_build_trusts_a_scan_of_another_sensor_less",
    "tests/datasets/test_odometry.py::test_corrupted_poseless_scans_are_still_posed_from_the_clean_scans",
    "tests/datasets/test_odometry.py::test_map_build_poses_real_scans_and_reuses_the_poses",
    "tests/datasets/test_odometry.py::test_pcd_and_ply_scan_folders_map_like_the_bin_folder",
    "tests/mapping/test_kernel_fuzz.py::test_fuzz_compiled_equals_numpy",
    "tests/mapping/test_numba_cache.py::test_corrupt_cache_entries_are_compiled_afresh",
    "tests/mapping/test_numba_cache.py::test_issue_case_under_the_bounds_check_and_concurrent_cold_cache",
    "tests/perception/test_dual.py::test_lidar_range_segmenter_trains_and_maps",
    "tests/perception/test_losses_and_nets.py::test_alpha_max_is_the_larger_alpha_and_round_trips",
    "tests/perception/test_losses_and_nets.py::test_alpha_max_over_scales_sees_the_image_smaller_too",
    "tests/perception/test_map_trust.py::test_map_build_with_map_trust",
    "tests/perception/test_mininet3d.py::test_map_eval_lidar_with_the_real_network",
    "tests/perception/test_model_registry.py::test_a_user_without_shared_fetches_and_maps_with_the_real_network",
    "tests/perception/test_onnx.py::test_exported_directional_alpha_matches_torch",
    "tests/perception/test_onnx.py::test_exported_fastfcn_and_alpha_match_torch",
    "tests/perception/test_onnx.py::test_map_export_cli_writes_loadable_files",
    "tests/perception/test_onnx.py::test_onnx_cache_tells_operating_points_of_one_net_apart",
    "tests/perception/test_quantize.py::test_map_export_int8_bad_options",
    "tests/perception/test_quantize.py::test_map_export_int8_is_an_integer_model_with_the_float_models_labels",
    "tests/perception/test_trust_train.py::test_range_alpha_learns_range_jitter_label_free",
    "tests/perception/test_working_scale.py::test_map_eval_selectivity_end_to_end",
    "tests/test_cli.py::test_map_build_synthetic_room_end_to_end",
    "tests/tools/test_commands_e2e.py::test_bench_pipeline_stage_table",
    "tests/tools/test_commands_e2e.py::test_espnet_inside_map_build",
    "tests/tools/test_pipeline_effects.py::test_alpha_scales_eyes_lifts_trust_where_the_room_looks_normal",
    "tests/tools/test_reliability.py::test_sigkill_then_resume_equals_uninterrupted_run",
    "tests/tools/test_reliability.py::test_sigterm_saves_and_exits_cleanly",
    "tests/tools/test_self_train.py::test_a_round_of_self_training_raises_held_out_accuracy_on_a_street_it_never_saw",
    "tests/tools/test_semantic_eval.py::test_semantic_eval_matches_an_independent_computation",
    "tests/tools/test_semantic_eval.py::test_semantic_eval_on_replica",
    "tests/tools/test_trust_bounds.py::test_trust_bounds_cli_end_to_end",
    "tests/tools/test_confidence_cli.py::test_map_train_map_calibrate_on_replica",
    "tests/tools/test_confidence_cli.py::test_metrics_say_where_perceive_time_goes",
)


def pytest_configure(config):
    config.addinivalue_line("markers", "slow: over about 2.5 s on two cores (not in -m quick)")
    config.addinivalue_line("markers", "quick: the edit-test loop, every test not marked slow")


def pytest_collection_modifyitems(config, items):
    for item in items:
        node = item.nodeid.split("[")[0]
        slow = any(node == s or node.startswith(s + "::") or (s.endswith(".py") and node.startswith(s))
                   for s in SLOW)  # fmt: skip
        item.add_marker(pytest.mark.slow if slow else pytest.mark.quick)
