"""End-to-end calibration experiment on synthetic rays: does locating with the recovered
calibration match locating with the true one?

Sites with the issue's installation errors (heading, tilt, centre) see an ADS-B-recorded
calibration pass; each site's orientation is fitted from it (centre from the lens circle,
:func:`skyfix.calibrate.orientation.fit_orientation`); then a different flight is located
with :func:`skyfix.triangulate.triangulate` three ways: with the true cameras, the cameras as
written (uncalibrated) and the recovered ones. Used by the tests and ``bench/``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from skyfix.calibrate.orientation import adsb_observations, fit_orientation
from skyfix.calibrate.synthetic import install_error_camera, straight_pass
from skyfix.camera import Camera, Equidistant
from skyfix.frames import Geodetic, enu_to_geodetic
from skyfix.triangulate import triangulate

__all__ = ["LocateExperiment", "locate_experiment"]


@dataclass
class LocateExperiment:
    rms_true_m: float
    rms_written_m: float
    rms_recovered_m: float
    heading_err_deg: list
    tilt_err_deg: list

    @property
    def ratio(self) -> float:
        return self.rms_recovered_m / self.rms_true_m


def locate_experiment(seed: int = 0, *, noise_px: float = 0.5, adsb_noise_m: float = 3.0,
                      lens_circle_sigma_px: float = 0.04,
                      center_prior_sigma_px: float = 0.2) -> LocateExperiment:
    """One trial. ``lens_circle_sigma_px``: the lens circle's actual error (0.04 px measured on
    simulator frames); ``center_prior_sigma_px``: the sigma the fit is told (the CLI's
    default). Each site starts from the written camera (centre 4 px off, heading 0, level)."""
    rng = np.random.default_rng(seed)
    origin = Geodetic(35.4546, 139.4500, 60.0)
    sites_enu = np.array([[0.0, 0.0, 0.0], [600.0, 150.0, 2.0], [-250.0, 500.0, -1.0]])
    written = Camera(Equidistant(4.807, 479.5, 479.5), 960, 960, heading_deg=0.0)
    errs = [(2.0, 1.5, 200.0, 4.0, 0.0), (-1.5, 1.0, 80.0, -3.0, 2.0), (1.0, 2.0, 320.0, 0.0, -4.0)]
    trues = [install_error_camera(written, heading_deg=h, tilt_deg=t, tilt_azimuth_deg=a,
                                  center_dx_px=dx, center_dy_px=dy) for h, t, a, dx, dy in errs]
    recovered, h_err, t_err = [], [], []
    for k, (s_enu, true) in enumerate(zip(sites_enu, trues)):
        lat, lon, alt = enu_to_geodetic(s_enu, origin)
        site = Geodetic(float(lat), float(lon), float(alt))
        position, adsb = straight_pass(site, adsb_noise_m=adsb_noise_m, seed=seed * 10 + k)
        t = np.arange(3.0, 67.0, 1 / 15)
        p = position(t)
        vis = true.in_view(p)
        u, v = true.enu_to_pixel(p[vis])
        u = u + rng.normal(0, noise_px, u.size)
        v = v + rng.normal(0, noise_px, v.size)
        obs = adsb_observations(t[vis] + 0.2, u, v, adsb["t_s"], adsb["lat_deg"], adsb["lon_deg"],
                                adsb["alt_m"], site, sigma_px=noise_px)
        c = (true.lens.cx_px + rng.normal(0, lens_circle_sigma_px),
             true.lens.cy_px + rng.normal(0, lens_circle_sigma_px))
        fit = fit_orientation(written, [obs], center_prior=(*c, center_prior_sigma_px))
        recovered.append(fit.camera)
        a = math.radians(true.tilt_azimuth_deg)
        h_err.append((fit.params["heading_deg"] - true.heading_deg + 180) % 360 - 180)
        t_err.append(math.hypot(fit.params["tilt_e_deg"] - true.tilt_deg * math.sin(a),
                                fit.params["tilt_n_deg"] - true.tilt_deg * math.cos(a)))
    # a different flight: an approach from the north-east, descending
    tt = np.arange(0.0, 40.0, 0.2)
    P = np.array([1800.0, 2200.0, 420.0]) + tt[:, None] * np.array([-45.0, -55.0, -4.0])
    out = {}
    noise = rng.normal(0, noise_px, (len(trues), tt.size, 2))
    for name, cams in (("true", trues), ("written", [written] * len(trues)),
                       ("recovered", recovered)):
        rays, valid = [], []
        for k, (true, cam) in enumerate(zip(trues, cams)):
            d = P - sites_enu[k]
            u, v = true.enu_to_pixel(d)
            rays.append(cam.pixel_to_ray_enu(u + noise[k, :, 0], v + noise[k, :, 1]))
            valid.append(true.in_view(d))
        rays = np.stack(rays, axis=1)
        valid = np.stack(valid, axis=1)
        sig = 0.5 / (4.807 * 180 / math.pi)
        tri = triangulate(np.broadcast_to(sites_enu, rays.shape), rays, sig, valid)
        ok = np.isfinite(tri.point_enu).all(-1)
        err = np.linalg.norm(tri.point_enu[ok] - P[ok], axis=-1)
        out[name] = float(np.sqrt(np.mean(err ** 2)))
    return LocateExperiment(out["true"], out["written"], out["recovered"], h_err, t_err)
