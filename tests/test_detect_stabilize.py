"""Mount shake: the rotation Jacobian, the simulator's shake, and the detector's stabilizer."""

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from skyfix.camera import Camera, Equidistant, KannalaBrandt, pixel_rotation_jacobian
from skyfix.detect.stabilize import Stabilizer, stabilize_points
from skyfix.simulate.shake import Shaker, shake_angles_rad

PX_PER_DEG = 2.4035
F_PX_PER_RAD = PX_PER_DEG * 180 / math.pi


def _camera(W=480):
    lens = Equidistant(px_per_deg=PX_PER_DEG * W / 480, cx_px=(W - 1) / 2, cy_px=(W - 1) / 2)
    return Camera(lens=lens, width_px=W, height_px=W)


def test_jacobian_analytic_equidistant():
    lens = _camera().lens
    c = lens.cx_px
    J = pixel_rotation_jacobian(lens, np.array([c, c + 100.0]), np.array([c, c]))
    # centre: a turn about cam x by +d shows the ray (0, -sin d, cos d): v = cy - f d
    np.testing.assert_allclose(J[0, 0], [0.0, -F_PX_PER_RAD], atol=1e-3)
    np.testing.assert_allclose(J[0, 1], [F_PX_PER_RAD, 0.0], atol=1e-3)
    np.testing.assert_allclose(J[0, 2], [0.0, 0.0], atol=1e-6)
    # 100 px right of the centre: a turn about the optical axis moves it 100 px/rad along +v
    np.testing.assert_allclose(J[1, 2], [0.0, 100.0], atol=1e-3)


@settings(max_examples=40, deadline=None)
@given(u=st.floats(20, 460), v=st.floats(20, 460),
       d=st.lists(st.floats(-0.004, 0.004), min_size=3, max_size=3),
       kb=st.booleans())
def test_jacobian_first_order_against_exact_turn(u, v, d, kb):
    """q = p + sum d_i J_i(p) agrees with the exactly turned ray to second order."""
    cam = _camera()
    lens = cam.lens
    if kb:
        lens = KannalaBrandt(fx=F_PX_PER_RAD, fy=F_PX_PER_RAD, cx_px=239.5, cy_px=239.5,
                             k=(0.01, -0.002, 0.0, 0.0))
    ray = lens.pixel_to_ray(np.array([u]), np.array([v]))
    theta = math.degrees(math.acos(float(np.clip(ray[0, 2], -1, 1))))
    if theta > lens.max_theta_deg - 2:
        return
    R = Rotation.from_rotvec(d).as_matrix()
    qu, qv = lens.ray_to_pixel(ray @ R.T)
    su, sv = stabilize_points(np.array([u]), np.array([v]), np.array([d]), lens=lens)
    err = math.hypot(float(su[0] - qu[0]), float(sv[0] - qv[0]))
    shift = math.hypot(float(qu[0] - u), float(qv[0] - v))
    assert err <= 0.02 * shift + 1e-3


def test_shake_angles_rms_and_correlation():
    t = np.arange(0, 120, 1 / 30)
    d = shake_angles_rad(np.random.default_rng(1), t, 0.1, 0.3)
    rms = np.degrees(d.std(axis=0))
    assert np.all(np.abs(rms - 0.1) < 0.02)
    # correlated over ~tau: the frame-to-frame change is far smaller than the value
    assert np.degrees(np.diff(d, axis=0).std()) < 0.02
    assert not np.any(shake_angles_rad(np.random.default_rng(1), t, 0.0, 0.3))


def _scene(cam: Camera, seed=0):
    """A sky (smooth, bright) over a ring of dark, textured ground and blocks below 25 deg."""
    import cv2

    W = cam.width_px
    rng = np.random.default_rng(seed)
    uu, vv = np.meshgrid(np.arange(W, dtype=float), np.arange(W, dtype=float))
    az, el = cam.pixel_to_az_el_deg(uu, vv)
    tex = cv2.GaussianBlur(rng.normal(0, 40, (W, W)).astype(np.float32), (0, 0), 1.5)
    sky = 170 - 20 * (90 - el) / 90
    ground_line = 12 + 8 * (np.sin(np.radians(az) * 5) > 0.6)
    Y = np.where(el > ground_line, sky, 70 + tex)
    d = cam.lens.pixel_to_ray(uu, vv)
    inside = np.degrees(np.arctan2(np.hypot(d[..., 0], d[..., 1]), d[..., 2])) <= 110
    Y = np.where(inside, Y, 0)
    return np.clip(Y, 0, 255).astype(np.uint8)


def test_shaker_moves_a_point_where_move_point_says():
    cam = _camera()
    delta = np.array([[0.0, 0.0, 0.0], [np.radians(0.4), np.radians(-0.3), np.radians(0.5)]])
    sh = Shaker(cam, delta)
    Y = np.full((480, 480), 200, np.uint8)
    Y[298:303, 148:153] = 20  # a dark 5 px square centred at (150, 300)
    U = np.full((240, 240), 128, np.uint8)
    V = U.copy()
    sh.apply(1, Y, U, V)
    w = (255 - Y.astype(float)) - 55
    w[w < 0] = 0
    vv, uu = np.mgrid[0:480, 0:480]
    cu, cv = (w * uu).sum() / w.sum(), (w * vv).sum() / w.sum()
    pu, pv = sh.move_point(1, 150.0, 300.0)
    assert math.hypot(pu - 150, pv - 300) > 1.0  # it did move
    assert math.hypot(cu - pu, cv - pv) < 0.15


def test_stabilizer_recovers_the_turn():
    cam = _camera()
    n = 60
    delta = shake_angles_rad(np.random.default_rng(3), np.arange(n) / 30.0, 0.15, 0.2)
    sh = Shaker(cam, delta)
    base = _scene(cam)
    stab = Stabilizer(cam, None, fps=30.0)
    est = []
    for k in range(n):
        Y = base.copy()
        U = np.full((240, 240), 128, np.uint8)
        sh.apply(k, Y, U, U.copy())
        r = stab.update(Y)
        est.append(r[0] if r is not None else np.full(3, np.nan))
    assert stab.active and len(stab.centre) >= 12
    est = np.array(est)
    # turns against the first frame's pose
    truth = delta[1:] - delta[0]
    err = est[1:] - truth
    assert np.all(np.isfinite(est[1:]))
    assert np.degrees(np.sqrt(np.mean(err ** 2))) < 0.2 * np.degrees(np.sqrt(np.mean(truth ** 2)))


def test_stabilizer_off_without_scene():
    """A lens full of plain sky has no corners to follow: no estimate, no correction."""
    cam = _camera()
    stab = Stabilizer(cam, None, fps=30.0)
    Y = np.full((480, 480), 180, np.uint8)
    assert stab.update(Y) is None and stab.active is False
    assert stab.update(Y) is None


def _fake_stabilization(cam, shake_rad, warped):
    from skyfix.detect.stabilize import VideoStabilization

    vs = VideoStabilization(cam, None, len(shake_rad), 30.0, 1.0, 0.05)
    vs.shake[:] = shake_rad
    vs.sigma[:] = 1e-6  # rad: well-measured turns
    vs.warped[:] = warped
    return vs


def test_corrections_of_warped_and_unwarped_frames_agree():
    """A detection in a resampled frame (first frame's pose) and the same one in the frame
    as decoded end at the same mean-pose pixel; the image centroid is u - shake_du."""
    cam = _camera()
    rng = np.random.default_rng(5)
    shake = np.radians(rng.normal(0, 0.1, (40, 3)))  # first order: ~0.01 px at 0.1 deg
    fi = np.arange(5, 40, 5)
    p_img = rng.uniform(60, 420, (len(fi), 2))
    mean = shake[:fi.max() + 1].mean(axis=0)  # the mean pose: frames measured so far
    want_u, want_v = stabilize_points(p_img[:, 0], p_img[:, 1], shake[fi] - mean, lens=cam.lens)
    raw = _fake_stabilization(cam, shake, np.zeros(40, bool))
    u, v, du, dv = raw.correct(fi, p_img[:, 0], p_img[:, 1])
    np.testing.assert_allclose(u, want_u, atol=1e-9)
    np.testing.assert_allclose(u - du, p_img[:, 0], atol=1e-9)
    # the same detections in frames resampled into the first frame's pose
    pw_u, pw_v = stabilize_points(p_img[:, 0], p_img[:, 1], shake[fi], lens=cam.lens)
    warped = _fake_stabilization(cam, shake, np.ones(40, bool))
    u2, v2, du2, dv2 = warped.correct(fi, pw_u, pw_v)
    np.testing.assert_allclose(u2, want_u, atol=0.01)
    np.testing.assert_allclose(v2, want_v, atol=0.01)
    np.testing.assert_allclose(u2 - du2, p_img[:, 0], atol=0.01)


def test_noise_turns_do_not_move_detections():
    """Turns no larger than their own fit sigma (corners on a textureless sky) are noise."""
    cam = _camera()
    shake = np.radians(np.random.default_rng(7).normal(0, 0.2, (40, 3)))
    vs = _fake_stabilization(cam, shake, np.zeros(40, bool))
    vs.sigma[:] = np.radians(0.2)
    u0 = np.array([100.0, 300.0])
    u, v, du, dv = vs.correct(np.array([3, 30]), u0, u0.copy())
    np.testing.assert_array_equal(u, u0)
    assert not vs.shaking()
    vs.sigma[:] = np.radians(0.02)
    assert vs.shaking()
    assert np.any(vs.correct(np.array([3, 30]), u0, u0.copy())[2])


def test_still_camera_detections_are_not_moved():
    cam = _camera()
    shake = np.radians(np.random.default_rng(6).normal(0, 0.002, (40, 3)))  # 0.005 px
    vs = _fake_stabilization(cam, shake, np.zeros(40, bool))
    u0 = np.array([100.0, 300.0])
    u, v, du, dv = vs.correct(np.array([3, 30]), u0, u0.copy())
    np.testing.assert_array_equal(u, u0)
    assert not np.any(du) and not np.any(dv)
    assert not vs.shaking()


def test_warp_undoes_the_simulated_shake():
    cam = _camera()
    base = _scene(cam)
    d = np.radians([[0, 0, 0], [0.4, -0.3, 0.5]])
    Y = base.copy()
    U = np.full((240, 240), 128, np.uint8)
    Shaker(cam, d).apply(1, Y, U, U.copy())
    st = Stabilizer(cam, None, fps=30.0)
    st.update(base)
    got, _ = st.update(Y)
    np.testing.assert_allclose(np.degrees(got), [0.4, -0.3, 0.5], atol=0.01)
    W = st.warp(Y, got)
    uu, vv = np.meshgrid(np.arange(480), np.arange(480))
    inside = np.hypot(uu - 239.5, vv - 239.5) < 200
    before = np.abs(Y.astype(float) - base)[inside].mean()
    after = np.abs(W.astype(float) - base)[inside].mean()
    assert after < 0.35 * before


@pytest.fixture(scope="module")
def shaken_tiny(tmp_path_factory):
    """The tiny survey with both cameras rocking 0.3 deg RMS about each axis."""
    import dataclasses

    import pandas as pd

    from skyfix import simulate

    scen = simulate.load_scenario("tiny")
    scen = dataclasses.replace(scen, sites=tuple(
        dataclasses.replace(s, shake_rms_deg=0.3, shake_tau_s=0.3) for s in scen.sites))
    res = simulate.simulate(scen, tmp_path_factory.mktemp("shaken") / "sim", seed=1, workers=1)
    return res, pd.read_csv(res.truth_dir / "A" / "shake.csv")


@pytest.mark.slow
def test_shaking_tiny_survey_detections_at_the_mean_pose(shaken_tiny, tmp_path):
    """End to end on the simulator: the stabilized angles of the aircraft are closer to the
    truth than the image's, in both modes, and done.json reports the shake."""
    import json

    from skyfix.detect import detect_survey
    from skyfix.detect.config import DetectConfig

    res, truth_shake = shaken_tiny
    assert abs(truth_shake["rot_x_deg"].mean()) < 1e-9  # zero mean: the written pose
    for resample in (False, True):
        out = tmp_path / f"out{int(resample)}"
        detect_survey(res.survey_path, out, workers=1, progress=False,
                      config=DetectConfig(stabilize_resample=resample))
        done = json.loads(next((out / "detect" / "A").glob("*.done.json")).read_text())
        assert done["shaking"] and done["stabilize_points"] >= 12
        assert (done["warped_frames"] > 0.9 * done["frames_decoded"]) == resample
        want = truth_shake[["rot_x_deg", "rot_y_deg", "rot_z_deg"]].std().to_numpy()
        np.testing.assert_allclose(done["shake_rms_deg"], want, rtol=0.3)
        _check_mean_pose(res, out, truth_shake)


def _check_mean_pose(res, out, truth_shake):
    import pandas as pd

    from skyfix import simulate
    from skyfix.detect import read_detections
    from skyfix.detect.evaluate import match_detections

    dets = read_detections(out, "A")
    labels = pd.read_parquet(res.truth_dir / "A" / "labels.parquet")
    lab, _ = match_detections(dets, labels)
    lab = lab[(lab["class"] == "aircraft") & (lab.det_id >= 0)].merge(
        truth_shake, on="t_true_unix_s")
    assert len(lab) > 50
    cam = simulate.read_truth(res.truth_dir).cameras["A"]
    d = np.radians(lab[["rot_x_deg", "rot_y_deg", "rot_z_deg"]].to_numpy())
    # where the truth centroid is in the still (mean-pose) camera
    qu, qv = stabilize_points(lab.centroid_u_px.to_numpy(), lab.centroid_v_px.to_numpy(), d,
                              lens=cam.lens)
    det = dets.set_index("det_id").loc[lab.det_id]
    err_stab = np.hypot(det.u_px.to_numpy() - qu, det.v_px.to_numpy() - qv)
    img_u = det.u_px.to_numpy() - det.shake_du_px.to_numpy()
    img_v = det.v_px.to_numpy() - det.shake_dv_px.to_numpy()
    err_img = np.hypot(img_u - qu, img_v - qv)
    assert np.median(err_stab) < 0.6 * np.median(err_img)


@pytest.mark.slow
def test_locate_summary_names_the_shaking_cameras(shaken_tiny, tmp_path):
    from skyfix.pipeline import locate

    res, _ = shaken_tiny
    locate(res.survey_path, tmp_path / "run", workers=1, progress=False)
    text = (tmp_path / "run" / "summary.txt").read_text()
    notes = [ln for ln in text.splitlines() if ln.startswith("NOTE: site")]
    assert len(notes) == 2 and all("the camera shakes" in ln for ln in notes), text[:600]


def test_still_camera_measured_sparsely_until_the_wind_gets_up():
    from skyfix.detect.stabilize import VideoStabilization

    cam = _camera()
    base = _scene(cam)
    n = 420
    delta = np.zeros((n, 3))
    delta[150:] = shake_angles_rad(np.random.default_rng(8), np.arange(n - 150) / 30.0, 0.15,
                                   0.3)
    sh = Shaker(cam, delta)
    vs = VideoStabilization(cam, None, n, 30.0, 1.0, 0.05)
    fed = []
    for k in range(n):
        Y = base.copy()
        U = np.full((240, 240), 128, np.uint8)
        sh.apply(k, Y, U, U.copy())
        fed += [i for i, _, _ in vs.push(k, None, Y)]
    fed += [i for i, _, _ in vs.finish()]
    assert fed == list(range(n))  # every frame reaches the detector once, in order
    assert vs.warp_on is False and not vs.warped.any()
    measured = np.flatnonzero(np.isfinite(vs.shake[:, 0]))
    early = measured[(measured >= 30) & (measured < 150)]
    assert len(early) and np.all(early % VideoStabilization.STILL_EVERY == 0)
    assert vs.moving  # the shake from frame 150 on was seen ...
    assert np.isfinite(vs.shake[-60:, 0]).all()  # ... and is measured in every frame


def test_shaking_camera_without_resampling_is_measured_in_every_frame():
    from skyfix.detect.stabilize import VideoStabilization

    cam = _camera()
    base = _scene(cam)
    n = 60
    sh = Shaker(cam, shake_angles_rad(np.random.default_rng(9), np.arange(n) / 30.0, 0.15, 0.3))
    vs = VideoStabilization(cam, None, n, 30.0, 1.0, 0.05, resample=False)
    for k in range(n):
        Y = base.copy()
        U = np.full((240, 240), 128, np.uint8)
        sh.apply(k, Y, U, U.copy())
        for _, _, g in vs.push(k, None, Y):
            assert g is not None
    assert vs.warp_on is False and vs.moving and not vs.warped.any()
    assert np.isfinite(vs.shake[:, 0]).all()
    assert vs.summary()["shaking"]


def test_bad_settings_name_the_key(tmp_path):
    from skyfix.detect.config import DetectConfig
    from skyfix.errors import ConfigError
    from skyfix.simulate import load_scenario

    with pytest.raises(ConfigError, match="stabilize"):
        DetectConfig(stabilize="yes")
    with pytest.raises(ConfigError, match="stabilize_min_px"):
        DetectConfig(stabilize_min_px=-1.0)
    with pytest.raises(ConfigError, match="stabilize_resample"):
        DetectConfig(stabilize_resample=1)
    text = (Path(__file__).parents[1] / "bench" / "scenarios" / "atsugi_shake.toml").read_text()
    bad = tmp_path / "bad.toml"
    bad.write_text(text.replace("shake_rms_deg = 0.05", "shake_rms_deg = 5.0", 1))
    with pytest.raises(ConfigError, match="shake_rms_deg"):
        load_scenario(bad)


def test_exposure_step_is_not_a_turn():
    """An auto-exposure step (+8 %) of a still camera measures no turn."""
    import cv2

    cam = _camera()
    base = _scene(cam)
    st = Stabilizer(cam, None, fps=30.0)
    got = []
    for k in range(40):
        Y = base if k < 20 else cv2.convertScaleAbs(base, alpha=1.08)
        r = st.update(Y)
        got.append(r[0])
    assert np.degrees(np.abs(np.array(got[20:]))).max() < 0.005
