"""Cross-site confirmation (skyfix.identify.confirm): a dot one site calls "other" that
another site's rays meet, as an object with an aircraft's physics, is an aircraft; a weak
aircraft track that no other site's track meets is not."""

import math

import numpy as np
import pandas as pd
import pytest

from skyfix.errors import ConfigError
from skyfix.identify.config import IdentifyConfig
from skyfix.identify.confirm import ConfirmConfig, confirm_across_sites, unsupported_tracks

T0 = 1_700_000_000.0
SITES = {"A": np.array([0.0, 0.0, 1.5]), "B": np.array([450.0, 80.0, 1.5]),
         "C": np.array([100.0, 500.0, 1.5])}


def light_aircraft(t):
    """11 m light aircraft, 70 m/s at 200 m: a 3 px dot from every site."""
    return np.array([-700.0, 300.0, 200.0]) + (t - T0)[:, None] * np.array([70.0, -5.0, 0.0])


def site_track(site, tid, t, points, *, cls="other", cnn=0.9, size_deg=0.6, noise_deg=0.02,
               seed=0, straightness=0.99):
    """(detections, track row) of a track at ``site`` seeing ``points`` (n, 3) at ``t``."""
    rng = np.random.default_rng(seed)
    d = points - SITES[site]
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    d = d + rng.normal(0, math.radians(noise_deg), d.shape)
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    dets = pd.DataFrame({"t_unix_s": t, "ray_e": d[:, 0], "ray_n": d[:, 1], "ray_u": d[:, 2],
                         "track_id": tid, "part_of_track": -1, "class": cls,
                         "confidence": 0.8})
    row = {"track_id": tid, "class": cls, "confidence": 0.8, "straightness": straightness,
           "still_piece": False, "cnn_mean_prob": cnn, "size_median_deg": size_deg,
           "n_detections": len(t)}
    return dets, row


def scene(parts):
    """parts: (site, tid, t, points, kwargs) -> dets and tracks tables per site."""
    dets, rows = {}, {}
    for site, tid, t, pts, kw in parts:
        d, r = site_track(site, tid, t, pts, **kw)
        dets.setdefault(site, []).append(d)
        rows.setdefault(site, []).append(r)
    return ({s: pd.concat(v, ignore_index=True) for s, v in dets.items()},
            {s: pd.DataFrame(v) for s, v in rows.items()})


T = T0 + np.arange(0.0, 8.0, 1 / 15)


def test_a_dot_both_sites_call_other_is_confirmed_as_an_aircraft():
    P = light_aircraft(T)
    dets, tracks = scene([("A", 3, T, P, {}), ("B", 7, T, P, {"seed": 1})])
    nd, nt, notes = confirm_across_sites(dets, tracks, SITES)
    for site, tid, partner in (("A", 3, "B:7"), ("B", 7, "A:3")):
        row = nt[site].set_index("track_id").loc[tid]
        assert row["class"] == "aircraft" and row["confirmed_by"] == partner
        assert row["confidence"] > 0.9
        assert (nd[site]["class"] == "aircraft").all()
    assert len(notes) == 2 and "speed 70 m/s" in notes[0] and "height 198 m" in notes[0]
    # the inputs are not changed in place
    assert (dets["A"]["class"] == "other").all()


def test_off_by_config_and_one_site_only():
    P = light_aircraft(T)
    dets, tracks = scene([("A", 3, T, P, {}), ("B", 7, T, P, {"seed": 1})])
    _, nt, notes = confirm_across_sites(dets, tracks, SITES, ConfirmConfig(enabled=False))
    assert not notes and (nt["A"]["class"] == "other").all()
    _, nt, notes = confirm_across_sites({"A": dets["A"]}, {"A": tracks["A"]}, SITES)
    assert not notes


@pytest.mark.parametrize("what", ["bird", "static", "low", "cnn_says_no", "not_the_same",
                                  "flitting", "faint"])
def test_what_is_not_confirmed(what):
    if what == "bird":     # seen by both, but 15 m/s and under a metre across
        P = np.array([200.0, 50.0, 60.0]) + (T - T0)[:, None] * np.array([12.0, 9.0, 0.0])
        parts = [("A", 3, T, P, {"size_deg": 0.6}), ("B", 7, T, P, {"seed": 1, "size_deg": 0.6})]
    elif what == "static":  # two rays to one point for seconds: a corner seen by both
        P = np.repeat([[200.0, 100.0, 40.0]], len(T), 0)
        parts = [("A", 3, T, P, {"size_deg": 0.3}), ("B", 7, T, P, {"seed": 1, "size_deg": 0.3})]
    elif what == "low":     # fast and large but a car on a road (height 0.5 m)
        P = np.array([-300.0, 200.0, 2.0]) + (T - T0)[:, None] * np.array([40.0, 0.0, 0.0])
        parts = [("A", 3, T, P, {"size_deg": 2.0}), ("B", 7, T, P, {"seed": 1, "size_deg": 2.0})]
    elif what == "cnn_says_no":
        P = light_aircraft(T)
        parts = [("A", 3, T, P, {"cnn": 0.3}), ("B", 7, T, P, {"seed": 1, "cnn": 0.3})]
    elif what == "flitting":  # rays that meet at aircraft speed, but B's track doubles
        # back (straightness 0.2: a bird flitting; A's is a treeline tail): no fast object
        P = light_aircraft(T)
        parts = [("A", 3, T, P, {"straightness": 0.57}),
                 ("B", 7, T, P, {"seed": 1, "straightness": 0.2})]
    elif what == "faint":   # what would be confirmed, but both tracks faint and extended
        P = light_aircraft(T)  # (a cloud's edge: identify.run.is_faint_extended)
        parts = [("A", 3, T, P, {}), ("B", 7, T, P, {"seed": 1})]
    else:                   # A sees a bird near itself, B the aircraft: rays do not meet
        P = light_aircraft(T)
        Q = np.array([30.0, 40.0, 50.0]) + (T - T0)[:, None] * np.array([-8.0, 6.0, 0.5])
        parts = [("A", 3, T, Q, {}), ("B", 7, T, P, {"seed": 1, "cls": "aircraft"})]
    dets, tracks = scene(parts)
    if what == "faint":
        for t in tracks.values():
            t["faint_extended"] = True
    _, nt, notes = confirm_across_sites(dets, tracks, SITES)
    assert not notes
    assert (nt["A"]["class"] == "other").all()


def test_a_third_site_rejects_an_object_only_in_the_partners_epipolar_plane():
    """A's candidate sees a second object on B's rays to the aircraft (half its range from
    B): A and B's rays meet there, at aircraft speed and height, but C's aircraft track of
    the same aircraft is not on A's rays."""
    P = light_aircraft(T)
    Y = SITES["B"] + 0.5 * (P - SITES["B"])
    base = [("B", 7, T, P, {"seed": 1, "cls": "aircraft"}),
            ("C", 9, T, P, {"seed": 2, "cls": "aircraft"})]
    dets, tracks = scene([("A", 3, T, Y, {})] + base)
    _, nt, notes = confirm_across_sites(dets, tracks, SITES)
    assert not notes and (nt["A"]["class"] == "other").all()
    # without the third site the same pair is (wrongly, unavoidably) confirmed
    two = {s: v for s, v in dets.items() if s != "C"}
    _, nt2, notes2 = confirm_across_sites(two, {s: tracks[s] for s in two}, SITES)
    assert len(notes2) == 1
    # and the real aircraft at A is confirmed with all three
    dets3, tracks3 = scene([("A", 3, T, P, {})] + base)
    _, nt3, notes3 = confirm_across_sites(dets3, tracks3, SITES)
    assert nt3["A"].set_index("track_id").loc[3, "class"] == "aircraft"



def test_a_third_site_a_degree_off_does_not_reject_the_aircraft():
    """C's camera is tilted 1.2 deg (not in its camera.toml: the fuse stage finds and refines
    it later). B's candidate and A's aircraft track are the aircraft; C's aircraft track
    meets A's rays, and B's at only ~74 % of the epochs (under ``min_consistent_fraction``):
    not a different object, so it does not veto."""
    from scipy.spatial.transform import Rotation

    P = light_aircraft(T)
    dets, tracks = scene([("A", 3, T, P, {"cls": "aircraft"}), ("B", 7, T, P, {"seed": 1}),
                          ("C", 9, T, P, {"seed": 2, "cls": "aircraft"})])
    axis = np.array([math.sin(math.radians(30.0)), math.cos(math.radians(30.0)), 0.0])
    R = Rotation.from_rotvec(math.radians(1.2) * axis).as_matrix()
    cols = ["ray_e", "ray_n", "ray_u"]
    dets["C"][cols] = dets["C"][cols].to_numpy() @ R.T
    _, nt, notes = confirm_across_sites(dets, tracks, SITES)
    row = nt["B"].set_index("track_id").loc[7]
    assert row["class"] == "aircraft" and row["confirmed_by"] == "A:3", notes


def test_confirm_config_from_toml_keys():
    cfg = IdentifyConfig.from_dict({"confirm": {"min_speed_mps": 25, "enabled": False}})
    assert cfg.confirm.min_speed_mps == 25.0 and cfg.confirm.enabled is False
    with pytest.raises(ConfigError, match="confirm.min_spead_mps"):
        IdentifyConfig.from_dict({"confirm": {"min_spead_mps": 25}})
    with pytest.raises(ConfigError, match="confirm.min_cnn_prob"):
        IdentifyConfig.from_dict({"confirm": {"min_cnn_prob": 1.5}})
    off = IdentifyConfig.from_dict({"confirm": {"weak_confidence": 0}})
    assert off.confirm.weak_confidence == 0
    with pytest.raises(ConfigError, match="confirm.weak_confidence"):
        IdentifyConfig.from_dict({"confirm": {"weak_confidence": 1.2}})
    with pytest.raises(ConfigError, match="confirm.enabled"):
        IdentifyConfig.from_dict({"confirm": {"enabled": 1}})


def test_a_hover_is_confirmed_above_roofs_and_trees():
    """A hovering helicopter (14 m at 60 m height, drifting): straightness near 0. Another
    site's aircraft track confirms it, and so does another site's "other" track (the hover
    route: 8 s at 60 m, 6 m across); the same pair at 25 m (a roof corner or a tree's top
    seen from both sites), for under ``hover_min_s``, or with the route off does not."""
    def hover_at(height_m, t=T):
        ph = 2 * np.pi * (t - T0) / 25.0
        return (np.array([150.0, 300.0, height_m])
                + 4.0 * np.stack([np.cos(ph), np.sin(ph), 0 * ph], -1))

    P = hover_at(60.0)
    hover = {"straightness": 0.05, "size_deg": 1.0}
    dets, tracks = scene([("A", 3, T, P, hover),
                          ("B", 7, T, P, {**hover, "seed": 1, "cls": "aircraft"})])
    _, nt, notes = confirm_across_sites(dets, tracks, SITES)
    assert nt["A"].set_index("track_id").loc[3, "class"] == "aircraft"
    assert "speed 1 m/s" in notes[0] and "size 6.0 m" in notes[0]   # 1 deg at 340 m
    dets, tracks = scene([("A", 3, T, P, hover), ("B", 7, T, P, {**hover, "seed": 1})])
    _, nt, notes = confirm_across_sites(dets, tracks, SITES)
    assert len(notes) == 2 and (nt["B"]["class"] == "aircraft").all()
    _, _, notes = confirm_across_sites(dets, tracks, SITES, ConfirmConfig(hover_min_s=0.0))
    assert not notes
    P = hover_at(25.0)
    dets, tracks = scene([("A", 3, T, P, hover), ("B", 7, T, P, {**hover, "seed": 1})])
    assert not confirm_across_sites(dets, tracks, SITES)[2]
    short = T[T < T0 + 4.0]
    P = hover_at(60.0, short)
    dets, tracks = scene([("A", 3, short, P, hover), ("B", 7, short, P, {**hover, "seed": 1})])
    assert not confirm_across_sites(dets, tracks, SITES)[2]


def test_nearly_parallel_rays_meeting_far_away_are_not_an_aircraft():
    """Two dots whose rays meet 20 km away "move" at 2000 m/s: not an aircraft."""
    P = np.array([-20000.0, 3000.0, 2500.0]) + (T - T0)[:, None] * np.array([0.0, 2000.0, 0.0])
    dets, tracks = scene([("A", 3, T, P, {"noise_deg": 0.001}),
                          ("B", 7, T, P, {"seed": 1, "noise_deg": 0.001})])
    cfg = ConfirmConfig(min_convergence_deg=0.5)
    _, _, notes = confirm_across_sites(dets, tracks, SITES, cfg)
    assert not notes
    _, _, notes = confirm_across_sites(dets, tracks, SITES,
                                       ConfirmConfig(min_convergence_deg=0.5,
                                                     max_speed_mps=5000.0))
    assert len(notes) == 2


def test_a_circling_aircraft_qualifies_by_speed_a_slow_big_pair_by_size_only_if_straight():
    """Two "other" tracks that do not go straight: a light aircraft circling at 70 m/s is
    confirmed (speed route); a slow large object (a tall tree's swaying crown seen from both
    sites, 1 m/s) is not (the size route needs straight tracks or an aircraft partner)."""
    tt = T0 + np.arange(0.0, 12.0, 1 / 15)
    ph = (tt - T0) * 70.0 / 250.0
    circle = np.stack([250 * np.cos(ph), 300 + 250 * np.sin(ph), 180 + 0 * ph], -1)
    bent = {"straightness": 0.6}
    dets, tracks = scene([("A", 3, tt, circle, bent), ("B", 7, tt, circle, {**bent, "seed": 1})])
    _, nt, notes = confirm_across_sites(dets, tracks, SITES)
    assert len(notes) == 2   # at 52 m/s: the straight-line fit's speed over the arc (chord)
    assert "speed 52 m/s" in notes[0]
    sway = np.array([200.0, 250.0, 35.0]) + 1.0 * np.stack(
        [np.sin(tt - T0), 0 * tt, 0 * tt], -1)
    big = {"straightness": 0.1, "size_deg": 3.0}
    dets, tracks = scene([("A", 3, tt, sway, big), ("B", 7, tt, sway, {**big, "seed": 1})])
    _, nt, notes = confirm_across_sites(dets, tracks, SITES)
    assert not notes
    # the same pair straight would qualify by its size (9 m at ~300 m)
    big["straightness"] = 0.95
    dets, tracks = scene([("A", 3, tt, sway, big), ("B", 7, tt, sway, {**big, "seed": 1})])
    _, _, notes = confirm_across_sites(dets, tracks, SITES)
    assert len(notes) == 2


def _weak(tracks, site, tid, conf):
    t = tracks[site]
    m = t["track_id"] == tid
    t.loc[m, "class"] = "aircraft"
    t.loc[m, "confidence"] = conf
    return tracks


def test_a_weak_aircraft_track_no_other_site_meets_becomes_other():
    """A bird near site A decided aircraft at 0.55: B's aircraft track is on the aircraft,
    not on A's rays, so nothing supports A's track; the same track decided at 0.7 stays."""
    P = light_aircraft(T)
    Q = np.array([30.0, 40.0, 50.0]) + (T - T0)[:, None] * np.array([-8.0, 6.0, 0.5])
    dets, tracks = scene([("A", 3, T, Q, {}), ("B", 7, T, P, {"seed": 1, "cls": "aircraft"})])
    tracks = _weak(tracks, "A", 3, 0.55)
    out, notes = unsupported_tracks(dets, tracks, SITES)
    assert out == {"A": [3]}
    assert len(notes) == 1 and "site A track 3: other" in notes[0] and "0.55" in notes[0]
    assert not unsupported_tracks(dets, _weak(tracks, "A", 3, 0.7), SITES)[0]
    off = ConfirmConfig(weak_confidence=0.0)
    assert not unsupported_tracks(dets, _weak(tracks, "A", 3, 0.55), SITES, off)[0]
    # one site: no other site to support or not
    assert not unsupported_tracks({"A": dets["A"]}, {"A": tracks["A"]}, SITES)[0]


def test_a_weak_aircraft_track_another_site_meets_stays():
    """The light aircraft decided at 0.52 at A: B's track of it (aircraft, or an "other"
    candidate) meets A's rays at an aircraft's height and speed."""
    P = light_aircraft(T)
    for cls_b in ("aircraft", "other"):
        dets, tracks = scene([("A", 3, T, P, {}), ("B", 7, T, P, {"seed": 1, "cls": cls_b})])
        tracks = _weak(tracks, "A", 3, 0.52)
        assert unsupported_tracks(dets, tracks, SITES) == ({}, [])


def test_a_weak_track_too_short_to_test_has_no_support():
    P = light_aircraft(T)
    short = T[:20]   # 1.3 s, under min_detections and min_overlap_s
    dets, tracks = scene([("A", 3, short, P[:20], {}),
                          ("B", 7, T, P, {"seed": 1, "cls": "aircraft"})])
    tracks = _weak(tracks, "A", 3, 0.58)
    assert unsupported_tracks(dets, tracks, SITES)[0] == {"A": [3]}
