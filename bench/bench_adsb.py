"""ADS-B readers and compare: throughput for sizing (no targets in issue 7).

python bench/bench_adsb.py   # prints one line per figure
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd

from skyfix.adsb import FT_M, read_adsb
from skyfix.compare import compare
from skyfix.frames import Geodetic, enu_to_geodetic

DATA = Path(__file__).resolve().parents[1] / "tests" / "data" / "adsb"


def best(f, n=3):
    ts = []
    for _ in range(n):
        t0 = time.perf_counter()
        out = f()
        ts.append(time.perf_counter() - t0)
    return min(ts), out


def main() -> None:
    tmp = Path(tempfile.mkdtemp())
    # SBS-1: 100 000 position + 100 000 velocity lines of 100 aircraft
    rng = np.random.default_rng(0)
    n = 100_000
    t = 1.7e9 + np.sort(rng.uniform(0, 3600, n))
    icao = [f"{0x400000 + k:06X}" for k in rng.integers(0, 100, n)]
    lines = []
    for ti, ic in zip(t, icao):
        ts = pd.Timestamp(ti, unit="s")
        d, hm = ts.strftime("%Y/%m/%d"), ts.strftime("%H:%M:%S.%f")[:-3]
        lines.append(f"MSG,3,1,1,{ic},1,{d},{hm},{d},{hm},,3000,,,{47 + ti % 1:.6f},8.2,,,0,0,0,0")
        lines.append(f"MSG,4,1,1,{ic},1,{d},{hm},{d},{hm},,,140,90.0,,,-700,,0,0,0,0")
    p = tmp / "feed.sbs"
    p.write_text("\n".join(lines))
    dt, (df, _) = best(lambda: read_adsb(p), 2)
    print(f"SBS-1 read: {2 * n / dt:.3g} lines/s ({2 * n} lines, {len(df)} rows)")
    # hex: the Beast sample's Mode-S messages repeated (pyModeS decoding)
    from skyfix.adsb._table import ReadReport
    from skyfix.adsb.modes import parse_beast

    msgs, ts, _, _ = parse_beast((DATA / "sample_dump1090.bin").read_bytes(),
                                 ReadReport("x", "beast"))
    reps = 100
    hx = tmp / "msgs.txt"
    hx.write_text("\n".join(f"{k * 30 + t_:.6f},{m}" for k in range(reps)
                            for t_, m in zip(ts, msgs)))
    dt, _ = best(lambda: read_adsb(hx), 2)
    print(f"hex decode (pyModeS PipeDecoder): {reps * len(msgs) / dt:.3g} messages/s")
    dt, (df, _) = best(lambda: read_adsb(DATA / "trace_full_ac671b.json.gz"))
    print(f"readsb trace read: {2500 / dt:.3g} rows/s")
    # compare: 10 min camera track at 30 fps against 2 Hz ADS-B
    origin = Geodetic(47.0, 8.0, 400.0)
    tc = np.arange(0, 600, 1 / 30)
    pc = np.column_stack([60 * tc, 0.1 * tc ** 1.5, 300 - 3 * tc / 10])
    lat, lon, alt = enu_to_geodetic(pc + rng.normal(0, 1, pc.shape), origin)
    traj = pd.DataFrame({"track_id": 1, "t_unix_s": 1.7e9 + tc, "lat_deg": lat,
                         "lon_deg": lon, "alt_m": alt})
    ta = np.arange(0, 600, 0.5)
    pa = np.column_stack([60 * ta, 0.1 * ta ** 1.5, 300 - 3 * ta / 10])
    lat, lon, alt = enu_to_geodetic(pa, origin)
    ads = pd.DataFrame({"t_unix_s": 1.7e9 + ta + 0.4, "icao": "abcdef", "callsign": "",
                        "lat_deg": lat, "lon_deg": lon,
                        "alt_m": np.round(alt / (25 * FT_M)) * 25 * FT_M,
                        "alt_kind": "geometric"})
    dt, r = best(lambda: compare(traj, ads, origin=origin), 2)
    print(f"compare: {dt:.2f} s for {len(traj)} camera x {len(ads)} ADS-B points "
          f"(offset {r.offset_s:.3f} s)")


if __name__ == "__main__":
    main()
