"""Tracker on viewing directions: crossings, gaps, azimuth wrap, features, baseline."""

import math

import numpy as np
import pandas as pd
import pytest

from skyfix.errors import ConfigError, DataError
from skyfix.identify.evaluate import track_metrics
from skyfix.identify.synthetic import synthetic_detections
from skyfix.identify.track import (TrackerConfig, nearest_neighbour_tracks, track_detections,
                                   track_features)

DEG = math.pi / 180


def _table(objs, fps=10.0, sigma_deg=0.05, seed=0):
    """Detections of objects given as functions t -> unit ray (T, 3), with visibility masks."""
    rng = np.random.default_rng(seed)
    rows = []
    for oid, (t, ray) in objs.items():
        r = ray + rng.normal(0, sigma_deg * DEG, ray.shape)
        r /= np.linalg.norm(r, axis=1, keepdims=True)
        for ti, ri in zip(t, r):
            rows.append((ti, oid, *ri))
    df = pd.DataFrame(rows, columns=["t_unix_s", "object_id", "ray_e", "ray_n", "ray_u"])
    df["t_unix_s"] = np.round(df["t_unix_s"] * fps) / fps + 1.7e9
    return df.sort_values(["t_unix_s", "object_id"]).reset_index(drop=True)


def _great_circle(t, t_mid, rate_deg_s, axis_az_deg, start_el_deg=90.0):
    """Unit rays moving at a constant rate along the vertical great circle of azimuth
    ``axis_az_deg``, passing elevation ``start_el_deg`` (on that side) at t_mid."""
    a = math.radians(axis_az_deg)
    h = np.array([math.sin(a), math.cos(a), 0.0])
    up = np.array([0.0, 0.0, 1.0])
    ang = np.radians(90 - start_el_deg + rate_deg_s * (t - t_mid))  # from the zenith
    return np.cos(ang)[:, None] * up + np.sin(ang)[:, None] * h


def test_two_objects_crossing_at_the_zenith_with_a_gap_keep_their_identity():
    t = np.arange(0, 16, 0.1)
    a = _great_circle(t, 8.0, 12.0, 0.0)     # north-south through the zenith
    b = _great_circle(t, 8.0, 9.0, 90.0)     # east-west through the zenith, same moment
    hide = (t > 3.0) & (t < 5.0)             # a cloud hides both for 2 s
    df = _table({1: (t[~hide], a[~hide]), 2: (t[~hide], b[~hide])})
    out = track_detections(df)
    m = track_metrics(out.object_id, out.track_id, out.t_unix_s)
    assert m["id_switches"] == 0
    assert m["n_tracks"] == 2
    assert m["coverage"] > 0.99
    nn = nearest_neighbour_tracks(df)
    mn = track_metrics(nn.object_id, nn.track_id, nn.t_unix_s)
    assert mn["n_tracks"] >= 2   # the baseline is reported, not required to be good


def test_azimuth_wrap_and_low_elevation_make_one_track():
    t = np.arange(0, 10, 0.1)
    az = np.radians(350 + 2.0 * t)  # through north, 350 -> 10 deg
    el = np.radians(8.0 + 0.2 * t)
    ray = np.stack([np.cos(el) * np.sin(az), np.cos(el) * np.cos(az), np.sin(el)], axis=1)
    out = track_detections(_table({7: (t, ray)}))
    assert set(out.track_id) == {0}


@pytest.mark.parametrize("gap_s, n_tracks", [(2.5, 1), (5.0, 2)])
def test_gap_bridged_up_to_max_gap(gap_s, n_tracks):
    t = np.arange(0, 20, 0.1)
    ray = _great_circle(t, 10.0, 6.0, 45.0, start_el_deg=60.0)
    keep = ~((t >= 8.0) & (t < 8.0 + gap_s))
    out = track_detections(_table({1: (t[keep], ray[keep])}), TrackerConfig(max_gap_s=3.0))
    assert out.track_id.nunique() == n_tracks
    assert (out.track_id >= 0).all()



def test_two_still_pieces_far_apart_are_not_joined_across_a_gap():
    """A tree crown's blob for 0.5 s, then 2.4 s later another crown's, 12 deg away (what
    a helicopter passing over a treeline leaves): the gap's gate would allow the jump (its
    accelerations grow with the gap), but a still object does not travel."""
    def still(az_deg, el_deg, t):
        az, el = math.radians(az_deg), math.radians(el_deg)
        return np.repeat([[math.cos(el) * math.sin(az), math.cos(el) * math.cos(az),
                           math.sin(el)]], len(t), 0)
    t1 = np.arange(0.0, 0.5, 0.1)
    t2 = np.arange(2.9, 4.0, 0.1)
    df = _table({1: (t1, still(200.0, 20.0, t1)), 2: (t2, still(208.0, 28.0, t2))})
    out = track_detections(df, TrackerConfig(max_gap_s=3.0))
    assert out.groupby("object_id").track_id.first().nunique() == 2
    # a moving object across the same gap is still one track (test above; and here)
    t = np.arange(0, 8, 0.1)
    ray = _great_circle(t, 4.0, 5.0, 200.0, start_el_deg=25.0)
    keep = ~((t >= 2.0) & (t < 4.4))
    out = track_detections(_table({1: (t[keep], ray[keep])}), TrackerConfig(max_gap_s=3.0))
    assert out.track_id.nunique() == 1

def test_synthetic_scenes_with_clutter_beat_the_nearest_neighbour_baseline():
    kf_sw = nn_sw = 0
    for seed in range(3):
        df = synthetic_detections(seed, duration_s=40, fps=10, n_aircraft=3, n_birds=3,
                                  n_insects=1, gaps_s=((15, 17.0),), clutter_per_frame=0.3)
        air = df.object_id.to_numpy() < 100
        for name, f in (("kf", track_detections), ("nn", nearest_neighbour_tracks)):
            out = f(df)
            m = track_metrics(np.where(air, out.object_id, -1),
                              np.where(air | (out.object_id < 0), out.track_id, -1), out.t_unix_s)
            if name == "kf":
                kf_sw += m["id_switches"]
                assert m["coverage"] >= 0.98
                mall = track_metrics(out.object_id, out.track_id, out.t_unix_s)
                assert mall["impure_detections"] <= 0.01 * len(df)
            else:
                nn_sw += m["id_switches"]
    assert kf_sw <= 4
    assert nn_sw > kf_sw


def test_features_of_a_straight_constant_rate_pass():
    t = np.arange(0, 10, 0.1)
    ray = _great_circle(t, 5.0, 5.0, 120.0, start_el_deg=50.0)
    df = _table({1: (t, ray)}, sigma_deg=0.02)
    df["area_px"] = 20.0 * np.exp(0.1 * (df.t_unix_s - df.t_unix_s.iloc[0]))
    f = track_features(track_detections(df))
    assert len(f) == 1
    r = f.iloc[0]
    assert r.rate_median_deg_s == pytest.approx(5.0, rel=0.03)
    assert r.gc_residual_deg < 0.05
    assert r.duration_s == pytest.approx(9.9, abs=1e-6)
    assert r.size_trend_per_s == pytest.approx(0.1, rel=1e-3)
    assert r.straightness > 0.97
    # from 15 deg off the zenith to 64.5 deg off it (rays move away from the zenith)
    assert r.entry_elevation_deg == pytest.approx(75.0, abs=0.1)
    assert r.exit_elevation_deg == pytest.approx(25.5, abs=0.1)
    assert r.entry_azimuth_deg == pytest.approx(120.0, abs=0.5)


def test_bad_inputs_raise_clear_errors():
    with pytest.raises(DataError, match="ray_e"):
        track_detections(pd.DataFrame({"t_unix_s": [1.0]}))
    with pytest.raises(ConfigError, match="tracker.bogus"):
        TrackerConfig.from_dict({"bogus": 1})
    with pytest.raises(ConfigError, match="sigma_meas_deg"):
        TrackerConfig.from_dict({"sigma_meas_deg": -1})
    empty = track_detections(pd.DataFrame({"t_unix_s": [], "ray_e": [], "ray_n": [], "ray_u": []}))
    assert len(empty) == 0 and "track_id" in empty


def test_split_blobs_of_a_large_object_stay_one_track_with_parts():
    t = np.arange(0, 6, 0.1)
    main = _great_circle(t, 3.0, 8.0, 30.0, start_el_deg=50.0)
    # a second blob 3 deg away (inside a 10 deg wide aircraft), and an unrelated object
    # 20 deg away moving in parallel
    off = _great_circle(t, 3.0, 8.0, 33.5, start_el_deg=50.0)
    far = _great_circle(t, 3.0, 8.0, 60.0, start_el_deg=50.0)
    df = _table({1: (t, main), 2: (t, off), 3: (t, far)})
    sizes = {1: 60.0, 2: 12.0, 3: 8.0}  # px
    df["bbox_w_px"] = df["bbox_h_px"] = df.object_id.map(sizes)
    df["u_px"] = 0.0
    df["v_px"] = 0.0
    out = track_detections(df)
    m = out[out.object_id == 1]
    p = out[out.object_id == 2]
    f = out[out.object_id == 3]
    assert m.track_id.nunique() == 1 and (m.track_id >= 0).all()
    assert (p.track_id == -1).all() and (p.part_of_track == m.track_id.iloc[0]).all()
    assert f.track_id.nunique() == 1 and f.track_id.iloc[0] != m.track_id.iloc[0]


def _arc(p0, d, rate_deg_s, t):
    """Rays along the great circle from unit p0 in tangent direction d at rate_deg_s."""
    p0 = np.asarray(p0, float) / np.linalg.norm(p0)
    d = np.asarray(d, float) - p0 * (np.asarray(d, float) @ p0)
    d /= np.linalg.norm(d)
    a = np.radians(rate_deg_s * np.asarray(t, float))[:, None]
    return np.cos(a) * p0 + np.sin(a) * d


def test_split_where_motion_changes_cuts_switches_and_turns_not_straight_tracks():
    """A track that follows one object then another (crossing swap: new great circle), a
    track that turns back, and a straight one; only the first two are cut, at the change."""
    from skyfix.identify.track import split_where_motion_changes

    t = np.arange(0, 20, 0.1)
    up = np.array([0.0, 0.0, 1.0])
    p0 = np.array([0.0, math.cos(40 * DEG), math.sin(40 * DEG)])        # az 0, el 40
    a = _arc(p0, up, 2.0, t[t < 10])                                    # climbs north
    kink = a[-1]
    b = _arc(kink, np.cross(up, kink), 3.0, t[t >= 10] - 10)            # then east-ish
    switch = np.vstack([a, b])
    p1 = np.array([math.cos(20 * DEG), 0.0, math.sin(20 * DEG)])        # az 90, el 20
    straight = _arc(p1, up, 2.5, t)
    p2 = np.array([-math.cos(30 * DEG), 0.0, math.sin(30 * DEG)])       # az 270
    out_and_back = np.vstack([_arc(p2, up, 2.0, t[t < 12]),
                              _arc(p2, up, 2.0, 24 - t[t >= 12])])
    rng = np.random.default_rng(3)
    rays = np.vstack([switch, straight, out_and_back])
    rays = rays + rng.normal(0, 0.05 * DEG, rays.shape)
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    tt = np.tile(t, 3) + 1.7e9
    tid = np.repeat([0, 1, 2], len(t))
    part = np.full(len(tt), -1)
    # a split blob of track 0 late in the track (parts follow their track's cut)
    rays, tt = np.vstack([rays, switch[150]]), np.r_[tt, tt[150]]
    tid, part = np.r_[tid, -1], np.r_[part, 0]

    off = split_where_motion_changes(tid, part, tt, rays, TrackerConfig(split_depth=0))
    assert len(np.unique(off[0][off[0] >= 0])) == 3  # split_depth 0: nothing cut
    new_tid, new_part = split_where_motion_changes(tid, part, tt, rays,
                                                   TrackerConfig(split_depth=3))
    n = len(t)
    s0, s1, s2 = new_tid[:n], new_tid[n:2 * n], new_tid[2 * n:3 * n]
    assert len(set(s1)) == 1                                    # straight: untouched
    assert len(set(s0[t < 9.9])) == 1 and len(set(s0[t > 10.1])) == 1 and s0[0] != s0[-1]
    assert len(set(s2[t < 11.7])) == 1 and len(set(s2[t > 12.3])) == 1 and s2[0] != s2[-1]
    assert new_part[-1] == s0[150] and new_tid[-1] == -1
    assert len(np.unique(new_tid[new_tid >= 0])) == 5
    assert sorted(np.unique(new_tid[new_tid >= 0])) == list(range(5))


def test_tracker_split_depth_cuts_a_track_at_a_turn():
    """End to end: one object that turns onto another great circle is one track by default
    and two (cut at the turn) with split_depth (the default since 2026-12-12)."""
    t = np.arange(0, 20, 0.1)
    up = np.array([0.0, 0.0, 1.0])
    p0 = np.array([0.0, math.cos(40 * DEG), math.sin(40 * DEG)])
    a = _arc(p0, up, 2.0, t[t < 10])
    b = _arc(a[-1], np.cross(up, a[-1]), 2.0, t[t >= 10] - 10 + 0.1)
    df = _table({1: (t, np.vstack([a, b]))})
    one = track_detections(df, TrackerConfig(split_depth=0))
    assert set(one["track_id"]) == {0}
    two = track_detections(df, TrackerConfig(split_depth=2))
    assert TrackerConfig().split_depth > 0
    default = track_detections(df)["track_id"].to_numpy()
    assert np.array_equal(default, two["track_id"].to_numpy())
    tr = two["track_id"].to_numpy()
    ts = two["t_unix_s"].to_numpy() - 1.7e9
    assert len(set(tr)) == 2 and len(set(tr[ts < 9.8])) == 1 and len(set(tr[ts > 10.2])) == 1


def test_split_config_zero_means_off_and_negatives_are_errors():
    assert TrackerConfig.from_dict({"split_depth": 0}).split_depth == 0
    with pytest.raises(ConfigError, match="split_depth"):
        TrackerConfig.from_dict({"split_depth": -1})
    with pytest.raises(ConfigError, match="split_min_s"):
        TrackerConfig.from_dict({"split_min_s": 0})


@pytest.mark.parametrize("fps", [10.0, 30.0])
def test_an_overhead_pass_at_a_low_frame_rate_stays_one_track(fps):
    # 70 m/s, 60 m from the site at closest approach (its line of sight turns at up to
    # 67 deg/s and 50 deg/s^2): at 10 frames/s a constant-rate prediction falls 1-1.5 deg a
    # step behind, beyond the gate, unless the prediction allows the pass's own turning
    # (rate_accel_factor x rate^2); at 30 frames/s the step's share is under the noise
    t = np.arange(-12, 6, 1 / fps)
    p = np.stack([np.full_like(t, 25.0), 70.0 * t, np.full_like(t, 55.0)], axis=1)
    ray = p / np.linalg.norm(p, axis=1, keepdims=True)
    df = _table({1: (t, ray)}, fps=fps, sigma_deg=0.1)
    out = track_detections(df)
    m = track_metrics(out.object_id, out.track_id, out.t_unix_s)
    assert m["n_tracks"] == 1 and m["coverage"] > 0.99
    off = track_detections(df, TrackerConfig(rate_accel_factor=0.0))
    m0 = track_metrics(off.object_id, off.track_id, off.t_unix_s)
    if fps == 10.0:
        assert m0["n_tracks"] >= 2
    else:
        assert m0["n_tracks"] == 1
