"""Fusion robust to blobs that are not (only) the aircraft: the extent-consistency term and
the clock fit without runs of misclosed rays (skyfix.fuse.core)."""

from __future__ import annotations

import numpy as np
import pytest

from skyfix.errors import ConfigError
from skyfix.fuse import FuseConfig, RayTrack, fuse_tracks, tracks_from_table
from skyfix.fuse.core import extent_consistency
from skyfix.fuse.synthetic import T0_UNIX_S, SceneSpec, make_scene

# the atsugi-like geometry of test_fuse: two sites, a 70 m/s approach overhead at t = 14 s
from test_fuse import APPROACH, ATSUGI_SITES, truth_at

OFFSETS = {"A": 0.020, "B": -0.020}
O_A, O_B = (np.asarray(ATSUGI_SITES[n], float) for n in "AB")


def _scene(seed, w0, w1, offset, grow):
    """Synthetic identify tables; in true time (w0, w1) site B's blob grows ``grow`` times
    and its centroid points at the aircraft moved by ``offset(X)`` (ENU, m)."""
    spec = SceneSpec(ATSUGI_SITES, [APPROACH], duration_s=24, sigma_px=0.5,
                     false_tracks_per_site=0, clock_offsets_s=OFFSETS)
    tables, truth, cams = make_scene(spec, seed=seed)
    b = tables["B"].copy()
    tt = b.t_unix_s.to_numpy() - T0_UNIX_S - OFFSETS["B"]
    m = (tt > w0) & (tt < w1)
    X = APPROACH.position(tt[m])
    u, v = cams["B"].enu_to_pixel(X + offset(X) - O_B)
    ray = cams["B"].pixel_to_ray_enu(u, v)
    b.loc[m, "u_px"], b.loc[m, "v_px"] = u, v
    b.loc[m, "ray_e"], b.loc[m, "ray_n"], b.loc[m, "ray_u"] = ray[:, 0], ray[:, 1], ray[:, 2]
    for c in ("bbox_w_px", "bbox_h_px"):
        b.loc[m, c] = np.ceil(b.loc[m, c].to_numpy(float) * grow).astype(np.int32)
    tables["B"] = b
    return spec, tables, truth, cams


def _fuse(spec, tables, cams, **kw):
    cfg = FuseConfig(sigma_size_fraction=0.0, clock_aspect_fraction=0.0, **kw)
    tracks = []
    for s, df in tables.items():
        tracks += tracks_from_table(df, s, cams[s], cfg)
    names = list(spec.sites_enu)
    return fuse_tracks(tracks, names, np.array([spec.sites_enu[n] for n in names], float), cfg)


def _along_a(X):
    """Moved along site A's line of sight: A's ray still passes through the moved point, so
    B's ray meets A's there and the misclosure test cannot see the error."""
    return 20.0 * (X - O_A) / np.linalg.norm(X - O_A, axis=-1, keepdims=True)


def _across(X):
    """Moved 3 m across the plane of the two sites and the aircraft: a large misclosure."""
    n = np.cross(X - O_A, O_B - O_A)
    return 3.0 * n / np.linalg.norm(n, axis=-1, keepdims=True)


def test_extent_consistency_flags_only_the_blob_larger_than_the_other_site_implies():
    t = np.arange(0.0, 6.0, 1 / 30)
    X = np.column_stack([-300 + 70 * t, 50 + 0 * t, 100 + 0 * t])      # a 30 m object

    def track(name, o, ext_scale):
        d = X - o
        r = np.linalg.norm(d, axis=1)
        px = np.full(len(t), 1 / 275.0)
        return RayTrack(name, 0, T0_UNIX_S + t, d / r[:, None], 5e-4, 0.0,
                        30.0 / r * ext_scale, px)

    o = np.array([[0.0, 0, 0], [60.0, 0, 0]])
    scale = np.ones(len(t))
    scale[(t > 2) & (t < 3)] = 2.0          # merged with clutter: twice the size
    scale[(t > 4) & (t < 4.5)] = 4.0        # mostly something else
    members = {"A": track("A", o[0], 1.0), "B": track("B", o[1], scale)}
    cfg = FuseConfig()
    out = extent_consistency(members, ["A", "B"], o, cfg)
    assert out["A"] is members["A"]                      # A's blobs are consistent
    b = out["B"]
    tb = b.t_s - T0_UNIX_S
    se = b.sigma_extent_rad
    grown = (tb > 2) & (tb < 3)
    assert np.all(se[~grown] == 0)
    # 0.5 x (2 - 1.5) x the true extent, less the 2 px tolerance
    r = np.linalg.norm(X[(t > 2) & (t < 3)] - o[1], axis=1)
    want = 0.5 * (0.5 * 30.0 / r - 2 / 275.0)
    assert np.allclose(se[grown], want, rtol=0.02)
    assert np.allclose(b.sigma_rad[grown], np.hypot(5e-4, want), rtol=0.02)
    # the 4x blobs are dropped, nothing else
    assert not np.any((tb > 4.01) & (tb < 4.49))
    assert len(b) == len(t) - np.sum((t > 4) & (t < 4.5))
    # off: returned as it is
    assert extent_consistency(members, ["A", "B"], o,
                              FuseConfig(extent_excess_fraction=0.0)) is members


def test_oversized_blob_with_its_centroid_off_in_the_plane_of_the_rays_is_down_weighted():
    # 2 s of site B's blob twice its size, its centroid 5-6 px off (a fifth of the true
    # extent) such that the rays still meet, 20 m from the aircraft
    spec, tables, truth, cams = _scene(0, 16.0, 18.0, _along_a, 2.0)
    errs = {}
    for frac in (0.0, 0.5):
        # a smoother of one process noise, not robust: the windowed, robust default
        # follows the wrong points less (2.3 m without the extent term, 2026-12-12)
        res = _fuse(spec, tables, cams, extent_excess_fraction=frac,
                    process_noise_window_s=0.0, smoother_robust=False)
        ft = res.tracks[0]
        e = np.linalg.norm(ft.p_enu - truth_at(truth, 0, ft.t_s - OFFSETS["A"]), axis=1)
        tw = ft.t_s - T0_UNIX_S - OFFSETS["A"]
        errs[frac] = e[(tw > 16) & (tw < 18)].max()
    assert errs[0.0] > 10.0          # the smoother follows the consistent, wrong points
    assert errs[0.5] < 1.0


def test_clock_fit_without_a_run_of_misclosed_rays():
    # 2 s of the close pass in which site B's blob points 3 m across the plane of the rays
    spec, tables, truth, cams = _scene(0, 15.0, 17.0, _across, 1.0)
    err = {}
    for refit in (False, True):
        res = _fuse(spec, tables, cams, clock_refit_without_outliers=refit)
        off = res.offsets.set_index("site")
        err[refit] = off.loc["B", "offset_s"] - (OFFSETS["B"] - OFFSETS["A"])
        sig = off.loc["B", "sigma_s"]
    assert abs(err[False]) > 3e-3    # the misclosed run bends the clock
    assert abs(err[True]) < 1.5e-3 and abs(err[True]) < 3 * sig


def test_extent_settings_are_checked():
    with pytest.raises(ConfigError, match="extent_ratio_tolerance"):
        FuseConfig.from_dict({"extent_ratio_tolerance": 0.8, "extent_reject_ratio": 0})
    with pytest.raises(ConfigError, match="extent_reject_ratio"):
        FuseConfig.from_dict({"extent_reject_ratio": 1.2})
    assert FuseConfig.from_dict({"extent_reject_ratio": 0}).extent_reject_ratio == 0


def test_pixel_noise_sees_centroid_error_that_sticks_for_frames():
    """Second differences miss an error that holds for 3 frames; the low-frequency estimate
    (deviations from a local quadratic) finds it, and stays unbiased on white noise."""
    from skyfix.fuse.tracks import pixel_noise_px

    rng = np.random.default_rng(7)
    n, sigma = 900, 0.3
    t = np.arange(n) / 30.0
    u0, v0 = 200 + 4 * t - 0.05 * t ** 2, 300 - 2 * t
    held = lambda: np.repeat(rng.normal(0, sigma, n // 3), 3)  # noqa: E731
    hu, hv = u0 + held(), v0 + held()
    wu, wv = u0 + rng.normal(0, sigma, n), v0 + rng.normal(0, sigma, n)
    only_2nd = np.median(pixel_noise_px(t, hu, hv, 31, 0.01, 1.0, 0))
    both = np.median(pixel_noise_px(t, hu, hv, 31, 0.01, 1.0, 15))
    assert only_2nd < 0.6 * sigma           # the old estimate: far too small
    # five independent errors in 15 samples: still somewhat low, but much nearer
    assert both > 1.3 * only_2nd and 0.68 * sigma < both < 1.2 * sigma
    white = np.median(pixel_noise_px(t, wu, wv, 31, 0.01, 1.0, 15))
    assert 0.85 * sigma < white < 1.2 * sigma
    with pytest.raises(ConfigError, match="noise_lowfreq_window"):
        FuseConfig.from_dict({"noise_lowfreq_window": 4})
    assert FuseConfig.from_dict({"noise_lowfreq_window": 0}).noise_lowfreq_window == 0


def test_group_lag_fit_resists_a_short_run_of_rays_biased_along_track():
    """Half a second of site B's rays just past overhead moved 4 m along the track (a blob
    missing a wing on the close pass): over the run that is a time shift, and those epochs
    carry most of the lag's information. The block-robust fit keeps the group's shift near
    the truth and the 3D error near the unbiased case; the plain fit is bent by it."""
    v = np.asarray(APPROACH.v_enu, float)
    along = lambda X: 4.0 * v / np.linalg.norm(v) + 0.0 * X  # noqa: E731
    true_b = OFFSETS["B"] - OFFSETS["A"]
    out = {}
    for biased in (False, True):
        shift = along if biased else (lambda X: 0.0 * X)
        spec, tables, truth, cams = _scene(0, 14.5, 15.0, shift, 1.0)
        for robust in (False, True):
            # the 3D check is of the lag fit: with the smoother of one process noise per
            # track it was set on (the windowed default smooths the clean case to 0.04 m,
            # 5 x less, while the biased one stays 0.12-0.14 m, 2026-12-12)
            cfg = FuseConfig(lag_block_robust=robust, process_noise_window_s=0.0,
                             smoother_robust=False, clock_aspect_fraction=0.02,
                             process_noise_grid=(0.003, 0.03, 0.3, 3.0, 30.0))
            tracks = []
            for s, df in tables.items():
                tracks += tracks_from_table(df, s, cams[s], cfg)
            names = list(spec.sites_enu)
            res = fuse_tracks(tracks, names, np.array([spec.sites_enu[n] for n in names]), cfg)
            a = res.association
            lag_err = float(a.loc[a.site == "B", "offset_s"].iloc[0]) - true_b
            ft = res.tracks[0]
            e = np.linalg.norm(ft.p_enu - truth_at(truth, 0, ft.t_s - OFFSETS["A"]), axis=-1)
            out[biased, robust] = (lag_err, float(np.sqrt(np.mean(e ** 2))))
    clean = out[False, True][1]
    assert abs(out[False, True][0]) < 1e-3       # unbiased: the robust fit changes nothing
    assert abs(out[False, True][1] - out[False, False][1]) < 0.02
    assert abs(out[True, False][0]) > 7e-3 and out[True, False][1] > 2.0 * clean   # bent
    assert abs(out[True, True][0]) < 5e-3 and out[True, True][1] < 1.25 * clean
