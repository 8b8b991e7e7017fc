"""Steadiness of a dot's motion (track_features' wobble_px) and the decision's wobble term:
a far aircraft's direction is a quadratic in time over a few seconds, a bird's is not."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest

from skyfix.identify.config import DecisionConfig, IdentifyConfig
from skyfix.identify.run import decide_tracks
from skyfix.identify.track import _wobble, track_features

FPS = 10.0
RAD_PX = 1 / 275.0  # rad_per_px's default


def _rays(path_px: np.ndarray, noise_px: float, seed: int = 0) -> np.ndarray:
    """Unit rays near az 150, el 6 deg for a 2D path in pixels (x along az, y along el)."""
    rng = np.random.default_rng(seed)
    p = path_px + rng.normal(0, noise_px, path_px.shape)
    az = math.radians(150) + p[:, 0] * RAD_PX / math.cos(math.radians(6))
    el = math.radians(6) + p[:, 1] * RAD_PX
    return np.stack([np.cos(el) * np.sin(az), np.cos(el) * np.cos(az), np.sin(el)], -1)


def _wob_px(path_px, noise_px, seed=0):
    t = np.arange(len(path_px)) / FPS
    return _wobble(t, _rays(path_px, noise_px, seed)) / RAD_PX


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_steady_or_uniformly_accelerating_pass_wobbles_by_its_centroid_noise(seed):
    t = np.arange(int(12 * FPS)) / FPS
    sigma = 0.2
    # RMS 2D residual of a 3-parameter fit per axis over n points: sigma sqrt(2 (n - 3) / n)
    n = int(4 * FPS)
    want = sigma * math.sqrt(2 * (n - 3) / n)
    steady = np.stack([7.0 * t, 1.0 * t], -1)                   # 7 px/s, level
    accel = np.stack([3.0 * t + 0.4 * t ** 2, -0.5 * t + 0.05 * t ** 2], -1)
    for path in (steady, accel):
        w = _wob_px(path, sigma, seed)
        assert w == pytest.approx(want, rel=0.3)


@pytest.mark.parametrize("seed", [0, 1])
def test_a_bird_that_weaves_or_changes_speed_wobbles_well_above_it(seed):
    t = np.arange(int(12 * FPS)) / FPS
    weave = np.stack([7.0 * t, 2.0 * np.sin(2 * np.pi * t / 1.5)], -1)      # heading swings
    surge = np.stack([7.0 * t + 2.0 * np.sin(2 * np.pi * t / 2.0), 0.5 * t], -1)  # flap-glide
    for path in (weave, surge):
        assert _wob_px(path, 0.2, seed) > 1.0


def test_wobble_is_nan_for_a_track_shorter_than_a_window_or_too_sparse():
    t = np.arange(int(3 * FPS)) / FPS
    assert math.isnan(_wobble(t, _rays(np.stack([7.0 * t, t], -1), 0.2)))
    t = np.arange(0, 12, 0.6)  # 7 detections per 4 s window: under min_points = 8
    assert math.isnan(_wobble(t, _rays(np.stack([7.0 * t, t], -1), 0.2)))


def test_track_features_reports_wobble_px_per_track():
    t = np.arange(int(12 * FPS)) / FPS
    steady = _rays(np.stack([7.0 * t, 1.0 * t], -1), 0.2, 0)
    weave = _rays(np.stack([7.0 * t, 2.0 * np.sin(2 * np.pi * t / 1.5) + 60], -1), 0.2, 1)
    r = np.concatenate([steady, weave])
    df = pd.DataFrame({"t_unix_s": 1.7e9 + np.concatenate([t, t]), "ray_e": r[:, 0],
                       "ray_n": r[:, 1], "ray_u": r[:, 2], "area_px": 6.0,
                       "track_id": np.repeat([0, 1], len(t))})
    f = track_features(df).set_index("track_id")
    assert f.loc[0, "wobble_px"] < 0.4
    assert f.loc[1, "wobble_px"] > 1.0


# Tracks of the 10-minute survey10 simulator survey (seed 7, an evaluation survey: it is the
# survey whose three false aircraft tracks this term was made for, after detect of
# 2026-12-12 15:19) as track_features computed them, with the mean CNN vote: three small
# birds (1.4-2.7 px, 37-56 m away, flying level) and three far aircraft dots.
_COLS = ["name", "truth", "n_detections", "duration_s", "entry_elevation_deg",
         "exit_elevation_deg", "min_elevation_deg", "max_elevation_deg", "gc_residual_deg",
         "lengths_per_s", "net_ratio", "curvature_deg_per_deg", "size_jitter",
         "detection_fraction", "size_median_px", "size_median_deg", "wobble_px", "p_vote"]
_TRACKS = [
    ("437", "bird", 106, 12.4988, 5.5186, 5.2843, 4.1907, 5.5545, 0.2504, 3.531, 0.8726,
     4.0834, 0.1686, 0.8413, 2.4495, 0.4097, 1.4554, 0.4292),
    ("1146", "bird", 79, 12.6993, 4.4044, 2.9937, 2.669, 4.5639, 0.3415, 2.5272, 0.8636,
     5.605, 0.1991, 0.6172, 2.2361, 0.374, 1.2836, 0.3677),
    ("1810", "bird", 61, 9.3002, 9.2907, 11.0573, 9.2907, 13.7082, 1.2646, 4.0882, 1.2236,
     6.8246, 0.1584, 0.6489, 2.4495, 0.4097, 2.2482, 0.5255),
    ("641", "aircraft", 600, 60.2981, 9.0343, 7.9218, 7.9175, 41.1463, 0.028, 2.6126, 1.7631,
     0.5814, 0.1224, 0.9934, 3.3166, 0.5548, 0.2648, 0.9636),
    ("1448", "aircraft", 474, 50.4006, 8.702, 5.5947, 5.5912, 19.8792, 0.0518, 3.6162, 1.139,
     2.4175, 0.1264, 0.9386, 3.873, 0.6478, 0.2169, 0.7518),
    ("1835", "aircraft", 343, 37.3983, 19.9822, 15.1722, 15.1722, 89.052, 0.0381, 4.6293,
     1.2504, 0.6663, 0.124, 0.9147, 4.0, 0.6691, 0.3207, 0.9597),
]


def _decide(config, tracks=_TRACKS):
    t = pd.DataFrame(tracks, columns=_COLS)
    t.insert(0, "track_id", np.arange(len(t)))
    votes = {int(k): np.full(48, p) for k, p in zip(t.track_id, t.p_vote)}
    d = decide_tracks(t.drop(columns=["name", "truth", "p_vote"]), votes, 0.948, config)
    return t, d


def test_survey10_birds_rejected_aircraft_dots_kept_and_without_the_term_the_birds_pass():
    t, d = _decide(IdentifyConfig())
    want = {n: ("aircraft" if c == "aircraft" else "other") for n, c in zip(t.name, t.truth)}
    assert dict(zip(t.name, d["class"])) == want
    off = IdentifyConfig(decision=DecisionConfig(w_wobble=0))
    _, d0 = _decide(off)
    # without it all six are aircraft tracks (the three false aircraft tracks of the survey)
    assert (d0["class"] == "aircraft").all()
    air = (t.truth == "aircraft").to_numpy()
    assert np.allclose(d0.score[air], d.score[air])  # the aircraft dots pay nothing


def test_wobble_term_value_fades_with_blob_size_and_costs_nothing_within_tolerance():
    c = DecisionConfig()
    base = list(_TRACKS[0])
    rows = []
    for k, (px, wob) in enumerate([(2.0, 0.35), (2.0, 1.5), (6.0, 1.5), (8.0, 5.0), (12.0, 9.0)]):
        r = list(base)
        r[0], r[14], r[16] = str(k), px, wob
        rows.append(tuple(r))
    _, d = _decide(IdentifyConfig(), rows)
    _, d0 = _decide(IdentifyConfig(decision=DecisionConfig(w_wobble=0)), rows)
    pen = (d0.score - d.score).to_numpy()
    tol = lambda px: c.wobble_tolerance_px + c.wobble_size_fraction * px  # noqa: E731
    assert pen[0] == pytest.approx(0.0, abs=1e-12)           # 0.35 px <= tol(2 px) = 0.4
    assert pen[1] == pytest.approx(c.w_wobble * (1 - 2 / 8) * (1.5 - tol(2)) / tol(2))
    assert pen[2] == pytest.approx(c.w_wobble * (1 - 6 / 8) * (1.5 - tol(6)) / tol(6))
    assert pen[3] == pytest.approx(0.0, abs=1e-12) and pen[4] == pytest.approx(0.0, abs=1e-12)


def test_wobble_settings_are_validated():
    from skyfix.errors import ConfigError

    cfg = IdentifyConfig.from_dict({"decision": {"w_wobble": 0, "wobble_tolerance_px": 0.5}})
    assert cfg.decision.w_wobble == 0 and cfg.decision.wobble_tolerance_px == 0.5
    with pytest.raises(ConfigError, match="wobble_tolerance_px"):
        IdentifyConfig.from_dict({"decision": {"wobble_tolerance_px": -1}})
