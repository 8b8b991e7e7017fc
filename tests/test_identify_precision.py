"""Identify's precision rules: the aircraft merged with static structure leaves its track
(structure_merges), a track that retraces an aircraft's path a moment later is its
frame-difference ghost (lag_ghosts), and the wobble tolerance of dots (survey5train's
birds)."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest

from skyfix.errors import ConfigError
from skyfix.identify.config import DecisionConfig, IdentifyConfig
from skyfix.identify.run import decide_tracks, lag_ghosts, structure_merges

FPS = 30.0
RAD_PX = 1 / 275.0
C = DecisionConfig()


def _rays(u_px: np.ndarray, v_px: np.ndarray) -> np.ndarray:
    """Unit rays near az 180, el 20 deg for pixel offsets (u along az, v along el)."""
    az = math.radians(180) + u_px * RAD_PX / math.cos(math.radians(20))
    el = math.radians(20) + v_px * RAD_PX
    return np.stack([np.cos(el) * np.sin(az), np.cos(el) * np.cos(az), np.sin(el)], -1)


def _merge(rows_t, rows_u, rows_v, rows_a, rows_w, tid, part):
    t = np.asarray(rows_t, float)
    rays = _rays(np.asarray(rows_u, float), np.asarray(rows_v, float))
    size = np.asarray(rows_w, float) * RAD_PX
    tid, part = np.asarray(tid), np.asarray(part)
    air = np.ones(len(t), bool)
    return structure_merges(t, rays, np.asarray(rows_a, float), size, tid, part,
                            sorted(set(tid[tid >= 0].tolist())), air, RAD_PX, C)


def _pass(n=90, rate_px=2.0, area=150.0, width=30.0):
    """A straight pass at rate_px per frame, constant blob: (t, u, v, area, width)."""
    i = np.arange(n)
    return (i / FPS, rate_px * i, 0.5 * i, np.full(n, area), np.full(n, width))


def test_a_blob_merged_with_a_tree_leaves_the_track_the_free_blobs_stay():
    t, u, v, a, w = (x.copy() for x in _pass())
    # frames 40-54: the aircraft (30 px wide, 150 px^2) merges with a tree 40 px to one side:
    # 2.5 times the area, centroid pulled 18 px toward the tree (0.6 of its size)
    m = (np.arange(len(t)) >= 40) & (np.arange(len(t)) < 55)
    u[m] -= 18.0
    a[m] = 375.0
    w[m] = 60.0
    out = _merge(t, u, v, a, w, np.zeros(len(t), int), np.full(len(t), -1))
    assert out[m].all()
    assert not out[~m].any()


def test_a_track_of_merged_blobs_beside_the_aircraft_track_goes_whole():
    # the aircraft's own track 0 (free, moving, with a gap where the merge is), and a
    # track 1 of merged blobs anchored to the treeline, 30 px off, 2.3 times the area
    t, u, v, a, w = _pass(n=120)
    gap = (np.arange(120) >= 50) & (np.arange(120) < 80)
    tt = np.concatenate([t[~gap], t[gap]])
    uu = np.concatenate([u[~gap], np.full(gap.sum(), u[50] - 30.0) + 0.1 * np.arange(gap.sum())])
    vv = np.concatenate([v[~gap], np.full(gap.sum(), v[50]) + 0.05 * np.arange(gap.sum())])
    aa = np.concatenate([a[~gap], np.full(gap.sum(), 345.0)])
    ww = np.concatenate([w[~gap], np.full(gap.sum(), 80.0)])
    tid = np.concatenate([np.zeros((~gap).sum(), int), np.ones(gap.sum(), int)])
    out = _merge(tt, uu, vv, aa, ww, tid, np.full(len(tt), -1))
    assert out[tid == 1].all()
    assert not out[tid == 0].any()


def test_a_second_aircraft_moving_beside_the_first_is_no_merge():
    # the same geometry, but track 1 moves on with the aircraft (a second aircraft, or the
    # other half of a large one): not anchored to anything
    t, u, v, a, w = _pass(n=120)
    sel = (np.arange(120) >= 50) & (np.arange(120) < 80)
    tt = np.concatenate([t, t[sel]])
    uu = np.concatenate([u, u[sel] - 25.0])
    vv = np.concatenate([v, v[sel]])
    aa = np.concatenate([a, np.full(sel.sum(), 345.0)])
    ww = np.concatenate([w, np.full(sel.sum(), 80.0)])
    tid = np.concatenate([np.zeros(120, int), np.ones(sel.sum(), int)])
    out = _merge(tt, uu, vv, aa, ww, tid, np.full(len(tt), -1))
    assert not out.any()


def test_a_larger_aircraft_crossing_a_far_one_is_no_merge_of_it():
    # track 0: a far aircraft (12 px blob, 1 px/frame); track 1: a closer one (80 px, 350 px^2
    # vs 60) crossing it at 4 px/frame, its blob holding track 0's direction for a while
    i = np.arange(150)
    t0, u0, v0 = i / FPS, 1.0 * i, np.zeros(150)
    j = np.arange(40, 110)
    t1, u1, v1 = j / FPS, np.full(len(j), 75.0), 4.0 * (j - 75)
    tt = np.concatenate([t0, t1])
    uu, vv = np.concatenate([u0, u1]), np.concatenate([v0, v1])
    aa = np.concatenate([np.full(150, 60.0), np.full(len(j), 350.0)])
    ww = np.concatenate([np.full(150, 12.0), np.full(len(j), 80.0)])
    tid = np.concatenate([np.zeros(150, int), np.ones(len(j), int)])
    out = _merge(tt, uu, vv, aa, ww, tid, np.full(len(tt), -1))
    assert not out.any()


def test_a_close_pass_that_grows_and_turns_fast_keeps_every_blob():
    # overhead pass: the angular rate peaks and the image grows 10 times in 1.5 s, smoothly
    # (an aircraft's image grows as 1 / range^2), so the extrapolated path is far off: no
    # jump in area, no merge
    n = 150
    tc = (np.arange(n) - 75) / FPS
    d_m, v_ms, f_px = 60.0, 70.0, 275.0  # closest distance, speed, focal length in px/rad
    ang = np.arctan2(v_ms * tc, d_m)      # the direction swings 180 deg across the pass
    u = f_px * ang
    rng = d_m / np.cos(ang)
    width = f_px * 35.0 / rng             # a 35 m jet
    area = 0.3 * width ** 2
    out = _merge(tc, u, np.zeros(n), area, width, np.zeros(n, int), np.full(n, -1))
    assert not out.any()


def test_structure_merge_settings_are_validated_and_zero_turns_it_off():
    off = IdentifyConfig.from_dict({"decision": {"structure_area_ratio": 0}})
    assert off.decision.structure_area_ratio == 0
    t, u, v, a, w = (x.copy() for x in _pass())
    u[40:55] -= 18.0
    a[40:55] = 375.0
    out = structure_merges(t, _rays(u, v), a, w * RAD_PX, np.zeros(len(t), int),
                           np.full(len(t), -1), [0], np.ones(len(t), bool), RAD_PX,
                           off.decision)
    assert not out.any()
    for key in ("structure_area_ratio", "structure_offset_fraction", "structure_step_s"):
        with pytest.raises(ConfigError, match=key):
            IdentifyConfig.from_dict({"decision": {key: -1}})


# Tracks of the survey5train simulator survey (seed 8, today's detect with occluded_frac),
# as track_features computed them, with the mean CNN vote: two small birds (2.2-2.6 px,
# 63-106 detections, every other feature inside its tolerance) that the wobble tolerance of
# 0.3 px + 0.15 x size let through as false aircraft tracks, and aircraft dots of 2.6-4.9 px.
_COLS = ["name", "truth", "n_detections", "duration_s", "entry_elevation_deg",
         "exit_elevation_deg", "min_elevation_deg", "max_elevation_deg", "gc_residual_deg",
         "lengths_per_s", "net_ratio", "curvature_deg_per_deg", "size_jitter",
         "detection_fraction", "size_median_px", "size_median_deg", "wobble_px", "p_vote"]
_TRACKS = [
    ("371", "bird", 106, 13.1992, 8.2091, 14.293, 8.1678, 14.293, 0.8019, 3.9384, 1.0875,
     3.6774, 0.1525, 0.797, 2.6458, 0.471, 0.7387, 0.541),
    ("630", "bird", 63, 9.6005, 20.3287, 23.9019, 19.8097, 23.9335, 0.3446, 4.0821, 0.9735,
     8.4786, 0.1683, 0.6495, 2.2361, 0.3981, 0.6704, 0.5417),
    ("31", "aircraft", 116, 11.5008, 7.2622, 11.1672, 7.2622, 11.1672, 0.0134, 2.1328, 1.039,
     0.3901, 0.1469, 1.0, 2.8284, 0.5035, 0.1437, 0.9481),
    ("411", "aircraft", 104, 10.6998, 29.1179, 15.437, 15.437, 29.1179, 0.0349, 2.6232,
     1.035, 1.0569, 0.1517, 0.963, 2.6458, 0.471, 0.2151, 0.9452),
    ("101", "aircraft", 193, 19.1994, 4.2632, 59.4101, 4.2549, 59.4101, 0.1484, 0.7448, 5.92,
     0.2722, 0.1271, 1.0, 3.7417, 0.6661, 0.4059, 0.9435),
    ("350", "aircraft", 242, 24.9008, 20.843, 29.9368, 20.843, 89.0208, 0.1322, 5.45, 1.0916,
     1.1966, 0.0983, 0.968, 4.899, 0.8721, 0.4544, 0.9573),
    ("433", "aircraft", 198, 19.7006, 4.2576, 58.0183, 4.2202, 58.0183, 0.0947, 0.7459,
     5.8734, 0.1528, 0.0991, 1.0, 3.6056, 0.6419, 0.4526, 0.9594),
]


def _decide(config):
    t = pd.DataFrame(_TRACKS, columns=_COLS)
    t.insert(0, "track_id", np.arange(len(t)))
    votes = {int(k): np.full(48, p) for k, p in zip(t.track_id, t.p_vote)}
    return t, decide_tracks(t.drop(columns=["name", "truth", "p_vote"]), votes, 0.948, config)


def test_survey5train_birds_rejected_by_the_dot_wobble_tolerance_aircraft_kept():
    t, d = _decide(IdentifyConfig())
    want = {n: ("aircraft" if c == "aircraft" else "other") for n, c in zip(t.name, t.truth)}
    assert dict(zip(t.name, d["class"])) == want
    # the former tolerance (0.3 px + 0.15 x size) lets the larger bird through (with its
    # real votes, not their mean, both: scores +0.34 and +0.01 on the survey), and charges
    # both birds less
    old = IdentifyConfig(decision=DecisionConfig(wobble_tolerance_px=0.3,
                                                 wobble_size_fraction=0.15))
    _, d0 = _decide(old)
    bird = (t.truth == "bird").to_numpy()
    assert d0["class"][0] == "aircraft"
    assert (d0.score[bird] > d.score[bird] + 0.5).all()
    assert (d0["class"][~bird] == "aircraft").all()
    # every aircraft dot here is within the new tolerance: it pays nothing
    air = (t.truth == "aircraft").to_numpy()
    c = DecisionConfig()
    tol = c.wobble_tolerance_px + c.wobble_size_fraction * t.size_median_px[air]
    assert (t.wobble_px[air] <= tol).all()


def _ghost_scene(delay_s=1.0, offset_frac=0.15, ghost_len_s=1.5, second_aircraft=False):
    """Aircraft track 0 (12 s, 40 px/s, blob 60 px) and track 1: a blob on its path
    ``delay_s`` later, ``offset_frac`` of its size across it, for ``ghost_len_s``; with
    ``second_aircraft`` track 1 runs the whole pass."""
    ta = np.arange(0, 12, 1 / FPS)
    ua, va = 40.0 * ta, 8.0 * ta
    if second_aircraft:
        tg = ta[ta >= delay_s]
    else:
        tg = ta[(ta >= 5.0) & (ta < 5.0 + ghost_len_s)]
    n = np.array([-8.0, 40.0]) / math.hypot(8.0, 40.0)  # across the path
    ug = 40.0 * (tg - delay_s) + offset_frac * 60.0 * n[0]
    vg = 8.0 * (tg - delay_s) + offset_frac * 60.0 * n[1]
    t = np.concatenate([ta, tg])
    rays = _rays(np.concatenate([ua, ug]), np.concatenate([va, vg]))
    size = np.full(len(t), 60.0 * RAD_PX)
    tid = np.concatenate([np.zeros(len(ta), int), np.ones(len(tg), int)])
    return t, rays, size, tid


@pytest.mark.parametrize("delay_s", [1.0, 3.0])
def test_a_blob_that_retraces_the_aircraft_path_a_lag_later_is_its_ghost(delay_s):
    t, rays, size, tid = _ghost_scene(delay_s)
    assert lag_ghosts(t, rays, size, tid, [0, 1], RAD_PX, C) == [1]


def test_no_ghost_off_the_path_beyond_the_delays_or_a_whole_second_pass():
    t, rays, size, tid = _ghost_scene(offset_frac=0.6)   # off the path: another object
    assert lag_ghosts(t, rays, size, tid, [0, 1], RAD_PX, C) == []
    t, rays, size, tid = _ghost_scene(delay_s=5.0)       # longer after than any lag
    assert lag_ghosts(t, rays, size, tid, [0, 1], RAD_PX, C) == []
    t, rays, size, tid = _ghost_scene(second_aircraft=True)  # a whole pass of its own
    assert lag_ghosts(t, rays, size, tid, [0, 1], RAD_PX, C) == []
    t, rays, size, tid = _ghost_scene()
    off = DecisionConfig(ghost_max_delay_s=0)
    assert lag_ghosts(t, rays, size, tid, [0, 1], RAD_PX, off) == []
