"""Aspect correction (skyfix.fuse.aspect): the seen centroid of a silhouette, and fusion with it."""

from __future__ import annotations

import math

import numpy as np
import pytest

from skyfix.camera import Camera, Equidistant
from skyfix.errors import ConfigError
from skyfix.fuse import FuseConfig, RayTrack, fuse_tracks
from skyfix.fuse.aspect import ASPECT_MODELS, aspect_corrected_rays, seen_centroid_offsets_px
from skyfix.simulate.objects import AircraftObject, Canvas
from skyfix.simulate.scenario import AircraftSpec
from test_simulate_truth import _Line   # a straight path for the simulator's AircraftObject

SPAN_M, LENGTH_M = ASPECT_MODELS["jet"]


def _cam(W=960, ppd=4.807):
    return Camera(Equidistant(ppd, (W - 1) / 2, (W - 1) / 2), W, W, 0.0)


def _label(cam, p0, v, length_m):
    span = SPAN_M / LENGTH_M * length_m
    spec = AircraftSpec(1, "jet", span, length_m, {}, 0.5, 0.0, 10.0)
    obj = AircraftObject(spec, _Line(p0, v), cam, (0, 0, 0), np.array([1.0]), 1e9)
    Y = np.full((cam.height_px, cam.width_px), 200, np.uint8)
    U = np.full((cam.height_px // 2, cam.width_px // 2), 128, np.uint8)
    return obj.draw(0, Canvas(Y, U, U.copy()))


VIEWS = [  # (position, velocity): overhead, approaching low, broadside, climbing away
    ((0.0, 0.0, 300.0), (0.0, 70.0, 0.0)),
    ((30.0, 800.0, 60.0), (-5.0, -70.0, -3.7)),
    ((400.0, 50.0, 80.0), (0.0, 70.0, 0.0)),
    ((-20.0, -350.0, 90.0), (-3.0, -68.0, 12.0)),
    ((150.0, 150.0, 120.0), (50.0, -50.0, 0.0)),
]


@pytest.mark.parametrize("p0,v", VIEWS)
def test_seen_centroid_is_the_simulators_label_centroid(p0, v):
    """The model's rendered centroid offset is the simulator's own (simulator truth), for
    views from below, head-on, broadside and from behind."""
    cam = _cam()
    lab = _label(cam, p0, v, 38.0)
    du, dv, area, ref = seen_centroid_offsets_px("jet", cam, (0, 0, 0), np.array([p0]),
                                                 np.array([v]), 38.0)
    assert ref[0] == pytest.approx([lab["u_px"], lab["v_px"]], abs=1e-6)
    assert du[0] == pytest.approx(lab["centroid_u_px"] - lab["u_px"], abs=0.02)
    assert dv[0] == pytest.approx(lab["centroid_v_px"] - lab["v_px"], abs=0.02)


def test_seen_centroid_from_below_and_symmetry():
    """Overhead, the offset lies along the body's symmetry plane (no lateral part) and is
    small (the reference point is the planform's centroid); seen from the side at low
    elevation it is larger and runs along the fuselage (the reference height is the side
    outline's centroid: little vertical part)."""
    cam = _cam(W=4000, ppd=20.0)
    # flying north overhead: body left is west, along image u here
    du, dv, _, _ = seen_centroid_offsets_px("jet", cam, (0, 0, 0), np.array([[0, 0, 400.0]]),
                                            np.array([[0, 70.0, 0]]), 38.0)
    size_px = math.degrees(38.0 / 400.0) * 20.0
    assert abs(du[0]) < 0.005 * size_px
    assert abs(dv[0]) < 0.02 * size_px
    # from the east, 8.5 deg up: the fuselage runs along image v, body up along u
    du2, dv2, _, ref = seen_centroid_offsets_px("jet", cam, (0, 0, 0),
                                                np.array([[400.0, 0.0, 60.0]]),
                                                np.array([[0, 70.0, 0]]), 38.0)
    step = cam.pixel_to_ray_enu(ref[0, 0], ref[0, 1] + 1.0) - cam.pixel_to_ray_enu(*ref[0])
    assert abs(step[1]) > 0.99 * np.linalg.norm(step)
    assert abs(dv2[0]) > 2 * abs(dv[0]) and abs(dv2[0]) > 0.01 * size_px
    assert abs(du2[0]) < 0.2 * abs(dv2[0])


def _pass(sites, t, p0, v, cam, length_m, sigma_px, rng):
    """Ray tracks of a straight pass whose rays point at the rendered silhouette centroid."""
    tracks, truth = [], p0 + np.outer(t - t[0], v)
    V = np.tile(v, (len(t), 1))
    for k, s in enumerate(sites):
        du, dv, area, ref = seen_centroid_offsets_px("jet", cam, s, truth, V, length_m)
        u = ref[:, 0] + du + rng.normal(0, sigma_px, len(t))
        w = ref[:, 1] + dv + rng.normal(0, sigma_px, len(t))
        rays = cam.pixel_to_ray_enu(u, w)
        px = math.radians(1.0 / 4.807)           # rad per pixel of the 4.807 px/deg lens
        tracks.append(RayTrack(chr(65 + k), k, t, rays, px * max(sigma_px, 0.1), 0.0, 0.0, px,
                               area_px=area, camera=cam))
    return tracks, truth


def test_corrected_rays_round_trip_and_length():
    """Rays made from rendered centroids are moved back onto the reference point, and the
    length is recovered from the areas."""
    cam = _cam()
    sites = [np.zeros(3), np.array([41.0, 33.0, 0.0])]
    t = np.arange(0, 8, 1 / 30)
    tracks, P = _pass(sites, t, np.array([200.0, 900.0, 80.0]), np.array([-12.0, -69.0, -3.7]),
                      cam, 41.0, 0.0, np.random.default_rng(0))
    V = np.tile([-12.0, -69.0, -3.7], (len(t), 1))
    rays, length_m = aspect_corrected_rays("jet", tracks, sites, [P, P], [V, V],
                                           [np.ones(len(t), bool)] * 2)
    assert length_m == pytest.approx(41.0, rel=0.01)
    for s, r, tr in zip(sites, rays, tracks):
        want = (P - s) / np.linalg.norm(P - s, axis=1, keepdims=True)
        # the slowly varying offset (1 s means) is removed; a render's frame-to-frame
        # flicker where a part is seen edge-on (~0.2 px) is left, being smoothed over
        k = 30
        n = len(t) // k * k
        def bias_deg(rays):
            return np.degrees(np.linalg.norm((rays - want)[:n].reshape(-1, k, 3).mean(1), axis=-1))
        bias0, bias1 = bias_deg(tr.rays_enu), bias_deg(r)
        assert np.median(bias0) > 0.03
        assert np.median(bias1) < 0.15 * np.median(bias0)


def test_fusion_with_the_aspect_model_removes_the_aspect_bias():
    """A pass at the atsugi sites' 53 m baseline whose rays see the silhouette's centroid:
    triangulated as they are, the sites' different aspects bias the point by metres; with the
    aspect correction the error is a fraction of that."""
    cam = _cam()
    sites = np.array([[5.83, 130.98, 1.5], [47.25, 164.29, 1.5]])
    t = 1.65e9 + np.arange(0, 14, 1 / 30)
    v = np.array([-12.16, -68.94, -3.67])
    tracks, P = _pass(sites, t, np.array([196.6, 1115.2, 80.2]), v, cam, 38.0, 0.15,
                      np.random.default_rng(1))
    err = {}
    for model in ("none", "jet"):
        cfg = FuseConfig(aspect_model=model, estimate_clock_offsets=False)
        res = fuse_tracks(tracks, ["A", "B"], sites, cfg)
        ft = res.tracks[0]
        truth = P[np.searchsorted(t, ft.t_s).clip(0, len(t) - 1)]
        far = np.max(np.linalg.norm(truth[:, None] - sites, axis=2), 1)
        e = np.linalg.norm(ft.p_enu - truth, axis=1)[far < 500]
        err[model] = float(np.sqrt(np.mean(e ** 2)))
        if model == "jet":
            assert ft.aspect_model == "jet" and ft.aspect_length_m == pytest.approx(38.0, rel=0.05)
    assert err["none"] > 0.5
    assert err["jet"] < 0.4 * err["none"]


def test_aspect_model_config_errors_name_the_key():
    assert FuseConfig().aspect_model == "jet"
    assert FuseConfig.from_dict({"aspect_model": "none"}).aspect_model == "none"
    with pytest.raises(ConfigError, match=r"fuse\.aspect_model.*'jet', 'prop'"):
        FuseConfig.from_dict({"aspect_model": "glider"}, "survey.toml")


def test_no_correction_when_hovering_or_for_an_implausible_length():
    """A hovering aircraft has no known nose direction, and a length the blobs imply outside
    3-90 m is not one aircraft's: the rays are left as they are."""
    cam = _cam()
    sites = [np.zeros(3), np.array([41.0, 33.0, 0.0])]
    t = np.arange(0, 3, 1 / 30)
    tracks, P = _pass(sites, t, np.array([200.0, 400.0, 80.0]), np.array([-12.0, -69.0, -3.7]),
                      cam, 38.0, 0.0, np.random.default_rng(0))
    slow = np.tile([0.5, 2.0, 0.0], (len(t), 1))
    rays, length_m = aspect_corrected_rays("jet", tracks, sites, [P, P], [slow, slow],
                                           [np.ones(len(t), bool)] * 2)
    assert np.isfinite(length_m)
    for r, tr in zip(rays, tracks):
        assert np.array_equal(r, tr.rays_enu)
    V = np.tile([-12.0, -69.0, -3.7], (len(t), 1))
    huge = [RayTrack(tr.site, tr.track_id, tr.t_s, tr.rays_enu, tr.sigma_rad,
                     area_px=tr.area_px * 20.0, camera=cam) for tr in tracks]
    rays, length_m = aspect_corrected_rays("jet", huge, sites, [P, P], [V, V],
                                           [np.ones(len(t), bool)] * 2)
    assert np.isnan(length_m)
    for r, tr in zip(rays, huge):
        assert np.array_equal(r, tr.rays_enu)
