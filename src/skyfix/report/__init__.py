"""The run report: figures as PNG files and one self-contained HTML page.

``write_report(OUT)`` reads what the stages left in the run folder and writes
``OUT/report/*.png`` and ``OUT/report.html`` (images embedded as base64, no external URL, so
the page opens offline and can be mailed as one file). Sections appear when their inputs do:

=====================================  ======================================  ==============
figure (HTML id)                       inputs                                  paper
=====================================  ======================================  ==============
``fig-vertical-profile``,              OUT/trajectory.csv, OUT/compare.json,   Figure 14
``fig-horizontal-plane``               OUT/compare_adsb.csv (skyfix compare);
                                       camera path alone without compare.json
``fig-residuals``                      OUT/compare_pairs.csv                   --
``fig-angles-<site>``                  OUT/detect/<site>/*.parquet (all),      Figure 9
                                       OUT/identify/<site>.parquet (aircraft)
``fig-calibration``                    OUT/calibration.json (p_ave_px_per_deg, Figure 11
                                       steps: from_deg, to_deg,
                                       pixel_distance_px)
``fig-confusion``                      OUT/classify_eval.json (tp fn fp tn)    Table 3
``fig-noise-<n>``                      any PNG under OUT/noise/                --
=====================================  ======================================  ==============
"""

from __future__ import annotations

import base64
import datetime as _dt
import html
import json
import math
from pathlib import Path

import numpy as np
import pandas as pd

from skyfix.errors import DataError

__all__ = ["write_report", "FIGURE_IDS"]

FIGURE_IDS = ("fig-vertical-profile", "fig-horizontal-plane", "fig-residuals",
              "fig-calibration", "fig-confusion")
MAX_POINTS = 300_000  # per site and panel: more are subsampled (fixed seed)


def _read_json(path: Path, keys: tuple[str, ...]) -> dict:
    try:
        d = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise DataError(path, f"not valid JSON ({exc})") from None
    if not isinstance(d, dict):
        raise DataError(path, "expected a JSON object")
    for k in keys:
        if k not in d:
            raise DataError(path, f"missing key {k!r} (expected keys {list(keys)})")
    return d


def _read_parquet(path: Path, columns: list[str]) -> pd.DataFrame:
    import pyarrow.parquet as pq

    try:
        schema = pq.read_schema(path)
    except Exception as exc:  # noqa: BLE001 - pyarrow raises several kinds
        raise DataError(path, f"not a readable Parquet file ({exc})") from None
    missing = [c for c in columns if c not in schema.names]
    if missing:
        raise DataError(path, f"missing columns {missing} (detection table schema: "
                              "docs/architecture.md)")
    return pq.read_table(path, columns=columns).to_pandas()


def _subsample(df: pd.DataFrame, n: int, seed: int = 0) -> tuple[pd.DataFrame, bool]:
    if len(df) <= n:
        return df, False
    idx = np.random.default_rng(seed).choice(len(df), n, replace=False)
    return df.iloc[np.sort(idx)], True


class _Page:
    def __init__(self, title: str):
        self.title = title
        self.parts: list[str] = []
        self.figures: list[str] = []

    def h2(self, text: str) -> None:
        self.parts.append(f"<h2>{html.escape(text)}</h2>")

    def p(self, text: str, cls: str = "") -> None:
        c = f' class="{cls}"' if cls else ""
        self.parts.append(f"<p{c}>{html.escape(text)}</p>")

    def pre(self, text: str) -> None:
        self.parts.append(f"<pre>{html.escape(text)}</pre>")

    def table(self, rows: list[tuple], header: tuple | None = None) -> None:
        out = ["<table>"]
        if header:
            out.append("<tr>" + "".join(f"<th>{html.escape(str(h))}</th>" for h in header)
                       + "</tr>")
        for r in rows:
            out.append("<tr>" + "".join(f"<td>{html.escape(str(c))}</td>" for c in r)
                       + "</tr>")
        out.append("</table>")
        self.parts.append("".join(out))

    def image(self, fig_id: str, png: Path, caption: str) -> None:
        b64 = base64.b64encode(png.read_bytes()).decode("ascii")
        self.figures.append(fig_id)
        self.parts.append(
            f'<figure><img id="{html.escape(fig_id)}" alt="{html.escape(caption)}" '
            f'src="data:image/png;base64,{b64}"><figcaption>{html.escape(caption)}'
            "</figcaption></figure>")

    def render(self) -> str:
        css = ("body{font-family:sans-serif;max-width:1000px;margin:2em auto;color:#222}"
               "img{max-width:100%}table{border-collapse:collapse;margin:0.5em 0}"
               "td,th{border:1px solid #bbb;padding:2px 8px;text-align:left}"
               "figure{margin:1em 0}figcaption{font-size:90%;color:#555}"
               ".note{color:#8a4b00}pre{background:#f4f4f4;padding:0.5em;overflow-x:auto}")
        return ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
                f"<title>{html.escape(self.title)}</title><style>{css}</style></head><body>"
                f"<h1>{html.escape(self.title)}</h1>" + "\n".join(self.parts)
                + "</body></html>\n")


def _load_survey(survey):
    if survey is None or hasattr(survey, "origin"):
        return survey
    from skyfix.survey import load_survey

    return load_survey(survey)


def _flight_section(page: _Page, out: Path, fig_dir: Path, survey) -> None:
    from skyfix.frames import Geodetic, Runway, enu_to_runway, geodetic_to_enu
    from skyfix.report.figures import flight_path_panels
    from skyfix.trajectory import read_trajectory_csv

    page.h2("Flight paths: camera and ADS-B (paper Figure 14)")
    traj_path = out / "trajectory.csv"
    cmp_path = out / "compare.json"
    if not traj_path.is_file():
        page.p("No trajectory.csv in the run folder (run skyfix locate).", "note")
        return
    traj = read_trajectory_csv(traj_path)
    if traj.empty:
        page.p("trajectory.csv holds no located points: no flight path to draw.", "note")
        return
    cmp = _read_json(cmp_path, ("frame",)) if cmp_path.is_file() else None
    if cmp is not None:
        fr = cmp["frame"]
        o = fr["origin"]
        origin = Geodetic(o["lat_deg"], o["lon_deg"], o["alt_m"])
        runway = Runway(tuple(fr["runway_origin_enu_m"]), fr["heading_deg"])
        label = fr.get("runway_source", "runway frame")
        tids = cmp.get("track_ids")
        if tids:
            traj = traj[traj["track_id"].isin(tids)]
        sites = {k: np.asarray(v, float) for k, v in fr.get("sites_enu_m", {}).items()}
    else:
        from skyfix.compare import _pca_heading_deg

        if survey is not None:
            origin = survey.origin
        else:
            origin = Geodetic(float(traj.lat_deg.mean()), float(traj.lon_deg.mean()),
                              float(traj.alt_m.min()))
        p = geodetic_to_enu(traj.lat_deg, traj.lon_deg, traj.alt_m, origin)
        if survey is not None and survey.runway is not None:
            runway, label = survey.runway, f"runway {survey.runway.name}".strip()
        else:
            runway = Runway((0.0, 0.0, 0.0), _pca_heading_deg(p, traj.t_unix_s.to_numpy()))
            label = "x along the motion"
        sites = {}
    if survey is not None:
        from skyfix.frames import geodetic_to_enu as g2e

        sites = {s.name: g2e(s.lat_deg, s.lon_deg, s.alt_m, origin) for s in survey.sites}
    cam = enu_to_runway(geodetic_to_enu(traj.lat_deg, traj.lon_deg, traj.alt_m, origin),
                        runway)
    adsb = None
    if cmp is not None and (out / "compare_adsb.csv").is_file():
        a = pd.read_csv(out / "compare_adsb.csv")
        t0, t1 = traj.t_unix_s.min(), traj.t_unix_s.max()
        off = cmp.get("offset_s") or 0.0
        pad = 5.0
        a = a[(a.t_unix_s - off >= t0 - pad) & (a.t_unix_s - off <= t1 + pad)]
        adsb = a[["x_rwy_m", "y_rwy_m", "z_rwy_m"]].to_numpy(float)
    sites_rw = {k: enu_to_runway(np.asarray(v, float), runway) for k, v in sites.items()}
    adsb_label = f"ADS-B {cmp.get('icao', '')} ({cmp.get('alt_kind', '')})" if cmp else "ADS-B"
    pv, ph = flight_path_panels(
        fig_dir / "vertical_profile.png", fig_dir / "horizontal_plane.png", cam, adsb,
        sites_rw, rms_vertical_m=(cmp or {}).get("vertical_profile_rms_m"),
        rms_horizontal_m=(cmp or {}).get("horizontal_plane_rms_m"), frame_label=label,
        adsb_label=adsb_label)
    if cmp is None:
        page.p("No compare.json (run skyfix compare OUT/trajectory.csv adsb.csv): the camera "
               "path is drawn alone.", "note")
    else:
        rows = []
        for key, lab in (("icao", "aircraft"), ("alt_kind", "ADS-B altitude kind"),
                         ("n_matched", "matched points"),
                         ("offset_s", "time offset ADS-B minus camera, s"),
                         ("offset_sigma_s", "  1-sigma, s"),
                         ("vertical_profile_rms_m", "RMS vertical profile (Fig. 14a), m"),
                         ("horizontal_plane_rms_m", "RMS horizontal plane (Fig. 14b), m"),
                         ("rms_3d_m", "RMS 3D time-matched, m"),
                         ("rms_horizontal_m", "RMS horizontal, m"),
                         ("rms_vertical_m", "RMS vertical, m"),
                         ("bias_along_m", "bias along track, m"),
                         ("bias_cross_m", "bias cross track, m"),
                         ("bias_vertical_m", "bias vertical, m"),
                         ("vertical_offset_m", "vertical offset (camera - ADS-B), m")):
            v = cmp.get(key)
            rows.append((lab, f"{v:.3f}" if isinstance(v, float) else
                         ("-" if v is None else v)))
        if cmp.get("vertical_offset_applied"):
            rows.append(("vertical offset removed", "yes (ADS-B not ellipsoidal)"))
        page.table(rows, ("figure", "value"))
        for n in cmp.get("notes", []):
            page.p(n, "note")
    page.image("fig-vertical-profile", pv, "(a) Vertical profile: height against distance "
               "along the x axis; circles camera, squares ADS-B, lines the camera sites.")
    page.image("fig-horizontal-plane", ph, "(b) Horizontal plane; circles camera, squares "
               "ADS-B, triangles the camera sites.")
    if cmp is not None and (out / "compare_pairs.csv").is_file():
        from skyfix.report.figures import residuals_vs_time

        pr = pd.read_csv(out / "compare_pairs.csv")
        if len(pr):
            png = residuals_vs_time(fig_dir / "residuals.png", pr.t_adsb_unix_s, pr.dx_m,
                                    pr.dy_m, pr.dz_m, offset_s=cmp.get("offset_s"))
            page.image("fig-residuals", png, "Camera minus ADS-B at each matched ADS-B "
                       "point, runway frame.")


def _angles_section(page: _Page, out: Path, fig_dir: Path) -> None:
    from skyfix.report.figures import angles_vs_time

    det_root, id_root = out / "detect", out / "identify"
    sites = sorted({p.name for p in det_root.iterdir() if p.is_dir()} if det_root.is_dir()
                   else set())
    if id_root.is_dir():
        sites = sorted(set(sites) | {p.stem for p in id_root.glob("*.parquet")})
    page.h2("Detections per site: azimuth and elevation against time (paper Figure 9)")
    if not sites:
        page.p("No detections in the run folder (OUT/detect/<site>/).", "note")
        return
    cols = ["t_unix_s", "azimuth_deg", "elevation_deg"]
    for site in sites:
        parts = [_read_parquet(f, cols) for f in sorted((det_root / site).glob("*.parquet"))] \
            if (det_root / site).is_dir() else []
        det = pd.concat(parts, ignore_index=True) if parts else pd.DataFrame(columns=cols)
        idp = id_root / f"{site}.parquet"
        if idp.is_file():
            ident = _read_parquet(idp, cols + ["class"])
            ac = ident[ident["class"].astype(str) == "aircraft"]
        else:
            ac = pd.DataFrame(columns=cols)
        if det.empty and idp.is_file():
            det = ident[cols]
        det, sub1 = _subsample(det, MAX_POINTS)
        ac, sub2 = _subsample(ac, MAX_POINTS, 1)
        note = "subsampled" if (sub1 or sub2) else ""
        png = angles_vs_time(fig_dir / f"angles_{site}.png", site, det.t_unix_s,
                             det.azimuth_deg, det.elevation_deg, ac.t_unix_s, ac.azimuth_deg,
                             ac.elevation_deg, note=note)
        cap = (f"Site {site}: {len(det)} detections (grey), {len(ac)} classified as aircraft "
               "(red).")
        if not idp.is_file():
            cap += " No identify output: no aircraft highlighted."
        page.image(f"fig-angles-{site}", png, cap)


def _read_calibration(path: Path) -> tuple[list, float]:
    d = _read_json(path, ("p_ave_px_per_deg", "steps"))
    steps = d["steps"]
    if not isinstance(steps, list) or not steps:
        raise DataError(path, "key 'steps' must be a non-empty list of {from_deg, to_deg, "
                              "pixel_distance_px}")
    for i, st in enumerate(steps):
        try:
            ok = all(math.isfinite(float(st[k]))
                     for k in ("from_deg", "to_deg", "pixel_distance_px"))
        except (TypeError, KeyError, ValueError):
            ok = False
        if not ok:
            raise DataError(path, f"steps[{i}] must have numeric from_deg, to_deg, "
                                  "pixel_distance_px")
    try:
        p_ave = float(d["p_ave_px_per_deg"])
    except (TypeError, ValueError):
        p_ave = math.nan
    if not (math.isfinite(p_ave) and p_ave > 0):
        raise DataError(path, "p_ave_px_per_deg must be a positive number, got "
                              f"{d['p_ave_px_per_deg']!r}")
    return steps, p_ave


def _read_confusion(path: Path) -> tuple[int, int, int, int]:
    d = _read_json(path, ("tp", "fn", "fp", "tn"))
    try:
        counts = tuple(int(d[k]) for k in ("tp", "fn", "fp", "tn"))
    except (TypeError, ValueError):
        raise DataError(path, "tp, fn, fp, tn must be integer counts") from None
    if min(counts) < 0:
        raise DataError(path, f"tp, fn, fp, tn must be >= 0, got {counts}")
    return counts


def _calibration_section(page: _Page, path: Path, fig_dir: Path) -> None:
    from skyfix.report.figures import calibration_curve

    page.h2("Lens calibration (paper Figure 11)")
    if not path.is_file():
        page.p("No calibration.json in the run folder.", "note")
        return
    steps, p_ave = _read_calibration(path)
    png = calibration_curve(fig_dir / "calibration.png", steps, p_ave)
    page.image("fig-calibration", png, f"Pixel distance of each elevation step; dotted: "
               f"p_ave = {p_ave:.3f} px/deg times the step; labels: difference from it, px.")


def _confusion_section(page: _Page, path: Path, fig_dir: Path) -> None:
    from skyfix.report.figures import confusion_matrix

    page.h2("Aircraft classification (paper Table 3)")
    if not path.is_file():
        page.p("No classify_eval.json in the run folder (skyfix evaluate classify).", "note")
        return
    tp, fn, fp, tn = _read_confusion(path)
    png = confusion_matrix(fig_dir / "confusion.png", tp, fn, fp, tn)

    def pct(a, b):
        return f"{100 * a / b:.1f}" if b else "-"

    n = tp + fn + fp + tn
    page.table([("aircraft", tp, fn, tp + fn, pct(tp, tp + fn)),
                ("non-aircraft", fp, tn, fp + tn, pct(tn, fp + tn)),
                ("N", tp + fp, fn + tn, n, ""),
                ("precision [%]", pct(tp, tp + fp), pct(tn, fn + tn), "total",
                 pct(tp + tn, n))],
               ("true \\ predicted", "aircraft", "non-aircraft", "N", "recall [%]"))
    page.image("fig-confusion", png, "Confusion matrix: rows the true class, columns the "
               "predicted one.")


def _noise_section(page: _Page, out: Path) -> None:
    pngs = sorted((out / "noise").rglob("*.png")) if (out / "noise").is_dir() else []
    if not pngs:
        return
    page.h2("Noise")
    for k, p in enumerate(pngs):
        page.image(f"fig-noise-{k}", p, str(p.relative_to(out)))


RUN_FOLDER_ENTRIES = ("trajectory.csv", "summary.txt", "detect", "identify", "fuse",
                      "compare.json", "calibration.json", "classify_eval.json", "noise")


def write_report(out_dir: str | Path, survey=None, *, calibration: str | Path | None = None
                 ) -> Path:
    """Write ``OUT/report.html`` (self-contained) and ``OUT/report/*.png``.

    Parameters
    ----------
    out_dir : the run folder (what ``skyfix locate`` wrote, plus compare / evaluate outputs)
    survey : a Survey or a survey.toml path (sites and runway for the flight-path figures)
    calibration : a calibration JSON (default ``OUT/calibration.json``)

    Returns the path of report.html. Inputs that are absent leave a note in the page;
    malformed ones raise DataError naming the file.
    """
    out = Path(out_dir)
    if not out.is_dir():
        raise DataError(out, "is not a run folder (expected a directory)")
    survey = _load_survey(survey)
    cal_path = Path(calibration) if calibration else out / "calibration.json"
    if calibration and not cal_path.is_file():
        raise DataError(cal_path, "calibration file not found")
    if not calibration and not any((out / n).exists() for n in RUN_FOLDER_ENTRIES):
        raise DataError(out, "holds none of a run folder's outputs (expected one of "
                             f"{', '.join(RUN_FOLDER_ENTRIES)}: run skyfix locate -o "
                             f"{out} first)")
    # small inputs checked before any figure is drawn: a mistake fails fast
    if cal_path.is_file():
        _read_calibration(cal_path)
    if (out / "classify_eval.json").is_file():
        _read_confusion(out / "classify_eval.json")
    if (out / "compare.json").is_file():
        _read_json(out / "compare.json", ("frame",))
    fig_dir = out / "report"
    fig_dir.mkdir(exist_ok=True)
    for old in fig_dir.glob("*.png"):  # this folder is the report's: no stale figures
        old.unlink()
    page = _Page(f"skyfix report: {out.resolve().name}")
    now = _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d %H:%M:%S UTC")
    page.p(f"Run folder {out.resolve()}; generated {now}"
           + (f"; survey {survey.name}" if survey is not None else ""))
    if (out / "summary.txt").is_file():
        page.pre((out / "summary.txt").read_text(errors="replace"))
    _flight_section(page, out, fig_dir, survey)
    _angles_section(page, out, fig_dir)
    _calibration_section(page, cal_path, fig_dir)
    _confusion_section(page, out / "classify_eval.json", fig_dir)
    _noise_section(page, out)
    path = out / "report.html"
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(page.render(), encoding="utf-8")
    tmp.replace(path)
    return path
