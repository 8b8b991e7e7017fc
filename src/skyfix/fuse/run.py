"""``fuse_run``: the fuse stage of a run folder (reads OUT/identify, writes the trajectory).

Writes ``OUT/trajectory.csv`` / ``.geojson`` / ``.kml`` (skyfix.trajectory), and under
``OUT/fuse/``: ``clock_offsets.csv`` (site, offset_s, sigma_s, reference, n_rays, status),
``association.csv`` (which site tracks make each located track), ``pairs.csv`` (every scored
pair of site tracks), ``epochs.parquet`` (per-epoch unsmoothed triangulation, for diagnosis),
``done.json`` (written last); and ``OUT/summary.txt``.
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

__all__ = ["fuse_run", "resolve_config", "load_site_tracks", "trajectory_table"]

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


def load_site_tracks(out_dir: str | Path, survey: Survey, config: FuseConfig):
    """Ray tracks of every site from ``OUT/identify/<site>.parquet``."""
    out_dir = Path(out_dir)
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
        tracks.extend(tracks_from_table(df, site.name, _camera_for_sigma(site, out_dir),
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


def _summary(result: FuseResult, traj: pd.DataFrame, survey: Survey, elapsed_s: float) -> str:
    lines = [f"skyfix locate: survey {survey.name!r} ({survey.path})",
             f"sites: {', '.join(result.site_names)}",
             "site tracks (aircraft): " + ", ".join(f"{k} {v}" for k, v in result.n_site_tracks.items()),
             f"located tracks: {len(result.tracks)}", ""]
    lines.append("clock offsets (stamp = reference time + offset):")
    for r in result.offsets.itertuples():
        sig = "" if not np.isfinite(r.sigma_s) else f" +- {1e3 * r.sigma_s:.2f} ms"
        asp = getattr(r, "sigma_aspect_s", 0.0)
        if np.isfinite(r.sigma_s) and asp > 0:
            sig += (f" (statistical {1e3 * r.sigma_stat_s:.2f}, aspect {1e3 * asp:.2f}: the "
                    "extended objects' view-dependent centroids)")
        lines.append(f"  {r.site:>12s}  {1e3 * r.offset_s:+8.2f} ms{sig}  ({r.status})")
    a = result.association
    if "apparent_lag_s" in a and (a.apparent_lag_s != 0).any():
        lines.append("apparent lags (an object's centroid offset between sites, as a time "
                     "shift; used for its triangulation):")
        for r in a[a.apparent_lag_s != 0].drop_duplicates(["track_id", "site"]).itertuples():
            lines.append(f"  track {r.track_id} site {r.site}: {1e3 * r.apparent_lag_s:+.2f} ms")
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
            f"{ft.n_outlier_epochs} epochs")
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
    result = fuse_tracks(tracks, names, survey.sites_enu, cfg)
    return write_outputs(out_dir, survey, result, time.perf_counter() - t0)


def write_outputs(out_dir: Path, survey: Survey, result: FuseResult, elapsed_s: float
                  ) -> pd.DataFrame:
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
    (out_dir / "summary.txt").write_text(_summary(result, traj, survey, elapsed_s))
    done.write_text(json.dumps({"n_tracks": len(result.tracks), "n_rows": len(traj),
                                "elapsed_s": round(elapsed_s, 3)}))
    return traj
