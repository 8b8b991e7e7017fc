"""Time synchronization: sample ray tracks on common epochs and estimate clock offsets.

Convention (the simulator's too): a site's stamp = reference time + ``offset_s``. The
reference is one site (offset 0 by definition; the first site unless configured) or
``"mean"`` (offsets sum to zero over the sites that were estimated).

The offsets are those that minimize the angle between every ray and the triangulated point
of its epoch, over all associated tracks (scipy.optimize.least_squares with a soft-L1 loss,
after a coarse scan per site). A clock error moves a ray along the aircraft's angular motion;
only the part of that motion out of the plane holding the baseline and the aircraft shows as
a residual, so an aircraft flying exactly along the line of two sites leaves the offset
unobservable. The uncertainty reported is the larger of the Gauss-Newton one (scaled by the
residual variance) and a block jackknife over time, which also covers correlated errors; an
offset whose sigma exceeds ``clock_max_sigma_s`` is reported but not applied (status
``unobservable``), keeping the sites' own NTP stamps.
"""

from __future__ import annotations

import logging

import numpy as np
import pandas as pd
from scipy.optimize import least_squares

from skyfix.fuse.config import FuseConfig
from skyfix.fuse.tracks import RayTrack
from skyfix.triangulate import triangulate

__all__ = ["sample_group", "group_epochs", "estimate_clock_offsets", "ray_residual_vectors"]

log = logging.getLogger("skyfix.fuse")


def sample_group(members: dict[str, RayTrack], site_names: list[str], t_ref_s: np.ndarray,
                 offsets_s: np.ndarray, max_gap_s: float):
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
        rays[:, k], sig[:, k], valid[:, k] = tr.sample(t_ref_s + offsets_s[k], max_gap_s)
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
    """Stacked epochs of all groups for the offset fit."""

    def __init__(self, groups, site_names, sites_enu, config, offsets0):
        self.groups = groups
        self.site_names = site_names
        self.o = sites_enu
        self.cfg = config
        step = 1.0 / 30.0
        total = 0
        self.epochs = []
        for m in groups:
            t = group_epochs(m, site_names, offsets0, step, config.max_gap_s)
            self.epochs.append(t)
            total += len(t)
        if total > config.clock_max_epochs:  # thin evenly, keep the geometry's spread
            keep = config.clock_max_epochs / total
            self.epochs = [t[np.round(np.arange(0, len(t), 1 / keep)).astype(int).clip(0, len(t) - 1)]
                           for t in self.epochs]
            self.epochs = [np.unique(t) for t in self.epochs]
        self.t_all = np.concatenate(self.epochs) if self.epochs else np.zeros(0)
        self.set_mask(offsets0)

    def set_mask(self, offsets):
        m = 0.05
        masks = []
        for members, t in zip(self.groups, self.epochs):
            _, _, v0 = sample_group(members, self.site_names, t - m, offsets, self.cfg.max_gap_s)
            _, _, v1 = sample_group(members, self.site_names, t + m, offsets, self.cfg.max_gap_s)
            v = v0 & v1
            v &= (v.sum(-1) >= 2)[:, None]
            masks.append(v)
        self.masks = masks
        self.n_rays_site = sum(v.sum(0) for v in masks) if masks else np.zeros(len(self.site_names))

    def residuals(self, offsets, weights=None):
        out = []
        for members, t, mask in zip(self.groups, self.epochs, self.masks):
            rays, sig, valid = sample_group(members, self.site_names, t, offsets, self.cfg.max_gap_s)
            valid &= mask
            rays = np.where(valid[..., None], rays, [0.0, 0.0, 1.0])
            sig = np.where(valid, sig, 1.0)
            tri = triangulate(self.o, rays, sig, valid, min_convergence_deg=0.0)
            X = np.where(np.isfinite(tri.point_enu), tri.point_enu, 0.0)
            r = ray_residual_vectors(X, self.o, rays, sig, valid & (tri.n_rays >= 2)[:, None])
            out.append(r.reshape(len(t), -1))
        r = np.concatenate(out, axis=0) if out else np.zeros((0, 3 * len(self.site_names)))
        if weights is not None:
            r = r * weights[:, None]
        return r.ravel()

    def dof(self) -> int:
        return int(sum(np.maximum(2 * v.sum(-1) - 3, 0).sum() for v in self.masks))


def estimate_clock_offsets(groups: list[dict[str, RayTrack]], site_names: list[str],
                           sites_enu: np.ndarray, config: FuseConfig) -> pd.DataFrame:
    """Clock offset of each site from associated track groups.

    Returns a table with columns site, offset_s, sigma_s, reference (bool), n_rays, status
    (``reference``, ``estimated``, ``fixed`` (from config), ``unobservable``, ``no_data``).
    """
    N = len(site_names)
    offsets = np.zeros(N)
    status = ["no_data"] * N
    sigma = np.full(N, np.nan)
    fixed = dict(config.clock_offsets_s)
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
    prob = _Problem(groups, site_names, sites_enu, config, offsets) if groups else None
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
        sig_gn = _gn_sigma(prob, full, free)
        sig_jk = _jackknife_sigma(prob, full, free, config)
        s = np.fmax(sig_gn, sig_jk)
        for i, k in enumerate(free):
            sigma[k] = s[i]
            if np.isfinite(s[i]) and s[i] <= config.clock_max_sigma_s:
                offsets[k] = x[i]
                status[k] = "estimated"
            else:
                log.warning("clock offset of site %s is unobservable from these tracks "
                            "(estimate %.4f s, sigma %.3g s): keeping its own stamps",
                            site_names[k], x[i], s[i])
                offsets[k] = fixed.get(site_names[k], 0.0)
                status[k] = "unobservable"
    if mean_ref:
        est = [k for k in range(N) if status[k] in ("estimated", "reference")]
        offsets[est] -= offsets[est].mean()
    return pd.DataFrame({"site": site_names, "offset_s": offsets, "sigma_s": sigma,
                         "reference": [k == ref for k in range(N)], "n_rays": n_rays,
                         "status": status})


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
                r = prob.residuals(full(xi), weights)
                costs.append(np.sum(2 * (np.sqrt(1 + (r / 3) ** 2) - 1)))
            x[i] = grid[int(np.argmin(costs))]
    x = np.clip(x, -lim * 0.999, lim * 0.999)
    res = least_squares(lambda z: prob.residuals(full(z), weights), x, bounds=(-lim, lim),
                        loss="soft_l1", f_scale=3.0, x_scale=0.01, diff_step=1e-4,
                        method="trf")
    return res.x


def _gn_sigma(prob: _Problem, offsets: np.ndarray, free: list[int]) -> np.ndarray:
    h = 1e-4
    r0 = prob.residuals(offsets)
    J = np.empty((len(r0), len(free)))
    for i, k in enumerate(free):
        o1, o2 = offsets.copy(), offsets.copy()
        o1[k] += h
        o2[k] -= h
        J[:, i] = (prob.residuals(o1) - prob.residuals(o2)) / (2 * h)
    clipped = np.clip(r0, -3 * 3.0, 3 * 3.0)  # limit outliers in the variance estimate
    s2 = max(1.0, float(np.sum(clipped ** 2)) / max(prob.dof() - len(free), 1))
    try:
        cov = np.linalg.inv(J.T @ J) * s2
        return np.sqrt(np.clip(np.diag(cov), 0, None))
    except np.linalg.LinAlgError:
        return np.full(len(free), np.inf)


def _jackknife_sigma(prob: _Problem, offsets: np.ndarray, free: list[int],
                     config: FuseConfig) -> np.ndarray:
    E = len(prob.t_all)
    K = min(config.clock_blocks, E // 20)
    if K < 3:
        return np.full(len(free), np.inf)
    order = np.argsort(prob.t_all, kind="stable")
    block = np.empty(E, int)
    block[order] = np.arange(E) * K // E
    est = []
    for b in range(K):
        w = (block != b).astype(float)
        est.append(_fit(prob, offsets, free, config, scan=False, weights=w))
    est = np.array(est)
    return np.sqrt((K - 1) / K * np.sum((est - est.mean(0)) ** 2, axis=0))
