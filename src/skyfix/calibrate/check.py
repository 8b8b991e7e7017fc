"""How well each site's calibration explains located aircraft; flags a bumped camera.

For every aircraft detection of a site (``OUT/identify/<site>.parquet``, class ``aircraft``)
the located trajectory (``OUT/trajectory.csv``, survey reference clock) is interpolated at the
detection's reference time (the site stamp minus the site's clock offset from
``OUT/fuse/clock_offsets.csv``, zero when absent) and projected through the site's camera.
The detection is paired with the nearest trajectory within ``gate_px``. Per site:

* ``rms_deg``: RMS angle between the observed ray and the direction to the located point;
* ``bias_az_deg`` (times cos elevation, i.e. on the sky) and ``bias_el_deg``: mean residuals,
  with their standard errors over independent seconds;
* the orientation correction that would remove them (a fit of heading and tilt to the
  located points, :func:`skyfix.calibrate.orientation.fit_orientation`).

A camera is flagged when a bias exceeds ``bias_threshold_deg`` at more than 3 standard
errors (what a bump does: a heading change is an azimuth bias, a tilt an elevation bias that
varies around the sky), or when its RMS exceeds ``rms_threshold_deg`` (a gross check: the RMS
includes the reference's own error, which grows with range over baseline). With three or more sites, each site's
detections are compared with the aircraft located from the OTHER sites only (their rays
interpolated to its detection times and triangulated), so a bumped camera cannot pull the
reference toward itself and stands out. With two sites the reference is the joint
trajectory, which a bumped camera drags along: both sites then show inflated residuals (the
flag names the larger).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from skyfix.calibrate._io import read_numeric_csv, read_table
from skyfix.calibrate.orientation import ObservationSet, fit_orientation
from skyfix.errors import DataError, SkyfixError

__all__ = ["SiteCheck", "CheckDetail", "check_run", "check_run_detail", "pair_detections"]


@dataclass
class SiteCheck:
    """Per-site result of :func:`check_run`."""

    site: str
    n: int
    rms_deg: float
    median_deg: float
    bias_az_deg: float
    bias_el_deg: float
    se_az_deg: float
    se_el_deg: float
    flagged: bool
    reason: str
    correction: dict | None
    reference: str = ""   # "others": located from the other sites; "all sites": joint

    def to_dict(self) -> dict:
        return dict(self.__dict__)


def _clock_offsets(out: Path) -> dict[str, float]:
    p = out / "fuse" / "clock_offsets.csv"
    if not p.is_file():
        return {}
    t = read_numeric_csv(p, ("offset_s",), text=("site",))
    if "site" not in t:
        raise DataError(p, "missing column 'site'", line=1)
    return {str(s): float(o) for s, o in zip(t["site"], t["offset_s"])}


def _site_detections(out: Path, site: str) -> dict[str, np.ndarray] | None:
    p = out / "identify" / f"{site}.parquet"
    if not p.is_file():
        return None
    import pyarrow.parquet as pq

    t = read_table(p, ("t_unix_s", "u_px", "v_px"), ("track_id",))
    names = pq.read_schema(p).names
    if "class" in names:
        cls = pq.read_table(p, columns=["class"]).column("class").to_numpy(zero_copy_only=False)
        keep = cls == "aircraft"
        if "track_id" in t:
            keep &= t["track_id"] >= 0
        t = {k: v[keep] for k, v in t.items()}
    return t


def _camera_of(site, out: Path):
    if site.camera is not None:
        return site.camera
    p = out / "detect" / site.name / "lens_circle.json"
    if p.is_file():
        from skyfix.detect.lens_circle import read_lens_circle_json

        c = read_lens_circle_json(p)
        return site.camera_with_center((c.cx_px, c.cy_px))
    raise SkyfixError(f"site {site.name}: camera.toml has no center_px and {p} is missing")


def pair_detections(det: dict, cam, pos_enu: np.ndarray, tracks: list, offset_s: float, *,
                    gate_px: float = 40.0, max_gap_s: float = 2.0) -> dict:
    """Pair one site's detections with located tracks (the nearest in the image).

    Parameters
    ----------
    det : ``t_unix_s`` (site stamps, s), ``u_px``, ``v_px`` arrays of the detections
    cam : the site's :class:`skyfix.camera.Camera`; ``pos_enu`` its ENU position (m)
    tracks : ``(track_id, t_s, p_enu)`` per located track: reference-clock times (s) and
        (n, 3) ENU points (m), sorted by time
    offset_s : the site's clock offset (stamp = reference time + offset)
    gate_px : largest distance (px) between a detection and its track's projection
    max_gap_s : a track is not interpolated across a gap longer than this (s)

    Returns
    -------
    dict with the paired detections' ``t`` (reference clock, s), ``u``, ``v`` (px), ``k``
    (index into ``tracks``), ``p`` (the track's ENU point there, m), ``ray`` (ENU unit rays),
    ``cam`` and ``pos`` (see :class:`CheckDetail`).
    """
    t_ref = det["t_unix_s"] - offset_s
    u, v = det["u_px"], det["v_px"]
    best_d = np.full(u.size, np.inf)
    best_p = np.full((u.size, 3), np.nan)
    best_k = np.full(u.size, -1)
    for ti, (_, tt, pp) in enumerate(tracks):
        if tt.size < 2:
            continue
        j = np.clip(np.searchsorted(tt, t_ref), 1, tt.size - 1)
        inside = (t_ref >= tt[0]) & (t_ref <= tt[-1]) & ((tt[j] - tt[j - 1]) <= max_gap_s)
        if not inside.any():
            continue
        p = np.stack([np.interp(t_ref, tt, pp[:, k]) for k in range(3)], -1)
        pu, pv = cam.enu_to_pixel(p - pos_enu)
        dist = np.where(inside, np.hypot(pu - u, pv - v), np.inf)
        better = dist < best_d
        best_d[better] = dist[better]
        best_p[better] = p[better]
        best_k[better] = ti
    m = best_d <= gate_px
    return dict(t=t_ref[m], u=u[m], v=v[m], p=best_p[m], k=best_k[m], cam=cam,
                ray=cam.pixel_to_ray_enu(u[m], v[m]), pos=pos_enu)


@dataclass
class CheckDetail:
    """Result of :func:`check_run_detail`: the per-site checks and what they were made of.

    ``matched[site]``: the site's aircraft detections paired with a located track, as
    ``t`` (reference-clock s), ``u``, ``v`` (px), ``k`` (track index), ``cam`` (the camera
    used), ``ray`` (ENU rays), ``pos`` (site ENU, m), ``p`` (the joint trajectory there, ENU
    m) and, with three or more sites, ``p_loo`` (the point located from the other sites,
    NaN where they do not see it). ``offsets``: the clock offsets used (s). ``loo``: whether
    the leave-one-site-out references were used.
    """

    results: list
    matched: dict
    offsets: dict
    loo: bool


def check_run(out: str | Path, survey, *, gate_px: float = 40.0, max_gap_s: float = 2.0,
              rms_threshold_deg: float = 1.0, bias_threshold_deg: float = 0.15,
              min_points: int = 20) -> list[SiteCheck]:
    """Check every site of ``survey`` (a :class:`skyfix.survey.Survey`) against run ``out``."""
    return check_run_detail(out, survey, gate_px=gate_px, max_gap_s=max_gap_s,
                            rms_threshold_deg=rms_threshold_deg,
                            bias_threshold_deg=bias_threshold_deg,
                            min_points=min_points).results


def check_run_detail(out: str | Path, survey, *, gate_px: float = 40.0, max_gap_s: float = 2.0,
                     rms_threshold_deg: float = 1.0, bias_threshold_deg: float = 0.15,
                     min_points: int = 20, cameras: dict | None = None,
                     offsets: dict | None = None, tracks: list | None = None) -> CheckDetail:
    """:func:`check_run` with the paired detections and references (:class:`CheckDetail`).

    ``cameras``: optional ``{site: Camera}`` used instead of the survey's (a refined one);
    ``offsets``: optional ``{site: offset_s}`` replacing those of fuse/clock_offsets.csv;
    ``tracks``: optional located tracks replacing OUT/trajectory.csv, as ``(track_id, t_s,
    p_enu)`` (:func:`pair_detections`).
    """
    out = Path(out)
    cameras = cameras or {}
    offsets = {**_clock_offsets(out), **(offsets or {})}
    if tracks is None:
        traj_path = out / "trajectory.csv"
        if not traj_path.is_file():
            raise SkyfixError(f"{traj_path} not found: run 'skyfix locate' first")
        from skyfix.trajectory import read_trajectory_csv

        traj = read_trajectory_csv(traj_path)
        tracks = []
        for tid, g in traj.groupby("track_id"):
            g = g.sort_values("t_unix_s")
            tracks.append((int(tid), g["t_unix_s"].to_numpy(float),
                           g[["east_m", "north_m", "up_m"]].to_numpy(float)))
    # 1. pair every site's aircraft detections with the located trajectories
    matched = {}
    for site in survey.sites:
        det = _site_detections(out, site.name)
        if det is None or not det["t_unix_s"].size or not tracks:
            continue
        cam = cameras.get(site.name) or _camera_of(site, out)
        matched[site.name] = pair_detections(det, cam, site.position_enu, tracks,
                                             offsets.get(site.name, 0.0), gate_px=gate_px,
                                             max_gap_s=max_gap_s)
    # 2. with three or more sites, locate each site's detections from the OTHER sites only
    # (leave one site out), so a bumped camera cannot pull the reference toward itself
    loo = len([s for s in matched.values() if s["t"].size >= min_points]) >= 3

    def loo_points(name: str, exclude=()) -> np.ndarray:
        from skyfix.triangulate import triangulate

        S = matched[name]
        others = [o for n2, o in matched.items() if n2 != name and n2 not in exclude]
        n = S["t"].size
        rays = np.zeros((n, len(others), 3))
        rays[..., 2] = 1.0
        valid = np.zeros((n, len(others)), bool)
        for j, O in enumerate(others):
            for k in np.unique(S["k"]):
                sel_s = np.flatnonzero(S["k"] == k)
                sel_o = np.flatnonzero(O["k"] == k)
                if sel_o.size < 2:
                    continue
                order = sel_o[np.argsort(O["t"][sel_o])]
                to = O["t"][order]
                ts = S["t"][sel_s]
                i = np.clip(np.searchsorted(to, ts), 1, to.size - 1)
                ok = (ts >= to[0]) & (ts <= to[-1]) & ((to[i] - to[i - 1]) <= 0.5)
                r = np.stack([np.interp(ts, to, O["ray"][order, c]) for c in range(3)], -1)
                rays[sel_s, j] = r / np.linalg.norm(r, axis=-1, keepdims=True)
                valid[sel_s, j] = ok
        if len(others) < 2:
            return np.full((n, 3), np.nan)
        origins = np.broadcast_to(np.stack([o["pos"] for o in others])[None], rays.shape)
        with np.errstate(invalid="ignore"):  # invalid pairs carry NaN rays; flagged below
            tri = triangulate(origins, rays, 1e-3, valid)
        good = np.isfinite(tri.point_enu).all(-1) & (tri.flags == 0)
        return np.where(good[:, None], tri.point_enu, np.nan)

    if loo:
        for name in matched:
            matched[name]["p_loo"] = loo_points(name)
    def evaluate(site, ref, mode):
        S = matched[site.name]
        m = np.isfinite(ref).all(-1)
        n = int(m.sum())
        if n < min_points:
            return SiteCheck(site.name, n, math.nan, math.nan, math.nan, math.nan,
                             math.nan, math.nan, False,
                             f"only {n} detections match located aircraft "
                             f"(need {min_points})", None, mode)
        cam = S["cam"]
        u, v = S["u"][m], S["v"][m]
        d_true = ref[m] - site.position_enu
        d_true /= np.linalg.norm(d_true, axis=-1, keepdims=True)
        d_obs = S["ray"][m]
        ang = np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", d_obs, d_true), -1, 1)))
        az_o, el_o = np.arctan2(d_obs[:, 0], d_obs[:, 1]), np.arcsin(np.clip(d_obs[:, 2], -1, 1))
        az_t, el_t = np.arctan2(d_true[:, 0], d_true[:, 1]), np.arcsin(np.clip(d_true[:, 2], -1, 1))
        daz = np.degrees(np.angle(np.exp(1j * (az_o - az_t)))) * np.cos(el_t)
        dele = np.degrees(el_o - el_t)
        # standard errors over independent seconds (detections within a second correlate)
        sec = np.floor(S["t"][m]).astype(np.int64)
        _, inv = np.unique(sec, return_inverse=True)
        k = inv.max() + 1
        az_s = np.bincount(inv, daz, k) / np.bincount(inv, None, k)
        el_s = np.bincount(inv, dele, k) / np.bincount(inv, None, k)
        se_az = float(az_s.std(ddof=1) / math.sqrt(k)) if k > 1 else math.inf
        se_el = float(el_s.std(ddof=1) / math.sqrt(k)) if k > 1 else math.inf
        b_az, b_el = float(daz.mean()), float(dele.mean())
        rms = float(np.sqrt(np.mean(ang ** 2)))
        reasons = []
        if rms > rms_threshold_deg:
            reasons.append(f"RMS {rms:.3f} deg > {rms_threshold_deg} deg")
        for what, b, se in (("azimuth", b_az, se_az), ("elevation", b_el, se_el)):
            if abs(b) > bias_threshold_deg and abs(b) > 3 * se:
                reasons.append(f"{what} bias {b:+.3f} deg (+-{se:.3f})")
        correction = None
        try:
            obs = ObservationSet("located", u, v, lambda off, d=d_true: d, 0.0, 1.0)
            fit = fit_orientation(cam, [obs])
            correction = {"heading_deg": fit.params["heading_deg"],
                          "tilt_deg": fit.params["tilt_deg"],
                          "tilt_azimuth_deg": fit.params["tilt_azimuth_deg"],
                          "sigmas": fit.sigmas, "rms_deg_after": fit.rms_deg,
                          "delta_heading_deg": float(
                              (fit.params["heading_deg"] - cam.heading_deg + 180) % 360 - 180)}
        except SkyfixError:
            pass
        return SiteCheck(site.name, n, rms, float(np.median(ang)), b_az, b_el, se_az,
                         se_el, bool(reasons), "; ".join(reasons) or "ok", correction, mode)

    by_name = {}
    for site in survey.sites:
        if site.name not in matched:
            by_name[site.name] = SiteCheck(site.name, 0, math.nan, math.nan, math.nan, math.nan,
                                           math.nan, math.nan, False, "no aircraft detections",
                                           None, "")
        else:
            S = matched[site.name]
            by_name[site.name] = evaluate(site, S["p_loo"] if loo else S["p"],
                                          "others" if loo else "all sites")
    if loo:
        # a bumped camera also spoils the reference of every other site: flag the one with
        # the most significant bias, then judge the rest against references without it
        # (when two other sites remain)
        sites = {s.name: s for s in survey.sites}
        suspects: list[str] = []
        def z(r):  # significance of the larger bias: the suspect's reference comes from
            # good sites and is consistent (small SE); the others' are spoilt and scatter
            return -max(abs(r.bias_az_deg) / max(r.se_az_deg, 1e-9),
                        abs(r.bias_el_deg) / max(r.se_el_deg, 1e-9))

        pending = sorted((r for r in by_name.values() if r.flagged), key=z)
        while pending:
            worst = pending.pop(0)
            suspects.append(worst.site)
            rest = []
            for r in pending:
                n_ref = len([n for n in matched if n != r.site and n not in suspects])
                if n_ref >= 2:
                    r2 = evaluate(sites[r.site], loo_points(r.site, suspects),
                                  f"others without {', '.join(suspects)}")
                    by_name[r.site] = r2
                    if r2.flagged:
                        rest.append(r2)
                else:
                    r.flagged = False
                    r.reason = (f"not judged: its reference needs {', '.join(suspects)} "
                                f"(suspect); residuals were {r.reason}")
            pending = sorted(rest, key=z)
        if suspects:  # final figures of every other site without the suspects
            for name in matched:
                r = by_name[name]
                if name in suspects or "not judged" in r.reason or "without" in r.reference:
                    continue
                if len([n for n in matched if n != name and n not in suspects]) >= 2:
                    by_name[name] = evaluate(sites[name], loo_points(name, suspects),
                                             f"others without {', '.join(suspects)}")
                else:
                    r.reason = (f"not judged: its reference needs {', '.join(suspects)} "
                                f"(suspect); residuals were {r.reason}")
    results = [by_name[s.name] for s in survey.sites]
    if len([r for r in results if r.n]) == 2 and sum(r.flagged for r in results) == 2:
        # two sites share one inconsistency: name the one that explains more of it
        worst = max(results, key=lambda r: r.rms_deg if r.n else -1)
        for r in results:
            if r is not worst and r.flagged:
                r.reason += " (two sites: probably caused by " + worst.site + ")"
    return CheckDetail(results, matched, offsets, loo)
