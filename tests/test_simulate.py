"""Tests of skyfix.simulate: survey validity, truth consistency, pixels, determinism, errors."""

from __future__ import annotations

import hashlib
import textwrap
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from skyfix.camera import load_camera_toml
from skyfix.errors import ConfigError, DataError
from skyfix.simulate import builtin_scenarios, load_scenario, read_truth, simulate
from skyfix.simulate.core import site_frame_times
from skyfix.simulate.paths import make_path
from skyfix.survey import load_survey
from skyfix.video import VideoReader

PX = 1.0


def _scenario(tmp_path: Path, body: str, name="s.toml") -> Path:
    p = tmp_path / name
    p.write_text(textwrap.dedent(body), encoding="utf-8")
    return p


CLEAN = """
name = "clean"
duration_s = {dur}
fps = 30.0
width_px = 480
[origin]
lat_deg = 35.0
lon_deg = 139.0
alt_m = 50.0
[sky]
cloud_cover = 0.0
noise_sigma = 0.0
sun = false
[distractors]
birds = 0
insects = 0
ground = 0
trees = 0
[video]
bitrate_bps = 4000000
[[sites]]
name = "A"
east_m = 0.0
north_m = 0.0
up_m = 1.5
clock_offset_s = 0.02
start_phase_s = 0.0
[sites.camera]
model = "equidistant"
px_per_deg = 2.4035
heading_deg = 30.0
[[aircraft]]
kind = "jet"
wingspan_m = 12.0
contrast = 0.6
t_start_s = {t_start}
[aircraft.path]
type = "level"
start_enu_m = [300.0, -200.0, 400.0]
heading_deg = 10.0
speed_mps = 60.0
"""


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    out = tmp_path_factory.mktemp("tiny")
    res = simulate(load_scenario("tiny"), out, seed=3, workers=1)
    return res


def test_bench_scenarios_load():
    # the surveys unlike the tuned ones that BENCHMARKS.md measures (bench/scenarios)
    files = sorted((Path(__file__).parents[1] / "bench" / "scenarios").glob("*.toml"))
    assert len(files) >= 2
    got = {f.stem: load_scenario(f) for f in files}
    m = got["mpeg4_1440"]
    cam = m.sites[0].camera
    assert (cam.width_px, cam.height_px, m.fps, m.video.codec) == (1440, 1080, 25.0, "mpeg4")
    c = got["clearsky_three_sites"]
    assert len(c.sites) == 3 and c.sites[0].camera_true.tilt_deg == pytest.approx(2.5)
    h = got["hover_drone_1080p"]
    assert [a.path["type"] for a in h.aircraft] == ["hover", "level"]
    assert not got["dusk_two_sites"].sites[0].write_center
    assert got["atsugi_10fps"].fps == 10.0
    s = got["atsugi_1920"].sites[0].camera
    assert (s.width_px, s.height_px) == (1920, 1920)
    assert [x.shake_rms_deg for x in got["atsugi_shake"].sites] == [0.05, 0.05]


def test_builtins_load_and_atsugi_geometry():
    names = builtin_scenarios()
    assert {"atsugi", "crossing", "three_sites", "tiny"} <= set(names)
    for n in names:
        load_scenario(n)
    s = load_scenario("atsugi")
    assert s.duration_s == 24 and s.fps == 30 and len(s.sites) == 2
    assert {x.clock_offset_s for x in s.sites} == {0.02, -0.02}
    for site in s.sites:
        assert site.camera.lens.px_per_deg == pytest.approx(4.807)
        assert (site.camera.width_px, site.camera.height_px) == (960, 960)
        # ~150 m north of the northern runway end
        assert 100 < site.position_enu[1] < 200
    p = make_path(s.aircraft[0].path, s.runway, s.origin)
    t = np.linspace(0, s.duration_s, 2401)
    P = p.position_enu(t)
    for site in s.sites:
        d = P - np.asarray(site.position_enu)
        el = np.degrees(np.arctan2(d[:, 2], np.hypot(d[:, 0], d[:, 1])))
        assert el.max() == pytest.approx(60.0, abs=3.0)
    # the path is a 3-degree glide path before touchdown
    x = (P[:, 1] - s.runway.position_enu[1])
    far = x > 300
    slope = np.polyfit(x[far], P[far, 2], 1)[0]
    assert np.degrees(np.arctan(slope)) == pytest.approx(3.0, abs=0.1)


def test_tiny_is_a_valid_survey_with_truth(tiny):
    survey = load_survey(tiny.survey_path, check_videos=True)
    assert [s.name for s in survey.sites] == ["A", "B"]
    assert survey.extra["simulator"]["truth"] == "truth"
    truth = read_truth(tiny.truth_dir)
    assert set(truth.labels) == {"A", "B"}
    assert truth.clock_offsets_s == {"A": 0.02, "B": -0.02}
    cols = {"frame_index", "t_true_unix_s", "object_id", "class", "u_px", "v_px", "size_px",
            "bbox_x_px", "bbox_y_px", "bbox_w_px", "bbox_h_px", "visible", "range_m"}
    for site in survey.sites:
        lab = truth.labels[site.name]
        assert cols <= set(lab.columns)
        assert set(lab["class"]) <= {"aircraft", "bird", "insect", "ground", "tree"}
        # occlusion: a visible fraction per row; visible only when mostly unhidden
        f = lab["visible_fraction"].to_numpy()
        assert np.all((f >= 0) & (f <= 1))
        assert np.all(f[lab.visible.to_numpy()] >= 0.2)
        assert np.all(lab.loc[f == 0, "bbox_w_px"] == 0)
        stamps = site.videos[0].timestamps()
        assert lab.frame_index.max() == len(stamps) - 1
        # clock convention: stamp = true time + offset (+ jitter)
        per_frame = lab.groupby("frame_index").t_true_unix_s.first()
        dt = stamps[per_frame.index.to_numpy()] - per_frame.to_numpy()
        off = truth.clock_offsets_s[site.name]
        jit = truth.sites[site.name]["clock_jitter_s"]
        assert np.all(np.abs(dt - off) <= 3 * jit + 1e-6)
        # the written camera is what the scenario says
        cam = load_camera_toml(site.camera_path)
        assert cam.lens.px_per_deg == pytest.approx(2.4035)
    assert (truth.trajectories.kind == "jet").all()
    assert (truth.labels["A"]["class"] == "aircraft").any()


def test_truth_trajectory_reprojects_onto_labels(tiny):
    truth = read_truth(tiny.truth_dir)
    traj = truth.trajectories.sort_values("t_unix_s")
    pos = truth.site_positions_enu()
    for site, lab in truth.labels.items():
        a = lab[lab["class"] == "aircraft"].sort_values("t_true_unix_s")
        assert len(a) > 50
        m = pd.merge_asof(a, traj, left_on="t_true_unix_s", right_on="t_unix_s",
                          direction="nearest", tolerance=2e-6)
        assert m.east_m.notna().all()  # every frame time is in trajectories.csv
        p = m[["east_m", "north_m", "up_m"]].to_numpy()
        u, v = truth.cameras[site].enu_to_pixel(p - pos[site])
        err = np.hypot(u - a.u_px.to_numpy(), v - a.v_px.to_numpy())
        assert err.max() < 0.01 * PX
        rng = np.linalg.norm(p - pos[site], axis=1)
        assert np.allclose(rng, a.range_m.to_numpy(), atol=1e-3)


def test_rendered_centroid_matches_label(tmp_path):
    scen = _scenario(tmp_path, CLEAN.format(dur=1.0, t_start=0.5))
    res = simulate(load_scenario(scen), tmp_path / "out", seed=1, workers=1)
    truth = read_truth(res.truth_dir)
    lab = truth.labels["A"]
    a = lab[(lab["class"] == "aircraft") & lab.visible]
    assert len(a) > 10
    frames = {}
    with VideoReader(tmp_path / "out" / "A" / "seg-0001.mp4") as rd:
        for f in rd:
            frames[f.index] = f.gray.astype(float)
    bg = frames[0]  # the aircraft appears at t = 0.5 s; the sky is static here
    n_checked = 0
    for row in a.itertuples():
        if row.frame_index % 3:
            continue
        x0, y0 = row.bbox_x_px - 4, row.bbox_y_px - 4
        x1, y1 = row.bbox_x_px + row.bbox_w_px + 4, row.bbox_y_px + row.bbox_h_px + 4
        d = bg[y0:y1, x0:x1] - frames[row.frame_index][y0:y1, x0:x1]
        d[d < 3] = 0  # compression noise floor
        ys, xs = np.mgrid[y0:y1, x0:x1]
        cu, cv = (d * xs).sum() / d.sum(), (d * ys).sum() / d.sum()
        assert np.hypot(cu - row.centroid_u_px, cv - row.centroid_v_px) < 1.0 * PX
        # a far aircraft: its drawn centroid is also its reference point
        assert row.range_m > 400 and row.size_px < 12
        assert np.hypot(cu - row.u_px, cv - row.v_px) < 1.0 * PX
        n_checked += 1
    assert n_checked >= 4


def _digest(folder: Path) -> dict:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def test_same_seed_same_bytes(tmp_path):
    body = (CLEAN.format(dur=0.5, t_start=0.0)
            .replace("birds = 0", "birds = 2").replace("trees = 0", "trees = 2")
            .replace("insects = 0", "insects = 1").replace("ground = 0", "ground = 1")
            .replace("cloud_cover = 0.0", "cloud_cover = 0.5")
            .replace("noise_sigma = 0.0", "noise_sigma = 2.0"))
    scen = load_scenario(_scenario(tmp_path, body))
    a = _digest(simulate(scen, tmp_path / "a", seed=5, workers=1).survey_path.parent)
    b = _digest(simulate(scen, tmp_path / "b", seed=5, workers=1).survey_path.parent)
    c = _digest(simulate(scen, tmp_path / "c", seed=6, workers=1).survey_path.parent)
    assert a == b
    assert a["A/seg-0001.mp4"] != c["A/seg-0001.mp4"]


def test_dropped_frames_and_phase(tmp_path):
    body = CLEAN.format(dur=1.0, t_start=0.0).replace(
        'clock_offset_s = 0.02', 'clock_offset_s = 0.02\ndropped_frames = [5, 6]\n'
                                 'clock_jitter_s = 0.0')
    scen = load_scenario(_scenario(tmp_path, body))
    t_true, stamp, dropped, phase = site_frame_times(scen, 0, seed=0)
    assert dropped == [5, 6] and phase == 0.0
    assert len(t_true) == 28
    gaps = np.diff(t_true) * 30
    assert np.allclose(gaps[gaps > 1.5], 3.0) and (gaps > 1.5).sum() == 1
    assert np.allclose(stamp - t_true, 0.02)


def test_install_error_true_camera_differs(tmp_path):
    body = CLEAN.format(dur=0.2, t_start=0.0).replace(
        '[[aircraft]]', '[sites.install_error]\nheading_deg = 2.0\ntilt_deg = 1.0\n'
                        'tilt_azimuth_deg = 90.0\ncenter_dx_px = 3.0\n\n[[aircraft]]')
    body = body.replace('[sites.camera]', 'write_center = false\n[sites.camera]')
    res = simulate(load_scenario(_scenario(tmp_path, body)), tmp_path / "o", workers=1)
    written = (tmp_path / "o" / "A" / "camera.toml").read_text()
    assert "center_px" not in written and "heading_deg = 30.0" in written
    truth = read_truth(res.truth_dir)
    cam = truth.cameras["A"]
    assert cam.heading_deg == pytest.approx(32.0) and cam.tilt_deg == pytest.approx(1.0)
    assert cam.lens.cx_px == pytest.approx(239.5 + 3.0)
    survey = load_survey(res.survey_path)
    assert survey.sites[0].camera is None  # detect must find the lens circle


@pytest.mark.parametrize("edit, key", [
    (("px_per_deg = 2.4035", "px_per_deg = -1.0"), "sites[0].camera.px_per_deg"),
    (("speed_mps = 60.0", "speed = 60.0"), "aircraft[0].path.speed"),
    (('type = "level"', 'type = "loop"'), "aircraft[0].path.type"),
    (('type = "level"', 'type = "approach"'), "aircraft[0].path.type"),
    (("duration_s = 1.0", "duration_s = -1.0"), "duration_s"),
    (('kind = "jet"', 'kind = "glider"'), "aircraft[0].kind"),
    (("cloud_cover = 0.0", "cloud_cover = 2.0"), "sky.cloud_cover"),
    (('name = "A"', 'name = "A B"'), "sites[0].name"),
    (("width_px = 480", "width_px = 481"), "width_px"),
])
def test_bad_scenario_names_the_key(tmp_path, edit, key):
    body = CLEAN.format(dur=1.0, t_start=0.0).replace(*edit)
    p = _scenario(tmp_path, body)
    with pytest.raises(ConfigError) as ei:
        load_scenario(p)
    assert ei.value.key == key
    assert str(p) in str(ei.value)


def test_drone_kind_loads_with_its_real_size(tmp_path):
    body = (CLEAN.format(dur=1.0, t_start=0.0).replace('kind = "jet"', 'kind = "drone"')
            .replace("wingspan_m = 12.0", "wingspan_m = 0.8"))
    sc = load_scenario(_scenario(tmp_path, body))
    a = sc.aircraft[0]
    assert (a.kind, a.wingspan_m, a.length_m) == ("drone", 0.8, pytest.approx(0.8))
    with pytest.raises(ConfigError) as ei:
        load_scenario(_scenario(tmp_path, body.replace("wingspan_m = 0.8", "wingspan_m = 0.1"),
                                "bad.toml"))
    assert ei.value.key == "aircraft[0].wingspan_m"


def test_unknown_builtin_and_bad_toml(tmp_path, monkeypatch):
    with pytest.raises(ConfigError):
        load_scenario("no_such_scenario")
    with pytest.raises(ConfigError):
        load_scenario(tmp_path / "missing.toml")
    monkeypatch.chdir(tmp_path)
    (tmp_path / "tiny").mkdir()  # an output folder named like the scenario
    assert load_scenario("tiny").name == "tiny"
    p = _scenario(tmp_path, "name = [", "bad.toml")
    with pytest.raises(ConfigError) as ei:
        load_scenario(p)
    assert "bad.toml" in str(ei.value)


def test_trajectory_file_path_and_adsb_table(tmp_path):
    from skyfix.frames import Geodetic, enu_to_geodetic

    origin = Geodetic(35.0, 139.0, 50.0)
    t = np.arange(0, 20.0, 0.5)
    enu = np.stack([100 + 50 * t, -300 + 10 * t, 200 + 2 * t], -1)
    lat, lon, alt = enu_to_geodetic(enu, origin)
    pd.DataFrame({"t_s": t, "lat_deg": lat, "lon_deg": lon, "alt_m": alt}).to_csv(
        tmp_path / "traj.csv", index=False)
    adsb = pd.DataFrame({"t_unix_s": 1653030000.0 + t, "icao24": "abc123", "lat": lat,
                         "lon": lon, "alt_ft": alt / 0.3048})
    other = adsb.assign(icao24="zzz999", lat=adsb.lat + 0.1)
    pd.concat([adsb, other]).to_csv(tmp_path / "adsb.csv", index=False)
    base = CLEAN.format(dur=1.0, t_start=0.0)
    for path_tbl in ('type = "file"\nfile = "traj.csv"',
                     'type = "file"\nfile = "adsb.csv"\nselect = "abc123"\n'
                     'select_column = "icao24"'):
        body = base.split("[aircraft.path]")[0] + "[aircraft.path]\n" + path_tbl + "\n"
        body = body.replace("[origin]\nlat_deg = 35.0", "start_unix_s = 1653030000.0\n"
                                                        "[origin]\nlat_deg = 35.0")
        scen = load_scenario(_scenario(tmp_path, body))
        path = make_path(scen.aircraft[0].path, None, scen.origin, scen.start_unix_s)
        tt = np.array([0.25, 7.3, 15.0])
        want = np.stack([100 + 50 * tt, -300 + 10 * tt, 200 + 2 * tt], -1)
        assert np.allclose(path.position_enu(tt), want, atol=1e-3)
    body = base.split("[aircraft.path]")[0] + '[aircraft.path]\ntype = "file"\nfile = "nope.csv"\n'
    with pytest.raises(ConfigError) as ei:
        load_scenario(_scenario(tmp_path, body))
    assert ei.value.key == "aircraft[0].path.file"
    (tmp_path / "bad.csv").write_text("a,b\n1,2\n3,4\n")
    from skyfix.simulate.paths import read_trajectory_table

    with pytest.raises(DataError):
        read_trajectory_table(tmp_path / "bad.csv")


def test_cli_errors_without_traceback(tmp_path, capsys):
    from skyfix.cli import main

    p = _scenario(tmp_path, CLEAN.format(dur=1.0, t_start=0.0).replace(
        "fps = 30.0", "fps = 0.0"))
    rc = main(["simulate", str(p), "-o", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert rc == 2 and "fps" in err and "Traceback" not in err
    assert main(["simulate", "--list"]) == 0
    assert "atsugi" in capsys.readouterr().out


def test_segments_and_kannala_brandt_camera(tmp_path):
    body = CLEAN.format(dur=1.0, t_start=0.0).replace(
        "bitrate_bps = 4000000", "bitrate_bps = 2000000\nsegment_s = 0.5").replace(
        'model = "equidistant"\npx_per_deg = 2.4035',
        'model = "kannala_brandt"\nfx = 137.7\nfy = 137.7\nk = [0.0, -0.01, 0.0, 0.0]')
    res = simulate(load_scenario(_scenario(tmp_path, body)), tmp_path / "o", workers=1)
    survey = load_survey(res.survey_path, check_videos=True)
    assert [v.video.name for v in survey.sites[0].videos] == ["seg-0001.mp4", "seg-0002.mp4"]
    t = np.concatenate([v.timestamps() for v in survey.sites[0].videos])
    assert len(t) == 30 and np.all(np.diff(t) > 0)
    truth = read_truth(res.truth_dir)
    lab = truth.labels["A"]
    assert set(lab.video) == {"seg-0001.mp4", "seg-0002.mp4"}
    assert lab.groupby("video").frame_index.max().tolist() == [14, 14]
    assert truth.cameras["A"].lens.name == "kannala_brandt"
    a = lab[lab["class"] == "aircraft"]
    traj = truth.trajectories.sort_values("t_unix_s")
    m = pd.merge_asof(a.sort_values("t_true_unix_s"), traj, left_on="t_true_unix_s",
                      right_on="t_unix_s", direction="nearest", tolerance=2e-6)
    u, v = truth.cameras["A"].enu_to_pixel(m[["east_m", "north_m", "up_m"]].to_numpy()
                                           - truth.site_positions_enu()["A"])
    assert np.allclose(u, m.u_px, atol=1e-6) and np.allclose(v, m.v_px, atol=1e-6)


def test_adsb_file_through_the_pluggable_reader(tmp_path):
    from skyfix.frames import Geodetic, geodetic_to_enu
    from skyfix.simulate.paths import read_trajectory_table

    src = Path(__file__).parent / "data" / "adsb" / "trace_full_ac671b.json.gz"
    tab = read_trajectory_table(src, "adsb", select="AC671B")  # case-insensitive select
    assert len(tab) > 100 and list(tab.columns) == ["t_unix_s", "lat_deg", "lon_deg", "alt_m"]
    r = tab.iloc[len(tab) // 2]
    body = f"""
name = "adsb"
start_unix_s = {float(tab.t_unix_s.iloc[0])!r}
duration_s = 1.0
[origin]
lat_deg = {float(r.lat_deg)!r}
lon_deg = {float(r.lon_deg)!r}
alt_m = 0.0
[[sites]]
name = "A"
east_m = 0.0
north_m = 0.0
up_m = 1.5
[[aircraft]]
[aircraft.path]
type = "file"
file = "{src}"
format = "adsb"
select = "ac671b"
"""
    scen = load_scenario(_scenario(tmp_path, body))
    path = make_path(scen.aircraft[0].path, None, scen.origin, scen.start_unix_s)
    p = path.position_enu(np.array([r.t_unix_s - scen.start_unix_s]))[0]
    want = geodetic_to_enu(r.lat_deg, r.lon_deg, r.alt_m, Geodetic(r.lat_deg, r.lon_deg, 0.0))
    assert np.allclose(p, want, atol=1e-3)


def test_atsugi_survey_has_the_runway(tmp_path):
    from dataclasses import replace

    scen = replace(load_scenario("atsugi"), duration_s=0.1)
    res = simulate(scen, tmp_path / "a", workers=1)
    survey = load_survey(res.survey_path, check_videos=True)
    assert survey.runway is not None and survey.runway.heading_deg == 190.0
    assert np.allclose(survey.runway.origin_enu, 0.0, atol=1e-6)
    for s in survey.sites:
        assert s.camera.width_px == 960 and s.camera.lens.px_per_deg == pytest.approx(4.807)
        assert 100 < s.position_enu[1] < 200      # ~150 m north of the threshold
    truth = read_truth(res.truth_dir)
    assert sorted(truth.clock_offsets_s.values()) == [-0.02, 0.02]


def test_example_scenarios_load():
    ex = Path(__file__).resolve().parents[1] / "examples" / "scenarios"
    files = sorted(ex.glob("*.toml"))
    assert len(files) >= 5
    for f in files:
        scen = load_scenario(f)
        assert scen.sites and scen.aircraft
        for a in scen.aircraft:  # every path evaluates (file paths resolve next to the TOML)
            p = make_path(a.path, scen.runway, scen.origin, scen.start_unix_s)
            lo, hi = p.t_range_s
            t = np.clip(np.array([0.0, scen.duration_s]), lo, hi)
            assert np.all(np.isfinite(p.position_enu(t)))
