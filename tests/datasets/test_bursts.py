"""Burst corruption schedule: exact frame counts, consecutive runs, exact masks; frame ranges."""

from __future__ import annotations

import numpy as np
import pytest
from evmap.datasets import (
    BurstCorruptedSequence,
    DatasetError,
    FrameRange,
    open_sequence,
    parse_frame_range,
)


@pytest.fixture(scope="module")
def room():
    return open_sequence("synthetic://room", n_frames=50, width=64, height=48)


def _runs(flags):
    runs, n = [], 0
    for f in list(flags) + [False]:
        if f:
            n += 1
        elif n:
            runs.append(n)
            n = 0
    return runs


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_schedule_counts_and_runs(room, seed):
    b = BurstCorruptedSequence(room, corrupted_fraction=0.3, burst_len=10, seed=seed)
    # 15 of 50 frames: one run of 10 and one of 5, never merged into one run
    assert b.corrupted.sum() == 15
    assert sorted(_runs(b.corrupted)) == [5, 10]
    # one event per burst
    events = [e for e in b.schedule if e is not None]
    assert len(set(events[:10])) == 1 and len(set(events[10:])) == 1
    assert all(e[1] in (3, 4, 5) and e[2] == "patches" for e in events)


def test_masks_are_exact(room):
    b = BurstCorruptedSequence(room, kinds=("gaussian_noise", "dark", "depth_noise"),
                               corrupted_fraction=0.4, burst_len=4, coverage=0.25, seed=3)  # fmt: skip
    for i in range(len(room)):
        clean, frame = room[i], b[i]
        mask = frame.noise_mask
        assert mask.shape == (48, 64) and mask.dtype == bool
        rgb_changed = np.any(clean.rgb != frame.rgb, axis=-1)
        depth_changed = clean.depth_m != frame.depth_m
        changed = rgb_changed | depth_changed
        if b.schedule[i] is None:
            assert not mask.any() and not changed.any()
        else:
            # nothing changes outside the mask, and the mask covers the drawn share of the frame
            assert not changed[~mask].any()
            assert changed[mask].mean() > 0.8
            assert abs(mask.mean() - 0.25) < 0.01


def test_full_region_and_mixed(room):
    full = BurstCorruptedSequence(room, kinds=("fog",), corrupted_fraction=0.2, burst_len=5,
                                  region="full", seed=0)  # fmt: skip
    i = int(np.argmax(full.corrupted))
    assert full[i].noise_mask.all()
    mixed = BurstCorruptedSequence(
        room, corrupted_fraction=1.0, burst_len=1, region="mixed", seed=0
    )
    assert {e[2] for e in mixed.schedule} == {"patches", "full"}


def test_bad_schedules(room):
    with pytest.raises(DatasetError, match="fraction"):
        BurstCorruptedSequence(room, corrupted_fraction=1.5)
    with pytest.raises(DatasetError, match="burst length"):
        BurstCorruptedSequence(room, burst_len=0)
    with pytest.raises(DatasetError, match="unknown corruption"):
        BurstCorruptedSequence(room, kinds=("rain",))


def test_frame_range(room):
    assert parse_frame_range("10:20") == (10, 20)
    assert parse_frame_range("7") == (7, 8)
    assert parse_frame_range(None) == (0, None)
    sub = FrameRange(room, *parse_frame_range("40:"))
    assert len(sub) == 10
    assert np.array_equal(sub[0].rgb, room[40].rgb)
    with pytest.raises(DatasetError, match="outside"):
        FrameRange(room, 45, 60)
    with pytest.raises(DatasetError, match="START:STOP"):
        parse_frame_range("a:b")


def test_patches_stay_put_during_a_burst(room):
    b = BurstCorruptedSequence(
        room, kinds=("gaussian_noise",), corrupted_fraction=0.2, burst_len=5, seed=4
    )
    burst = [i for i in range(len(room)) if b.burst_of[i] == 0]
    masks = [b[i].noise_mask for i in burst]
    assert len(burst) == 5 and all(np.array_equal(masks[0], m) for m in masks)
    # ... while the noise is drawn afresh in every frame
    assert not np.array_equal(b[burst[0]].rgb[masks[0]], b[burst[1]].rgb[masks[0]])
