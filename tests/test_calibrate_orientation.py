"""Orientation from known directions: installation errors of the issue (heading 2 deg off,
tilt 1.5 deg, centre 4 px off) recovered from an ADS-B pass, a day's sun track, stars and
landmarks."""

import math

import numpy as np
import pytest

from skyfix.calibrate.orientation import (ObservationSet, _R_from, adsb_observations,
                                          detect_point_sources, find_sun_px, fit_orientation,
                                          gate_observations, landmark_observations,
                                          match_stars, sun_direction_enu, sun_observations)
from skyfix.calibrate.synthetic import install_error_camera, star_field, straight_pass, sun_track
from skyfix.camera import Camera, Equidistant, KannalaBrandt, R_enu_cam_from
from skyfix.errors import SkyfixError
from skyfix.frames import Geodetic, enu_to_geodetic

SITE = Geodetic(35.4546, 139.4500, 60.0)   # near Atsugi, the paper's case study
DAY0 = 1653004800.0 - 9 * 3600             # 2022-05-20 00:00 JST
NOMINAL = Camera(Equidistant(4.807, 479.5, 479.5), 960, 960, heading_deg=0.0)
TRUE = install_error_camera(NOMINAL, heading_deg=2.0, tilt_deg=1.5, tilt_azimuth_deg=200.0,
                            center_dx_px=4.0)
TOL_DEG = 0.05


def _errors(fit, true=TRUE):
    """Heading error and tilt error (the tilt vectors' difference), degrees."""
    a = math.radians(true.tilt_azimuth_deg)
    te, tn = true.tilt_deg * math.sin(a), true.tilt_deg * math.cos(a)
    dh = (fit.params["heading_deg"] - true.heading_deg + 180) % 360 - 180
    return dh, math.hypot(fit.params["tilt_e_deg"] - te, fit.params["tilt_n_deg"] - tn)


def _lens_circle_centre(rng, sigma=0.1):
    """The centre as `calibrate center` measures it: true centre + its error (a rim fit on
    ~360 points with 0.5-1 px scatter pins the centre to ~0.1 px). Tilt error follows the
    centre error at 1 / 4.807 deg per px."""
    return (TRUE.lens.cx_px + rng.normal(0, sigma), TRUE.lens.cy_px + rng.normal(0, sigma))


def test_tilt_parameterization_matches_camera_convention():
    for h, t, a in ((10.0, 1.5, 200.0), (350.0, 3.0, 45.0), (0.0, 0.0, 0.0)):
        R = _R_from(h, t * math.sin(math.radians(a)), t * math.cos(math.radians(a)))
        np.testing.assert_allclose(R, R_enu_cam_from(h, t, a), atol=1e-12)


def test_sun_ephemeris_against_noon_geometry():
    # local apparent noon: the sun due south, elevation 90 - lat + declination (about +20
    # deg on 20 May): checks ephem use, time epoch and the ENU convention
    t = DAY0 + np.arange(0, 86400, 60.0)
    d = sun_direction_enu(t, SITE, refraction=False)
    i = int(np.argmax(d[:, 2]))
    az = math.degrees(math.atan2(d[i, 0], d[i, 1])) % 360
    el = math.degrees(math.asin(d[i, 2]))
    assert az == pytest.approx(180.0, abs=1.0)
    assert el == pytest.approx(90 - SITE.lat_deg + 20.1, abs=0.3)
    # apparent noon: 12:00 JST - 4 min/deg * (139.45 - 135) - equation of time (+3.6 min on
    # 20 May) = 11:38.6
    assert (t[i] - DAY0) / 3600 == pytest.approx(11.644, abs=0.02)


def test_adsb_pass_recovers_heading_tilt_and_clock_offset():
    rng = np.random.default_rng(11)
    position, adsb = straight_pass(SITE, seed=11)
    t0 = 1653030000.0
    offset = 0.4                                   # site stamp = true + 0.4 s
    t_true = np.arange(3.0, 67.0, 1 / 15)          # 15 fps detections
    p = position(t_true)
    vis = TRUE.in_view(p)
    u, v = TRUE.enu_to_pixel(p[vis])
    u = u + rng.normal(0, 0.5, u.size)
    v = v + rng.normal(0, 0.5, v.size)
    # ADS-B errors as simulated: 3 m horizontal, 25-ft altitude steps (2.2 m RMS)
    obs = adsb_observations(t0 + t_true[vis] + offset, u, v, t0 + adsb["t_s"], adsb["lat_deg"],
                            adsb["lon_deg"], adsb["alt_m"], SITE, sigma_px=0.5,
                            sigma_pos_m=3.0, sigma_alt_m=2.5, sigma_t_s=0.01)
    assert len(obs) > 500
    # close points weigh less: the direction sigma scales as 1 / range
    rng_m = obs.range_m
    i_near, i_far = np.argmin(rng_m), np.argmax(rng_m)
    ratio = obs.sigma_dir_rad[i_near] / obs.sigma_dir_rad[i_far]
    assert ratio == pytest.approx(rng_m[i_far] / rng_m[i_near], rel=0.25)
    assert ratio > 2
    # centre from the lens circle (the 4 px written error removed), held by its residual
    start = NOMINAL.with_lens(NOMINAL.lens.with_center(*_lens_circle_centre(rng)))
    fit = fit_orientation(start, [obs], fit_center=True, center_sigma_px=0.2)
    dh, dt = _errors(fit)
    assert abs(dh) < TOL_DEG and dt < TOL_DEG
    assert fit.params["offset_s"] == pytest.approx(offset, abs=0.05)
    assert fit.sigmas["heading_deg"] < TOL_DEG
    assert abs(dh) < 3 * fit.sigmas["heading_deg"]


def test_adsb_pass_without_centre_prior_reports_its_weakness():
    # one straight pass alone cannot separate a centre shift from a tilt along its track:
    # the fit must say so through its sigmas instead of claiming precision
    rng = np.random.default_rng(12)
    position, adsb = straight_pass(SITE, seed=12)
    t_true = np.arange(3.0, 67.0, 1 / 15)
    p = position(t_true)
    u, v = TRUE.enu_to_pixel(p)
    obs = adsb_observations(t_true + rng.normal(0, 0.0, t_true.size), u + rng.normal(0, .5, u.size),
                            v + rng.normal(0, .5, u.size), adsb["t_s"], adsb["lat_deg"],
                            adsb["lon_deg"], adsb["alt_m"], SITE, sigma_px=0.5)
    fit = fit_orientation(NOMINAL, [obs], fit_center=True)
    dh, dt = _errors(fit)
    sig_t = math.hypot(fit.sigmas["tilt_e_deg"], fit.sigmas["tilt_n_deg"])
    assert dt < 4 * sig_t + 0.01
    assert sig_t > 0.05


def test_day_of_sun_recovers_heading_and_tilt():
    rng = np.random.default_rng(21)
    t, d = sun_track(SITE, DAY0, step_s=120)
    assert t.size > 300
    u, v = TRUE.enu_to_pixel(d)
    obs = sun_observations(t, u + rng.normal(0, 0.3, u.size), v + rng.normal(0, 0.3, u.size),
                           SITE, sigma_px=0.3)
    start = NOMINAL.with_lens(NOMINAL.lens.with_center(*_lens_circle_centre(rng)))
    fit = fit_orientation(start, [obs], fit_center=True, center_sigma_px=0.2)
    dh, dt = _errors(fit)
    assert abs(dh) < TOL_DEG and dt < TOL_DEG
    # the fitted camera states its orientation's sigma (camera.toml, fusion's sigma_m)
    assert fit.camera.heading_sigma_deg == pytest.approx(fit.sigmas["heading_deg"])
    assert fit.camera.tilt_sigma_deg == pytest.approx(
        max(fit.sigmas["tilt_e_deg"], fit.sigmas["tilt_n_deg"]))
    assert 0.0 < fit.camera.heading_sigma_deg < TOL_DEG
    # with the centre free (no lens circle), heading is still sharp; the tilt's east-west
    # part trades off against the centre, and the sigmas say so honestly
    fit2 = fit_orientation(NOMINAL, [obs], fit_center=True)
    dh2, dt2 = _errors(fit2)
    assert abs(dh2) < TOL_DEG
    assert dt2 < 4 * math.hypot(fit2.sigmas["tilt_e_deg"], fit2.sigmas["tilt_n_deg"])
    assert fit2.params["cx_px"] == pytest.approx(TRUE.lens.cx_px, abs=1.0)


def test_stars_recover_heading_tilt_and_centre():
    obs = []
    for k, hours in enumerate((12.0, 15.0, 18.0)):          # 21:00, 00:00, 03:00 JST
        tt = DAY0 + hours * 3600
        u, v, names = star_field(SITE, tt, TRUE, noise_px=0.2, n_spurious=5, seed=30 + k)
        st, _ = match_stars(u, v, tt, SITE, NOMINAL, gate_px=40.0)
        # every identification is right (spurious points left out)
        truth = dict(zip(zip(np.round(u, 6), np.round(v, 6)), names))
        got = [truth[(round(a, 6), round(b, 6))] for a, b in zip(st.u_px, st.v_px)]
        assert got == list(st.labels)
        assert len(st) >= 30
        obs.append(st)
    fit = fit_orientation(NOMINAL, obs, fit_center=True)
    dh, dt = _errors(fit)
    assert abs(dh) < TOL_DEG and dt < TOL_DEG
    assert fit.params["cx_px"] == pytest.approx(TRUE.lens.cx_px, abs=0.5)
    assert fit.rms_px < 0.4


def test_landmarks_with_outlier_and_scale():
    lens = KannalaBrandt(275.0, 275.0, 480.0, 480.0, (0.01, 0.0, 0.0, 0.0))
    nominal = Camera(lens, 960, 960, heading_deg=90.0)
    true = Camera(lens.with_center(480.0, 480.0), 960, 960, heading_deg=91.2, tilt_deg=0.8,
                  tilt_azimuth_deg=30.0)
    true = true.with_lens(KannalaBrandt(275.0 * 1.01, 275.0 * 1.01, 480.0, 480.0,
                                        (0.01, 0.0, 0.0, 0.0)))
    rng = np.random.default_rng(5)
    az = rng.uniform(0, 2 * np.pi, 25)
    el = rng.uniform(np.radians(-5), np.radians(40), 25)
    dist = rng.uniform(300, 3000, 25)
    p = dist[:, None] * np.stack([np.cos(el) * np.sin(az), np.cos(el) * np.cos(az), np.sin(el)], -1)
    lat, lon, alt = enu_to_geodetic(p, SITE)
    u, v = true.enu_to_pixel(p)
    u = u + rng.normal(0, 0.3, u.size)
    v = v + rng.normal(0, 0.3, u.size)
    u[3] += 25.0                                   # one landmark picked wrongly
    obs = landmark_observations(u, v, lat, lon, alt, SITE, sigma_px=0.3, sigma_m=0.1)
    fit = fit_orientation(nominal, [obs], fit_scale=True)
    assert fit.n_outliers == 1 and not fit.inlier[3]
    assert fit.params["scale"] == pytest.approx(1.01, abs=1e-3)
    S = fit.sigmas
    assert fit.params["heading_deg"] == pytest.approx(91.2, abs=4 * S["heading_deg"])
    assert fit.params["tilt_deg"] == pytest.approx(0.8, abs=4 * S["tilt_deg"])
    assert S["heading_deg"] < 0.03 and S["tilt_deg"] < 0.05


def test_gate_drops_other_objects():
    d = np.array([[0.0, 1.0, 1.0], [1.0, 0.0, 1.0], [0.0, -1.0, 2.0]])
    u, v = TRUE.enu_to_pixel(d)
    u[1] += 200
    obs = ObservationSet("adsb", u, v, lambda off: d / np.linalg.norm(d, axis=-1)[:, None],
                         0.0, 1.0)
    assert len(gate_observations(obs, TRUE, 50.0)) == 2


def test_too_few_observations_is_a_clear_error():
    obs = ObservationSet("landmark", [1.0], [2.0], lambda off: np.array([[0.0, 0.0, 1.0]]),
                         0.0, 1.0)
    with pytest.raises(SkyfixError, match="cannot determine"):
        fit_orientation(NOMINAL, [obs])


def test_find_sun_and_point_sources_in_images():
    H = W = 200
    yy, xx = np.mgrid[0:H, 0:W]
    img = np.full((H, W), 90.0)
    img += 200 * np.exp(-((xx - 120.3) ** 2 + (yy - 60.7) ** 2) / (2 * 2.0 ** 2))
    g = np.clip(img, 0, 255).astype(np.uint8)
    c = find_sun_px(g)
    assert c == pytest.approx((120.3, 60.7), abs=0.3)
    assert find_sun_px(np.full((H, W), 100, np.uint8)) is None
    rng = np.random.default_rng(0)
    night = rng.normal(20, 2, (H, W))
    pts = [(30.2, 40.6), (150.7, 90.1), (100.5, 170.4)]
    for x, y in pts:
        night += 80 * np.exp(-((xx - x) ** 2 + (yy - y) ** 2) / (2 * 1.0 ** 2))
    su, sv, flux = detect_point_sources(np.clip(night, 0, 255).astype(np.uint8))
    assert len(su) == 3
    got = sorted(zip(np.round(su, 1), np.round(sv, 1)))
    for (a, b), (x, y) in zip(got, sorted(pts)):
        assert a == pytest.approx(x, abs=0.3) and b == pytest.approx(y, abs=0.3)
