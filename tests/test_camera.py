"""Camera models: round trips, the paper's equations, OpenCV's fisheye, camera.toml I/O."""

import math

import cv2
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from skyfix.camera import (Camera, Equidistant, KannalaBrandt, R_enu_cam_from,
                           camera_to_toml, load_camera_toml, paper_eq1_azimuth_deg,
                           paper_eq2_zenith_deg)
from skyfix.errors import ConfigError
from skyfix.frames import az_el_to_unit_enu

DEG = math.pi / 180
PAPER_CORRECTION = ((0.0, 0.0), (10.0, 0.3), (20.0, 0.5), (40.0, 0.2), (60.0, -0.4),
                    (80.0, -0.6), (100.0, 0.4), (110.0, 1.0))


def lenses():
    eq = st.builds(lambda p, cx, cy, corr: Equidistant(p, cx, cy, PAPER_CORRECTION if corr else ()),
                   st.floats(3.0, 6.0), st.floats(400, 560), st.floats(400, 560), st.booleans())
    kb = st.builds(lambda f, a, cx, cy, k1, k2: KannalaBrandt(f, f * a, cx, cy, (k1, k2, 0.0, 0.0)),
                   st.floats(200, 320), st.floats(0.97, 1.03), st.floats(400, 560),
                   st.floats(400, 560), st.floats(-0.03, 0.03), st.floats(-0.003, 0.003))
    return st.one_of(eq, kb)


cameras = st.builds(lambda lens, h, t, ta: Camera(lens, heading_deg=h, tilt_deg=t, tilt_azimuth_deg=ta),
                    lenses(), st.floats(0, 360), st.floats(0, 10), st.floats(0, 360))


@given(cameras, st.integers(0, 2**31 - 1))
def test_pixel_ray_pixel_round_trip_over_whole_image_circle(cam, seed):
    rng = np.random.default_rng(seed)
    theta = np.radians(rng.uniform(0, cam.lens.max_theta_deg, 2000))
    phi = rng.uniform(0, 2 * np.pi, 2000)
    d_cam = np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], -1)
    u, v = cam.lens.ray_to_pixel(d_cam)
    ray = cam.pixel_to_ray_enu(u, v)
    u2, v2 = cam.enu_to_pixel(ray)
    assert np.max(np.hypot(u2 - u, v2 - v)) < 1e-6
    np.testing.assert_allclose(np.linalg.norm(ray, axis=-1), 1.0, atol=1e-12)
    # and the ray is the original direction, rotated into ENU
    np.testing.assert_allclose(ray, d_cam @ cam.R_enu_cam.T, atol=1e-9)


@given(cameras, st.floats(0, 360), st.floats(-15, 90))
def test_enu_to_pixel_to_az_el(cam, az_deg, el_deg):
    d = az_el_to_unit_enu(np.radians(az_deg), np.radians(el_deg))
    dc = d @ cam.R_enu_cam
    theta = math.degrees(math.atan2(math.hypot(dc[0], dc[1]), dc[2]))
    if theta > cam.lens.max_theta_deg or el_deg > 89.99:
        return
    u, v = cam.enu_to_pixel(d)
    az2, el2 = cam.pixel_to_az_el_deg(u, v)
    assert abs(el2 - el_deg) < 1e-7
    assert abs((az2 - az_deg + 180) % 360 - 180) < 1e-6


def test_survey_convention_east_appears_left_of_north():
    cam = Camera(Equidistant(4.807, 480.0, 480.0), heading_deg=0.0)
    north = cam.enu_to_pixel(az_el_to_unit_enu(0.0, np.radians(30)))
    east = cam.enu_to_pixel(az_el_to_unit_enu(np.radians(90), np.radians(30)))
    r = 4.807 * 60
    np.testing.assert_allclose(north, (480.0, 480.0 - r))
    np.testing.assert_allclose(east, (480.0 - r, 480.0))


@given(st.floats(0, 360), st.floats(0, 360), st.floats(0, 100))
def test_issue_formula_u_v_for_untilted_camera(H, A, theta_deg):
    cam = Camera(Equidistant(4.807, 480.0, 470.0), heading_deg=H)
    d = az_el_to_unit_enu(np.radians(A), np.radians(90 - theta_deg))
    u, v = cam.enu_to_pixel(d)
    r = 4.807 * theta_deg
    assert abs(u - (480.0 - r * math.sin(math.radians(A - H)))) < 1e-7
    assert abs(v - (470.0 - r * math.cos(math.radians(A - H)))) < 1e-7


@given(st.floats(0, 360), st.floats(0.5, 100), st.floats(0, 360))
def test_paper_equations_1_2_agree_with_untilted_equidistant(A, theta_deg, H):
    cam = Camera(Equidistant(4.807, 481.5, 479.25), heading_deg=H)
    u, v = cam.enu_to_pixel(az_el_to_unit_enu(np.radians(A), np.radians(90 - theta_deg)))
    az_paper = paper_eq1_azimuth_deg(481.5, 479.25, u, v, heading_deg=H)
    zen_paper = paper_eq2_zenith_deg(481.5, 479.25, u, v, p_ave=4.807)
    az, el = cam.pixel_to_az_el_deg(u, v)
    assert abs((az_paper - az + 180) % 360 - 180) < 1e-6
    assert abs(zen_paper - (90 - el)) < 1e-7
    assert abs((az - A + 180) % 360 - 180) < 1e-6


def test_theta_correction_is_applied_and_interpolated():
    lens = Equidistant(4.807, 0.0, 0.0, ((0.0, 0.0), (10.0, 1.0), (20.0, 0.0)))
    # raw 5 deg from the pixel radius, plus add(5) = 0.5 deg (linear between 0 and 10)
    d = lens.pixel_to_ray(np.array([4.807 * 5.0]), np.array([0.0]))
    theta = math.degrees(math.atan2(math.hypot(d[0, 0], d[0, 1]), d[0, 2]))
    assert abs(theta - 5.5) < 1e-9
    # raw 15 deg: add = 0.5 -> 15.5 deg
    d = lens.pixel_to_ray(np.array([4.807 * 15.0]), np.array([0.0]))
    assert abs(math.degrees(math.atan2(d[0, 0], d[0, 2])) - 15.5) < 1e-9


def test_theta_correction_that_folds_back_is_refused():
    with pytest.raises(Exception, match="monotonic"):
        Equidistant(4.8, 0, 0, ((0.0, 0.0), (10.0, -12.0)))


def test_kannala_brandt_equals_opencv_fisheye_below_90_degrees():
    rng = np.random.default_rng(3)
    fx, fy, cx, cy = 290.0, 292.5, 481.0, 477.0
    k = (0.021, -0.0043, 0.0011, -0.0002)
    lens = KannalaBrandt(fx, fy, cx, cy, k)
    theta = rng.uniform(0, 88 * DEG, 500)
    phi = rng.uniform(0, 2 * np.pi, 500)
    d = np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], -1)
    pts = (d * rng.uniform(1, 50, (500, 1))).reshape(-1, 1, 3)
    K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
    img, _ = cv2.fisheye.projectPoints(pts, np.zeros(3), np.zeros(3), K, np.array(k))
    u, v = lens.ray_to_pixel(d)
    np.testing.assert_allclose(np.stack([u, v], -1), img.reshape(-1, 2), atol=1e-6)
    # and the inverse agrees with cv2.fisheye.undistortPoints where OpenCV's own iteration
    # converges (it degrades towards 90 degrees, ours does not: see the round-trip test)
    near = theta < 60 * DEG
    und = cv2.fisheye.undistortPoints(img[near], K, np.array(k)).reshape(-1, 2)
    ray = lens.pixel_to_ray(u[near], v[near])
    np.testing.assert_allclose(ray[:, :2] / ray[:, 2:], und, atol=1e-5)


def test_kannala_brandt_reaches_110_degrees_unlike_atan_form():
    lens = KannalaBrandt(300.0, 300.0, 480.0, 480.0, (0.01, 0, 0, 0))
    theta = np.radians([95.0, 105.0, 110.0])
    d = np.stack([np.sin(theta), 0 * theta, np.cos(theta)], -1)
    u, v = lens.ray_to_pixel(d)
    back = lens.pixel_to_ray(u, v)
    np.testing.assert_allclose(np.degrees(np.arctan2(back[:, 0], back[:, 2])), [95, 105, 110], atol=1e-9)
    assert np.all(np.diff(u) > 0)


def test_tilt_leans_optical_axis_toward_tilt_azimuth():
    R = R_enu_cam_from(heading_deg=30.0, tilt_deg=5.0, tilt_azimuth_deg=120.0)
    z = R[:, 2]
    assert abs(math.degrees(math.acos(z[2])) - 5.0) < 1e-12
    assert abs(math.degrees(math.atan2(z[0], z[1])) - 120.0) < 1e-9
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert abs(np.linalg.det(R) - 1) < 1e-12


def test_camera_toml_round_trip(tmp_path):
    for cam in (Camera(Equidistant(4.807, 480.5, 479.0, PAPER_CORRECTION), heading_deg=12.5,
                       tilt_deg=1.5, tilt_azimuth_deg=200.0),
                Camera(KannalaBrandt(290, 291, 480, 481, (0.01, -0.001, 0.0002, 0.0)), 1280, 960, 3.0),
                Camera(KannalaBrandt(290, 291, 480, 481, (0.3, 0.0, 0.0, 0.0), max_theta_deg=75.0)),
                Camera(Equidistant(4.807, 480.5, 479.0), heading_deg=3.0, heading_sigma_deg=0.05,
                       tilt_sigma_deg=0.12)):
        p = tmp_path / "camera.toml"
        p.write_text(camera_to_toml(cam))
        back = load_camera_toml(p)
        assert back == cam
        np.testing.assert_allclose(back.R_enu_cam, cam.R_enu_cam)


@pytest.mark.parametrize("text, key", [
    ('model = "pinhole"\nwidth_px=960\nheight_px=960\nheading_deg=0\ncenter_px=[480,480]', "model"),
    ('model = "equidistant"\nwidth_px=960\nheight_px=960\nheading_deg=0\ncenter_px=[480,480]\npx_per_deg=-4.8', "px_per_deg"),
    ('model = "equidistant"\nwidth_px=960\nheight_px=960\nheading_deg=0\npx_per_deg=4.8', "center_px"),
    ('model = "kannala_brandt"\nwidth_px=960\nheight_px=960\nheading_deg=0\ncenter_px=[480,480]\nfx=300\nfy=300\nk=[0,0]', "k"),
    ('model = "equidistant"\nwidth_px=960\nheight_px=960\ncenter_px=[480,480]\npx_per_deg=4.8', "heading_deg"),
    ('model = "equidistant"\nwidth_px=960\nheight_px=960\nheading_deg=nan\ncenter_px=[480,480]\npx_per_deg=4.8', "heading_deg"),
    ('model = "equidistant"\nwidth_px=960\nheight_px=960\nheading_deg=0\ncenter_px=[480,480]\npx_per_deg=4.8\ntilt_sigma_deg=-0.1', "tilt_sigma_deg"),
    ('model = "equidistant"\nwidth_px=960\nheight_px=960\nheading_deg=0\ncenter_px=[480,480]\npx_per_deg=4.8\nheading_sigma_deg="0.1"', "heading_sigma_deg"),
])
def test_camera_toml_errors_name_file_and_key(tmp_path, text, key):
    p = tmp_path / "camera.toml"
    p.write_text(text)
    with pytest.raises(ConfigError) as info:
        load_camera_toml(p)
    assert str(p) in str(info.value) and f"'{key}'" in str(info.value)


@pytest.mark.parametrize("extra, key, hint", [
    ("px_per_dge = 4.8", "px_per_dge", "px_per_deg"),       # a typo next to the right key
    ("tilt_azimut_deg = 30.0", "tilt_azimut_deg", "tilt_azimuth_deg"),
    ("fx = 300.0", "fx", None),                              # another model's key
])
def test_camera_toml_unknown_key_is_an_error(tmp_path, extra, key, hint):
    p = tmp_path / "camera.toml"
    p.write_text('model = "equidistant"\nwidth_px=960\nheight_px=960\nheading_deg=0\n'
                 f"center_px=[480,480]\npx_per_deg=4.8\n{extra}\n")
    with pytest.raises(ConfigError) as info:
        load_camera_toml(p)
    msg = str(info.value)
    assert str(p) in msg and f"'{key}'" in msg
    assert (f"did you mean '{hint}'" in msg) if hint else ("did you mean" not in msg)


def test_camera_toml_round_trip_keys_are_all_known(tmp_path):
    for cam in (Camera(Equidistant(4.8, 480, 470, theta_correction=((0.0, 0.0), (90.0, 0.3))),
                       heading_deg=12.0, tilt_deg=1.0, tilt_azimuth_deg=40.0),
                Camera(KannalaBrandt(300.0, 301.0, 480, 470, k=(0.01, 0.0, 0.0, 0.0)))):
        p = tmp_path / "camera.toml"
        p.write_text(camera_to_toml(cam))
        assert load_camera_toml(p).to_dict() == cam.to_dict()


def test_angular_sigma_uses_radial_scale():
    cam = Camera(Equidistant(4.807, 480, 480))
    s = cam.angular_sigma_rad(np.array([600.0]), np.array([480.0]), 0.5)
    assert abs(s[0] - 0.5 / (4.807 * 180 / math.pi)) < 1e-12


def test_orientation_sigma_maps_tilt_and_heading_to_enu_rotations():
    cam = Camera(Equidistant(4.8, 479.5, 479.5), heading_deg=30.0, heading_sigma_deg=0.2,
                 tilt_sigma_deg=0.05)
    np.testing.assert_allclose(cam.orientation_sigma_rad(), np.radians([0.05, 0.05, 0.2]))
    assert not Camera(Equidistant(4.8, 479.5, 479.5)).orientation_sigma_rad().any()
    # a heading error is a rotation about up: the ray to a pixel turns by it about the zenith
    u, v = 700.0, 300.0
    d0 = cam.pixel_to_ray_enu(u, v)
    d1 = cam.with_orientation(30.2).pixel_to_ray_enu(u, v)
    az0, az1 = np.degrees(np.arctan2(d0[0], d0[1])), np.degrees(np.arctan2(d1[0], d1[1]))
    assert (az1 - az0) == pytest.approx(0.2, abs=1e-9)
    assert d1[2] == pytest.approx(d0[2], abs=1e-12)
