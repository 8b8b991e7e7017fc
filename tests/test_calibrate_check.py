"""`calibrate check`: per-site residuals against located aircraft flag a bumped camera."""

import math

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from skyfix.calibrate.check import check_run
from skyfix.camera import Camera, Equidistant, camera_to_toml
from skyfix.frames import Geodetic, enu_to_geodetic
from skyfix.survey import load_survey
from skyfix.trajectory import make_trajectory, write_trajectory_csv
from skyfix.triangulate import triangulate

ORIGIN = Geodetic(35.4546, 139.4500, 60.0)
SITES = {"A": np.array([0.0, 0.0, 0.0]), "B": np.array([600.0, 150.0, 0.0]),
         "C": np.array([-250.0, 500.0, 0.0]), "D": np.array([300.0, 900.0, 0.0])}


def build_run(tmp_path, bumped: dict[str, float], seed=0, sites=("A", "B", "C", "D")):
    """Survey with cameras as written; detections from the cameras as they are (one bumped
    by ``bumped[name]`` degrees of heading); trajectory triangulated with the written ones."""
    rng = np.random.default_rng(seed)
    written = Camera(Equidistant(4.807, 479.5, 479.5), 960, 960, heading_deg=0.0)
    lines = ['name = "t"', "[origin]", f"lat_deg = {ORIGIN.lat_deg}",
             f"lon_deg = {ORIGIN.lon_deg}", f"alt_m = {ORIGIN.alt_m}"]
    for name in sites:
        p = SITES[name]
        d = tmp_path / name
        d.mkdir()
        (d / "camera.toml").write_text(camera_to_toml(written))
        (d / "seg-0001.mp4").write_bytes(b"")
        (d / "seg-0001.frames.csv").write_text("frame_index,t_unix_s\n0,1.0\n")
        lat, lon, alt = enu_to_geodetic(p, ORIGIN)
        lines += ["[[sites]]", f'name = "{name}"', f"lat_deg = {float(lat)!r}",
                  f"lon_deg = {float(lon)!r}", f"alt_m = {float(alt)!r}",
                  f'camera = "{name}/camera.toml"', f'videos = ["{name}/seg-*.mp4"]']
    (tmp_path / "survey.toml").write_text("\n".join(lines) + "\n")
    survey = load_survey(tmp_path / "survey.toml")
    t = 1653030000.0 + np.arange(0.0, 40.0, 0.1)
    P = np.array([1800.0, 2200.0, 420.0]) + (t - t[0])[:, None] * np.array([-45.0, -55.0, -4.0])
    out = tmp_path / "OUT"
    (out / "identify").mkdir(parents=True)
    rays, valid = [], []
    for s in survey.sites:
        actual = written.with_orientation(bumped.get(s.name, 0.0))
        d = P - s.position_enu
        u, v = actual.enu_to_pixel(d)
        u = u + rng.normal(0, 0.5, u.size)
        v = v + rng.normal(0, 0.5, v.size)
        vis = actual.in_view(d)
        pq.write_table(pa.table({"t_unix_s": t[vis], "u_px": u[vis], "v_px": v[vis],
                                 "track_id": np.ones(vis.sum(), np.int64),
                                 "class": ["aircraft"] * int(vis.sum())}),
                       out / "identify" / f"{s.name}.parquet")
        rays.append(written.pixel_to_ray_enu(u, v))
        valid.append(vis)
    rays = np.stack(rays, 1)
    tri = triangulate(np.broadcast_to(survey.sites_enu, rays.shape), rays,
                      0.5 / (4.807 * 180 / math.pi), np.stack(valid, 1))
    ok = np.isfinite(tri.point_enu).all(-1)
    df = make_trajectory(np.ones(ok.sum()), t[ok], tri.point_enu[ok], tri.sigma_m[ok],
                         tri.n_rays[ok], ORIGIN)
    write_trajectory_csv(df, out / "trajectory.csv")
    return out, survey


def test_bumped_camera_is_flagged_and_others_are_not(tmp_path):
    out, survey = build_run(tmp_path, {"B": 1.0})
    res = {r.site: r for r in check_run(out, survey)}
    assert res["B"].flagged
    assert not any(res[n].flagged for n in "ACD")
    # the others, judged against references without B, are clean
    assert all("without B" in res[n].reference for n in "ACD")
    assert res["B"].rms_deg > 2.5 * max(res[n].rms_deg for n in "ACD")
    assert all(abs(res[n].bias_az_deg) < 0.05 for n in "ACD")
    # B's residual is an azimuth bias of about the bump; the refit recovers it
    assert res["B"].bias_az_deg == pytest.approx(-1.0, abs=0.2)
    assert res["B"].correction["delta_heading_deg"] == pytest.approx(1.0, abs=0.1)


def test_three_sites_name_the_bumped_one(tmp_path):
    out, survey = build_run(tmp_path, {"B": 1.0}, sites=("A", "B", "C"))
    res = {r.site: r for r in check_run(out, survey)}
    assert res["B"].flagged and not res["A"].flagged and not res["C"].flagged
    assert "not judged" in res["A"].reason and "not judged" in res["C"].reason


def test_good_calibration_passes(tmp_path):
    out, survey = build_run(tmp_path, {})
    res = check_run(out, survey)
    assert not any(r.flagged for r in res)
    for r in res:
        assert r.n > 100
        assert r.rms_deg < 0.4          # ray noise (0.15 deg) plus the reference's own error
        assert abs(r.bias_az_deg) < 0.05 and abs(r.bias_el_deg) < 0.05
