"""Match located flights with ADS-B tracks in space and time.

ADS-B normalized table columns: ``t_unix_s, icao, callsign, lat_deg, lon_deg, alt_m``.
Both are compared in a local ENU frame (any common origin). For each flight, each ADS-B
aircraft reporting during the flight is interpolated at the flight's epochs (only across
report gaps up to ``max_gap_s``); the aircraft matches when, over at least ``min_epochs``
common epochs (and ``min_fraction`` of the flight's epochs), the median horizontal distance
is within ``horizontal_m`` and the median height difference within ``vertical_m`` (loose:
ADS-B altitude is usually barometric, in 25 ft steps). The closest match wins.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from skyfix.errors import DataError

__all__ = ["MatchParams", "AdsbTracks", "read_adsb_table", "match_flight"]

ADSB_COLUMNS = ("t_unix_s", "icao", "callsign", "lat_deg", "lon_deg", "alt_m")


@dataclass(frozen=True)
class MatchParams:
    horizontal_m: float = 300.0
    vertical_m: float = 200.0
    max_gap_s: float = 20.0
    min_epochs: int = 3
    min_fraction: float = 0.3
    max_epochs: int = 60


def _has_normalized_header(path: Path) -> bool:
    with path.open("rb") as fh:
        head = fh.readline(4096).decode("utf-8", "replace").strip().split(",")
    return all(c in head for c in ADSB_COLUMNS)


def read_adsb_table(path: str | Path) -> pd.DataFrame:
    """Read ADS-B positions: a normalized table (Parquet, or CSV) or any format that
    :func:`skyfix.adsb.read_adsb` reads (SBS, aircraft.json, traces, OpenSky, ...).

    For the height comparison ``alt_geom_m`` (WGS84, like the trajectory) is used where the
    table has it, else ``alt_m``. Reports without a position are dropped.
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(2, "No such file", str(path))
    try:
        if path.suffix.lower() in (".parquet", ".pq"):
            df = pd.read_parquet(path)
        elif path.is_file() and _has_normalized_header(path):
            df = pd.read_csv(path, dtype={"icao": str, "callsign": str})
        else:
            from skyfix.adsb import read_adsb
            df, report = read_adsb(path)
            if df.empty:
                raise DataError(path, "no ADS-B positions could be read: "
                                      + report.summary().splitlines()[0])
    except DataError:
        raise
    except Exception as exc:
        raise DataError(path, f"not a readable ADS-B table: {exc}") from None
    missing = [c for c in ADSB_COLUMNS if c not in df.columns]
    if missing:
        raise DataError(path, f"ADS-B table is missing columns {missing}; expected "
                              f"{list(ADSB_COLUMNS)} (the normalized table of `skyfix adsb`)")
    df = df.copy()
    for c in ("t_unix_s", "lat_deg", "lon_deg", "alt_m"):
        df[c] = pd.to_numeric(df[c], errors="coerce")
    if "alt_geom_m" in df.columns:
        geom = pd.to_numeric(df["alt_geom_m"], errors="coerce")
        df["alt_m"] = geom.where(np.isfinite(geom), df["alt_m"])
    bad = ~np.isfinite(df[["t_unix_s", "lat_deg", "lon_deg"]].to_numpy(float)).all(axis=1)
    df = df[~bad]
    df["icao"] = df["icao"].astype(str).str.lower()
    df["callsign"] = df["callsign"].fillna("").astype(str).str.strip()
    return df.sort_values(["icao", "t_unix_s"], kind="stable").reset_index(drop=True)


class AdsbTracks:
    """ADS-B reports grouped per aircraft, positions in a local ENU frame (metres)."""

    def __init__(self, df: pd.DataFrame, p_enu: np.ndarray):
        self.tracks = []
        for icao, idx in df.groupby("icao", sort=True).indices.items():
            g = df.iloc[idx]
            t = g.t_unix_s.to_numpy(float)
            p = p_enu[idx]
            keep = np.concatenate([[True], np.diff(t) > 0])
            cs = [c for c in g.callsign if c]
            self.tracks.append((str(icao), max(set(cs), key=cs.count) if cs else "", t[keep],
                                p[keep], np.isfinite(g.alt_m.to_numpy(float))[keep]))

    def __len__(self) -> int:
        return len(self.tracks)


def match_flight(t_unix_s, p_enu, adsb: AdsbTracks, params: MatchParams = MatchParams()
                 ) -> dict:
    """Best ADS-B match of one flight: dict with seen, icao, callsign, distances."""
    t = np.asarray(t_unix_s, float)
    p = np.asarray(p_enu, float)
    if len(t) > params.max_epochs:
        sel = np.linspace(0, len(t) - 1, params.max_epochs).round().astype(int)
        t, p = t[sel], p[sel]
    best = {"adsb_seen": False, "adsb_icao": "", "adsb_callsign": "",
            "adsb_horizontal_m": np.nan, "adsb_vertical_m": np.nan, "adsb_epochs": 0}
    for icao, cs, ta, pa, has_alt in adsb.tracks:
        if ta[-1] < t[0] - params.max_gap_s or ta[0] > t[-1] + params.max_gap_s or len(ta) < 2:
            continue
        j = np.searchsorted(ta, t)
        inside = (j > 0) & (j < len(ta))
        jj = np.clip(j, 1, len(ta) - 1)
        gap = ta[jj] - ta[jj - 1]
        ok = inside & (gap <= params.max_gap_s)
        if ok.sum() < params.min_epochs or ok.mean() < params.min_fraction:
            continue
        w = ((t - ta[jj - 1]) / np.maximum(gap, 1e-9))[:, None]
        q = pa[jj - 1] + w * (pa[jj] - pa[jj - 1])
        dh = np.hypot(*(q[ok, :2] - p[ok, :2]).T)
        alt_ok = ok & has_alt[jj - 1] & has_alt[jj]
        dv = np.abs(q[alt_ok, 2] - p[alt_ok, 2])
        mh = float(np.median(dh))
        mv = float(np.median(dv)) if len(dv) else 0.0
        if mh <= params.horizontal_m and mv <= params.vertical_m and (
                not best["adsb_seen"] or mh < best["adsb_horizontal_m"]):
            best = {"adsb_seen": True, "adsb_icao": icao, "adsb_callsign": cs,
                    "adsb_horizontal_m": mh, "adsb_vertical_m": mv if len(dv) else np.nan,
                    "adsb_epochs": int(ok.sum())}
    return best
