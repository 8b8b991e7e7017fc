"""Readers for already-decoded ADS-B: readsb/dump1090 aircraft.json and history files,
readsb/tar1090 traces, OpenSky state vectors (CSV, REST JSON) and traffic-style JSON records.

None of these needs pyModeS. Each reader takes the file's text (or parsed JSON) and a
:class:`ReadReport`, and returns the raw table (aviation units already converted to SI).
"""

from __future__ import annotations

import csv
import io
import math

import pandas as pd

from skyfix.adsb._table import FPM_MPS, FT_M, KT_MPS, ReadReport

RAW_COLUMNS = ("t_unix_s", "icao", "callsign", "lat_deg", "lon_deg", "alt_baro_m",
               "alt_geom_m", "groundspeed_mps", "track_deg", "vertical_rate_mps", "on_ground")


def _num(v, scale: float = 1.0) -> float:
    if v is None or isinstance(v, (bool, dict, list)):
        return math.nan
    try:
        x = float(v) * scale
    except (TypeError, ValueError):
        return math.nan
    return x if math.isfinite(x) else math.nan


def _alt_ft(v) -> tuple[float, bool]:
    """readsb altitude field: ft, "ground" or null -> (metres, on_ground)."""
    if isinstance(v, str):
        return math.nan, v.strip().lower() == "ground"
    return _num(v, FT_M), False


def _frame(rows: list[dict]) -> pd.DataFrame:
    if not rows:
        return pd.DataFrame({c: [] for c in RAW_COLUMNS})
    return pd.DataFrame(rows, columns=list(RAW_COLUMNS))


# ---------------------------------------------------------------- readsb aircraft.json

def read_aircraft_json(docs: list[tuple[str, object]], report: ReadReport) -> pd.DataFrame:
    """readsb / dump1090 ``aircraft.json`` snapshots (and ``history_N.json`` files).

    Position time = ``now - seen_pos``. Both the readsb (``alt_baro``, ``alt_geom``, ``gs``,
    ``baro_rate``, ``geom_rate``) and the older dump1090 (``altitude``, ``speed``,
    ``vert_rate``) field names are understood. Positions older than 60 s are stale.
    """
    rows = []
    for name, doc in docs:
        if not isinstance(doc, dict) or not isinstance(doc.get("aircraft"), list):
            report.add_bad(name, "not an aircraft.json document (no 'aircraft' list)")
            continue
        now = _num(doc.get("now"))
        if not math.isfinite(now):
            report.add_bad(name, "aircraft.json without a numeric 'now'")
            continue
        for k, ac in enumerate(doc["aircraft"]):
            report.n_records += 1
            where = f"{name}: aircraft[{k}]"
            if not isinstance(ac, dict) or not isinstance(ac.get("hex"), str):
                report.add_bad(where, "aircraft entry without a 'hex' address", ac)
                continue
            lat, lon = _num(ac.get("lat")), _num(ac.get("lon"))
            if not (math.isfinite(lat) and math.isfinite(lon)):
                continue  # no position in this snapshot: normal, not bad
            seen_pos = _num(ac.get("seen_pos", ac.get("seen", 0.0)))
            if not (math.isfinite(seen_pos) and seen_pos >= 0):
                report.add_bad(where, "seen_pos is not a number of seconds >= 0", ac)
                continue
            if seen_pos > 60.0:
                report.n_stale += 1
                continue
            baro, gnd = _alt_ft(ac.get("alt_baro", ac.get("altitude")))
            geom = _num(ac.get("alt_geom"), FT_M)
            vr = _num(ac.get("geom_rate"), FPM_MPS)
            if not math.isfinite(vr):
                vr = _num(ac.get("baro_rate", ac.get("vert_rate")), FPM_MPS)
            hexid = ac["hex"].lstrip("~")
            rows.append({
                "t_unix_s": now - seen_pos, "icao": hexid,
                "callsign": ac.get("flight") if isinstance(ac.get("flight"), str) else "",
                "lat_deg": lat, "lon_deg": lon, "alt_baro_m": baro, "alt_geom_m": geom,
                "groundspeed_mps": _num(ac.get("gs", ac.get("speed")), KT_MPS),
                "track_deg": _num(ac.get("track")), "vertical_rate_mps": vr,
                "on_ground": gnd})
    return _frame(rows)


# ---------------------------------------------------------------- readsb trace JSON

def read_trace(doc: dict, report: ReadReport, name: str) -> pd.DataFrame:
    """readsb / tar1090 trace file (``trace_full_<hex>.json``, ``trace_recent_<hex>.json``).

    Rows ``[dt, lat, lon, alt, gs, track, flags, vrate, details, source, alt_geom,
    geom_rate, ias, roll]`` after ``timestamp``; ft, kt, ft/min. ``flags``: 1 first
    position after a gap, 2 new leg, 4 vertical rate geometric, 8 altitude geometric.
    The callsign comes from the ``details`` objects (``flight``), carried forward.
    """
    icao = doc.get("icao")
    t0 = _num(doc.get("timestamp"))
    trace = doc.get("trace")
    if not isinstance(icao, str) or not math.isfinite(t0) or not isinstance(trace, list):
        report.add_bad(name, "trace JSON needs 'icao', numeric 'timestamp' and a 'trace' list")
        return _frame([])
    rows = []
    callsign = ""
    for k, r in enumerate(trace):
        report.n_records += 1
        where = f"trace[{k}]"
        if not isinstance(r, list) or len(r) < 6:
            report.add_bad(where, "trace row is not a list of at least 6 values", r)
            continue
        details = r[8] if len(r) > 8 and isinstance(r[8], dict) else None
        if details and isinstance(details.get("flight"), str) and details["flight"].strip():
            callsign = details["flight"]
        dt, lat, lon = _num(r[0]), _num(r[1]), _num(r[2])
        if not (math.isfinite(dt) and math.isfinite(lat) and math.isfinite(lon)):
            report.add_bad(where, "trace row without numeric dt, lat, lon", r)
            continue
        fl = _num(r[6]) if len(r) > 6 else math.nan
        flags = int(fl) if math.isfinite(fl) and 0 <= fl < 2 ** 31 else 0
        # flags & 1 marks the first position after a gap of > 20 s: valid, kept
        alt, gnd = _alt_ft(r[3])
        geom = _num(r[10], FT_M) if len(r) > 10 else math.nan
        baro = alt
        if flags & 8:  # the altitude column itself is geometric
            geom, baro = (alt if not math.isfinite(geom) else geom), math.nan
        vr = _num(r[11], FPM_MPS) if len(r) > 11 else math.nan
        if not math.isfinite(vr):
            vr = _num(r[7], FPM_MPS) if len(r) > 7 else math.nan
        rows.append({"t_unix_s": t0 + dt, "icao": icao.lstrip("~"), "callsign": callsign,
                     "lat_deg": lat, "lon_deg": lon, "alt_baro_m": baro, "alt_geom_m": geom,
                     "groundspeed_mps": _num(r[4], KT_MPS), "track_deg": _num(r[5]),
                     "vertical_rate_mps": vr, "on_ground": gnd})
    return _frame(rows)


# ---------------------------------------------------------------- OpenSky / traffic

def _time_s(v) -> float:
    """A time value: POSIX seconds, milliseconds (> 1e11) or an ISO-8601 string."""
    if isinstance(v, str):
        x = _num(v)
        if math.isfinite(x):
            return x / 1000.0 if abs(x) > 1e11 else x
        try:
            ts = pd.Timestamp(v)
        except (ValueError, TypeError):
            return math.nan
        if ts.tzinfo is None:
            ts = ts.tz_localize("UTC")
        return ts.timestamp()
    x = _num(v)
    if math.isfinite(x) and abs(x) > 1e11:
        x /= 1000.0
    return x


def read_records(records: list, report: ReadReport, *, si_units: bool = False) -> pd.DataFrame:
    """traffic-style records (``timestamp``, ``icao24``, ``latitude``, ``longitude``,
    ``altitude`` baro ft, ``geoaltitude`` ft, ``groundspeed`` kt, ``track``,
    ``vertical_rate`` ft/min, optional ``last_position``, ``callsign``, ``onground``).

    With ``si_units`` the OpenSky database names and units are used instead (``time``,
    ``lat``, ``lon``, ``baroaltitude`` / ``geoaltitude`` m, ``velocity`` m/s, ``heading``,
    ``vertrate`` m/s, ``lastposupdate``). The position time is ``last_position`` /
    ``lastposupdate`` when present (OpenSky repeats the last position every second).
    """
    rows = []
    for k, rec in enumerate(records):
        report.n_records += 1
        where = f"record {k}"
        if not isinstance(rec, dict):
            report.add_bad(where, "record is not an object", rec)
            continue
        if si_units:
            t = _time_s(rec.get("lastposupdate"))
            if not math.isfinite(t):
                t = _time_s(rec.get("time"))
            lat, lon = _num(rec.get("lat")), _num(rec.get("lon"))
            baro, geom = _num(rec.get("baroaltitude")), _num(rec.get("geoaltitude"))
            gs, trk, vr = (_num(rec.get("velocity")), _num(rec.get("heading")),
                           _num(rec.get("vertrate")))
        else:
            t = _time_s(rec.get("last_position"))
            if not math.isfinite(t):
                t = _time_s(rec.get("timestamp"))
            lat, lon = _num(rec.get("latitude")), _num(rec.get("longitude"))
            baro, geom = _num(rec.get("altitude"), FT_M), _num(rec.get("geoaltitude"), FT_M)
            gs = _num(rec.get("groundspeed"), KT_MPS)
            trk, vr = _num(rec.get("track")), _num(rec.get("vertical_rate"), FPM_MPS)
        icao = rec.get("icao24")
        if not isinstance(icao, str) or not icao.strip():
            report.add_bad(where, "record without 'icao24'", rec)
            continue
        if not math.isfinite(t):
            report.add_bad(where, "record without a usable time", rec)
            continue
        if not (math.isfinite(lat) and math.isfinite(lon)):
            continue  # no position (yet): normal
        cs = rec.get("callsign")
        og = rec.get("onground")
        rows.append({"t_unix_s": t, "icao": icao, "callsign": cs if isinstance(cs, str) else "",
                     "lat_deg": lat, "lon_deg": lon, "alt_baro_m": baro, "alt_geom_m": geom,
                     "groundspeed_mps": gs, "track_deg": trk, "vertical_rate_mps": vr,
                     "on_ground": bool(og) if isinstance(og, (bool, int)) else
                     (str(og).lower() == "true")})
    return _frame(rows)


# OpenSky REST /states/all: state vector arrays
_STATE_FIELDS = ("icao24", "callsign", "origin_country", "time_position", "last_contact",
                 "longitude", "latitude", "baro_altitude", "on_ground", "velocity",
                 "true_track", "vertical_rate", "sensors", "geo_altitude", "squawk", "spi",
                 "position_source")


def read_opensky_states(doc: dict, report: ReadReport) -> pd.DataFrame:
    """OpenSky REST API response ``{"time": t, "states": [[icao24, callsign, ...], ...]}``
    (metres, m/s). Position time is ``time_position``."""
    recs = []
    for k, s in enumerate(doc.get("states") or []):
        if not isinstance(s, list) or len(s) < 12:
            report.n_records += 1
            report.add_bad(f"states[{k}]", "state vector is not a list of >= 12 values", s)
            continue
        d = dict(zip(_STATE_FIELDS, s))
        recs.append({"icao24": d["icao24"], "callsign": d.get("callsign"),
                     "lastposupdate": d.get("time_position"), "time": doc.get("time"),
                     "lat": d.get("latitude"), "lon": d.get("longitude"),
                     "baroaltitude": d.get("baro_altitude"),
                     "geoaltitude": d.get("geo_altitude"), "velocity": d.get("velocity"),
                     "heading": d.get("true_track"), "vertrate": d.get("vertical_rate"),
                     "onground": d.get("on_ground")})
    return read_records(recs, report, si_units=True)


def read_opensky_csv(text: str, report: ReadReport, name: str) -> pd.DataFrame:
    """OpenSky state-vector CSV (``time,icao24,lat,lon,velocity,heading,vertrate,callsign,
    onground,...,baroaltitude,geoaltitude,lastposupdate,lastcontact``; SI units), or the
    same data with traffic's names and aviation units (``timestamp,icao24,latitude,...``).
    Unparseable lines are counted, not fatal."""
    lines = text.splitlines()
    if not lines:
        report.add_bad(name, "empty CSV")
        return _frame([])
    n_cols = len(next(csv.reader([lines[0]])))
    good = [lines[0]]
    for i, ln in enumerate(lines[1:], start=2):
        if not ln.strip():
            continue
        n = len(next(csv.reader([ln])))
        if n != n_cols:
            report.n_records += 1
            report.add_bad(f"line {i}", f"CSV line with {n} fields (header has {n_cols})", ln)
            continue
        good.append(ln)
    try:
        df = pd.read_csv(io.StringIO("\n".join(good)), dtype=str, keep_default_na=False)
    except (pd.errors.ParserError, pd.errors.EmptyDataError, ValueError) as exc:
        report.add_bad(name, f"not a readable CSV ({exc})")
        return _frame([])
    cols = {c.strip().lower() for c in df.columns}
    df.columns = [c.strip().lower() for c in df.columns]
    si = "lat" in cols and "latitude" not in cols
    records = df.replace({"": None}).to_dict("records")
    return read_records(records, report, si_units=si)
