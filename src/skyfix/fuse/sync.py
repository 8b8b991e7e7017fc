"""Time synchronization: sample ray tracks on common epochs and estimate clock offsets.

Convention (the simulator's too): a site's stamp = reference time + ``offset_s``. The
reference is one site (offset 0 by definition; the first site unless configured) or
``"mean"`` (offsets sum to zero over the sites that were estimated).

The offsets are those that minimize the angle between every ray and the triangulated point
of its epoch, over all associated tracks (robust soft-L1 Gauss-Newton after a coarse scan per
site). A clock error moves a ray along the aircraft's angular motion;
only the part of that motion out of the plane holding the baseline and the aircraft shows as
a residual, so an aircraft flying exactly along the line of two sites leaves the offset
unobservable. The uncertainty reported is the larger of the Gauss-Newton one (scaled by the
residual variance) and a block jackknife over time, which also covers correlated errors,
with the fit's response to a constant cross-track centroid offset at each site
(``sigma_cross_s``: what a jackknife cannot see, large where the motion stays near the
epipolar planes) in quadrature; an offset whose sigma exceeds ``clock_max_sigma_s`` is
reported but not applied (status ``unobservable``), keeping the sites' own NTP stamps.
"""

from __future__ import annotations

import logging
from dataclasses import replace

import numpy as np
import pandas as pd

from skyfix.fuse.config import FuseConfig
from skyfix.fuse.tracks import RayTrack
from skyfix.triangulate import triangulate

__all__ = ["sample_group", "group_epochs", "estimate_clock_offsets", "estimate_group_offsets",
           "aspect_sigma_s", "ray_residual_vectors"]

log = logging.getLogger("skyfix.fuse")


def sample_group(members: dict[str, RayTrack], site_names: list[str], t_ref_s: np.ndarray,
                 offsets_s: np.ndarray, max_gap_s: float, method: str = "akima"):
    """Rays (E, N, 3), sigma_rad (E, N), valid (E, N) of a group at reference times (E,).

    Site k is sampled at its own clock time ``t_ref_s + offsets_s[k]``; sites not in the
    group are invalid.
    """
    E, N = len(t_ref_s), len(site_names)
    rays = np.full((E, N, 3), np.nan)
    sig = np.full((E, N), np.nan)
    valid = np.zeros((E, N), bool)
    for k, name in enumerate(site_names):
        tr = members.get(name)
        if tr is None:
            continue
        rays[:, k], sig[:, k], valid[:, k] = tr.sample(t_ref_s + offsets_s[k], max_gap_s, method)
    return rays, sig, valid


def group_epochs(members: dict[str, RayTrack], site_names: list[str], offsets_s: np.ndarray,
                 step_s: float, max_gap_s: float) -> np.ndarray:
    """Reference-clock epochs on a uniform grid of ``step_s`` where >= 2 sites see the group."""
    idx = {n: k for k, n in enumerate(site_names)}
    t0 = min(tr.t_start_s - offsets_s[idx[s]] for s, tr in members.items())
    t1 = max(tr.t_end_s - offsets_s[idx[s]] for s, tr in members.items())
    t = t0 + step_s * np.arange(int(np.floor((t1 - t0) / step_s)) + 1)
    _, _, valid = sample_group(members, site_names, t, offsets_s, max_gap_s)
    return t[valid.sum(-1) >= 2]


def ray_residual_vectors(point_enu, origins_enu, rays_enu, sigma_rad, valid) -> np.ndarray:
    """Normalized residual vectors (E, N, 3): ``ray x unit(point - origin) / sigma`` (0 where
    invalid). Their norm is sin(residual angle) / sigma; smooth in the inputs."""
    v = point_enu[..., None, :] - origins_enu
    u = v / np.linalg.norm(v, axis=-1, keepdims=True)
    c = np.cross(np.where(valid[..., None], rays_enu, 0.0), u)
    ok = valid & np.isfinite(c).all(-1)
    return np.where(ok[..., None], c / np.where(ok, sigma_rad, 1.0)[..., None], 0.0)


class _Problem:
    """Stacked epochs of all groups for the offset fit.

    Each group's epochs are the raw frame times of one "anchor" site of the group (the
    reference site when it is in the group), so the anchor's rays are never interpolated;
    the other sites are interpolated linearly with their interpolated rays' own sigma. Both
    keep the cost free of a ripple at the frame period (the interpolation phase changes the
    noise of interpolated rays, which would otherwise dominate the clock signal).

    Where the anchor does not see the object (its track starts later, ends earlier or has a
    gap) but two or more other sites do, the next site of the group is the anchor, on its
    own frame times there, and so on: every pair of sites counts (B-C where A is blind),
    not only the pairs with the first anchor. Those extra entries share the group's
    members; an entry's earlier anchors are masked out of it, and its epochs where an
    earlier anchor sees the object are dropped (:meth:`set_mask`), so no epoch counts twice.
    """

    def __init__(self, groups, site_names, sites_enu, config, offsets0, ref, model="clock"):
        # model "clock": the fit's own error model for the sites' clocks: the white part
        # of each ray's sigma plus the aspect term (see _aspect_sigma), correlated over
        # corr_time_s; the centroid wander common to all views moves the triangulated
        # point, not the misclosure, and is left out. Model "effective": the rays' own
        # sigmas, every epoch as it is (the offset that best closes this group's rays,
        # aspect-difference lag included: what its triangulation needs)
        self.model = model
        members = ([{s: _white_copy(tr) for s, tr in m.items()} for m in groups]
                   if model == "clock" else list(groups))
        self.site_names = site_names
        self.o = sites_enu
        self.cfg = config
        # one entry per (group, anchor): members, anchor index, epochs (anchor clock),
        # k_corr, earlier anchors of the group (masked out of this entry)
        self.groups, self.anchor, self.epochs, self.k_corr, self.prior = [], [], [], [], []
        lim = config.max_clock_offset_s + 0.05
        shifts = np.linspace(-lim, lim, 9)
        for m in members:
            steps = np.concatenate([np.diff(tr.t_s) for tr in m.values() if len(tr) > 1]
                                   or [np.array([1.0])])
            kc = (max(1.0, config.corr_time_s / float(np.median(steps)))
                  if model == "clock" else 1.0)
            first = site_names[ref] if site_names[ref] in m else next(
                n for n in site_names if n in m)
            order = [first] + [n for n in site_names if n in m and n != first]
            for j, name in enumerate(order):
                a = site_names.index(name)
                t = m[name].t_s.copy()
                prior = [site_names.index(n) for n in order[:j]]
                if prior:
                    others = [n for n in order[j + 1:]]
                    if not others:
                        break
                    # this anchor's frames where an earlier anchor may be blind (at any
                    # offset the fit may try) and another site may see the object
                    tr_ = t - offsets0[a]
                    blind = np.zeros(len(t), bool)
                    seen = np.zeros(len(t), bool)
                    for sh in shifts:
                        for p in prior:
                            blind |= ~m[site_names[p]].sample(
                                tr_ + sh + offsets0[p], config.max_gap_s, "linear")[2]
                        for n in others:
                            seen |= m[n].sample(tr_ + sh + offsets0[site_names.index(n)],
                                                config.max_gap_s, "linear")[2]
                    t = t[blind & seen]
                    if len(t) == 0:
                        continue
                self.groups.append(m)
                self.anchor.append(a)
                self.epochs.append(t)
                self.k_corr.append(kc)
                self.prior.append(prior)
        total = sum(len(t) for t in self.epochs)
        if total > config.clock_max_epochs:  # thin evenly, keep the geometry's spread
            step = total / config.clock_max_epochs
            self.epochs = [t[np.unique(np.floor(np.arange(0, len(t), step)).astype(int))]
                           for t in self.epochs]
        self.t_all = np.concatenate(self.epochs) if self.epochs else np.zeros(0)
        self.set_mask(offsets0)

    def _sample(self, members, a, t, offsets, shift=0.0, k_corr=1.0):
        # anchor clock -> every site's clock: t - offsets[a] + offsets[k]
        t_ref = t + shift - offsets[a]
        rays, sig, valid = sample_group(members, self.site_names, t_ref,
                                        offsets, self.cfg.max_gap_s, method="linear")
        if self.model == "clock" and self.cfg.clock_aspect_fraction > 0:
            sa = _aspect_sigma(members, self.site_names, t_ref, offsets, rays, valid,
                               self.cfg.clock_aspect_fraction * self.cfg.clock_fit_aspect_scale)
            sig = np.sqrt(sig ** 2 + k_corr * sa ** 2)
        return rays, sig, valid

    def set_mask(self, offsets):
        m = 0.05
        masks = []
        for members, a, t, prior in zip(self.groups, self.anchor, self.epochs, self.prior):
            _, _, v0 = self._sample(members, a, t, offsets, -m)
            _, _, v1 = self._sample(members, a, t, offsets, +m)
            v = v0 & v1
            v[:, a] = True
            if prior:
                # epochs an earlier anchor of the group sees (at either shift: a margin
                # at the edges of its coverage) are its entry's, not this one's
                covered = (v0[:, prior] | v1[:, prior]).any(-1)
                v &= ~covered[:, None]
            v &= (v.sum(-1) >= 2)[:, None]
            masks.append(v)
        self.masks = masks
        self.n_rays_site = sum(v.sum(0) for v in masks) if masks else np.zeros(len(self.site_names))

    def jacobian(self, offsets, free: list[int], h: float = 1e-3) -> np.ndarray:
        """d residuals / d offset_k for k in ``free``, from the smoothed ray rates (the
        clock signal without the frame-to-frame noise a secant of noisy rays would add)."""
        cols = []
        for k in free:
            parts = []
            for members, a, t, mask, kc in zip(self.groups, self.anchor, self.epochs,
                                               self.masks, self.k_corr):
                rays, sig, valid = self._sample(members, a, t, offsets, k_corr=kc)
                valid &= mask
                name = self.site_names[k]
                rate = np.zeros_like(rays)
                if name in members:
                    tk = t - offsets[a] + offsets[k]
                    rate[:, k] = members[name].ray_rate(tk, self.cfg.max_gap_s)
                rp = self._resid_from(rays + h * rate, sig, valid)
                rm = self._resid_from(rays - h * rate, sig, valid)
                parts.append(((rp[0] - rm[0]) / (2 * h)).reshape(len(t), -1))
            cols.append(np.concatenate(parts, axis=0).ravel())
        return np.stack(cols, axis=-1)

    def cross_jacobian(self, offsets, fraction: float, floor_px: float) -> np.ndarray:
        """Residual change (R, P) from a constant centroid offset of one site's view of one
        group's object, one column per (group, site): across the ray's apparent motion
        (``unit(ray x rate)``), of ``fraction`` x extent x sin(gamma) (see
        :func:`_aspect_sigma`) or ``floor_px`` pixels, whichever is more (central
        difference; the residuals are linear in it at this size). An entry of another
        group does not move: its rows are zero."""
        entries = list(zip(self.groups, self.anchor, self.epochs, self.masks, self.k_corr))
        samples = []
        for members, a, t, mask, kc in entries:
            rays, sig, valid = self._sample(members, a, t, offsets, k_corr=kc)
            samples.append((rays, sig, valid & mask))
        width = 3 * len(self.site_names)
        cols = []
        for g in {id(m): m for m in self.groups}.values():
            for name in self.site_names:
                if name not in g:
                    continue
                k = self.site_names.index(name)
                tr = g[name]
                parts = []
                for (members, a, t, _, _), (rays, sig, valid) in zip(entries, samples):
                    if members is not g:
                        parts.append(np.zeros((len(t), width)))
                        continue
                    tk = t - offsets[a] + offsets[k]
                    n = np.cross(rays[:, k], tr.ray_rate(tk, self.cfg.max_gap_s))
                    nn = np.linalg.norm(n, axis=-1, keepdims=True)
                    size = np.hypot(
                        _aspect_sigma(members, self.site_names, t - offsets[a], offsets,
                                      rays, valid, fraction)[:, k],
                        floor_px * np.interp(tk, tr.t_s, tr.px_rad))
                    d = np.zeros_like(rays)
                    d[:, k] = np.where(nn > 0, n / np.where(nn > 0, nn, 1.0), 0.0) * (
                        size[:, None])
                    rp = self._resid_from(rays + d, sig, valid)
                    rm = self._resid_from(rays - d, sig, valid)
                    parts.append(((rp[0] - rm[0]) / 2).reshape(len(t), -1))
                cols.append(np.concatenate(parts, axis=0).ravel())
        return np.stack(cols, axis=-1) if cols else np.zeros((0, 0))

    def _resid_from(self, rays, sig, valid):
        rays = np.where(valid[..., None], rays, [0.0, 0.0, 1.0])
        rays = rays / np.linalg.norm(rays, axis=-1, keepdims=True)
        sig = np.where(valid, sig, 1.0)
        with np.errstate(invalid="ignore", divide="ignore"):
            tri = triangulate(self.o, rays, sig, valid, min_convergence_deg=0.0)
            X = np.where(np.isfinite(tri.point_enu), tri.point_enu, 0.0)
            used = valid & (tri.n_rays >= 2)[:, None]
            r = ray_residual_vectors(X, self.o, rays, sig, used)
        return r, int(np.maximum(2 * used.sum(-1) - 3, 0).sum())

    def residuals(self, offsets, weights=None, counts=False):
        out = []
        n_valid = 0
        for members, a, t, mask, kc in zip(self.groups, self.anchor, self.epochs, self.masks,
                                           self.k_corr):
            rays, sig, valid = self._sample(members, a, t, offsets, k_corr=kc)
            r, n = self._resid_from(rays, sig, valid & mask)
            n_valid += n
            out.append(r.reshape(len(t), -1))
        r = np.concatenate(out, axis=0) if out else np.zeros((0, 3 * len(self.site_names)))
        if weights is not None:
            r = r * weights[:, None]
        return (r.ravel(), n_valid) if counts else r.ravel()

    def dof(self) -> int:
        return int(sum(np.maximum(2 * v.sum(-1) - 3, 0).sum() for v in self.masks))


def _white_copy(tr: RayTrack) -> RayTrack:
    """The track with only the white (frame-to-frame) part of its ray sigmas."""
    white = np.sqrt(np.clip(tr.sigma_rad ** 2 - tr.sigma_corr_rad ** 2, 0, None))
    return RayTrack(tr.site, tr.track_id, tr.t_s, tr.rays_enu, np.maximum(white, 1e-9),
                    np.zeros_like(white), tr.extent_rad, tr.px_rad, area_px=tr.area_px,
                    camera=tr.camera)


def _aspect_sigma(members, site_names, t_ref_s, offsets_s, rays, valid, fraction):
    """Per-ray sigma (E, N) of the aspect-difference centroid error, rad.

    An extended object's visual centroid is not one body point: two cameras looking from
    directions ``gamma`` apart see centroids that differ by about ``fraction * extent *
    sin(gamma)`` (measured on simulated 38 m jets: the two-ray misclosure against truth
    was 1.6-2.4 % of the blob's extent times sin(gamma) for gamma > 10 deg, and no more
    than the white noise below). A clock offset moves the rays along the aircraft's
    motion, so on a straight pass that difference mimics an offset; where the views
    converge (far away) it vanishes and the offset is seen clean. ``gamma`` of a ray: its
    largest angle to another valid ray of the epoch.
    """
    E, N = valid.shape
    ext = np.zeros((E, N))
    for k, name in enumerate(site_names):
        tr = members.get(name)
        if tr is not None:
            ext[:, k] = np.interp(t_ref_s + offsets_s[k], tr.t_s, tr.extent_rad)
    r = np.where(valid[..., None], rays, 0.0)
    cos = np.einsum("eki,eji->ekj", r, r)
    both = valid[:, :, None] & valid[:, None, :]
    both &= ~np.eye(N, dtype=bool)[None]
    cmin = np.where(both, cos, 1.0).min(-1)
    sin_g = np.sqrt(np.clip(1 - np.clip(cmin, -1, 1) ** 2, 0, None))
    return np.where(valid, fraction * ext * sin_g, 0.0)


# an estimate within this of +-max_clock_offset_s is at the search limit
AT_LIMIT_S = 1e-3


def estimate_clock_offsets(groups: list[dict[str, RayTrack]], site_names: list[str],
                           sites_enu: np.ndarray, config: FuseConfig) -> pd.DataFrame:
    """Clock offset of each site from associated track groups.

    Returns a table with columns site, offset_s, sigma_s, reference (bool), n_rays, status
    (``reference``, ``estimated``, ``fixed`` (from config), ``unobservable``, ``no_data``),
    sigma_stat_s, sigma_aspect_s, at_limit (an estimate at +-``max_clock_offset_s``:
    the clock may be off by more; warned) and sigma_cross_s (see :func:`_cross_sigmas`).
    """
    N = len(site_names)
    offsets = np.zeros(N)
    status = ["no_data"] * N
    sigma = np.full(N, np.nan)
    fixed = dict(config.clock_offsets_s)
    at_limit = np.zeros(N, bool)
    sigma_cross = np.zeros(N)
    for k, n in enumerate(site_names):
        if n in fixed:
            offsets[k] = fixed[n]
            status[k] = "fixed"
            sigma[k] = 0.0
    seen = set()
    for m in groups:
        seen |= set(m)
    ref_name = config.reference_site
    mean_ref = ref_name == "mean"
    if ref_name is None or mean_ref:
        ref_name = next((n for n in site_names if n in seen), site_names[0])
    if ref_name not in site_names:
        from skyfix.errors import ConfigError
        raise ConfigError(None, "fuse.reference_site", f"one of {site_names} or 'mean'", ref_name)
    ref = site_names.index(ref_name)
    if status[ref] != "fixed":
        status[ref], sigma[ref] = "reference", 0.0
    prob = _Problem(groups, site_names, sites_enu, config, offsets, ref) if groups else None
    n_rays = (prob.n_rays_site.astype(int) if prob is not None else np.zeros(N, int))
    free = [k for k in range(N) if status[k] == "no_data" and site_names[k] in seen
            and n_rays[k] > 0]
    if config.estimate_clock_offsets and free and prob is not None and len(prob.t_all):
        x = _fit(prob, offsets, free, config)
        full = offsets.copy()
        full[free] = x
        prob.set_mask(full)
        x = _fit(prob, full, free, config, scan=False)
        full[free] = x
        lin = _linearized(prob, full, free)
        s = _sigmas(prob, full, free, config, lin=lin)
        sigma_cross[free] = _cross_sigmas(prob, full, free, config, lin)
        for i, k in enumerate(free):
            sigma[k] = s[i]
            s_fit = np.hypot(s[i], sigma_cross[k])
            if abs(x[i]) >= config.max_clock_offset_s - AT_LIMIT_S:
                # the fit stopped at its bound: the clock may be off by more (a site whose
                # NTP was lost, a wrong time zone in frames.csv), applied or not
                at_limit[k] = True
                log.warning("clock offset of site %s is at the search limit (%+.3f s, "
                            "fuse.max_clock_offset_s = %g s): its clock may be off by "
                            "more; check its frames.csv stamps, or set "
                            "fuse.clock_offsets_s or fuse.max_clock_offset_s",
                            site_names[k], x[i], config.max_clock_offset_s)
            if np.isfinite(s_fit) and s_fit <= config.clock_max_sigma_s:
                offsets[k] = x[i]
                status[k] = "estimated"
            else:
                log.warning("clock offset of site %s is unobservable from these tracks "
                            "(estimate %.4f s, sigma %.3g s): keeping its own stamps",
                            site_names[k], x[i], s_fit)
                offsets[k] = fixed.get(site_names[k], 0.0)
                status[k] = "unobservable"
    if mean_ref:
        est = [k for k in range(N) if status[k] in ("estimated", "reference")]
        offsets[est] -= offsets[est].mean()
    # the aspect-difference lag that stays: a per-site constant along-track centroid offset
    # is exactly a clock offset on a straight pass (see aspect_sigma_s)
    sys_ = np.zeros(N)
    if groups and config.clock_aspect_fraction > 0:
        per_group = [aspect_sigma_s(m, site_names, sites_enu, offsets, config) for m in groups]
        for k in range(N):
            if status[k] not in ("estimated", "unobservable"):
                continue
            sg = np.array([g for m, g in zip(groups, per_group)
                           if site_names[k] in m and len(m) >= 2])
            if len(sg) and np.all(sg > 0):
                sys_[k] = 1.0 / np.sqrt(np.sum(1.0 / sg ** 2))
    return pd.DataFrame({"site": site_names, "offset_s": offsets,
                         "sigma_s": np.where(np.isfinite(sigma),
                                             np.sqrt(sigma ** 2 + sys_ ** 2 + sigma_cross ** 2),
                                             sigma),
                         "reference": [k == ref for k in range(N)], "n_rays": n_rays,
                         "status": status, "sigma_stat_s": sigma, "sigma_aspect_s": sys_,
                         "at_limit": at_limit, "sigma_cross_s": sigma_cross})


def aspect_sigma_s(members: dict[str, RayTrack], site_names: list[str], sites_enu,
                   offsets_s: np.ndarray, config: FuseConfig) -> float:
    """Clock-offset sigma (s) left by the aspect difference of one group's object.

    Each site sees an extended object's silhouette centroid at its own point of the body.
    Far away, where the lines of sight converge, that point depends only on the site's
    direction around the flight line, which is constant on a straight pass: a constant
    along-track difference ``d`` between two sites' points is then exactly a clock offset
    ``d / speed``, which no fit of that pass can separate. ``d`` is taken as
    ``clock_aspect_fraction`` of the object's physical extent (median blob extent x range),
    the speed from the triangulated track. 0 when the extent is unknown.
    """
    names = [n for n in site_names if n in members]
    if len(names) < 2:
        return 0.0
    a = max(names, key=lambda n: len(members[n]))
    t = members[a].t_s[:: max(1, len(members[a]) // 400)]
    t_ref = t - offsets_s[site_names.index(a)]
    rays, sig, valid = sample_group(members, site_names, t_ref, offsets_s, config.max_gap_s)
    with np.errstate(invalid="ignore", divide="ignore"):
        tri = triangulate(np.asarray(sites_enu, float),
                          np.where(valid[..., None], rays, [0.0, 0.0, 1.0]),
                          np.where(valid, sig, 1.0), valid, min_convergence_deg=0.5)
    X = tri.point_enu
    ok = np.isfinite(X).all(-1) & (valid.sum(-1) >= 2)
    if ok.sum() < 8:
        return 0.0
    ext = []
    for k, n in enumerate(site_names):
        if n in members:
            e = np.interp(t_ref[ok] + offsets_s[k], members[n].t_s, members[n].extent_rad)
            ext.append(e * np.linalg.norm(X[ok] - np.asarray(sites_enu, float)[k], axis=-1))
    ext_m = float(np.median(np.concatenate(ext)))
    Xo, to = X[ok], t_ref[ok]
    q = max(2, len(to) // 4)
    dt = np.median(to[-q:]) - np.median(to[:q])
    speed = (np.linalg.norm(np.median(Xo[-q:], axis=0) - np.median(Xo[:q], axis=0)) / dt
             if dt > 0 else 0.0)
    if not (ext_m > 0 and speed > 1.0):
        return 0.0
    return config.clock_aspect_fraction * ext_m / speed


def estimate_group_offsets(members: dict[str, RayTrack], site_names: list[str],
                           sites_enu, config: FuseConfig, clock: pd.DataFrame,
                           n_groups: np.ndarray | None = None
                           ) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """The offsets that best close one group's rays: clock offset + the object's
    apparent (aspect-difference) lag at each site.

    The clock fit (:func:`estimate_clock_offsets`) weights epochs by how much the sites'
    views of the object differ, to get the clocks; the triangulation of an extended object
    needs instead the shift that best closes its rays, which includes the along-track
    difference of the centroids the sites see (on a straight pass that difference is a
    time shift). Fitted per group from the clock offsets, every epoch weighted by its
    rays' own sigmas; the group's reference (or first) site is held. Falls back to the
    clock offsets where this fit is not observable; else the inverse-variance mean of the
    two, the clocks' variance being their statistical one plus the prior one of an
    object's lag (``lag_prior_fraction`` x its physical extent / its speed).

    ``n_groups`` (N,): in how many groups each site takes part. Where this group is a
    site's only one, its clock offset came from these same rays and adds nothing
    independent: the group's own fit is used as it is.

    Returns offsets (N,), sigma (N,) and status per site (``"group"`` where fitted, else
    the clock's status).
    """
    offsets = clock["offset_s"].to_numpy(float).copy()
    if "sigma_stat_s" in clock:
        sigma = np.hypot(clock["sigma_stat_s"].to_numpy(float),
                         clock["sigma_cross_s"].to_numpy(float)
                         if "sigma_cross_s" in clock else 0.0)
    else:
        sigma = clock["sigma_s"].to_numpy(float).copy()
    status = clock["status"].tolist()
    if not config.estimate_clock_offsets or config.clock_aspect_fraction <= 0:
        return offsets, sigma, status
    in_g = [k for k, n in enumerate(site_names) if n in members]
    ref = next((k for k in in_g if status[k] == "reference"), in_g[0])
    free = [k for k in in_g if k != ref and status[k] == "estimated"]
    if not free:
        return offsets, sigma, status
    prob = _Problem([members], site_names, sites_enu, config, offsets, ref, model="effective")
    if not len(prob.t_all):
        return offsets, sigma, status
    x = _fit(prob, offsets, free, config, scan=False)
    if config.lag_block_robust:
        x = _block_robust_fit(prob, offsets, free, x, config)
    full = _put(offsets, free, x)
    prob.set_mask(full)
    s = _sigmas(prob, full, free, config)
    if not np.all(np.isfinite(s) & (s <= config.clock_max_sigma_s)):
        return offsets, sigma, status
    # two estimates of the shift this group needs: the group's own fit (sigma s) and the
    # clocks, whose error against it is their statistical sigma and this object's unknown
    # lag (prior scale: lag_prior_fraction x its extent / speed): combined by inverse
    # variance, so a weak group fit barely moves the clocks and a precise one takes over
    cfg_prior = replace(config, clock_aspect_fraction=config.lag_prior_fraction)
    s_lag = aspect_sigma_s(members, site_names, sites_enu, offsets, cfg_prior)
    for i, k in enumerate(free):
        if n_groups is not None and n_groups[k] <= 1:
            offsets[k], sigma[k] = x[i], s[i]
        else:
            sc = np.hypot(sigma[k] if np.isfinite(sigma[k]) else 0.0, s_lag)
            if not sc > 0:
                continue
            w = sc ** 2 / (sc ** 2 + s[i] ** 2)
            offsets[k] = offsets[k] + w * (x[i] - offsets[k])
            sigma[k] = 1.0 / np.sqrt(1.0 / sc ** 2 + 1.0 / s[i] ** 2)
        status[k] = "group"
    return offsets, sigma, status


def _fit(prob: _Problem, base: np.ndarray, free: list[int], config: FuseConfig,
         scan: bool = True, weights=None) -> np.ndarray:
    lim = config.max_clock_offset_s

    def full(x):
        o = base.copy()
        o[free] = x
        return o

    x = base[free].copy()
    if scan:
        grid = np.arange(-lim, lim + 1e-9, 0.02)
        for i, _k in enumerate(free):
            costs = []
            for g in grid:
                xi = x.copy()
                xi[i] = g
                r, n = prob.residuals(full(xi), weights, counts=True)
                # per degree of freedom: shifts that push rays off the tracks' ends must
                # not look better for having fewer residuals
                costs.append(np.sum(2 * (np.sqrt(1 + (r / 3) ** 2) - 1)) / max(n, 1))
            x[i] = grid[int(np.argmin(costs))]
        prob.set_mask(full(x))
    return _gauss_newton(lambda z: prob.residuals(full(z), weights),
                         lambda z: _weighted(prob.jacobian(full(z), free), weights), x, lim)


def _block_robust_fit(prob: _Problem, base: np.ndarray, free: list[int], x: np.ndarray,
                      config: FuseConfig, c: float = 2.385, iterations: int = 4) -> np.ndarray:
    """The group fit again with blocks of ``corr_time_s`` down-weighted where the shift
    they imply on their own disagrees with the fit's beyond their own sigma.

    A blob that misses part of the aircraft for a fraction of a second (a wing cut by
    detection on a close pass) moves one site's centroid along the track: with two sites
    that is, over the run, exactly a time shift, so its residuals stay small while its
    epochs, where the angular rate is highest, carry most of the lag's information. The
    centroid errors are correlated over ``corr_time_s``: each block of that length is one
    independent look at the lag, and a block whose own (linearized, Gauss-Newton) shift
    lies z of its sigmas from the fit's gets weight
    ``1 / (1 + (z / c)^2)`` (Cauchy, c = 2.385: 95 % efficiency on Gaussian errors),
    z in units of the blocks' robust scatter (1.4826 x median), iterated. A block's
    largest z over the free sites decides its weight.
    """
    t = prob.t_all
    E = len(t)
    L = config.corr_time_s
    if E < 2 or not L > 0:
        return x
    block = np.floor((t - t.min()) / L).astype(int)
    B = int(block.max()) + 1
    if B < 3:
        return x
    nf = len(free)
    for _ in range(iterations):
        full = _put(base, free, x)
        r = prob.residuals(full).reshape(E, -1)
        J = prob.jacobian(full, free).reshape(E, -1, nf)
        g = np.einsum("ek,eki->ei", r, J)
        info = np.einsum("eki,eki->ei", J, J)
        Ib = np.stack([np.bincount(block, info[:, i], B) for i in range(nf)], -1)
        Gb = np.stack([np.bincount(block, g[:, i], B) for i in range(nf)], -1)
        has = Ib > 0
        dx = np.where(has, -Gb / np.where(has, Ib, 1.0), 0.0)
        z = (np.abs(dx) * np.sqrt(Ib)).max(-1)
        # in units of the blocks' own robust scatter, not of the rays' sigmas: those may
        # overstate the errors (scaled by the residual variance they would still hide a run)
        scale = 1.4826 * float(np.median(z[has.any(-1)]))
        if not scale > 0:
            break
        z = z / scale
        wb = 1.0 / (1.0 + (z / c) ** 2)
        x_new = _fit(prob, _put(base, free, x), free, config, scan=False,
                     weights=np.sqrt(wb[block]))
        if np.all(np.abs(x_new - x) < 2e-5):
            x = x_new
            break
        x = x_new
    return x


def _weighted(J, weights):
    if weights is None:
        return J
    return J * np.repeat(weights, J.shape[0] // len(weights))[:, None]


def _gauss_newton(fun, jac, x0: np.ndarray, lim: float, f_scale: float = 3.0,
                  iterations: int = 30, max_step_s: float = 0.01) -> np.ndarray:
    """Robust (soft-L1 IRLS) Gauss-Newton for a few parameters, bounded to +-lim.

    ``jac`` gives the Jacobian of the clock signal from the smoothed ray rates (see
    _Problem.jacobian). The steps follow that smoothed signal; they are limited to
    ``max_step_s`` (a trust region no wider than the scan grid) instead of a line search on
    the raw cost, because the raw cost of linearly interpolated noisy rays is rough at the
    millisecond scale: a line search on it rejected every step and left the estimate on the
    20 ms scan grid.
    """
    x = np.clip(np.asarray(x0, float), -lim, lim)
    for _ in range(iterations):
        r = fun(x)
        J = jac(x)
        w = 1.0 / np.sqrt(1 + (r / f_scale) ** 2)
        try:
            step = -np.linalg.solve(J.T @ (J * w[:, None]), J.T @ (w * r))
        except np.linalg.LinAlgError:
            break
        if not np.all(np.isfinite(step)):
            break
        step = np.clip(step, -max_step_s, max_step_s)
        x = np.clip(x + step, -lim, lim)
        if np.all(np.abs(step) < 2e-5):
            break
    return x


def _linearized(prob: _Problem, offsets: np.ndarray, free: list[int],
                f_scale: float = 3.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Residuals r, Jacobian J (d r / d offsets[free]) and the soft-L1 weights w at
    ``offsets``: what the sigmas below linearize around."""
    r = prob.residuals(offsets)
    return r, prob.jacobian(offsets, free), 1.0 / np.sqrt(1 + (r / f_scale) ** 2)


def _sigmas(prob: _Problem, offsets: np.ndarray, free: list[int], config: FuseConfig,
            lin=None) -> np.ndarray:
    """max(Gauss-Newton sigma scaled by the residual variance, linearized block jackknife).
    ``lin``: :func:`_linearized` at ``offsets``, when the caller has it."""
    x = offsets[free]
    r, J, w = lin if lin is not None else _linearized(prob, offsets, free)
    A = J.T @ (J * w[:, None])
    s2 = max(1.0, float(np.sum(w * r ** 2)) / max(prob.dof() - len(free), 1))
    try:
        sig_gn = np.sqrt(np.clip(np.diag(np.linalg.inv(A)) * s2, 0, None))
    except np.linalg.LinAlgError:
        return np.full(len(free), np.inf)
    E = len(prob.t_all)
    K = min(config.clock_blocks, E // 20)
    if K < 3:
        return np.full(len(free), np.inf)
    order = np.argsort(prob.t_all, kind="stable")
    block = np.empty(E, int)
    block[order] = np.arange(E) * K // E
    rows = np.repeat(block, len(r) // E)
    est = []
    for b in range(K):
        keep = (rows != b).astype(float) * w
        Ab = J.T @ (J * keep[:, None])
        try:
            est.append(x - np.linalg.solve(Ab, J.T @ (keep * r)))
        except np.linalg.LinAlgError:
            return np.full(len(free), np.inf)
    est = np.array(est)
    sig_jk = np.sqrt((K - 1) / K * np.sum((est - est.mean(0)) ** 2, axis=0))
    return np.fmax(sig_gn, sig_jk)


def _cross_sigmas(prob: _Problem, offsets: np.ndarray, free: list[int], config: FuseConfig,
                  lin) -> np.ndarray:
    """Clock sigma (s) from a constant cross-track centroid offset, per site and object.

    The offset is ``clock_aspect_fraction`` x extent x sin(gamma) or
    ``clock_cross_floor_px``, whichever is more (:meth:`_Problem.cross_jacobian`), of
    unknown sign; the sigma is the robust Gauss-Newton step's linear response to it,
    summed in quadrature over (object, site). ``lin``: :func:`_linearized` at ``offsets``."""
    _, J, w = lin
    Jd = prob.cross_jacobian(offsets, config.clock_aspect_fraction,
                            config.clock_cross_floor_px)
    if Jd.size == 0:
        return np.zeros(len(free))
    try:
        B = np.linalg.solve(J.T @ (J * w[:, None]), J.T @ (Jd * w[:, None]))
    except np.linalg.LinAlgError:
        return np.full(len(free), np.inf)
    return np.sqrt(np.sum(B ** 2, axis=1))


def _put(base: np.ndarray, free: list[int], x: np.ndarray) -> np.ndarray:
    o = base.copy()
    o[free] = x
    return o
