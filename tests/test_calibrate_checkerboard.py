"""Checkerboard calibration: OpenCV fisheye where it works, the project's own fit beyond
180 degrees; corner files in OpenCV FileStorage and CSV."""

import numpy as np
import pytest

from skyfix.calibrate.checkerboard import (CornerSet, calibrate_checkerboard, read_corners,
                                           write_corners_filestorage)
from skyfix.calibrate.synthetic import corner_set
from skyfix.camera import KannalaBrandt
from skyfix.errors import DataError

NARROW = KannalaBrandt(300.0, 301.0, 479.5, 481.0, (0.05, -0.01, 0.002, -0.0002),
                       max_theta_deg=75)
WIDE = KannalaBrandt(250.0, 250.0, 480.0, 480.0, (0.02, -0.003, 0.0002, 0.0),
                     max_theta_deg=110)  # a 220-degree lens


def _radial_px(lens, theta_max_deg):
    th = np.radians(np.linspace(0, theta_max_deg, 60))
    d = np.stack([np.sin(th), np.zeros_like(th), np.cos(th)], -1)
    return lens.ray_to_pixel(d)[0] - lens.cx_px  # radial distance along +x, px


@pytest.fixture(scope="module")
def narrow_views():
    return corner_set(NARROW, n_views=10, theta_range_deg=(0, 60), noise_px=0.1, seed=1)


def test_narrow_lens_opencv_and_own_fit_agree_and_recover_truth(narrow_views):
    cv = calibrate_checkerboard(narrow_views, method="opencv", cross_validate=False)
    own = calibrate_checkerboard(narrow_views, method="lsq", cross_validate=True)
    assert cv.method == "opencv" and own.method == "lsq"
    # same model, same data: the same optimum
    for a, b in ((cv.lens.fx, own.lens.fx), (cv.lens.fy, own.lens.fy),
                 (cv.lens.cx_px, own.lens.cx_px), (cv.lens.cy_px, own.lens.cy_px)):
        assert a == pytest.approx(b, abs=0.02)
    np.testing.assert_allclose(_radial_px(cv.lens, 70), _radial_px(own.lens, 70), atol=0.02)
    assert own.rms_px == pytest.approx(cv.rms_px, rel=1e-3)
    # and the truth, within a few sigmas
    assert abs(own.lens.fx - NARROW.fx) < 4 * own.sigmas["fx"] + 0.1
    assert abs(own.lens.cx_px - NARROW.cx_px) < 4 * own.sigmas["cx_px"] + 0.1
    assert np.max(np.abs(_radial_px(own.lens, 65) - _radial_px(NARROW, 65))) < 0.5
    # noise 0.1 px per axis -> 2-D RMS about 0.14; held out is a little worse, not better
    assert 0.1 < own.rms_px < 0.2
    assert own.rms_px <= own.cv_rms_px < 0.25
    assert set(own.cv_per_view_px) == set(narrow_views.names)


def test_auto_uses_opencv_on_a_narrow_lens(narrow_views):
    res = calibrate_checkerboard(narrow_views, method="auto", cross_validate=False)
    assert res.method == "opencv" and res.opencv is not None


def test_220_degree_lens_beyond_opencv():
    cs = corner_set(WIDE, n_views=10, theta_range_deg=(20, 100), noise_px=0.1, seed=2)
    res = calibrate_checkerboard(cs, method="auto", fov_deg=220, cross_validate=True)
    assert res.max_theta_deg > 95.0          # corners behind the lens plane
    assert res.method == "lsq"               # OpenCV could not do it
    assert res.notes and "OpenCV" in res.notes[0]
    assert res.rms_px < 0.2 and res.cv_rms_px < 0.3
    assert abs(res.lens.fx - WIDE.fx) < 4 * res.sigmas["fx"] + 0.1
    assert abs(res.lens.cy_px - WIDE.cy_px) < 4 * res.sigmas["cy_px"] + 0.1
    assert np.max(np.abs(_radial_px(res.lens, 105) - _radial_px(WIDE, 105))) < 0.6
    assert res.lens.max_theta_deg >= 100


def test_overfitting_shows_in_cross_validation():
    # two views cannot pin eight intrinsics: the held-out residual exposes it
    cs = corner_set(NARROW, n_views=3, theta_range_deg=(0, 25), noise_px=0.3, seed=3)
    res = calibrate_checkerboard(cs, method="lsq", cross_validate=True)
    assert res.cv_rms_px > 1.5 * res.rms_px


def test_filestorage_and_csv_round_trip(tmp_path, narrow_views):
    for suffix in (".yml", ".xml"):
        p = write_corners_filestorage(narrow_views, tmp_path / f"corners{suffix}")
        back = read_corners(p)
        assert len(back) == len(narrow_views) and back.image_size == (960, 960)
        np.testing.assert_allclose(back.image_points[3], narrow_views.image_points[3], atol=1e-3)
        np.testing.assert_allclose(back.object_points[3], narrow_views.object_points[3],
                                   atol=1e-6)
    csv = tmp_path / "corners.csv"
    with csv.open("w") as fh:
        fh.write("view,u_px,v_px,x_m,y_m\n")
        for name, o, p in zip(narrow_views.names, narrow_views.object_points,
                              narrow_views.image_points):
            for (x, y, _), (u, v) in zip(o, p):
                fh.write(f"{name},{u:.5f},{v:.5f},{x},{y}\n")
    back = read_corners(csv)
    assert back.names == narrow_views.names
    np.testing.assert_allclose(back.image_points[0], narrow_views.image_points[0], atol=1e-4)


def test_opencv_sample_style_filestorage(tmp_path):
    # OpenCV's calibration sample writes image_points plus board_width/height/square_size
    import cv2

    cs = corner_set(NARROW, n_views=4, board=(9, 6), square_m=0.04, seed=4)
    p = tmp_path / "out_camera_data.yml"
    fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", 960)
    fs.write("image_height", 960)
    fs.write("board_width", 9)
    fs.write("board_height", 6)
    fs.write("square_size", 0.04)
    fs.write("image_points", np.stack(cs.image_points).astype(np.float32))
    fs.release()
    back = read_corners(p)
    np.testing.assert_allclose(back.object_points[2], cs.object_points[2], atol=1e-7)


def test_bad_corner_files(tmp_path):
    p = tmp_path / "c.yml"
    p.write_text("%YAML:1.0\n---\nnframes: 3\n")
    with pytest.raises(DataError, match="image_points"):
        read_corners(p)
    q = tmp_path / "c.csv"
    q.write_text("view,u_px,v_px,x_m,y_m\na,1,2,0,0\na,1,2,0,zz\na,1,1,1,1\na,2,2,2,2\n")
    with pytest.raises(DataError) as ei:
        read_corners(q)
    assert ei.value.line == 3
    with pytest.raises(Exception):
        CornerSet([np.zeros((4, 3))], [np.zeros((5, 2))])


def _pixel_rays(lens, size, ss=2):
    W, H = size
    v, u = np.mgrid[0:H * ss, 0:W * ss]
    return lens.pixel_to_ray((u.ravel() + 0.5) / ss - 0.5, (v.ravel() + 0.5) / ss - 0.5)


def _render_board(d, R, t, board, square_m, size, ss=2):
    """Grey image of a checkerboard (white border) at pose (R, t), from the rays ``d`` of
    every (sub)pixel of the lens."""
    W, H = size
    oB = -R.T @ t                                   # camera centre in the board frame
    bz = d[:, 0] * R[0, 2] + d[:, 1] * R[1, 2] + d[:, 2] * R[2, 2]
    s = -oB[2] / bz
    px = oB[0] + s * (d[:, 0] * R[0, 0] + d[:, 1] * R[1, 0] + d[:, 2] * R[2, 0])
    py = oB[1] + s * (d[:, 0] * R[0, 1] + d[:, 1] * R[1, 1] + d[:, 2] * R[2, 1])
    cols, rows = board
    i, j = np.floor(px / square_m), np.floor(py / square_m)
    inside = (s > 0) & (i >= -1) & (i <= cols - 1) & (j >= -1) & (j <= rows - 1)
    border = (s > 0) & ~inside & (i >= -2) & (i <= cols) & (j >= -2) & (j <= rows)
    img = np.where(inside, np.where((i + j) % 2 == 0, 230.0, 25.0), 128.0)
    img = np.where(border, 230.0, img)
    return img.reshape(H, ss, W, ss).mean((1, 3)).astype(np.uint8)


def test_calibration_from_rendered_checkerboard_images(tmp_path):
    import cv2
    from scipy.spatial.transform import Rotation

    from skyfix.calibrate.checkerboard import board_points, detect_corners

    lens = KannalaBrandt(150.0, 150.4, 239.5, 240.5, (0.05, -0.01, 0.002, 0.0),
                         max_theta_deg=80)
    rng = np.random.default_rng(0)
    grid = board_points(9, 6, 0.04)
    paths = []
    rays = _pixel_rays(lens, (480, 480))
    for k in range(4):
        th, ph = np.radians(rng.uniform(5, 45)), rng.uniform(0, 2 * np.pi)
        c = 0.35 * np.array([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)])
        Rf = Rotation.align_vectors([-c / 0.35], [[0, 0, 1]])[0]
        R = (Rotation.from_rotvec(rng.normal(0, 0.25, 3)) * Rf).as_matrix()
        img = _render_board(rays, R, c - R @ grid.mean(0), (9, 6), 0.04, (480, 480))
        paths.append(tmp_path / f"board{k}.png")
        cv2.imwrite(str(paths[-1]), img)
    cv2.imwrite(str(tmp_path / "blank.png"), np.full((480, 480), 128, np.uint8))
    cs = detect_corners(paths + [tmp_path / "blank.png"], (9, 6), 0.04)
    assert len(cs) == 4 and cs.image_size == (480, 480)   # the blank one is skipped
    res = calibrate_checkerboard(cs, method="auto", cross_validate=False)
    assert res.rms_px < 0.2
    assert res.lens.cx_px == pytest.approx(239.5, abs=1.0)
    assert res.lens.cy_px == pytest.approx(240.5, abs=1.0)
    assert np.max(np.abs(_radial_px(res.lens, 50) - _radial_px(lens, 50))) < 1.0
