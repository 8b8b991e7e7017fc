"""Fusion of per-site ray tracks into 3D trajectories (no file I/O here).

:func:`fuse_tracks` runs: association -> clock offsets -> per-epoch N-view triangulation
(:func:`skyfix.triangulate.triangulate`) with outlier rejection -> RTS smoothing.

Outliers: with three or more rays, a ray whose normalized residual squared exceeds the
chi-square(2) quantile ``1 - outlier_p`` is dropped (worst first) and the point re-solved;
an epoch whose total chi-square (``2 n - 3`` degrees of freedom) still fails is dropped
(with two rays this is the only test possible: which ray is wrong cannot be told).

Blobs that are not (only) the aircraft: before the clock fit, a ray whose blob is larger
than the object's physical extent seen from the other sites implies gets the excess in its
sigma, or is dropped when it is mostly something else (:func:`extent_consistency`); the
clocks are fitted again without runs of rays that the triangulation then rejects
(``_without_misclosed``); outliers are judged on the model sigmas, without the extent
term, which only weights the epochs kept. Measured on the demo survey (BENCHMARKS.md,
``## locate``): a site's blob that slid onto the treeline behind the departing aircraft.

Honest sigmas: each ray's sigma comes from its track's measured pixel noise through the lens
model. Per track, the median of the epochs' chi-square over its median under the model is a
variance factor; when it exceeds 1 (errors beyond the white pixel noise: calibration,
orientation, clock) all that track's ray sigmas are scaled up by its square root.
Interpolated rays keep the sigma of a raw sample although their variance is lower: that
compensates the correlation between neighbouring epochs that share raw samples, which a
smoother assuming independent measurements would otherwise turn into overconfidence.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field, replace

import numpy as np
import pandas as pd
from scipy.spatial.transform import Rotation
from scipy.stats import chi2 as chi2_dist

from skyfix.fuse.aspect import aspect_corrected_rays
from skyfix.fuse.associate import associate
from skyfix.fuse.config import FuseConfig
from skyfix.fuse.smooth import local_process_noise, rts_smooth
from skyfix.fuse.sync import (_aspect_sigma, estimate_clock_offsets,
                              estimate_group_offsets, group_epochs, sample_group)
from skyfix.fuse.tracks import RayTrack, merge_tracks
from skyfix.triangulate import (Triangulation, TriangulationFlag, orientation_jacobian,
                                 triangulate)

__all__ = ["FusedTrack", "FuseResult", "fuse_tracks", "triangulate_robust",
           "extent_consistency"]

log = logging.getLogger("skyfix.fuse")


@dataclass
class FusedTrack:
    """One located object. Arrays are over its kept epochs (reference clock)."""

    track_id: int
    members: dict[str, RayTrack]
    t_s: np.ndarray
    point_enu: np.ndarray          # per-epoch triangulation (E, 3)
    cov_enu: np.ndarray            # (E, 3, 3), with the variance factor applied
    n_rays: np.ndarray
    residual_deg: np.ndarray       # RMS ray residual of the epoch
    convergence_deg: np.ndarray
    p_enu: np.ndarray              # smoothed (or = point_enu without smoother)
    v_enu: np.ndarray
    cov_p: np.ndarray              # (E, 3, 3)
    cov_v: np.ndarray
    variance_factor: float
    q: float
    n_outlier_rays: int
    n_outlier_epochs: int
    aspect_model: str = "none"              # the aspect correction's silhouette ...
    aspect_length_m: float = float("nan")   # ... and its length fitted to the blobs (m)
    sigma_orientation_m: np.ndarray | None = None  # (E,) part of sigma_m from the cameras'
    #                                                stated orientation sigma (None: none)


@dataclass
class FuseResult:
    tracks: list[FusedTrack]
    offsets: pd.DataFrame
    pairs: pd.DataFrame
    association: pd.DataFrame
    site_names: list[str]
    sites_enu: np.ndarray
    n_site_tracks: dict = field(default_factory=dict)
    orientation_sigma_rad: np.ndarray | None = None  # (N, 3) as given to fuse_tracks
    log_records: list = field(default_factory=list)  # held while it was a trial fusion
    #                                                  (skyfix.fuse.orientation)


def triangulate_robust(origins, rays, sigma, valid, config: FuseConfig
                       ) -> tuple[Triangulation, np.ndarray, np.ndarray, np.ndarray]:
    """Triangulate epochs (E, N) dropping outlier rays; returns (tri, valid, chi2, epoch_ok)."""
    with np.errstate(invalid="ignore", divide="ignore"):
        return _triangulate_robust(origins, rays, sigma, valid, config)


def _triangulate_robust(origins, rays, sigma, valid, config):
    valid = valid.copy()
    rays = np.where(valid[..., None], rays, [0.0, 0.0, 1.0])
    sigma = np.where(valid, sigma, 1.0)
    ray_gate = chi2_dist.ppf(1 - config.outlier_p, 2)
    for _ in range(valid.shape[-1]):
        tri = triangulate(origins, rays, sigma, valid, min_convergence_deg=config.min_convergence_deg)
        c = np.where(valid, (tri.residuals_rad / sigma) ** 2, -1.0)
        c = np.nan_to_num(c, nan=-1.0)
        worst = np.argmax(c, axis=-1)
        cmax = np.take_along_axis(c, worst[:, None], -1)[:, 0]
        drop = (valid.sum(-1) >= 3) & (cmax > ray_gate)
        if not drop.any():
            break
        valid[np.flatnonzero(drop), worst[drop]] = False
    c = np.where(valid, (tri.residuals_rad / sigma) ** 2, 0.0)
    total = np.nan_to_num(c, nan=0.0).sum(-1)
    dof = np.maximum(2 * valid.sum(-1) - 3, 1)
    bad_flags = (TriangulationFlag.FEW_RAYS | TriangulationFlag.BEHIND_CAMERA
                 | TriangulationFlag.BELOW_GROUND | TriangulationFlag.ILL_CONDITIONED)
    ok = ((tri.flags & int(bad_flags)) == 0) & (valid.sum(-1) >= 2)
    ok &= chi2_dist.sf(total, dof) >= config.outlier_p
    return tri, valid, total, ok


def _correlated_cov(o, members, site_names, t, offsets, valid, rays, scale, cfg):
    """Covariance (E, 3, 3) of the points from the time-correlated part of the ray errors
    (an extended object's centroid wander): added to the smoothed covariance in full, since
    the smoother, which assumes white measurement errors, cannot average it away."""
    E, N = valid.shape
    sc = np.zeros((E, N))
    for k, name in enumerate(site_names):
        tr = members.get(name)
        if tr is not None:
            sc[:, k] = np.interp(t + offsets[k], tr.t_s, tr.sigma_corr_rad) * scale
    if not np.any(sc[valid] > 0):
        return np.zeros((E, 3, 3))
    v = valid & (sc > 0)
    # rays without a correlated part: weight them by a tiny sigma (they pin the point)
    sig = np.where(v, sc, 1e-3 * np.nanmax(np.where(valid, sc, np.nan)) + 1e-12)
    with np.errstate(invalid="ignore", divide="ignore"):
        tri = triangulate(o, np.where(valid[..., None], rays, [0.0, 0.0, 1.0]), sig, valid,
                          min_convergence_deg=0.0)
    return np.nan_to_num(tri.cov_enu)


def _ray_part_cov(o, rays, valid, sc):
    """Covariance (E, 3, 3) of the points from a part ``sc`` (E, N, rad) of the ray errors."""
    v = valid & (sc > 0)
    if not np.any(v):
        return np.zeros((len(rays), 3, 3))
    sig = np.where(v, sc, 1e-3 * np.nanmax(np.where(v, sc, np.nan)) + 1e-12)
    with np.errstate(invalid="ignore", divide="ignore"):
        tri = triangulate(o, np.where(valid[..., None], rays, [0.0, 0.0, 1.0]), sig, valid,
                          min_convergence_deg=0.0)
    return np.nan_to_num(tri.cov_enu)


def _common_cov(o, members, site_names, t, offsets, valid, X, fraction):
    """Covariance (E, 3, 3) of the body point the sites see, common to all of them: the
    silhouette centroid is not the aircraft's reference point, by ``fraction`` of its
    physical extent (blob extent x range) per axis. A common 3D offset moves the point,
    not the misclosure, and is not amplified along the lines of sight."""
    E, N = valid.shape
    ext = np.full((E, N), np.nan)
    for k, name in enumerate(site_names):
        tr = members.get(name)
        if tr is not None:
            e = np.interp(t + offsets[k], tr.t_s, tr.extent_rad)
            ext[:, k] = np.where(valid[:, k], e * np.linalg.norm(X - o[k], axis=-1), np.nan)
    with np.errstate(invalid="ignore"):
        s = fraction * np.nan_to_num(np.nanmean(ext, axis=-1))
    return (s ** 2)[:, None, None] * np.eye(3)


def _offset_derivative(o, members, site_names, t, offsets, k, sig, valid, X, cfg):
    """dX/d offset_k (E, 3), m/s: re-triangulating with site k's offset moved by 1 ms."""
    h = 1e-3
    off = offsets.copy()
    off[k] += h
    rays, _, v = sample_group(members, site_names, t, off, cfg.max_gap_s)
    v &= valid
    with np.errstate(invalid="ignore", divide="ignore"):
        tri = triangulate(o, np.where(v[..., None], rays, [0.0, 0.0, 1.0]),
                          np.where(v, sig, 1.0), v, min_convergence_deg=0.0)
    return np.nan_to_num((tri.point_enu - X) / h)


def _clock_cov(o, members, site_names, t, offsets, sigma_s, status, sig, valid, X, cfg):
    """Covariance (E, 3, 3) of the points from the clock offsets' uncertainty: dX/d offset_k
    (by re-triangulating with offset_k + h) times sigma_k^2, summed over the sites; sites
    whose offset could not be estimated get ``clock_prior_sigma_s`` (their NTP stamps).
    The error is common to all epochs, so it is added after (not inside) the smoother's
    white-noise measurement model would average it away: see fuse_tracks."""
    out = np.zeros((len(t), 3, 3))
    for k, st in enumerate(status):
        if st in ("estimated", "group"):
            sk = sigma_s[k]
        elif st in ("unobservable", "no_data"):
            sk = cfg.clock_prior_sigma_s   # the site's own stamps, as good as its NTP
        else:
            continue
        if not np.isfinite(sk) or sk <= 0:
            continue
        d = _offset_derivative(o, members, site_names, t, offsets, k, sig, valid, X, cfg)
        out += sk ** 2 * d[:, :, None] * d[:, None, :]
    return out


def _orientation_cov(o, m, cm, site_names, t, offsets, rays, sig, valid, X, ori, cfg,
                     offsets_df, n_groups):
    """Covariance (E, 3, 3) of the points from the cameras' orientation sigmas ``ori``
    (N, 3, rad about east, north, up), and its part of sigma_m (E,).

    Per site and axis, the response to a one-sigma turn: the triangulation's own
    (:func:`skyfix.triangulate.orientation_jacobian`, offsets held) plus that of the
    group's fitted offsets, which take up part of a turn as a time shift (a heading error
    along the flight direction looks like a clock offset): the offsets refitted with that
    site's rays turned by one sigma (a secant: the fit's tolerance rules out a tiny step;
    the survey-wide clock fit held) times dX/d offset. Rotations of different sites and
    axes are independent."""
    G = np.nan_to_num(orientation_jacobian(o, rays, X, sig, valid=valid)) * ori[None, :, :, None]
    if cfg.estimate_clock_offsets:
        dX = {}
        for k, j in zip(*np.nonzero(ori > 0)):
            name = site_names[k]
            if name not in cm:
                continue
            R = Rotation.from_rotvec(ori[k, j] * np.eye(3)[j])
            turned = {**cm, name: replace(cm[name], rays_enu=R.apply(cm[name].rays_enu))}
            d_off = estimate_group_offsets(turned, site_names, o, cfg, offsets_df,
                                           n_groups)[0] - offsets   # (N,) s per one sigma
            for kk in np.flatnonzero(np.isfinite(d_off) & (np.abs(d_off) > 1e-7)):
                if kk not in dX:
                    dX[kk] = _offset_derivative(o, m, site_names, t, offsets, kk, sig, valid,
                                                X, cfg)
                G[:, k, j, :] += d_off[kk] * dX[kk]
    C = np.einsum("enji,enjk->eik", G, G)
    return C, np.sqrt(np.trace(C, axis1=-2, axis2=-1))


def _drop_ground_objects(members, site_names, o, cfg):
    """Groups that are a stationary object near the ground (median height above the lowest
    site below ``ground_height_m`` and median speed below ``ground_speed_mps``)."""
    keep, dropped = [], []
    zero = np.zeros(len(site_names))
    for m in members:
        t = group_epochs(m, site_names, zero, 0.5, cfg.max_gap_s)
        if len(t) < 3:
            keep.append(m)
            continue
        rays, sig, valid = sample_group(m, site_names, t, zero, cfg.max_gap_s)
        with np.errstate(invalid="ignore", divide="ignore"):
            tri = triangulate(o, np.where(valid[..., None], rays, [0.0, 0.0, 1.0]),
                              np.where(valid, sig, 1.0), valid, min_convergence_deg=0.0)
        X = tri.point_enu
        bad = int(TriangulationFlag.BEHIND_CAMERA | TriangulationFlag.BELOW_GROUND)
        ok = np.isfinite(X).all(-1) & ((tri.flags & bad) == 0)
        if ok.mean() < 0.5:
            log.warning("dropping a group of tracks (sites %s) whose rays meet behind a camera "
                        "or below ground at most epochs", "+".join(sorted(m)))
            dropped.append(m)
            continue
        if ok.sum() < 3:
            keep.append(m)
            continue
        h = np.median(X[ok, 2]) - o[:, 2].min()
        # net speed between the first and last quarters (robust to the noise of far points)
        Xo, to = X[ok], t[ok]
        q = max(1, len(to) // 4)
        dt = np.median(to[-q:]) - np.median(to[:q])
        speed = (np.linalg.norm(np.median(Xo[-q:], axis=0) - np.median(Xo[:q], axis=0)) / dt
                 if dt > 0 else 0.0)
        log.debug("group %s: median height %.1f m, speed %.1f m/s", "+".join(sorted(m)), h, speed)
        if h < cfg.ground_height_m and speed < cfg.ground_speed_mps:
            log.warning("dropping a located object %.1f m high moving at %.1f m/s (sites %s): "
                        "a ground object, not a flight", h, speed, "+".join(sorted(m)))
            dropped.append(m)
        else:
            keep.append(m)
    return keep, dropped


def extent_consistency(members: dict[str, RayTrack], site_names: list[str], sites_enu,
                       config: FuseConfig) -> dict[str, RayTrack]:
    """The group's tracks with the sigma of rays whose blob is too large inflated.

    The same object seen from two sites has about one physical extent: the blob's angular
    extent times its range. Where one site's blob is much larger than the others' imply at
    its range (merged with clutter behind it, a smeared close pass, a held blob that stays
    when the object has gone), its centroid may be anywhere in the excess: each ray of site
    k gets ``extent_excess_fraction * max(0, ext_k - tol * L_ref / r_k - tol_px * px_k)``
    (rad) added to its sigma, ``L_ref`` being the median physical extent of the other
    sites' rays at that time, ``r_k`` the range from a first triangulation at the site's
    own sample times (clock offsets ignored: tens of ms move the range by metres, the ratio
    not at all). The added part is kept in ``sigma_extent_rad`` (the smoother weights it
    as time-correlated). Samples whose blob exceeds ``extent_reject_ratio`` x the
    expected extent (+ the pixel tolerance) are dropped: such a blob is mostly something
    else. Groups of one site, tracks without extents, or a fraction of 0 are returned as
    they are.
    """
    frac = config.extent_excess_fraction
    if frac <= 0 or len(members) < 2:
        return members
    o = np.asarray(sites_enu, float)
    zero = np.zeros(len(site_names))
    out = dict(members)
    bad = int(TriangulationFlag.BEHIND_CAMERA | TriangulationFlag.BELOW_GROUND)
    for name, tr in members.items():
        if not np.any(tr.extent_rad > 0):
            continue
        k = site_names.index(name)
        t = tr.t_s
        rays, sig, valid = sample_group(members, site_names, t, zero, config.max_gap_s)
        if not (valid.sum(-1) >= 2).any():
            continue
        with np.errstate(invalid="ignore", divide="ignore"):
            tri = triangulate(o, np.where(valid[..., None], rays, [0.0, 0.0, 1.0]),
                              np.where(valid, sig, 1.0), valid, min_convergence_deg=0.0)
            X = tri.point_enu
            ok = (np.isfinite(X).all(-1) & ((tri.flags & bad) == 0) & (valid.sum(-1) >= 2))
            r = np.linalg.norm(X[:, None, :] - o[None], axis=-1)          # (E, N)
            L = np.full(valid.shape, np.nan)
            for j, other in enumerate(site_names):
                if other in members and j != k:
                    ext = np.interp(t, members[other].t_s, members[other].extent_rad)
                    L[:, j] = np.where(valid[:, j] & (ext > 0), ext * r[:, j], np.nan)
            has = np.isfinite(L).any(-1) & ok
            L_ref = np.nanmedian(np.where(has[:, None], L, 0.0), axis=-1)
            expected = L_ref / r[:, k]
            tol = config.extent_tolerance_px * tr.px_rad
            excess = tr.extent_rad - config.extent_ratio_tolerance * expected - tol
            reject = has & (config.extent_reject_ratio > 0) & (
                tr.extent_rad > config.extent_reject_ratio * expected + tol)
        s_ext = np.where(has & np.isfinite(excess), frac * np.clip(excess, 0.0, None), 0.0)
        if not np.any(s_ext > 0):
            continue
        keep = ~reject if (~reject).sum() >= 2 else np.ones(len(t), bool)
        out[name] = RayTrack(tr.site, tr.track_id, tr.t_s[keep], tr.rays_enu[keep],
                             np.hypot(tr.sigma_rad, s_ext)[keep], tr.sigma_corr_rad[keep],
                             tr.extent_rad[keep], tr.px_rad[keep],
                             np.hypot(tr.sigma_extent_rad, s_ext)[keep], tr.area_px[keep],
                             tr.camera)
        log.debug("site %s track %s: %d of %d rays' blobs larger than the other sites "
                  "imply (sigma raised by up to %.2f deg), %d dropped", name, tr.track_id,
                  int((s_ext > 0).sum()), len(t), np.degrees(s_ext.max()),
                  int((~keep).sum()))
    return out


def _site_part(members, site_names, t, offsets, attr):
    """A per-sample attribute of each site's track (E, N) at reference times ``t``."""
    out = np.zeros((len(t), len(site_names)))
    for k, name in enumerate(site_names):
        tr = members.get(name)
        if tr is not None:
            out[:, k] = np.interp(t + offsets[k], tr.t_s, getattr(tr, attr))
    return out


def _ml_process_noise(t, X, R, k_corr: float, grid) -> tuple:
    """The process noise density of highest innovation likelihood, judged on epochs one
    correlation time apart (``k_corr`` epochs) with their full covariance ``R``.

    The likelihood assumes independent measurement errors; a centroid error correlated over
    ``k_corr`` epochs looks like motion at the full rate and pulls ``q`` up (less smoothing,
    measured: 0.25 -> 0.79 m within 500 m on atsugi). At one epoch per correlation time the
    errors are about independent. Falls back to the full grid with few epochs."""
    stride = max(1, int(round(k_corr)))
    if len(grid) < 2 or stride <= 1 or len(t) // stride < 8:
        return tuple(grid)
    best = None
    for phase in range(0, stride, max(1, stride // 4)):
        sl = slice(phase, None, stride)
        if len(t[sl]) < 8:
            continue
        ll = rts_smooth(t[sl], X[sl], R[sl], grid).loglik
        best = ll if best is None else best + ll
    if best is None:
        return tuple(grid)
    return (float(np.asarray(grid, float)[int(np.argmax(best))]),)


def _segments(t: np.ndarray, gap_s: float):
    cuts = np.flatnonzero(np.diff(t) > gap_s) + 1
    return list(zip(np.concatenate([[0], cuts]), np.concatenate([cuts, [len(t)]])))


HOVER_SPEED_MPS = 10.0   # a located object slower than this hovers (see _without_occlusion)


def _without_occlusion(tr: RayTrack) -> RayTrack:
    """The track without its partly-hidden / extent-consistency sigma (``sigma_extent_rad``).

    For a hovering object: detect's occlusion test assumes a moving object (static
    structure next to it does not change), so a hover's own unchanged parts (a rotor disk)
    read as structure and every blob is flagged; with its whole extent as sigma, the
    smoother then trusts its motion model over rays good to a fraction of a metre."""
    rest = np.sqrt(np.clip(tr.sigma_rad ** 2 - tr.sigma_extent_rad ** 2, 0, None))
    return replace(tr, sigma_rad=np.maximum(rest, 1e-9),
                   sigma_extent_rad=np.zeros_like(rest))


def _model_copy(tr: RayTrack) -> RayTrack:
    """The track with only the white part of its ray sigmas: without the centroid wander
    (``sigma_corr_rad``) and without the extent-consistency term."""
    white = np.sqrt(np.clip(tr.sigma_rad ** 2 - tr.sigma_corr_rad ** 2
                            - tr.sigma_extent_rad ** 2, 0, None))
    return RayTrack(tr.site, tr.track_id, tr.t_s, tr.rays_enu, np.maximum(white, 1e-9),
                    np.zeros_like(white), tr.extent_rad, tr.px_rad, area_px=tr.area_px,
                    camera=tr.camera)


def _epoch_triangulation(m, site_names, o, offsets, cfg):
    """Sample a group on common epochs and triangulate them with outlier rejection and the
    track's variance factor. Returns (t, step, rays, sig, valid, diff, tri, vout, total,
    ok, F), ``diff`` (E, N) being the slowly varying part of the ray sigmas (aspect and
    extent terms), or None with fewer than ``min_fused_epochs`` epochs.

    Outliers are judged on the rays' model sigmas (white noise, aspect term), not on the
    extent-consistency term: that term says a blob's centroid is unreliable, it does not
    make a ray that misses the others by many sigma consistent. The kept epochs are then
    triangulated with it."""
    step = cfg.epoch_step_s or float(np.median(np.concatenate(
        [np.diff(tr.t_s) for tr in m.values() if len(tr) > 1])))
    t = group_epochs(m, site_names, offsets, step, cfg.max_gap_s)
    if len(t) < cfg.min_fused_epochs:
        return None
    diff = None
    s_ext = np.zeros((len(t), len(site_names)))
    if cfg.wander_common:
        # rays: their white noise and the differential (aspect) part of the centroid
        # error; the common part is a 3D covariance of the point (_common_cov)
        mw = {s_: _model_copy(tr) for s_, tr in m.items()}
        rays, sig, valid = sample_group(mw, site_names, t, offsets, cfg.max_gap_s)
        diff = _aspect_sigma(mw, site_names, t, offsets, rays, valid,
                             cfg.clock_aspect_fraction)
        sig = np.hypot(sig, diff)
        s_ext = np.where(valid, _site_part(m, site_names, t, offsets, "sigma_extent_rad"), 0.0)
    else:
        rays, sig, valid = sample_group(m, site_names, t, offsets, cfg.max_gap_s)
    tri, vout, total, ok = triangulate_robust(o, rays, sig, valid, cfg)
    F = 1.0
    if cfg.inflate_from_residuals:
        n = vout.sum(-1)
        sel = ok & (n >= 2)
        if sel.sum() >= 5:
            F = max(float(np.median(total[sel] / chi2_dist.ppf(0.5, 2 * n[sel] - 3))), 1.0)
        if F > 1.0:
            sig = sig * np.sqrt(F)
            tri, vout, total, ok = triangulate_robust(o, rays, sig, valid, cfg)
    if np.any(s_ext > 0):
        # the extent part is as slowly varying as the aspect part: both go into the
        # correlated covariance (diff), and into the kept epochs' triangulation
        sig = np.hypot(sig, s_ext * np.sqrt(F))
        diff = np.hypot(diff, s_ext)
        with np.errstate(invalid="ignore", divide="ignore"):
            tri = triangulate(o, np.where(vout[..., None], rays, [0.0, 0.0, 1.0]),
                              np.where(vout, sig, 1.0), vout,
                              min_convergence_deg=cfg.min_convergence_deg)
    return t, step, rays, sig, valid, diff, tri, vout, total, ok, F


def _without_misclosed(m, site_names, o, offsets, cfg):
    """The group's tracks without the samples behind rays that the triangulation rejects
    (a ray dropped as an outlier, or every ray of an epoch whose misclosure fails the
    chi-square test), for the clock fits. A blob merged with clutter for a second or two
    misses the other sites' rays by many sigma; the clock fit, whose robust loss copes
    with single outliers, would otherwise bend the offset to close such a run part-way.
    Only runs lasting ``clock_refit_min_run_s`` are removed, and nothing when a site would
    lose more than ``clock_refit_max_fraction`` of its samples (then the misclosure is
    systematic: a camera's orientation, not a transient blob). Returns (members, number of
    samples removed)."""
    ep = _epoch_triangulation(m, site_names, o, offsets, cfg)
    if ep is None:
        return m, 0
    t, step, _, _, valid, _, _, vout, _, ok, _ = ep
    bad = valid & (~vout | ~ok[:, None])
    # single outliers the clock fit's robust loss handles; runs of them bend it
    bad = np.column_stack([_long_runs(t, bad[:, k], cfg.clock_refit_min_run_s)
                           for k in range(bad.shape[1])])
    out, n_removed = dict(m), 0
    for k, name in enumerate(site_names):
        tr = m.get(name)
        if tr is None or not bad[:, k].any():
            continue
        tb = t[bad[:, k]] + offsets[k]            # this site's clock
        i = np.searchsorted(tb, tr.t_s)
        near = np.minimum(np.abs(tr.t_s - tb[np.clip(i, 0, len(tb) - 1)]),
                          np.abs(tr.t_s - tb[np.clip(i - 1, 0, len(tb) - 1)]))
        drop = near < 0.75 * step                  # the samples those epochs interpolate
        if drop.mean() > cfg.clock_refit_max_fraction:
            # misclosed at a large part of the track: a systematic error (a camera's
            # orientation, a wrong association), not a blob on clutter: left as it is
            return m, 0
        if not drop.any() or (~drop).sum() < 2:
            continue
        keep = ~drop
        out[name] = tr.subset(keep)
        n_removed += int(drop.sum())
    return out, n_removed


def _long_runs(t, flag, min_s):
    """``flag`` (E,) kept only in runs of flagged epochs spanning at least ``min_s``
    (unflagged gaps of up to a tenth of ``min_s``, at least 2.5 epoch steps, are bridged)."""
    out = np.zeros(len(t), bool)
    idx = np.flatnonzero(flag)
    if not len(idx):
        return out
    bridge = max(0.1 * min_s, 2.5 * float(np.median(np.diff(t)))) if len(t) > 1 else 0.0
    cuts = np.flatnonzero(np.diff(t[idx]) > bridge) + 1
    for run in np.split(idx, cuts):
        if t[run[-1]] - t[run[0]] >= min_s:
            out[run[0]:run[-1] + 1] = flag[run[0]:run[-1] + 1]
    return out


def fuse_tracks(tracks: list[RayTrack], site_names: list[str], sites_enu,
                config: FuseConfig | None = None,
                orientation_sigma_rad: np.ndarray | None = None) -> FuseResult:
    """Associate, synchronize, triangulate and smooth per-site ray tracks.

    With ``config.aspect_model`` set, a second pass moves every ray of a located object from
    its seen centroid onto the reference point (:mod:`skyfix.fuse.aspect`, from the first
    pass's positions and velocities) and fits clocks, triangulates and smooths again.

    Parameters
    ----------
    tracks : ray tracks of all sites (site clock stamps)
    site_names : the survey's site names, in order; ``sites_enu`` (N, 3) their ENU positions
    config : FuseConfig (defaults if None)
    orientation_sigma_rad : (N, 3) per site, 1-sigma (rad) of its camera's rotation about
        east, north and up (:meth:`skyfix.camera.Camera.orientation_sigma_rad`); the position
        error it implies is added to every point's covariance (None: zero)
    """
    cfg = config or FuseConfig()
    o = np.asarray(sites_enu, float)
    ori = (np.zeros((len(site_names), 3)) if orientation_sigma_rad is None
           else np.asarray(orientation_sigma_rad, float))
    if ori.shape != (len(site_names), 3):
        raise ValueError(f"orientation_sigma_rad must be ({len(site_names)}, 3), got {ori.shape}")
    site_pos = {n: o[k] for k, n in enumerate(site_names)}
    groups, pairs = associate(tracks, site_pos, cfg)
    members = []
    for g in groups:
        by_site: dict[str, list[RayTrack]] = {}
        for k in g:
            by_site.setdefault(tracks[k].site, []).append(tracks[k])
        members.append({s: merge_tracks(sorted(p, key=lambda r: r.t_start_s))
                        for s, p in by_site.items()})
    members, dropped = _drop_ground_objects(members, site_names, o, cfg)
    members = [extent_consistency(m, site_names, o, cfg) for m in members]
    # a second (aspect) pass repeats the first's messages about groups it cannot locate
    # a first pass before the aspect correction only sets the views: no orientation term
    ori1 = ori if cfg.aspect_model == "none" else 0 * ori
    quiet1 = cfg.aspect_model != "none"
    located, offsets_df = _fuse_members(members, site_names, o, cfg, ori1, quiet=quiet1)
    stitched = _stitch(members, located, cfg)
    if stitched is not None:
        members = stitched
        located, offsets_df = _fuse_members(members, site_names, o, cfg, ori1, quiet=quiet1)
    # a group the first pass locates hovering: its rays without the occlusion sigma
    slow = [f is not None and np.nanmedian(np.linalg.norm(f[0].v_enu, axis=-1))
            < HOVER_SPEED_MPS for f in located]
    if any(slow):
        members = [{s: _without_occlusion(tr) for s, tr in m.items()} if sl else m
                   for m, sl in zip(members, slow)]
        if cfg.aspect_model == "none":
            located, offsets_df = _fuse_members(members, site_names, o, cfg, ori)
    if cfg.aspect_model != "none":
        # one pass: the located track only sets the views; measured on five atsugi seeds, a
        # second iteration moved the result by about its scatter, not towards the truth
        fixed = [(m, float("nan")) if f is None else
                 _aspect_corrected(m, f[0], site_names, o, f[1], cfg)
                 for m, f in zip(members, located)]
        members = [m for m, _ in fixed]
        located, offsets_df = _fuse_members(members, site_names, o, cfg, ori)
        for (_, length_m), f in zip(fixed, located):
            if f is not None and np.isfinite(length_m):
                f[0].aspect_model, f[0].aspect_length_m = cfg.aspect_model, length_m
    clock_offsets = offsets_df["offset_s"].to_numpy(float)
    fused: list[FusedTrack] = []
    assoc_rows = []
    for m, f in zip(members, located):
        if f is None:
            continue
        ft, offsets = f
        ft.track_id = tid = len(fused) + 1
        fused.append(ft)
        for s, tr in m.items():
            ids = tr.track_id if isinstance(tr.track_id, tuple) else (tr.track_id,)
            for i in ids:
                k = site_names.index(s)
                assoc_rows.append({"track_id": tid, "site": s, "site_track_id": int(i),
                                   "t_start_unix_s": tr.t_start_s, "t_end_unix_s": tr.t_end_s,
                                   "n_detections": len(tr), "offset_s": offsets[k],
                                   "apparent_lag_s": offsets[k] - clock_offsets[k]})
    assoc = pd.DataFrame(assoc_rows, columns=["track_id", "site", "site_track_id",
                                              "t_start_unix_s", "t_end_unix_s", "n_detections",
                                              "offset_s", "apparent_lag_s"])
    counts = {n: sum(1 for tr in tracks if tr.site == n) for n in site_names}
    return FuseResult(fused, offsets_df, pairs, assoc, list(site_names), o, counts,
                      None if orientation_sigma_rad is None else ori)


STITCH_SPEED_RATIO = 0.7   # two stitched tracks' speeds agree within this factor (both ways)
STITCH_ANGLE_DEG = 20.0    # ... and their directions within this angle


def _joins(a: FusedTrack, b: FusedTrack, cfg) -> bool:
    """Whether located track ``b`` continues ``a`` (see ``FuseConfig.stitch_gap_s``)."""
    ta, tb = a.t_s, b.t_s
    gap = tb[0] - ta[-1]
    if not (0.0 <= gap <= cfg.stitch_gap_s):
        return False
    pa, va, pb, vb = a.p_enu[-1], a.v_enu[-1], b.p_enu[0], b.v_enu[0]
    if not (np.isfinite(pa).all() and np.isfinite(va).all() and np.isfinite(pb).all()
            and np.isfinite(vb).all()):
        return False
    sa, sb = float(np.linalg.norm(va)), float(np.linalg.norm(vb))
    if sa <= 0 or sb <= 0 or not STITCH_SPEED_RATIO <= sb / sa <= 1 / STITCH_SPEED_RATIO:
        return False
    if va @ vb < np.cos(np.radians(STITCH_ANGLE_DEG)) * sa * sb:
        return False
    miss = float(np.linalg.norm(pa + va * gap - pb))
    sig = float(np.sqrt(np.trace(a.cov_p[-1]) + np.trace(b.cov_p[0])))
    return miss <= max(cfg.stitch_distance_m, 3.0 * sig)


def _stitch(members, located, cfg):
    """Groups whose located tracks continue one another (:func:`_joins`) merged into one
    (their site tracks joined per site, in time order), or None when none are. A site
    whose tracks of the two groups overlap in time keeps them apart: not one object."""
    if cfg.stitch_gap_s <= 0:
        return None
    idx = [i for i, f in enumerate(located) if f is not None and len(f[0].t_s)]
    idx.sort(key=lambda i: located[i][0].t_s[0])
    nxt = {}
    for a_i in idx:
        fa = located[a_i][0]
        best = None
        for b_i in idx:
            if b_i == a_i or b_i in nxt.values():
                continue
            fb = located[b_i][0]
            if not _joins(fa, fb, cfg):
                continue
            ma, mb = members[a_i], members[b_i]
            if any(ma[s].t_s[-1] >= mb[s].t_s[0] for s in set(ma) & set(mb)):
                continue
            if best is None or fb.t_s[0] < located[best][0].t_s[0]:
                best = b_i
        if best is not None:
            nxt[a_i] = best
    if not nxt:
        return None
    heads = [i for i in idx if i not in nxt.values()]
    out, used = [], set()
    for h in heads:
        chain = [h]
        while chain[-1] in nxt:
            chain.append(nxt[chain[-1]])
        used.update(chain)
        by_site: dict[str, list[RayTrack]] = {}
        for i in chain:
            for s, tr in members[i].items():
                by_site.setdefault(s, []).append(tr)
        m = {s: merge_tracks(sorted(parts, key=lambda r: r.t_start_s))
             for s, parts in by_site.items()}
        out.append(m)
        log.info("fuse: %d located tracks continue one another: fused as one (sites %s)",
                 len(chain), "+".join(sorted(m)))
    # groups not located (or empty) stay as they were
    out += [members[i] for i in range(len(members)) if i not in used]
    return out


def _aspect_corrected(m, ft: FusedTrack, site_names, o, offsets, cfg
                      ) -> tuple[dict[str, RayTrack], float]:
    """The group's tracks with their rays moved onto the reference point (see
    :mod:`skyfix.fuse.aspect`), from the located track ``ft``, and the aircraft length
    measured (NaN: not corrected). Samples more than ``max_gap_s`` outside the located
    epochs keep their rays."""
    t, P, V = ft.t_s, ft.p_enu, ft.v_enu
    ok = np.isfinite(P).all(-1) & np.isfinite(V).all(-1)
    if ok.sum() < 2:
        return m, float("nan")
    t, P, V = t[ok], P[ok], V[ok]
    names = list(m)
    at = []
    for name in names:
        tq = m[name].t_s - offsets[site_names.index(name)]      # reference clock
        tc = np.clip(tq, t[0], t[-1])
        Vq = np.stack([np.interp(tc, t, V[:, c]) for c in range(3)], -1)
        Pq = np.stack([np.interp(tc, t, P[:, c]) for c in range(3)], -1) + Vq * (tq - tc)[:, None]
        at.append((Pq, Vq, (tq >= t[0] - cfg.max_gap_s) & (tq <= t[-1] + cfg.max_gap_s)))
    rays, length_m = aspect_corrected_rays(
        cfg.aspect_model, [m[n] for n in names], [o[site_names.index(n)] for n in names],
        [a[0] for a in at], [a[1] for a in at], [a[2] for a in at])
    if not np.isfinite(length_m):
        return m, length_m
    log.debug("aspect correction (%s model): length %.1f m from the blobs", cfg.aspect_model,
              length_m)
    return {n: m[n].with_rays(r) for n, r in zip(names, rays)}, length_m


def _fuse_members(members, site_names, o, cfg, ori, quiet: bool = False):
    """Clock offsets, then each group triangulated and smoothed. Returns ([(FusedTrack,
    offsets (N,)) or None per group], offsets table). ``quiet``: messages at debug level."""
    say = log.debug if quiet else log.info
    offsets_df = estimate_clock_offsets(members, site_names, o, cfg)
    n_groups = np.array([sum(1 for m in members if n in m and len(m) >= 2)
                         for n in site_names])
    clean = members
    if cfg.clock_refit_without_outliers and cfg.estimate_clock_offsets:
        # refit the clocks on the rays the triangulation keeps (see _without_misclosed)
        clean, removed = [], 0
        for m in members:
            off0 = estimate_group_offsets(m, site_names, o, cfg, offsets_df, n_groups)[0]
            cm, nr = _without_misclosed(m, site_names, o, off0, cfg)
            clean.append(cm)
            removed += nr
        if removed:
            say("clock fit again without %d misclosed ray samples", removed)
            offsets_df = estimate_clock_offsets(clean, site_names, o, cfg)
    located = [_fuse_group(m, cm, site_names, o, cfg, offsets_df, n_groups, ori, quiet)
               for m, cm in zip(members, clean)]
    return located, offsets_df


def _fuse_group(m, cm, site_names, o, cfg, offsets_df, n_groups, ori, quiet: bool = False):
    """One group: its offsets, epochs, triangulation and smoothing. Returns (FusedTrack with
    track_id 0, offsets (N,)), or None when it cannot be located (a warning, at debug level
    when ``quiet``). ``ori`` (N, 3): the cameras' orientation 1-sigma (rad)."""
    warn = log.debug if quiet else log.warning
    # the shift that closes this object's rays: clock + its apparent (aspect) lag
    offsets, off_sigma, off_status = estimate_group_offsets(cm, site_names, o, cfg,
                                                            offsets_df, n_groups)
    ep = _epoch_triangulation(m, site_names, o, offsets, cfg)
    if ep is None:
        warn("a matched group of tracks (sites %s) has no common epochs: not located",
             "+".join(sorted(m)))
        return None
    t, step, rays, sig, valid, diff, tri, vout, total, ok, F = ep
    n_out_rays = int((valid & ~vout).sum())
    tri_valid = vout
    n_out_epochs = int((~ok).sum())
    keep = ok
    if keep.sum() < cfg.min_fused_epochs:
        with np.errstate(invalid="ignore"):
            conv = float(np.nanmedian(np.where(np.isfinite(tri.convergence_deg),
                                               tri.convergence_deg, np.nan)))
        warn("a matched group of tracks (sites %s) triangulates at %d of %d epochs "
             "(fewer than min_fused_epochs %d; median ray convergence %.2f deg, "
             "min_convergence_deg %.2f: too far for the sites' baselines?): not "
             "located", "+".join(sorted(m)), int(keep.sum()), len(t),
             cfg.min_fused_epochs, conv, cfg.min_convergence_deg)
        return None
    tk = t[keep]
    X = tri.point_enu[keep]
    C = tri.cov_enu[keep]
    if cfg.wander_common:
        Cc = _common_cov(o, m, site_names, tk, offsets, vout[keep], X,
                         cfg.sigma_size_fraction)
        Ccorr = _ray_part_cov(o, rays[keep], vout[keep], diff[keep] * np.sqrt(F)) + Cc
        # misclosure beyond the rays' model (F > 1: per-site centroid or calibration
        # errors) is taken as slowly varying too, like the wander
        Ccorr = Ccorr + (1.0 - 1.0 / F) * C
        C = C + Cc
    else:
        Ccorr = _correlated_cov(o, m, site_names, tk, offsets, vout[keep], rays[keep],
                                np.sqrt(F), cfg)
    # errors shared by the whole track (the clocks, the cameras' orientation): added after
    # the smoother, which would average them away as white noise
    Cbias = _clock_cov(o, m, site_names, tk, offsets, off_sigma, off_status, sig[keep],
                       vout[keep], X, cfg)
    sig_ori = None
    if np.any(ori > 0):
        Cori, sig_ori = _orientation_cov(o, m, cm, site_names, tk, offsets, rays[keep],
                                         sig[keep], vout[keep], X, ori, cfg, offsets_df,
                                         n_groups)
        Cbias = Cbias + Cori
    res = tri.residuals_rad[keep]
    nr = tri_valid[keep].sum(-1)
    rms = np.degrees(np.sqrt(np.nanmean(np.where(tri_valid[keep], res, np.nan) ** 2, axis=-1)))
    P = np.empty((len(tk), 6, 6))
    pos, vel = X.copy(), np.full_like(X, np.nan)
    q_used = float("nan")
    if cfg.smoother == "rts":
        # the smoother takes its measurements as independent: the time-correlated part
        # of their error (centroid wander) enters with its variance times the number of
        # epochs it spans (``corr_time_s / step``), so that a run of epochs sharing one
        # error counts as one measurement of it, not as many
        k_corr = max(1.0, cfg.corr_time_s / step)
        Cm = C + (k_corr - 1.0) * Ccorr
        for a, b in _segments(tk, cfg.split_gap_s):
            if cfg.process_noise_window_s > 0:
                # per epoch, from the innovations within the window around it
                stride = int(round(k_corr))
                Rl = C[a:b] + Ccorr[a:b] if stride > 1 and (b - a) // stride >= 8 else Cm[a:b]
                qe = local_process_noise(tk[a:b], X[a:b], Rl, cfg.process_noise_grid,
                                         cfg.process_noise_window_s, stride)
                sm = rts_smooth(tk[a:b], X[a:b], Cm[a:b], q_epoch=qe,
                                robust=cfg.smoother_robust)
            else:
                grid = _ml_process_noise(tk[a:b], X[a:b], C[a:b] + Ccorr[a:b], k_corr,
                                         cfg.process_noise_grid)
                sm = rts_smooth(tk[a:b], X[a:b], Cm[a:b], grid)
            pos[a:b], vel[a:b], P[a:b] = sm.p_enu, sm.v_enu, sm.cov
            q_used = sm.q if not np.isfinite(q_used) else max(q_used, sm.q)
        # the correlated part: in the smoother's measurements (corr_time_s > 0), else
        # added in full (as if one error were shared by the whole track)
        P[:, :3, :3] += Cbias + (Ccorr if k_corr <= 1.0 else 0.0)
    else:
        P[:] = np.nan
        P[:, :3, :3] = C + Cbias
    ft = FusedTrack(0, m, tk, X, C + Cbias, nr, rms, tri.convergence_deg[keep], pos, vel,
                    P[:, :3, :3], P[:, 3:, 3:], F, q_used, n_out_rays, n_out_epochs,
                    sigma_orientation_m=sig_ori)
    return ft, offsets
