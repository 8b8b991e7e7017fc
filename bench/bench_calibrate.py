"""Benchmark the calibration tools against the measured targets of issue 8.

* orientation (heading 2 deg off, tilt 1.5 deg, centre 4 px off) from one ADS-B pass, a
  day's sun track and three night images of stars: recovered heading and tilt errors over
  many seeds (target: within 0.05 deg);
* markers: Kannala-Brandt reprojection RMS with 0.1 px marker noise (target <= 0.2 px);
* checkerboard: RMS, held-out RMS and time, 150-degree lens (OpenCV) and 220-degree (own);
* locating with the recovered calibration vs the true one (target: within 20%).

Run: ``OMP_NUM_THREADS=1 python bench/bench_calibrate.py [--seeds N]``.
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from skyfix.calibrate.checkerboard import calibrate_checkerboard  # noqa: E402
from skyfix.calibrate.experiment import locate_experiment  # noqa: E402
from skyfix.calibrate.markers import fit_kannala_brandt_markers  # noqa: E402
from skyfix.calibrate.orientation import (adsb_observations, fit_orientation,  # noqa: E402
                                          match_stars, sun_observations)
from skyfix.calibrate.synthetic import (corner_set, install_error_camera,  # noqa: E402
                                        marker_set, star_field, straight_pass, sun_track)
from skyfix.camera import Camera, Equidistant, KannalaBrandt  # noqa: E402
from skyfix.frames import Geodetic  # noqa: E402

SITE = Geodetic(35.4546, 139.4500, 60.0)
DAY0 = 1653004800.0 - 9 * 3600
NOMINAL = Camera(Equidistant(4.807, 479.5, 479.5), 960, 960, heading_deg=0.0)
TRUE = install_error_camera(NOMINAL)


def errs(fit):
    a = math.radians(TRUE.tilt_azimuth_deg)
    dh = (fit.params["heading_deg"] - TRUE.heading_deg + 180) % 360 - 180
    dt = math.hypot(fit.params["tilt_e_deg"] - TRUE.tilt_deg * math.sin(a),
                    fit.params["tilt_n_deg"] - TRUE.tilt_deg * math.cos(a))
    return abs(dh), dt, fit.sigmas["heading_deg"], fit.sigmas.get("tilt_deg", math.nan)


def lens_circle_prior(rng, prior_sigma, error_px=0.04):
    """The centre prior as the workflow makes it: the lens circle (measured at 0.04 px from
    simulator frames) with the stated sigma; the start camera keeps the written centre (4 px
    off)."""
    return (TRUE.lens.cx_px + rng.normal(0, error_px), TRUE.lens.cy_px + rng.normal(0, error_px),
            prior_sigma)


def _fit(obs, rng, prior_sigma):
    """prior_sigma: float (rim prior), None (centre free, no prior)."""
    if prior_sigma is None:
        return fit_orientation(NOMINAL, obs, fit_center=True)
    return fit_orientation(NOMINAL, obs, center_prior=lens_circle_prior(rng, prior_sigma))


def adsb_trial(seed, adsb_noise_m=3.0, prior_sigma=0.2):
    rng = np.random.default_rng(seed)
    position, adsb = straight_pass(SITE, adsb_noise_m=adsb_noise_m, seed=seed)
    t = np.arange(3.0, 67.0, 1 / 15)
    p = position(t)
    vis = TRUE.in_view(p)
    u, v = TRUE.enu_to_pixel(p[vis])
    # the CLI's default ADS-B sigmas (10 m horizontal and vertical, 0.05 s timing)
    obs = adsb_observations(t[vis] + 0.4, u + rng.normal(0, .5, u.size),
                            v + rng.normal(0, .5, u.size), adsb["t_s"], adsb["lat_deg"],
                            adsb["lon_deg"], adsb["alt_m"], SITE, sigma_px=0.5)
    return errs(_fit([obs], rng, prior_sigma))


def sun_trial(seed, prior_sigma=0.2, step_s=120.0):
    rng = np.random.default_rng(seed)
    t, d = sun_track(SITE, DAY0, step_s=step_s)
    u, v = TRUE.enu_to_pixel(d)
    obs = sun_observations(t, u + rng.normal(0, .3, u.size), v + rng.normal(0, .3, u.size),
                           SITE, sigma_px=0.3)
    return errs(_fit([obs], rng, prior_sigma))


def star_trial(seed):
    obs = []
    for k, h in enumerate((12.0, 15.0, 18.0)):
        tt = DAY0 + h * 3600
        u, v, _ = star_field(SITE, tt, TRUE, noise_px=0.2, seed=seed * 10 + k)
        st, _ = match_stars(u, v, tt, SITE, NOMINAL, gate_px=40.0)
        obs.append(st)
    return errs(fit_orientation(NOMINAL, obs, fit_center=True))


def summarize(name, rows, t):
    a = np.array(rows)
    within = np.mean((a[:, 0] < 0.05) & (a[:, 1] < 0.05))
    print(f"| {name} | {len(a)} | {np.median(a[:, 0]):.3f} / {np.percentile(a[:, 0], 95):.3f} "
          f"| {np.median(a[:, 1]):.3f} / {np.percentile(a[:, 1], 95):.3f} | "
          f"{np.median(a[:, 2]):.3f} / {np.median(a[:, 3]):.3f} | {100 * within:.0f}% | "
          f"{t / len(a) * 1000:.0f} ms |", flush=True)


RENDERED_SCENARIO = """
# one site with the issue's installation errors, one long aircraft pass
name = "cal_pass960"
start_unix_s = 1653030000.0
duration_s = 50.0
fps = 10.0
width_px = 960
height_px = 960
[origin]
lat_deg = 35.4665
lon_deg = 139.4497
alt_m = 100.0
[sky]
overcast = 0.6
cloud_cover = 0.2
[distractors]
birds = 1
insects = 0
ground = 0
trees = 0
[[sites]]
name = "A"
east_m = 0.0
north_m = 0.0
up_m = 1.5
clock_offset_s = 0.3
[sites.camera]
model = "equidistant"
px_per_deg = 4.807
heading_deg = 0.0
[sites.install_error]
heading_deg = 2.0
tilt_deg = 1.5
tilt_azimuth_deg = 200.0
center_dx_px = 4.0
center_dy_px = 0.0
[[aircraft]]
object_id = 1
kind = "jet"
wingspan_m = 34.0
contrast = 0.5
[aircraft.path]
type = "level"
start_enu_m = [400.0, -1700.0, 400.0]
heading_deg = 10.0
speed_mps = 70.0
climb_mps = -2.0
"""


def rendered(workdir):
    """skyfix simulate -> skyfix detect -> orientation from ADS-B made from the truth.

    An existing simulation and detect run in ``workdir`` are reused."""
    import subprocess
    import sys
    from pathlib import Path

    from skyfix.calibrate._io import read_table
    from skyfix.calibrate.center import lens_center
    from skyfix.calibrate.orientation import gate_observations
    from skyfix.frames import enu_to_geodetic
    from skyfix.simulate import read_truth

    w = Path(workdir)
    w.mkdir(parents=True, exist_ok=True)
    t = time.perf_counter()
    det_path = w / "run" / "detect" / "A" / "seg-0001.parquet"
    if not det_path.is_file():
        (w / "scen.toml").write_text(RENDERED_SCENARIO)
        subprocess.run([sys.executable, "-m", "skyfix", "simulate", str(w / "scen.toml"), "-o",
                        str(w / "sim"), "--seed", "1"], check=True, capture_output=True)
        subprocess.run([sys.executable, "-m", "skyfix", "detect",
                        str(w / "sim" / "survey.toml"), "-o", str(w / "run"), "--no-progress"],
                       check=True, capture_output=True)
    t_sim = time.perf_counter() - t
    truth = read_truth(w / "sim")
    true = truth.cameras["A"]
    tr = truth.trajectories[truth.trajectories.object_id == 1]
    ts = tr.t_unix_s.to_numpy()
    sel = np.searchsorted(ts, np.arange(ts[0], ts[-1], 1.0))
    origin = Geodetic(35.4665, 139.4497, 100.0)
    site = Geodetic(*[float(x) for x in enu_to_geodetic(
        np.asarray(truth.site_positions_enu()["A"], float), origin)])
    det = read_table(det_path, ("t_unix_s", "u_px", "v_px"))
    written = Camera(Equidistant(4.807, 479.5, 479.5), 960, 960)
    circle = lens_center(w / "sim" / "A" / "seg-0001.mp4")
    print(f"\nrendered scene (skyfix simulate 960x960 4.807 px/deg, 50 s at 10 fps, jet pass "
          f"400 m abeam; skyfix detect; {len(det['u_px'])} detections; {t_sim:.0f} s); lens "
          f"circle ({circle.cx_px:.2f}, {circle.cy_px:.2f}) ({circle.method}), true centre "
          f"({true.lens.cx_px:.2f}, {true.lens.cy_px:.2f}):")
    print("| ADS-B | centre | heading err (deg) | tilt err (deg) | tilt sigma (deg) | data-only "
          "tilt sigma / centre-tilt corr | offset_s (true 0.3) |")
    print("|---|---|---|---|---|---|---|")
    for noise in (0.0, 3.0):
        rng = np.random.default_rng(0)
        p = tr[["east_m", "north_m", "up_m"]].to_numpy()[sel]
        p = p + np.c_[rng.normal(0, noise, (sel.size, 2)), np.zeros(sel.size)]
        lat, lon, alt = enu_to_geodetic(p, origin)
        if noise:
            alt = np.round(alt / 7.62) * 7.62
        obs = adsb_observations(det["t_unix_s"], det["u_px"], det["v_px"], ts[sel], lat, lon,
                                alt, site, sigma_px=0.5, sigma_pos_m=max(noise, 1.0),
                                sigma_alt_m=max(noise, 1.0))
        ob = gate_observations(obs, written, 80.0)
        for label, kw in (
                ("rim prior (calibrate center) +-0.2 px",
                 dict(center_prior=(circle.cx_px, circle.cy_px, 0.2))),
                ("rim prior +-1 px", dict(center_prior=(circle.cx_px, circle.cy_px, 1.0))),
                ("written (4 px off), free, no prior", dict(fit_center=True))):
            fit = fit_orientation(written, [ob], **kw)
            a = math.radians(true.tilt_azimuth_deg)
            dh = fit.params["heading_deg"] - true.heading_deg
            dt = math.hypot(fit.params["tilt_e_deg"] - true.tilt_deg * math.sin(a),
                            fit.params["tilt_n_deg"] - true.tilt_deg * math.cos(a))
            sep = fit.extra["separability"]
            print(f"| {noise:g} m | {label} | {dh:+.3f} (sigma {fit.sigmas['heading_deg']:.3f})"
                  f" | {dt:.3f} | {fit.sigmas['tilt_deg']:.3f} | "
                  f"{sep['tilt_sigma_data_only_deg']:.2f} / {sep['canonical_correlation']:.3f} "
                  f"| {fit.params['offset_s']:.3f} |", flush=True)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--rendered", help="also run the rendered-scene benchmark in this folder")
    a = ap.parse_args()
    n = a.seeds
    if a.rendered:
        rendered(a.rendered)
    print(f"# {time.strftime('%Y-%m-%d')} {platform.processor() or platform.machine()}, "
          f"{os.cpu_count()} cpus, Python {platform.python_version()}")
    print("| orientation source | trials | heading err median / p95 (deg) | tilt err median / "
          "p95 (deg) | reported sigma heading / tilt (deg) | both < 0.05 | time per fit |")
    print("|---|---|---|---|---|---|---|")
    cases = []
    for ps in (0.1, 0.2, 0.5, 1.0, None):
        label = "centre free, no prior" if ps is None else f"rim prior +-{ps:g} px"
        cases.append((f"ADS-B pass, 3 m noise, {label}",
                      lambda s, ps=ps: adsb_trial(s, prior_sigma=ps)))
    cases.append(("ADS-B pass, 1 m noise, rim prior +-0.2 px", lambda s: adsb_trial(s, 1.0)))
    for ps in (0.1, 0.2, 0.5, None):
        label = "centre free, no prior" if ps is None else f"rim prior +-{ps:g} px"
        cases.append((f"sun, one day, {label}", lambda s, ps=ps: sun_trial(s, ps)))
    for ps in (0.2, None):
        label = "centre free, no prior" if ps is None else f"rim prior +-{ps:g} px"
        cases.append((f"sun, one day every 30 s, {label}",
                      lambda s, ps=ps: sun_trial(s, ps, 30.0)))
    cases.append(("stars, 3 images, centre free", star_trial))
    for name, fn in cases:
        t = time.perf_counter()
        rows = [fn(s) for s in range(n)]
        summarize(name, rows, time.perf_counter() - t)

    kb = KannalaBrandt(275.4, 275.4, 481.3, 478.6, (0.02, -0.004, 0.0003, 0.0),
                       max_theta_deg=110)
    rms = [fit_kannala_brandt_markers(marker_set(kb, noise_px=0.1, seed=s)).rms_px
           for s in range(n)]
    print(f"\nmarkers (72 = 12 x 6 rotations, 0.1 px noise): KB RMS median {np.median(rms):.3f} "
          f"px, max {np.max(rms):.3f} px over {n} seeds")

    for name, lens, rng_deg, fov in (
            ("150-deg lens", KannalaBrandt(300.0, 301.0, 479.5, 481.0,
                                           (0.05, -0.01, 0.002, -0.0002), max_theta_deg=75),
             (0, 65), 150),
            ("220-deg lens", KannalaBrandt(250.0, 250.0, 480.0, 480.0,
                                           (0.02, -0.003, 0.0002, 0.0), max_theta_deg=110),
             (20, 100), 220)):
        cs = corner_set(lens, n_views=12, theta_range_deg=rng_deg, noise_px=0.1, seed=1)
        t = time.perf_counter()
        r = calibrate_checkerboard(cs, method="auto", fov_deg=fov)
        dt = time.perf_counter() - t
        print(f"checkerboard {name}, 12 views x 54 corners, 0.1 px noise: method {r.method}, "
              f"RMS {r.rms_px:.3f} px, held-out {r.cv_rms_px:.3f} px, fx err "
              f"{r.lens.fx - lens.fx:+.3f} px (sigma {r.sigmas['fx']:.3f}), {dt:.1f} s with CV")

    t = time.perf_counter()
    ex = [locate_experiment(s) for s in range(n)]
    ratios = np.array([e.ratio for e in ex])
    print(f"\nlocating, 3 sites, each calibrated from one ADS-B pass (3 m noise): RMS 3-D error "
          f"true cameras median {np.median([e.rms_true_m for e in ex]):.2f} m, written "
          f"(uncalibrated) {np.median([e.rms_written_m for e in ex]):.1f} m, recovered "
          f"{np.median([e.rms_recovered_m for e in ex]):.2f} m; ratio recovered/true median "
          f"{np.median(ratios):.3f}, p90 {np.percentile(ratios, 90):.3f}, max {ratios.max():.3f}, "
          f"within 1.2 in "
          f"{100 * np.mean(ratios <= 1.2):.0f}% of {n} ({time.perf_counter() - t:.0f} s)")


if __name__ == "__main__":
    main()
