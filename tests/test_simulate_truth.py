"""Truth of the simulator: the aircraft reference point and occlusion in the labels."""

from __future__ import annotations

import math

import numpy as np
import pytest

from skyfix.camera import Camera, Equidistant
from skyfix.errors import ConfigError
from skyfix.simulate import load_scenario, scenario_from_dict
from skyfix.simulate.objects import (VISIBLE_MIN_FRACTION, AircraftObject, Canvas, Layer,
                                     TreeObject, _free_azimuth_deg, make_distractors,
                                     render_objects)
from skyfix.simulate.paths import body_axes, make_path
from skyfix.simulate.scenario import AircraftSpec
from skyfix.simulate.shapes import aircraft_silhouette, planform_centroid

SKY = 200


def _cam(W=960, ppd=4.807, heading=0.0):
    return Camera(Equidistant(ppd, (W - 1) / 2, (W - 1) / 2), W, W, heading)


class _Line:
    """A straight level path: position p0 + v (t - 1)."""

    t_range_s = (-np.inf, np.inf)

    def __init__(self, p0, v):
        self.p0, self.v = np.asarray(p0, float), np.asarray(v, float)

    def position_enu(self, t):
        return self.p0 + (np.asarray(t)[:, None] - 1.0) * self.v

    def axes(self, t):
        return body_axes(np.tile(self.v, (len(t), 1)))


def _aircraft(cam, p0, heading_deg=0.0, kind="jet", span=35.0, length=38.0, contrast=0.5):
    h = math.radians(heading_deg)
    v = 60.0 * np.array([math.sin(h), math.cos(h), 0.0])
    spec = AircraftSpec(1, kind, span, length, {}, contrast, 0.0, 10.0)
    return AircraftObject(spec, _Line(p0, v), cam, (0, 0, 0), np.array([1.0]), 1e9)


def _planes(W=960):
    return (np.full((W, W), SKY, np.uint8), np.full((W // 2, W // 2), 128, np.uint8),
            np.full((W // 2, W // 2), 128, np.uint8))


def _weighted_centroid(d, x0=0, y0=0):
    ys, xs = np.mgrid[y0:y0 + d.shape[0], x0:x0 + d.shape[1]]
    return (d * xs).sum() / d.sum(), (d * ys).sum() / d.sum()


# --- the reference point -----------------------------------------------------------------

def test_planform_centroid_analytic():
    rect = np.array([[0, 0, 0], [4, 0, 0], [4, 2, 0], [0, 2, 0.0]])
    tri = np.array([[0, 0, 0], [3, 0, 0], [0, 3, 0.0]])
    assert planform_centroid([rect], [1.0], [1.0]) == pytest.approx([2, 1, 0], abs=0.01)
    assert planform_centroid([tri], [1.0], [1.0]) == pytest.approx([1, 1, 0], abs=0.01)
    # two squares, one at half contrast: the centroid moves toward the darker one
    sq = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0.0]])
    c = planform_centroid([sq, sq + [2, 0, 0]], [1.0, 1.0], [1.0, 0.5])
    assert c[0] == pytest.approx((0.5 * 1 + 2.5 * 0.5) / 1.5, abs=0.01)


@pytest.mark.parametrize("kind", ["jet", "prop", "helicopter"])
def test_silhouette_is_centred_on_its_planform(kind):
    sil = aircraft_silhouette(kind, 35.0, 38.0)
    assert np.allclose(planform_centroid(list(sil.polygons), sil.alphas, sil.shades), 0,
                       atol=0.01)


@pytest.mark.parametrize("kind,span,length", [("jet", 35.0, 38.0), ("jet", 60.0, 70.0),
                                              ("prop", 12.0, 10.0), ("helicopter", 12.0, 13.0)])
def test_overhead_brightness_centroid_is_the_truth_point(kind, span, length):
    """Seen from directly below, the rendered blob's brightness-weighted centroid is the
    projection of the truth (trajectory) point within 0.3 px."""
    cam = _cam()
    for h in (200.0, 350.0, 500.0):
        for hdg in (0.0, 37.0, 190.0):
            obj = _aircraft(cam, (3.0, -2.0, h), hdg, kind, span, length)
            Y, U, V = _planes()
            lab = obj.draw(0, Canvas(Y, U, V))
            assert lab["visible"] and lab["visible_fraction"] == pytest.approx(1.0)
            cu, cv = _weighted_centroid(SKY - Y.astype(float))
            ut, vt = cam.enu_to_pixel(np.array([[3.0, -2.0, h]]))
            assert math.hypot(cu - ut[0], cv - vt[0]) < 0.3, (h, hdg)
            assert (lab["u_px"], lab["v_px"]) == pytest.approx((ut[0], vt[0]), abs=1e-9)


# --- occlusion ---------------------------------------------------------------------------

class _Wall:
    """An opaque rectangle at a given range (a stand-in for anything in front)."""

    cls = "ground"
    fine_class = "wall"
    object_id = 2000

    def __init__(self, rect, range_m, luma=30):
        self.rect, self.range_m, self.luma = rect, range_m, luma

    def prepare(self, k, c):
        x0, y0, x1, y1 = self.rect
        lab = {"k": k, "object_id": self.object_id, "class": self.cls,
               "fine_class": self.fine_class, "u_px": 0.0, "v_px": 0.0, "size_px": 1.0,
               "visible": True, "range_m": self.range_m, "centroid_u_px": 0.0,
               "centroid_v_px": 0.0, "contrast": math.nan}
        return lab, Layer(self, k, self.range_m, x0, y0,
                          np.ones((y1 - y0, x1 - x0), np.float32), False, lab)

    def render(self, L, c):
        x0, y0, x1, y1 = self.rect
        c.Y[y0:y1, x0:x1] = self.luma


def _alone(cam, p0):
    Y, U, V = _planes()
    lab = _aircraft(cam, p0).draw(0, Canvas(Y, U, V))
    return lab, SKY - Y.astype(float)


def test_nearer_object_hides_part_of_the_aircraft():
    cam = _cam()
    p0 = (5.0, 40.0, 300.0)
    full, d_full = _alone(cam, p0)
    x0, y0, w, h = full["bbox_x_px"], full["bbox_y_px"], full["bbox_w_px"], full["bbox_h_px"]
    xm = x0 + w // 2                                     # a wall over the left half
    wall = _Wall((x0 - 6, y0 - 6, xm, y0 + h + 6), 50.0)
    Y, U, V = _planes()
    c = Canvas(Y, U, V, sky_y=Y.copy())
    labs = {lab["object_id"]: lab for lab in render_objects([_aircraft(cam, p0), wall], 0, c)}
    a = labs[1]
    # the pixels: the wall is drawn over the aircraft, the right half shows the aircraft
    assert np.all(Y[y0:y0 + h, x0:xm] == 30)
    right = d_full.copy()
    right[:, :xm] = 0
    assert a["visible_fraction"] == pytest.approx(right.sum() / d_full.sum(), abs=0.02)
    assert a["visible"] and a["bbox_x_px"] >= xm and a["bbox_x_px"] + a["bbox_w_px"] == x0 + w
    d = SKY - Y.astype(float)
    d[:, :xm] = 0                                        # the visible part, in the pixels
    cu, cv = _weighted_centroid(np.clip(d, 0, None))
    assert math.hypot(cu - a["centroid_u_px"], cv - a["centroid_v_px"]) < 0.5
    # size: the visible part's largest extent (here the fuselage's length is all visible)
    assert a["size_px"] == pytest.approx(min(full["size_px"],
                                             max(a["bbox_w_px"], a["bbox_h_px"])))
    assert a["bbox_w_px"] < 0.6 * full["bbox_w_px"]
    # the reference point is still the truth point
    assert (a["u_px"], a["v_px"]) == pytest.approx((full["u_px"], full["v_px"]))
    # all of it hidden: not visible, nothing to describe
    wall = _Wall((x0 - 6, y0 - 6, x0 + w + 6, y0 + h + 6), 50.0)
    Y, U, V = _planes()
    labs = render_objects([_aircraft(cam, p0), wall], 0, Canvas(Y, U, V))
    a = [x for x in labs if x["object_id"] == 1][0]
    assert not a["visible"] and a["visible_fraction"] == 0.0 and a["bbox_w_px"] == 0
    assert np.isnan(a["centroid_u_px"])
    # the same wall BEHIND the aircraft: the aircraft is whole and drawn over it
    wall = _Wall((x0 - 6, y0 - 6, x0 + w + 6, y0 + h + 6), 5000.0)
    Y, U, V = _planes()
    labs = render_objects([_aircraft(cam, p0), wall], 0, Canvas(Y, U, V))
    a = [x for x in labs if x["object_id"] == 1][0]
    assert a["visible"] and a["visible_fraction"] == pytest.approx(1.0)
    wl = [x for x in labs if x["object_id"] == 2000][0]
    assert wl["visible_fraction"] < 1.0                  # the aircraft hides part of the wall
    assert np.any(Y[y0:y0 + h, x0:x0 + w] > 80)   # the aircraft (sky x 0.5) over the wall


def test_tree_in_front_of_the_aircraft_and_skyline():
    """A real tree crown in front of a distant aircraft hides it, in pixels and labels."""
    cam = _cam()
    t = np.array([0.0])
    tree = TreeObject(1000, cam, t, np.random.default_rng(4), 1.5, 170.0)
    ray = np.asarray(cam.pixel_to_ray_enu(*tree.ref[0]), float).reshape(3)  # through the crown
    behind = tuple(ray / np.linalg.norm(ray) * 1500.0)
    Y, U, V = _planes()
    c = Canvas(Y, U, V, sky_y=Y.copy())
    air = _aircraft(cam, behind, 90.0, span=10.0, length=10.0)
    air.t_s = np.array([1.0])
    labs = {x["object_id"]: x for x in render_objects([air, tree], 0, c)}
    assert labs[1]["range_m"] > labs[1000]["range_m"]
    assert not labs[1]["visible"] and labs[1]["visible_fraction"] < VISIBLE_MIN_FRACTION
    assert labs[1000]["visible"] and labs[1000]["visible_fraction"] == pytest.approx(1.0)
    u, v = labs[1]["u_px"], labs[1]["v_px"]
    assert Y[int(round(v)), int(round(u))] == pytest.approx(tree.yuv[0], abs=2)
    # the ground ring (skyline) hides air objects: sky_frac 0 everywhere
    Y, U, V = _planes()
    c = Canvas(Y, U, V, sky_y=Y.copy(), sky_frac=np.zeros((960, 960), np.float32))
    air = _aircraft(cam, (5.0, 40.0, 300.0))
    lab = render_objects([air], 0, c)[0]
    assert not lab["visible"] and lab["visible_fraction"] == 0.0
    assert np.all(Y == SKY)                               # and it is not drawn


def test_tree_free_sectors():
    assert _free_azimuth_deg((320.0, 50.0), 0.0) == pytest.approx(50.0)
    sectors = ((320.0, 50.0), (150.0, 230.0))
    az = np.array([_free_azimuth_deg(sectors, x) for x in np.linspace(0, 0.9999, 500)])
    assert np.all(((az >= 50) & (az <= 150)) | ((az >= 230) & (az <= 320)))
    assert (az < 150).sum() == pytest.approx(500 * 100 / 190, abs=3)   # uniform: 100 of 190 deg
    base = {"name": "x", "duration_s": 1.0, "origin": {"lat_deg": 0.0, "lon_deg": 0.0,
                                                      "alt_m": 0.0},
            "sites": [{"name": "A", "east_m": 0.0, "north_m": 0.0, "up_m": 1.5}]}
    s = scenario_from_dict({**base, "distractors": {"tree_free_azimuth_deg": [[0, 10],
                                                                              [90, 100]]}})
    assert s.distractors.tree_free_azimuth_deg == ((0.0, 10.0), (90.0, 100.0))
    with pytest.raises(ConfigError, match="tree_free_azimuth_deg"):
        scenario_from_dict({**base, "distractors": {"tree_free_azimuth_deg": [[0, 10], [5]]}})


def test_atsugi_trees_leave_the_flight_path_open():
    """Trees (any seed) never stand between a site and the aircraft above the skyline."""
    s = load_scenario("atsugi")
    path = make_path(s.aircraft[0].path, s.runway, s.origin, s.start_unix_s)
    t = np.linspace(0, s.duration_s, 121)
    P = path.position_enu(t)
    for i, site in enumerate(s.sites):
        cam = site.camera_true
        d = P - np.asarray(site.position_enu)
        el = np.degrees(np.arctan2(d[:, 2], np.hypot(d[:, 0], d[:, 1])))
        up = el > 0.5
        ua, va = cam.enu_to_pixel(d[up])
        for seed in range(4):
            trees = [o for o in make_distractors(s.distractors, cam, t, np.random.default_rng(
                [seed, i, 31]), site.camera_height_m, 170.0, s.duration_s) if o.cls == "tree"]
            assert len(trees) == s.distractors.trees
            for tr in trees:
                crown = tr.px[up]                                   # (T, n, 2)
                lo, hi = crown.min(1), crown.max(1)
                inside = ((ua >= lo[:, 0] - 3) & (ua <= hi[:, 0] + 3)
                          & (va >= lo[:, 1] - 3) & (va <= hi[:, 1] + 3))
                assert not inside.any(), (site.name, seed, tr.object_id)
