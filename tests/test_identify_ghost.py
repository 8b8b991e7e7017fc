"""The lag-difference ghost at the end of a track: frozen to the pixel after the track moved
(TrackerConfig.ghost_frozen_px, cut_where_it_stops)."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest

from skyfix.errors import ConfigError
from skyfix.identify.track import TrackerConfig, cut_where_it_stops, track_with_still_pieces

FPS = 30.0
RAD_PX = 1 / 275.0
ON = TrackerConfig()
NO_GHOST = TrackerConfig(ghost_frozen_px=0)


def _rays(path_px: np.ndarray) -> np.ndarray:
    """Unit rays near az 120, el 20 deg for a 2D path in pixels (x along az, y along el)."""
    az = math.radians(120) + path_px[:, 0] * RAD_PX / math.cos(math.radians(20))
    el = math.radians(20) + path_px[:, 1] * RAD_PX
    return np.stack([np.cos(el) * np.sin(az), np.cos(el) * np.cos(az), np.sin(el)], -1)


def _cut(path_px, config=ON, occluded=None):
    n = len(path_px)
    t = 1.7e9 + np.arange(n) / FPS
    tid, _, still = cut_where_it_stops(np.zeros(n, np.int64), np.full(n, -1, np.int64), t,
                                       _rays(path_px), RAD_PX, config, occluded_frac=occluded)
    return tid, still


def _slow_then_ghost(seed=0, v_px_s=4.0, move_s=6.0, ghost_s=1.5, ghost_noise_px=0.1):
    """A far aircraft moving at v_px_s (centroid noise 0.3 px; atsugi seed 1's jet sinking
    behind the skyline moves 3-5 px/s), then the ghost it leaves in a lag difference: the
    static structure's blob, fixed to ~0.1 px, with one wild centroid (the last frame where
    a piece of the aircraft still showed)."""
    rng = np.random.default_rng(seed)
    tm = np.arange(int(move_s * FPS)) / FPS
    moving = np.stack([v_px_s * tm, 0.6 * v_px_s * tm], -1) + rng.normal(0, 0.3, (len(tm), 2))
    end = moving[-1] + [0.5, 0.3]
    ghost = end + rng.normal(0, ghost_noise_px, (int(ghost_s * FPS), 2))
    ghost[3] += [3.5, -1.0]
    return np.concatenate([moving, ghost]), len(tm)


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("ghost_s", [1.5, 0.7])  # the track may keep only part of the ghost
def test_a_moving_track_that_ends_in_a_frozen_run_is_cut(seed, ghost_s):
    path, n_move = _slow_then_ghost(seed, ghost_s=ghost_s)
    # the dead-stop cut alone (>= 10 px/s before the stop) leaves it on the track
    tid, still = _cut(path, NO_GHOST)
    assert (tid == 0).all() and not still.any()
    tid, still = _cut(path)
    assert len(np.unique(tid)) == 2 and tid[0] != tid[-1]
    first = int(np.argmax(still))
    assert abs(first - n_move) <= 6  # within 0.2 s of where the ghost starts
    assert still[n_move + 6:].all() and not still[:n_move - 6].any()


@pytest.mark.parametrize("v_px_s", [3.0, 1.5, 0.6])
@pytest.mark.parametrize("noise_px", [0.3, 0.15])
def test_a_slow_far_receding_aircraft_is_kept(v_px_s, noise_px):
    # an aircraft flying away: its angular rate falls as 1 / range^2 (range doubling over
    # the 20 s), a still smaller blob, its centroid drifting and wandering by its noise
    tm = np.arange(int(20 * FPS)) / FPS
    s = v_px_s * 20 * tm / (20 + tm)  # integral of v / (1 + t/20)^2
    path = np.stack([s, 0.4 * s], -1)
    for seed in range(3):
        p = path + np.random.default_rng(seed).normal(0, noise_px, path.shape)
        tid, still = _cut(p)
        assert (tid == 0).all() and not still.any()


def test_a_far_aircraft_that_keeps_moving_slowly_after_the_lag_period_is_kept():
    # 4 px/s, then 1 px/s (a turn towards the camera): it still drifts a pixel a second
    rng = np.random.default_rng(3)
    t1, t2 = np.arange(int(6 * FPS)) / FPS, np.arange(1, int(3 * FPS)) / FPS
    a = np.stack([4.0 * t1, 2.0 * t1], -1)
    b = a[-1] + np.stack([1.0 * t2, 0.5 * t2], -1)
    path = np.concatenate([a, b]) + rng.normal(0, 0.15, (len(t1) + len(t2), 2))
    tid, still = _cut(path)
    assert (tid == 0).all() and not still.any()


def test_the_ghost_sits_on_structure_where_occlusion_is_measured():
    path, n_move = _slow_then_ghost()
    n = len(path)
    open_sky = np.zeros(n)
    tid, still = _cut(path, occluded=open_sky)  # a blob in open sky: not a ghost
    assert (tid == 0).all() and not still.any()
    on_skyline = np.where(np.arange(n) >= n_move - 30, 0.5, 0.0)
    tid, still = _cut(path, occluded=on_skyline)
    assert still[n_move + 6:].all() and not still[:n_move - 6].any()
    tid, still = _cut(path, TrackerConfig(ghost_min_occluded=0), occluded=open_sky)
    assert still[n_move + 6:].all()


def test_ghost_frozen_px_zero_turns_it_off_and_bad_values_are_rejected():
    path, _ = _slow_then_ghost()
    tid, still = _cut(path, TrackerConfig(ghost_frozen_px=0))
    assert not still.any()
    # shorter than ghost_min_s: left alone
    path, _ = _slow_then_ghost(ghost_s=0.4)
    assert not _cut(path)[1].any()
    assert TrackerConfig.from_dict({"ghost_frozen_px": 0}).ghost_frozen_px == 0
    with pytest.raises(ConfigError):
        TrackerConfig.from_dict({"ghost_frozen_fraction": 1.5})
    with pytest.raises(ConfigError):
        TrackerConfig.from_dict({"ghost_frozen_fraction": 0})
    with pytest.raises(ConfigError):
        TrackerConfig.from_dict({"ghost_moved_px": -1})


def test_track_with_still_pieces_reads_the_occluded_frac_column():
    path, n_move = _slow_then_ghost(1)
    n = len(path)
    r = _rays(path)
    df = pd.DataFrame({"t_unix_s": 1.7e9 + np.arange(n) / FPS, "ray_e": r[:, 0],
                       "ray_n": r[:, 1], "ray_u": r[:, 2], "bbox_w_px": 6.0, "bbox_h_px": 5.0,
                       "occluded_frac": np.where(np.arange(n) >= n_move - 30, 0.5, 0.0)})
    out, still = track_with_still_pieces(df, ON)
    assert (out.track_id >= 0).all()
    assert out.track_id.iloc[0] != out.track_id.iloc[-1]
    assert still[n_move + 6:].all() and not still[:n_move - 6].any()
    out, still = track_with_still_pieces(df.assign(occluded_frac=0.0), ON)
    assert not still.any() and out.track_id.nunique() == 1


def _gap_then_ghost(v_px_s, fps=10.0, move_s=4.0, gap_s=2.1, ghost_n=7, seed=0):
    """A track moving at v_px_s, lost for gap_s (the aircraft behind the skyline), then the
    ghost: ghost_n frozen rays where it was before the gap (survey10: 10 frames/s, 7-9 rays)."""
    rng = np.random.default_rng(seed)
    tm = np.arange(int(move_s * fps)) / fps
    moving = np.stack([v_px_s * tm, 0.6 * v_px_s * tm], -1) + rng.normal(0, 0.2, (len(tm), 2))
    ghost = moving[-3] + rng.normal(0, 0.02, (ghost_n, 2))
    tg = tm[-1] + gap_s + np.arange(ghost_n) / fps
    return np.concatenate([tm, tg]), np.concatenate([moving, ghost]), len(tm)


@pytest.mark.parametrize("seed", [0, 1])
def test_a_frozen_tail_after_a_gap_is_cut_when_the_track_was_moving(seed):
    # the lookback lands in the gap (on the ghosted place itself): the rate before the gap says
    # the track moved; 7 rays at 10 frames/s are enough
    t, path, n_move = _gap_then_ghost(4.0, seed=seed)
    n = len(t)
    tid, _, still = cut_where_it_stops(np.zeros(n, np.int64), np.full(n, -1, np.int64),
                                       1.7e9 + t, _rays(path), RAD_PX, ON)
    assert still[n_move:].all() and not still[:n_move].any()
    # the same tail after a slow far aircraft (0.6 px/s) is kept
    t, path, _ = _gap_then_ghost(0.6, seed=seed)
    tid, _, still = cut_where_it_stops(np.zeros(n, np.int64), np.full(n, -1, np.int64),
                                       1.7e9 + t, _rays(path), RAD_PX, ON)
    assert not still.any()
    # without the gap the lookback itself finds the motion (the rule as before)
    t, path, _ = _gap_then_ghost(4.0, gap_s=0.1, seed=seed)
    tid, _, still = cut_where_it_stops(np.zeros(n, np.int64), np.full(n, -1, np.int64),
                                       1.7e9 + t, _rays(path), RAD_PX, ON)
    assert still[n_move:].all()
