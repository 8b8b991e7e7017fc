"""Blob size in the tracker's assignment cost; the stop cut after a few missed frames."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest

from skyfix.errors import ConfigError
from skyfix.identify.track import TrackerConfig, cut_where_it_stops, track_detections

FPS = 30.0


def _ray(az_deg, el_deg):
    az, el = np.radians(az_deg), np.radians(el_deg)
    return np.stack([np.cos(el) * np.sin(az), np.cos(el) * np.cos(az), np.sin(el)], -1)


def _aircraft_past_a_hidden_bird(shift_deg=2.0, gap_s=0.3):
    """A 60 px aircraft climbing at 8 deg/s; a 2 px bird where the aircraft will be at
    t = 2 s, lost (hidden in the aircraft's blob) for ``gap_s`` before; at t = 2 s the
    aircraft's centroid steps ``shift_deg`` sideways onto the bird's place (its blob merges
    with something): the coasting bird track then predicts the blob better than the
    aircraft's own track (demo seed 1, site B, frame 436)."""
    t = np.arange(0, 4.0, 1 / FPS)
    x = 2.0
    air = _ray(160.0 + np.where(t >= x, shift_deg, 0.0), 20 + 8.0 * t)
    tb = t[t < x - gap_s]
    bird = _ray(160 + shift_deg + 0.2 * (tb - x), 20 + 8.0 * x + 0.1 * (tb - x))
    rows = np.concatenate([air, bird])
    size = np.r_[np.full(len(t), 60.0), np.full(len(tb), 2.0)]
    df = pd.DataFrame({"t_unix_s": 1.7e9 + np.r_[t, tb], "ray_e": rows[:, 0],
                       "ray_n": rows[:, 1], "ray_u": rows[:, 2],
                       "bbox_w_px": size, "bbox_h_px": size})
    return df, len(t)


@pytest.mark.parametrize("shift_deg,gap_s", [(1.5, 0.2), (2.0, 0.3), (3.0, 0.2)])
def test_a_coasting_birds_track_does_not_take_the_aircrafts_blob(shift_deg, gap_s):
    df, na = _aircraft_past_a_hidden_bird(shift_deg, gap_s)
    # without the size term the bird's track takes the aircraft's blob (the size ratio,
    # 12.5 with the floor, inside a size gate of 30) and the aircraft's track is broken;
    # the term ranks what such a gate lets pair (the default gate, 10, also stops this one)
    off = track_detections(df, TrackerConfig(size_cost_sigma_ln=0, max_size_ratio=30.0))
    air, bird = off.track_id.to_numpy()[:na], off.track_id.to_numpy()[na:]
    assert (air == bird[0]).sum() >= 1
    assert (air == air[0]).sum() < na
    for cfg in (TrackerConfig(size_cost_sigma_ln=1.0, max_size_ratio=30.0), TrackerConfig()):
        on = track_detections(df, cfg)
        air, bird = on.track_id.to_numpy()[:na], on.track_id.to_numpy()[na:]
        assert bird[0] >= 0 and (air == bird[0]).sum() == 0
        assert (air == air[0]).all() and air[0] >= 0


def test_two_blobs_of_one_size_are_tracked_as_before():
    """The size term only ranks gated pairs: equal sizes add nothing (same labels)."""
    df, _ = _aircraft_past_a_hidden_bird(2.0, 0.3)
    df["bbox_w_px"] = df["bbox_h_px"] = 20.0
    a = track_detections(df, TrackerConfig(size_cost_sigma_ln=0)).track_id
    b = track_detections(df, TrackerConfig()).track_id
    assert a.equals(b)


def test_size_cost_settings():
    assert TrackerConfig().size_cost_sigma_ln == 1.0  # on by default: see docs/identify.md
    assert TrackerConfig.from_dict({"size_cost_sigma_ln": 0}).size_cost_sigma_ln == 0.0
    with pytest.raises(ConfigError, match="size_cost_sigma_ln"):
        TrackerConfig.from_dict({"size_cost_sigma_ln": -0.5})


RAD_PX = 1 / 275.0


def _rays_px(p):
    az = math.radians(120) + p[:, 0] * RAD_PX / math.cos(math.radians(20))
    el = math.radians(20) + p[:, 1] * RAD_PX
    return np.stack([np.cos(el) * np.sin(az), np.cos(el) * np.cos(az), np.sin(el)], -1)


def _move_gap_stop(gap_s, seed=0):
    """40 px/s for 6 s, ``gap_s`` without detections (the aircraft behind a tree's edge),
    then 2 s on one place (the tree's blob that swallowed it)."""
    rng = np.random.default_rng(seed)
    tm = np.arange(int(6 * FPS)) / FPS
    moving = np.stack([40 * tm, 24 * tm], -1)
    t_still = tm[-1] + gap_s + np.arange(int(2 * FPS)) / FPS
    still = np.repeat(moving[-1:] + 40 * gap_s * np.array([[1.0, 0.6]]), len(t_still), 0)
    p = np.concatenate([moving, still]) + rng.normal(0, 0.3, (len(tm) + len(t_still), 2))
    t = 1.7e9 + np.r_[tm, t_still]
    return t, _rays_px(p), len(tm)


@pytest.mark.parametrize("seed", [0, 1])
def test_a_stop_right_after_missed_frames_is_cut(seed):
    t, r, n_move = _move_gap_stop(0.4, seed)
    n = len(t)
    tid, _, still = cut_where_it_stops(np.zeros(n, np.int64), np.full(n, -1, np.int64), t, r,
                                       RAD_PX, TrackerConfig())
    assert len(np.unique(tid)) == 2
    first = int(np.argmax(still))
    assert n_move <= first <= n_move + 3
    assert not still[:n_move].any()


def test_a_stop_after_a_long_gap_is_not_judged_on_the_stale_rate():
    t, r, _ = _move_gap_stop(1.5)
    n = len(t)
    tid, _, still = cut_where_it_stops(np.zeros(n, np.int64), np.full(n, -1, np.int64), t, r,
                                       RAD_PX, TrackerConfig())
    assert not still.any() and len(np.unique(tid)) == 1
