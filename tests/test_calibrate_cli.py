"""`skyfix calibrate ...` end to end: files written, clear errors without tracebacks."""

import json
import math

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from skyfix.calibrate.checkerboard import write_corners_filestorage
from skyfix.calibrate.synthetic import (corner_set, install_error_camera, marker_set,
                                        straight_pass, sun_track)
from skyfix.camera import Camera, Equidistant, KannalaBrandt, camera_to_toml, load_camera_toml
from skyfix.cli import main
from skyfix.frames import Geodetic

SITE = Geodetic(35.4546, 139.4500, 60.0)
NOMINAL = Camera(Equidistant(4.807, 479.5, 479.5), 960, 960, heading_deg=0.0)
SITE_ARGS = ["--site-lat", str(SITE.lat_deg), "--site-lon", str(SITE.lon_deg),
             "--site-alt", str(SITE.alt_m)]


def _markers_csv(path, m):
    with path.open("w") as fh:
        fh.write("u_px,v_px,elevation_deg,rotation\n")
        for a, b, e, r in zip(m.u_px, m.v_px, m.elevation_deg, m.rotation):
            fh.write(f"{a:.4f},{b:.4f},{e:g},{r}\n")
    return path


def test_markers_cli_writes_calibration_figure_and_camera(tmp_path, capsys):
    lens = KannalaBrandt(275.4, 275.4, 481.3, 478.6, (0.02, -0.004, 0.0003, 0.0),
                         max_theta_deg=110)
    csv = _markers_csv(tmp_path / "markers.csv", marker_set(lens, noise_px=0.1, seed=1))
    out = tmp_path / "cal"
    assert main(["calibrate", "markers", str(csv), "-o", str(out), "--image-size", "960",
                 "960"]) == 0
    rec = json.loads((out / "calibration.json").read_text())
    assert rec["p_ave_px_per_deg"] == pytest.approx(4.97, abs=0.02)
    assert len(rec["steps"]) == 11 and rec["kannala_brandt"]["rms_px"] < 0.2
    assert (out / "figure11.png").stat().st_size > 1000
    cam = load_camera_toml(out / "camera.toml")
    assert isinstance(cam.lens, KannalaBrandt) and cam.lens.cx_px == pytest.approx(481.3, abs=0.2)
    text = capsys.readouterr().out
    assert "p_ave" in text and "90 -> 80" in text
    # the paper's own model as the camera.toml
    assert main(["calibrate", "markers", str(csv), "-o", str(out), "--model", "equidistant",
                 "--image-size", "960", "960"]) == 0
    cam = load_camera_toml(out / "camera.toml")
    assert isinstance(cam.lens, Equidistant) and len(cam.lens.theta_correction) == 12


def test_bad_markers_csv_exits_2_naming_file_and_line(tmp_path, capsys):
    p = tmp_path / "m.csv"
    p.write_text("u_px,v_px,elevation_deg,rotation\n1,2,90,a\n1,2,eighty,a\n3,4,70,a\n")
    assert main(["calibrate", "markers", str(p), "-o", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert f"{p}, line 3" in err and "elevation_deg" in err and "Traceback" not in err


def test_orientation_cli_from_sun_csv(tmp_path, capsys):
    true = install_error_camera(NOMINAL, center_dx_px=0.0)
    t, d = sun_track(SITE, 1653004800.0 - 9 * 3600, step_s=300)
    u, v = true.enu_to_pixel(d)
    sun = tmp_path / "sun.csv"
    sun.write_text("t_unix_s,u_px,v_px\n" + "".join(f"{a},{b},{c}\n" for a, b, c in zip(t, u, v)))
    cam_in = tmp_path / "camera.toml"
    cam_in.write_text(camera_to_toml(NOMINAL))
    cam_out = tmp_path / "camera_fixed.toml"
    assert main(["calibrate", "orientation", "--camera", str(cam_in), *SITE_ARGS, "--sun",
                 str(sun), "--sigma-px", "0.3", "-o", str(cam_out), "--json",
                 str(tmp_path / "fit.json")]) == 0
    got = load_camera_toml(cam_out)
    assert got.heading_deg == pytest.approx(true.heading_deg, abs=0.01)
    assert got.tilt_deg == pytest.approx(true.tilt_deg, abs=0.02)
    rec = json.loads((tmp_path / "fit.json").read_text())
    assert rec["sigmas"]["heading_deg"] > 0
    assert "heading_deg" in capsys.readouterr().out


def test_orientation_cli_from_adsb_pass(tmp_path):
    true = install_error_camera(NOMINAL, center_dx_px=0.0)
    rng = np.random.default_rng(2)
    position, adsb = straight_pass(SITE, seed=2)
    t0 = 1653030000.0
    tt = np.arange(3.0, 67.0, 1 / 15)
    p = position(tt)
    vis = true.in_view(p)
    u, v = true.enu_to_pixel(p[vis])
    # detections of the aircraft plus a bird elsewhere in the image
    det_t = np.concatenate([t0 + tt[vis] + 0.3, t0 + tt[:50]])
    det_u = np.concatenate([u + rng.normal(0, .5, u.size), np.full(50, 200.0)])
    det_v = np.concatenate([v + rng.normal(0, .5, u.size), np.full(50, 700.0)])
    pq.write_table(pa.table({"t_unix_s": det_t, "u_px": det_u, "v_px": det_v}),
                   tmp_path / "det.parquet")
    a = tmp_path / "adsb.csv"
    a.write_text("t_unix_s,lat_deg,lon_deg,alt_m,icao24\n" + "".join(
        f"{t0 + ts},{la},{lo},{al},86d2b1\n" for ts, la, lo, al in
        zip(adsb["t_s"], adsb["lat_deg"], adsb["lon_deg"], adsb["alt_m"])))
    cam_in = tmp_path / "camera.toml"
    cam_in.write_text(camera_to_toml(NOMINAL))
    out = tmp_path / "fixed.toml"
    assert main(["calibrate", "orientation", "--camera", str(cam_in), *SITE_ARGS, "--adsb",
                 str(a), "--detections", str(tmp_path / "det.parquet"), "--sigma-px", "0.5",
                 "--icao", "86D2B1", "-o", str(out)]) == 0
    got = load_camera_toml(out)
    assert got.heading_deg == pytest.approx(true.heading_deg, abs=0.05)
    assert got.tilt_deg == pytest.approx(true.tilt_deg, abs=0.05)


def _adsb_files(tmp_path, true, seed=2):
    rng = np.random.default_rng(seed)
    position, adsb = straight_pass(SITE, seed=seed)
    t0 = 1653030000.0
    tt = np.arange(3.0, 67.0, 1 / 15)
    p = position(tt)
    vis = true.in_view(p)
    u, v = true.enu_to_pixel(p[vis])
    pq.write_table(pa.table({"t_unix_s": t0 + tt[vis] + 0.3, "u_px": u + rng.normal(0, .5, u.size),
                             "v_px": v + rng.normal(0, .5, u.size)}), tmp_path / "det.parquet")
    a = tmp_path / "adsb.csv"
    a.write_text("t_unix_s,lat_deg,lon_deg,alt_m\n" + "".join(
        f"{t0 + ts},{la},{lo},{al}\n" for ts, la, lo, al in
        zip(adsb["t_s"], adsb["lat_deg"], adsb["lon_deg"], adsb["alt_m"])))
    return ["--adsb", str(a), "--detections", str(tmp_path / "det.parquet"), "--sigma-px", "0.5"]


def test_orientation_cli_issue_case_with_lens_circle_prior(tmp_path, capsys):
    # the issue's case: heading 2 deg, tilt 1.5 deg and the lens centre 4 px off camera.toml;
    # the lens circle of an image of the same camera gives the centre prior
    true = install_error_camera(NOMINAL)
    img = np.zeros((960, 960), np.uint8)
    cv2.circle(img, (round(true.lens.cx_px * 16), round(true.lens.cy_px * 16)), 430 * 16, 170,
               -1, lineType=cv2.LINE_AA, shift=4)
    cv2.imwrite(str(tmp_path / "frame.png"), img)
    cam_in = tmp_path / "camera.toml"
    cam_in.write_text(camera_to_toml(NOMINAL))
    out = tmp_path / "fixed.toml"
    assert main(["calibrate", "orientation", "--camera", str(cam_in), *SITE_ARGS,
                 *_adsb_files(tmp_path, true), "--center-from", str(tmp_path / "frame.png"),
                 "-o", str(out), "--json", str(tmp_path / "fit.json")]) == 0
    cap = capsys.readouterr()
    assert "centre prior" in cap.out and "correlation centre/tilt" in cap.out
    assert "cannot separate the lens centre from the tilt" in cap.err   # one straight pass
    got = load_camera_toml(out)
    a = math.radians(true.tilt_azimuth_deg)
    b = math.radians(got.tilt_azimuth_deg)
    d_tilt = math.hypot(got.tilt_deg * math.sin(b) - true.tilt_deg * math.sin(a),
                        got.tilt_deg * math.cos(b) - true.tilt_deg * math.cos(a))
    assert got.heading_deg == pytest.approx(true.heading_deg, abs=0.05)
    assert d_tilt < 0.05
    assert got.lens.cx_px == pytest.approx(true.lens.cx_px, abs=0.3)
    rec = json.loads((tmp_path / "fit.json").read_text())
    assert rec["separability"]["canonical_correlation"] > 0.95
    assert rec["sigmas"]["cx_px"] > 0 and "cx_px:tilt_e_deg" in rec["correlation_center_tilt"]
    # the same with the centre given by hand; a malformed prior is a clear error
    assert main(["calibrate", "orientation", "--camera", str(cam_in), *SITE_ARGS,
                 *_adsb_files(tmp_path, true), "--center-prior", "483.5,479.5,0.2",
                 "-o", str(out)]) == 0
    assert load_camera_toml(out).heading_deg == pytest.approx(true.heading_deg, abs=0.05)
    capsys.readouterr()
    assert main(["calibrate", "orientation", "--camera", str(cam_in), *SITE_ARGS,
                 *_adsb_files(tmp_path, true), "--center-prior", "483.5,479.5"]) == 2
    assert "--center-prior" in capsys.readouterr().err


def _survey_with_video(tmp_path, frame):
    from skyfix.survey import write_frames_csv
    from skyfix.video import VideoWriter

    (tmp_path / "A").mkdir()
    (tmp_path / "A" / "camera.toml").write_text(camera_to_toml(NOMINAL))
    w = VideoWriter(tmp_path / "A" / "seg-0001.mp4", 960, 960, fps=10.0)
    for _ in range(5):
        w.write(frame)
    w.close()
    write_frames_csv(tmp_path / "A" / "seg-0001.frames.csv", 1653030000.0 + np.arange(5) / 10)
    (tmp_path / "survey.toml").write_text(
        f'name = "t"\n[origin]\nlat_deg = {SITE.lat_deg}\nlon_deg = {SITE.lon_deg}\n'
        f'alt_m = {SITE.alt_m}\n[[sites]]\nname = "A"\nlat_deg = {SITE.lat_deg}\n'
        f'lon_deg = {SITE.lon_deg}\nalt_m = {SITE.alt_m}\ncamera = "A/camera.toml"\n'
        'videos = ["A/seg-*.mp4"]\n')
    return ["--survey", str(tmp_path / "survey.toml"), "--site", "A"]


def test_orientation_cli_finds_the_centre_prior_in_the_sites_video(tmp_path, capsys):
    true = install_error_camera(NOMINAL)
    img = np.zeros((960, 960, 3), np.uint8)
    cv2.circle(img, (round(true.lens.cx_px * 16), round(true.lens.cy_px * 16)), 430 * 16,
               (170, 170, 170), -1, lineType=cv2.LINE_AA, shift=4)
    site = _survey_with_video(tmp_path, img)
    out = tmp_path / "fixed.toml"
    assert main(["calibrate", "orientation", "--camera", str(tmp_path / "A" / "camera.toml"),
                 *site, *_adsb_files(tmp_path, true), "-o", str(out)]) == 0
    assert "lens circle of" in capsys.readouterr().out
    got = load_camera_toml(out)
    assert got.lens.cx_px == pytest.approx(true.lens.cx_px, abs=0.3)
    assert got.heading_deg == pytest.approx(true.heading_deg, abs=0.05)


def test_orientation_cli_goes_on_without_prior_when_the_video_has_no_rim(tmp_path, capsys):
    true = install_error_camera(NOMINAL, center_dx_px=0.0)
    site = _survey_with_video(tmp_path, np.full((960, 960, 3), 90, np.uint8))  # no surround
    out = tmp_path / "fixed.toml"
    assert main(["calibrate", "orientation", "--camera", str(tmp_path / "A" / "camera.toml"),
                 *site, *_adsb_files(tmp_path, true), "-o", str(out)]) == 0
    text = capsys.readouterr().out
    assert "no centre prior from" in text and "held fixed" in text
    assert load_camera_toml(out).lens.cx_px == NOMINAL.lens.cx_px


def test_orientation_cli_prefers_the_detect_stages_lens_circle_to_decoding(tmp_path, capsys):
    from skyfix.detect.lens_circle import LensCircle, write_lens_circle_json

    true = install_error_camera(NOMINAL)
    # the survey's video has no rim: decoding it would give no prior; detect's
    # lens_circle.json beside the detections has the true centre and must be used instead
    site = _survey_with_video(tmp_path, np.full((960, 960, 3), 90, np.uint8))
    obs = _adsb_files(tmp_path, true)
    write_lens_circle_json(tmp_path / "lens_circle.json",
                           LensCircle(true.lens.cx_px, true.lens.cy_px, 430.0, 0.1, "edge-fit", 400))
    out = tmp_path / "fixed.toml"
    assert main(["calibrate", "orientation", "--camera", str(tmp_path / "A" / "camera.toml"),
                 *site, *obs, "-o", str(out)]) == 0
    text = capsys.readouterr().out
    assert "lens circle in" in text and "no centre prior from" not in text
    got = load_camera_toml(out)
    assert got.lens.cx_px == pytest.approx(true.lens.cx_px, abs=0.3)
    assert got.heading_deg == pytest.approx(true.heading_deg, abs=0.05)


def test_orientation_cli_needs_a_site_and_observations(tmp_path, capsys):
    cam_in = tmp_path / "camera.toml"
    cam_in.write_text(camera_to_toml(NOMINAL))
    assert main(["calibrate", "orientation", "--camera", str(cam_in)]) == 2
    assert "site position" in capsys.readouterr().err
    assert main(["calibrate", "orientation", "--camera", str(cam_in), *SITE_ARGS]) == 2
    assert "no observations" in capsys.readouterr().err


def test_checkerboard_cli_from_corner_file(tmp_path, capsys):
    lens = KannalaBrandt(300.0, 301.0, 479.5, 481.0, (0.05, -0.01, 0.002, -0.0002),
                         max_theta_deg=75)
    cs = corner_set(lens, n_views=6, theta_range_deg=(0, 60), seed=3)
    f = write_corners_filestorage(cs, tmp_path / "corners.yml")
    out = tmp_path / "cb"
    assert main(["calibrate", "checkerboard", "--corners", str(f), "-o", str(out)]) == 0
    rec = json.loads((out / "checkerboard.json").read_text())
    assert rec["method"] == "opencv" and rec["rms_px"] < 0.2 and rec["cv_rms_px"] is not None
    cam = load_camera_toml(out / "camera.toml")
    assert cam.lens.fx == pytest.approx(300.0, abs=2.0)
    assert "held-out" in capsys.readouterr().out
    assert main(["calibrate", "checkerboard", "-o", str(out)]) == 2


def test_center_cli_updates_camera_toml(tmp_path, capsys):
    img = np.zeros((480, 640), np.uint8)
    cv2.circle(img, (333, 241), 200, 180, -1, lineType=cv2.LINE_AA)
    p = tmp_path / "sky.png"
    cv2.imwrite(str(p), img)
    cam = tmp_path / "camera.toml"
    cam.write_text(camera_to_toml(Camera(Equidistant(4.807, 320.0, 240.0), 640, 480)))
    assert main(["calibrate", "center", str(p), "--camera", str(cam), "--write"]) == 0
    got = load_camera_toml(cam)
    assert got.lens.cx_px == pytest.approx(333.0, abs=0.5)
    assert got.lens.cy_px == pytest.approx(241.0, abs=0.5)
    assert "residual" in capsys.readouterr().out
    assert main(["calibrate", "center", str(p), "--write"]) == 2


def test_check_cli_exit_code_flags_bumped_camera(tmp_path, capsys):
    from test_calibrate_check import build_run

    out, survey = build_run(tmp_path, {"C": -1.5})
    rc = main(["calibrate", "check", str(out), "--survey", str(survey.path), "--json",
               str(tmp_path / "check.json")])
    assert rc == 1
    text = capsys.readouterr().out
    assert "BUMPED?" in text and "C " in text
    rec = json.loads((tmp_path / "check.json").read_text())
    flagged = [s["site"] for s in rec["sites"] if s["flagged"]]
    assert flagged == ["C"]
