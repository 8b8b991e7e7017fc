"""locate's fuse refines a bumped site's heading/tilt from the other sites (3+ sites only)."""

import numpy as np
import pytest
import pyarrow as pa
import pyarrow.parquet as pq

from skyfix.camera import Camera, Equidistant, camera_to_toml, load_camera_toml
from skyfix.frames import Geodetic, enu_to_geodetic
from skyfix.fuse import fuse_run
from skyfix.survey import load_survey

ORIGIN = Geodetic(35.4546, 139.4500, 60.0)
SITES = {"A": np.array([0.0, 0.0, 0.0]), "B": np.array([600.0, 150.0, 0.0]),
         "C": np.array([-250.0, 500.0, 0.0])}
T0 = 1653030000.0


def _truth(t):
    """Two passes (different directions: a heading error and a clock offset then differ)."""
    a = np.array([900.0, 1300.0, 300.0]) + (t - T0)[:, None] * np.array([-45.0, -55.0, -3.0])
    b = np.array([-900.0, 700.0, 250.0]) + (t - T0 - 40)[:, None] * np.array([60.0, -10.0, 0.0])
    return np.where((t < T0 + 35)[:, None], a, b)


def build(tmp_path, bumped: dict, sites=("A", "B", "C"), seed=0, stated: dict | None = None,
          clock_s: dict | None = None, tilt: dict | None = None, passes: int = 2,
          positions: dict | None = None, truth=None):
    """Survey whose camera.toml says heading 0; site tables from the cameras as they are
    (``bumped[name]`` degrees of heading off); rays computed through the written camera,
    as the detect stage does. ``stated[name]``: (heading_sigma_deg, tilt_sigma_deg) written
    in that site's camera.toml. ``clock_s[name]``: that site's clock offset (stamp = true
    time + offset); ``tilt[name]``: (tilt_deg, tilt_azimuth_deg) of its actual camera;
    ``passes``: 1 for the first pass only. ``positions`` (ENU m per site) and ``truth``
    (t -> (n, 3) ENU m) replace ``SITES`` and :func:`_truth`."""
    rng = np.random.default_rng(seed)
    positions = SITES if positions is None else positions
    truth = _truth if truth is None else truth
    written = Camera(Equidistant(4.807, 479.5, 479.5), 960, 960, heading_deg=0.0)
    lines = ['name = "t"', "[origin]", f"lat_deg = {ORIGIN.lat_deg}",
             f"lon_deg = {ORIGIN.lon_deg}", f"alt_m = {ORIGIN.alt_m}"]
    for name in sites:
        d = tmp_path / name
        d.mkdir(parents=True)
        cam_file = written.with_orientation_sigma(*(stated or {}).get(name, (0.0, 0.0)))
        (d / "camera.toml").write_text(camera_to_toml(cam_file))
        (d / "seg-0001.mp4").write_bytes(b"")
        (d / "seg-0001.frames.csv").write_text("frame_index,t_unix_s\n0,1.0\n")
        lat, lon, alt = enu_to_geodetic(positions[name], ORIGIN)
        lines += ["[[sites]]", f'name = "{name}"', f"lat_deg = {float(lat)!r}",
                  f"lon_deg = {float(lon)!r}", f"alt_m = {float(alt)!r}",
                  f'camera = "{name}/camera.toml"', f'videos = ["{name}/seg-*.mp4"]']
    (tmp_path / "survey.toml").write_text("\n".join(lines) + "\n")
    survey = load_survey(tmp_path / "survey.toml")
    out = tmp_path / "OUT"
    (out / "identify").mkdir(parents=True)
    t = np.concatenate([T0 + np.arange(0.0, 30.0, 1 / 15), T0 + np.arange(40.0, 70.0, 1 / 15)])
    t = t[:t.size // 2] if passes == 1 else t
    P = truth(t)
    for s in survey.sites:
        actual = written.with_orientation(bumped.get(s.name, 0.0),
                                          *(tilt or {}).get(s.name, (0.0, 0.0)))
        u, v = actual.enu_to_pixel(P - s.position_enu)
        u = u + rng.normal(0, 0.3, u.size)
        v = v + rng.normal(0, 0.3, v.size)
        ray = written.pixel_to_ray_enu(u, v)
        n = t.size
        stamp = t + (clock_s or {}).get(s.name, 0.0)
        pq.write_table(pa.table({"t_unix_s": stamp, "u_px": u, "v_px": v, "ray_e": ray[:, 0],
                                 "ray_n": ray[:, 1], "ray_u": ray[:, 2],
                                 "track_id": np.where(t < T0 + 35, 1, 2), "class": ["aircraft"] * n,
                                 "confidence": np.full(n, 0.99)}),
                       out / "identify" / f"{s.name}.parquet")
    return out, survey


def _rms_3d(traj):
    p = traj[["east_m", "north_m", "up_m"]].to_numpy(float)
    return float(np.sqrt(np.mean(np.sum((p - _truth(traj.t_unix_s.to_numpy(float))) ** 2, -1))))


def test_bumped_heading_is_recovered_and_error_restored(tmp_path):
    ok_out, ok_survey = build(tmp_path / "ok", {})
    ref_err = _rms_3d(fuse_run(ok_out, ok_survey))
    out, survey = build(tmp_path / "bumped", {"C": 1.5})
    plain = _rms_3d(fuse_run(out, survey, config={"refine_orientation": False}))
    assert not list((out / "fuse").glob("*.refined.toml"))
    traj = fuse_run(out, survey)
    err = _rms_3d(traj)
    cam = load_camera_toml(out / "fuse" / "C.camera.refined.toml")
    assert abs((cam.heading_deg - 1.5 + 180) % 360 - 180) < 0.1
    assert cam.tilt_deg < 0.1
    assert plain > 3 * ref_err            # the bump matters ...
    assert err < 1.5 * ref_err + 0.2      # ... and is undone
    summary = (out / "summary.txt").read_text()
    assert "site C: orientation refined" in summary and "RECALIBRATE" in summary
    assert not (out / "fuse" / "A.camera.refined.toml").exists()
    # the refined camera states how well it is known, and sigma_m carries it
    assert 0.0 < cam.heading_sigma_deg < 0.2 and cam.tilt_sigma_deg > 0.0
    assert "camera orientation 1-sigma, in sigma_m: C heading" in summary
    assert "camera orientation not stated for A, B" in summary


def _coverage_2sigma(traj):
    p = traj[["east_m", "north_m", "up_m"]].to_numpy(float)
    e = np.linalg.norm(p - _truth(traj.t_unix_s.to_numpy(float)), axis=-1)
    return float(np.mean(e <= 2 * traj.sigma_m.to_numpy(float)))


@pytest.mark.parametrize("fit_clock", [True, False])
def test_stated_orientation_sigma_makes_sigma_m_cover_a_heading_error(tmp_path, fit_clock):
    """Two sites (never refined); B's camera is 0.3 deg off in heading. Its camera.toml
    stating heading_sigma_deg = 0.3 puts that error into sigma_m; without it, sigma_m
    only knows the pixel noise and covers few epochs. With the clock fitted, part of the
    heading error becomes a clock offset: the term follows that too (without it, 85 % of
    these epochs were within 2 sigma_m)."""
    cfg = {"estimate_clock_offsets": fit_clock}
    out, survey = build(tmp_path / "plain", {"B": 0.3}, sites=("A", "B"))
    plain = fuse_run(out, survey, config=cfg)
    out2, survey2 = build(tmp_path / "stated", {"B": 0.3}, sites=("A", "B"),
                          stated={"B": (0.3, 0.1)})
    stated = fuse_run(out2, survey2, config=cfg)
    np.testing.assert_allclose(stated[["east_m", "north_m", "up_m"]],
                               plain[["east_m", "north_m", "up_m"]])   # sigma only
    assert _coverage_2sigma(plain) < 0.5
    assert _coverage_2sigma(stated) > 0.97
    assert (stated.sigma_m >= plain.sigma_m - 1e-9).all()
    summary = (out2 / "summary.txt").read_text()
    assert "in sigma_m: B heading 0.300, tilt 0.100 deg" in summary
    assert "not stated for A:" in summary and "camera orientation part of sigma_m" in summary


def test_two_sites_never_refined(tmp_path):
    out, survey = build(tmp_path, {"B": 1.5}, sites=("A", "B"))
    fuse_run(out, survey)
    assert not list((out / "fuse").glob("*.refined.toml"))
    assert not (out / "fuse" / "orientation.csv").exists()
    summary = (out / "summary.txt").read_text()
    assert "orientation refined" not in summary and "NOT applied" not in summary


def test_correct_cameras_not_corrected(tmp_path):
    out, survey = build(tmp_path, {})
    fuse_run(out, survey)
    assert not list((out / "fuse").glob("*.refined.toml"))
    assert "orientation refined" not in (out / "summary.txt").read_text()


def test_insane_correction_reported_not_applied(tmp_path):
    out, survey = build(tmp_path, {"C": 1.5})
    fuse_run(out, survey, config={"refine_max_deg": 0.5})
    assert not list((out / "fuse").glob("*.refined.toml"))
    s = (out / "summary.txt").read_text()
    assert "site C: orientation correction NOT applied" in s and "refine_max_deg" in s



def test_a_correction_that_gains_too_little_is_reported_not_applied(tmp_path):
    """``refine_min_gain``: the refit must make all sites this much more consistent. A 1.5
    deg bump's refit gains far more than the default 3 % (applied, test above); asking
    for a 99 % gain, it is reported and not applied."""
    out, survey = build(tmp_path, {"C": 1.5})
    fuse_run(out, survey, config={"refine_min_gain": 0.99})
    assert not list((out / "fuse").glob("*.refined.toml"))
    s = (out / "summary.txt").read_text()
    assert "site C: orientation correction NOT applied" in s and "refine_min_gain = 0.99" in s

def test_reference_site_bumped_stays_the_reference(tmp_path):
    """The bumped site is the clock reference. Its reference points come from the other two
    fused alone, in their own clock, so its clock against theirs is fitted with the heading;
    on the survey's clock it stays the reference (offset 0)."""
    out, survey = build(tmp_path, {"A": 1.5})
    fuse_run(out, survey)
    cam = load_camera_toml(out / "fuse" / "A.camera.refined.toml")
    assert abs((cam.heading_deg - 1.5 + 180) % 360 - 180) < 0.1
    import pandas as pd

    o = pd.read_csv(out / "fuse" / "orientation.csv")
    row = o[o.applied].iloc[0]
    assert row.site == "A" and row.offset_s == 0.0 and np.isfinite(row.corr_heading_offset)
    clocks = pd.read_csv(out / "fuse" / "clock_offsets.csv").set_index("site")
    assert bool(clocks.loc["A", "reference"]) and clocks.loc["A", "offset_s"] == 0.0
    assert (clocks.offset_s.abs() < 0.005).all()   # the truth has no clock offsets


def test_one_pass_bump_refit_to_the_others_fused_alone(tmp_path):
    """One straight pass, C bumped (1.5 deg heading, 1 deg tilt) and clocks off (B -40 ms,
    C -15 ms). The joint fit drags the clocks; points triangulated with those clocks
    (``refine_reference = "triangulated"``) carry the drag into C's reference, so C's
    clock stays >5 ms off and the track ~1 m. Refitted to A and B fused alone, C's
    orientation and every clock come back."""
    clock = {"B": -0.040, "C": -0.015}
    kw = dict(clock_s=clock, tilt={"C": (1.0, 45.0)}, passes=1)
    runs = {}
    for mode in ("refused", "triangulated"):
        out, survey = build(tmp_path / mode, {"C": 1.5}, **kw)
        traj = fuse_run(out, survey, config={"refine_reference": mode})
        import pandas as pd

        off = pd.read_csv(out / "fuse" / "clock_offsets.csv").set_index("site").offset_s
        runs[mode] = (_rms_3d(traj), load_camera_toml(out / "fuse" / "C.camera.refined.toml"),
                      off)
    err, cam, off = runs["refused"]
    assert abs(cam.heading_deg - 1.5) < 0.05
    assert abs(cam.tilt_deg - 1.0) < 0.05 and abs(cam.tilt_azimuth_deg - 45.0) < 5.0
    for site, truth in clock.items():
        assert abs(off[site] - truth) < 0.003
    assert err < 0.5
    err_t, _, off_t = runs["triangulated"]
    assert abs(off_t["C"] - clock["C"]) > 0.005 and err_t > 2 * err


def test_reference_clock_unobservable_is_scanned(tmp_path, monkeypatch):
    """A bumped near the track (2.5 deg of tilt); B and C far off, on a baseline parallel to
    the one pass, so that C's clock (+55 ms) slides C's rays along themselves: B and C fused
    alone cannot fix it. Kept at 0 (the NTP stamps), their points are 4.7 m along the track
    off and A's refit takes that into its tilt; scanned where A's refit leaves the smallest
    residual, the tilt and every clock come back."""
    import pandas as pd

    import skyfix.fuse.orientation as orient

    pos = {"A": np.array([0.0, 200.0, 0.0]), "B": np.array([-300.0, -500.0, 0.0]),
           "C": np.array([300.0, -500.0, 0.0])}

    def line(t):  # east at 85 m/s, 300 m up, 200 m north of A
        return np.array([-1000.0, 400.0, 300.0]) + (t - T0)[:, None] * np.array([85.0, 0, 0])

    clock = {"B": -0.037, "C": 0.018}
    kw = dict(clock_s=clock, tilt={"A": (2.5, 70.0)}, passes=1, positions=pos, truth=line)

    def run(path):
        out, survey = build(path, {}, **kw)
        traj = fuse_run(out, survey)
        off = pd.read_csv(out / "fuse" / "clock_offsets.csv").set_index("site").offset_s
        cam = load_camera_toml(out / "fuse" / "A.camera.refined.toml")
        err = float(np.sqrt(np.mean(np.sum((traj[["east_m", "north_m", "up_m"]].to_numpy(float)
                                            - line(traj.t_unix_s.to_numpy(float))) ** 2, -1))))
        return err, cam, off

    err, cam, off = run(tmp_path / "scan")
    assert abs(cam.tilt_deg - 2.5) < 0.05 and abs(cam.tilt_azimuth_deg - 70.0) < 2.0
    for site, truth in clock.items():
        assert abs(off[site] - truth) < 0.004
    monkeypatch.setattr(orient, "_clock_scan", lambda *a, **k: None)
    err0, cam0, off0 = run(tmp_path / "plain")
    assert abs(off0["C"] - clock["C"]) > 3 * abs(off["C"] - clock["C"])
    assert err0 > 2 * err


def test_trial_fusions_that_fail_do_not_stop_the_run(tmp_path, monkeypatch):
    """Trial fusions that raise (here all but the first call of the patched function): the
    refit falls back to the triangulated reference, the hypotheses go unscored, nothing is
    applied, and the run's outputs are those without refinement."""
    import skyfix.fuse.core as core

    out, survey = build(tmp_path, {"C": 1.5})
    plain = fuse_run(out, survey, config={"refine_orientation": False})
    real = core.fuse_tracks
    calls = {"n": 0}

    def failing(tracks, names, *a, **k):
        calls["n"] += 1
        if calls["n"] > 1:
            raise np.linalg.LinAlgError("singular matrix")
        return real(tracks, names, *a, **k)

    monkeypatch.setattr(core, "fuse_tracks", failing)
    traj = fuse_run(out, survey)
    assert calls["n"] > 1
    np.testing.assert_allclose(traj[["east_m", "north_m", "up_m"]],
                               plain[["east_m", "north_m", "up_m"]])
    assert not list((out / "fuse").glob("*.refined.toml"))
    assert "not scored" in (out / "fuse" / "orientation.csv").read_text()
