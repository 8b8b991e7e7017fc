"""Sound power along the located path: per receiver, per track, per reception interval.

:func:`analyse_noise` takes the trajectory table (``OUT/trajectory.csv``), receivers with
their level series, and the atmosphere; it returns three tables:

``emission``   one row per (receiver, track, reception interval) whose emission time lies on
               the located track: emission time and position, slant range, emission angle,
               measured levels, sound power levels ``LW_<band>_dB`` and levels at the
               reference distance ``Lref_<band>_dB``, each with its 1-sigma uncertainty.
``directivity`` the power levels binned by emission angle (long format).
``events``     LAmax, SEL, 10 dB-down duration per (track, receiver).

Sound power: ``L_W = L_p + 10 log10(4 pi r^2) + alpha r - dL_ground`` (all absorption
removed); level at the reference distance r0: ``L_ref = L_W - 10 log10(4 pi r0^2)`` (free
field, no absorption). Uncertainty: the trajectory's position sigma projected on the line
of sight, ``sigma_r``, gives ``sigma_L = (20 / (r ln 10) + alpha) sigma_r``, combined in
quadrature with the level sigma the user states for the sound level meter.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from skyfix.frames import Geodetic, geodetic_to_enu
from skyfix.noise.acoustics import (
    a_weighting_db, air_absorption_db_per_m, band_label, speed_of_sound_mps,
)
from skyfix.noise.levels import LevelSeries, energy_sum_db
from skyfix.noise.metrics import event_metrics
from skyfix.noise.propagation import (
    GROUND_MODELS, Path3D, emission_geometry, ground_correction_db, sideline_angle,
    solve_emission_time, spreading_db,
)

__all__ = ["Atmosphere", "Receiver", "NoiseOptions", "NoiseResult", "analyse_noise"]

_LN10 = np.log(10.0)


@dataclass(frozen=True)
class Atmosphere:
    """Air along the propagation path: temperature (C), relative humidity (%), pressure (kPa)."""

    temperature_c: float = 15.0
    humidity_pct: float = 70.0
    pressure_kpa: float = 101.325

    @property
    def c_mps(self) -> float:
        return float(speed_of_sound_mps(self.temperature_c))

    def alpha_db_per_m(self, f_hz) -> np.ndarray:
        return air_absorption_db_per_m(f_hz, self.temperature_c, self.humidity_pct,
                                       self.pressure_kpa)


@dataclass
class Receiver:
    """A microphone: name, position (WGS84 ``geodetic`` or survey ``enu_m``), levels.

    ``height_m`` is the microphone height above the (flat) ground, for the ``image`` ground
    model; ``level_sigma_db`` the 1-sigma uncertainty of the measured levels.
    """

    name: str
    levels: LevelSeries
    geodetic: Geodetic | None = None
    enu_m: tuple[float, float, float] | None = None
    height_m: float = 1.2
    level_sigma_db: float = 0.0

    def __post_init__(self) -> None:
        if (self.geodetic is None) == (self.enu_m is None):
            raise ValueError(f"receiver {self.name}: give exactly one of geodetic, enu_m")


@dataclass(frozen=True)
class NoiseOptions:
    """Analysis options (see the module docstring and docs/noise.md)."""

    ground: str = "none"
    ref_distance_m: float = 100.0
    min_snr_db: float | None = 10.0
    angle_bin_deg: float = 10.0
    la_absorption_hz: float = 1000.0
    solve_delay: bool = True
    subtract_background: bool = True
    velocity_window_s: float = 2.0

    def __post_init__(self) -> None:
        if self.ground not in GROUND_MODELS:
            raise ValueError(f"ground must be one of {GROUND_MODELS}, got {self.ground!r}")
        if not self.ref_distance_m > 0:
            raise ValueError(f"ref_distance_m must be positive, got {self.ref_distance_m}")
        if not self.angle_bin_deg > 0:
            raise ValueError(f"angle_bin_deg must be positive, got {self.angle_bin_deg}")


@dataclass
class NoiseResult:
    emission: pd.DataFrame
    directivity: pd.DataFrame
    events: pd.DataFrame
    bands: list[int] = field(default_factory=list)  # noqa: RUF009


def _local_points(traj: pd.DataFrame, rcv: Receiver) -> np.ndarray:
    """Trajectory points (N, 3) in a Cartesian frame with the receiver at the origin, z up."""
    if rcv.geodetic is not None:
        return geodetic_to_enu(traj.lat_deg.to_numpy(), traj.lon_deg.to_numpy(),
                               traj.alt_m.to_numpy(), rcv.geodetic)
    return traj[["east_m", "north_m", "up_m"]].to_numpy(float) - np.asarray(rcv.enu_m, float)


def _minus_background(l_db: np.ndarray, bg_db, on: bool) -> np.ndarray:
    """Energetic subtraction of the background level (NaN where the level is not above it)."""
    if not on:
        return l_db
    with np.errstate(invalid="ignore", divide="ignore"):
        d = 10.0 ** (l_db / 10.0) - 10.0 ** (np.asarray(bg_db) / 10.0)
        return np.where(d > 0, 10.0 * np.log10(np.where(d > 0, d, 1.0)), np.nan)


def _background_db(x: np.ndarray) -> np.ndarray:
    """Residual level L90 (10th percentile) per column, dB."""
    return np.nanpercentile(x, 10.0, axis=0) if len(x) else np.full(x.shape[1:], np.nan)


def analyse_noise(trajectory: pd.DataFrame, receivers: list[Receiver], atmosphere: Atmosphere,
                  options: NoiseOptions = NoiseOptions()) -> NoiseResult:
    """Back-propagate every receiver's levels to the located source (see module docstring)."""
    c = atmosphere.c_mps
    rows: list[pd.DataFrame] = []
    event_rows: list[dict] = []
    has_axis_sigma = all(k in trajectory.columns for k in
                         ("sigma_east_m", "sigma_north_m", "sigma_up_m"))
    has_vel = all(k in trajectory.columns for k in ("ve_mps", "vn_mps", "vu_mps"))
    all_bands: list[int] = []
    for rcv in receivers:
        lv = rcv.levels
        bands = list(lv.bands)
        all_bands += [k for k in bands if k not in all_bands]
        labels = [band_label(k) for k in bands]
        f_b = lv.band_hz
        alpha_b = atmosphere.alpha_db_per_m(f_b) if bands else np.zeros(0)
        alpha_a = float(atmosphere.alpha_db_per_m(options.la_absorption_hz))
        bg_band = _background_db(lv.band_db)
        bg_la = float(_background_db(lv.la_db[:, None])[0])
        p_local = _local_points(trajectory, rcv)
        per_track = []
        for tid, idx in trajectory.groupby("track_id", sort=True).indices.items():
            g = trajectory.iloc[idx]
            order = np.argsort(g.t_unix_s.to_numpy(), kind="stable")
            t = g.t_unix_s.to_numpy(float)[order]
            if len(np.unique(t)) < 2:
                continue
            v = g[["ve_mps", "vn_mps", "vu_mps"]].to_numpy(float)[order] if has_vel else None
            path = Path3D.from_samples(t, p_local[idx][order], v, options.velocity_window_s)
            path_enu = Path3D.from_samples(
                t, g[["east_m", "north_m", "up_m"]].to_numpy(float)[order], v)
            origin = np.zeros(3)
            # only reception times that can hear this track: [t_start, t_end + r_max / c]
            r_max = float(np.max(np.linalg.norm(path.p_m, axis=1)))
            cand = np.flatnonzero((lv.t_unix_s >= path.t_start)
                                  & (lv.t_unix_s <= path.t_end + r_max / c + 1.0))
            if len(cand) == 0:
                continue
            if options.solve_delay:
                te, inside = solve_emission_time(path, lv.t_unix_s[cand], origin, c)
            else:
                te = lv.t_unix_s[cand].copy()
                inside = (te >= path.t_start) & (te <= path.t_end)
            if not np.any(inside):
                continue
            j = cand[inside]
            te = te[inside]
            p, r, ang, el, speed = emission_geometry(path, te, origin)
            u = -p / np.maximum(r, 1e-9)[:, None]  # unit source -> receiver
            sig_m = np.interp(te, t, g.sigma_m.to_numpy(float)[order])
            if has_axis_sigma:
                s_axes = np.column_stack([np.interp(te, t, g[k].to_numpy(float)[order]) for k in
                                          ("sigma_east_m", "sigma_north_m", "sigma_up_m")])
                sig_r = np.sqrt(np.sum((u * s_axes) ** 2, axis=1))
                sig_r = np.where(np.isfinite(sig_r), sig_r, sig_m / np.sqrt(3.0))
            else:
                sig_r = sig_m / np.sqrt(3.0)
            sig_perp = np.sqrt(np.maximum(sig_m ** 2 - sig_r ** 2, 0.0) / 2.0)
            sig_ang = sig_perp / np.maximum(r, 1e-9)
            spread = spreading_db(r)
            ref = float(spreading_db(options.ref_distance_m))
            gb = ground_correction_db(options.ground, p, origin, rcv.height_m, alpha_b)
            ga = ground_correction_db(options.ground, p, origin, rcv.height_m, [alpha_a])[:, 0]
            out = {
                "receiver": rcv.name, "track_id": int(tid),
                "t_reception_unix_s": lv.t_unix_s[j], "t_emission_unix_s": te,
                "delay_s": lv.t_unix_s[j] - te,
            }
            pe = path_enu.position(te)
            out.update({"east_m": pe[:, 0], "north_m": pe[:, 1], "up_m": pe[:, 2],
                        "slant_range_m": r, "sigma_range_m": sig_r,
                        "emission_angle_deg": np.degrees(ang),
                        "sigma_emission_angle_deg": np.degrees(sig_ang),
                        "sideline_angle_deg": np.degrees(sideline_angle(path, te, origin)),
                        "elevation_deg": np.degrees(el), "speed_mps": speed})
            la = lv.la_db[j]
            snr_a = la - bg_la
            out["LA_dB"] = la
            out["snr_A_dB"] = snr_a
            ok_a = np.ones(len(j), bool) if options.min_snr_db is None else \
                snr_a >= options.min_snr_db
            lw_cols = {}
            if bands:
                lp = lv.band_db[j]
                lpc = _minus_background(lp, bg_band[None, :], options.subtract_background)
                lw = lpc + spread[:, None] + alpha_b[None, :] * r[:, None] - gb
                ok_b = np.ones_like(lw, bool) if options.min_snr_db is None else \
                    (lp - bg_band[None, :]) >= options.min_snr_db
                ok_b &= np.isfinite(lw)
                sens = 20.0 / (_LN10 * r[:, None]) + alpha_b[None, :]
                sig_lw = np.sqrt((sens * sig_r[:, None]) ** 2 + rcv.level_sigma_db ** 2)
                lw_ok = np.where(ok_b, lw, np.nan)
                wa = lw_ok + a_weighting_db(f_b)[None, :]
                lwa = np.where(np.any(ok_b, axis=1), energy_sum_db(wa, axis=1), np.nan)
                wts = 10.0 ** ((wa - lwa[:, None]) / 10.0)
                alpha_eff = np.nansum(wts * alpha_b[None, :], axis=1)
                sig_lwa = np.sqrt(((20.0 / (_LN10 * r) + alpha_eff) * sig_r) ** 2
                                  + rcv.level_sigma_db ** 2)
                for b, lab in enumerate(labels):
                    lw_cols[f"L_{lab}_dB"] = lp[:, b]
                    lw_cols[f"LW_{lab}_dB"] = lw_ok[:, b]
                    lw_cols[f"sigma_LW_{lab}_dB"] = sig_lw[:, b]
                    lw_cols[f"Lref_{lab}_dB"] = lw_ok[:, b] - ref
            else:
                lac = _minus_background(la, bg_la, options.subtract_background)
                lwa = lac + spread + alpha_a * r - ga
                lwa = np.where(ok_a, lwa, np.nan)
                sig_lwa = np.sqrt(((20.0 / (_LN10 * r) + alpha_a) * sig_r) ** 2
                                  + rcv.level_sigma_db ** 2)
            out["LWA_dB"] = lwa
            out["sigma_LWA_dB"] = sig_lwa
            out["LrefA_dB"] = lwa - ref
            out.update(lw_cols)
            df = pd.DataFrame(out)
            df["valid"] = ok_a & np.isfinite(lwa)
            per_track.append(df)
        if not per_track:
            continue
        em = pd.concat(per_track, ignore_index=True)
        # a reception interval claimed by two tracks belongs to the nearer one
        em = em.sort_values(["t_reception_unix_s", "slant_range_m"], kind="stable")
        dup = em.duplicated("t_reception_unix_s", keep=False)
        em["overlap"] = dup
        em = em.drop_duplicates("t_reception_unix_s", keep="first")
        rows.append(em)
        for tid, g in em.groupby("track_id", sort=True):
            window = (float(g.t_reception_unix_s.min()), float(g.t_reception_unix_s.max()))
            m = event_metrics(lv.t_unix_s, lv.dt_s, lv.la_db, window, lv.lafmax_db)
            at = g.iloc[int(np.argmin(np.abs(g.t_reception_unix_s.to_numpy() - m.t_max_unix_s)))]
            event_rows.append({
                "track_id": int(tid), "receiver": rcv.name,
                "LAmax_dB": m.lamax_db,
                "LAmax_kind": "LAFmax" if lv.lafmax_db is not None else
                              f"max LAeq,{float(np.median(lv.dt_s)):g}s",
                "t_LAmax_unix_s": m.t_max_unix_s, "SEL_dB": m.sel_db, "t10_s": m.t10_s,
                "t10_start_unix_s": m.t10_start_unix_s, "t10_end_unix_s": m.t10_end_unix_s,
                "complete": m.complete,
                "max_at_track_edge": bool(m.t_max_unix_s <= window[0] + 1e-9
                                          or m.t_max_unix_s >= window[1] - 1e-9),
                "slant_range_at_max_m": float(at.slant_range_m),
                "emission_angle_at_max_deg": float(at.emission_angle_deg),
                "LA_background_dB": bg_la,
            })
    emission = pd.concat(rows, ignore_index=True) if rows else pd.DataFrame()
    events = pd.DataFrame(event_rows)
    return NoiseResult(emission, directivity_table(emission, all_bands, options), events,
                       all_bands)


def directivity_table(emission: pd.DataFrame, bands: list[int], options: NoiseOptions
                      ) -> pd.DataFrame:
    """Power levels binned by emission angle: one row per track, receiver, band and bin."""
    cols = ["track_id", "receiver", "band", "angle_lo_deg", "angle_hi_deg", "angle_deg", "n",
            "LW_dB", "std_dB", "sigma_dB", "Lref_dB"]
    if emission.empty:
        return pd.DataFrame(columns=cols)
    ref = float(spreading_db(options.ref_distance_m))
    w = options.angle_bin_deg
    quantities = [("A", "LWA_dB", "sigma_LWA_dB")] + [
        (band_label(k), f"LW_{band_label(k)}_dB", f"sigma_LW_{band_label(k)}_dB") for k in bands]
    valid = emission[emission["valid"]]
    parts = []
    for name, col, scol in quantities:
        if col not in valid.columns:
            continue
        d = pd.DataFrame({"track_id": valid.track_id.to_numpy(),
                          "receiver": valid.receiver.to_numpy(),
                          "bin": np.floor(valid.emission_angle_deg.to_numpy() / w).astype(int),
                          "angle": valid.emission_angle_deg.to_numpy(),
                          "v": valid[col].to_numpy(float), "s2": valid[scol].to_numpy(float) ** 2})
        d = d[np.isfinite(d.v)]
        if d.empty:
            continue
        g = d.groupby(["track_id", "receiver", "bin"], sort=True).agg(
            angle_deg=("angle", "mean"), n=("v", "size"), LW_dB=("v", "mean"),
            std_dB=("v", "std"), s2=("s2", "mean")).reset_index()
        g["band"] = name
        parts.append(g)
    if not parts:
        return pd.DataFrame(columns=cols)
    out = pd.concat(parts, ignore_index=True)
    out["angle_lo_deg"] = out["bin"] * w
    out["angle_hi_deg"] = (out["bin"] + 1) * w
    out["sigma_dB"] = np.sqrt(out.pop("s2"))
    out["Lref_dB"] = out.LW_dB - ref
    return out[cols]
