"""Tests of skyfix.noise: reference values of the standards, emission time, back-propagation."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from scipy import signal
from scipy.io import wavfile

from skyfix.errors import DataError
from skyfix.frames import Geodetic, enu_to_geodetic
from skyfix.noise import (
    Atmosphere, NoiseOptions, Path3D, Receiver, a_weighting_db, air_absorption_db_per_m,
    analyse_noise, event_metrics, solve_emission_time,
)
from skyfix.noise.acoustics import (
    G_BASE10, band_index, band_label, exact_midband_hz, parse_band_label, speed_of_sound_mps,
)
from skyfix.noise.filters import a_weighting_sos, analyse_signal, band_indices, band_sos
from skyfix.noise.levels import levels_from_frame
from skyfix.noise.synthetic import simulate_levels
from skyfix.trajectory import make_trajectory

ORIGIN = Geodetic(35.0, 139.0, 10.0)
T0 = 1.7e9

# ISO 9613-2:1996 Table 2: atmospheric attenuation coefficient alpha, dB/km, at the octave
# band midband frequencies 63 Hz .. 8 kHz, computed by the standard from ISO 9613-1 at
# 101.325 kPa. Printed to one decimal below 10 dB/km, three figures above.
ISO9613_2_TABLE2 = {
    (10.0, 70.0): (0.1, 0.4, 1.0, 1.9, 3.7, 9.7, 32.8, 117.0),
    (20.0, 70.0): (0.1, 0.3, 1.1, 2.8, 5.0, 9.0, 22.9, 76.6),
    (30.0, 70.0): (0.1, 0.3, 1.0, 3.1, 7.4, 12.7, 23.1, 59.3),
    (15.0, 20.0): (0.3, 0.6, 1.2, 2.7, 8.2, 28.2, 88.8, 202.0),
    (15.0, 50.0): (0.1, 0.5, 1.2, 2.2, 4.2, 10.8, 36.2, 129.0),
    (15.0, 80.0): (0.1, 0.3, 1.1, 2.4, 4.1, 8.3, 23.7, 82.8),
}

# IEC 61672-1:2013 Table 3: A-weighting at the nominal frequencies (design goal, dB).
IEC61672_A = {10: -70.4, 12.5: -63.4, 16: -56.7, 20: -50.5, 25: -44.7, 31.5: -39.4, 40: -34.6,
              50: -30.2, 63: -26.2, 80: -22.5, 100: -19.1, 125: -16.1, 160: -13.4, 200: -10.9,
              250: -8.6, 315: -6.6, 400: -4.8, 500: -3.2, 630: -1.9, 800: -0.8, 1000: 0.0,
              1250: 0.6, 1600: 1.0, 2000: 1.2, 2500: 1.3, 3150: 1.2, 4000: 1.0, 5000: 0.5,
              6300: -0.1, 8000: -1.1, 10000: -2.5, 12500: -4.3, 16000: -6.6, 20000: -9.3}


@pytest.mark.parametrize("atm", sorted(ISO9613_2_TABLE2))
def test_iso9613_absorption_matches_published_table(atm):
    t_c, rh = atm
    fm = exact_midband_hz(np.arange(-12, 12, 3))  # 63 Hz .. 8 kHz, exact midband
    got = 1000.0 * air_absorption_db_per_m(fm, t_c, rh, 101.325)
    want = np.array(ISO9613_2_TABLE2[atm])
    # half a unit of the printed digit; 0.06 covers the one known print-rounding cell
    # (15 C / 80 % / 1 kHz computes to 4.15 and is printed 4.1)
    tol = np.where(want < 100, 0.06, 0.5 + 1e-9)
    tol = np.where((want >= 10) & (want < 100), 0.05 + 1e-9, tol)
    assert np.all(np.abs(got - want) <= tol), (got.round(3), want)


def test_iso9613_pressure_and_frequency_dependence():
    # classical absorption dominates far above both relaxation frequencies: ~ f^2
    a1 = air_absorption_db_per_m(2e6, 20, 50)
    a2 = air_absorption_db_per_m(4e6, 20, 50)
    assert a2 / a1 == pytest.approx(4.0, rel=0.01)
    # classical term alone: 8.686 * 1.84e-11 f^2 dB/m at T0 and pr
    assert a2 == pytest.approx(8.686 * 1.84e-11 * 16e12, rel=0.01)
    # lower pressure changes the result (the formula uses pa/pr, not a constant)
    assert air_absorption_db_per_m(1000, 20, 50, 80.0) != pytest.approx(
        air_absorption_db_per_m(1000, 20, 50, 101.325), rel=1e-3)
    with pytest.raises(ValueError):
        air_absorption_db_per_m(1000, 20, 120)


def test_a_weighting_matches_iec61672_table():
    nominal = np.array(sorted(IEC61672_A))
    got = a_weighting_db(exact_midband_hz(band_index(nominal)))
    want = np.array([IEC61672_A[f] for f in nominal])
    assert np.max(np.abs(got - want)) <= 0.051  # table rounded to 0.1 dB


@pytest.mark.parametrize("fs", [48000.0, 96000.0])
def test_digital_a_weighting_within_class1_of_table(fs):
    sos = a_weighting_sos(fs)
    nominal = np.array([20, 31.5, 63, 100, 250, 500, 1000, 2000, 4000, 8000, 10000])
    _, h = signal.sosfreqz(sos, worN=exact_midband_hz(band_index(nominal)), fs=fs)
    got = 20 * np.log10(np.abs(h))
    want = np.array([IEC61672_A[f] for f in nominal])
    # IEC 61672-1:2013 class 1 acceptance limits at these frequencies (+, -) dB
    upper = np.array([2.5, 2.0, 1.5, 1.5, 1.4, 1.4, 1.1, 1.6, 1.6, 2.1, 2.6])
    lower = np.array([2.5, 2.0, 1.5, 1.5, 1.4, 1.4, 1.1, 1.6, 1.6, 3.1, 3.6])
    assert np.all(got - want <= upper) and np.all(want - got <= lower), got - want
    assert abs(got[6]) < 1e-6
    if fs >= 96000:  # the analyse path runs the filter at >= 96 kHz
        assert np.max(np.abs(got[:-1] - want[:-1])) < 0.2


# Class 1 limits on relative attenuation (dB) at normalized frequencies G^x (x = breakpoints
# of IEC 61260 / ANSI S1.11-2004 for octave bands; for 1/b-octave bands the same limits hold
# at Omega = 1 + ((G^(1/2b) - 1)/(G^(1/2) - 1)) (G^x - 1)).
_X = np.array([0.0, 1 / 8, 1 / 4, 3 / 8, 1 / 2, 1, 2, 3, 4])
_MIN_ATT = np.array([-0.3, -0.3, -0.3, -0.3, 2.0, 17.5, 42.0, 61.0, 70.0])
_MAX_ATT = np.array([0.3, 0.4, 0.6, 1.3, 5.0, np.inf, np.inf, np.inf, np.inf])


@pytest.mark.parametrize("fraction", [1, 3])
def test_band_filters_meet_iec61260_class1(fraction):
    fs = 48000.0
    for k in band_indices(fraction, 31.5, 8000.0):
        fm = float(exact_midband_hz(k))
        g = G_BASE10
        om = 1 + ((g ** (1 / (2 * fraction)) - 1) / (g ** 0.5 - 1)) * (g ** _X - 1)
        for f, lo, hi in ((fm * om, _MIN_ATT, _MAX_ATT), (fm / om, _MIN_ATT, _MAX_ATT)):
            keep = f < 0.49 * fs
            _, h = signal.sosfreqz(band_sos(k, fraction, fs), worN=f[keep], fs=fs)
            att = -20 * np.log10(np.abs(h))
            assert np.all(att >= lo[keep] - 1e-9) and np.all(att <= hi[keep] + 1e-9), \
                (band_label(k), fraction, att.round(2))


def test_band_labels_and_speed_of_sound():
    assert parse_band_label("63Hz") == -12 and parse_band_label("1kHz") == 0
    assert parse_band_label("31.5Hz") == -15 and parse_band_label("70Hz") is None
    assert band_label(-15) == "31.5Hz" and band_label(9) == "8000Hz"
    assert speed_of_sound_mps(0.0) == pytest.approx(331.3)
    assert speed_of_sound_mps(20.0) == pytest.approx(343.2, abs=0.1)


def test_wav_analysis_of_calibrated_tones(tmp_path):
    fs = 48000
    t = np.arange(int(4 * fs)) / fs
    cal_db = 120.0  # a mean square of 1 is 120 dB
    # 1 kHz at 94 dB and 125 Hz at 80 dB: mean square 10^((L - C)/10), amplitude sqrt(2 ms)
    a1 = np.sqrt(2 * 10 ** ((94 - cal_db) / 10))
    a2 = np.sqrt(2 * 10 ** ((80 - cal_db) / 10))
    x = a1 * np.sin(2 * np.pi * 1000 * t) + a2 * np.sin(2 * np.pi * 125 * t)
    path = tmp_path / "m.wav"
    wavfile.write(path, fs, (x * 32767).astype(np.int16))
    from skyfix.noise.filters import analyse_wav, calibration_from_wav
    df = analyse_wav(path, cal_db + 20 * np.log10(32767 / 32768), t0_unix_s=T0, fraction=1,
                     interval_s=0.125)
    mid = df.iloc[8:-2]
    assert np.allclose(mid["L_1000Hz"], 94.0, atol=0.1)
    assert np.allclose(mid["L_125Hz"], 80.0, atol=0.1)
    assert np.all(mid["L_4000Hz"] < 94 - 42)  # two octaves off: class 1 >= 42 dB down
    la_want = 10 * np.log10(10 ** (94 / 10) + 10 ** ((80 - 16.1) / 10))
    assert np.allclose(mid["LA_dB"], la_want, atol=0.1)
    assert np.allclose(mid["LAFmax_dB"], la_want, atol=0.2)
    assert df.t_unix_s.iloc[0] == pytest.approx(T0 + 0.0625)
    # a calibrator recording (94 dB at 1 kHz) recovers the offset
    cal = tmp_path / "cal.wav"
    wavfile.write(cal, fs, (a1 * np.sin(2 * np.pi * 1000 * t) * 32767).astype(np.int16))
    assert calibration_from_wav(cal, 94.0) == pytest.approx(cal_db + 20 * np.log10(32767 / 32768),
                                                            abs=0.05)
    bad = tmp_path / "bad.wav"
    bad.write_text("not a wav")
    with pytest.raises(DataError, match="bad.wav"):
        analyse_wav(bad, 100.0, t0_unix_s=T0)


def test_band_energy_sums_to_broadband():
    rng = np.random.default_rng(3)
    fs = 48000.0
    x = signal.sosfilt(signal.butter(4, [200, 4000], "bandpass", fs=fs, output="sos"),
                       rng.normal(0, 0.1, int(3 * fs)))
    df = analyse_signal(x, fs, 100.0, fraction=3, interval_s=0.5, f_lo_hz=50, f_hi_hz=16000)
    bands = [c for c in df.columns if c.startswith("L_")]
    total = 10 * np.log10(np.sum(10 ** (df[bands].to_numpy() / 10), axis=1))
    want = 10 * np.log10(np.mean(x[: len(df) * int(0.5 * fs)] ** 2)) + 100.0
    assert total[1:].mean() == pytest.approx(want, abs=0.3)


def test_level_table_validation():
    df = pd.DataFrame({"t_unix_s": [1.0, 2.0, 3.0], "L_63Hz": [50, 51, 52],
                       "L_1000Hz": [60, 61, 62]})
    lv = levels_from_frame(df, "x.csv")
    assert lv.bands == [-12, 0]
    assert lv.la_db[0] == pytest.approx(10 * np.log10(10 ** ((50 - 26.2) / 10) + 10 ** 6.0),
                                        abs=0.02)
    with pytest.raises(DataError, match="x.csv.*L_70Hz"):
        levels_from_frame(df.assign(L_70Hz=1.0), "x.csv")
    with pytest.raises(DataError, match="line 3"):
        levels_from_frame(df.assign(t_unix_s=[1.0, 1.0, 3.0]), "x.csv")
    with pytest.raises(DataError, match="neither"):
        levels_from_frame(df[["t_unix_s"]], "x.csv")
    iso = df.drop(columns="t_unix_s").assign(
        time_utc=["2024-06-01T10:00:00", "2024-06-01T10:00:01", "2024-06-01T12:00:02+02:00"])
    lv2 = levels_from_frame(iso, "x.csv")
    t_want = pd.Timestamp("2024-06-01T10:00:00", tz="UTC").timestamp()
    assert np.allclose(lv2.t_unix_s, t_want + np.arange(3))
    with pytest.raises(DataError, match="line 3.*time_utc|time_utc.*line"):
        levels_from_frame(iso.assign(time_utc=["2024-06-01T10:00:00", "noon", "x"]), "x.csv")


def _straight(p0, v0):
    p0, v0 = np.asarray(p0, float), np.asarray(v0, float)
    return (lambda t: p0 + (np.atleast_1d(t) - T0)[:, None] * v0,
            lambda t: np.broadcast_to(v0, (len(np.atleast_1d(t)), 3)))


def _true_emission(p0, v0, rcv, t_r, c):
    """Analytic emission time on a straight line: |d0 + V s| = c (tau - s), s = t_e - T0."""
    d0, V = np.asarray(p0, float) - rcv, np.asarray(v0, float)
    tau = np.asarray(t_r) - T0
    a = V @ V - c * c
    b = 2 * (d0 @ V) + 2 * c * c * tau
    cc = d0 @ d0 - c * c * tau ** 2
    roots = np.stack([(-b + s * np.sqrt(b * b - 4 * a * cc)) / (2 * a) for s in (1, -1)])
    s = np.where(roots[0] <= tau, roots[0], roots[1])
    ps = d0 + s[:, None] * V
    ang = np.arccos((-ps @ V) / (np.linalg.norm(ps, axis=1) * np.linalg.norm(V)))
    return T0 + s, ang


def test_emission_time_matches_analytic_straight_line():
    p0, v0, rcv = [-800.0, 40.0, 60.0], [120.0, 10.0, 5.0], np.array([5.0, -3.0, 1.0])
    pos, _ = _straight(p0, v0)
    tt = T0 + np.arange(0, 14, 0.1)
    path = Path3D.from_samples(tt, pos(tt))
    c = float(speed_of_sound_mps(10.0))
    tr = T0 + np.linspace(3, 14, 200)
    te, inside = solve_emission_time(path, tr, rcv, c)
    want, _ = _true_emission(p0, v0, rcv, tr, c)
    assert np.max(np.abs(te[inside] - want[inside])) < 1e-6
    assert inside.sum() > 150 and not inside[-1] is True


def _traj(pos, t, sigma=1.0, noise=0.0, seed=0, track=1):
    p = pos(t) + np.random.default_rng(seed).normal(0, noise, (len(t), 3))
    return make_trajectory(np.full(len(t), track), t, p, np.full(len(t), sigma),
                           np.full(len(t), 2), ORIGIN)


def test_synthetic_source_power_recovered_within_half_db_per_band():
    """A point source with known band powers and directivity, heard with delay, spreading and
    ISO 9613-1 absorption (and a 20 dB background), gives back its power within 0.5 dB."""
    p0, v0 = [-1500.0, 30.0, 120.0], [70.0, 0.0, -2.0]
    pos, vel = _straight(p0, v0)
    rcv_enu = np.array([30.0, -20.0, 1.2])
    bands = list(range(-12, 12, 3))  # 63 Hz .. 8 kHz octaves
    lw0 = dict(zip(bands, [130.0, 132, 134, 133, 130, 127, 122, 115]))

    def lw(ang, k):
        return lw0[k] + 4.0 * np.cos(ang) - 2.0 * np.cos(2 * ang)

    atm = Atmosphere(15.0, 60.0, 100.0)
    lv = simulate_levels(pos, vel, (T0, T0 + 43), rcv_enu, bands, lw, atm, interval_s=0.1,
                         record_s=(T0 - 60, T0 + 120))
    t = T0 + np.arange(5, 38, 0.1)
    traj = _traj(pos, t, sigma=1.7, noise=1.0, seed=1)
    # the receiver given in WGS84: the analysis converts it (frame independence)
    lat, lon, alt = enu_to_geodetic(rcv_enu, ORIGIN)
    rec = Receiver("M1", lv, geodetic=Geodetic(float(lat), float(lon), float(alt)),
                   level_sigma_db=0.3)
    res = analyse_noise(traj, [rec], atm, NoiseOptions())
    v = res.emission[res.emission.valid]
    assert len(v) > 250
    # truth at the true emission time of each reception interval
    _, ang_true = _true_emission(p0, v0, rcv_enu, v.t_reception_unix_s.to_numpy(), atm.c_mps)
    assert np.max(np.abs(np.radians(v.emission_angle_deg) - ang_true)) < np.radians(2.5)
    assert v.emission_angle_deg.min() < 30 and v.emission_angle_deg.max() > 150
    # the receiver is right of the path (flight +x at y=30, receiver y=-20) and below it
    side = v.sideline_angle_deg[v.emission_angle_deg.between(60, 120)]
    assert np.all(side.between(-45, -5)), side.describe()
    for k in bands:
        col = f"LW_{band_label(k)}_dB"
        err = v[col].to_numpy() - lw(ang_true, k)
        ok = np.isfinite(err)
        assert ok.sum() >= 50, band_label(k)
        assert np.max(np.abs(err[ok])) < 0.5, (band_label(k), np.nanmax(np.abs(err)))
        # the 1-sigma includes the stated level sigma and the position term
        assert np.all(v[f"sigma_LW_{band_label(k)}_dB"][ok] >= 0.3)
    # level at the reference distance is power minus 10 log10(4 pi 100^2)
    assert np.allclose(v["Lref_1000Hz_dB"] - v["LW_1000Hz_dB"], -10 * np.log10(4 * np.pi * 1e4),
                       equal_nan=True)
    d = res.directivity
    d1k = d[d.band == "1000Hz"]
    assert len(d1k) >= 12
    truth_bin = lw(np.radians(d1k.angle_deg.to_numpy()), 0)
    assert np.max(np.abs(d1k.LW_dB - truth_bin)) < 0.5
    ev = res.events.iloc[0]
    assert ev.complete and ev.t10_s > 3


def test_fast_close_pass_needs_the_emission_delay():
    """A 150 m/s pass 30 m from the microphone: solving the delay recovers the power within
    0.5 dB; using the position at reception time is off by several dB."""
    p0, v0 = [-600.0, 10.0, 30.0], [150.0, 0.0, 0.0]
    pos, vel = _straight(p0, v0)
    rcv = np.array([0.0, 0.0, 1.2])
    bands = [-9, 0, 6]

    def lw(ang, k):
        return 140.0 + 8.0 * np.cos(ang)

    atm = Atmosphere(20.0, 70.0, 101.325)
    lv = simulate_levels(pos, vel, (T0 - 5, T0 + 13), rcv, bands, lw, atm, interval_s=0.05,
                         step_s=0.001, record_s=(T0 - 20, T0 + 40))
    t = T0 + np.arange(0, 8, 0.05)
    traj = _traj(pos, t, sigma=0.5)
    # the columns the fuse stage adds: ENU velocity (some unknown) and per-axis sigmas
    v = vel(t).copy()
    v[::7] = np.nan
    traj = traj.assign(ve_mps=v[:, 0], vn_mps=v[:, 1], vu_mps=v[:, 2], sigma_east_m=0.3,
                       sigma_north_m=0.3, sigma_up_m=np.where(np.arange(len(t)) % 5, 0.2, np.nan))
    errs = {}
    for solve in (True, False):
        res = analyse_noise(traj, [Receiver("M", lv, enu_m=tuple(rcv))], atm,
                            NoiseOptions(solve_delay=solve))
        v = res.emission[res.emission.valid]
        _, ang = _true_emission(p0, v0, rcv, v.t_reception_unix_s.to_numpy(), atm.c_mps)
        errs[solve] = max(np.nanmax(np.abs(v[f"LW_{band_label(k)}_dB"] - lw(ang, k)))
                          for k in bands)
        if solve:
            assert len(v) > 100 and v.delay_s.min() < 0.15 and v.delay_s.max() > 1.0
    assert errs[True] < 0.5
    assert errs[False] > 3.0


def test_ground_models():
    lv = simulate_levels(*_straight([-500, 0, 80], [60, 0, 0]), (T0, T0 + 16), [0, 0, 1.2], [0],
                         lambda a, k: 120.0 + 0 * a, Atmosphere(), ground="image",
                         record_s=(T0 - 30, T0 + 60))
    traj = _traj(_straight([-500, 0, 80], [60, 0, 0])[0], T0 + np.arange(1, 15, 0.1))
    for ground, expect_ok in (("image", True), ("none", False)):
        res = analyse_noise(traj, [Receiver("M", lv, enu_m=(0, 0, 1.2), height_m=1.2)],
                            Atmosphere(), NoiseOptions(ground=ground))
        v = res.emission[res.emission.valid]
        err = np.abs(v["LW_1000Hz_dB"] - 120.0)
        assert (err.max() < 0.3) == expect_ok
    # free-field analysis of image-ground data is high by ~3 dB (incoherent doubling)
    assert (v["LW_1000Hz_dB"] - 120.0).median() == pytest.approx(3.0, abs=0.2)


def test_event_metrics_analytic_pass():
    """Omni source, straight pass at distance d, speed v: L = L0 - 10 log10(1 + (v t/d)^2);
    10 dB down at |t| = 3 d/v; SEL = L0 + 10 log10((d/v) 2 atan 3)."""
    d, v, l0, dt = 150.0, 60.0, 85.0, 0.01
    t = np.arange(-60, 60, dt) + dt / 2
    la = l0 - 10 * np.log10(1 + (v * t / d) ** 2)
    m = event_metrics(t, dt, la)
    assert m.lamax_db == pytest.approx(l0, abs=1e-3)
    assert m.t10_s == pytest.approx(6 * d / v, abs=2 * dt)
    assert m.sel_db == pytest.approx(l0 + 10 * np.log10(d / v * 2 * np.arctan(3.0)), abs=0.01)
    assert m.complete
    m2 = event_metrics(t[t > -3], dt, la[t > -3])
    assert not m2.complete


def test_two_tracks_two_receivers_events(tmp_path):
    """Two flights heard at two microphones; the CLI writes every table and a plot per track."""
    from skyfix.cli import main
    atm = Atmosphere(15.0, 70.0, 101.325)
    bands = [-6, 0, 6]
    flights = [([-900.0, 50.0, 100.0], [60.0, 0.0, 0.0], 0.0),
               ([900.0, -40.0, 150.0], [-80.0, 0.0, 0.0], 90.0)]
    recs = {"A": np.array([0.0, 0.0, 1.5]), "B": np.array([200.0, 100.0, 1.5])}
    frames = []
    for i, (p0, v0, dt0) in enumerate(flights):
        p0s = np.asarray(p0) - np.asarray(v0) * dt0
        pos, _ = _straight(p0s, v0)
        t = T0 + dt0 + np.arange(0, 25, 0.1)
        frames.append(_traj(pos, t, track=i + 1))
    traj = pd.concat(frames, ignore_index=True)
    run = tmp_path / "run"
    run.mkdir()
    from skyfix.trajectory import write_trajectory_csv
    write_trajectory_csv(traj, run / "trajectory.csv")
    cfg = ["[atmosphere]", "temperature_c = 15.0", "humidity_pct = 70.0", "[analysis]",
           'ground = "none"', "level_sigma_db = 0.5"]
    for name, r in recs.items():
        series = []
        for p0, v0, dt0 in flights:
            p0s = np.asarray(p0) - np.asarray(v0) * dt0
            series.append(simulate_levels(*_straight(p0s, v0), (T0 + dt0 - 20, T0 + dt0 + 45), r,
                                          bands, lambda a, k: 125.0 + 3 * np.cos(a), atm,
                                          interval_s=0.125, record_s=(T0 - 60, T0 + 200),
                                          background_db=None))
        lev = 10 * np.log10(sum(10 ** (s.band_db / 10) for s in series) + 10 ** 2.5)
        df = pd.DataFrame({"t_unix_s": series[0].t_unix_s})
        for b, k in enumerate(bands):
            df[f"L_{band_label(k)}"] = lev[:, b]
        df.to_csv(tmp_path / f"{name}.csv", index=False)
        cfg += ["[[receivers]]", f'name = "{name}"', f"east_m = {r[0]}", f"north_m = {r[1]}",
                f"up_m = {r[2]}", f'levels = "{name}.csv"']
    (tmp_path / "noise.toml").write_text("\n".join(cfg))
    assert main(["noise", str(run), "--config", str(tmp_path / "noise.toml")]) == 0
    out = run / "noise"
    ev = pd.read_csv(out / "events.csv")
    assert len(ev) == 4 and set(ev.receiver) == {"A", "B"} and set(ev.track_id) == {1, 2}
    assert ev.complete.all()
    em = pd.read_csv(out / "emission.csv")
    v = em[em.valid]
    assert np.nanmax(np.abs(v["LW_1000Hz_dB"] - (125 + 3 * np.cos(np.radians(
        v.emission_angle_deg))))) < 0.5
    assert (out / "level_vs_angle_track1.png").stat().st_size > 10000
    assert (out / "level_vs_angle_track2.png").is_file()
    assert (out / "directivity.csv").is_file() and (out / "noise.json").is_file()


def test_cli_errors_are_clear(tmp_path, capsys):
    from skyfix.cli import main
    assert main(["noise", str(tmp_path)]) == 2
    assert "trajectory" in capsys.readouterr().err
    traj = _traj(_straight([0, 0, 100], [50, 0, 0])[0], T0 + np.arange(0, 5, 0.1))
    traj.to_csv(tmp_path / "trajectory.csv", index=False)
    (tmp_path / "noise.toml").write_text("[atmosphere]\nhumidity_pct = 140\n")
    assert main(["noise", str(tmp_path), "--config", str(tmp_path / "noise.toml")]) == 2
    assert "humidity_pct" in capsys.readouterr().err
    pd.DataFrame({"t_unix_s": [1.0, 2.0], "L_1000Hz": [50.0, 51.0]}).to_csv(
        tmp_path / "l.csv", index=False)
    assert main(["noise", str(tmp_path), "--levels", str(tmp_path / "l.csv"),
                 "--receiver-enu", "0,0,1"]) == 2
    assert "emission time" in capsys.readouterr().err


def test_reported_sigma_matches_monte_carlo_of_position_errors():
    """Perturb the located track by its stated sigma (a bias per run, isotropic) many times:
    the scatter of the recovered power matches the propagated sigma_LW."""
    p0, v0 = [-600.0, 60.0, 90.0], [60.0, 0.0, 0.0]
    pos, vel = _straight(p0, v0)
    atm = Atmosphere(15.0, 70.0, 101.325)
    lv = simulate_levels(pos, vel, (T0, T0 + 20), [0, 0, 1.5], [0, 6],
                         lambda a, k: 130.0 + 0 * a, atm, interval_s=0.25,
                         record_s=(T0 - 30, T0 + 60))
    t = T0 + np.arange(2, 18, 0.2)
    sigma_m = 12.0
    rng = np.random.default_rng(7)
    runs = []
    for _ in range(40):
        bias = rng.normal(0, sigma_m / np.sqrt(3), 3)
        traj = _traj(lambda tt: pos(tt) + bias, t, sigma=sigma_m)
        res = analyse_noise(traj, [Receiver("M", lv, enu_m=(0, 0, 1.5))], atm, NoiseOptions())
        runs.append(res.emission.set_index("t_reception_unix_s")[["LW_4000Hz_dB",
                                                                  "sigma_LW_4000Hz_dB"]])
    common = runs[0].index
    for r in runs[1:]:
        common = common.intersection(r.index)
    lw = np.column_stack([r.loc[common, "LW_4000Hz_dB"] for r in runs])
    sig = runs[0].loc[common, "sigma_LW_4000Hz_dB"].to_numpy()
    ratio = lw.std(axis=1, ddof=1) / sig
    assert len(common) > 30
    assert 0.7 < np.median(ratio) < 1.4, np.median(ratio)  # 40 draws: ~11 % on a std
    assert lw.mean(axis=1) == pytest.approx(np.full(len(common), 130.0), abs=0.3)
