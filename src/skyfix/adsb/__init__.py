"""ADS-B readers: one normalized table from any receiver or data-provider format.

>>> df, report = read_adsb("trace_full_ac671b.json", t_from=1738780000)   # doctest: +SKIP
>>> print(report.summary())                                              # doctest: +SKIP

Formats (``format=``; "auto" detects from the content):

=================  ==========================================================  ========
format             what                                                        pyModeS
=================  ==========================================================  ========
``sbs``            SBS-1 / BaseStation CSV (port 30003 of dump1090 / readsb)    no
``aircraft_json``  readsb / dump1090 aircraft.json snapshots, history_N.json;   no
                   a folder of them
``trace``          readsb / tar1090 trace_full / trace_recent JSON (gzip ok)    no
``opensky_csv``    OpenSky state-vector CSV (SI) or traffic-style CSV (ft, kt)  no
``opensky_json``   JSON records (traffic / OpenSky style, also JSON lines), or  no
                   the OpenSky REST ``states`` response
``skyfix``         the normalized CSV this module writes                        no
``hex``            raw Mode-S hex with receive times (or AVR ``@counter``)      yes
``beast``          Beast binary capture (12 MHz counter, signal byte)           yes
=================  ==========================================================  ========

The table's columns and units are in :mod:`skyfix.adsb._table` (``ADSB_COLUMNS``). Aviation
units (ft, kt, ft/min) become SI here. ADS-B carries no time of its own: times are receive
(or provider) times and may lag the true position time by up to about 0.6 s;
:func:`skyfix.compare.compare` estimates that offset.
"""

from __future__ import annotations

import gzip
import json
import re
from pathlib import Path

import numpy as np
import pandas as pd

from skyfix.adsb._table import (ADSB_COLUMNS, ALT_KINDS, FPM_MPS, FT_M, KT_MPS, ReadReport,
                                choose_altitude, finalize_columns,
                                pressure_altitude_to_qnh_altitude)
from skyfix.errors import ConfigError, DataError

__all__ = ["read_adsb", "ReadReport", "ADSB_COLUMNS", "ALT_KINDS", "FORMATS", "detect_format",
           "to_trajectory_table", "write_adsb_csv", "pressure_altitude_to_qnh_altitude",
           "FT_M", "KT_MPS", "FPM_MPS"]

FORMATS = ("auto", "sbs", "aircraft_json", "trace", "opensky_csv", "opensky_json", "skyfix",
           "hex", "beast")
_DECODING = ("hex", "beast")
_ICAO_RE = re.compile(r"[0-9a-f]{6}")


def _load_bytes(path: Path) -> bytes:
    data = path.read_bytes()
    if data[:2] == b"\x1f\x8b":
        try:
            data = gzip.decompress(data)
        except (OSError, EOFError) as exc:
            raise DataError(path, f"corrupt gzip data ({exc})") from None
    return data


def _parse_json(text: str):
    """A JSON document, or a list of records for JSON lines; None if neither."""
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        pass
    recs = []
    for ln in text.splitlines():
        ln = ln.strip()
        if not ln:
            continue
        try:
            recs.append(json.loads(ln))
        except json.JSONDecodeError:
            recs.append(None)  # counted bad by the record reader
    if recs and sum(r is not None for r in recs) >= max(1, len(recs) // 2):
        return recs
    return None


def detect_format(path: str | Path, data: bytes | None = None) -> str:
    """Guess the format of an ADS-B file from its content (see :data:`FORMATS`)."""
    path = Path(path)
    if path.is_dir():
        return "aircraft_json"
    if data is None:
        data = _load_bytes(path)
    head = data[:4096]
    if not head.strip():
        raise DataError(path, "is empty: expected an ADS-B recording ("
                              f"{', '.join(f for f in FORMATS if f != 'auto')})")
    if head[:1] == b"\x1a" and len(head) > 1 and head[1] in (0x31, 0x32, 0x33, 0x34):
        return "beast"
    try:
        text = head.decode("utf-8")
    except UnicodeDecodeError:
        # Beast frames start 0x1a then a type byte '1'..'4'; random binary (video, images,
        # archives) rarely has three such pairs in 4 kB
        if sum(head.count(b"\x1a" + bytes([k])) for k in (0x31, 0x32, 0x33, 0x34)) > 2:
            return "beast"
        raise DataError(path, "binary data that is not a Beast capture (expected an ADS-B "
                              f"recording: {', '.join(f for f in FORMATS if f != 'auto')})"
                        ) from None
    s = text.lstrip()
    if s.startswith("{") or s.startswith("["):
        if '"trace"' in text:
            return "trace"
        if '"aircraft"' in text and '"now"' in text:
            return "aircraft_json"
        return "opensky_json"
    lines = [ln.strip().lower() for ln in s.splitlines()[:40] if ln.strip()]
    first = lines[0] if lines else ""
    sbs_kinds = ("msg", "mlat", "sel", "id", "air", "sta", "clk")
    n_sbs = sum(ln.split(",", 1)[0] in sbs_kinds and "," in ln for ln in lines)
    if lines and n_sbs >= max(1, len(lines) // 2):
        return "sbs"
    cols = {c.strip() for c in first.split(",")}
    if {"t_unix_s", "icao", "alt_kind"} <= cols:
        return "skyfix"
    if "icao24" in cols:
        return "opensky_csv"
    return "hex"


def _read_raw(path: Path, fmt: str, report: ReadReport, *, sbs_utc_offset_h, receiver,
              counter_t0_unix_s, guessed: bool = False) -> pd.DataFrame:
    from skyfix.adsb import jsonfmt, modes, sbs

    if fmt == "aircraft_json":
        files = sorted(p for p in path.glob("*.json*")) if path.is_dir() else [path]
        if not files:
            raise DataError(path, "folder holds no aircraft.json / history_N.json files")
        docs = []
        for f in files:
            try:
                docs.append((f.name, json.loads(_load_bytes(f).decode("utf-8"))))
            except (UnicodeDecodeError, json.JSONDecodeError) as exc:
                report.add_bad(f.name, f"not valid JSON ({exc})")
        return jsonfmt.read_aircraft_json(docs, report)
    data = _load_bytes(path)
    if fmt == "beast":
        msgs, t, _, where = modes.parse_beast(data, report)
        if counter_t0_unix_s is None:
            report.time_reference = "relative"
            report.notes.append("Beast counter times are receiver-relative seconds; pass "
                                "counter_t0_unix_s (--t0) for UTC")
        else:
            t = t + float(counter_t0_unix_s)
        return modes.decode_messages(msgs, t, report, path, fmt, receiver=receiver,
                                     where=where)
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        text = data.decode("latin-1")
        report.notes.append("file is not UTF-8; read as Latin-1")
    if fmt == "hex":
        modes.require_pymodes(path, fmt)
        msgs, t, relative, where = modes.parse_hex_lines(text, report)
        if not msgs and report.n_bad and guessed:
            raise DataError(path, "not a recognised ADS-B format: no line holds a Mode-S hex "
                                  f"message, and it is none of {FORMATS[1:]} "
                                  f"(first problem: {report.bad_examples[0][1]})")
        if relative:
            if counter_t0_unix_s is None:
                report.time_reference = "relative"
            else:
                t = t + float(counter_t0_unix_s)
        return modes.decode_messages(msgs, t, report, path, fmt, receiver=receiver,
                                     where=where)
    if fmt == "sbs":
        return sbs.read_sbs(text, report, path.name, utc_offset_h=sbs_utc_offset_h)
    if fmt == "opensky_csv":
        return jsonfmt.read_opensky_csv(text, report, path.name)
    if fmt == "skyfix":
        try:
            df = pd.read_csv(path, dtype={"icao": str, "callsign": str, "alt_kind": str},
                             keep_default_na=False, na_values=[""])
        except Exception as exc:  # noqa: BLE001 - pandas raises many kinds
            raise DataError(path, f"not a readable CSV ({exc})") from None
        missing = [c for c in ADSB_COLUMNS[:10] if c not in df.columns]
        if missing:
            raise DataError(path, f"normalized ADS-B CSV is missing columns {missing}")
        report.n_records += len(df)
        df["on_ground"] = df["alt_kind"].fillna("") == "ground"
        if "alt_baro_m" not in df.columns:
            df["alt_baro_m"] = np.where(df["alt_kind"] == "barometric", df["alt_m"], np.nan)
        if "alt_geom_m" not in df.columns:
            df["alt_geom_m"] = np.where(df["alt_kind"] == "geometric", df["alt_m"], np.nan)
        df.attrs["skyfix_alt"] = True
        return df
    doc = _parse_json(text)
    if doc is None:
        raise DataError(path, "not valid JSON (expected a trace, aircraft.json or records)")
    if fmt == "trace":
        if not isinstance(doc, dict):
            raise DataError(path, "trace JSON must be an object with 'icao', 'timestamp', "
                                  "'trace'")
        return jsonfmt.read_trace(doc, report, path.name)
    if fmt == "opensky_json":
        if isinstance(doc, dict) and "states" in doc:
            return jsonfmt.read_opensky_states(doc, report)
        if isinstance(doc, dict) and isinstance(doc.get("data"), list):
            doc = doc["data"]
        if not isinstance(doc, list):
            raise DataError(path, "expected a JSON list of records (timestamp, icao24, "
                                  "latitude, longitude, ...) or an OpenSky 'states' object")
        return jsonfmt.read_records(doc, report)
    raise ConfigError(None, "format", f"one of {FORMATS}", fmt)


def _as_list(x) -> list[str] | None:
    if x is None:
        return None
    if isinstance(x, str):
        x = [p for p in x.replace(";", ",").split(",")]
    return [str(p).strip() for p in x if str(p).strip()]


def read_adsb(path: str | Path, *, format: str = "auto", icao=None, callsign=None,
              t_from: float | None = None, t_to: float | None = None,
              qnh_hpa: float | None = None, sbs_utc_offset_h: float = 0.0,
              alt_source: str = "auto", receiver: tuple[float, float] | None = None,
              counter_t0_unix_s: float | None = None) -> tuple[pd.DataFrame, ReadReport]:
    """Read an ADS-B file into the normalized table (one row per position report).

    Parameters
    ----------
    path : a file of any format in :data:`FORMATS` (gzip is undone), or a folder of
        aircraft.json / history_N.json snapshots
    format : one of :data:`FORMATS`; "auto" detects it from the content
    icao : ICAO address(es) to keep (hex, case-insensitive; str, comma list or list)
    callsign : callsign(s) to keep (an aircraft is kept whole if it ever sent one)
    t_from, t_to : time window, UTC POSIX seconds (inclusive)
    qnh_hpa : convert barometric (pressure) altitudes with this QNH, hPa: kind "qnh"
    sbs_utc_offset_h : SBS-1 times are local time this many hours ahead of UTC
    alt_source : "auto" (geometric where known, else barometric), "geometric" or
        "barometric": what goes into ``alt_m`` (both stay in ``alt_geom_m``/``alt_baro_m``)
    receiver : (lat_deg, lon_deg) of the receiver, for local CPR decoding (hex, beast)
    counter_t0_unix_s : UTC time of a Beast / AVR 12 MHz counter's zero

    Returns
    -------
    (table, report) : the table sorted by icao then time, and a :class:`ReadReport`

    Bad records are counted in the report, never raised; a file that is not of the
    format at all raises DataError, a decoding format without pyModeS a SkyfixError.
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(2, "No such file or directory", str(path))
    if format not in FORMATS:
        raise ConfigError(None, "format", f"one of {FORMATS}", format)
    if alt_source not in ("auto", "geometric", "barometric"):
        raise ConfigError(None, "alt_source", "'auto', 'geometric' or 'barometric'", alt_source)
    if qnh_hpa is not None and not (850.0 <= float(qnh_hpa) <= 1100.0):
        raise ConfigError(None, "qnh_hpa", "a QNH in hPa between 850 and 1100", qnh_hpa)
    fmt = detect_format(path) if format == "auto" else format
    report = ReadReport(str(path), fmt)
    raw = _read_raw(path, fmt, report, sbs_utc_offset_h=sbs_utc_offset_h, receiver=receiver,
                    counter_t0_unix_s=counter_t0_unix_s, guessed=format == "auto")
    is_skyfix = bool(raw.attrs.get("skyfix_alt"))
    on_ground = raw["on_ground"].fillna(False).astype(bool).to_numpy() \
        if "on_ground" in raw.columns else np.zeros(len(raw), bool)
    df = finalize_columns(raw)
    order = np.argsort(df["t_unix_s"].to_numpy(), kind="stable")
    df, on_ground = df.iloc[order].reset_index(drop=True), on_ground[order]
    # callsigns: carry each aircraft's known callsign to its later (then earlier) rows
    if len(df):
        cs = df["callsign"].where(df["callsign"] != "")
        cs = cs.groupby(df["icao"]).ffill()
        df["callsign"] = cs.groupby(df["icao"]).bfill().fillna("").to_numpy(object)
    has_pos = np.isfinite(df["lat_deg"].to_numpy()) & np.isfinite(df["lon_deg"].to_numpy())
    df, on_ground = df[has_pos].reset_index(drop=True), on_ground[has_pos]
    if fmt not in _DECODING:
        report.n_positions = len(df)
    lat, lon = df["lat_deg"].to_numpy(), df["lon_deg"].to_numpy()
    okrange = (np.abs(lat) <= 90) & (lon >= -180) & (lon <= 360) & ~((lat == 0) & (lon == 0))
    oktime = np.isfinite(df["t_unix_s"].to_numpy())
    okicao = np.array([bool(_ICAO_RE.fullmatch(s)) for s in df["icao"]], dtype=bool)
    for j in np.flatnonzero(~(okrange & oktime & okicao)):
        why = ("position out of range" if not okrange[j] else
               "no usable time" if not oktime[j] else "bad ICAO address")
        report.add_bad(f"row {j}", why, f"{df['icao'][j]} {lat[j]} {lon[j]}")
    keep = okrange & oktime & okicao
    df, on_ground = df[keep].reset_index(drop=True), on_ground[keep]
    df["lon_deg"] = np.where(df["lon_deg"] > 180, df["lon_deg"] - 360, df["lon_deg"])
    if not is_skyfix or qnh_hpa is not None or alt_source != "auto":
        df = choose_altitude(df, qnh_hpa=qnh_hpa, alt_source=alt_source, on_ground=on_ground)
    # order, duplicates and stale repeats (the same position re-sent with a newer time)
    df = df.sort_values(["icao", "t_unix_s"], kind="stable").reset_index(drop=True)
    dup = df.duplicated(["icao", "t_unix_s"], keep="first").to_numpy()
    same = (df["icao"].eq(df["icao"].shift()) & df["lat_deg"].eq(df["lat_deg"].shift())
            & df["lon_deg"].eq(df["lon_deg"].shift())).to_numpy()
    report.n_stale += int(np.count_nonzero(dup | same))
    df = df[~(dup | same)].reset_index(drop=True)
    n0 = len(df)
    sel = np.ones(len(df), bool)
    icaos = _as_list(icao)
    if icaos:
        sel &= df["icao"].isin([s.lower().lstrip("~") for s in icaos]).to_numpy()
    calls = _as_list(callsign)
    if calls:
        want = {c.upper() for c in calls}
        sel &= df["callsign"].isin(want).to_numpy()
    if t_from is not None:
        sel &= df["t_unix_s"].to_numpy() >= float(t_from)
    if t_to is not None:
        sel &= df["t_unix_s"].to_numpy() <= float(t_to)
    df = df[sel].reset_index(drop=True)
    report.n_selected_out = n0 - len(df)
    report.n_rows = len(df)
    report.aircraft = int(df["icao"].nunique())
    report.alt_kinds = {k: int(v) for k, v in df["alt_kind"].value_counts().items()}
    if report.alt_kinds.get("barometric"):
        report.notes.append("barometric altitudes are pressure altitudes (1013.25 hPa), not "
                            "heights above the ellipsoid; give qnh_hpa or compare will "
                            "estimate a vertical offset")
    return df[list(ADSB_COLUMNS)], report


def write_adsb_csv(df: pd.DataFrame, path: str | Path) -> Path:
    """Write the normalized table as CSV (atomic)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    out = df[list(ADSB_COLUMNS)]
    out.to_csv(tmp, index=False, float_format="%.7f")
    tmp.replace(path)
    return path


def to_trajectory_table(df: pd.DataFrame, *, icao: str | None = None) -> pd.DataFrame:
    """An ADS-B path as a simulator trajectory: columns t_unix_s, lat_deg, lon_deg, alt_m.

    One aircraft only: ``icao`` picks it (default: the one with most rows). Rows without an
    altitude are dropped. ``alt_m`` is used as the height above the ellipsoid: give a table
    with geometric altitudes (or QNH plus geoid) for a faithful rendering; the table's
    ``attrs['alt_kind']`` says what the altitudes are.
    """
    if df.empty:
        raise DataError(None, "no ADS-B rows to turn into a trajectory")
    if icao is None:
        icao = df["icao"].value_counts().idxmax()
    g = df[(df["icao"] == str(icao).lower()) & np.isfinite(df["alt_m"].to_numpy(float))]
    if g.empty:
        raise DataError(None, f"no ADS-B rows with altitude for aircraft {icao!r}")
    g = g.sort_values("t_unix_s").drop_duplicates("t_unix_s")
    out = g[["t_unix_s", "lat_deg", "lon_deg", "alt_m"]].reset_index(drop=True)
    kinds = sorted(set(g["alt_kind"]))
    out.attrs["alt_kind"] = kinds[0] if len(kinds) == 1 else ",".join(kinds)
    out.attrs["icao"] = str(icao)
    return out
