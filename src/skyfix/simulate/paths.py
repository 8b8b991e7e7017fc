"""Aircraft paths: parametric (approach, departure, level, hover, waypoints) and from files.

A path maps scenario time ``t_s`` (seconds from the scenario start, true time) to ENU
positions (..., 3) and velocities at the survey origin. Trajectory files are read by a
pluggable reader (:data:`TRAJECTORY_READERS`): any table with a time column (``t_unix_s`` or
``t_s``) and ``lat_deg, lon_deg, alt_m`` works, so the normalized ADS-B table does too.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Callable

import numpy as np
import pandas as pd
from scipy.interpolate import PchipInterpolator

from skyfix.errors import DataError
from skyfix.frames import Geodetic, body_axes, geodetic_to_enu

__all__ = ["AircraftPath", "make_path", "TRAJECTORY_READERS", "read_trajectory_table",
           "body_axes"]


def _read_csv(path: Path) -> pd.DataFrame:
    try:
        return pd.read_csv(path, comment="#")
    except Exception as exc:  # pandas raises many kinds
        raise DataError(path, f"not a readable CSV: {exc}") from None


def _read_parquet(path: Path) -> pd.DataFrame:
    try:
        return pd.read_parquet(path)
    except Exception as exc:
        raise DataError(path, f"not a readable Parquet file: {exc}") from None


def _read_adsb(path: Path) -> pd.DataFrame:
    """Any ADS-B file skyfix.adsb reads (SBS, aircraft.json, traces, OpenSky, Beast, ...)."""
    from skyfix.adsb import read_adsb

    df, _ = read_adsb(path)
    return df


#: format name -> reader returning a DataFrame (columns normalized by read_trajectory_table)
TRAJECTORY_READERS: dict[str, Callable[[Path], pd.DataFrame]] = {
    "csv": _read_csv,
    "parquet": _read_parquet,
    "adsb": _read_adsb,
}

_ALIASES = {
    "t_unix_s": ("t_unix_s", "timestamp", "time_unix_s", "t"),
    "t_s": ("t_s", "time_s"),
    "lat_deg": ("lat_deg", "lat", "latitude", "latitude_deg"),
    "lon_deg": ("lon_deg", "lon", "longitude", "longitude_deg"),
    "alt_m": ("alt_m", "altitude_m", "alt_wgs84_m", "height_m"),
    "alt_ft": ("alt_ft", "altitude_ft", "altitude"),
}


def read_trajectory_table(path: str | Path, fmt: str = "auto", select: str = "",
                          select_column: str = "") -> pd.DataFrame:
    """Read a trajectory file into columns ``t_unix_s`` or ``t_s``, ``lat_deg, lon_deg, alt_m``.

    ``fmt``: a key of :data:`TRAJECTORY_READERS` or "auto" (by suffix). ``alt_ft`` (ADS-B)
    is converted to metres. ``select``/``select_column`` keep the rows of one aircraft (e.g.
    ``select_column="icao24"``). Rows are sorted by time; duplicate times are dropped.
    """
    path = Path(path)
    if fmt == "auto":
        fmt = "parquet" if path.suffix.lower() in (".parquet", ".pq") else "csv"
    if fmt not in TRAJECTORY_READERS:
        raise DataError(path, f"unknown trajectory format {fmt!r}; known: {list(TRAJECTORY_READERS)}")
    df = TRAJECTORY_READERS[fmt](path)
    cols = {c.lower().strip(): c for c in df.columns}
    if select:
        col = select_column or next((cols[c] for c in ("object_id", "icao24", "icao", "callsign",
                                                       "flight") if c in cols), None)
        if col is None or col not in df.columns:
            raise DataError(path, f"cannot select {select!r}: no column {select_column or 'icao24'}")
        df = df[df[col].astype(str).str.strip().str.lower() == select.strip().lower()]
    out = {}
    for std, names in _ALIASES.items():
        for n in names:
            if n in cols:
                out[std] = pd.to_numeric(df[cols[n]], errors="coerce").to_numpy(float)
                break
    if "alt_m" not in out and "alt_ft" in out:
        out["alt_m"] = out["alt_ft"] * 0.3048
    if "t_unix_s" not in out and "t_s" not in out:
        raise DataError(path, "needs a time column t_unix_s or t_s")
    for c in ("lat_deg", "lon_deg", "alt_m"):
        if c not in out:
            raise DataError(path, f"needs a column {c} (have {list(df.columns)})")
    tcol = "t_unix_s" if "t_unix_s" in out else "t_s"
    res = pd.DataFrame({tcol: out[tcol], "lat_deg": out["lat_deg"], "lon_deg": out["lon_deg"],
                        "alt_m": out["alt_m"]}).dropna()
    res = res.sort_values(tcol).drop_duplicates(tcol)
    if len(res) < 2:
        raise DataError(path, "needs at least two valid rows"
                              + (f" for {select!r}" if select else ""))
    return res.reset_index(drop=True)


class AircraftPath:
    """A path: ``position_enu(t_s)`` and ``velocity_enu(t_s)``, (..., 3) metres and m/s.

    ``t_s`` is scenario (true) time in seconds from the scenario start.
    ``heading_deg`` is the nose direction used when hovering.
    """

    def __init__(self, fn: Callable[[np.ndarray], np.ndarray], heading_deg: float = 0.0,
                 t_range_s: tuple[float, float] = (-math.inf, math.inf)):
        self._fn = fn
        self.heading_deg = heading_deg
        self.t_range_s = t_range_s

    def position_enu(self, t_s) -> np.ndarray:
        return self._fn(np.asarray(t_s, float))

    def velocity_enu(self, t_s, dt_s: float = 1e-3) -> np.ndarray:
        t = np.asarray(t_s, float)
        return (self._fn(t + dt_s) - self._fn(t - dt_s)) / (2 * dt_s)

    def axes(self, t_s) -> np.ndarray:
        """Body axes (T, 3, 3) along the velocity (see :func:`body_axes`)."""
        return body_axes(self.velocity_enu(t_s), self.heading_deg)


def _runway_axes(heading_deg: float) -> tuple[np.ndarray, np.ndarray]:
    h = math.radians(heading_deg)
    return np.array([math.sin(h), math.cos(h), 0.0]), np.array([-math.cos(h), math.sin(h), 0.0])


def make_path(p: dict, runway=None, origin: Geodetic | None = None,
              start_unix_s: float = 0.0) -> AircraftPath:
    """Build an :class:`AircraftPath` from validated path parameters (see scenario.py)."""
    kind = p["type"]
    if kind in ("approach", "departure"):
        x_dir, y_dir = _runway_axes(runway.heading_deg + p["heading_offset_deg"])
        thr = np.asarray(runway.position_enu, float) + y_dir * p["lateral_m"]
        v = p["speed_mps"]
        hw = p["wheel_height_m"]
        if kind == "approach":
            tg = math.tan(math.radians(p["glide_deg"]))
            aim, t_thr = p["aim_m"], p["t_threshold_s"]

            def fn(t):
                x = v * (t - t_thr)                       # along the landing direction
                h = np.maximum((aim - x) * tg, 0.0) + hw
                return thr + x[..., None] * x_dir + h[..., None] * np.array([0, 0, 1.0])
        else:
            tc = math.tan(math.radians(p["climb_deg"]))
            x_rot, t_rot = p["rotate_m"], p["t_rotate_s"]

            def fn(t):
                x = x_rot + v * (t - t_rot)
                h = np.maximum((x - x_rot) * tc, 0.0) + hw
                return thr + x[..., None] * x_dir + h[..., None] * np.array([0, 0, 1.0])
        return AircraftPath(fn, runway.heading_deg)
    if kind in ("level", "transit"):
        s = np.asarray(p["start_enu_m"], float)
        h = math.radians(p["heading_deg"])
        vel = np.array([p["speed_mps"] * math.sin(h), p["speed_mps"] * math.cos(h),
                        p["climb_mps"]])
        t0 = p["t0_s"]
        return AircraftPath(lambda t: s + (t - t0)[..., None] * vel, p["heading_deg"])
    if kind == "hover":
        c = np.asarray(p["center_enu_m"], float)
        R, P, bob = p["drift_radius_m"], p["drift_period_s"], p["bob_m"]

        def fn(t):
            w = 2 * math.pi * t / P
            return c + np.stack([R * np.sin(w), R * (np.cos(w) - 1) * 0.5,
                                 bob * np.sin(1.7 * w)], axis=-1)
        path = AircraftPath(fn, p["heading_deg"])
        path.axes = lambda t: body_axes(np.zeros(np.shape(t) + (3,)), p["heading_deg"])
        return path
    if kind == "waypoints":
        a = np.asarray(p["points"], float)
        interp = PchipInterpolator(a[:, 0], a[:, 1:], axis=0, extrapolate=True)
        return AircraftPath(lambda t: interp(t), 0.0, (a[0, 0], a[-1, 0]))
    if kind == "file":
        df = read_trajectory_table(p["file"], p["format"], p["select"], p["select_column"])
        if "t_unix_s" in df:
            t = df["t_unix_s"].to_numpy() - start_unix_s
        else:
            t = df["t_s"].to_numpy()
        t = t + p["time_offset_s"]
        enu = geodetic_to_enu(df["lat_deg"].to_numpy(), df["lon_deg"].to_numpy(),
                              df["alt_m"].to_numpy(), origin)
        interp = PchipInterpolator(t, enu, axis=0, extrapolate=True)
        return AircraftPath(lambda tt: interp(tt), 0.0, (float(t[0]), float(t[-1])))
    raise ValueError(f"unknown path type {kind!r}")
