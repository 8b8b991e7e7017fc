"""Markers: the paper's section-4 method and the Kannala-Brandt fit, on known lenses."""

import json
import math

import numpy as np
import pytest

from skyfix.calibrate.markers import (Markers, calibration_json, fit_kannala_brandt_markers,
                                      paper_calibration, plot_figure11, read_markers_csv)
from skyfix.calibrate.synthetic import PAPER_ELEVATIONS_DEG, marker_set
from skyfix.camera import Camera, Equidistant, KannalaBrandt
from skyfix.errors import DataError
from skyfix.frames import az_el_to_unit_enu

# a distorted equidistant lens: about the paper's 4.8 px/deg, steps growing off axis
TRUE_KB = KannalaBrandt(275.4, 275.4, 481.3, 478.6, (0.02, -0.004, 0.0003, 0.0),
                        max_theta_deg=110)


def _radius(lens, theta_deg):
    th = np.radians(np.asarray(theta_deg, float))
    d = np.stack([np.sin(th), np.zeros_like(th), np.cos(th)], -1)
    u, v = lens.ray_to_pixel(d)
    return np.hypot(u - lens.cx_px, v - lens.cy_px)


def test_paper_numbers_mean_step_48_07_gives_p_ave_4_807():
    # steps shaped like Figure 11 (smaller above 50 deg, larger below, 10->0 off), mean 48.07
    steps = np.array([46.9, 47.1, 47.3, 47.6, 47.9, 48.6, 48.9, 49.2, 47.0, 49.4, 48.87])
    steps += 48.07 - steps.mean()
    R = np.concatenate([[0.0], np.cumsum(steps)])
    el = np.array(PAPER_ELEVATIONS_DEG)
    rows = []
    for r in range(6):
        a = math.radians(60 * r)
        rows.append((480 + R * math.sin(a), 480 - R * math.cos(a), el, np.full(12, str(r))))
    u, v, e, rot = (np.concatenate(x) for x in zip(*rows))
    cal = paper_calibration(Markers(u, v, e, np.full(u.size, np.nan), rot))
    assert cal.p_ave_px_per_deg == pytest.approx(4.807, abs=1e-9)
    assert cal.mean_step_px == pytest.approx(48.07, abs=1e-9)
    got = [s["pixel_distance_px"] for s in cal.steps]
    np.testing.assert_allclose(got, steps, atol=1e-9)
    np.testing.assert_allclose([s["difference_px"] for s in cal.steps], steps - 48.07, atol=1e-9)
    assert [(s["from_deg"], s["to_deg"]) for s in cal.steps][0] == (90.0, 80.0)
    assert cal.steps[-1]["to_deg"] == -20.0
    # the corrected equidistant lens maps every marker's pixel radius back to its angle
    assert cal.rms_residual_deg < 1e-9


def test_distorted_lens_reproduces_p_ave_and_table():
    m = marker_set(TRUE_KB, noise_px=0.0, seed=1)
    cal = paper_calibration(m)
    r = _radius(TRUE_KB, 90.0 - np.array(PAPER_ELEVATIONS_DEG))
    # collinear radial markers: mean step per degree = r(110 deg) / 110
    assert cal.p_ave_px_per_deg == pytest.approx(r[-1] / 110.0, rel=1e-9)
    np.testing.assert_allclose([s["pixel_distance_px"] for s in cal.steps], np.diff(r),
                               atol=1e-6)
    assert cal.max_rotation_deviation_px < 1e-6
    # the paper-model lens (p_ave + corrections) reproduces the truth at the markers
    th = np.radians(90.0 - np.array(PAPER_ELEVATIONS_DEG))
    d = np.stack([np.sin(th), 0 * th, np.cos(th)], -1)
    np.testing.assert_allclose(_radius(cal.lens, np.degrees(th)), r, atol=1e-6)
    # and, as an Equidistant with theta_correction, it round-trips pixels <-> rays
    u, v = cal.lens.ray_to_pixel(d)
    np.testing.assert_allclose(cal.lens.pixel_to_ray(u, v), d, atol=1e-9)


def test_paper_table_with_noise_and_kb_fit_rms_below_0_2_px():
    m = marker_set(TRUE_KB, noise_px=0.1, seed=2)
    cal = paper_calibration(m)
    r = _radius(TRUE_KB, 90.0 - np.array(PAPER_ELEVATIONS_DEG))
    assert cal.p_ave_px_per_deg == pytest.approx(r[-1] / 110.0, abs=0.005)
    np.testing.assert_allclose([s["pixel_distance_px"] for s in cal.steps], np.diff(r), atol=0.2)
    fit = fit_kannala_brandt_markers(m)
    assert fit.rms_px <= 0.2
    # the fitted lens agrees with the truth over the whole field, not only at the markers
    th = np.linspace(0, 110, 45)
    assert np.max(np.abs(_radius(fit.lens, th) - _radius(TRUE_KB, th))) < 0.3
    assert fit.lens.cx_px == pytest.approx(TRUE_KB.cx_px, abs=0.2)
    assert fit.lens.cy_px == pytest.approx(TRUE_KB.cy_px, abs=0.2)
    assert 0 < fit.sigmas["f_px"] < 1.0
    assert len(fit.headings_deg) == 6


def test_kb_fit_equidistant_truth_with_azimuths():
    # markers on two walls (azimuth known) from an ideal equidistant lens
    lens = Equidistant(4.807, 480.0, 480.0, max_theta_deg=110)
    rng = np.random.default_rng(3)
    rows = []
    for r in range(3):
        cam = Camera(lens, heading_deg=120 * r + 0.5)
        for az in (0.0, 90.0):
            el = np.array(PAPER_ELEVATIONS_DEG[1:])
            u, v = cam.enu_to_pixel(az_el_to_unit_enu(np.radians(np.full(el.size, az)),
                                                      np.radians(el)))
            rows.append((u + rng.normal(0, 0.05, u.size), v + rng.normal(0, 0.05, u.size), el,
                         np.full(el.size, az), np.full(el.size, str(r))))
        u, v = cam.enu_to_pixel(np.array([[0.0, 0.0, 1.0]]))
        rows.append((u, v, np.array([90.0]), np.array([np.nan]), np.array([str(r)])))
    u, v, e, a, rot = (np.concatenate(x) for x in zip(*rows))
    fit = fit_kannala_brandt_markers(Markers(u, v, e, a, rot))
    assert fit.rms_px < 0.12
    assert fit.lens.fx == pytest.approx(4.807 * 180 / math.pi, rel=2e-3)
    for r in range(3):
        assert fit.headings_deg[str(r)] == pytest.approx(120 * r + 0.5, abs=0.05)


def test_csv_outputs_and_figure(tmp_path):
    m = marker_set(TRUE_KB, noise_px=0.1, seed=4)
    p = tmp_path / "markers.csv"
    with p.open("w") as fh:
        fh.write("u_px,v_px,elevation_deg,rotation\n")
        for a, b, e, r in zip(m.u_px, m.v_px, m.elevation_deg, m.rotation):
            fh.write(f"{a:.4f},{b:.4f},{e:g},{r}\n")
    m2 = read_markers_csv(p)
    assert m2.u_px.size == 72 and set(m2.rotation) == {str(i) for i in range(6)}
    cal = paper_calibration(m2)
    fit = fit_kannala_brandt_markers(m2)
    rec = calibration_json(cal, fit, m2)
    text = json.dumps(rec)
    back = json.loads(text)
    assert back["p_ave_px_per_deg"] == pytest.approx(cal.p_ave_px_per_deg)
    assert {"from_deg", "to_deg", "pixel_distance_px"} <= set(back["steps"][0])
    assert len(back["steps"]) == 11 and len(back["residuals"]) == 72
    png = plot_figure11(cal, tmp_path / "fig.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize("body,line,words", [
    ("u_px,v_px,elevation_deg\n1,2,3\n1,2,3\n1,2,3\n", 1, "missing column"),
    ("u_px,v_px,elevation_deg,rotation\n1,2,90,a\n1,x,80,a\n1,2,70,a\n", 3, "must be a number"),
    ("u_px,v_px,elevation_deg,rotation\n1,2,90,a\n1,2,95,a\n1,2,70,a\n", 3, "[-90, 90]"),
    ("u_px,v_px,elevation_deg,rotation\n1,2,90,a\n1,2\n1,2,70,a\n", 3, "expected 4 fields"),
])
def test_bad_csv_names_file_and_line(tmp_path, body, line, words):
    p = tmp_path / "bad.csv"
    p.write_text(body)
    with pytest.raises(DataError) as ei:
        read_markers_csv(p)
    assert ei.value.line == line
    assert str(p) in str(ei.value) and words in str(ei.value)


def test_missing_axis_marker_is_a_clear_error():
    m = marker_set(TRUE_KB, noise_px=0.0, seed=5)
    keep = m.elevation_deg < 90
    m2 = Markers(m.u_px[keep], m.v_px[keep], m.elevation_deg[keep], m.azimuth_deg[keep],
                 m.rotation[keep])
    with pytest.raises(DataError, match="90-degree"):
        paper_calibration(m2)
    # with the centre given, the table is the same as with the axis markers
    cal = paper_calibration(m2, center_px=(TRUE_KB.cx_px, TRUE_KB.cy_px))
    assert cal.p_ave_px_per_deg == pytest.approx(paper_calibration(m).p_ave_px_per_deg,
                                                 rel=1e-9)


def test_kb_fit_from_rendered_marker_images():
    """Simulated marker images (Gaussian dots through the true lens, sensor noise): markers
    found by centroiding, then the fit; reprojection RMS <= 0.2 px."""
    from skyfix.calibrate.markers import concat_markers, markers_from_image

    rng = np.random.default_rng(8)
    el = np.array(PAPER_ELEVATIONS_DEG)
    N = 1120  # the 220-degree circle at ~4.9 px/deg is ~1090 px wide
    lens = KannalaBrandt(275.4, 275.4, 559.3, 561.6, TRUE_KB.k, max_theta_deg=110)
    yy, xx = np.mgrid[0:N, 0:N]
    parts = []
    for r in range(6):
        cam = Camera(lens, N, N, heading_deg=60 * r + rng.normal(0, 1))
        u, v = cam.enu_to_pixel(az_el_to_unit_enu(np.zeros(el.size), np.radians(el)))
        img = rng.normal(30, 2, (N, N))
        for a, b in zip(u, v):
            sl = (slice(int(b) - 8, int(b) + 9), slice(int(a) - 8, int(a) + 9))
            img[sl] += 150 * np.exp(-((xx[sl] - a) ** 2 + (yy[sl] - b) ** 2) / (2 * 1.3 ** 2))
        g = np.clip(img, 0, 255).astype(np.uint8)
        parts.append(markers_from_image(g, el, str(r)))
    m = concat_markers(parts)
    fit = fit_kannala_brandt_markers(m)
    assert fit.rms_px <= 0.2
    th = np.linspace(0, 110, 45)
    assert np.max(np.abs(_radius(fit.lens, th) - _radius(lens, th))) < 0.3
    assert fit.lens.cx_px == pytest.approx(lens.cx_px, abs=0.1)
