"""compare(): a camera path made from a real ADS-B path with a known offset and noise."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from skyfix.adsb import FT_M, read_adsb, write_adsb_csv
from skyfix.cli import main
from skyfix.compare import compare, interpolate_tracks, smooth_track
from skyfix.errors import SkyfixError
from skyfix.frames import Geodetic, Runway, enu_to_geodetic, geodetic_to_enu
from skyfix.trajectory import make_trajectory, write_trajectory_csv

DATA = Path(__file__).parent / "data" / "adsb"
LAG_S = 0.45
SIG_CAM_M = 1.0
SIG_ADSB_H_M = 3.0
STEP_M = 25 * FT_M
ORIGIN = Geodetic(47.4630, 8.5500, 480.0)  # near Zurich runway 14 threshold
RUNWAY = Runway((0.0, 0.0, 0.0), 137.0, "14")


def _truth():
    """Final approach of DLH4TR into Zurich (real ADS-B, with real glitches such as a
    10 km altitude spike), made a smooth ENU path: glitches dropped, degree-5 fit in time."""
    df, _ = read_adsb(DATA / "noisy_landing.json.gz")
    df = df[df.t_unix_s >= df.t_unix_s.max() - 150]
    p = geodetic_to_enu(df.lat_deg, df.lon_deg, df.alt_m, ORIGIN)
    t = df.t_unix_s.to_numpy()
    med = pd.DataFrame(p).rolling(9, center=True, min_periods=1).median().to_numpy()
    ok = np.all(np.abs(p - med) < 30.0, axis=1)
    tm = t.mean()
    coef = [np.polyfit(t[ok] - tm, p[ok, j], 5) for j in range(3)]

    def f(tq):
        return np.column_stack([np.polyval(c, np.asarray(tq) - tm) for c in coef])

    return f, t[0] + 5, t[-1] - 5


def _scene(seed=3, lag_s=LAG_S, alt_shift_m=0.0, alt_kind="geometric"):
    rng = np.random.default_rng(seed)
    f, t0, t1 = _truth()
    tc = np.arange(t0 + 10, t1 - 10, 1 / 30)
    pc = f(tc) + rng.normal(0, SIG_CAM_M, (tc.size, 3))
    traj = make_trajectory(np.ones(tc.size), tc, pc, np.full(tc.size, 2.0),
                           np.full(tc.size, 2), ORIGIN)
    ta = np.arange(t0, t1, 0.5) + rng.uniform(0, 0.5, 1)
    pa = f(ta)
    pa[:, :2] += rng.normal(0, SIG_ADSB_H_M, (ta.size, 2))
    lat, lon, alt = enu_to_geodetic(pa, ORIGIN)
    alt = np.round((alt + alt_shift_m) / STEP_M) * STEP_M  # 25 ft steps
    ads = pd.DataFrame({"t_unix_s": ta + lag_s, "icao": "3c664e", "callsign": "DLH4TR",
                        "lat_deg": lat, "lon_deg": lon, "alt_m": alt, "alt_kind": alt_kind})
    return traj, ads


def test_known_offset_and_rms():
    traj, ads = _scene()
    # two glitches as in real feeds: an altitude spike and a position jump
    ads.loc[100, "alt_m"] += 10000.0
    ads.loc[150, "lat_deg"] += 0.02
    r = compare(traj, ads, origin=ORIGIN, runway=RUNWAY)
    assert r.n_rejected == 2
    assert r.icao == "3c664e" and r.offset_estimated
    # expected 1-sigma ~ 3.1 m / 70 m/s / sqrt(n): about 0.01 s
    assert 0.002 < r.offset_sigma_s < 0.03
    assert abs(r.offset_s - LAG_S) < max(3 * r.offset_sigma_s, 0.02)
    # time-matched figures: ADS-B horizontal noise on both axes plus interpolated camera
    # noise (~0.82 m per axis); vertical: quantization q / sqrt(12) plus camera noise
    exp_h = np.sqrt(2 * SIG_ADSB_H_M ** 2 + 2 * 0.67 * SIG_CAM_M ** 2)
    exp_v = np.sqrt(STEP_M ** 2 / 12 + 0.67 * SIG_CAM_M ** 2)
    assert r.rms_horizontal_m == pytest.approx(exp_h, rel=0.15)
    assert r.rms_vertical_m == pytest.approx(exp_v, rel=0.15)
    assert r.rms_3d_m == pytest.approx(np.hypot(exp_h, exp_v), rel=0.15)
    # the paper's close-point figures drop the along-path part: smaller, but not zero
    assert 0.5 * exp_v < r.vertical_profile_rms_m <= r.rms_vertical_m + 0.05
    assert 1.5 < r.horizontal_plane_rms_m < r.rms_horizontal_m
    for b in (r.bias_east_m, r.bias_north_m, r.bias_up_m, r.bias_along_m, r.bias_cross_m):
        assert abs(b) < 1.0
    assert not r.vertical_offset_applied and abs(r.vertical_offset_m) < 1.0
    assert r.n_matched == len(r.pairs) and r.n_matched >= 0.8 * r.n_adsb_overlap > 100
    assert r.frame["heading_deg"] == 137.0
    # pairs are in the runway frame: the approach runs along +x (heading 137 deg)
    assert np.polyfit(r.pairs.t_adsb_unix_s, r.pairs.x_rwy_adsb_m, 1)[0] > 50
    d = r.to_dict()
    json.dumps(d)  # serializable
    assert "pairs" not in d and "RMS vertical profile" in r.table()


def test_offset_matters_and_other_lags():
    traj, ads = _scene(seed=5, lag_s=-0.3)
    r = compare(traj, ads, origin=ORIGIN, runway=RUNWAY)
    assert abs(r.offset_s + 0.3) < max(3 * r.offset_sigma_s, 0.02)
    fixed = compare(traj, ads, origin=ORIGIN, runway=RUNWAY, offset_s=0.0)
    assert not fixed.offset_estimated
    # ~70 m/s * 0.3 s = 21 m along track if the offset is ignored
    assert fixed.rms_along_m > 15 and abs(fixed.bias_along_m) > 15
    assert r.rms_along_m < 5


def test_barometric_altitude_offset_is_estimated_and_flagged():
    traj, ads = _scene(seed=7, alt_shift_m=-42.0, alt_kind="barometric")
    r = compare(traj, ads, origin=ORIGIN, runway=RUNWAY)
    assert r.vertical_offset_applied
    assert r.vertical_offset_m == pytest.approx(42.0, abs=1.5)
    assert r.vertical_offset_sigma_m < 0.6
    assert r.rms_vertical_before_offset_m > 40 and r.rms_vertical_m < 3.0
    assert any("not ellipsoidal" in n for n in r.notes)
    raw = compare(traj, ads, origin=ORIGIN, runway=RUNWAY, vertical_offset="none")
    assert not raw.vertical_offset_applied and raw.rms_vertical_m > 40
    qnh = compare(traj, ads.assign(alt_kind="qnh"), origin=ORIGIN, runway=RUNWAY,
                  geoid_undulation_m=42.0)
    assert not qnh.vertical_offset_applied and qnh.rms_vertical_m < 3.0


def test_picks_the_right_aircraft_and_frame_without_survey():
    traj, ads = _scene(seed=11)
    decoy = ads.assign(icao="4b1234", lat_deg=ads.lat_deg + 0.05)
    other = traj.assign(track_id=0, lat_deg=traj.lat_deg + 0.051)  # also seen: the decoy
    r = compare(pd.concat([other, traj]), pd.concat([decoy, ads]), runway=None)
    assert r.icao == "3c664e" and r.track_ids == [1]
    assert any("track 0 left out" in n for n in r.notes)
    assert r.frame["runway_source"].startswith("motion")
    assert r.frame["heading_deg"] == pytest.approx(137.0, abs=15.0)  # approach to runway 14
    with pytest.raises(SkyfixError):
        compare(traj, ads.assign(t_unix_s=ads.t_unix_s + 1e5), origin=ORIGIN)


def test_interpolation_never_crosses_gaps():
    t = np.array([0.0, 1.0, 2.0, 10.0, 11.0])
    P = np.column_stack([t, 2 * t, np.zeros(5)])
    out, ok = interpolate_tracks([(t, P)], [0.5, 1.5, 5.0, 10.5, 12.0], max_gap_s=1.0)
    assert ok.tolist() == [True, True, False, True, False]
    assert out[0].tolist() == [0.5, 1.0, 0.0] and np.isnan(out[2]).all()
    # the local linear smoother keeps straight lines exactly
    tt = np.sort(np.random.default_rng(0).uniform(0, 10, 200))
    L = np.column_stack([3 * tt + 1, -tt, 0.5 * tt])
    assert np.allclose(smooth_track(tt, L, 0.3), L)


def _survey(tmp_path: Path) -> Path:
    root = tmp_path / "survey"
    for name in ("A", "B"):
        d = root / name
        d.mkdir(parents=True)
        (d / "camera.toml").write_text('model = "equidistant"\nwidth_px = 640\n'
                                       'height_px = 480\ncenter_px = [320.0, 240.0]\n'
                                       'px_per_deg = 2.4\nheading_deg = 0.0\n')
        (d / "seg-0001.mp4").write_bytes(b"")
        (d / "seg-0001.frames.csv").write_text("frame_index,t_unix_s\n0,1.0\n1,2.0\n")
    a = enu_to_geodetic(np.array([-300.0, 250.0, 0.0]), ORIGIN)
    b = enu_to_geodetic(np.array([-350.0, 600.0, 0.0]), ORIGIN)
    (root / "survey.toml").write_text(
        'name = "zrh"\n[origin]\n'
        f"lat_deg = {ORIGIN.lat_deg}\nlon_deg = {ORIGIN.lon_deg}\nalt_m = {ORIGIN.alt_m}\n"
        f'[runway]\nlat_deg = {ORIGIN.lat_deg}\nlon_deg = {ORIGIN.lon_deg}\n'
        f'alt_m = {ORIGIN.alt_m}\nheading_deg = 137.0\nname = "14"\n'
        + "".join(f'[[sites]]\nname = "{n}"\nlat_deg = {float(p[0])}\nlon_deg = {float(p[1])}\n'
                  f'alt_m = {float(p[2])}\ncamera = "{n}/camera.toml"\n'
                  f'videos = ["{n}/*.mp4"]\n' for n, p in (("A", a), ("B", b))))
    return root / "survey.toml"


def test_cli_compare(tmp_path, capsys):
    traj, ads = _scene()
    out = tmp_path / "OUT"
    write_trajectory_csv(traj, out / "trajectory.csv")
    write_adsb_csv(ads.assign(groundspeed_mps=np.nan, track_deg=np.nan,
                              vertical_rate_mps=np.nan, alt_baro_m=np.nan,
                              alt_geom_m=ads.alt_m), tmp_path / "adsb.csv")
    survey = _survey(tmp_path)
    rc = main(["compare", str(out / "trajectory.csv"), str(tmp_path / "adsb.csv"),
               "--survey", str(survey)])
    text = capsys.readouterr().out
    assert rc == 0 and "RMS horizontal plane" in text and "time offset" in text
    d = json.loads((out / "compare.json").read_text())
    assert abs(d["offset_s"] - LAG_S) < 0.05
    assert set(d["frame"]["sites_enu_m"]) == {"A", "B"}
    assert d["adsb_read"]["format"] == "skyfix" and d["adsb_read"]["n_bad"] == 0
    assert d["frame"]["runway_source"] == "runway 14"
    assert (out / "compare_pairs.csv").is_file() and (out / "compare_adsb.csv").is_file()
    rc = main(["compare", str(out / "trajectory.csv"), str(tmp_path / "adsb.csv"), "--json",
               "--offset", "0.45"])
    j = json.loads(capsys.readouterr().out)
    assert rc == 0 and j["offset_s"] == 0.45 and j["offset_estimated"] is False
    assert main(["compare", str(out / "trajectory.csv"), str(tmp_path / "nope.csv")]) == 2
