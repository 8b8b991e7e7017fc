"""End to end from a calibrated WAV: a moving pink-noise monopole, recorded with its true
propagation delay, analysed by `skyfix noise --wav`, gives back its band power."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
from scipy.io import wavfile

from skyfix.cli import main
from skyfix.frames import Geodetic
from skyfix.noise import Atmosphere
from skyfix.noise.acoustics import P_REF_PA, band_edges_hz, exact_midband_hz
from skyfix.trajectory import make_trajectory, write_trajectory_csv

T0 = 1.7e9
ORIGIN = Geodetic(52.0, 5.0, 0.0)


def test_wav_end_to_end_recovers_band_power(tmp_path):
    fs = 8000
    dur = 40.0
    rng = np.random.default_rng(5)
    # pink noise (equal power per octave): its band powers do not change under Doppler scaling
    n = int(dur * fs)
    spec = np.fft.rfft(rng.normal(size=n))
    f = np.fft.rfftfreq(n, 1 / fs)
    shape = np.where((f > 40) & (f < 3500), 1 / np.sqrt(np.maximum(f, 1)), 0.0)
    s = np.fft.irfft(spec * shape, n)
    s *= 2.0 / np.std(s)  # source strength, Pa*m (p = s / r)
    # the source's true power in the 250 Hz and 125 Hz octaves (Parseval on its spectrum)
    S = np.fft.rfft(s)
    lw_true = {}
    for k, lab in ((-6, "250Hz"), (-9, "125Hz")):
        lo, hi = band_edges_hz(exact_midband_hz(k), 1)
        band = (f >= lo) & (f < hi)
        ms = 2 * np.sum(np.abs(S[band]) ** 2) / n ** 2  # mean square in the band, Pa^2 m^2
        lw_true[lab] = 10 * np.log10(4 * np.pi * ms / P_REF_PA ** 2)
    # straight pass at 60 m/s, 80 m up, 40 m to the side
    p0, v0 = np.array([-900.0, 40.0, 80.0]), np.array([60.0, 0.0, 0.0])
    rcv = np.array([0.0, 0.0, 1.5])
    atm = Atmosphere(12.0, 75.0, 101.0)
    c = atm.c_mps
    tr = np.arange(n) / fs + 8.0  # reception times (s after T0)
    d0 = p0 - rcv
    a = v0 @ v0 - c * c
    b = 2 * (d0 @ v0) + 2 * c * c * tr
    cc = d0 @ d0 - c * c * tr ** 2
    te = (-b - np.sqrt(b * b - 4 * a * cc)) / (2 * a)
    te = np.where(te <= tr, te, (-b + np.sqrt(b * b - 4 * a * cc)) / (2 * a))
    r = np.linalg.norm(d0 + te[:, None] * v0, axis=1)
    alpha = float(atm.alpha_db_per_m(exact_midband_hz(-6)))  # ~1 dB/km: flat enough here
    ok = (te >= 0) & (te <= dur - 0.01)
    x = np.zeros(n)
    x[ok] = np.interp(te[ok], np.arange(n) / fs, s) / r[ok] * 10 ** (-alpha * r[ok] / 20)
    x += rng.normal(0, 2e-4, n)  # microphone self-noise, ~0.7 mPa (31 dB)
    p_full_scale = 20.0  # Pa for a normalized sample of 1
    wav = tmp_path / "mic.wav"
    wavfile.write(wav, fs, np.round(x / p_full_scale * 32767).astype(np.int16))
    cal_db = 20 * np.log10(p_full_scale / P_REF_PA) + 20 * np.log10(32767 / 32768)
    # located trajectory (10 Hz, 1 m noise) while the camera saw it
    t = np.arange(3.0, 30.0, 0.1)
    pts = p0 + t[:, None] * v0 + rng.normal(0, 1.0, (len(t), 3))
    run = tmp_path / "run"
    run.mkdir()
    write_trajectory_csv(make_trajectory(np.ones(len(t)), T0 + t, pts, np.full(len(t), 1.7),
                                         np.full(len(t), 2), ORIGIN), run / "trajectory.csv")
    rc = main(["noise", str(run), "--wav", str(wav), "--wav-start-unix-s", str(T0 + 8.0),
               "--calibration-db", str(cal_db), "--receiver-enu", "0,0,1.5",
               "--temperature-c", "12", "--humidity-pct", "75", "--pressure-kpa", "101",
               "--interval-s", "0.25"])
    assert rc == 0
    em = pd.read_csv(run / "noise" / "emission.csv")
    v = em[em.valid & (em.slant_range_m < 400)]
    assert len(v) > 40
    for lab, want in lw_true.items():
        got = v[f"LW_{lab}_dB"].dropna()
        assert len(got) > 40
        # mean within 0.5 dB; single 0.25 s intervals scatter by the noise's own statistics
        assert abs(got.mean() - want) < 0.5, (lab, got.mean(), want)
        assert got.std() < 1.5
    ev = pd.read_csv(run / "noise" / "events.csv")
    assert ev.LAmax_kind.iloc[0] == "LAFmax" and ev.complete.iloc[0]
    info = json.loads((run / "noise" / "noise.json").read_text())
    assert info["atmosphere"]["temperature_c"] == 12.0
