"""Benchmarks of skyfix.noise and skyfix.ops: prints figures for BENCHMARKS.md.

    python bench/bench_noise_ops.py
"""

from __future__ import annotations

import time

import numpy as np
import pandas as pd

from skyfix.frames import Geodetic
from skyfix.noise import Atmosphere, NoiseOptions, Receiver, analyse_noise
from skyfix.noise.filters import analyse_signal
from skyfix.noise.levels import LevelSeries
from skyfix.ops.classify import RunwayGeometry, classify_flight
from skyfix.ops.synthetic import arrival, camera_view, departure, overflight, touch_and_go
from skyfix.trajectory import make_trajectory


def best(fn, n=3):
    ts = []
    for _ in range(n):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return min(ts)


def main() -> None:
    rng = np.random.default_rng(0)
    fs = 48000.0
    x = rng.normal(0, 0.05, int(60 * fs))
    for frac, name in ((1, "octave"), (3, "third-octave")):
        t = best(lambda: analyse_signal(x, fs, 120.0, fraction=frac, interval_s=0.125,
                                        f_lo_hz=50, f_hi_hz=10000), n=2)
        print(f"WAV analysis, 60 s at 48 kHz, {name} bands 50 Hz-10 kHz + LA/LAF: {t:.2f} s "
              f"({60 / t:.0f}x real time)")
    # 1 h of 0.125 s octave levels at 3 receivers, 30 located flights of 60 s at 10 Hz
    origin = Geodetic(47.4, 8.5, 400.0)
    frames = []
    for k in range(30):
        tt = 1.7e9 + 120.0 * k + np.arange(0, 60, 0.1)
        p = np.column_stack([-2000 + 70 * (tt - tt[0]), np.full(len(tt), 50.0 * k % 300),
                             np.full(len(tt), 150.0)])
        frames.append(make_trajectory(np.full(len(tt), k), tt, p, np.full(len(tt), 3.0),
                                      np.full(len(tt), 2), origin))
    traj = pd.concat(frames, ignore_index=True)
    tr = 1.7e9 + np.arange(0, 3600, 0.125)
    bands = list(range(-12, 12, 3))
    lv = LevelSeries(tr, np.full(len(tr), 0.125), 60 + rng.normal(0, 5, len(tr)), bands,
                     60 + rng.normal(0, 5, (len(tr), len(bands))))
    recs = [Receiver(f"M{i}", lv, enu_m=(100.0 * i, 0.0, 1.5)) for i in range(3)]
    t = best(lambda: analyse_noise(traj, recs, Atmosphere(), NoiseOptions()), n=2)
    print(f"analyse_noise, 3 receivers x 1 h of 0.125 s octave levels, 30 flights (18000 "
          f"track points): {t:.2f} s")
    # classification of 1000 flights
    g = RunwayGeometry(63.0)
    paths = [camera_view(f) for f in (arrival(), departure(), touch_and_go(), overflight())]
    t = best(lambda: [classify_flight(*paths[i % 4], g) for i in range(1000)], n=2)
    print(f"classify_flight, 1000 flights: {t:.2f} s ({1e3 * t / 1000:.2f} ms per flight)")


if __name__ == "__main__":
    main()
