"""The normalized ADS-B table, unit conversions and the read report.

Every reader returns the same table (one row per position report), SI units:

===================  =====  ===========================================================
column               unit   meaning
===================  =====  ===========================================================
t_unix_s             s      UTC POSIX time of the position (receive time; see docs)
icao                 --     24-bit ICAO address, 6 lower-case hex digits
callsign             --     flight identification, stripped upper case ("" if unknown)
lat_deg, lon_deg     deg    WGS84 position
alt_m                m      altitude of kind ``alt_kind`` (NaN on ground / unknown)
alt_kind             --     "geometric": height above the WGS84 ellipsoid (GNSS);
                            "barometric": pressure altitude (1013.25 hPa standard);
                            "qnh": barometric corrected with a given QNH (about MSL);
                            "ground": on the ground, no altitude; "" unknown
groundspeed_mps      m/s    ground speed
track_deg            deg    track over ground, clockwise from true north, [0, 360)
vertical_rate_mps    m/s    climb rate (positive up)
alt_baro_m           m      pressure altitude as reported (NaN if not reported)
alt_geom_m           m      geometric (WGS84 ellipsoidal) height as reported or derived
                            from the barometric altitude plus the GNSS-baro difference
===================  =====  ===========================================================
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

FT_M = 0.3048
KT_MPS = 1852.0 / 3600.0
FPM_MPS = FT_M / 60.0

ADSB_COLUMNS: tuple[str, ...] = (
    "t_unix_s", "icao", "callsign", "lat_deg", "lon_deg", "alt_m", "alt_kind",
    "groundspeed_mps", "track_deg", "vertical_rate_mps", "alt_baro_m", "alt_geom_m",
)
ALT_KINDS = ("geometric", "barometric", "qnh", "ground", "")

# ISA troposphere: h = T0/L (1 - (p/p0)^(R L / g0)), 44330.77 m and exponent 0.190263.
_ISA_H_M = 44330.77
_ISA_EXP = 0.190263
P0_HPA = 1013.25


def pressure_altitude_to_qnh_altitude(alt_baro_m, qnh_hpa: float) -> np.ndarray:
    """Barometric (pressure) altitude to altitude with the altimeter set to ``qnh_hpa``.

    ISA troposphere model: the static pressure is recovered from the pressure altitude, then
    the altitude is computed against ``qnh_hpa`` instead of 1013.25 hPa. With the local QNH
    this approximates height above mean sea level (not the ellipsoid: add the geoid
    undulation for that), up to non-standard temperature errors (~4 % of height per 10 K).
    """
    h = np.asarray(alt_baro_m, float)
    p = P0_HPA * (1.0 - h / _ISA_H_M) ** (1.0 / _ISA_EXP)
    return _ISA_H_M * (1.0 - (p / float(qnh_hpa)) ** _ISA_EXP)


@dataclass
class ReadReport:
    """What a read found: counts, bad lines and caveats.

    ``bad`` counts unusable records by reason; ``bad_examples`` keeps the first few as
    (line or record number, reason, text). ``time_reference`` is "utc" unless the source
    has only a receiver counter (Beast without ``t0_unix_s``): then "relative".
    """

    path: str
    format: str
    n_records: int = 0
    n_rows: int = 0
    n_positions: int = 0
    n_stale: int = 0
    n_selected_out: int = 0
    bad: Counter = field(default_factory=Counter)
    bad_examples: list = field(default_factory=list)
    time_reference: str = "utc"
    alt_kinds: dict = field(default_factory=dict)
    aircraft: int = 0
    notes: list = field(default_factory=list)

    MAX_EXAMPLES = 10

    @property
    def n_bad(self) -> int:
        return int(sum(self.bad.values()))

    def add_bad(self, where, reason: str, text: str = "") -> None:
        self.bad[reason] += 1
        if len(self.bad_examples) < self.MAX_EXAMPLES:
            self.bad_examples.append((where, reason, str(text)[:120]))

    def to_dict(self) -> dict:
        return {"path": self.path, "format": self.format, "n_records": self.n_records,
                "n_positions": self.n_positions, "n_rows": self.n_rows,
                "n_stale": self.n_stale, "n_selected_out": self.n_selected_out,
                "n_bad": self.n_bad, "bad": dict(self.bad),
                "bad_examples": [list(e) for e in self.bad_examples],
                "time_reference": self.time_reference, "alt_kinds": dict(self.alt_kinds),
                "aircraft": self.aircraft, "notes": list(self.notes)}

    def summary(self) -> str:
        lines = [f"{self.path}: format {self.format}, {self.n_records} records, "
                 f"{self.n_positions} positions, {self.n_rows} rows kept "
                 f"({self.aircraft} aircraft)",
                 f"  stale/repeated positions dropped: {self.n_stale}; "
                 f"outside selection: {self.n_selected_out}",
                 f"  altitude kinds: {self.alt_kinds or '-'}; times: {self.time_reference}"]
        if self.n_bad:
            lines.append(f"  bad records: {self.n_bad} "
                         + ", ".join(f"{k}: {v}" for k, v in self.bad.most_common()))
            for where, reason, text in self.bad_examples[:5]:
                lines.append(f"    {where}: {reason}: {text}")
        lines += [f"  note: {n}" for n in self.notes]
        return "\n".join(lines)


def empty_table() -> pd.DataFrame:
    return finalize_columns(pd.DataFrame({c: [] for c in ADSB_COLUMNS}))


def finalize_columns(df: pd.DataFrame) -> pd.DataFrame:
    """Give ``df`` exactly the table's columns and dtypes (missing ones NaN / "")."""
    out = pd.DataFrame(index=range(len(df)))
    for c in ADSB_COLUMNS:
        if c in ("icao", "callsign", "alt_kind"):
            if c in df.columns:
                v = pd.Series(df[c].to_numpy(object)).fillna("").astype(str)
            else:
                v = pd.Series([""] * len(df), dtype=object)
            if c == "icao":
                v = v.str.strip().str.lower()
            elif c == "callsign":
                v = v.str.strip().str.upper()
            out[c] = pd.Series(v.to_numpy(object), dtype=object)
        else:
            v = df[c] if c in df.columns else pd.Series(np.full(len(df), np.nan))
            out[c] = pd.to_numeric(pd.Series(v).reset_index(drop=True),
                                   errors="coerce").to_numpy(float)
    out["track_deg"] = np.mod(out["track_deg"].to_numpy(float), 360.0)
    return out


def choose_altitude(df: pd.DataFrame, *, qnh_hpa: float | None, alt_source: str,
                    on_ground=None) -> pd.DataFrame:
    """Fill ``alt_m`` / ``alt_kind`` from ``alt_geom_m`` and ``alt_baro_m``.

    ``alt_source`` "auto": geometric where known, else barometric; "geometric" or
    "barometric": only that kind (rows without it get NaN and kind ""). A given ``qnh_hpa``
    turns barometric values into QNH altitudes (kind "qnh").
    """
    geom = df["alt_geom_m"].to_numpy(float)
    baro = df["alt_baro_m"].to_numpy(float)
    if qnh_hpa is not None:
        baro_val = pressure_altitude_to_qnh_altitude(baro, qnh_hpa)
        baro_kind = "qnh"
    else:
        baro_val, baro_kind = baro, "barometric"
    alt = np.full(len(df), np.nan)
    kind = np.full(len(df), "", dtype=object)
    if alt_source in ("auto", "geometric"):
        g = np.isfinite(geom)
        alt[g], kind[g] = geom[g], "geometric"
    if alt_source in ("auto", "barometric"):
        b = np.isfinite(baro_val) & ~np.isfinite(alt)
        alt[b], kind[b] = baro_val[b], baro_kind
    if on_ground is not None:
        gnd = np.asarray(on_ground, bool) & ~np.isfinite(alt)
        kind[gnd] = "ground"
    df = df.copy()
    df["alt_m"] = alt
    df["alt_kind"] = kind
    return df


def attach_nearest(pos: pd.DataFrame, other: pd.DataFrame, cols: list[str],
                   tol_s: float = 10.0) -> pd.DataFrame:
    """Fill ``cols`` of ``pos`` rows (where NaN) from the time-nearest ``other`` row of the
    same ``icao`` within ``tol_s`` seconds (velocity or GNSS-baro difference messages)."""
    if pos.empty or other.empty:
        return pos
    pos = pos.reset_index(drop=True)
    left = pos[["t_unix_s", "icao"]].copy()
    left["_row"] = np.arange(len(pos))
    left = left.sort_values("t_unix_s", kind="stable")
    right = other[["t_unix_s", "icao", *cols]].dropna(subset=cols, how="all")
    right = right.sort_values("t_unix_s", kind="stable")
    left["icao"] = left["icao"].astype(object)
    right = right.assign(icao=right["icao"].astype(object))
    m = pd.merge_asof(left, right, on="t_unix_s", by="icao", direction="nearest",
                      tolerance=tol_s, suffixes=("", "_o"))
    m = m.sort_values("_row")
    pos = pos.copy()
    for c in cols:
        src = m[c].to_numpy(float)
        cur = pos[c].to_numpy(float) if c in pos.columns else np.full(len(pos), np.nan)
        pos[c] = np.where(np.isfinite(cur), cur, src)
    return pos
