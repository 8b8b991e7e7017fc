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
