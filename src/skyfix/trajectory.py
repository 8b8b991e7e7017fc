"""The trajectory table: the output every locate run writes and every later stage reads.

Schema (CSV ``OUT/trajectory.csv``, one row per track and epoch):

==============  =======  =========================================================
column          unit     meaning
==============  =======  =========================================================
track_id        --       integer id of the located flight (unique within a run)
t_unix_s        s        UTC POSIX time of the epoch (the survey's reference clock)
east_m          m        ENU east at the survey origin
north_m         m        ENU north
up_m            m        ENU up
lat_deg         deg      WGS84 latitude
lon_deg         deg      WGS84 longitude
alt_m           m        WGS84 ellipsoidal height
sigma_m         m        1-sigma 3D position uncertainty, sqrt(trace(cov))
n_sites         --       number of sites whose rays were used
==============  =======  =========================================================

Optional columns: ``ve_mps, vn_mps, vu_mps`` (ENU velocity), ``sigma_east_m, sigma_north_m,
sigma_up_m``, ``x_rwy_m, y_rwy_m, z_rwy_m`` (runway frame, when the survey defines one),
``residual_deg`` (RMS ray residual), ``convergence_deg`` (largest ray convergence angle).
"""

from __future__ import annotations

import json
from pathlib import Path
from xml.sax.saxutils import escape

import numpy as np
import pandas as pd

from skyfix.errors import DataError
from skyfix.frames import Geodetic, Runway, enu_to_geodetic, enu_to_runway
from skyfix.fsutil import check_csv_rows

TRAJECTORY_COLUMNS: tuple[str, ...] = (
    "track_id", "t_unix_s", "east_m", "north_m", "up_m",
    "lat_deg", "lon_deg", "alt_m", "sigma_m", "n_sites",
)
OPTIONAL_COLUMNS: tuple[str, ...] = (
    "ve_mps", "vn_mps", "vu_mps", "sigma_east_m", "sigma_north_m", "sigma_up_m",
    "x_rwy_m", "y_rwy_m", "z_rwy_m", "residual_deg", "convergence_deg",
)


def make_trajectory(track_id, t_unix_s, p_enu, sigma_m, n_sites, origin: Geodetic,
                    runway: Runway | None = None, **extra) -> pd.DataFrame:
    """Build a trajectory table from ENU points.

    Parameters
    ----------
    track_id, t_unix_s, sigma_m, n_sites : arrays of shape (N,)
    p_enu : ndarray (N, 3), ENU metres at ``origin``
    origin : survey origin, for the WGS84 columns
    runway : optional runway frame; adds ``x_rwy_m, y_rwy_m, z_rwy_m``
    extra : optional columns from :data:`OPTIONAL_COLUMNS`, arrays of shape (N,)
    """
    p = np.asarray(p_enu, float).reshape(-1, 3)
    lat, lon, alt = enu_to_geodetic(p, origin)
    df = pd.DataFrame({
        "track_id": np.asarray(track_id, np.int64),
        "t_unix_s": np.asarray(t_unix_s, float),
        "east_m": p[:, 0], "north_m": p[:, 1], "up_m": p[:, 2],
        "lat_deg": lat, "lon_deg": lon, "alt_m": alt,
        "sigma_m": np.asarray(sigma_m, float),
        "n_sites": np.asarray(n_sites, np.int64),
    })
    if runway is not None:
        r = enu_to_runway(p, runway)
        extra = {"x_rwy_m": r[:, 0], "y_rwy_m": r[:, 1], "z_rwy_m": r[:, 2], **extra}
    for key, value in extra.items():
        if key not in OPTIONAL_COLUMNS:
            raise ValueError(f"unknown trajectory column {key!r}; allowed: {OPTIONAL_COLUMNS}")
        df[key] = np.asarray(value, float)
    return df


def check_trajectory(df: pd.DataFrame, file: str | Path | None = None) -> pd.DataFrame:
    """Raise DataError naming ``file`` if a required column is missing or not finite."""
    missing = [c for c in TRAJECTORY_COLUMNS if c not in df.columns]
    if missing:
        raise DataError(file, f"trajectory table is missing columns {missing}; "
                              f"expected at least {list(TRAJECTORY_COLUMNS)}")
    for c in TRAJECTORY_COLUMNS + tuple(c for c in OPTIONAL_COLUMNS if c in df.columns):
        if df[c].dtype.kind in "biuf":
            continue
        v = pd.to_numeric(df[c], errors="coerce")
        bad = np.flatnonzero(v.isna().to_numpy() & df[c].notna().to_numpy())
        if len(bad):
            raise DataError(file, f"column {c!r}: expected a number, got "
                                  f"{df[c].iloc[bad[0]]!r}", line=int(bad[0]) + 2)
        df[c] = v
    for c in TRAJECTORY_COLUMNS:
        if not np.all(np.isfinite(df[c].to_numpy(float))):
            bad = int(np.flatnonzero(~np.isfinite(df[c].to_numpy(float)))[0])
            raise DataError(file, f"column {c!r} has a non-finite value (expected a finite "
                                  "number)", line=bad + 2)
    return df


def write_trajectory_csv(df: pd.DataFrame, path: str | Path) -> Path:
    """Write a trajectory table as CSV (required columns first, then optional ones)."""
    check_trajectory(df)
    cols = list(TRAJECTORY_COLUMNS) + [c for c in OPTIONAL_COLUMNS if c in df.columns]
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    out = df[cols].copy()
    for c in cols:  # per-column precision: 0.1 mm in metres and in lat/lon, 1 us in time
        if c in ("lat_deg", "lon_deg"):
            out[c] = out[c].round(10)
        elif c == "t_unix_s":
            out[c] = out[c].round(6)
        elif out[c].dtype.kind == "f":
            out[c] = out[c].round(4)
    out.to_csv(tmp, index=False)
    tmp.replace(path)
    return path


def read_trajectory_csv(path: str | Path) -> pd.DataFrame:
    """Read and check a trajectory CSV written by :func:`write_trajectory_csv`."""
    path = Path(path)
    try:
        df = pd.read_csv(path)
    except FileNotFoundError:
        raise
    except IsADirectoryError:
        raise DataError(path, "is a folder: expected a trajectory CSV (OUT/trajectory.csv)"
                        ) from None
    except Exception as exc:  # pandas raises many kinds
        raise DataError(path, f"not a readable CSV: {exc}") from None
    check_csv_rows(path)
    return check_trajectory(df, path)


def write_trajectory_geojson(df: pd.DataFrame, path: str | Path) -> Path:
    """Write one GeoJSON LineString Feature per track (lon, lat, alt), plus point sigmas."""
    features = []
    for tid, g in df.groupby("track_id", sort=True):
        g = g.sort_values("t_unix_s")
        coords = np.column_stack([g.lon_deg, g.lat_deg, g.alt_m]).round(8).tolist()
        features.append({
            "type": "Feature",
            "geometry": {"type": "LineString", "coordinates": coords},
            "properties": {
                "track_id": int(tid),
                "t_start_unix_s": float(g.t_unix_s.iloc[0]),
                "t_end_unix_s": float(g.t_unix_s.iloc[-1]),
                "t_unix_s": g.t_unix_s.round(4).tolist(),
                "sigma_m": g.sigma_m.round(3).tolist(),
                "altitude": "WGS84 ellipsoidal height, m",
            },
        })
    path = Path(path)
    path.write_text(json.dumps({"type": "FeatureCollection", "features": features}))
    return path


def write_trajectory_kml(df: pd.DataFrame, path: str | Path, name: str = "skyfix") -> Path:
    """Write a KML document (Google Earth) with one 3D line per track.

    KML altitudes are above mean sea level; this writes WGS84 ellipsoidal heights with
    ``altitudeMode=absolute``, so lines sit offset by the local geoid undulation (tens of m).
    """
    parts = ['<?xml version="1.0" encoding="UTF-8"?>',
             '<kml xmlns="http://www.opengis.net/kml/2.2"><Document>',
             f"<name>{escape(name)}</name>",
             '<Style id="track"><LineStyle><color>ff0000ff</color><width>3</width></LineStyle>'
             "</Style>"]
    for tid, g in df.groupby("track_id", sort=True):
        g = g.sort_values("t_unix_s")
        coords = " ".join(f"{lo:.8f},{la:.8f},{al:.2f}"
                          for lo, la, al in zip(g.lon_deg, g.lat_deg, g.alt_m))
        parts.append(f"<Placemark><name>track {int(tid)}</name><styleUrl>#track</styleUrl>"
                     "<LineString><extrude>0</extrude><altitudeMode>absolute</altitudeMode>"
                     f"<coordinates>{coords}</coordinates></LineString></Placemark>")
    parts.append("</Document></kml>")
    path = Path(path)
    path.write_text("\n".join(parts))
    return path
