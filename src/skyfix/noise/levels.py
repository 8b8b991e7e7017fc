"""Sound level time series: the table every noise computation reads.

A level table has one row per short averaging interval at one receiver:

==============  =====  ==============================================================
column          unit   meaning
==============  =====  ==============================================================
t_unix_s        s      UTC POSIX time of the interval (centre, unless told otherwise);
                       or ``time_utc``, ISO 8601 (no offset = UTC)
dt_s            s      interval length (from the time step when the file has none)
LA_dB           dB     A-weighted Leq of the interval (``LAeq``, ``LAeq_dB`` accepted)
LAFmax_dB       dB     optional: maximum fast A-weighted level in the interval
L_<f>Hz         dB     band Leq, named by nominal band centre: ``L_63Hz`` ... ``L_8000Hz``,
                       ``L_31.5Hz``, ``L_1kHz``; a ``_dB`` suffix is accepted
==============  =====  ==============================================================

Bands are octave or one-third-octave bands of IEC 61260-1 (base ten); when a table has
bands but no A-weighted column, LA is the energy sum of the A-weighted bands.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from skyfix.errors import DataError
from skyfix.fsutil import check_csv_rows
from skyfix.noise.acoustics import a_weighting_db, band_label, exact_midband_hz, parse_band_label

__all__ = ["LevelSeries", "read_levels_csv", "levels_from_frame", "energy_sum_db"]

_LA_NAMES = ("LA_dB", "LAeq_dB", "LAeq", "LA", "LAeq_dBA")


def energy_sum_db(levels_db, axis=-1) -> np.ndarray:
    """Energy sum 10 log10(sum 10^(L/10)) of levels along ``axis`` (NaN terms ignored)."""
    lv = np.asarray(levels_db, float)
    with np.errstate(divide="ignore"):
        return 10.0 * np.log10(np.nansum(10.0 ** (lv / 10.0), axis=axis))


@dataclass
class LevelSeries:
    """Levels at one receiver: times (N,), interval lengths (N,), LA (N,), bands (N, B).

    ``bands`` holds one-third-octave band indices (k = 0 is 1 kHz); ``band_db`` has one
    column per band (may have zero columns when only LA was measured).
    """

    t_unix_s: np.ndarray
    dt_s: np.ndarray
    la_db: np.ndarray
    bands: list[int]
    band_db: np.ndarray
    lafmax_db: np.ndarray | None = None
    source: str = ""

    @property
    def band_labels(self) -> list[str]:
        return [band_label(k) for k in self.bands]

    @property
    def band_hz(self) -> np.ndarray:
        """Exact midband frequencies of the bands, Hz."""
        return exact_midband_hz(self.bands)


def levels_from_frame(df: pd.DataFrame, file=None, stamp: str = "centre") -> LevelSeries:
    """Build a :class:`LevelSeries` from a table (see module docstring); errors name ``file``.

    ``stamp`` says what ``t_unix_s`` marks: the interval's ``centre``, ``start`` or ``end``.
    """
    if "t_unix_s" in df.columns:
        t = pd.to_numeric(df["t_unix_s"], errors="coerce").to_numpy(float)
        bad = np.flatnonzero(~np.isfinite(t))
        if len(bad):
            raise DataError(file, "t_unix_s must be a number", line=int(bad[0]) + 2)
    elif "time_utc" in df.columns:
        ts = pd.to_datetime(df["time_utc"], errors="coerce", utc=True, format="ISO8601")
        bad = np.flatnonzero(ts.isna().to_numpy())
        if len(bad):
            raise DataError(file, f"time_utc must be an ISO 8601 time, got "
                                  f"{df['time_utc'].iloc[bad[0]]!r}", line=int(bad[0]) + 2)
        t = (ts - pd.Timestamp(0, tz="UTC")).dt.total_seconds().to_numpy(float)
    else:
        raise DataError(file, "level table needs a 't_unix_s' (or ISO 8601 'time_utc', "
                              f"naive = UTC) column; has {list(df.columns)}")
    if len(t) < 2:
        raise DataError(file, "level table needs at least two rows")
    d = np.diff(t)
    if np.any(d <= 0):
        i = int(np.flatnonzero(d <= 0)[0])
        raise DataError(file, f"t_unix_s must increase strictly (got {float(t[i + 1])!r} "
                              f"after {float(t[i])!r})", line=i + 3)
    if "dt_s" in df.columns:
        dt = pd.to_numeric(df["dt_s"], errors="coerce").to_numpy(float)
    else:
        dt = np.empty_like(t)
        dt[:-1] = d
        dt[-1] = d[-1]
    if stamp == "start":
        t = t + dt / 2
    elif stamp == "end":
        t = t - dt / 2
    elif stamp != "centre":
        raise ValueError(f"stamp must be 'centre', 'start' or 'end', got {stamp!r}")
    bands, cols = [], []
    for c in df.columns:
        name = c[:-3] if c.endswith("_dB") else c
        if name.startswith("L_"):
            k = parse_band_label(name[2:])
            if k is None:
                raise DataError(file, f"column {c!r} is not a band level: expected L_<nominal "
                                      f"band centre>Hz such as L_63Hz, L_1000Hz, L_31.5Hz")
            if k in bands:
                raise DataError(file, f"band {band_label(k)} appears twice (column {c!r})")
            bands.append(k)
            cols.append(c)
    order = np.argsort(bands)
    bands = [bands[i] for i in order]
    cols = [cols[i] for i in order]

    def numeric(c) -> np.ndarray:
        v = pd.to_numeric(df[c], errors="coerce").to_numpy(float)
        bad = np.flatnonzero(~np.isfinite(v) & df[c].notna().to_numpy())
        if len(bad):
            raise DataError(file, f"column {c!r}: expected a level in dB, got "
                                  f"{df[c].iloc[bad[0]]!r}", line=int(bad[0]) + 2)
        return v

    band_db = (np.column_stack([numeric(c) for c in cols]) if cols
               else np.empty((len(t), 0)))
    la_col = next((c for c in _LA_NAMES if c in df.columns), None)
    if la_col is not None:
        la = numeric(la_col)
    elif cols:
        la = energy_sum_db(band_db + a_weighting_db(exact_midband_hz(bands)), axis=1)
    else:
        raise DataError(file, "level table has neither an A-weighted column "
                              f"({', '.join(_LA_NAMES)}) nor band columns L_<f>Hz")
    lafmax = numeric("LAFmax_dB") if "LAFmax_dB" in df.columns else None
    return LevelSeries(t, dt, la, bands, band_db, lafmax, str(file or ""))


def read_levels_csv(path: str | Path, stamp: str = "centre") -> LevelSeries:
    """Read a level CSV (see module docstring)."""
    path = Path(path)
    try:
        df = pd.read_csv(path)
    except FileNotFoundError:
        raise
    except Exception as exc:
        raise DataError(path, f"not a readable CSV: {exc}") from None
    check_csv_rows(path)
    return levels_from_frame(df, path, stamp)
