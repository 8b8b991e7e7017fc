"""An aircraft merged with clutter into one blob (skyfix.identify.run.merged_blobs): out of
its track, not an aircraft detection; a close pass that grows fast is not a merge."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from skyfix.identify.config import DecisionConfig
from skyfix.identify.run import merged_blobs, shape_features
from skyfix.identify.track import track_features

C = DecisionConfig()


def _flag(t, area, tid, part=None, tracks=(0,)):
    part = np.full(len(t), -1) if part is None else part
    return merged_blobs(t, area, tid, part, tracks, C.merged_area_ratio, C.merged_window_s)


def test_a_run_of_blobs_tens_of_times_the_aircrafts_area_is_flagged_and_only_it():
    fps = 10.0
    t = np.arange(100) / fps
    area = np.full(100, 25.0)
    area[40:52] = np.linspace(1200, 3500, 12)  # 1.2 s merged with a cloud edge / a tree
    tid = np.zeros(100, np.int64)
    m = _flag(t, area, tid)
    assert m[40:52].all() and m.sum() == 12
    # a second blob of the track in the same frame (part_of_track) is judged the same way
    t2 = np.concatenate([t, [4.55, 7.0]])
    a2 = np.concatenate([area, [4000.0, 30.0]])
    tid2 = np.concatenate([tid, [-1, -1]])
    part2 = np.concatenate([np.full(100, -1), [0, 0]])
    m2 = _flag(t2, a2, tid2, part2)
    assert m2[100] and not m2[101]
    # tracks not named (not aircraft) are left alone; ratio 0 turns it off
    assert not _flag(t, area, tid, tracks=()).any()
    assert not merged_blobs(t, area, tid, np.full(100, -1), [0], 0.0, 1.5).any()


@pytest.mark.parametrize("miss_m", [30.0, 60.0, 150.0])
def test_a_close_pass_growing_with_inverse_range_squared_is_not_a_merge(miss_m):
    # 60 m/s past the camera at miss_m: area ~ 1 / range^2, 30 fps, through closest approach
    t = np.arange(-6, 6, 1 / 30)
    rng_m = np.hypot(miss_m, 60.0 * t)
    area = 400.0 * (100.0 / rng_m) ** 2
    m = _flag(t, area, np.zeros(len(t), np.int64))
    assert not m.any()
    # the growth over the window is what the ratio must clear: at most ~6x on a 30 m pass
    i0 = int(np.argmin(np.abs(t)))
    w = np.abs(t - t[i0]) <= C.merged_window_s
    assert area[i0] / np.quantile(area[w], 0.25) < C.merged_area_ratio / 2


def test_identify_site_takes_the_merged_blobs_out_of_the_aircraft_track():
    """End to end with the shipped model: an aircraft (aircraft crops) moving 40 px/s for
    8 s at 30 fps, merged for 1 s with a tree into a blob 40 times its area."""
    from skyfix.identify import IdentifyConfig, identify_site

    crops = sorted((Path(__file__).parent / "data" / "identify_crops" / "aircraft").glob("*.png"))
    air = [p.read_bytes() for p in crops]
    fps, rad_px = 30.0, 1 / 275.0
    n = int(8 * fps)
    tm = np.arange(n) / fps
    rng = np.random.default_rng(4)
    px = np.stack([40.0 * tm, 16.0 * tm], -1) + rng.normal(0, 0.3, (n, 2))
    merged = (tm >= 3.0) & (tm < 4.0)
    px[merged] += [4.0, 3.0]  # the merged blob's centroid is pulled towards the tree
    az = math.radians(120) + px[:, 0] * rad_px / math.cos(math.radians(20))
    el = math.radians(20) + px[:, 1] * rad_px
    r = np.stack([np.cos(el) * np.sin(az), np.cos(el) * np.cos(az), np.sin(el)], -1)
    pick = rng.integers(len(air), size=n)
    df = pd.DataFrame({"site": "A", "t_unix_s": 1.7e9 + tm, "ray_e": r[:, 0],
                       "ray_n": r[:, 1], "ray_u": r[:, 2],
                       "bbox_w_px": np.where(merged, 120.0, 20.0),
                       "bbox_h_px": np.where(merged, 80.0, 10.0),
                       "area_px": np.where(merged, 6000.0, 150.0),
                       "crop_png": [air[i] for i in pick]})
    off = IdentifyConfig.from_dict({"decision": {"merged_area_ratio": 0}})
    dets, _ = identify_site(df, off)
    assert (dets["class"] == "aircraft").all()  # without the rule: all aircraft
    assert (dets.loc[merged, "track_id"] >= 0).any()  # and the merged blobs in its tracks
    dets, tracks = identify_site(df, IdentifyConfig())
    assert (dets.loc[merged, "class"] == "other").all()
    assert (dets.loc[merged, "track_id"] < 0).all()
    assert (dets.loc[merged, "part_of_track"] < 0).all()
    assert (dets.loc[~merged, "class"] == "aircraft").all()
    assert (dets.loc[~merged, "track_id"] >= 0).all()


def test_shape_features_leave_out_the_blobs_merged_with_a_tree():
    """A straight 8 s track (25 px blobs, 30 px/s) whose blobs merge with a tree 50 px off its
    path for a frame now and then (3000 px, the tree's centroid): each merge is a jump to the
    tree and back, which halves the straightness of all detections; without them the track
    is straight again. A track with no such blobs has the same features either way."""
    fps, n = 30.0, 240
    t = 1.7e9 + np.arange(n) / fps
    u = 100.0 + 30.0 * np.arange(n) / fps
    v = np.full(n, 300.0)
    area = np.full(n, 25.0)
    for k in range(20, n, 24):       # ten single-frame merges
        v[k] += 50.0
        area[k] = 3000.0
    az = np.radians(120.0) + (u - 100.0) / 275.0
    el = np.radians(20.0) + (v - 300.0) / 275.0
    df = pd.DataFrame({"t_unix_s": t, "ray_e": np.cos(el) * np.sin(az),
                       "ray_n": np.cos(el) * np.cos(az), "ray_u": np.sin(el), "u_px": u,
                       "v_px": v, "area_px": area, "track_id": np.zeros(n, np.int64),
                       "part_of_track": np.full(n, -1)})
    plain = track_features(df).iloc[0]
    clean = shape_features(df, C).iloc[0]
    assert plain.straightness < 0.5
    assert clean.straightness > 0.98
    assert clean.n_detections == n - 10
    same = df.assign(area_px=25.0, v_px=300.0)
    same[["ray_e", "ray_n", "ray_u"]] = np.column_stack(
        [np.cos(np.radians(20.0)) * np.sin(az), np.cos(np.radians(20.0)) * np.cos(az),
         np.full(n, np.sin(np.radians(20.0)))])
    pd.testing.assert_frame_equal(shape_features(same, C), track_features(same))
