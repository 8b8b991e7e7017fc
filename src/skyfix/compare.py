"""Camera trajectory against ADS-B: one frame, matched in time, the paper's figures.

Both paths go into the survey's ENU frame (WGS84 -> ENU at the survey origin) and its runway
frame (x along the runway heading, y to the left, z up; when the survey has no runway, a
frame with x along the aircraft's mean horizontal direction of motion over the compared
stretch, origin at the survey origin). For every ADS-B position inside the camera track the
camera path is interpolated linearly (never across a gap longer than ``max_gap_s``) at the
ADS-B time corrected by the estimated offset.

Time offset
-----------
``offset_s`` is the ADS-B time stamp minus the camera (survey clock) time of the same
position: ``p_adsb(t) ~ p_cam(t - offset_s)``. ADS-B has no time of its own; receive times
lag the position's true time by up to ~0.6 s (transponder latency, 0.5 s broadcast period,
receiver buffering), and a camera clock may be off too. It is estimated by least squares on
the horizontal residuals (the vertical is coarse: 25 ft steps, and barometric altitude has
an unknown offset) against the camera path smoothed over ``smooth_s``: a grid over
``[-max_offset_s, max_offset_s]`` then a bounded refinement, one pass of outlier rejection
(residual > 5 robust sigmas). Its 1-sigma uncertainty is the Gauss-Newton one, ``sqrt(s^2 /
sum |v_h|^2)``, inflated by ``sqrt((1 + rho) / (1 - rho))`` for the lag-1 autocorrelation
``rho`` of the along-track residuals. An along-track position bias of the camera looks
exactly like a time offset on a straight path flown at constant speed;
``offset_bias_correlation`` reports how separable they were (a note is added when they were
not).

Altitude
--------
ADS-B altitude kinds (see :mod:`skyfix.adsb`): "geometric" is height above the WGS84
ellipsoid, like the camera's; it is compared as is. "barometric" (pressure altitude) and
"qnh" (about mean sea level) are not ellipsoidal heights: a "qnh" altitude plus a given
``geoid_undulation_m`` is; otherwise a constant vertical offset (median of camera minus
ADS-B height) is estimated, removed, reported with its uncertainty, and the result is
flagged: its vertical figures then measure the scatter, not the camera's vertical bias.

Figures (all in metres, after the time offset and any vertical offset are applied)
----------------------------------------------------------------------------------------
Let ``d_i = p_cam(t_i - offset_s) - p_adsb_i`` in the runway frame, components
``(dx, dy, dz)`` (along, left, up), over the ``n_matched`` pairs.

- ``rms_3d_m = sqrt(mean(dx^2 + dy^2 + dz^2))``; ``rms_horizontal_m = sqrt(mean(dx^2 +
  dy^2))``; ``rms_vertical_m = sqrt(mean(dz^2))``; ``rms_along_m``, ``rms_cross_m`` likewise.
- ``bias_*_m``: mean of each component, in ENU (east, north, up) and in the runway frame
  (along, cross = left, vertical); ``std_*_m`` the standard deviations.
- The paper's figures (Sensors 2023, 23, 9108, section 5.2 and Figure 14: "the root mean
  square errors between the close plots" of the two paths in each panel):
  ``vertical_profile_rms_m``: Figure 14a plots height z against the along-runway x. For
  each ADS-B point, its distance in the (x, z) plane to the nearest point of the camera
  path (the polyline of camera samples within ``close_window_s`` of its time); the RMS of
  those distances. ``horizontal_plane_rms_m``: the same in the (x, y) plane (Figure 14b).
  Closest-point distances do not count along-path (timing) differences: they are always
  <= the time-matched figures, and are what the paper reported (2.48 m and 6.48 m).
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from skyfix.errors import ConfigError, DataError, SkyfixError
from skyfix.frames import Geodetic, Runway, enu_to_runway, geodetic_to_enu

__all__ = ["compare", "ComparisonResult", "interpolate_tracks", "write_compare_json"]


@dataclass
class ComparisonResult:
    """Figures of a camera-vs-ADS-B comparison (see the module docstring for definitions).

    ``pairs`` holds one row per matched ADS-B point (times, both positions in ENU and the
    runway frame, residuals); ``adsb_path`` the selected aircraft's ADS-B points with ENU and
    runway coordinates and a ``matched`` flag. ``frame`` describes the frames used.
    """

    icao: str
    callsign: str
    alt_kind: str
    track_ids: list
    n_camera: int
    n_adsb: int
    n_adsb_overlap: int
    n_matched: int
    n_rejected: int
    offset_s: float
    offset_sigma_s: float
    offset_estimated: bool
    offset_bias_correlation: float
    vertical_offset_m: float
    vertical_offset_sigma_m: float
    vertical_offset_applied: bool
    vertical_profile_rms_m: float
    horizontal_plane_rms_m: float
    rms_3d_m: float
    rms_horizontal_m: float
    rms_vertical_m: float
    rms_along_m: float
    rms_cross_m: float
    bias_east_m: float
    bias_north_m: float
    bias_up_m: float
    bias_along_m: float
    bias_cross_m: float
    bias_vertical_m: float
    std_along_m: float
    std_cross_m: float
    std_vertical_m: float
    rms_vertical_before_offset_m: float
    frame: dict
    notes: list = field(default_factory=list)
    pairs: pd.DataFrame | None = None
    adsb_path: pd.DataFrame | None = None

    def to_dict(self) -> dict:
        d = {k: v for k, v in asdict(self).items() if k not in ("pairs", "adsb_path")}
        return _clean(d)

    def table(self) -> str:
        """A human-readable table of the figures."""
        def f(x, u="m", nd=2):
            return "-" if x is None or not np.isfinite(x) else f"{x:.{nd}f} {u}"

        rows = [
            ("aircraft", f"{self.icao} {self.callsign}".strip()),
            ("ADS-B altitude", self.alt_kind),
            ("camera tracks", ", ".join(map(str, self.track_ids))),
            ("points camera / ADS-B / overlap / matched / rejected",
             f"{self.n_camera} / {self.n_adsb} / {self.n_adsb_overlap} / {self.n_matched} "
             f"/ {self.n_rejected}"),
            ("time offset (ADS-B minus camera)",
             f"{f(self.offset_s, 's', 3)} +- {f(self.offset_sigma_s, 's', 3)}"
             + ("" if self.offset_estimated else " (given)")),
            ("vertical offset removed" if self.vertical_offset_applied else
             "vertical offset (not removed)",
             f"{f(self.vertical_offset_m)} +- {f(self.vertical_offset_sigma_m)}"),
            ("RMS vertical profile (paper, Fig. 14a)", f(self.vertical_profile_rms_m)),
            ("RMS horizontal plane (paper, Fig. 14b)", f(self.horizontal_plane_rms_m)),
            ("RMS 3D (time-matched)", f(self.rms_3d_m)),
            ("RMS horizontal / vertical", f"{f(self.rms_horizontal_m)} / "
                                          f"{f(self.rms_vertical_m)}"),
            ("RMS along / cross track", f"{f(self.rms_along_m)} / {f(self.rms_cross_m)}"),
            ("bias east / north / up", f"{f(self.bias_east_m)} / {f(self.bias_north_m)} / "
                                       f"{f(self.bias_up_m)}"),
            ("bias along / cross / vertical", f"{f(self.bias_along_m)} / "
                                              f"{f(self.bias_cross_m)} / "
                                              f"{f(self.bias_vertical_m)}"),
            ("frame", f"{self.frame.get('runway_source')} x-axis heading "
                      f"{self.frame.get('heading_deg', float('nan')):.1f} deg"),
        ]
        w = max(len(a) for a, _ in rows)
        out = [f"{a:<{w}}  {b}" for a, b in rows]
        out += [f"note: {n}" for n in self.notes]
        return "\n".join(out)


def _clean(x):
    if isinstance(x, dict):
        return {k: _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    if isinstance(x, (np.floating, float)):
        return float(x) if np.isfinite(x) else None
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, np.bool_):
        return bool(x)
    return x


# ------------------------------------------------------------------ interpolation

def interpolate_tracks(tracks: list[tuple[np.ndarray, np.ndarray]], t_query,
                       max_gap_s: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Linear interpolation of piecewise tracks at ``t_query``.

    Parameters
    ----------
    tracks : list of (t (N,), P (N, 3)) with increasing t
    t_query : (M,) times
    max_gap_s : no interpolation across samples further apart than this

    Returns
    -------
    (P (M, 3), valid (M,)) : NaN where no track covers the time
    """
    q = np.asarray(t_query, float)
    out = np.full((q.size, 3), np.nan)
    valid = np.zeros(q.size, bool)
    for t, P in tracks:
        if t.size < 2:
            continue
        k = np.searchsorted(t, q, side="right") - 1
        inside = (k >= 0) & (k < t.size - 1) & ~valid
        k = np.clip(k, 0, t.size - 2)
        gap = t[k + 1] - t[k]
        inside &= gap <= max_gap_s
        w = np.where(inside, (q - t[k]) / np.where(gap > 0, gap, 1.0), 0.0)
        p = P[k] * (1 - w)[:, None] + P[k + 1] * w[:, None]
        out[inside] = p[inside]
        valid |= inside
    return out, valid


def smooth_track(t: np.ndarray, P: np.ndarray, half_window_s: float) -> np.ndarray:
    """Local linear fit of P (N, 3) over samples within +-half_window_s of each t (N,).

    Used only to estimate the time offset: a noisy camera path interpolated between raw
    samples has a position noise that changes quickly with time, which would pull the
    least-squares offset. Where fewer than 2 samples fall in a window the raw sample stays.
    """
    if half_window_s <= 0 or t.size < 3:
        return P
    tr = t - t[0]
    c0 = np.concatenate([[0.0], np.cumsum(np.ones_like(tr))])
    c1 = np.concatenate([[0.0], np.cumsum(tr)])
    c2 = np.concatenate([[0.0], np.cumsum(tr ** 2)])
    cp = np.vstack([np.zeros((1, 3)), np.cumsum(P, axis=0)])
    ctp = np.vstack([np.zeros((1, 3)), np.cumsum(tr[:, None] * P, axis=0)])
    lo = np.searchsorted(tr, tr - half_window_s, side="left")
    hi = np.searchsorted(tr, tr + half_window_s, side="right")
    n = c0[hi] - c0[lo]
    st, stt = c1[hi] - c1[lo], c2[hi] - c2[lo]
    sp, stp = cp[hi] - cp[lo], ctp[hi] - ctp[lo]
    q = tr
    s1 = st - n * q
    s2 = stt - 2 * q * st + n * q ** 2
    s1p = stp - q[:, None] * sp
    det = n * s2 - s1 ** 2
    ok = (n >= 2) & (det > 1e-12 * np.maximum(n * s2, 1e-30))
    a = (s2[:, None] * sp - s1[:, None] * s1p) / np.where(ok, det, 1.0)[:, None]
    return np.where(ok[:, None], a, P)


def _pca_heading_deg(p_enu: np.ndarray, t: np.ndarray) -> float:
    """Heading of the principal horizontal axis, oriented along the motion."""
    h = p_enu[:, :2] - p_enu[:, :2].mean(axis=0)
    _, _, vt = np.linalg.svd(h, full_matrices=False)
    axis = vt[0]
    order = np.argsort(t)
    if np.dot(h[order[-1]] - h[order[0]], axis) < 0:
        axis = -axis
    return float(np.degrees(np.arctan2(axis[0], axis[1])) % 360.0)


def _closest_rms(pa: np.ndarray, ta: np.ndarray, tracks2d: list, window_s: float) -> float:
    """RMS over ADS-B points of the distance to the nearest point of the camera polyline
    (2D, panel plane) made of camera samples within ``window_s`` of each ADS-B time."""
    d2 = []
    for p, t in zip(pa, ta):
        best = np.inf
        for tc, Q in tracks2d:
            lo, hi = np.searchsorted(tc, [t - window_s, t + window_s])
            seg = Q[max(lo - 1, 0):hi + 1]
            if len(seg) == 0:
                continue
            if len(seg) == 1:
                best = min(best, float(np.sum((seg[0] - p) ** 2)))
                continue
            a, b = seg[:-1], seg[1:]
            ab = b - a
            L2 = np.einsum("ij,ij->i", ab, ab)
            s = np.clip(np.einsum("ij,ij->i", p - a, ab) / np.where(L2 > 0, L2, 1.0), 0, 1)
            c = a + s[:, None] * ab
            best = min(best, float(np.min(np.sum((c - p) ** 2, axis=1))))
        if np.isfinite(best):
            d2.append(best)
    return float(np.sqrt(np.mean(d2))) if d2 else math.nan


# ------------------------------------------------------------------ main entry

def compare(trajectory_df: pd.DataFrame, adsb_df: pd.DataFrame, survey=None, *,
            origin: Geodetic | None = None, runway: Runway | None = None,
            sites_enu: dict | None = None, icao: str | None = None, track_ids=None,
            offset_s: float | None = None, max_offset_s: float = 2.0,
            vertical_offset: str | float = "auto", geoid_undulation_m: float | None = None,
            max_gap_s: float = 1.0, close_window_s: float = 3.0,
            smooth_s: float = 0.5, max_track_distance_m: float = 500.0,
            trajectory_file: str | Path | None = None,
            adsb_file: str | Path | None = None) -> ComparisonResult:
    """Compare a camera trajectory with an ADS-B path (see the module docstring).

    Parameters
    ----------
    trajectory_df : trajectory table (:mod:`skyfix.trajectory`; lat_deg, lon_deg, alt_m,
        t_unix_s, track_id are used)
    adsb_df : normalized ADS-B table (:func:`skyfix.adsb.read_adsb`)
    survey : a :class:`skyfix.survey.Survey` or survey.toml path (origin, runway, sites)
    origin, runway : used when no survey is given (origin default: the camera path's mean
        position at its lowest height); sites_enu: {name: (3,) ENU} to draw
    icao : ADS-B aircraft to use (default: the one closest to the camera path)
    track_ids : camera tracks to use (default: all)
    offset_s : fixed time offset (ADS-B minus camera), s; None estimates it within
        ``+-max_offset_s``
    vertical_offset : "auto" (estimate and remove for non-geometric ADS-B altitudes),
        "none", or a number of metres added to the ADS-B heights
    geoid_undulation_m : geoid height N at the site: QNH altitudes + N = ellipsoidal height
    max_gap_s : camera samples further apart are not interpolated across
    close_window_s : time window of the camera path searched for the paper's close points
    smooth_s : window of the local linear smoothing of the camera path used (only) for
        the offset estimate, s
    max_track_distance_m : camera tracks whose median horizontal distance from the
        aircraft exceeds this are other flights and left out (noted)
    trajectory_file, adsb_file : where the tables came from, named in errors
    """
    if offset_s is not None and not math.isfinite(offset_s):
        raise ConfigError(None, "offset_s", "a finite time offset in seconds", offset_s)
    if not (math.isfinite(max_offset_s) and max_offset_s > 0):
        raise ConfigError(None, "max_offset_s", "a positive number of seconds", max_offset_s)
    if geoid_undulation_m is not None and not (math.isfinite(geoid_undulation_m)
                                               and abs(geoid_undulation_m) <= 120):
        raise ConfigError(None, "geoid_undulation_m", "a geoid height N in [-120, 120] m",
                          geoid_undulation_m)
    need = ["t_unix_s", "lat_deg", "lon_deg", "alt_m"]
    for name, df, f in (("trajectory", trajectory_df, trajectory_file),
                        ("ADS-B", adsb_df, adsb_file)):
        miss = [c for c in need if c not in df.columns]
        if miss:
            raise DataError(f, f"{name} table is missing columns {miss}")
    cam = trajectory_df.copy()
    if "track_id" not in cam.columns:
        cam["track_id"] = 0
    if track_ids is not None:
        have = sorted(int(x) for x in np.unique(cam["track_id"].to_numpy()))
        missing = [int(x) for x in track_ids if int(x) not in have]
        if missing:
            raise DataError(trajectory_file, f"no track_id {missing[0]} in the camera "
                                             f"trajectory (expected one of {have[:20]})")
        cam = cam[cam["track_id"].isin(list(track_ids))]
    cam = cam[np.isfinite(cam[need].to_numpy(float)).all(axis=1)]
    if len(cam) < 2:
        raise DataError(trajectory_file, "the camera trajectory has fewer than 2 usable "
                                         "points (expected at least 2 located epochs)")
    ads = adsb_df[np.isfinite(adsb_df[need].to_numpy(float)).all(axis=1)].copy()
    if "icao" not in ads.columns:
        ads["icao"] = "unknown"
    if "alt_kind" not in ads.columns:
        ads["alt_kind"] = "geometric"
    if ads.empty:
        raise DataError(adsb_file, "the ADS-B table has no positions with an altitude "
                                   "(expected rows with t_unix_s, lat_deg, lon_deg, alt_m)")

    # frames
    notes: list[str] = []
    if isinstance(survey, (str, Path)):
        from skyfix.survey import load_survey

        survey = load_survey(survey)
    if survey is not None:
        origin = survey.origin
        runway = survey.runway if runway is None else runway
        sites_enu = {s.name: np.asarray(s.position_enu, float) for s in survey.sites}
    if origin is None:
        origin = Geodetic(float(cam["lat_deg"].mean()), float(cam["lon_deg"].mean()),
                          float(cam["alt_m"].min()))
        notes.append("no survey: ENU origin at the camera path's mean position")
    pc_all = geodetic_to_enu(cam["lat_deg"], cam["lon_deg"], cam["alt_m"], origin)
    pa_all = geodetic_to_enu(ads["lat_deg"], ads["lon_deg"], ads["alt_m"], origin)
    tc_all = cam["t_unix_s"].to_numpy(float)
    ta_all = ads["t_unix_s"].to_numpy(float)
    tracks = []
    tid_all = cam["track_id"].to_numpy()
    for tid in np.unique(tid_all):
        m = tid_all == tid
        o = np.argsort(tc_all[m], kind="stable")
        t, P = tc_all[m][o], pc_all[m][o]
        keep = np.concatenate([[True], np.diff(t) > 0])
        tracks.append((int(tid), t[keep], P[keep]))
    tr = [(t, P) for _, t, P in tracks]

    # aircraft: the one whose path is closest to the camera's
    icaos = ads["icao"].to_numpy()
    if icao is not None:
        chosen = str(icao).lower()
        if chosen not in set(icaos):
            raise DataError(adsb_file, f"aircraft {icao!r} is not in the ADS-B table "
                                  f"(have {sorted(set(icaos))[:10]})")
    else:
        best, chosen = np.inf, None
        for a in np.unique(icaos):
            m = icaos == a
            for t, P in tr:  # each camera track on its own: several flights may overlap
                Pi, ok = interpolate_tracks([(t, P)], ta_all[m], max_gap_s)
                if np.count_nonzero(ok) < 3:
                    continue
                dist = np.median(np.linalg.norm((Pi[ok] - pa_all[m][ok])[:, :2], axis=1))
                if dist < best:
                    best, chosen = dist, a
        if chosen is None:
            raise SkyfixError("no ADS-B aircraft overlaps the camera trajectory in time "
                              f"(camera {tc_all.min():.1f}..{tc_all.max():.1f} s, ADS-B "
                              f"{ta_all.min():.1f}..{ta_all.max():.1f} s): check the clocks, the "
                              "selection, and for Beast / AVR counters give the UTC of counter "
                              "zero (skyfix adsb FILE --t0 ...)")
    m = icaos == chosen
    ta, pa = ta_all[m], pa_all[m].copy()
    o = np.argsort(ta, kind="stable")
    ta, pa = ta[o], pa[o]
    sub = ads[m].iloc[o]
    # camera tracks of this aircraft only (another flight seen at the same time is not it)
    keep_tracks = []
    for tid, t, P in tracks:
        Pi, ok = interpolate_tracks([(t, P)], ta, max_gap_s)
        if np.count_nonzero(ok) == 0:
            continue
        dist = np.median(np.linalg.norm((Pi[ok] - pa[ok])[:, :2], axis=1))
        if dist <= max_track_distance_m:
            keep_tracks.append((tid, t, P))
        else:
            notes.append(f"camera track {tid} left out: median {dist:.0f} m from {chosen}")
    if not keep_tracks:
        raise SkyfixError(f"no camera track comes within {max_track_distance_m:.0f} m of "
                          f"aircraft {chosen}")
    tracks = keep_tracks
    tr = [(t, P) for _, t, P in tracks]
    kinds = sorted(set(sub["alt_kind"]))
    alt_kind = kinds[0] if len(kinds) == 1 else ",".join(kinds)
    callsign = str(sub["callsign"].iloc[0]) if "callsign" in sub.columns else ""
    if len(kinds) > 1:
        notes.append(f"ADS-B altitudes of mixed kinds {kinds}: prefer one kind "
                     "(read_adsb alt_source=...)")
    if geoid_undulation_m is not None and alt_kind == "qnh":
        pa[:, 2] += float(geoid_undulation_m)
        alt_kind = "qnh+geoid"

    # time offset
    grid_ok = np.ones(ta.size, bool)
    span = max_offset_s if offset_s is None else 0.0
    for dt in (-span, 0.0, span):
        grid_ok &= interpolate_tracks(tr, ta - dt, max_gap_s)[1]
    n_overlap = int(np.count_nonzero(interpolate_tracks(tr, ta, max_gap_s)[1]))
    if np.count_nonzero(grid_ok) < 3:
        grid_ok = interpolate_tracks(tr, ta - (offset_s or 0.0), max_gap_s)[1]
        span = 0.0 if offset_s is not None else span
    if np.count_nonzero(grid_ok) < 3:
        raise SkyfixError(f"only {np.count_nonzero(grid_ok)} ADS-B points of {chosen} fall "
                          "inside the camera track: nothing to compare")

    tr_s = [(t, smooth_track(t, P, smooth_s / 2)) for t, P in tr]

    def resid(dt, sel, tracks=tr_s):
        P, ok = interpolate_tracks(tracks, ta[sel] - dt, max_gap_s)
        return P - pa[sel], ok

    sel = grid_ok.copy()
    offset_estimated = offset_s is None
    corr = math.nan
    sigma_dt = math.nan
    if offset_estimated:
        from scipy.optimize import minimize_scalar

        def cost(dt, s):
            r, ok = resid(dt, s)
            return float(np.nanmean(np.sum(r[:, :2] ** 2, axis=1)))

        for _pass in range(2):
            grid = np.arange(-max_offset_s, max_offset_s + 1e-9, 0.02)
            c = np.array([cost(g, sel) for g in grid])
            g0 = grid[int(np.nanargmin(c))]
            res = minimize_scalar(lambda x: cost(x, sel), method="bounded",
                                  bounds=(max(g0 - 0.03, -max_offset_s),
                                          min(g0 + 0.03, max_offset_s)),
                                  options={"xatol": 1e-5})
            dt_hat = float(res.x)
            r, _ = resid(dt_hat, sel)
            rn = np.linalg.norm(r[:, :2], axis=1)
            med = np.median(rn)
            mad = 1.4826 * np.median(np.abs(rn - med))
            bad = rn > med + 5 * max(mad, 0.5)
            if _pass == 0 and np.any(bad):
                idx = np.flatnonzero(sel)
                sel[idx[bad]] = False
            else:
                break
        offset = dt_hat
        if abs(offset) > max_offset_s - 0.02:
            notes.append(f"time offset {offset:.2f} s is at the search limit +-{max_offset_s} "
                         "s: clocks may be further apart (raise max_offset_s)")
        # uncertainty: Gauss-Newton with velocity from the camera path, AR(1) inflation
        h = 0.25
        Pp, _ = interpolate_tracks(tr_s, ta[sel] - offset + h, max_gap_s * 2)
        Pm, _ = interpolate_tracks(tr_s, ta[sel] - offset - h, max_gap_s * 2)
        v = (Pp - Pm)[:, :2] / (2 * h)
        r, _ = resid(offset, sel)
        r = r[:, :2]
        okv = np.isfinite(v).all(axis=1) & np.isfinite(r).all(axis=1)
        v, r = v[okv], r[okv]
        n = len(r)
        if n >= 3:
            s2 = float(np.sum(r ** 2) / max(2 * n - 1, 1))
            vv = float(np.sum(v ** 2))
            sigma_dt = math.sqrt(s2 / vv) if vv > 0 else math.inf
            u = v / np.maximum(np.linalg.norm(v, axis=1, keepdims=True), 1e-9)
            ra = np.einsum("ij,ij->i", r, u)
            if n > 3 and np.std(ra) > 0:
                rho = float(np.corrcoef(ra[:-1], ra[1:])[0, 1])
                rho = min(max(rho, 0.0), 0.95)
                sigma_dt *= math.sqrt((1 + rho) / (1 - rho))
            # separability of offset and a constant along-track bias
            J = np.column_stack([-np.einsum("ij,ij->i", v, u), -np.ones(n)])
            C = np.linalg.pinv(J.T @ J)
            corr = float(C[0, 1] / math.sqrt(C[0, 0] * C[1, 1])) if C[0, 0] > 0 else math.nan
            if np.isfinite(corr) and abs(corr) > 0.95:
                notes.append(f"the time offset and an along-track camera bias are nearly "
                             f"indistinguishable on this path (correlation {corr:.2f}): the "
                             "offset assumes the camera has no along-track bias")
    else:
        offset = float(offset_s)
    # matched pairs at the final offset (all points inside the camera track), without
    # outliers: horizontal or vertical residual beyond 5 robust sigmas (ADS-B glitches)
    okm = interpolate_tracks(tr, ta - offset, max_gap_s)[1]
    pc_all_m, _ = interpolate_tracks(tr, ta - offset, max_gap_s)
    rr = pc_all_m - pa
    bad = np.zeros(ta.size, bool)
    for comp in (np.linalg.norm(rr[:, :2], axis=1), rr[:, 2]):
        c = comp[okm]
        med = np.median(c)
        mad = 1.4826 * np.median(np.abs(c - med))
        bad[okm] |= np.abs(c - med) > 5 * max(mad, 1.0)
    n_rejected = int(np.count_nonzero(bad & okm))
    if n_rejected:
        notes.append(f"{n_rejected} ADS-B points rejected as outliers (residual beyond 5 "
                     "robust sigmas)")
    okm &= ~bad
    pc_m = pc_all_m[okm]
    pa_m = pa[okm].copy()
    dz_raw = pc_m[:, 2] - pa_m[:, 2]
    rms_v_before = float(np.sqrt(np.mean(dz_raw ** 2)))
    vo, vo_sigma, vo_applied = math.nan, math.nan, False
    if isinstance(vertical_offset, (int, float)) and not isinstance(vertical_offset, bool):
        vo, vo_sigma, vo_applied = float(vertical_offset), 0.0, True
    elif vertical_offset == "auto":
        vo = float(np.median(dz_raw))
        vo_sigma = float(1.2533 * np.std(dz_raw) / math.sqrt(max(len(dz_raw), 1)))
        if alt_kind not in ("geometric", "qnh+geoid"):
            vo_applied = True
            notes.append(f"ADS-B altitudes are {alt_kind}, not ellipsoidal heights: a vertical "
                         f"offset of {vo:.1f} +- {vo_sigma:.1f} m (camera minus ADS-B) was "
                         "estimated and removed; vertical figures show scatter, not the "
                         "camera's vertical bias (give geometric altitudes for that)")
    elif vertical_offset != "none":
        raise SkyfixError(f"vertical_offset must be 'auto', 'none' or metres, got "
                          f"{vertical_offset!r}")
    if vo_applied:
        pa[:, 2] += vo
        pa_m[:, 2] += vo

    # runway frame
    if runway is None:
        heading = _pca_heading_deg(pa_m if len(pa_m) >= 2 else pa, ta[okm])
        runway = Runway((0.0, 0.0, 0.0), heading, "motion")
        rsrc = "motion (no runway in the survey)"
    else:
        rsrc = f"runway {runway.name}".strip()
    rc_m, ra_m = enu_to_runway(pc_m, runway), enu_to_runway(pa_m, runway)
    d = rc_m - ra_m
    de = pc_m - pa_m

    def rms(x):
        return float(np.sqrt(np.mean(x ** 2))) if len(x) else math.nan

    # paper's closest-point figures, panel planes of the runway frame
    tr_rw = [(t, enu_to_runway(P, runway)) for t, P in tr]
    ta_m = ta[okm] - offset
    vp = _closest_rms(ra_m[:, [0, 2]], ta_m, [(t, Q[:, [0, 2]]) for t, Q in tr_rw],
                      close_window_s)
    hp = _closest_rms(ra_m[:, [0, 1]], ta_m, [(t, Q[:, [0, 1]]) for t, Q in tr_rw],
                      close_window_s)

    pairs = pd.DataFrame({
        "t_adsb_unix_s": ta[okm], "t_cam_unix_s": ta_m,
        "east_adsb_m": pa_m[:, 0], "north_adsb_m": pa_m[:, 1], "up_adsb_m": pa_m[:, 2],
        "east_cam_m": pc_m[:, 0], "north_cam_m": pc_m[:, 1], "up_cam_m": pc_m[:, 2],
        "x_rwy_adsb_m": ra_m[:, 0], "y_rwy_adsb_m": ra_m[:, 1], "z_rwy_adsb_m": ra_m[:, 2],
        "x_rwy_cam_m": rc_m[:, 0], "y_rwy_cam_m": rc_m[:, 1], "z_rwy_cam_m": rc_m[:, 2],
        "dx_m": d[:, 0], "dy_m": d[:, 1], "dz_m": d[:, 2]})
    rw_all = enu_to_runway(pa, runway)
    adsb_path = pd.DataFrame({"t_unix_s": ta, "east_m": pa[:, 0], "north_m": pa[:, 1],
                              "up_m": pa[:, 2], "x_rwy_m": rw_all[:, 0],
                              "y_rwy_m": rw_all[:, 1], "z_rwy_m": rw_all[:, 2],
                              "matched": okm})
    frame = {"origin": {"lat_deg": origin.lat_deg, "lon_deg": origin.lon_deg,
                        "alt_m": origin.alt_m},
             "runway_origin_enu_m": list(map(float, runway.origin_enu)),
             "heading_deg": float(runway.heading_deg), "runway_source": rsrc,
             "sites_enu_m": {k: list(map(float, v)) for k, v in (sites_enu or {}).items()}}
    return ComparisonResult(
        icao=str(chosen), callsign=callsign, alt_kind=alt_kind,
        track_ids=[tid for tid, _, _ in tracks], n_camera=int(len(cam)), n_adsb=int(ta.size),
        n_adsb_overlap=n_overlap, n_matched=int(len(d)), n_rejected=n_rejected,
        offset_s=offset, offset_sigma_s=sigma_dt, offset_estimated=offset_estimated,
        offset_bias_correlation=corr, vertical_offset_m=vo, vertical_offset_sigma_m=vo_sigma,
        vertical_offset_applied=vo_applied, vertical_profile_rms_m=vp,
        horizontal_plane_rms_m=hp, rms_3d_m=rms(np.linalg.norm(d, axis=1)),
        rms_horizontal_m=rms(np.linalg.norm(d[:, :2], axis=1)), rms_vertical_m=rms(d[:, 2]),
        rms_along_m=rms(d[:, 0]), rms_cross_m=rms(d[:, 1]),
        bias_east_m=float(np.mean(de[:, 0])), bias_north_m=float(np.mean(de[:, 1])),
        bias_up_m=float(np.mean(de[:, 2])), bias_along_m=float(np.mean(d[:, 0])),
        bias_cross_m=float(np.mean(d[:, 1])), bias_vertical_m=float(np.mean(d[:, 2])),
        std_along_m=float(np.std(d[:, 0])), std_cross_m=float(np.std(d[:, 1])),
        std_vertical_m=float(np.std(d[:, 2])), rms_vertical_before_offset_m=rms_v_before,
        frame=frame, notes=notes, pairs=pairs, adsb_path=adsb_path)


def write_compare_json(result: ComparisonResult, out_dir: str | Path, *,
                       inputs: dict | None = None, adsb_read: dict | None = None) -> Path:
    """Write ``compare.json`` (figures), ``compare_pairs.csv`` and ``compare_adsb.csv``
    (the ADS-B path in ENU / runway frame, for the report) into ``out_dir``.

    ``inputs``: file names to record; ``adsb_read``: the ADS-B ReadReport's ``to_dict()``.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    d = result.to_dict()
    if inputs:
        d["inputs"] = {k: str(v) for k, v in inputs.items()}
    if adsb_read:
        d["adsb_read"] = _clean(adsb_read)
    if result.pairs is not None:
        result.pairs.to_csv(out_dir / "compare_pairs.csv", index=False, float_format="%.4f")
    if result.adsb_path is not None:
        result.adsb_path.to_csv(out_dir / "compare_adsb.csv", index=False,
                                float_format="%.4f")
    path = out_dir / "compare.json"
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(d, indent=2))
    tmp.replace(path)
    return path
