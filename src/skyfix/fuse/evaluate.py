"""Errors of a trajectory table against ground truth (simulator truth or any reference).

``trajectory_errors`` matches each located track to the true object it is closest to on
average, interpolates the truth at the located epochs and returns per-row errors;
``evaluate_trajectory`` bins them by range: the row ``within_m = 500`` holds every epoch at
which the aircraft was within 500 m of every site (cumulative bins, as the issue's targets
read). ``rms_sigma_m`` beside ``rms_3d_m`` checks that the reported sigma is honest (their
ratio should be near 1; ``E|e|^2 = trace(cov) = sigma_m^2``).
"""

from __future__ import annotations

import numpy as np
import pandas as pd

__all__ = ["trajectory_errors", "evaluate_trajectory", "summarize_errors"]

DEFAULT_BINS_M = (250.0, 500.0, 1000.0, 2000.0, np.inf)


def _truth_parts(truth, sites_enu):
    if hasattr(truth, "trajectories"):
        df = truth.trajectories
        if sites_enu is None and hasattr(truth, "site_positions_enu"):
            sites_enu = truth.site_positions_enu()
    else:
        df = truth
    need = {"object_id", "t_unix_s", "east_m", "north_m", "up_m"}
    if not need <= set(df.columns):
        raise ValueError(f"truth needs columns {sorted(need)}, got {list(df.columns)}")
    if sites_enu is None:
        raise ValueError("sites_enu is needed to bin errors by range")
    if isinstance(sites_enu, dict):
        sites_enu = np.stack([np.asarray(v, float) for v in sites_enu.values()])
    return df, np.asarray(sites_enu, float).reshape(-1, 3)


def trajectory_errors(trajectory: pd.DataFrame, truth, *, sites_enu=None,
                      time_offset_s: float = 0.0, points: np.ndarray | None = None
                      ) -> pd.DataFrame:
    """Per-row errors of ``trajectory`` (skyfix.trajectory table) against ``truth``.

    Parameters
    ----------
    truth : :class:`skyfix.simulate.Truth` or a DataFrame with object_id, t_unix_s (true
        time), east_m, north_m, up_m
    sites_enu : (N, 3) or dict of site positions (default: the truth's sites)
    time_offset_s : the trajectory clock minus true time (the reference site's offset)
    points : optional (n, 3) ENU points to evaluate instead of the table's (e.g. another
        method's estimates at the same rows)

    Returns columns track_id, object_id, t_unix_s, err_east_m, err_north_m, err_up_m,
    err_h_m, err_3d_m, sigma_m, range_max_m.
    """
    tdf, sites = _truth_parts(truth, sites_enu)
    est_all = (trajectory[["east_m", "north_m", "up_m"]].to_numpy(float) if points is None
               else np.asarray(points, float))
    out = []
    objs = {oid: g.sort_values("t_unix_s") for oid, g in tdf.groupby("object_id")}
    for tid, idx in trajectory.groupby("track_id").indices.items():
        t_true = trajectory["t_unix_s"].to_numpy(float)[idx] - time_offset_s
        est = est_all[idx]
        best = None
        for oid, g in objs.items():
            tt = g["t_unix_s"].to_numpy(float)
            inside = (t_true >= tt[0]) & (t_true <= tt[-1])
            if inside.sum() < max(1, 0.5 * len(idx)):
                continue
            ref = np.column_stack([np.interp(t_true, tt, g[c].to_numpy(float))
                                   for c in ("east_m", "north_m", "up_m")])
            d = np.nanmean(np.where(inside, np.linalg.norm(est - ref, axis=-1), np.nan))
            if best is None or d < best[0]:
                best = (d, oid, ref, inside)
        if best is None:
            continue
        _, oid, ref, inside = best
        e = (est - ref)[inside]
        r = np.linalg.norm(ref[inside][:, None, :] - sites[None], axis=-1).max(-1)
        out.append(pd.DataFrame({
            "track_id": tid, "object_id": oid,
            "t_unix_s": trajectory["t_unix_s"].to_numpy(float)[idx][inside],
            "err_east_m": e[:, 0], "err_north_m": e[:, 1], "err_up_m": e[:, 2],
            "err_h_m": np.hypot(e[:, 0], e[:, 1]), "err_3d_m": np.linalg.norm(e, axis=-1),
            "sigma_m": (trajectory["sigma_m"].to_numpy(float)[idx][inside]
                        if "sigma_m" in trajectory else np.nan),
            "range_max_m": r}))
    cols = ["track_id", "object_id", "t_unix_s", "err_east_m", "err_north_m", "err_up_m",
            "err_h_m", "err_3d_m", "sigma_m", "range_max_m"]
    return pd.concat(out, ignore_index=True)[cols] if out else pd.DataFrame(columns=cols)


def summarize_errors(err: pd.DataFrame, bins_m=DEFAULT_BINS_M) -> pd.DataFrame:
    """RMS errors (vertical, horizontal, 3D), RMS sigma, median and largest 3D error of the rows
    within each range bin."""
    rows = []
    for b in bins_m:
        g = err[err["range_max_m"] <= b]
        n = len(g)

        def rms(x):
            return float(np.sqrt(np.mean(np.square(x)))) if n else np.nan

        rows.append({"within_m": b, "n": n, "rms_vertical_m": rms(g["err_up_m"]),
                     "rms_horizontal_m": rms(g["err_h_m"]), "rms_3d_m": rms(g["err_3d_m"]),
                     "rms_sigma_m": rms(g["sigma_m"].astype(float)),
                     "median_3d_m": float(g["err_3d_m"].median()) if n else np.nan,
                     "max_3d_m": float(g["err_3d_m"].max()) if n else np.nan})
    return pd.DataFrame(rows)


def evaluate_trajectory(trajectory_df: pd.DataFrame, truth, *, sites_enu=None,
                        time_offset_s: float = 0.0, bins_m=DEFAULT_BINS_M) -> pd.DataFrame:
    """Errors of a trajectory against truth, binned by the largest range to the sites.

    See :func:`trajectory_errors` for the arguments. Returns one row per cumulative bin:
    within_m, n, rms_vertical_m, rms_horizontal_m, rms_3d_m, rms_sigma_m, median_3d_m,
    max_3d_m.
    """
    err = trajectory_errors(trajectory_df, truth, sites_enu=sites_enu,
                            time_offset_s=time_offset_s)
    return summarize_errors(err, bins_m)
