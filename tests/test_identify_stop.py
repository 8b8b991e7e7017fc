"""Cutting a track where it comes to a dead stop on static clutter (cut_where_it_stops)."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest

from skyfix.errors import ConfigError
from skyfix.identify.track import (TrackerConfig, cut_where_it_stops, track_detections,
                                   track_with_still_pieces)

FPS = 30.0
RAD_PX = 1 / 275.0  # rad_per_px's default: a 960 px, 200 degree fish-eye
ON = TrackerConfig()


def _rays(path_px: np.ndarray, seed: int = 0, noise_px: float = 0.3) -> np.ndarray:
    """Unit rays near az 120, el 20 deg for a 2D path in pixels (x along az, y along el),
    with Gaussian centroid noise."""
    rng = np.random.default_rng(seed)
    p = path_px + rng.normal(0, noise_px, path_px.shape)
    az = math.radians(120) + p[:, 0] * RAD_PX / math.cos(math.radians(20))
    el = math.radians(20) + p[:, 1] * RAD_PX
    return np.stack([np.cos(el) * np.sin(az), np.cos(el) * np.cos(az), np.sin(el)], -1)


def _cut(path_px, seed=0, config=ON):
    n = len(path_px)
    t = 1.7e9 + np.arange(n) / FPS
    tid, still = cut_where_it_stops(np.zeros(n, np.int64), np.full(n, -1, np.int64), t,
                                    _rays(path_px, seed), RAD_PX, config)[::2]
    return tid, still


def _move_then_stop(v_px_s=15.0, move_s=8.0, still_s=2.0):
    """Steady motion at v_px_s (0.5 px/frame, the demo's departing aircraft) then a dead stop:
    the blob of the tree it descended into."""
    tm = np.arange(int(move_s * FPS)) / FPS
    moving = np.stack([v_px_s * tm, 0.6 * v_px_s * tm], -1)
    still = np.repeat(moving[-1:] + [[4.0, 2.0]], int(still_s * FPS), axis=0)
    return np.concatenate([moving, still]), len(tm)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_track_that_moves_then_stops_dead_is_cut_at_the_stop(seed):
    path, n_move = _move_then_stop()
    tid, still = _cut(path, seed)
    assert len(np.unique(tid)) == 2
    # the cut lies within a few frames of the stop; the still piece is flagged
    first_still = int(np.argmax(still))
    assert abs(first_still - n_move) <= 3
    assert still[n_move + 3:].all() and not still[:n_move - 3].any()
    assert tid[0] != tid[-1]


def test_a_track_that_starts_still_then_moves_off_is_cut_too():
    path, n_move = _move_then_stop()
    tid, still = _cut(path[::-1].copy())
    n_still = len(path) - n_move
    assert abs(int(np.argmin(still)) - n_still) <= 3
    assert tid[0] != tid[-1]


def test_stop_min_s_zero_turns_it_off():
    path, _ = _move_then_stop()
    tid, still = _cut(path, config=TrackerConfig(stop_min_s=0))
    assert (tid == 0).all() and not still.any()


@pytest.mark.parametrize("v_px_s", [3.0, 1.0, 0.5])
def test_a_slow_steady_track_is_not_cut(v_px_s):
    # a distant head-on aircraft: well under 1 px in 30 frames, for 20 s, never was fast
    tm = np.arange(int(20 * FPS)) / FPS
    path = np.stack([v_px_s * tm, 0.3 * v_px_s * tm], -1)
    for seed in range(3):
        tid, still = _cut(path, seed)
        assert (tid == tid[0]).all() and not still.any()


@pytest.mark.parametrize("decel_s", [1.5, 3.0, 5.0])
def test_a_smooth_deceleration_into_a_hover_is_not_cut(decel_s):
    # a helicopter slowing from 20 px/s to a hover in decel_s, then hovering 3 s
    v0 = 20.0
    td = np.arange(int(decel_s * FPS)) / FPS
    s = v0 * (td - td ** 2 / (2 * decel_s))
    hover = np.full(int(3 * FPS), v0 * decel_s / 2)
    x = np.concatenate([np.arange(int(4 * FPS)) / FPS * v0 - 4 * v0, s, hover])
    path = np.stack([x, 0.5 * x], -1)
    for seed in range(3):
        tid, still = _cut(path, seed)
        assert (tid == tid[0]).all() and not still.any()


def test_a_stop_that_is_not_still_enough_is_not_cut():
    # after the "stop" the blob wanders 3 px RMS: not one fixed place
    path, n_move = _move_then_stop()
    rng = np.random.default_rng(5)
    path[n_move:] += rng.normal(0, 3.0, path[n_move:].shape)
    tid, still = _cut(path)
    assert (tid == 0).all() and not still.any()


def test_track_detections_cuts_the_still_tail_into_its_own_track():
    path, n_move = _move_then_stop()
    r = _rays(path)
    t = 1.7e9 + np.arange(len(path)) / FPS
    df = pd.DataFrame({"t_unix_s": t, "ray_e": r[:, 0], "ray_n": r[:, 1], "ray_u": r[:, 2],
                       "bbox_w_px": 30.0, "bbox_h_px": 15.0})
    off = track_detections(df, TrackerConfig(stop_min_s=0))
    assert off.track_id.nunique() == 1 and (off.track_id >= 0).all()
    on, still = track_with_still_pieces(df, ON)
    assert on.track_id.iloc[0] != on.track_id.iloc[-1]
    assert (on.track_id >= 0).all()
    assert still[n_move + 3:].all() and not still[:n_move - 3].any()
    # the still piece is one track of its own
    assert on.track_id[still].nunique() == 1


def test_config_rejects_bad_stop_values():
    with pytest.raises(ConfigError):
        TrackerConfig.from_dict({"stop_spread_px": 0})
    with pytest.raises(ConfigError):
        TrackerConfig.from_dict({"stop_min_s": -1})
    assert TrackerConfig.from_dict({"stop_min_s": 0}).stop_min_s == 0


def test_identify_site_calls_the_still_piece_other_and_keeps_it_off_the_aircraft():
    """End to end with the shipped model: an aircraft (aircraft crops throughout: the tree
    blob it stops in still shows part of it) moving 60 px/s, then stopped dead for 2 s."""
    from pathlib import Path

    from skyfix.identify import IdentifyConfig, identify_site

    crops = sorted((Path(__file__).parent / "data" / "identify_crops" / "aircraft").glob("*.png"))
    air = [p.read_bytes() for p in crops]
    tm = np.arange(int(8 * FPS)) / FPS
    moving = np.stack([60.0 * tm, 24.0 * tm], -1)
    path = np.concatenate([moving, np.repeat(moving[-1:] + [[3.0, 1.0]], int(2 * FPS), 0)])
    r = _rays(path)
    n, nm = len(path), len(tm)
    pick = np.random.default_rng(1).integers(len(air), size=n)
    df = pd.DataFrame({"site": "A", "t_unix_s": 1.7e9 + np.arange(n) / FPS,
                       "ray_e": r[:, 0], "ray_n": r[:, 1], "ray_u": r[:, 2],
                       "bbox_w_px": 40.0, "bbox_h_px": 20.0, "area_px": 500.0,
                       "crop_png": [air[i] for i in pick]})
    off = IdentifyConfig.from_dict({"tracker": {"stop_min_s": 0}})
    dets, tracks = identify_site(df, off)
    assert (dets["class"] == "aircraft").all()  # without the cut: all aircraft
    dets, tracks = identify_site(df, IdentifyConfig())
    assert tracks.still_piece.sum() == 1
    assert (tracks.loc[tracks.still_piece, "class"] == "other").all()
    assert (dets["class"].iloc[:nm - 3] == "aircraft").all()
    tail = dets.iloc[nm + 3:]
    assert (tail["class"] == "other").all()
    # not given back to the aircraft track by its gated path either
    assert (tail["part_of_track"] < 0).all() and tail.track_id.nunique() == 1
