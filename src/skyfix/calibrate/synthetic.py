"""Synthetic calibration data with known truth, for tests, benchmarks and trying the tools.

Everything takes a seed and returns plain arrays or the calibrate module's own types.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial.transform import Rotation

from skyfix.calibrate.checkerboard import CornerSet, board_points
from skyfix.calibrate.markers import Markers
from skyfix.camera import Camera, LensModel
from skyfix.frames import Geodetic, az_el_to_unit_enu, enu_to_geodetic

__all__ = ["marker_set", "corner_set", "straight_pass", "sun_track", "star_field",
           "install_error_camera"]

PAPER_ELEVATIONS_DEG = tuple(float(e) for e in range(90, -21, -10))  # 12 markers


def marker_set(lens: LensModel, *, n_rotations: int = 6, noise_px: float = 0.1,
               elevations_deg=PAPER_ELEVATIONS_DEG, heading_jitter_deg: float = 1.0,
               seed: int = 0) -> Markers:
    """The paper's experiment: one vertical line of markers, the camera turned in
    ``360 / n_rotations`` degree steps (with a jitter), pixel noise added."""
    rng = np.random.default_rng(seed)
    el = np.asarray(elevations_deg, float)
    u_all, v_all, e_all, r_all = [], [], [], []
    for r in range(n_rotations):
        heading = 360.0 / n_rotations * r + rng.normal(0, heading_jitter_deg)
        cam = Camera(lens, heading_deg=heading)
        u, v = cam.enu_to_pixel(az_el_to_unit_enu(np.zeros(el.size), np.radians(el)))
        u_all.append(u + rng.normal(0, noise_px, u.size))
        v_all.append(v + rng.normal(0, noise_px, v.size))
        e_all.append(el)
        r_all.append(np.full(el.size, str(r)))
    n = el.size * n_rotations
    return Markers(np.concatenate(u_all), np.concatenate(v_all), np.concatenate(e_all),
                   np.full(n, np.nan), np.concatenate(r_all))


def corner_set(lens: LensModel, *, n_views: int = 10, theta_range_deg=(0.0, 70.0),
               board=(9, 6), square_m: float = 0.04, distance_m: float = 0.6,
               noise_px: float = 0.1, image_size=(960, 960), seed: int = 0) -> CornerSet:
    """Checkerboard corner views through ``lens``: the board's centre at a random angle
    off axis within ``theta_range_deg``, roughly facing the lens, randomly turned."""
    rng = np.random.default_rng(seed)
    grid = board_points(*board, square_m)
    g0 = grid - grid.mean(0)
    obj, img = [], []
    while len(obj) < n_views:
        th = math.radians(rng.uniform(*theta_range_deg))
        ph = rng.uniform(0, 2 * math.pi)
        centre = distance_m * np.array([math.sin(th) * math.cos(ph),
                                        math.sin(th) * math.sin(ph), math.cos(th)])
        R_face = Rotation.align_vectors([-centre / distance_m], [[0.0, 0.0, 1.0]])[0]
        R = Rotation.from_rotvec(rng.normal(0, 0.35, 3)) * R_face
        X = g0 @ R.as_matrix().T + centre
        th_pts = np.degrees(np.arctan2(np.hypot(X[:, 0], X[:, 1]), X[:, 2]))
        if th_pts.max() > lens.max_theta_deg:
            continue
        u, v = lens.ray_to_pixel(X)
        obj.append(grid.copy())
        img.append(np.c_[u, v] + rng.normal(0, noise_px, (u.size, 2)))
    return CornerSet(obj, img, image_size=tuple(image_size))


def install_error_camera(camera: Camera, *, heading_deg: float = 2.0, tilt_deg: float = 1.5,
                         tilt_azimuth_deg: float = 200.0, center_dx_px: float = 4.0,
                         center_dy_px: float = 0.0) -> Camera:
    """The camera as installed: ``camera`` (as written) with the issue's installation
    errors applied (heading off, tilted, lens centre moved)."""
    lens = camera.lens.with_center(camera.lens.cx_px + center_dx_px,
                                   camera.lens.cy_px + center_dy_px)
    return Camera(lens, camera.width_px, camera.height_px,
                  heading_deg=camera.heading_deg + heading_deg, tilt_deg=tilt_deg,
                  tilt_azimuth_deg=tilt_azimuth_deg)


def straight_pass(site: Geodetic, *, start_enu_m=(400.0, -2500.0, 450.0),
                  heading_deg: float = 10.0, speed_mps: float = 70.0,
                  climb_mps: float = -3.0, duration_s: float = 70.0, adsb_rate_hz: float = 1.0,
                  adsb_noise_m: float = 3.0, alt_step_m: float = 7.62, seed: int = 0):
    """A straight aircraft pass in the site's ENU and its ADS-B record.

    Returns ``(position_enu(t_s) -> (N, 3), adsb)`` where ``adsb`` is a dict of arrays
    ``t_s, lat_deg, lon_deg, alt_m`` (positions with horizontal noise and the altitude in
    25-ft steps, as ADS-B reports it). Times are seconds from the pass start.
    """
    rng = np.random.default_rng(seed)
    h = math.radians(heading_deg)
    p0 = np.asarray(start_enu_m, float)
    vel = np.array([speed_mps * math.sin(h), speed_mps * math.cos(h), climb_mps])

    def position(t_s):
        return p0 + np.asarray(t_s, float)[..., None] * vel

    ta = np.arange(0.0, duration_s + 1e-9, 1.0 / adsb_rate_hz)
    p = position(ta)
    p[:, :2] += rng.normal(0, adsb_noise_m, (ta.size, 2))
    lat, lon, alt = enu_to_geodetic(p, site)
    if alt_step_m:
        alt = np.round(alt / alt_step_m) * alt_step_m
    return position, {"t_s": ta, "lat_deg": lat, "lon_deg": lon, "alt_m": alt}


def sun_track(site: Geodetic, day_start_unix_s: float, *, step_s: float = 120.0,
              min_elevation_deg: float = 5.0):
    """Times (s) of one day at ``step_s`` when the sun is above ``min_elevation_deg``, and
    its ENU directions (N, 3)."""
    from skyfix.calibrate.orientation import sun_direction_enu

    t = day_start_unix_s + np.arange(0.0, 86400.0, step_s)
    d = sun_direction_enu(t, site)
    up = d[:, 2] > math.sin(math.radians(min_elevation_deg))
    return t[up], d[up]


def star_field(site: Geodetic, t_unix_s: float, camera: Camera, *, mag_limit: float = 3.0,
               noise_px: float = 0.2, n_spurious: int = 5, seed: int = 0):
    """Pixel positions of catalogue stars seen by ``camera`` at one time, with noise, plus
    ``n_spurious`` random points (aircraft lights, satellites). Returns (u, v, names) with
    name '' for spurious points, shuffled."""
    from skyfix.calibrate.orientation import star_catalogue, star_direction_enu

    rng = np.random.default_rng(seed)
    names = np.asarray(star_catalogue())
    d, mag = star_direction_enu(names, t_unix_s, site)
    vis = (mag <= mag_limit) & camera.in_view(d) & (d[:, 2] > math.sin(math.radians(5.0)))
    u, v = camera.enu_to_pixel(d[vis])
    u = u + rng.normal(0, noise_px, u.size)
    v = v + rng.normal(0, noise_px, v.size)
    W, H = camera.width_px, camera.height_px
    su = rng.uniform(0.3 * W, 0.7 * W, n_spurious)
    sv = rng.uniform(0.3 * H, 0.7 * H, n_spurious)
    nm = np.concatenate([names[vis], np.full(n_spurious, "")])
    uu, vv = np.concatenate([u, su]), np.concatenate([v, sv])
    order = rng.permutation(uu.size)
    return uu[order], vv[order], nm[order]
