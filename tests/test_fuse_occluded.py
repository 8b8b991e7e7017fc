"""Fusion does not follow blobs that detect flags as partly hidden (``occluded_frac``):
their centroid is off along the hidden side, in a way no per-epoch test can see."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from skyfix.errors import ConfigError
from skyfix.fuse import FuseConfig
from skyfix.fuse.synthetic import T0_UNIX_S
from skyfix.fuse.tracks import _occluded

from test_fuse import truth_at
from test_fuse_robust import OFFSETS, _along_a, _fuse, _scene


def _hidden_scene(flag=0.4):
    """Site B's centroid 20 m along site A's line of sight (the rays still meet) for true
    times 16-18 s, those rows flagged ``occluded_frac = flag``; the rest 0.02."""
    spec, tables, truth, cams = _scene(0, 16.0, 18.0, _along_a, 1.0)
    for s, df in tables.items():
        occ = np.full(len(df), 0.02)
        if s == "B":
            tt = df.t_unix_s.to_numpy() - T0_UNIX_S - OFFSETS["B"]
            occ[(tt > 16.0) & (tt < 18.0)] = flag
        tables[s] = df.assign(occluded_frac=occ)
    return spec, tables, truth, cams


def _window_error(res, truth, w0=16.0, w1=18.0):
    ft = res.tracks[0]
    e = np.linalg.norm(ft.p_enu - truth_at(truth, 0, ft.t_s - OFFSETS["A"]), axis=1)
    tw = ft.t_s - T0_UNIX_S - OFFSETS["A"]
    inside = (tw > w0) & (tw < w1)
    return e[inside], e[~inside], inside


@pytest.mark.parametrize("sigma_fraction", [1.0, 0.0])
def test_flagged_rays_with_a_biased_centroid_do_not_bias_the_result(sigma_fraction):
    spec, tables, truth, cams = _hidden_scene()
    # followed without the flag by a smoother of one process noise, not robust (the default
    # robust, windowed one follows them less: 2.3 m, 2026-12-12)
    off, _, _ = _window_error(_fuse(spec, tables, cams, occluded_frac_max=1.0,
                                    process_noise_window_s=0.0, smoother_robust=False), truth)
    assert off.max() > 10.0  # followed: the biased rays meet A's
    res = _fuse(spec, tables, cams, occluded_sigma_fraction=sigma_fraction)
    inside, outside, mask = _window_error(res, truth)
    if sigma_fraction > 0:
        # kept, down-weighted: the epochs are located from the rest of the track
        assert mask.sum() > 50 and inside.max() < 2.0, inside.max()
    else:
        assert mask.sum() == 0 or inside.max() < 2.0  # dropped
    assert np.sqrt(np.mean(outside ** 2)) < 1.0


def test_tables_without_the_column_or_below_the_limit_are_used_as_before():
    spec, tables, truth, cams = _hidden_scene(flag=0.05)
    a = _fuse(spec, tables, cams)
    b = _fuse(spec, {s: df.drop(columns="occluded_frac") for s, df in tables.items()}, cams)
    c = _fuse(spec, tables, cams, occluded_frac_max=1.0)
    assert np.array_equal(a.tracks[0].p_enu, b.tracks[0].p_enu)
    assert np.array_equal(a.tracks[0].p_enu, c.tracks[0].p_enu)


def test_isolated_flags_are_not_a_hidden_run():
    t = T0_UNIX_S + np.arange(90) / 30.0
    occ = np.zeros(90)
    occ[[10, 40]] = 0.5                 # single faint-edge blobs of a free pass
    occ[60:75] = 0.5                    # going behind a tree, 0.5 s
    occ[[64, 70]] = 0.0                 # ... two of its blobs escape the test
    d = pd.DataFrame({"track_id": 1, "t_unix_s": t, "occluded_frac": occ})
    got = _occluded(d, 0.1, 0.2)
    assert not got[:55].any()
    assert got[60:75].all()
    # runs are per track: another track's flags do not count
    d2 = pd.concat([d, d.assign(track_id=2, occluded_frac=0.0)], ignore_index=True)
    assert not _occluded(d2, 0.1, 0.2)[90:].any()
    # hold 0: each ray alone
    assert np.array_equal(_occluded(d, 0.1, 0.0), occ > 0.1)


def test_occluded_settings_are_checked():
    with pytest.raises(ConfigError, match="occluded_frac_max"):
        FuseConfig.from_dict({"occluded_frac_max": 1.5})
    with pytest.raises(ConfigError, match="occluded_hold_s"):
        FuseConfig.from_dict({"occluded_hold_s": -1.0})
    cfg = FuseConfig.from_dict({"occluded_frac_max": 0.2, "occluded_sigma_fraction": 0.0})
    assert cfg.occluded_frac_max == 0.2 and cfg.occluded_sigma_fraction == 0.0


def _hover_tracks(seed=0):
    """A 14 m helicopter hovering at 60 m, drifting on a 4 m circle (1 m/s), seen by two
    sites for 20 s, every blob flagged ``occluded_frac`` 0.6 as detect's occlusion test
    flags a hover (its unchanged rotor disk reads as structure)."""
    from skyfix.camera import Camera, Equidistant
    from skyfix.fuse.tracks import tracks_from_table

    rng = np.random.default_rng(seed)
    cam = Camera(Equidistant(4.807, 479.5, 479.5))
    sites = {"A": np.array([0.0, 0.0, 1.5]), "B": np.array([160.0, 80.0, 1.5])}
    t = T0_UNIX_S + np.arange(0.0, 20.0, 1 / 30)
    ph = 2 * np.pi * (t - t[0]) / 25.0
    P = np.array([150.0, 300.0, 60.0]) + 4.0 * np.stack([np.cos(ph), np.sin(ph), 0 * ph], -1)
    tracks = []
    for name, pos in sites.items():
        u, v = cam.enu_to_pixel(P - pos)
        u, v = u + rng.normal(0, 0.3, u.size), v + rng.normal(0, 0.3, v.size)
        d = cam.pixel_to_ray_enu(u, v)
        box = 14.0 / np.linalg.norm(P - pos, axis=-1) * np.degrees(1) * 4.807
        df = pd.DataFrame({"t_unix_s": t, "u_px": u, "v_px": v, "ray_e": d[:, 0],
                           "ray_n": d[:, 1], "ray_u": d[:, 2], "track_id": 1,
                           "class": "aircraft", "confidence": 0.9,
                           "bbox_w_px": box.astype(int), "bbox_h_px": box.astype(int),
                           "area_px": 0.3 * box ** 2, "occluded_frac": 0.6})
        tracks += tracks_from_table(df, name, cam, FuseConfig())
    return tracks, sites, t, P


def test_a_hover_flagged_as_occluded_is_located_from_its_rays(monkeypatch):
    """The first pass finds the group slow (a hover): its rays lose the occlusion sigma,
    which says nothing about a hidden part there, and the drift is followed."""
    import skyfix.fuse.core as core
    from skyfix.fuse import fuse_tracks

    tracks, sites, t, P = _hover_tracks()
    names = list(sites)
    O = np.array([sites[n] for n in names])

    def rms(res):
        ft = res.tracks[0]
        Q = np.stack([np.interp(ft.t_s, t, P[:, c]) for c in range(3)], -1)
        return float(np.sqrt(np.mean(np.sum((ft.p_enu - Q) ** 2, -1)))), ft

    cfg = FuseConfig(estimate_clock_offsets=False)
    err, ft = rms(fuse_tracks(tracks, names, O, cfg))
    monkeypatch.setattr(core, "HOVER_SPEED_MPS", 0.0)
    err_off, ft_off = rms(fuse_tracks(tracks, names, O, cfg))
    assert err < 0.5, err
    assert err_off > 2 * err
    # and its sigma_m comes down from the whole rotor's extent to what the rays say
    assert np.median(np.sqrt(np.trace(ft.cov_p, axis1=1, axis2=2))) < 1.0
