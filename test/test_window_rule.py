"""The one window rule (biloc_core.window_rule.select_window) and its offline caller window_offsets."""

from __future__ import annotations

import numpy as np
import pytest

from biloc_core.data.windows import window_offsets
from biloc_core.window_rule import WINDOW, WINDOW_STRIDES, select_window

P = 0.1  # s
P_NS = int(P * 1e9)


def regular(n: int, period_ns: int = P_NS, start: int = 1_700_000_000 * 10**9) -> np.ndarray:
    return start + period_ns * np.arange(n, dtype=np.int64)


def test_regular_stream_takes_frames_four_and_two_periods_back():
    s = regular(12)
    idx, valid = select_window(s, s[10], P)
    assert WINDOW == 3 and WINDOW_STRIDES == (4, 2, 0)
    assert idx.tolist() == [6, 8, 10] and bool(valid)


def test_stream_start_clamps_targets_before_the_first_frame():
    s = regular(12)
    assert [select_window(s, s[i], P)[0].tolist() for i in range(5)] == [
        [0, 0, 0],
        [0, 0, 1],
        [0, 0, 2],
        [0, 1, 3],
        [0, 2, 4],
    ]
    assert all(bool(select_window(s, s[i], P)[1]) for i in range(5))


def test_first_ns_clamps_to_a_stream_start_inside_the_stamps():
    """A node keeps frames of an older stream only until it resets; with first_ns the clamp uses the new start."""
    s = regular(12)
    idx, valid = select_window(s, s[7], P, first_ns=int(s[6]))
    assert idx.tolist() == [6, 6, 7] and bool(valid)


def test_dropped_scan_uses_the_neighbour_within_half_a_period_else_invalid():
    s = np.delete(regular(12), 8)  # frame 8 (target of t - 2P for t = 10) is missing
    idx, valid = select_window(s, s[-2], P)  # newest = old index 10
    assert s[idx[1]] in (regular(12)[7], regular(12)[9])
    assert not bool(valid), "the nearest frame is a full period from the target"
    # a frame 0.4 P late still matches
    s2 = regular(12).copy()
    s2[8] += int(0.4 * P_NS)
    idx2, valid2 = select_window(s2, s2[10], P)
    assert idx2.tolist() == [6, 8, 10] and bool(valid2)


def test_other_rate_is_matched_by_time_not_by_index():
    """A 20 Hz stream under a 10 Hz model: the window spans the same 0.4 s, so every other frame."""
    s = regular(30, period_ns=P_NS // 2)
    idx, valid = select_window(s, s[20], P)
    assert idx.tolist() == [12, 16, 20] and bool(valid)


def test_ties_go_to_the_older_frame():
    s = np.array([0, 95, 105, 200, 300, 400], np.int64) * 10**6
    idx, _ = select_window(s, s[3], P, strides=(1, 0))  # target 100 ms: 95 and 105 are equally near
    assert idx.tolist() == [1, 3]


def test_vectorised_newest_equals_the_scalar_calls():
    rng = np.random.default_rng(3)
    s = np.cumsum(rng.integers(int(0.7 * P_NS), int(1.3 * P_NS), 40)).astype(np.int64)
    idx, valid = select_window(s, s, P)
    for i in range(len(s)):
        ii, vv = select_window(s, s[i], P)
        assert idx[i].tolist() == ii.tolist() and bool(valid[i]) == bool(vv)


def test_window_offsets_is_select_window_over_a_recording():
    rng = np.random.default_rng(4)
    s = np.cumsum(rng.integers(int(0.6 * P_NS), int(1.6 * P_NS), 50)).astype(np.int64)
    idx, valid = window_offsets(s, P)
    assert idx.shape == (50, 3) and (idx[:, -1] == np.arange(50)).all()
    assert 0 < valid.sum() < 50, "irregular stamps give some incomplete windows"
    ref_idx, ref_valid = select_window(s, s, P)
    assert (idx == ref_idx).all() and (valid == ref_valid).all()


def test_no_frames_is_an_error():
    with pytest.raises(ValueError, match="at least one frame"):
        select_window(np.zeros(0, np.int64), 0, P)
