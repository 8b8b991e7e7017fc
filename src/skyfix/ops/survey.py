"""Flight-count survey over many located runs: one row per flight, summaries and plots.

:func:`survey_flights` reads each run's ``trajectory.csv``, expresses every track in the
runway frame (computed from the WGS84 columns, so runs need not share a survey origin),
classifies it (:mod:`skyfix.ops.classify`) and, given an ADS-B table, says whether ADS-B saw
it (:mod:`skyfix.ops.adsb_match`). :func:`write_survey_outputs` writes ``flights.csv``,
``summary_hourly.csv``, ``summary_daily.csv``, ``summary_hour_of_day.csv``,
``summary_direction.csv`` and PNG plots.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from skyfix.fsutil import load_toml
from skyfix.errors import ConfigError, DataError
from skyfix.frames import Geodetic, Runway, enu_to_runway, geodetic_to_enu
from skyfix.ops.adsb_match import AdsbTracks, MatchParams, match_flight
from skyfix.ops.classify import OPERATIONS, ClassifyParams, RunwayGeometry, classify_flight
from skyfix.trajectory import read_trajectory_csv

__all__ = ["SurveyRunway", "runway_from_survey", "runway_from_text", "find_trajectories",
           "survey_flights", "summaries", "write_survey_outputs"]


@dataclass(frozen=True)
class SurveyRunway:
    """A runway in WGS84: reference point, heading (deg true), length (m), where the
    reference point lies on the runway (``centre`` or ``threshold`` of the heading's end)."""

    point: Geodetic
    heading_deg: float
    length_m: float = 2500.0
    reference: str = "centre"
    name: str = ""

    def geometry(self) -> RunwayGeometry:
        if self.reference == "threshold":
            return RunwayGeometry(self.heading_deg, 0.0, self.length_m, self.name)
        return RunwayGeometry(self.heading_deg, -self.length_m / 2, self.length_m / 2, self.name)

    def to_runway_frame(self, lat_deg, lon_deg, alt_m) -> np.ndarray:
        """WGS84 points to the runway frame (x along heading, y left, z up), (N, 3) m."""
        enu = geodetic_to_enu(lat_deg, lon_deg, alt_m, self.point)
        return enu_to_runway(enu, Runway((0.0, 0.0, 0.0), self.heading_deg, self.name))

    def to_enu(self, lat_deg, lon_deg, alt_m) -> np.ndarray:
        return geodetic_to_enu(lat_deg, lon_deg, alt_m, self.point)


def _num(d: dict, key: str, file, where: str, lo=-math.inf, hi=math.inf) -> float:
    v = d.get(key)
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) \
            or not lo <= v <= hi:
        raise ConfigError(file, f"{where}.{key}", f"a number in [{lo}, {hi}]", v)
    return float(v)


def runway_from_survey(path: str | Path, length_m: float | None = None,
                       reference: str | None = None) -> SurveyRunway:
    """The [runway] table of a survey.toml: lat_deg, lon_deg, alt_m, heading_deg (what
    :func:`skyfix.survey.load_survey` reads), optional name, length_m (default 2500) and
    reference (``centre`` or ``threshold``; default centre).

    Only the table is read, so the survey's videos need not be on this machine.
    """
    path = Path(path)
    doc = load_toml(path)
    r = doc.get("runway")
    if not isinstance(r, dict):
        raise ConfigError(path, "runway", "a [runway] table with lat_deg, lon_deg, alt_m, "
                                          "heading_deg (or give --runway LAT,LON,ALT,HEADING)")
    point = Geodetic(_num(r, "lat_deg", path, "runway", -90, 90),
                     _num(r, "lon_deg", path, "runway", -180, 360),
                     _num(r, "alt_m", path, "runway"))
    heading = _num(r, "heading_deg", path, "runway", -360, 360)
    if length_m is None:
        length_m = _num(r, "length_m", path, "runway", 100, 10000) if "length_m" in r else 2500.0
    if reference is None:
        reference = str(r.get("reference", "centre"))
    if reference not in ("centre", "threshold"):
        raise ConfigError(path, "runway.reference", "'centre' or 'threshold'", reference)
    return SurveyRunway(point, heading % 360.0, float(length_m), reference, str(r.get("name", "")))


def runway_from_text(text: str, length_m: float | None = None, reference: str | None = None
                     ) -> SurveyRunway:
    """A runway from ``LAT,LON,ALT,HEADING[,NAME]`` or a survey.toml path."""
    if Path(text).suffix == ".toml" or Path(text).is_file():
        return runway_from_survey(text, length_m, reference)
    parts = [s.strip() for s in text.split(",")]
    try:
        lat, lon, alt, hdg = (float(v) for v in parts[:4])
    except ValueError:
        raise ConfigError(None, "--runway", "LAT,LON,ALT,HEADING[,NAME] or a survey.toml",
                          text) from None
    if not (math.isfinite(lat) and abs(lat) <= 90 and math.isfinite(lon) and -180 <= lon <= 360
            and math.isfinite(alt) and math.isfinite(hdg)):
        raise ConfigError(None, "--runway", "LAT in [-90, 90], LON in [-180, 360] degrees, "
                                            "finite ALT (m) and HEADING (deg)", text)
    reference = reference or "centre"
    if reference not in ("centre", "threshold"):
        raise ConfigError(None, "--runway-reference", "'centre' or 'threshold'", reference)
    return SurveyRunway(Geodetic(lat, lon, alt), hdg % 360.0, float(length_m or 2500.0),
                        reference, parts[4] if len(parts) > 4 else "")


def find_trajectories(paths) -> list[tuple[str, Path]]:
    """(run name, trajectory.csv) for each run folder or trajectory CSV given."""
    out = []
    for p in map(Path, paths):
        f = p / "trajectory.csv" if p.is_dir() else p
        if not f.is_file():
            raise DataError(p, "not a run folder with trajectory.csv, nor a trajectory CSV")
        out.append((p.name if p.is_dir() else p.stem, f))
    names = [n for n, _ in out]
    if len(set(names)) != len(names):  # disambiguate with the parent folder
        out = [(f"{f.parent.parent.name}/{n}", f) for n, f in out]
    return out


def merge_fragments(traj: pd.DataFrame, penu: np.ndarray, max_gap_s: float = 15.0,
                    max_miss_m: float = 150.0) -> list[tuple[str, np.ndarray]]:
    """Group a run's tracks into flights: a track that starts within ``max_gap_s`` after
    another ends, where that one's last velocity puts the aircraft (within ``max_miss_m``
    plus 30 % of the distance flown in the gap), continues it. Returns (label, row indices).
    """
    info = []
    for tid, idx in traj.groupby("track_id", sort=True).indices.items():
        t = traj.t_unix_s.to_numpy(float)[idx]
        o = np.argsort(t, kind="stable")
        idx, t = idx[o], t[o]
        k = max(1, min(len(t) - 1, int(np.searchsorted(t, t[-1] - 2.0))))
        k = min(k, len(t) - 2) if len(t) > 1 else 0
        v = (penu[idx[-1]] - penu[idx[k]]) / max(t[-1] - t[k], 1e-9) if len(t) > 1 else \
            np.zeros(3)
        info.append({"label": str(int(tid)), "idx": idx, "t0": t[0], "t1": t[-1],
                     "p0": penu[idx[0]], "p1": penu[idx[-1]], "v1": v})
    info.sort(key=lambda d: d["t0"])
    flights: list[dict] = []
    for tr in info:
        best = None
        for f in flights:
            gap = tr["t0"] - f["t1"]
            if not 0.0 <= gap <= max_gap_s:
                continue
            miss = np.linalg.norm(f["p1"] + f["v1"] * gap - tr["p0"])
            if miss <= max_miss_m + 0.3 * np.linalg.norm(f["v1"]) * gap and (
                    best is None or miss < best[0]):
                best = (miss, f)
        if best is None:
            flights.append(dict(tr))
        else:
            f = best[1]
            f.update(label=f["label"] + "+" + tr["label"],
                     idx=np.concatenate([f["idx"], tr["idx"]]),
                     t1=tr["t1"], p1=tr["p1"], v1=tr["v1"])
    return [(f["label"], f["idx"]) for f in flights]


def survey_flights(runs: list[tuple[str, Path]], runway: SurveyRunway,
                   adsb: pd.DataFrame | None = None, params: ClassifyParams = ClassifyParams(),
                   match: MatchParams = MatchParams(), merge_gap_s: float = 15.0
                   ) -> tuple[pd.DataFrame, dict]:
    """One row per located flight over all runs; returns (flights, paths for plotting).

    Track fragments of one flight in a run (a track lost and found again) are merged first
    (:func:`merge_fragments`; ``merge_gap_s=0`` turns it off); ``track_id`` then reads
    e.g. ``"3+5"``.
    """
    geom = runway.geometry()
    tracks = None
    if adsb is not None:
        tracks = AdsbTracks(adsb, runway.to_enu(adsb.lat_deg.to_numpy(), adsb.lon_deg.to_numpy(),
                                                adsb.alt_m.fillna(0.0).to_numpy()))
    rows, paths = [], {}
    for run, f in runs:
        traj = read_trajectory_csv(f)
        prw = runway.to_runway_frame(traj.lat_deg.to_numpy(), traj.lon_deg.to_numpy(),
                                     traj.alt_m.to_numpy())
        penu = runway.to_enu(traj.lat_deg.to_numpy(), traj.lon_deg.to_numpy(),
                             traj.alt_m.to_numpy())
        groups = merge_fragments(traj, penu, merge_gap_s) if merge_gap_s > 0 else [
            (str(int(tid)), idx)
            for tid, idx in traj.groupby("track_id", sort=True).indices.items()]
        for tid, idx in groups:
            g = traj.iloc[idx]
            o = np.argsort(g.t_unix_s.to_numpy(), kind="stable")
            t = g.t_unix_s.to_numpy(float)[o]
            pr = prw[idx][o]
            s = classify_flight(t, pr, geom, params)
            i_near = int(np.argmin(np.hypot(pr[:, 0], pr[:, 1])))
            row = {"flight_id": f"{run}/{tid}", "run": run, "track_id": tid,
                   "t_unix_s": float(t[i_near]),
                   "time_utc": pd.Timestamp(t[i_near], unit="s", tz="UTC").isoformat(),
                   "t_start_unix_s": float(t[0]), "t_end_unix_s": float(t[-1]),
                   "duration_s": float(t[-1] - t[0]), "n_points": int(len(t)),
                   "operation": s.operation, "runway_direction": s.runway_direction,
                   "course_deg": s.course_deg, "lowest_height_m": s.lowest_height_m,
                   "t_lowest_unix_s": s.t_lowest_unix_s, "x_lowest_m": s.x_lowest_m,
                   "median_speed_mps": s.median_speed_mps, "max_speed_mps": s.max_speed_mps,
                   "hover_s": s.hover_s,
                   "track_class": (str(g["class"].mode().iloc[0]) if "class" in g.columns
                                   else s.track_class),
                   "median_sigma_m": float(np.median(g.sigma_m)), "reason": s.reason}
            if tracks is not None:
                row.update(match_flight(t, penu[idx][o], tracks, match))
            rows.append(row)
            paths[row["flight_id"]] = pr
    cols = ["flight_id", "run", "track_id", "t_unix_s", "time_utc", "operation",
            "runway_direction"]
    flights = pd.DataFrame(rows)
    if flights.empty:
        return flights, paths
    flights = flights.sort_values("t_unix_s", kind="stable").reset_index(drop=True)
    return flights[cols + [c for c in flights.columns if c not in cols]], paths


def _counts(df: pd.DataFrame, by: list[str]) -> pd.DataFrame:
    ops = [o for o in OPERATIONS if o in set(df.operation)] or ["arrival"]
    tab = pd.crosstab([df[b] for b in by], df.operation).reindex(columns=ops, fill_value=0)
    tab["total"] = tab.sum(axis=1)
    if "adsb_seen" in df.columns:
        seen = df.groupby(by)["adsb_seen"].agg(["sum", "size"])
        tab["adsb_seen"] = seen["sum"].astype(int)
        tab["adsb_missed"] = (seen["size"] - seen["sum"]).astype(int)
    return tab.reset_index()


def summaries(flights: pd.DataFrame, timezone: str = "UTC") -> dict[str, pd.DataFrame]:
    """Counts per calendar hour, day, hour of day and runway direction (by operation)."""
    from zoneinfo import ZoneInfo

    df = flights.copy()
    local = pd.to_datetime(df.t_unix_s, unit="s", utc=True).dt.tz_convert(ZoneInfo(timezone))
    df["date"] = local.dt.strftime("%Y-%m-%d")
    df["hour"] = local.dt.hour
    df["hour_start"] = local.dt.floor("h").dt.strftime("%Y-%m-%dT%H:00%z")
    df["runway_direction"] = df.runway_direction.replace("", "none")
    return {"hourly": _counts(df, ["hour_start"]), "daily": _counts(df, ["date"]),
            "hour_of_day": _counts(df, ["hour"]),
            "direction": _counts(df, ["runway_direction"])}


_COLORS = {"arrival": "tab:blue", "departure": "tab:orange", "touch-and-go": "tab:green",
           "overflight": "tab:gray", "hovering helicopter": "tab:purple",
           "low approach": "tab:olive", "unknown": "k"}


def _stacked(tab: pd.DataFrame, key: str, path: Path, title: str, xlabel: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ops = [o for o in OPERATIONS if o in tab.columns]
    fig, ax = plt.subplots(figsize=(max(6, 0.35 * len(tab) + 3), 4.2), dpi=110)
    x = np.arange(len(tab))
    bottom = np.zeros(len(tab))
    for op in ops:
        ax.bar(x, tab[op], bottom=bottom, color=_COLORS[op], label=op)
        bottom += tab[op].to_numpy()
    if "adsb_missed" in tab.columns:
        ax.plot(x, tab["adsb_missed"], "kv", ms=6, label="not seen by ADS-B")
    ax.set_xticks(x, tab[key].astype(str), rotation=60 if len(tab) > 8 else 0, ha="right"
                  if len(tab) > 8 else "center", fontsize=7)
    ax.set_xlabel(xlabel)
    ax.set_ylabel("flights")
    ax.set_title(title)
    ax.legend(fontsize=7)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def _tracks_plot(flights: pd.DataFrame, paths: dict, runway: SurveyRunway, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    g = runway.geometry()
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(9, 7), dpi=110, sharex=True)
    seen = set()
    for _, f in flights.iterrows():
        p = paths[f.flight_id]
        lab = f.operation if f.operation not in seen else None
        seen.add(f.operation)
        ls = "-" if f.get("adsb_seen", True) else "--"
        a1.plot(p[:, 0], p[:, 1], ls, color=_COLORS[f.operation], lw=0.9, label=lab)
        a2.plot(p[:, 0], p[:, 2], ls, color=_COLORS[f.operation], lw=0.9)
    for a in (a1, a2):
        a.axvspan(g.x_start_m, g.x_end_m, color="k", alpha=0.08)
        a.grid(alpha=0.3)
    a1.plot([g.x_start_m, g.x_end_m], [0, 0], "k-", lw=3)
    a1.set_ylabel("y, left of runway (m)")
    a2.set_ylabel("height above runway point (m)")
    a2.set_xlabel(f"x along runway heading {runway.heading_deg:.0f} deg (m)")
    a1.set_title("located flights in the runway frame (dashed: not seen by ADS-B)")
    a1.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def write_survey_outputs(flights: pd.DataFrame, paths: dict, runway: SurveyRunway,
                         out_dir: str | Path, timezone: str = "UTC") -> list[Path]:
    """Write flights.csv, the summary CSVs and the plots; returns the paths written."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written = []

    def csv(df: pd.DataFrame, name: str) -> None:
        p = out / name
        tmp = p.with_name(p.name + ".tmp")
        df.to_csv(tmp, index=False, float_format="%.3f")
        tmp.replace(p)
        written.append(p)

    csv(flights, "flights.csv")
    sums = summaries(flights, timezone)
    for key, tab in sums.items():
        csv(tab, f"summary_{key}.csv")
    tz = "" if timezone == "UTC" else f" ({timezone})"
    _stacked(sums["daily"], "date", out / "ops_daily.png", "flights per day", f"date{tz}")
    _stacked(sums["hour_of_day"], "hour", out / "ops_hour_of_day.png",
             "flights per hour of day (all days)", f"hour{tz}")
    _stacked(sums["hourly"], "hour_start", out / "ops_hourly.png", "flights per hour",
             f"hour{tz}")
    _stacked(sums["direction"], "runway_direction", out / "ops_direction.png",
             "flights per runway direction", "runway direction used")
    _tracks_plot(flights, paths, runway, out / "ops_tracks.png")
    written += [out / n for n in ("ops_daily.png", "ops_hour_of_day.png", "ops_hourly.png",
                                  "ops_direction.png", "ops_tracks.png")]
    return written
