"""SBS-1 / BaseStation CSV (the port-30003 output of dump1090, readsb, Virtual Radar).

One message per line: ``MSG,type,session,aircraft,hex,flight,date_gen,time_gen,date_log,
time_log,callsign,altitude,groundspeed,track,lat,lon,vertical_rate,squawk,alert,emergency,
spi,on_ground``. Types: 1 identification, 2 surface position, 3 airborne position,
4 velocity, 5-8 altitude / squawk / all-call. Altitude (ft) is the barometric altitude,
speed kt, vertical rate ft/min. Times are the receiver's clock, often local time: pass
``utc_offset_h`` (UTC = stamp - offset). No decoding, so no pyModeS needed.
"""

from __future__ import annotations

import csv
import io

import numpy as np
import pandas as pd

from skyfix.adsb._table import FPM_MPS, FT_M, KT_MPS, ReadReport, attach_nearest
from skyfix.adsb.jsonfmt import RAW_COLUMNS

_NAMES = ["msg", "ttype", "session", "aircraft", "hex", "flight", "date_gen", "time_gen",
          "date_log", "time_log", "callsign", "altitude", "groundspeed", "track", "lat",
          "lon", "vertical_rate", "squawk", "alert", "emergency", "spi", "on_ground"]
_KNOWN_KINDS = {"MSG", "MLAT", "SEL", "ID", "AIR", "STA", "CLK"}


def _times(date: pd.Series, time: pd.Series) -> np.ndarray:
    s = date.str.strip() + " " + time.str.strip()
    t = pd.to_datetime(s, format="%Y/%m/%d %H:%M:%S.%f", errors="coerce")
    miss = t.isna()
    if miss.any():  # without fraction of a second
        t[miss] = pd.to_datetime(s[miss], format="%Y/%m/%d %H:%M:%S", errors="coerce")
    out = np.full(len(s), np.nan)
    ok = t.notna().to_numpy()
    out[ok] = (t[ok].astype("datetime64[ns]").to_numpy().astype("int64") / 1e9)
    return out


def read_sbs(text: str, report: ReadReport, name: str, *, utc_offset_h: float = 0.0
             ) -> pd.DataFrame:
    """Parse SBS-1 text; returns one raw row per position message (types 2 and 3) with the
    nearest velocity (type 4, within 10 s) attached."""
    lines = text.splitlines()
    good: list[str] = []
    lineno: list[int] = []
    for i, ln in enumerate(lines, start=1):
        if ln.startswith("MSG,") and ln.count(",") == 21:  # the common case, fast
            good.append(ln)
            lineno.append(i)
            continue
        if not ln.strip():
            continue
        kind = ln.split(",", 1)[0].strip().upper()
        if kind not in _KNOWN_KINDS:
            report.n_records += 1
            report.add_bad(f"line {i}", "not an SBS-1 message (expected MSG,...)", ln)
            continue
        if kind not in ("MSG", "MLAT"):
            continue  # session / aircraft / clock records carry no data for us
        n = ln.count(",") + 1
        if n < 16:
            report.n_records += 1
            report.add_bad(f"line {i}", f"SBS-1 line with {n} fields (expected 22)", ln)
            continue
        if n < 22:
            ln = ln + "," * (22 - n)
        elif n > 22:
            ln = ",".join(ln.split(",")[:22])
        good.append(ln)
        lineno.append(i)
    report.n_records += len(good)
    if not good:
        return pd.DataFrame({c: [] for c in RAW_COLUMNS})
    body = "\n".join(good)
    numeric = ("ttype", "altitude", "groundspeed", "track", "lat", "lon", "vertical_rate")
    strings = {c: str for c in ("hex", "date_gen", "time_gen", "date_log", "time_log",
                                "callsign", "on_ground")}
    use = list(strings) + list(numeric)
    try:  # fast path: every numeric field parses (empty -> NaN)
        df = pd.read_csv(io.StringIO(body), header=None, names=_NAMES, usecols=use,
                         keep_default_na=False, na_values=[""], quoting=csv.QUOTE_NONE,
                         dtype={**strings, **dict.fromkeys(numeric, float)})
        num = {c: df[c].to_numpy(float) for c in numeric}
    except ValueError:
        df = pd.read_csv(io.StringIO(body), header=None, names=_NAMES, usecols=use,
                         dtype=str, keep_default_na=False, quoting=csv.QUOTE_NONE)
        num = {c: pd.to_numeric(df[c].str.strip(), errors="coerce").to_numpy(float)
               for c in numeric}
    for c in strings:
        df[c] = df[c].fillna("")
    lineno = np.asarray(lineno)
    t = _times(df["date_gen"], df["time_gen"])
    miss = ~np.isfinite(t)
    if miss.any():
        t[miss] = _times(df["date_log"][miss], df["time_log"][miss])
    t = t - 3600.0 * float(utc_offset_h)
    hexid = df["hex"].str.strip().str.lower()
    okhex = hexid.str.fullmatch(r"~?[0-9a-f]{6}").to_numpy()
    bad = ~okhex | ~np.isfinite(t)
    for j in np.flatnonzero(bad):
        why = "bad ICAO hex address" if not okhex[j] else "unparseable date/time"
        report.add_bad(f"line {lineno[j]}", why, good[j])
    ttype = num["ttype"]
    raw = pd.DataFrame({
        "t_unix_s": t, "icao": hexid.str.lstrip("~").to_numpy(object),
        "callsign": df["callsign"].str.strip().to_numpy(object),
        "lat_deg": num["lat"], "lon_deg": num["lon"],
        "alt_baro_m": num["altitude"] * FT_M, "alt_geom_m": np.nan,
        "groundspeed_mps": num["groundspeed"] * KT_MPS, "track_deg": num["track"],
        "vertical_rate_mps": num["vertical_rate"] * FPM_MPS,
        "on_ground": df["on_ground"].str.strip().isin(["-1", "1"]).to_numpy(),
    })[~bad]
    ttype = ttype[~bad]
    is_pos = np.isin(ttype, (2, 3)) & np.isfinite(raw["lat_deg"].to_numpy()) \
        & np.isfinite(raw["lon_deg"].to_numpy())
    pos = raw[is_pos].reset_index(drop=True)
    pos.loc[np.asarray(ttype[is_pos] == 2), "on_ground"] = True
    vel = raw[ttype == 4]
    pos = attach_nearest(pos, vel, ["groundspeed_mps", "track_deg", "vertical_rate_mps"])
    # callsigns from identification messages, carried to positions by read_adsb
    ident = raw[(ttype == 1) & (raw["callsign"].str.len() > 0).to_numpy()]
    if len(ident):
        pos = pd.concat([pos, ident.assign(lat_deg=np.nan, lon_deg=np.nan)],
                        ignore_index=True)
    return pos
