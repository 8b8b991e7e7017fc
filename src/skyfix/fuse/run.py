"""``fuse_run``: the fuse stage of a run folder (reads OUT/identify, writes the trajectory).

Writes ``OUT/trajectory.csv`` / ``.geojson`` / ``.kml`` (skyfix.trajectory), and under
``OUT/fuse/``: ``clock_offsets.csv`` (site, offset_s, sigma_s, reference, n_rays, status,
sigma_stat_s, sigma_aspect_s, at_limit, sigma_cross_s), ``association.csv`` (which site
tracks make each located track), ``pairs.csv`` (every scored pair of site tracks),
``epochs.parquet`` (per-epoch unsmoothed triangulation, for diagnosis),
``done.json`` (written last); and ``OUT/summary.txt``. With three or more sites a site whose
rays disagree with the others' is refined (:mod:`skyfix.fuse.orientation`):
``orientation.csv`` and ``<site>.camera.refined.toml``, and a WARNING line in the summary.
"""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow.parquet as pq

from skyfix.errors import DataError
from skyfix.fuse.config import FuseConfig
from skyfix.fuse.core import FuseResult, fuse_tracks
from skyfix.fuse.tracks import tracks_from_table
from skyfix.survey import Survey
from skyfix.trajectory import (make_trajectory, write_trajectory_csv, write_trajectory_geojson,
                               write_trajectory_kml)

__all__ = ["fuse_run", "resolve_config", "load_site_tracks", "trajectory_table",
           "orientation_sigma"]

log = logging.getLogger("skyfix.fuse")

TRAJECTORY_FILES = ("trajectory.csv", "trajectory.geojson", "trajectory.kml")


def resolve_config(survey: Survey, config) -> FuseConfig:
    """``config`` as a FuseConfig: given, from a dict, or survey.toml's ``[fuse]`` table."""
    if isinstance(config, FuseConfig):
        return config
    if isinstance(config, dict):
        return FuseConfig.from_dict(config)
    if config is None:
        d = survey.extra.get("fuse")
        return FuseConfig.from_dict(d, survey.path) if d is not None else FuseConfig()
    raise TypeError(f"config must be a FuseConfig, a dict or None, got {type(config).__name__}")


def orientation_sigma(survey: Survey, out_dir: str | Path, cameras: dict | None = None
                      ) -> np.ndarray:
    """(N, 3) per site, the 1-sigma (rad) of its camera's rotation about east, north and up:
    from ``cameras`` (refined ones) where given, else from its camera.toml's
    ``tilt_sigma_deg`` and ``heading_sigma_deg`` (0 where not stated)."""
    cameras = cameras or {}
    return np.array([(cameras.get(s.name) or _camera_for_sigma(s, Path(out_dir)))
                     .orientation_sigma_rad() for s in survey.sites])


def _orientation_lines(result: FuseResult) -> list[str]:
    """Summary lines: which cameras' orientation uncertainty is in sigma_m."""
    ori = result.orientation_sigma_rad
    if ori is None:
        return []
    stated = [f"{n} heading {np.degrees(s[2]):.3f}, tilt {np.degrees(s[0]):.3f} deg"
              for n, s in zip(result.site_names, ori) if np.any(s > 0)]
    missing = [n for n, s in zip(result.site_names, ori) if not np.any(s > 0)]
    lines = []
    if stated:
        lines.append("camera orientation 1-sigma, in sigma_m: " + "; ".join(stated))
    if missing:
        lines.append(f"camera orientation not stated for {', '.join(missing)}: its error is "
                     "not in sigma_m (camera.toml keys heading_sigma_deg, tilt_sigma_deg; "
                     "skyfix calibrate writes them)")
    return lines


def _camera_for_sigma(site, out_dir: Path):
    if site.camera is not None:
        return site.camera
    lc = out_dir / "detect" / site.name / "lens_circle.json"
    try:
        d = json.loads(lc.read_text())
        c = d.get("center_px") or [d.get("cx_px"), d.get("cy_px")]
        return site.camera_with_center((float(c[0]), float(c[1])))
    except Exception:  # noqa: BLE001 - the radial scale barely depends on the centre
        w = site.camera_dict.get("width_px", 960)
        h = site.camera_dict.get("height_px", 960)
        return site.camera_with_center(((w - 1) / 2, (h - 1) / 2))


def load_site_tracks(out_dir: str | Path, survey: Survey, config: FuseConfig,
                     cameras: dict | None = None):
    """Ray tracks of every site from ``OUT/identify/<site>.parquet``.

    ``cameras``: optional ``{site: Camera}`` whose rays replace the table's (recomputed from
    ``u_px, v_px``): a camera refined by :mod:`skyfix.fuse.orientation`.
    """
    out_dir = Path(out_dir)
    cameras = cameras or {}
    tracks = []
    for site in survey.sites:
        path = out_dir / "identify" / f"{site.name}.parquet"
        if not path.is_file():
            raise DataError(path, f"missing: site {site.name!r} has no identify table "
                                  "(run `skyfix identify` first, or `skyfix locate`)")
        try:
            df = pq.read_table(path).to_pandas()
        except Exception as exc:  # noqa: BLE001 - pyarrow raises several kinds
            raise DataError(path, f"not a readable Parquet table: {exc}") from None
        cam = cameras.get(site.name)
        if cam is not None:
            if not {"u_px", "v_px"} <= set(df.columns):
                raise DataError(path, "identify table has no u_px/v_px: cannot recompute "
                                      f"site {site.name!r}'s rays through its refined camera")
            ray = cam.pixel_to_ray_enu(df["u_px"].to_numpy(float), df["v_px"].to_numpy(float))
            df = df.assign(ray_e=ray[:, 0], ray_n=ray[:, 1], ray_u=ray[:, 2])
            df = df.drop(columns=[c for c in ("azimuth_deg", "elevation_deg") if c in df])
        tracks.extend(tracks_from_table(df, site.name, cam or _camera_for_sigma(site, out_dir),
                                        config, path))
    return tracks


def trajectory_table(result: FuseResult, survey: Survey) -> pd.DataFrame:
    """The skyfix.trajectory table of a fuse result (velocity, per-axis sigma, runway)."""
    cols = {k: [] for k in ("tid", "t", "p", "sig", "n", "v", "se", "sn", "su", "res", "conv")}
    for ft in result.tracks:
        cols["tid"].append(np.full(len(ft.t_s), ft.track_id))
        cols["t"].append(ft.t_s)
        cols["p"].append(ft.p_enu)
        cols["sig"].append(np.sqrt(np.trace(ft.cov_p, axis1=-2, axis2=-1)))
        cols["n"].append(ft.n_rays)
        cols["v"].append(ft.v_enu)
        d = np.sqrt(np.diagonal(ft.cov_p, axis1=-2, axis2=-1))
        cols["se"].append(d[:, 0])
        cols["sn"].append(d[:, 1])
        cols["su"].append(d[:, 2])
        cols["res"].append(ft.residual_deg)
        cols["conv"].append(ft.convergence_deg)
    if not result.tracks:
        empty = np.zeros(0)
        return make_trajectory(empty, empty, np.zeros((0, 3)), empty, empty, survey.origin,
                               survey.runway, ve_mps=empty, vn_mps=empty, vu_mps=empty)
    cat = {k: np.concatenate(v) for k, v in cols.items()}
    extra = {"sigma_east_m": cat["se"], "sigma_north_m": cat["sn"], "sigma_up_m": cat["su"],
             "residual_deg": cat["res"], "convergence_deg": cat["conv"]}
    if np.isfinite(cat["v"]).all():
        extra.update(ve_mps=cat["v"][:, 0], vn_mps=cat["v"][:, 1], vu_mps=cat["v"][:, 2])
    return make_trajectory(cat["tid"], cat["t"], cat["p"], cat["sig"], cat["n"], survey.origin,
                           survey.runway, **extra)


def _unlocated_lines(result: FuseResult) -> list[str]:
    """Site tracks scored against another site but in no located track: the rays missed each
    other (a camera's orientation, lens centre or clock is off), said in the summary rather
    than only in pairs.csv."""
    pairs, a = result.pairs, result.association
    if pairs is None or not len(pairs) or "accepted" not in pairs:
        return []
    used = set(zip(a.site.astype(str), a.site_track_id)) if len(a) else set()
    matched = set()
    for r in pairs[pairs.accepted.astype(bool)].itertuples():
        matched |= {(str(r.site_a), r.track_a), (str(r.site_b), r.track_b)}
    out, dropped = [], sorted(matched - used)
    used |= matched
    for side in ("a", "b"):
        for r in pairs.itertuples():
            key = (str(getattr(r, f"site_{side}")), getattr(r, f"track_{side}"))
            if key in used or r.accepted:
                continue
            used.add(key)
            rej = pairs[((pairs.site_a.astype(str) == key[0]) & (pairs.track_a == key[1]))
                        | ((pairs.site_b.astype(str) == key[0]) & (pairs.track_b == key[1]))]
            best = rej.sort_values(["n_common", "fraction_consistent"], ascending=False).iloc[0]
            o = ("b", "a")[int(str(best.site_b) == key[0] and best.track_b == key[1])]
            out.append(f"  site {key[0]} track {key[1]}: best match site {best[f'site_{o}']} "
                       f"track {best[f'track_{o}']} over {int(best.n_common)} epochs, "
                       f"{100 * best.fraction_consistent:.0f}% consistent (median chi2 "
                       f"{best.median_chi2:.1f})")
    lines = []
    if dropped:
        lines += ["", f"site tracks matched across sites but not located ({len(dropped)}): too "
                  "few epochs triangulate (rays nearly parallel: the object is far for the "
                  "sites' baselines), or a ground object: "
                  + ", ".join(f"{s} {t}" for s, t in dropped)]
    if out:
        n, max_lines = len(out), 12
        if n > max_lines:
            out = out[:max_lines] + [f"  ... and {n - max_lines} more (fuse/pairs.csv)"]
        lines += ["", f"site tracks not located ({n}): no other site's track matched their "
                  "rays (birds or other non-aircraft; if aircraft, check the cameras' "
                  "heading/tilt, lens centre and clocks; fuse/pairs.csv):"] + out
    return lines


def _summary(result: FuseResult, traj: pd.DataFrame, survey: Survey, elapsed_s: float,
             notes: list[str] | None = None) -> str:
    lines = [f"skyfix locate: survey {survey.name!r} ({survey.path})",
             f"sites: {', '.join(result.site_names)}",
             "site tracks (aircraft): " + ", ".join(f"{k} {v}" for k, v in result.n_site_tracks.items()),
             f"located tracks: {len(result.tracks)}", ""]
    if notes:
        lines += [f"WARNING: {n}" for n in notes] + [""]
    lines.append("clock offsets (stamp = reference time + offset):")
    for r in result.offsets.itertuples():
        sig = "" if not np.isfinite(r.sigma_s) else f" +- {1e3 * r.sigma_s:.2f} ms"
        asp = getattr(r, "sigma_aspect_s", 0.0)
        cross = getattr(r, "sigma_cross_s", 0.0)
        if np.isfinite(r.sigma_s) and (asp > 0 or cross > 0):
            sig += (f" (statistical {1e3 * r.sigma_stat_s:.2f}, aspect {1e3 * asp:.2f}: the "
                    "extended objects' view-dependent centroids, cross-track "
                    f"{1e3 * cross:.2f}: a constant centroid offset across the track)")
        lines.append(f"  {r.site:>12s}  {1e3 * r.offset_s:+8.2f} ms{sig}  ({r.status})")
        if bool(getattr(r, "at_limit", False)):
            lines.append(f"  WARNING: site {r.site}'s offset is at the search limit "
                         "(fuse.max_clock_offset_s): its clock may be off by more, and its "
                         "tracks are then located wrong; check its frames.csv stamps (NTP, "
                         "time zone), or set fuse.clock_offsets_s or fuse.max_clock_offset_s")
    a = result.association
    if "apparent_lag_s" in a and (a.apparent_lag_s != 0).any():
        lines.append("apparent lags (an object's centroid offset between sites, as a time "
                     "shift; used for its triangulation):")
        for r in a[a.apparent_lag_s != 0].drop_duplicates(["track_id", "site"]).itertuples():
            lines.append(f"  track {r.track_id} site {r.site}: {1e3 * r.apparent_lag_s:+.2f} ms")
    lines += _orientation_lines(result)
    lines.append("")
    for ft in result.tracks:
        g = traj[traj.track_id == ft.track_id]
        sp = np.hypot(g.ve_mps, g.vn_mps).median() if "ve_mps" in g else np.nan
        lines.append(
            f"track {ft.track_id}: {len(g)} epochs, {g.t_unix_s.iloc[-1] - g.t_unix_s.iloc[0]:.1f} s, "
            f"sites {'+'.join(sorted(ft.members))}, height {g.up_m.min():.0f}-{g.up_m.max():.0f} m, "
            f"ground speed {sp:.1f} m/s, sigma_m median {g.sigma_m.median():.2f} m "
            f"(max {g.sigma_m.max():.2f}), ray residual RMS {np.sqrt(np.mean(g.residual_deg ** 2)):.3f} deg, "
            f"variance factor {ft.variance_factor:.2f}, outliers {ft.n_outlier_rays} rays / "
            f"{ft.n_outlier_epochs} epochs"
            + (f", aspect-corrected as a {ft.aspect_model} {ft.aspect_length_m:.0f} m long"
               if np.isfinite(ft.aspect_length_m) else "")
            + (f", camera orientation part of sigma_m median "
               f"{np.median(ft.sigma_orientation_m):.2f} m"
               if ft.sigma_orientation_m is not None else ""))
    lines += _unlocated_lines(result)
    lines.append(f"\nfuse time: {elapsed_s:.1f} s")
    return "\n".join(lines) + "\n"


def fuse_run(out_dir: str | Path, survey: Survey, *, config=None) -> pd.DataFrame:
    """Fuse the identify tables of a run folder into trajectories; returns the table.

    Parameters
    ----------
    out_dir : run folder holding ``identify/<site>.parquet`` for every site
    survey : the loaded survey (site positions, origin, optional runway)
    config : FuseConfig, dict (``[fuse]`` keys) or None (survey.toml's ``[fuse]`` or defaults)
    """
    t0 = time.perf_counter()
    out_dir = Path(out_dir)
    cfg = resolve_config(survey, config)
    if len(survey.sites) < 2:
        raise DataError(survey.path, f"fusion needs at least two sites, the survey has "
                                     f"{len(survey.sites)}")
    tracks = load_site_tracks(out_dir, survey, cfg)
    names = [s.name for s in survey.sites]
    result = fuse_tracks(tracks, names, survey.sites_enu, cfg,
                         orientation_sigma(survey, out_dir))
    fdir = out_dir / "fuse"
    for p in fdir.glob("*.camera.refined.toml") if fdir.is_dir() else ():
        p.unlink()
    (fdir / "orientation.csv").unlink(missing_ok=True)
    if not (cfg.refine_orientation and len(survey.sites) >= 3):
        return write_outputs(out_dir, survey, result, time.perf_counter() - t0)
    # a site whose rays disagree with the others' located aircraft: refit its heading and
    # tilt against them, recompute its rays, fuse again (skyfix.fuse.orientation)
    from skyfix.camera import camera_to_toml
    from skyfix.fuse.orientation import find_refinement

    cameras, refinements, loo_cache = {}, [], {}
    traj = write_outputs(out_dir, survey, result, time.perf_counter() - t0)
    for _ in range(cfg.refine_max_passes):
        ref_rows = result.offsets[result.offsets.status == "reference"]
        ref_site = str(ref_rows.site.iloc[0]) if len(ref_rows) else None
        r = find_refinement(out_dir, survey, cfg, ref_site, cameras, loo_cache)
        if r is None:
            break
        refinements.append(r)
        if not r.applied:
            break
        cameras[r.site] = r.camera
        result = r.extra.pop("fused", None)   # the fusion that scored it, when it made one
        if result is None:
            tracks = load_site_tracks(out_dir, survey, cfg, cameras)
            result = fuse_tracks(tracks, names, survey.sites_enu, cfg,
                                 orientation_sigma(survey, out_dir, cameras))
        else:   # what it logged while it was a trial, now the run's
            for rec in result.log_records:
                log.handle(rec)
        traj = write_outputs(out_dir, survey, result, time.perf_counter() - t0)
        if abs(r.delta_heading_deg) < 3 * r.sigma_heading_deg and max(
                abs(r.tilt_e_deg - r.extra["tilt_before_e_deg"]),
                abs(r.tilt_n_deg - r.extra["tilt_before_n_deg"])) < 3 * max(
                r.sigma_tilt_e_deg, r.sigma_tilt_n_deg):
            break   # converged: this pass's change is within its noise
    if not refinements:
        return traj
    for site, cam in cameras.items():
        (fdir / f"{site}.camera.refined.toml").write_text(
            f"# camera of site {site} refined by skyfix locate from the other sites' located "
            "aircraft (fuse/orientation.csv)\n" + camera_to_toml(cam))
    pd.DataFrame([{"pass": i + 1, "site": r.site, "applied": r.applied, "reason": r.reason,
                   "delta_heading_deg": r.delta_heading_deg,
                   "sigma_heading_deg": r.sigma_heading_deg, "tilt_e_deg": r.tilt_e_deg,
                   "tilt_n_deg": r.tilt_n_deg, "sigma_tilt_e_deg": r.sigma_tilt_e_deg,
                   "sigma_tilt_n_deg": r.sigma_tilt_n_deg, "offset_s": r.offset_s,
                   "sigma_offset_s": r.sigma_offset_s,
                   "corr_heading_offset": r.corr_heading_offset,
                   "rms_before_deg": r.rms_before_deg, "rms_after_deg": r.rms_after_deg,
                   "n": r.n, "lens_center": r.extra.get("center", ""),
                   "cx_px": r.extra.get("cx_px", np.nan), "cy_px": r.extra.get("cy_px", np.nan),
                   "consistency_before_deg": r.extra.get("consistency_before_deg", np.nan),
                   "consistency_after_deg": r.extra.get("consistency_after_deg", np.nan)}
                  for i, r in enumerate(refinements)]).to_csv(
        fdir / "orientation.csv", index=False, float_format="%.6f")
    # a site never refined whose only hypothesis, after another site's refinement, was a
    # correction below the gate is consistent with the others: no warning line for it
    quiet = {r.site for r in refinements if not r.applied and r.extra.get("gate") == "small"
             and cameras and r.site not in cameras}
    notes = [_refinement_note(site, [r for r in refinements if r.site == site], cameras)
             for site in dict.fromkeys(r.site for r in refinements) if site not in quiet]
    for n in notes:
        log.warning("%s", n)
    # the last pass wrote every output: only the summary gains the notes
    (out_dir / "summary.txt").write_text(
        _summary(result, traj, survey, time.perf_counter() - t0, notes))
    return traj


def _center_text(cam, applied: list) -> str:
    if any(r.extra.get("center") == "fitted" for r in applied):
        return f"fitted: {cam.lens.cx_px:.1f}, {cam.lens.cy_px:.1f} px"
    if any(r.extra.get("center", "held") != "held" for r in applied):
        return "held (not separable from the tilt by these passes)"
    return "held (fuse.refine_center = false)"


def _refinement_note(site: str, refs: list, cameras: dict) -> str:
    """One summary line per refined (or flagged) site: total correction of all passes."""
    last = refs[-1]
    if site not in cameras:
        return last.summary_line()
    first = refs[0]
    b, c = first.camera_before, cameras[site]
    applied = [r for r in refs if r.applied]
    corr = f"{last.corr_heading_offset:+.2f}" if np.isfinite(last.corr_heading_offset) else "n/a"
    return (f"site {site}: orientation refined from the other sites' located aircraft "
            f"({len(applied)} pass(es)): heading {b.heading_deg:.3f} -> {c.heading_deg:.3f} deg "
            f"({(c.heading_deg - b.heading_deg + 180) % 360 - 180:+.3f} +- "
            f"{last.sigma_heading_deg:.3f}), tilt {b.tilt_deg:.3f} -> {c.tilt_deg:.3f} deg "
            f"toward azimuth {c.tilt_azimuth_deg:.1f} (+- {max(last.sigma_tilt_e_deg, last.sigma_tilt_n_deg):.3f}); "
            f"lens centre {_center_text(c, applied)}; "
            f"ray RMS {first.rms_before_deg:.3f} -> {applied[-1].rms_after_deg:.3f} deg against "
            f"the other sites' points (all sites' consistency "
            f"{first.extra.get('consistency_before_deg', np.nan):.3f} -> "
            f"{applied[-1].extra.get('consistency_after_deg', np.nan):.3f} deg); "
            f"clock fitted jointly (heading-offset correlation {corr}); gate (calibrate "
            f"check flags): {first.check_reason}. Rays recomputed through fuse/{site}.camera.refined.toml: "
            "RECALIBRATE this camera (skyfix calibrate) or copy that file to its camera.toml"
            + ("" if last.applied else f" (converged: a further pass's {last.reason})"))


def write_outputs(out_dir: Path, survey: Survey, result: FuseResult, elapsed_s: float,
                  notes: list[str] | None = None) -> pd.DataFrame:
    """Write every fuse output of ``result`` into ``out_dir``; returns the trajectory table."""
    fdir = out_dir / "fuse"
    fdir.mkdir(parents=True, exist_ok=True)
    done = fdir / "done.json"
    done.unlink(missing_ok=True)
    traj = trajectory_table(result, survey)
    result.offsets.to_csv(fdir / "clock_offsets.csv", index=False, float_format="%.6f")
    result.association.to_csv(fdir / "association.csv", index=False, float_format="%.6f")
    result.pairs.to_csv(fdir / "pairs.csv", index=False, float_format="%.4f")
    ep = []
    for ft in result.tracks:
        ep.append(pd.DataFrame({"track_id": ft.track_id, "t_unix_s": ft.t_s,
                                "east_m": ft.point_enu[:, 0], "north_m": ft.point_enu[:, 1],
                                "up_m": ft.point_enu[:, 2],
                                "sigma_m": np.sqrt(np.trace(ft.cov_enu, axis1=-2, axis2=-1)),
                                "n_rays": ft.n_rays, "residual_deg": ft.residual_deg,
                                "convergence_deg": ft.convergence_deg}))
    if ep:
        pd.concat(ep, ignore_index=True).to_parquet(fdir / "epochs.parquet", index=False)
    write_trajectory_csv(traj, out_dir / "trajectory.csv")
    write_trajectory_geojson(traj, out_dir / "trajectory.geojson")
    write_trajectory_kml(traj, out_dir / "trajectory.kml", name=survey.name)
    (out_dir / "summary.txt").write_text(_summary(result, traj, survey, elapsed_s, notes))
    done.write_text(json.dumps({"n_tracks": len(result.tracks), "n_rows": len(traj),
                                "elapsed_s": round(elapsed_s, 3)}))
    return traj
