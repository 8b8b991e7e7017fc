"""Tests of the simulator's parts: paths, silhouettes, sky, distractors, crops exporter."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest

from skyfix.camera import Camera, Equidistant
from skyfix.simulate.objects import AircraftObject, Canvas, make_distractors
from skyfix.simulate.paths import body_axes, make_path
from skyfix.simulate.scenario import AircraftSpec, DistractorSpec, RunwaySpec, SkySpec
from skyfix.simulate.shapes import aircraft_silhouette
from skyfix.simulate.sky import SkyRenderer

DEG = math.pi / 180


def _runway():
    return RunwaySpec(0, 0, 0, 190.0, "19", 2400.0, (0.0, 0.0, 0.0))


def _cam(W=480, ppd=2.4035, heading=0.0):
    return Camera(Equidistant(ppd, (W - 1) / 2, (W - 1) / 2), W, W, heading)


def test_approach_departure_hover_paths():
    rw = _runway()
    app = make_path({"type": "approach", "speed_mps": 70.0, "lateral_m": 0.0,
                     "heading_offset_deg": 0.0, "glide_deg": 3.0, "aim_m": 400.0,
                     "t_threshold_s": 10.0, "wheel_height_m": 3.0}, rw)
    p = app.position_enu(np.array([10.0]))[0]
    assert p[2] == pytest.approx(400 * math.tan(3 * DEG) + 3, abs=1e-6)  # over the threshold
    v = app.velocity_enu(np.array([0.0]))[0]
    assert np.linalg.norm(v[:2]) == pytest.approx(70.0, rel=1e-6)
    assert math.degrees(math.atan2(v[0], v[1])) % 360 == pytest.approx(190.0, abs=1e-6)
    assert math.degrees(math.atan2(-v[2], np.linalg.norm(v[:2]))) == pytest.approx(3.0, abs=1e-6)
    dep = make_path({"type": "departure", "speed_mps": 80.0, "lateral_m": 0.0,
                     "heading_offset_deg": 0.0, "climb_deg": 8.0, "rotate_m": 1000.0,
                     "t_rotate_s": 5.0, "wheel_height_m": 3.0}, rw)
    v = dep.velocity_enu(np.array([10.0]))[0]
    assert math.degrees(math.atan2(v[2], np.linalg.norm(v[:2]))) == pytest.approx(8.0, abs=1e-6)
    assert dep.position_enu(np.array([0.0]))[0][2] == pytest.approx(3.0)  # rolling
    hov = make_path({"type": "hover", "center_enu_m": [10.0, 20.0, 50.0], "heading_deg": 45.0,
                     "drift_radius_m": 3.0, "drift_period_s": 20.0, "bob_m": 0.5})
    P = hov.position_enu(np.linspace(0, 40, 200))
    assert np.all(np.linalg.norm(P - [10, 20, 50], axis=1) < 5.0)
    ax = hov.axes(np.array([0.0, 5.0]))
    assert np.allclose(ax[:, :, 0], [math.sin(45 * DEG), math.cos(45 * DEG), 0], atol=1e-9)


def test_body_axes_are_rotations_along_velocity():
    v = np.array([[10.0, 0, 0], [0, 50, 5], [-3, -4, -1]])
    ax = body_axes(v)
    for a, vi in zip(ax, v):
        assert np.allclose(a.T @ a, np.eye(3), atol=1e-12)
        assert np.linalg.det(a) == pytest.approx(1.0)
        assert np.allclose(a[:, 0], vi / np.linalg.norm(vi))
        assert a[2, 1] == pytest.approx(0.0, abs=1e-12)  # wings level: no bank


@pytest.mark.parametrize("kind", ["jet", "prop", "helicopter", "drone"])
def test_silhouette_real_dimensions(kind):
    sil = aircraft_silhouette(kind, 30.0, 32.0)
    pts = sil.points
    assert pts[:, 1].max() - pts[:, 1].min() == pytest.approx(30.0, rel=0.02)
    assert 0.6 * 32 < pts[:, 0].max() - pts[:, 0].min() < 1.1 * 32 * 1.2
    assert len(sil.polygons) == len(sil.alphas)


def _overhead(kind: str, span_m: float, length_m: float, speed_mps: float, height_m: float):
    """An aircraft straight overhead at t = 1 s, flying north, drawn on a 200-grey sky with
    nothing occluding it: (its label, the luma plane)."""
    cam = _cam(W=960, ppd=4.807)
    spec = AircraftSpec(1, kind, span_m, length_m, {}, 0.5, 0.0, 10.0)

    class P:
        t_range_s = (-np.inf, np.inf)
        heading_deg = 0.0

        def position_enu(self, t):
            return np.stack([0 * t, speed_mps * (t - 1.0), 0 * t + height_m], -1)

        def axes(self, t):
            return body_axes(np.tile([0, speed_mps, 0], (len(t), 1)))

    obj = AircraftObject(spec, P(), cam, (0, 0, 0), np.array([1.0]), 1e9)
    Y = np.full((960, 960), 200, np.uint8)
    U = np.full((480, 480), 128, np.uint8)
    return obj.draw(0, Canvas(Y, U, U.copy(), np.zeros((960, 960), np.uint8))), Y


def test_overhead_drone_apparent_size():
    """A 0.8 m quadcopter 50 m overhead: its rotor tips subtend 2 atan(0.4 / 50) = 0.92 deg
    (4.4 px at 4.807 px/deg) both ways, and its centroid is the reference point."""
    lab, Y = _overhead("drone", 0.8, 0.8, 15.0, 50.0)
    assert lab["visible"]
    size_px = 2 * math.degrees(math.atan(0.4 / 50.0)) * 4.807
    assert lab["bbox_w_px"] == pytest.approx(size_px, abs=2.0)
    assert lab["bbox_h_px"] == pytest.approx(size_px, abs=2.0)
    assert math.hypot(lab["centroid_u_px"] - 479.5, lab["centroid_v_px"] - 479.5) < 0.5
    assert Y.min() < 200 - 20  # drawn: the body and arms at the full contrast, rotors faint


def test_overhead_aircraft_apparent_span_and_heading():
    """A jet straight overhead, flying north: span b at height h subtends 2 atan(b/2h)."""
    lab, Y = _overhead("jet", 30.0, 32.0, 60.0, 300.0)
    assert lab["visible"]
    span_deg = 2 * math.degrees(math.atan(15.0 / 300.0))
    assert lab["bbox_w_px"] == pytest.approx(span_deg * 4.807, abs=2.0)  # wings across u
    assert lab["u_px"] == pytest.approx(479.5) and lab["v_px"] == pytest.approx(479.5)
    # drawn darker than the sky by the contrast, and the centroid is near the reference point
    assert Y[480, 480] == pytest.approx(100, abs=2)   # fuselage: 200 * (1 - 0.5)
    assert Y.min() == pytest.approx(200 * (1 - 0.5 * 1.15), abs=2)  # engine nacelles darker
    assert math.hypot(lab["centroid_u_px"] - 479.5, lab["centroid_v_px"] - 479.5) < 6
    # the fuselage runs along v (heading north = image top), its length subtends 2 atan(L/2h)
    dark = Y < 150
    rows = np.nonzero(dark.any(axis=1))[0]
    len_deg = 2 * math.degrees(math.atan(16.0 / 300.0))
    assert rows.max() - rows.min() + 1 == pytest.approx(len_deg * 4.807, abs=2.0)
    # swept wings: the tips are aft, so the widest row is south (below) of the centre
    widest = int(np.argmax(dark.sum(axis=1)))
    assert widest > 479.5


def test_sky_lens_circle_and_ground():
    cam = _cam()
    sky = SkyRenderer(cam, (0, 0, 0), SkySpec(), np.random.default_rng(0), 0)
    Y, U, V = sky.sky_planes(0.0)
    Y, U, V = sky.compose(Y, U, V)
    # outside the 220-degree circle: black; the circle (r = 110 * 2.4035 px) crosses the edges
    assert Y[0, 0] < 5 and Y[-1, -1] < 5
    r_lens = 110 * 2.4035
    assert r_lens > 240  # cropped by the square frame
    assert Y[240, 240] > 100  # bright zenith sky
    assert sky.sky_mask[240, 240] == 255 and sky.sky_mask[240, 2] == 0  # rim: ground
    # clouds drift: the sky changes with time, smoothly
    Y2, _, _ = sky.sky_planes(5.0)
    Y0, _, _ = sky.sky_planes(0.0)
    d = np.abs(Y2.astype(int) - Y0.astype(int))
    assert d.max() > 0 and np.median(d) < 10


def test_distractors_differ_by_site():
    cam = _cam()
    t = np.linspace(0, 2, 61)
    dis = DistractorSpec(birds=3, insects=1, ground=2, trees=2)
    a = make_distractors(dis, cam, t, np.random.default_rng([0, 0]), 1.5, 170, 2.0)
    b = make_distractors(dis, cam, t, np.random.default_rng([0, 1]), 1.5, 170, 2.0)
    birds_a = [o for o in a if o.cls == "bird"]
    birds_b = [o for o in b if o.cls == "bird"]
    assert len(birds_a) == 3
    assert not np.allclose(birds_a[0].ref, birds_b[0].ref)
    for o in birds_a:  # birds: 0.3-1 m, flapping (outline changes), 10-20 m/s
        assert 0.3 <= o.span_m <= 1.0
        assert np.ptp(o.px[:, 3, 1] - o.ref[:, 1]) > 0
    ins = [o for o in a if o.cls == "insect"][0]
    assert ins.range_m.max() < 1.0 and ins.radius_px.max() > 3  # close to the lens, large


def test_export_crops_layout(tmp_path):
    from skyfix.simulate import export_crops

    n = export_crops(tmp_path / "crops", n_per_class=12, seed=1)
    assert n == 24
    lab = pd.read_csv(tmp_path / "crops" / "labels.csv")
    assert list(lab.columns[:5]) == ["file", "class", "fine_class", "range_m", "size_px"]
    assert (lab["class"] == "aircraft").sum() == 12 and (lab["class"] == "other").sum() == 12
    assert set(lab[lab["class"] == "aircraft"].fine_class) <= {"jet", "prop", "helicopter"}
    assert lab[lab["class"] == "other"].fine_class.nunique() >= 3
    import cv2

    for f in lab.file:
        img = cv2.imread(str(tmp_path / "crops" / f))
        assert img is not None and img.ndim == 3 and min(img.shape[:2]) >= 4
    # an aircraft crop shows a dark (or bright) object against its sky: real contrast
    air = lab[(lab["class"] == "aircraft") & (lab.size_px > 8)]
    for f in air.file:
        g = cv2.cvtColor(cv2.imread(str(tmp_path / "crops" / f)), cv2.COLOR_BGR2GRAY)
        assert int(g.max()) - int(g.min()) > 10
    assert (tmp_path / "crops" / "aircraft").is_dir() and (tmp_path / "crops" / "other").is_dir()


def test_crop_box_matches_the_detect_rule():
    from skyfix.simulate.crops import crop_box

    assert crop_box(100, 200, 10, 4) == (95, 194, 20, 16)   # 2x the box, >= 16 px a side
    assert crop_box(0, 0, 40, 30) == (-20, -15, 80, 60)     # may extend past the frame


def test_exposure_gain_steps():
    from skyfix.simulate.sky import exposure_gain

    t = np.linspace(0, 60, 1801)
    g = exposure_gain(np.random.default_rng(3), t, 6.0)
    assert np.all((g >= 0.8) & (g <= 1.2)) and np.ptp(g) > 0.02
    assert np.max(np.abs(np.diff(g))) <= 0.12 / 9 + 1e-9  # ramped over 0.3 s (9 frames)
    assert np.all(exposure_gain(np.random.default_rng(3), t, 0.0) == 1.0)
