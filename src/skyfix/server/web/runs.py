"""Locate runs and exported surveys in the server's data folder, as JSON for the web page.

::

    DATA/runs/NAME/            a run folder (``skyfix locate SURVEY -o DATA/runs/NAME``, or a
                               copy / symlink of one): trajectory.csv, detect/, identify/,
                               compare.json, report.html, ... (docs/architecture.md)
    DATA/runs/NAME/crops/*.png optional: loose crops to label (besides detect/*/*.parquet)
    DATA/runs/NAME/adsb.csv    optional: a normalized ADS-B table (skyfix adsb) drawn beside
                               the camera path when there is no compare.json
    DATA/runs/NAME/survey.toml optional (or run.json {"survey": "PATH"}, relative to the run
                               folder or to DATA): sites and runway of the run
    DATA/exports/NAME/survey.toml  surveys written by ``skyfix server export``

No web framework here: plain functions over paths, numpy and pandas.
"""

from __future__ import annotations

import json
import math
import re
import threading
import tomllib
from collections import OrderedDict
from pathlib import Path

import numpy as np
import pandas as pd

from skyfix.errors import DataError

__all__ = ["RUN_NAME_RE", "RUN_FILES", "list_runs", "list_surveys", "run_dir", "run_view",
           "CropIndex"]

RUN_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_-]{0,95}$")
CROP_ID_RE = re.compile(r"^(?:[A-Za-z0-9_-]{1,64}\.-?[0-9]{1,19}|png\.[A-Za-z0-9_-]{1,120})$")
PNG_STEM_RE = re.compile(r"^[A-Za-z0-9_-]{1,120}$")
# files of a run that may be downloaded, with their media types
RUN_FILES = {
    "trajectory.csv": "text/csv", "trajectory.geojson": "application/geo+json",
    "trajectory.kml": "application/vnd.google-earth.kml+xml", "report.html": "text/html",
    "compare.json": "application/json", "compare_adsb.csv": "text/csv",
    "compare_pairs.csv": "text/csv", "summary.txt": "text/plain",
}
MAX_POINTS = 20000  # points sent to the page per run (evenly subsampled beyond)


class NotFound(Exception):
    """A run, survey, crop or file that is not there (answered 404)."""


def runs_root(data_dir: Path) -> Path:
    return Path(data_dir) / "runs"


def run_dir(data_dir: Path, name: str) -> Path:
    """The folder of run ``name``; ValueError for a bad name, NotFound when absent."""
    if not isinstance(name, str) or not RUN_NAME_RE.match(name):
        raise ValueError(f"bad run name {str(name)[:80]!r}: expected 1-96 letters, digits, _ "
                         "or -, starting with a letter or digit")
    d = runs_root(data_dir) / name
    if not (d / "trajectory.csv").is_file() and not (d / "detect").is_dir() \
            and not (d / "crops").is_dir():
        raise NotFound(f"no run {name!r} (expected a folder DATA/runs/{name}/ holding "
                       "trajectory.csv, detect/ or crops/)")
    return d


def _read_json(path: Path) -> dict | None:
    if not path.is_file():
        return None
    try:
        d = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError, UnicodeDecodeError) as exc:
        raise DataError(path, f"not readable JSON ({exc})") from None
    return d if isinstance(d, dict) else None


def _finite(x) -> float | None:
    try:
        x = float(x)
    except (TypeError, ValueError):
        return None
    return x if math.isfinite(x) else None


def _clean(x):
    """JSON-safe: non-finite floats to None, recursively."""
    if isinstance(x, dict):
        return {k: _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def _r(a, nd: int = 3) -> list:
    """A float array as a JSON list (None for non-finite), rounded."""
    a = np.round(np.asarray(a, float), nd)
    return [None if not math.isfinite(v) else v for v in a.tolist()]


# --- listing -------------------------------------------------------------------------

def _trajectory_summary(path: Path) -> dict:
    try:
        df = pd.read_csv(path, usecols=lambda c: c in ("track_id", "t_unix_s", "sigma_m"))
    except Exception:  # noqa: BLE001 - a broken file is listed as such, not a 500
        return {"error": "trajectory.csv is not readable"}
    if df.empty or "t_unix_s" not in df:
        return {"n_points": 0, "n_tracks": 0, "t_start_unix_s": None, "t_end_unix_s": None}
    return {"n_points": int(len(df)),
            "n_tracks": int(df["track_id"].nunique()) if "track_id" in df else 0,
            "t_start_unix_s": _finite(df["t_unix_s"].min()),
            "t_end_unix_s": _finite(df["t_unix_s"].max()),
            "sigma_median_m": _finite(df["sigma_m"].median()) if "sigma_m" in df else None}


def list_runs(data_dir: Path) -> list[dict]:
    """Every run folder under DATA/runs with a short summary, newest first."""
    root = runs_root(data_dir)
    out = []
    if not root.is_dir():
        return out
    for d in root.iterdir():
        if not d.is_dir() or not RUN_NAME_RE.match(d.name):
            continue
        has_traj = (d / "trajectory.csv").is_file()
        if not has_traj and not (d / "detect").is_dir() and not (d / "crops").is_dir():
            continue
        item = {"name": d.name, "has_trajectory": has_traj,
                "files": [f for f in RUN_FILES if (d / f).is_file()],
                "has_compare": (d / "compare.json").is_file(),
                "has_report": (d / "report.html").is_file(),
                "modified_unix_s": d.stat().st_mtime}
        if has_traj:
            item.update(_trajectory_summary(d / "trajectory.csv"))
        cmp = None
        try:
            cmp = _read_json(d / "compare.json")
        except DataError:
            pass
        if cmp:
            item["compare"] = _clean({k: cmp.get(k) for k in (
                "icao", "callsign", "n_matched", "vertical_profile_rms_m",
                "horizontal_plane_rms_m", "rms_3d_m")})
        out.append(item)
    out.sort(key=lambda r: r["modified_unix_s"], reverse=True)
    return out


def list_surveys(data_dir: Path) -> list[dict]:
    """Surveys under DATA/exports (and DATA/surveys): name, sites, videos, time span."""
    out = []
    for sub in ("exports", "surveys"):
        root = Path(data_dir) / sub
        if not root.is_dir():
            continue
        for toml in sorted(root.glob("*/survey.toml")):
            item = {"name": toml.parent.name, "path": f"{sub}/{toml.parent.name}/survey.toml"}
            try:
                d = tomllib.loads(toml.read_text(encoding="utf-8"))
            except (OSError, tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
                item["error"] = f"survey.toml is not readable: {exc}"
                out.append(item)
                continue
            sites = d.get("sites") if isinstance(d.get("sites"), list) else []
            item["title"] = d.get("name", toml.parent.name)
            item["sites"] = [s.get("name") for s in sites if isinstance(s, dict)]
            videos, t0, t1 = 0, None, None
            for s in item["sites"]:
                if not isinstance(s, str):
                    continue
                for fc in (toml.parent / s).glob("*.frames.csv"):
                    videos += 1
                    try:
                        with open(fc, "rb") as fh:
                            lines = fh.read().splitlines()
                        a = float(lines[1].split(b",")[1])
                        b = float(lines[-1].split(b",")[1])
                    except (OSError, IndexError, ValueError):
                        continue
                    t0 = a if t0 is None else min(t0, a)
                    t1 = b if t1 is None else max(t1, b)
            item.update(videos=videos, t_start_unix_s=t0, t_end_unix_s=t1,
                        modified_unix_s=toml.stat().st_mtime)
            out.append(item)
    return out


# --- one run: the trajectory in the page's frames ------------------------------------

def _recover_origin(traj: pd.DataFrame):
    """The ENU origin of a trajectory table, from one point's WGS84 and ENU coordinates."""
    from skyfix.frames import Geodetic, enu_to_geodetic, geodetic_to_enu

    r = traj.iloc[0]
    p_geo = (float(r.lat_deg), float(r.lon_deg), float(r.alt_m))
    e = np.array([r.east_m, r.north_m, r.up_m], float)
    o = Geodetic(*p_geo)
    for _ in range(4):
        diff = e - geodetic_to_enu(*p_geo, o)
        lat, lon, alt = enu_to_geodetic(-diff, o)
        o = Geodetic(float(lat), float(lon), float(alt))
    return o


def _fit_runway(traj: pd.DataFrame):
    """The runway frame (origin, heading) of a table that has x_rwy_m, y_rwy_m, z_rwy_m."""
    from skyfix.frames import Runway

    E = traj[["east_m", "north_m"]].to_numpy(float)
    R = traj[["x_rwy_m", "y_rwy_m"]].to_numpy(float)
    Ec, Rc = E - E.mean(0), R - R.mean(0)
    if len(E) < 2 or np.linalg.norm(Ec) < 1e-6:
        return None
    M, *_ = np.linalg.lstsq(Ec, Rc, rcond=None)   # R = E @ M, M[:, 0] = (sin h, cos h)
    h = math.degrees(math.atan2(M[0, 0], M[1, 0])) % 360.0
    rw = Runway((0.0, 0.0, 0.0), h)
    Rot = rw.R_enu_runway[:2, :2]
    o_h = E.mean(0) - R.mean(0) @ Rot.T
    o_u = float(np.mean(traj.up_m.to_numpy(float) - traj.z_rwy_m.to_numpy(float)))
    return Runway((float(o_h[0]), float(o_h[1]), o_u), h, "runway")


def _along_track_frame(p_enu: np.ndarray, t: np.ndarray):
    """A frame with x along the mean horizontal direction of motion (origin at ENU 0)."""
    from skyfix.frames import Runway

    xy = p_enu[:, :2] - p_enu[:, :2].mean(0)
    if len(xy) < 2 or np.linalg.norm(xy) < 1e-9:
        return Runway((0.0, 0.0, 0.0), 0.0, "along track")
    _, _, vt = np.linalg.svd(xy, full_matrices=False)
    d = vt[0]
    order = np.argsort(t)
    if np.dot(xy[order[-1]] - xy[order[0]], d) < 0:
        d = -d
    return Runway((0.0, 0.0, 0.0), math.degrees(math.atan2(d[0], d[1])) % 360.0, "along track")


def _survey_of_run(d: Path, data_dir: Path):
    from skyfix.survey import load_survey

    cand = d / "survey.toml"
    meta = None
    try:
        meta = _read_json(d / "run.json")
    except DataError:
        meta = None
    if not cand.is_file() and meta and isinstance(meta.get("survey"), str):
        for base in (d, Path(data_dir)):
            p = (base / meta["survey"])
            if p.is_file():
                cand = p
                break
    if not cand.is_file():
        return None
    try:
        return load_survey(cand)
    except Exception:  # noqa: BLE001 - a broken survey must not hide the trajectory
        return None


def run_view(data_dir: Path, name: str, catalogue=None) -> dict:
    """Everything the page draws for one run (see docs/web.md, GET /api/v1/runs/NAME)."""
    from skyfix.frames import Geodetic, Runway, enu_to_runway, geodetic_to_enu
    from skyfix.trajectory import read_trajectory_csv

    d = run_dir(data_dir, name)
    out: dict = {"name": name, "files": [f for f in RUN_FILES if (d / f).is_file()],
                 "notes": []}
    cmp = _read_json(d / "compare.json")
    survey = _survey_of_run(d, data_dir)
    traj = read_trajectory_csv(d / "trajectory.csv") if (d / "trajectory.csv").is_file() \
        else None
    if traj is None or traj.empty:
        out.update(n_points=0, tracks=[], sites=[], adsb=None, frame=None,
                   compare=_clean(cmp) if cmp else None)
        if traj is None:
            out["notes"].append("no trajectory.csv in this run (run skyfix locate)")
        return out
    traj = traj.sort_values(["track_id", "t_unix_s"], kind="stable").reset_index(drop=True)
    n_all = len(traj)
    if n_all > MAX_POINTS:
        idx = np.unique(np.linspace(0, n_all - 1, MAX_POINTS).round().astype(int))
        traj = traj.iloc[idx].reset_index(drop=True)
        out["notes"].append(f"{n_all} points: every {n_all / len(traj):.1f}th drawn")

    # origin of the ENU coordinates
    if cmp and isinstance(cmp.get("frame"), dict) and cmp["frame"].get("origin"):
        o = cmp["frame"]["origin"]
        origin = Geodetic(o["lat_deg"], o["lon_deg"], o["alt_m"])
    elif survey is not None:
        origin = survey.origin
    else:
        origin = _recover_origin(traj)
    p = traj[["east_m", "north_m", "up_m"]].to_numpy(float)
    t = traj["t_unix_s"].to_numpy(float)

    # the frame of the two 2D views
    frame_kind = "runway"
    if cmp and isinstance(cmp.get("frame"), dict) and "heading_deg" in cmp["frame"]:
        fr = cmp["frame"]
        runway = Runway(tuple(fr["runway_origin_enu_m"]), fr["heading_deg"])
        label = str(fr.get("runway_source") or "runway frame (compare.json)")
    elif {"x_rwy_m", "y_rwy_m", "z_rwy_m"} <= set(traj.columns) and _fit_runway(traj):
        runway, label = _fit_runway(traj), "runway frame (trajectory.csv x_rwy_m, y_rwy_m)"
    elif survey is not None and survey.runway is not None:
        runway, label = survey.runway, f"runway {survey.runway.name}".strip()
    else:
        runway, label, frame_kind = _along_track_frame(p, t), "x along the motion", "enu"
    q = enu_to_runway(p, runway)
    if frame_kind == "runway" and {"x_rwy_m", "y_rwy_m", "z_rwy_m"} <= set(traj.columns) \
            and not cmp:
        q = traj[["x_rwy_m", "y_rwy_m", "z_rwy_m"]].to_numpy(float)
    out["frame"] = {"kind": frame_kind, "label": label, "heading_deg": float(runway.heading_deg),
                    "origin_enu_m": [float(v) for v in runway.origin_enu],
                    "origin": {"lat_deg": origin.lat_deg, "lon_deg": origin.lon_deg,
                               "alt_m": origin.alt_m}}

    # per-point sigma: horizontal (radius) and vertical (bar), metres
    s3 = traj["sigma_m"].to_numpy(float)
    if {"sigma_east_m", "sigma_north_m"} <= set(traj.columns):
        sh = np.hypot(traj.sigma_east_m.to_numpy(float), traj.sigma_north_m.to_numpy(float))
        sigma_kind = "per axis"
    else:
        sh = s3
        sigma_kind = "3D sigma_m (no per-axis sigmas in trajectory.csv)"
    sv = traj["sigma_up_m"].to_numpy(float) if "sigma_up_m" in traj.columns else s3
    out["sigma_kind"] = sigma_kind
    tracks = []
    for tid, g in traj.groupby("track_id", sort=True):
        i = g.index.to_numpy()
        tracks.append({"track_id": int(tid), "n": int(len(i)), "t_unix_s": _r(t[i], 3),
                       "east_m": _r(p[i, 0], 2), "north_m": _r(p[i, 1], 2),
                       "up_m": _r(p[i, 2], 2), "x_m": _r(q[i, 0], 2), "y_m": _r(q[i, 1], 2),
                       "z_m": _r(q[i, 2], 2), "sigma_m": _r(s3[i], 2),
                       "sigma_h_m": _r(sh[i], 2), "sigma_v_m": _r(sv[i], 2),
                       "n_sites": [int(v) for v in g["n_sites"]]})
    out["tracks"] = tracks
    out["n_points"] = int(len(traj))
    out["n_points_total"] = int(n_all)

    # sites
    sites: dict[str, np.ndarray] = {}
    if cmp and isinstance(cmp.get("frame"), dict) and cmp["frame"].get("sites_enu_m"):
        sites = {k: np.asarray(v, float) for k, v in cmp["frame"]["sites_enu_m"].items()}
    elif survey is not None:
        sites = {s.name: geodetic_to_enu(s.lat_deg, s.lon_deg, s.alt_m, origin)
                 for s in survey.sites}
    elif catalogue is not None:
        names = sorted(x.name for x in (d / "detect").iterdir() if x.is_dir()) \
            if (d / "detect").is_dir() else catalogue.sites()
        for s in names:
            cal = catalogue.calibration(s)
            if cal:
                sites[s] = geodetic_to_enu(cal["lat_deg"], cal["lon_deg"], cal["alt_m"], origin)
        if sites:
            out["notes"].append("sites from the server's registered positions")
    out["sites"] = []
    for k, v in sites.items():
        v = np.asarray(v, float).reshape(3)
        w = enu_to_runway(v, runway)
        out["sites"].append({"name": k, "east_m": round(float(v[0]), 2),
                             "north_m": round(float(v[1]), 2), "up_m": round(float(v[2]), 2),
                             "x_m": round(float(w[0]), 2), "y_m": round(float(w[1]), 2),
                             "z_m": round(float(w[2]), 2)})

    # ADS-B beside it
    out["adsb"] = _adsb_path(d, cmp, traj, origin, runway)
    out["compare"] = None if not cmp else _clean({k: cmp.get(k) for k in (
        "icao", "callsign", "alt_kind", "n_matched", "offset_s", "offset_sigma_s",
        "vertical_profile_rms_m", "horizontal_plane_rms_m", "rms_3d_m", "rms_horizontal_m",
        "rms_vertical_m", "vertical_offset_m", "vertical_offset_applied", "notes")})
    return out


def _adsb_path(d: Path, cmp, traj, origin, runway) -> dict | None:
    from skyfix.frames import enu_to_runway, geodetic_to_enu

    t0, t1 = float(traj.t_unix_s.min()), float(traj.t_unix_s.max())
    if cmp and (d / "compare_adsb.csv").is_file():
        a = pd.read_csv(d / "compare_adsb.csv")
        off = _finite(cmp.get("offset_s")) or 0.0
        pad = 5.0
        a = a[(a.t_unix_s - off >= t0 - pad) & (a.t_unix_s - off <= t1 + pad)]
        pe = a[["east_m", "north_m", "up_m"]].to_numpy(float)
        src = "compare_adsb.csv"
        label = f"ADS-B {cmp.get('icao', '')} ({cmp.get('alt_kind', '')})"
    elif (d / "adsb.csv").is_file():
        try:
            a = pd.read_csv(d / "adsb.csv")
        except Exception as exc:  # noqa: BLE001
            raise DataError(d / "adsb.csv", f"not a readable CSV: {exc}") from None
        need = {"t_unix_s", "lat_deg", "lon_deg", "alt_m"}
        if not need <= set(a.columns):
            raise DataError(d / "adsb.csv", f"ADS-B table is missing columns "
                            f"{sorted(need - set(a.columns))}")
        a = a[(a.t_unix_s >= t0 - 30) & (a.t_unix_s <= t1 + 30)].dropna(
            subset=["lat_deg", "lon_deg", "alt_m"])
        pe = geodetic_to_enu(a.lat_deg, a.lon_deg, a.alt_m, origin).reshape(-1, 3)
        src = "adsb.csv"
        icaos = sorted(set(map(str, a["icao"]))) if "icao" in a.columns else []
        label = "ADS-B " + ", ".join(icaos[:3]) + (" (not time-matched)" if icaos else "")
    else:
        return None
    if len(pe) == 0:
        return None
    q = enu_to_runway(pe, runway)
    return {"source": src, "label": label.strip(), "n": int(len(pe)),
            "t_unix_s": _r(a.t_unix_s.to_numpy(float), 3),
            "east_m": _r(pe[:, 0], 2), "north_m": _r(pe[:, 1], 2), "up_m": _r(pe[:, 2], 2),
            "x_m": _r(q[:, 0], 2), "y_m": _r(q[:, 1], 2), "z_m": _r(q[:, 2], 2)}


# --- crops of a run ------------------------------------------------------------------

_INDEX_COLS = ("site", "det_id", "t_unix_s", "frame_index", "azimuth_deg", "elevation_deg",
               "bbox_w_px", "bbox_h_px", "video")


class CropIndex:
    """Crops of the runs: detect/<site>/*.parquet ``crop_png`` rows and crops/*.png files.

    The index (no image bytes) is cached per run and rebuilt when a file changes; crop
    columns are read per Parquet file and kept in a small LRU cache.
    """

    def __init__(self, data_dir: Path, cache_bytes: int = 128 << 20):
        self.data_dir = Path(data_dir)
        self._lock = threading.Lock()
        self._index: dict[str, tuple[tuple, pd.DataFrame, dict]] = {}
        self._crops: OrderedDict[tuple, list] = OrderedDict()   # (file, mtime, rg) -> PNGs
        self._cache_bytes = cache_bytes
        self._cached = 0

    def _sources(self, d: Path) -> tuple[list[Path], list[Path]]:
        pq_files = sorted((d / "detect").glob("*/*.parquet")) if (d / "detect").is_dir() else []
        pngs = sorted(p for p in (d / "crops").glob("*.png") if PNG_STEM_RE.match(p.stem)) \
            if (d / "crops").is_dir() else []
        return pq_files, pngs

    def index(self, run: str) -> pd.DataFrame:
        """One row per crop: crop_id, site, det_id, t_unix_s, ..., source, row, track_id,
        class, confidence (the last three from identify/ when present)."""
        d = run_dir(self.data_dir, run)
        pq_files, pngs = self._sources(d)
        ident = sorted((d / "identify").glob("*.parquet")) if (d / "identify").is_dir() else []
        key = tuple((str(p), p.stat().st_mtime_ns, p.stat().st_size)
                    for p in pq_files + ident) + (len(pngs),)
        return self._entry(run, d, pq_files, pngs, ident, key)[0]

    def _entry(self, run, d, pq_files, pngs, ident, key):
        with self._lock:
            hit = self._index.get(run)
            if hit is not None and hit[0] == key:
                return hit[1], hit[2]
        df = self._build(d, pq_files, pngs, ident)
        pos = dict(zip(df["crop_id"], range(len(df))))
        with self._lock:
            self._index[run] = (key, df, pos)
        return df, pos

    def _positions(self, run: str) -> tuple[pd.DataFrame, dict]:
        df = self.index(run)
        with self._lock:
            return df, self._index[run][2]

    def _build(self, d: Path, pq_files, pngs, ident) -> pd.DataFrame:
        import pyarrow.parquet as pq

        parts = []
        for f in pq_files:
            try:
                pf = pq.ParquetFile(f)
            except Exception as exc:  # noqa: BLE001
                raise DataError(f, f"not a readable Parquet file ({exc})") from None
            names = pf.schema_arrow.names
            if "crop_png" not in names or "det_id" not in names:
                continue
            cols = [c for c in _INDEX_COLS if c in names]
            t = pf.read(columns=cols).to_pandas()
            if "site" not in t.columns:
                t["site"] = f.parent.name
            t["source"] = str(f)
            sizes = [pf.metadata.row_group(i).num_rows for i in range(pf.num_row_groups)]
            t["rg"] = np.repeat(np.arange(len(sizes)), sizes).astype(np.int64)
            t["row"] = np.concatenate([np.arange(n) for n in sizes]).astype(np.int64) \
                if sizes else np.zeros(0, np.int64)
            parts.append(t)
        df = pd.concat(parts, ignore_index=True) if parts else pd.DataFrame(
            {"site": pd.Series([], dtype=str), "det_id": pd.Series([], dtype=np.int64)})
        df["site"] = df["site"].astype(str)
        if len(df):
            df["det_id"] = df["det_id"].astype(np.int64)
            df["crop_id"] = df["site"] + "." + df["det_id"].astype(str)
            df = df[df["site"].str.fullmatch(r"[A-Za-z0-9_-]{1,64}")]
        else:
            df["crop_id"] = pd.Series([], dtype=str)
        if ident and len(df):
            ids = []
            for f in ident:
                try:
                    import pyarrow.parquet as pq2
                    cols = [c for c in ("site", "det_id", "track_id", "class", "confidence")
                            if c in pq2.ParquetFile(f).schema_arrow.names]
                    t = pq2.read_table(f, columns=cols).to_pandas()
                except Exception:  # noqa: BLE001 - a hint only
                    continue
                if "site" not in t.columns:
                    t["site"] = f.stem
                ids.append(t)
            if ids:
                it = pd.concat(ids, ignore_index=True).drop_duplicates(["site", "det_id"])
                it["site"] = it["site"].astype(str)
                df = df.merge(it, on=["site", "det_id"], how="left")
        if pngs:
            extra = pd.DataFrame({"crop_id": ["png." + p.stem for p in pngs],
                                  "site": "", "det_id": -1, "source": [str(p) for p in pngs],
                                  "rg": -1, "row": -1})
            df = pd.concat([df, extra], ignore_index=True)
        if "track_id" in df.columns:
            df["track_id"] = df["track_id"].fillna(-1).astype(np.int64)
            df["_untracked"] = df["track_id"] < 0
        # crops of one track side by side (faster to label), untracked ones after
        sort = [c for c in ("site", "_untracked", "track_id", "t_unix_s", "det_id")
                if c in df.columns]
        df = df.sort_values(sort, kind="stable").reset_index(drop=True)
        return df.drop(columns=["_untracked"], errors="ignore")

    def png(self, run: str, crop_id: str) -> bytes:
        """The PNG bytes of one crop (NotFound when the run has no such crop)."""
        if not CROP_ID_RE.match(crop_id or ""):
            raise ValueError(f"bad crop id {str(crop_id)[:80]!r}: expected SITE.DET_ID or "
                             "png.NAME")
        df, pos = self._positions(run)
        i = pos.get(crop_id)
        if i is None:
            raise NotFound(f"run {run!r} has no crop {crop_id!r}")
        return self.png_at(df["source"].iat[i], int(df["rg"].iat[i]), int(df["row"].iat[i]),
                           run, crop_id)

    def png_at(self, src: str, rg: int, row: int, run: str = "", crop_id: str = "") -> bytes:
        """The PNG of row ``row`` of row group ``rg`` of Parquet file ``src`` (a loose PNG
        file when ``row`` < 0); row groups are cached (LRU, bounded in bytes)."""
        if row < 0:
            return Path(src).read_bytes()
        key = (src, Path(src).stat().st_mtime_ns, rg)
        with self._lock:
            col = self._crops.get(key)
            if col is not None:
                self._crops.move_to_end(key)
        if col is None:
            import pyarrow.parquet as pq

            col = pq.ParquetFile(src).read_row_group(rg, columns=["crop_png"]) \
                .column("crop_png").to_pylist()
            size = sum(len(c or b"") for c in col)
            with self._lock:
                if key not in self._crops:
                    self._crops[key] = col
                    self._cached += size
                while self._cached > self._cache_bytes and len(self._crops) > 1:
                    _, old = self._crops.popitem(last=False)
                    self._cached -= sum(len(c or b"") for c in old)
        data = col[row]
        if not data:
            raise NotFound(f"crop {crop_id!r} of run {run!r} has no image")
        return bytes(data)
