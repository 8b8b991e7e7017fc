"""The tracker's size gate: a large, close aircraft does not join a small bird's track."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from skyfix.errors import ConfigError
from skyfix.identify.track import TrackerConfig, track_detections


def _bird_then_big_aircraft(size_px: float = 250.0, el0_deg: float = 38.0):
    """A 4 px bird tracked for 2 s, then (bird lost) a ``size_px`` aircraft blob (at the
    table's default 1/275 rad per px) from ``el0_deg`` elevation, the bird at 32 deg,
    moving fast away from it: a large, close aircraft passing a bird overhead."""
    fps = 30.0
    tb = np.arange(0, 2.0, 1 / fps)
    ta = np.arange(2.0 + 1 / fps, 4.0, 1 / fps)

    def ray(az_deg, el_deg):
        az, el = np.radians(az_deg), np.radians(el_deg)
        return np.stack([np.cos(el) * np.sin(az), np.cos(el) * np.cos(az), np.sin(el)], -1)

    bird = ray(160 + 0.5 * tb, 32 - 0.3 * tb)
    air = ray(np.full_like(ta, 161.0), el0_deg + 12.0 * (ta - ta[0]))
    rows = np.concatenate([bird, air])
    df = pd.DataFrame({"t_unix_s": 1.7e9 + np.concatenate([tb, ta]),
                       "ray_e": rows[:, 0], "ray_n": rows[:, 1], "ray_u": rows[:, 2],
                       "bbox_w_px": np.r_[np.full(len(tb), 4.0), np.full(len(ta), size_px)],
                       "bbox_h_px": np.r_[np.full(len(tb), 4.0), np.full(len(ta), size_px)]})
    return df, len(tb)


def test_a_large_aircraft_blob_does_not_join_a_small_birds_track():
    df, nb = _bird_then_big_aircraft()
    # without the size gate the position gate, wide for a large blob, lets the bird's
    # track take the aircraft (the failure seen on the demo survey, BENCHMARKS.md)
    # (stop cut off too: the bird's slow piece is still enough for it to cut the head off)
    off = track_detections(df, TrackerConfig(max_size_ratio=0, split_depth=0, stop_min_s=0))
    assert off.track_id.iloc[nb + 1] == off.track_id.iloc[0] >= 0
    on = track_detections(df, TrackerConfig(split_depth=0))
    bird, air = on.track_id.iloc[:nb], on.track_id.iloc[nb:]
    assert bird.nunique() == 1 and bird.iloc[0] >= 0
    assert bird.iloc[0] not in set(air)
    assert (air == air.mode().iloc[0]).mean() > 0.9 and air.mode().iloc[0] >= 0


def test_a_17_deg_blob_does_not_join_a_small_track():
    # the 1920 px camera's failure (BENCHMARKS.md "A 1920 x 1920 camera, round 2"): past
    # the zenith a 17 deg aircraft blob was taken by a 0.25 deg track 4 deg away; here a
    # 17 deg blob 3 deg from a 4 px bird's track (size ratio 17 against the 1 deg floor:
    # inside a gate of 30, outside 10)
    df, nb = _bird_then_big_aircraft(size_px=80.0, el0_deg=35.0)
    wide = track_detections(df, TrackerConfig(max_size_ratio=30.0, split_depth=0,
                                              stop_min_s=0))
    assert wide.track_id.iloc[nb + 1] == wide.track_id.iloc[0] >= 0
    on = track_detections(df, TrackerConfig(split_depth=0, stop_min_s=0))
    assert on.track_id.iloc[0] >= 0 and on.track_id.iloc[0] not in set(on.track_id.iloc[nb:])


def test_size_gate_settings():
    assert TrackerConfig().max_size_ratio == 10.0
    assert TrackerConfig.from_dict({"max_size_ratio": 0}).max_size_ratio == 0.0   # off
    with pytest.raises(ConfigError, match="max_size_ratio"):
        TrackerConfig.from_dict({"max_size_ratio": -1})
