"""Lens circle: Hough (the paper), edge-fit fallback for a cut circle, untrustworthy frames."""

import numpy as np
import pytest

from skyfix.detect.lens_circle import (LensCircle, find_lens_circle, fit_circle,
                                       read_lens_circle_json, write_lens_circle_json)
from skyfix.detect.synthetic import SynthObject, render_frames
from skyfix.errors import DataError


def frames(W, H, cx, cy, R, n=5, seed=3, noise=2.0):
    objs = [SynthObject(cx - 40, cy + 10, 3.0, 1.0, 4.0, 3.0, -60.0)]
    return [g for _, g, _ in render_frames(n, objs, width_px=W, height_px=H, cx_px=cx, cy_px=cy,
                                           radius_px=R, seed=seed, noise_sigma=noise)]


@pytest.mark.parametrize("W,H,cx,cy,R", [(480, 480, 241.3, 237.6, 222.7),
                                         (320, 320, 158.2, 161.7, 150.3)])
def test_hough_finds_off_centre_circle_to_a_tenth_of_a_pixel(W, H, cx, cy, R):
    c = find_lens_circle(frames(W, H, cx, cy, R))
    assert c.method == "hough"
    assert abs(c.cx_px - cx) < 0.1 and abs(c.cy_px - cy) < 0.1 and abs(c.radius_px - R) < 0.1
    assert c.residual_px < 0.3


def test_circle_cut_by_frame_falls_back_to_edge_fit():
    # 640x480 frame, radius 300: the circle is cut at top and bottom (Hough searches only
    # circles that fit in the frame), the side arcs still define it
    cx, cy, R = 322.4, 241.1, 300.5
    c = find_lens_circle(frames(640, 480, cx, cy, R))
    assert c.method == "edge-fit"
    assert abs(c.cx_px - cx) < 0.1 and abs(c.cy_px - cy) < 0.1 and abs(c.radius_px - R) < 0.1
    # forcing Hough on it fails clearly
    with pytest.raises(DataError, match="Hough"):
        find_lens_circle(frames(640, 480, cx, cy, R), method="hough")


def test_no_rim_or_irregular_rim_is_not_trusted():
    # a frame with no dark rim at all (a camera without the fish-eye vignette)
    flat = [np.full((240, 320), 150, np.uint8)]
    with pytest.raises(DataError, match="no lens circle"):
        find_lens_circle(flat)
    # a dark rim that is a square, not a circle: both methods must refuse it
    sq = np.full((320, 320), 10, np.uint8)
    sq[40:280, 40:280] = 170
    with pytest.raises(DataError, match="no trustworthy lens circle"):
        find_lens_circle([sq])


def test_fit_circle_rejects_outliers():
    rng = np.random.default_rng(0)
    a = rng.uniform(0, 2 * np.pi, 300)
    pts = np.c_[100 + 80 * np.cos(a), 90 + 80 * np.sin(a)] + rng.normal(0, 0.1, (300, 2))
    pts[:30] += rng.uniform(-30, 30, (30, 2))  # 10% gross outliers (a tree on the rim)
    cx, cy, r, rms, keep = fit_circle(pts)
    assert abs(cx - 100) < 0.05 and abs(cy - 90) < 0.05 and abs(r - 80) < 0.05
    assert rms < 0.2 and keep[30:].mean() > 0.97


def test_lens_circle_json_round_trip(tmp_path):
    c = LensCircle(1.5, 2.5, 100.25, 0.1, "hough", 360)
    p = write_lens_circle_json(tmp_path / "lens_circle.json", c, video="x.mp4")
    assert read_lens_circle_json(p) == c
    (tmp_path / "bad.json").write_text("{}")
    with pytest.raises(DataError, match="bad.json"):
        read_lens_circle_json(tmp_path / "bad.json")


def test_fit_circle_ransac_survives_many_outliers_on_corner_arcs():
    # rim seen only in the four corners of a square frame (a cropped 220-degree circle),
    # 35% of the points on a second, smaller circle (the horizon edge)
    rng = np.random.default_rng(1)
    a = np.concatenate([rng.uniform(np.radians(q + 27), np.radians(q + 63), 40)
                        for q in (0, 90, 180, 270)])
    rim = np.c_[479.5 + 529 * np.cos(a), 479.5 + 529 * np.sin(a)] + rng.normal(0, 0.15, (160, 2))
    b = rng.uniform(0, 2 * np.pi, 86)
    hor = np.c_[485 + 427 * np.cos(b), 474 + 427 * np.sin(b)]
    cx, cy, r, rms, keep = fit_circle(np.r_[rim, hor])
    assert abs(cx - 479.5) < 0.1 and abs(cy - 479.5) < 0.1 and abs(r - 529) < 0.1
    assert keep[:160].mean() > 0.95 and not keep[160:].any()


def test_one_corner_arc_is_not_trusted():
    # the circle covers three corners: only one arc of rim (~55 degrees) is seen, which
    # fits well but does not fix the centre: the edge fit must refuse it
    with pytest.raises(DataError, match="largest gap in the rim"):
        find_lens_circle(frames(480, 480, 20.0, 20.0, 480.0))


_CROPPED_SCENE = """
name = "lens_circle_cropped"
start_unix_s = 1653030000.0
duration_s = 1.0
fps = 30.0
width_px = 480
height_px = 480
[origin]
lat_deg = 35.4665
lon_deg = 139.4497
alt_m = 100.0
[sky]
overcast = 0.3
cloud_cover = 0.5
[distractors]
birds = 1
insects = 0
ground = 1
trees = 4
[[sites]]
name = "A"
east_m = 0.0
north_m = 0.0
up_m = 1.5
[sites.camera]
model = "equidistant"
px_per_deg = 2.4035
heading_deg = 0.0
[sites.install_error]
center_dx_px = 3.3
center_dy_px = -2.6
tilt_deg = 4.0
tilt_azimuth_deg = 60.0
[[aircraft]]
object_id = 1
kind = "jet"
wingspan_m = 20.0
contrast = 0.5
[aircraft.path]
type = "level"
start_enu_m = [40.0, -110.0, 150.0]
heading_deg = 5.0
speed_mps = 60.0
"""


def test_simulated_cropped_circle_finds_the_rim_not_the_horizon(tmp_path):
    # 480x480 with the 220-degree circle (r = 110 * 2.4035 = 264.4 px) cropped by the frame:
    # only corner arcs of the rim are visible; the tilted camera moves the horizon (a strong
    # sky/ground edge at r ~ 215 px) off the lens centre, which must not be fitted
    import tomllib

    from skyfix.calibrate.center import read_gray_frames
    from skyfix.simulate import simulate

    scen = tmp_path / "scene.toml"
    scen.write_text(_CROPPED_SCENE)
    simulate(scen, tmp_path / "sim", seed=0, workers=1)
    truth = tomllib.loads((tmp_path / "sim" / "truth" / "sites.toml").read_text())
    cam = truth["sites"]["A"]["camera_true"]
    cx, cy = cam["center_px"]
    R = 110.0 * cam["px_per_deg"]
    assert (cx, cy) != (239.5, 239.5)
    c = find_lens_circle(read_gray_frames(tmp_path / "sim" / "A" / "seg-0001.mp4", 30))
    assert c.method == "edge-fit"
    assert np.hypot(c.cx_px - cx, c.cy_px - cy) < 1.0
    assert abs(c.radius_px - R) < 2.0
    assert c.residual_px < 0.5


def test_a_dark_camera_with_a_noisy_surround_still_shows_its_rim():
    # dusk: the image only 10 grey levels above the black surround at the rim (45 in the
    # middle, vignetted), 5 frames with noise 6 (clipped at 0, so the surround's mean frame
    # has upward spikes of a few grey levels): those must not be taken for the image's
    # edge, nor the faint step refused (the code before 2026-12-13 found no circle here)
    W = H = 400
    cx, cy, R = 201.3, 198.6, 185.2
    yy, xx = np.mgrid[0:H, 0:W]
    r = np.hypot(xx - cx, yy - cy)
    rng = np.random.default_rng(7)
    edge = np.clip(R + 0.5 - r, 0, 1)   # the rim's partly covered pixels
    base = np.where(r <= R + 1, (10.0 + 35.0 * (1 - (r / R) ** 2)) * edge, 0.0)
    frames_ = [np.clip(np.rint(base + rng.normal(0, 6.0, (H, W))), 0, 255).astype(np.uint8)
               for _ in range(5)]
    c = find_lens_circle(frames_)
    assert abs(c.cx_px - cx) < 0.3 and abs(c.cy_px - cy) < 0.3 and abs(c.radius_px - R) < 0.5
