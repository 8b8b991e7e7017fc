"""Lens centre versus tilt: the analytic separability, the fit's separability report and
warning, the issue's case (heading 2 deg, tilt 1.5 deg, centre 4 px off) recovered from one
ADS-B pass and from one day of sun with the lens-circle centre as a prior, and ADS-B track
smoothing."""

import math

import numpy as np
import pytest

from skyfix.calibrate.orientation import (ObservationSet, adsb_observations, fit_orientation,
                                          smooth_track, sun_observations)
from skyfix.calibrate.synthetic import install_error_camera, straight_pass, sun_track
from skyfix.camera import Camera, Equidistant
from skyfix.errors import GeometryError
from skyfix.frames import Geodetic

SITE = Geodetic(35.4546, 139.4500, 60.0)
DAY0 = 1653004800.0 - 9 * 3600             # 2022-05-20 00:00 JST
F_PX_PER_DEG = 4.807
NOMINAL = Camera(Equidistant(F_PX_PER_DEG, 479.5, 479.5), 960, 960, heading_deg=0.0)
TRUE = install_error_camera(NOMINAL, heading_deg=2.0, tilt_deg=1.5, tilt_azimuth_deg=200.0,
                            center_dx_px=4.0)


def _errors(fit, true=TRUE):
    a = math.radians(true.tilt_azimuth_deg)
    dh = (fit.params["heading_deg"] - true.heading_deg + 180) % 360 - 180
    return dh, math.hypot(fit.params["tilt_e_deg"] - true.tilt_deg * math.sin(a),
                          fit.params["tilt_n_deg"] - true.tilt_deg * math.cos(a))


def _dirs(theta_deg, phi_deg):
    th, ph = np.radians(theta_deg), np.radians(phi_deg)
    return np.stack([np.sin(th) * np.sin(ph), np.sin(th) * np.cos(ph), np.cos(th)], -1)


@pytest.mark.parametrize("theta_deg", [10.0, 45.0, 80.0])
def test_centre_shift_and_tilt_differ_as_the_equidistant_formula_says(theta_deg):
    # a centre shift d (px) along u and the tilt that matches it on the axis (d / f) move a
    # point at zenith angle theta alike radially; across (phi = 90 deg from the shift) they
    # differ by d (1 - theta cot theta): nothing near the zenith, most of d near the horizon
    d = 2.0
    base = Camera(Equidistant(F_PX_PER_DEG, 479.5, 479.5), 960, 960)
    shifted = base.with_lens(base.lens.with_center(479.5 + d, 479.5))
    x = _dirs(np.full(4, theta_deg), np.array([0.0, 90.0, 180.0, 270.0]))
    u0, v0 = base.enu_to_pixel(x)
    us, vs = shifted.enu_to_pixel(x)
    best = None
    for az in range(0, 360, 90):   # the tilt direction that matches the shift on the axis
        tilted = Camera(base.lens, 960, 960, tilt_deg=d / F_PX_PER_DEG, tilt_azimuth_deg=az)
        ua, va = tilted.enu_to_pixel(_dirs(np.array([0.0]), np.array([0.0])))
        miss = math.hypot(ua[0] - 479.5 - d, va[0] - 479.5)
        if best is None or miss < best[0]:
            best = (miss, tilted)
    assert best[0] < 0.01
    ut, vt = best[1].enu_to_pixel(x)
    diff = np.hypot(ut - us, vt - vs)
    th = math.radians(theta_deg)
    expected = d * (1 - th / math.tan(th))
    # the two points across the shift differ by the formula, the two along it (nearly) not
    assert np.sort(diff)[-2:] == pytest.approx([expected, expected], abs=0.05 * d)
    assert np.all(np.sort(diff)[:2] < 0.05 * d)
    assert np.allclose(np.hypot(us - u0, vs - v0), d)   # the shift moves every point by d


def _fixed_obs(camera, theta_deg, phi_deg, sigma_px=0.3, seed=0):
    rng = np.random.default_rng(seed)
    d = _dirs(theta_deg, phi_deg)
    u, v = camera.enu_to_pixel(d)
    return ObservationSet("landmark", u + rng.normal(0, sigma_px, u.size),
                          v + rng.normal(0, sigma_px, u.size), lambda off: d, 1e-6, sigma_px)


def test_points_near_zenith_cannot_separate_centre_and_tilt_and_the_fit_says_so():
    rng = np.random.default_rng(1)
    obs = _fixed_obs(TRUE, rng.uniform(0, 25, 60), rng.uniform(0, 360, 60))
    fit = fit_orientation(NOMINAL, [obs], fit_center=True)
    sep = fit.extra["separability"]
    assert sep["canonical_correlation"] > 0.95
    assert sep["tilt_sigma_data_only_deg"] > 0.1
    assert fit.warnings and "cannot separate" in fit.warnings[0]
    # with the lens circle's centre as a prior the tilt is pinned by it, and the warning
    # says the tilt rests on the prior
    fit2 = fit_orientation(NOMINAL, [obs], center_prior=(483.5, 479.5, 0.1))
    assert _errors(fit2)[1] < 0.05
    assert "rests on the centre prior" in fit2.warnings[0]


def test_low_elevation_ring_separates_centre_and_tilt_with_the_centre_free():
    phi = np.arange(0.0, 360.0, 15.0)
    obs = _fixed_obs(TRUE, np.r_[np.full(phi.size, 85.0), np.full(phi.size, 75.0)],
                     np.r_[phi, phi + 7.5], sigma_px=0.1)
    fit = fit_orientation(NOMINAL, [obs], fit_center=True)
    sep = fit.extra["separability"]
    # on a ring at theta the two displacement fields correlate as
    # (1 + theta cot theta) / 2 / sqrt((1 + (theta cot theta)^2) / 2): 0.79 at 85, 0.90 at 75
    assert sep["canonical_correlation"] < 0.9
    assert sep["tilt_sigma_data_only_deg"] < 0.01
    assert not fit.warnings
    dh, dt = _errors(fit)
    # centre 4 px off and tilt 1.5 deg recovered together with the centre free
    assert abs(dh) < 0.02 and dt < 0.03 and dt < 4 * fit.sigmas["tilt_deg"]
    assert fit.params["cx_px"] == pytest.approx(483.5, abs=0.15)
    assert fit.params["cy_px"] == pytest.approx(479.5, abs=0.15)
    # the reported correlations are correlations
    assert all(-1 <= c <= 1 for c in fit.extra["correlation_center_tilt"].values())


def _adsb_pass(seed, camera=TRUE):
    rng = np.random.default_rng(seed)
    position, adsb = straight_pass(SITE, adsb_noise_m=3.0, seed=seed)
    t = np.arange(3.0, 67.0, 1 / 15)
    p = position(t)
    vis = camera.in_view(p)
    u, v = camera.enu_to_pixel(p[vis])
    return rng, adsb_observations(t[vis] + 0.4, u + rng.normal(0, .5, u.size),
                                  v + rng.normal(0, .5, u.size), adsb["t_s"], adsb["lat_deg"],
                                  adsb["lon_deg"], adsb["alt_m"], SITE, sigma_px=0.5)


def test_issue_case_from_one_adsb_pass_with_lens_circle_prior():
    # start from the camera as written (centre 4 px off, heading 0, level); the lens circle
    # measures the true centre to 0.04 px (simulator frames), the fit is told 0.2 px
    for seed in range(3):
        rng, obs = _adsb_pass(seed)
        prior = (483.5 + rng.normal(0, 0.04), 479.5 + rng.normal(0, 0.04), 0.2)
        fit = fit_orientation(NOMINAL, [obs], center_prior=prior)
        dh, dt = _errors(fit)
        assert abs(dh) < 0.05 and dt < 0.05, (seed, dh, dt)
        assert fit.params["offset_s"] == pytest.approx(0.4, abs=0.05)
        # one straight pass: the data alone do not separate centre and tilt
        assert fit.extra["separability"]["canonical_correlation"] > 0.95
        assert fit.warnings
    # without the prior the same pass leaves the tilt far off, and its sigma says so
    fit = fit_orientation(NOMINAL, [obs], fit_center=True)
    dh, dt = _errors(fit)
    assert dt > 0.05
    assert fit.sigmas["tilt_deg"] > dt / 4


def test_issue_case_from_one_day_of_sun_with_lens_circle_prior():
    t, d = sun_track(SITE, DAY0, step_s=120)
    u0, v0 = TRUE.enu_to_pixel(d)
    for seed in range(2):
        rng = np.random.default_rng(100 + seed)
        obs = sun_observations(t, u0 + rng.normal(0, .3, u0.size),
                               v0 + rng.normal(0, .3, u0.size), SITE, sigma_px=0.3)
        prior = (483.5 + rng.normal(0, 0.04), 479.5 + rng.normal(0, 0.04), 0.2)
        fit = fit_orientation(NOMINAL, [obs], center_prior=prior)
        dh, dt = _errors(fit)
        assert abs(dh) < 0.05 and dt < 0.05, (seed, dh, dt)
        # the sun's track (south, high at noon) leaves the east-west centre tied to the tilt
        assert abs(fit.extra["correlation_center_tilt"]["cx_px:tilt_e_deg"]) > 0.3


def test_center_prior_is_validated():
    _, obs = _adsb_pass(0)
    with pytest.raises(GeometryError):
        fit_orientation(NOMINAL, [obs], center_prior=(480.0, 480.0, 0.0))
    with pytest.raises(GeometryError):
        fit_orientation(NOMINAL, [obs], center_prior=(480.0, 480.0))


def test_smooth_track_straight_pass_is_averaged_over_its_length():
    rng = np.random.default_rng(4)
    t = np.arange(0.0, 70.0, 1.0)
    truth = np.c_[400 + 12 * t, -2500 + 69 * t, 450 - 3 * t]
    noisy = truth + rng.normal(0, 3.0, truth.shape)
    sm, how = smooth_track(t, noisy)
    assert how == "polynomial degree 1"
    err = np.sqrt(np.mean((sm - truth) ** 2))
    assert err < 3.0 / 3      # ~ 3 m * sqrt(2 / 70) = 0.5 m for a fitted line


def test_smooth_track_turn_is_not_forced_onto_a_polynomial():
    rng = np.random.default_rng(5)
    t = np.arange(0.0, 120.0, 1.0)
    w = 2 * math.pi / 120.0          # a full 360-degree turn of 1.1 km radius
    truth = np.c_[1100 * np.sin(w * t), 1100 * np.cos(w * t), 500 + 0 * t]
    sm, how = smooth_track(t, truth + rng.normal(0, 3.0, truth.shape))
    assert how == "smoothing spline"
    assert np.sqrt(np.mean((sm - truth) ** 2)) < 3.0


def test_smooth_track_altitude_in_25_ft_steps_of_a_slow_climb():
    # a slow climb reported in 25-ft steps is a staircase that second differences see as
    # nearly noise-free; the step's own scatter (step^2 / 12) as the floor lets the fitted
    # line through instead of a spline that keeps the stairs
    rng = np.random.default_rng(6)
    t = np.arange(0.0, 70.0, 1.0)
    truth = np.c_[400 + 12 * t, -2500 + 69 * t, 450 + 0.3 * t]
    rep = truth + np.c_[rng.normal(0, 3.0, (t.size, 2)), np.zeros(t.size)]
    rep[:, 2] = np.round(rep[:, 2] / 7.62) * 7.62
    sm, how = smooth_track(t, rep, noise_floor_m2=(0.0, 0.0, 7.62 ** 2 / 12))
    assert how.startswith("polynomial")
    assert np.sqrt(np.mean((sm[:, 2] - truth[:, 2]) ** 2)) < 1.0
    sm2, how2 = smooth_track(t, rep)
    assert how2 == "smoothing spline"
    assert np.sqrt(np.mean((sm2[:, 2] - truth[:, 2]) ** 2)) > 1.5
