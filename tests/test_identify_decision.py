"""Track-level decision: track features that separate aircraft from birds and trees, the
fitted decision on simulator tracks, calibration of its confidence."""

import math
from dataclasses import replace

import numpy as np
import pandas as pd
import pytest

from skyfix.identify.config import DecisionConfig, IdentifyConfig
from skyfix.identify.run import decide_tracks
from skyfix.identify.track import _size_jitter, track_detections, track_features

DEG = math.pi / 180


def _pass(t, rate_deg_s=5.0, az_deg=120.0):
    a = math.radians(az_deg)
    h = np.array([math.sin(a), math.cos(a), 0.0])
    ang = np.radians(15 + rate_deg_s * t)
    return np.cos(ang)[:, None] * np.array([0.0, 0.0, 1.0]) + np.sin(ang)[:, None] * h


def test_size_jitter_separates_a_flapping_blob_from_a_growing_one():
    t = np.arange(0, 10, 1 / 30)
    growing = 30.0 * np.exp(0.15 * t)                       # an approaching aircraft
    flapping = growing * (1 + 0.4 * np.sin(2 * np.pi * 4.0 * t))   # 4 Hz wing beat
    assert _size_jitter(t, growing) < 0.01
    assert _size_jitter(t, flapping) > 0.2
    assert math.isnan(_size_jitter(t[:4], growing[:4]))
    # two blobs of one object in a frame are summed, not seen as a pulse
    tt = np.repeat(t, 2)
    assert _size_jitter(tt, np.repeat(growing / 2, 2)) < 0.01


def test_track_features_report_size_jitter_and_low_curvature_for_a_straight_pass():
    rng = np.random.default_rng(3)
    t = np.arange(0, 8, 0.1)
    r = _pass(t) + rng.normal(0, 0.03 * DEG, (len(t), 3))
    r /= np.linalg.norm(r, axis=1, keepdims=True)
    df = pd.DataFrame({"t_unix_s": 1.7e9 + t, "ray_e": r[:, 0], "ray_n": r[:, 1],
                       "ray_u": r[:, 2], "area_px": 40.0 * np.exp(0.1 * t)})
    f = track_features(track_detections(df)).iloc[0]
    assert f.size_jitter < 0.01
    assert f.curvature_deg_per_deg < 2.0


def _row(**kw):
    base = dict(track_id=1, n_detections=200, duration_s=10.0, gc_residual_deg=0.3,
                lengths_per_s=2.5, net_ratio=1.0, curvature_deg_per_deg=2.0, size_jitter=0.05)
    base.update(kw)
    return base


def _decide(rows, p_votes, config=None):
    feats = pd.DataFrame(rows)
    votes = {int(r["track_id"]): np.full(20, p) for r, p in zip(rows, p_votes)}
    return decide_tracks(feats, votes, 0.75, config or IdentifyConfig())


def test_each_track_feature_term_can_only_lower_the_score():
    rows = [_row(track_id=1), _row(track_id=2, curvature_deg_per_deg=40.0),
            _row(track_id=3, size_jitter=0.3), _row(track_id=4, lengths_per_s=12.0),
            _row(track_id=5, net_ratio=0.1), _row(track_id=6, gc_residual_deg=6.0),
            _row(track_id=7, duration_s=0.5)]
    d = _decide(rows, [0.95] * len(rows))
    s = d.score.to_numpy()
    assert d["class"].iloc[0] == "aircraft"
    assert np.all(s[1:] < s[0])
    # with every feature weight at zero only the CNN votes count
    flat = IdentifyConfig(decision=DecisionConfig(w_gc=0, w_speed=0, w_net=0, w_curv=0,
                                                  w_jitter=0, short_penalty=0))
    s0 = _decide(rows, [0.95] * len(rows), flat).score.to_numpy()
    assert np.allclose(s0, s0[0])


# Tracks of the three_sites simulator survey (seed 0, evaluation only: the decision was set
# on seeds 1-2): features as track_features computed them, and the CNN's mean vote. The
# rule before 2026-12-12 (no slow / curvature / jitter / flicker terms, CNN votes at full
# weight for any blob size) called the bird and the three trees aircraft.
_COLS = ["name", "truth", "n_detections", "duration_s", "gc_residual_deg", "lengths_per_s",
         "net_ratio", "curvature_deg_per_deg", "size_jitter", "detection_fraction",
         "size_median_px", "p_vote", "n_votes"]
_SIM_TRACKS = [
    ("A7", "aircraft", 535, 19.9, 0.4833, 4.724, 0.9884, 4.404, 0.165, 0.8946, 6.16, 0.9547, 48),
    ("A16", "aircraft", 131, 6.933, 0.04611, 1.745, 1.11, 2.533, 0.08471, 0.6268, 8.83, 0.9227,
     48),
    ("A26", "aircraft", 233, 8.133, 1.176, 2.798, 1.912, 1.092, 0.08766, 0.951, 18, 0.9700, 48),
    ("B2", "bird", 276, 19.93, 2.463, 6.063, 0.6171, 9.351, 0.2292, 0.4608, 2.83, 0.9782, 48),
    ("B10", "aircraft", 478, 18.63, 0.01184, 4.157, 0.9256, 0.2934, 0.1027, 0.8536, 6.48, 0.9567,
     48),
    ("B12", "tree", 6, 1.233, 0.118, 0.4715, 0.05509, np.nan, 0.02695, 0.1579, 26.8, 0.8578, 6),
    ("B13", "aircraft", 263, 10.03, 2.501, 2.398, 1.465, 5.673, 0.1651, 0.8709, 23.5, 0.9729,
     48),
    ("C7", "aircraft", 238, 9.633, 0.2018, 1.868, 2.575, 0.2718, 0.04198, 0.8207, 18.2, 0.9785,
     48),
    ("C10", "tree", 42, 5.967, 0.9199, 0.05074, 3.158, 21.26, 0.08973, 0.2333, 85.1, 0.7933, 42),
    ("C11", "aircraft", 468, 18.3, 0.05242, 4.898, 1.018, 0.4616, 0.07742, 0.8509, 7.68, 0.9712,
     48),
    ("C25", "tree", 12, 1.434, 0.6718, 0.2836, 2.288, 3.764, 0.009373, 0.2727, 85, 0.7921, 12),
]
_THRESHOLD = 0.753858  # the shipped model's threshold when these votes were taken


def _sim_decide(config):
    # votes of the model of that time, so its threshold is their zero point
    config = replace(config, decision=replace(config.decision, cnn_reference_prob=_THRESHOLD))
    t = pd.DataFrame(_SIM_TRACKS, columns=_COLS)
    t.insert(0, "track_id", np.arange(len(t)))
    votes = {int(k): np.full(int(n), p) for k, n, p in zip(t.track_id, t.n_votes, t.p_vote)}
    d = decide_tracks(t.drop(columns=["name", "truth", "p_vote", "n_votes"]), votes,
                      _THRESHOLD, config)
    return t, d


def test_simulator_tracks_birds_and_trees_rejected_every_aircraft_kept():
    t, d = _sim_decide(IdentifyConfig())
    got = dict(zip(t.name, d["class"]))
    want = {n: ("aircraft" if c == "aircraft" else "other") for n, c in zip(t.name, t.truth)}
    assert got == want
    # the previous rule on the same tracks: the four false aircraft tracks of BENCHMARKS.md
    old = IdentifyConfig(decision=DecisionConfig(w_slow=0, w_curv=0, w_jitter=0, w_fraction=0,
                                                 cnn_full_size_px=0, net_min_duration_s=2.0,
                                                 confidence_slope=1.0))
    t, d_old = _sim_decide(old)
    false_old = sorted(n for n, c, tr in zip(t.name, d_old["class"], t.truth)
                       if c == "aircraft" and tr != "aircraft")
    assert false_old == ["B12", "B2", "C10", "C25"]


def test_confidence_is_the_calibrated_sigmoid_of_the_score_and_agrees_with_the_class():
    cfg = IdentifyConfig()
    t, d = _sim_decide(cfg)
    z = d.score.to_numpy()
    p_air = 1 / (1 + np.exp(-cfg.decision.confidence_slope * z))
    conf = np.where(d["class"] == "aircraft", p_air, 1 - p_air)
    assert np.allclose(d.confidence, conf)
    assert np.all(d.confidence >= 0.5)
    assert np.all((d["class"] == "aircraft") == (z >= 0))


def test_detection_fraction_counts_frames_seen_against_frames_spanned():
    t = np.arange(0, 6, 0.1)
    a = _pass(t, az_deg=30.0)
    b = _pass(t, rate_deg_s=4.0, az_deg=250.0)
    keep_b = np.arange(len(t)) % 3 == 0          # a flickering object: every third frame
    rows = [(ti, 1, *ri) for ti, ri in zip(t, a)] + \
        [(ti, 2, *ri) for ti, ri in zip(t[keep_b], b[keep_b])]
    df = pd.DataFrame(rows, columns=["t_unix_s", "object_id", "ray_e", "ray_n", "ray_u"])
    df["t_unix_s"] = 1.7e9 + np.round(df.t_unix_s * 10) / 10
    df["area_px"] = 9.0
    cfg = {"tracker": {"max_tentative_gap_s": 1.0, "coast_s": 1.0}}
    tr = track_detections(df, IdentifyConfig.from_dict(cfg).tracker)
    f = track_features(tr)
    owner = tr[tr.track_id >= 0].groupby("track_id").object_id.agg(lambda s: s.mode().iloc[0])
    frac = dict(zip(f.track_id.map(owner), f.detection_fraction))
    assert frac[1] == pytest.approx(1.0)
    assert frac[2] == pytest.approx(1 / 3, abs=0.03)


def test_a_dot_needs_a_long_steady_track_to_be_called_aircraft():
    # CNN votes 0.99 everywhere: for a 2.5 px dot they carry little, so a 4 s dot track is
    # other (a flickering bird), a 20 s one aircraft (a far aircraft), a 20 px blob aircraft
    rows = [_row(track_id=1, size_median_px=2.5, duration_s=4.0, n_detections=40),
            _row(track_id=2, size_median_px=2.5, duration_s=20.0, n_detections=200),
            _row(track_id=3, size_median_px=20.0, duration_s=4.0, n_detections=40)]
    d = _decide(rows, [0.99, 0.99, 0.99])
    assert d["class"].tolist() == ["other", "aircraft", "aircraft"]
    assert d.cnn_score.iloc[0] < 0.5 * d.cnn_score.iloc[2]


def test_cnn_reference_prob_decouples_the_decision_from_the_model_threshold():
    rows = [_row(track_id=1), _row(track_id=2, curvature_deg_per_deg=30.0)]
    feats = pd.DataFrame(rows)
    votes = {1: np.full(20, 0.9), 2: np.full(20, 0.9)}
    cfg = IdentifyConfig.from_dict({"decision": {"cnn_reference_prob": 0.75}})
    a = decide_tracks(feats, votes, 0.75, cfg)
    b = decide_tracks(feats, votes, 0.996, cfg)         # a retrained model's strict threshold
    own = IdentifyConfig.from_dict({"decision": {"cnn_reference_prob": 0.0}})
    c = decide_tracks(feats, votes, 0.996, own)
    assert np.allclose(a.score, b.score)
    assert (c.score < a.score - 2).all()                 # 0: the model's threshold is the zero
    d = decide_tracks(feats, votes, 0.996, IdentifyConfig())   # default: fixed zero points
    assert IdentifyConfig().decision.cnn_reference_prob == 0.4
    assert (d.score > a.score).all()


def test_dot_zero_point_applies_to_small_blobs_only():
    # the zero point runs from cnn_dot_reference_prob (blobs up to cnn_full_size_px) to
    # cnn_reference_prob (from small_blob_px), logit-linear in between
    cfg = IdentifyConfig.from_dict({"decision": {"cnn_reference_prob": 0.5,
                                                 "cnn_dot_reference_prob": 0.25,
                                                 "w_dot": 0.0}})
    rows = [_row(track_id=i, size_median_px=px) for i, px in enumerate((8.0, 10.0, 12.0, 40.0))]
    votes = {i: np.full(20, 0.5) for i in range(4)}
    d = decide_tracks(pd.DataFrame(rows), votes, 0.95, cfg)
    lg = lambda q: math.log(q / (1 - q))  # noqa: E731
    assert d.cnn_score.iloc[0] == pytest.approx(-lg(0.25), rel=1e-6)   # 8 px: the dot zero
    assert d.cnn_score.iloc[1] == pytest.approx(-0.5 * lg(0.25), rel=1e-6)
    assert d.cnn_score.iloc[2] == pytest.approx(0.0, abs=1e-9)        # 12 px: p = 0.5 is zero
    assert d.cnn_score.iloc[3] == pytest.approx(0.0, abs=1e-9)
    from skyfix.errors import ConfigError
    with pytest.raises(ConfigError, match="cnn_dot_reference_prob"):
        IdentifyConfig.from_dict({"decision": {"cnn_dot_reference_prob": -0.1}})
    from skyfix.errors import ConfigError
    with pytest.raises(ConfigError, match="cnn_reference_prob"):
        IdentifyConfig.from_dict({"decision": {"cnn_reference_prob": 1.0}})


# Tracks of the survey5train training survey (seed 8) with [tracker] split_depth = 6, as
# track_features computed them: a bird piece freed by the split (diving 26 -> 10 deg
# elevation in 8 s, a 2.8 px dot) and three aircraft: a far dot climbing 4 -> 58 deg (it
# approaches), a dot descending 29 -> 15 deg, a 24 px departure receding 22 -> 2 deg.
# p_vote: the mean CNN vote, except the bird's 0.75: the constant vote that gives its
# score without the climb term (+0.03; its 48 real votes, mean 0.69, gave +0.04).
_CLIMB_COLS = ["name", "truth", "n_detections", "duration_s", "entry_elevation_deg",
               "exit_elevation_deg", "min_elevation_deg", "max_elevation_deg",
               "gc_residual_deg", "lengths_per_s", "net_ratio", "curvature_deg_per_deg",
               "size_jitter", "detection_fraction", "size_median_px", "size_median_deg",
               "n_votes", "p_vote"]
_CLIMB_TRACKS = [
    ("bird", "bird", 79, 8.0009, 25.8695, 10.2052, 10.2052, 25.8695, 0.685, 4.371, 1.0027,
     6.5801, 0.1633, 0.9753, 2.8284, 0.4497, 48, 0.75),
    ("far", "aircraft", 187, 18.601, 4.2741, 58.0183, 4.2741, 58.0183, 0.0958, 0.9627, 5.2003,
     0.1886, 0.0999, 1.0, 3.7417, 0.5949, 48, 0.9423),
    ("dot", "aircraft", 104, 10.6998, 29.1179, 15.437, 15.437, 29.1179, 0.0349, 2.9371, 1.035,
     1.0569, 0.1517, 0.963, 2.6458, 0.4207, 48, 0.9452),
    ("departure", "aircraft", 34, 3.4002, 22.1845, 2.0842, 2.0842, 22.1845, 0.1879, 1.1474,
     1.3516, 0.6906, 0.0338, 0.9714, 24.4131, 3.8816, 34, 0.792),
]


def _climb_decide(config):
    t = pd.DataFrame(_CLIMB_TRACKS, columns=_CLIMB_COLS)
    t.insert(0, "track_id", np.arange(len(t)))
    votes = {int(k): np.full(int(n), p) for k, n, p in zip(t.track_id, t.n_votes, t.p_vote)}
    d = decide_tracks(t.drop(columns=["name", "truth", "p_vote", "n_votes"]), votes, 0.948,
                      config)
    return t, d


def test_climb_term_rejects_a_dot_diving_down_the_low_sky_and_keeps_aircraft():
    t, d = _climb_decide(IdentifyConfig())
    # net elevation change / duration / blob size, in body lengths per second
    assert d.elevation_lengths_per_s.iloc[0] == pytest.approx(
        (25.8695 - 10.2052) / 8.0009 / 0.4497, rel=1e-9)
    assert dict(zip(t.name, d["class"])) == {"bird": "other", "far": "aircraft",
                                             "dot": "aircraft", "departure": "aircraft"}
    # without the term the bird is an aircraft track (the split's false track)
    off = IdentifyConfig(decision=DecisionConfig(w_climb=0))
    _, d0 = _climb_decide(off)
    assert d0["class"].iloc[0] == "aircraft"
    assert np.allclose(d0.score.iloc[1:], d.score.iloc[1:])    # aircraft untouched
    # the bound: level flight at speed_tolerance_per_s (4) lengths/s is allowed 4 sin(el) in
    # elevation, a climb of climb_tolerance_per_s (2) adds 2 cos(el); just under it, no cost
    el = 20.0
    allowed = 4 * math.sin(math.radians(el)) + 2 * math.cos(math.radians(el))
    rows = [_row(track_id=k, size_median_px=3.0, size_median_deg=0.5, duration_s=20.0,
                 entry_elevation_deg=el, exit_elevation_deg=el + f * allowed * 20 * 0.5,
                 min_elevation_deg=el, max_elevation_deg=el) for k, f in ((1, 0.99), (2, 1.5))]
    dd = _decide(rows, [0.95, 0.95])
    c = IdentifyConfig().decision
    assert dd.score.iloc[0] - dd.score.iloc[1] == pytest.approx(
        c.w_climb * 0.5 * allowed / c.climb_tolerance_per_s, rel=1e-6)
    # large blobs are exempt (frame differencing splits them: their blob size is no length)
    big = [dict(r, size_median_px=30.0) for r in rows]
    assert np.allclose(*_decide(big, [0.95, 0.95]).score.to_numpy())


def test_a_large_track_faint_in_the_difference_is_a_cloud_not_an_aircraft():
    # tracks with the CNN at 0.9: a drifting cloud (2000 px, the difference barely over
    # detect's threshold, 0.1 body lengths a second), a close aircraft as large (contrast
    # 35), a small faint dot (a distant aircraft, 12 px: faintness alone says nothing of a
    # dot), an aircraft at dusk (as faint and large as the cloud but 2.5 lengths a second
    # over 200 detections) and a faint fragment as fast over 10 detections
    rows = [_row(track_id=1, area_median_px=2000.0, contrast_median=11.0, lengths_per_s=0.1,
                 size_median_px=40.0),
            _row(track_id=2, area_median_px=2000.0, contrast_median=35.0, lengths_per_s=1.2,
                 size_median_px=40.0),
            _row(track_id=3, area_median_px=12.0, contrast_median=11.0, size_median_px=4.0),
            _row(track_id=4, area_median_px=2000.0, contrast_median=11.0, lengths_per_s=2.5,
                 size_median_px=40.0),
            _row(track_id=5, area_median_px=2000.0, contrast_median=11.0, lengths_per_s=2.5,
                 size_median_px=40.0, n_detections=10)]
    votes = [0.9] * len(rows)
    out = _decide(rows, votes).set_index("track_id")
    assert list(out.faint_extended) == [True, False, False, False, True]
    assert out.loc[1, "class"] == "other" and out.loc[2, "class"] == "aircraft"
    assert out.loc[4, "class"] == "aircraft"
    off = IdentifyConfig(decision=replace(DecisionConfig(), w_faint=0.0))
    assert _decide(rows, votes, off).set_index("track_id").loc[1, "class"] == "aircraft"
    # the term is exactly w_faint
    d = _decide(rows, votes).set_index("track_id").score - \
        _decide(rows, votes, off).set_index("track_id").score
    assert list(d) == pytest.approx([-8.0, 0.0, 0.0, 0.0, -8.0])
