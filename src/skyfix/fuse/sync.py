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
residual variance) and a block jackknife over time, which also covers correlated errors; an
offset whose sigma exceeds ``clock_max_sigma_s`` is reported but not applied (status
``unobservable``), keeping the sites' own NTP stamps.
"""

from __future__ import annotations

import logging

import numpy as np
import pandas as pd

from skyfix.fuse.config import FuseConfig
from skyfix.fuse.tracks import RayTrack
from skyfix.triangulate import triangulate

__all__ = ["sample_group", "group_epochs", "estimate_clock_offsets", "ray_residual_vectors"]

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
    """

    def __init__(self, groups, site_names, sites_enu, config, offsets0, ref):
        self.groups = groups
        self.site_names = site_names
        self.o = sites_enu
        self.cfg = config
        self.anchor = []
        self.epochs = []
        for m in groups:
            name = site_names[ref] if site_names[ref] in m else next(
                n for n in site_names if n in m)
            a = site_names.index(name)
            self.anchor.append(a)
            self.epochs.append(m[name].t_s.copy())
        total = sum(len(t) for t in self.epochs)
        if total > config.clock_max_epochs:  # thin evenly, keep the geometry's spread
            step = total / config.clock_max_epochs
            self.epochs = [t[np.unique(np.floor(np.arange(0, len(t), step)).astype(int))]
                           for t in self.epochs]
        self.t_all = np.concatenate(self.epochs) if self.epochs else np.zeros(0)
        self.set_mask(offsets0)

    def _sample(self, members, a, t, offsets, shift=0.0):
        # anchor clock -> every site's clock: t - offsets[a] + offsets[k]
        rays, sig, valid = sample_group(members, self.site_names, t + shift - offsets[a],
                                        offsets, self.cfg.max_gap_s, method="linear")
        return rays, sig, valid

    def set_mask(self, offsets):
        m = 0.05
        masks = []
        for members, a, t in zip(self.groups, self.anchor, self.epochs):
            _, _, v0 = self._sample(members, a, t, offsets, -m)
            _, _, v1 = self._sample(members, a, t, offsets, +m)
            v = v0 & v1
            v[:, a] = True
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
            for members, a, t, mask in zip(self.groups, self.anchor, self.epochs, self.masks):
                rays, sig, valid = self._sample(members, a, t, offsets)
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
        for members, a, t, mask in zip(self.groups, self.anchor, self.epochs, self.masks):
            rays, sig, valid = self._sample(members, a, t, offsets)
            r, n = self._resid_from(rays, sig, valid & mask)
            n_valid += n
            out.append(r.reshape(len(t), -1))
        r = np.concatenate(out, axis=0) if out else np.zeros((0, 3 * len(self.site_names)))
        if weights is not None:
            r = r * weights[:, None]
        return (r.ravel(), n_valid) if counts else r.ravel()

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
        s = _sigmas(prob, full, free, config)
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
                r, n = prob.residuals(full(xi), weights, counts=True)
                # per degree of freedom: shifts that push rays off the tracks' ends must
                # not look better for having fewer residuals
                costs.append(np.sum(2 * (np.sqrt(1 + (r / 3) ** 2) - 1)) / max(n, 1))
            x[i] = grid[int(np.argmin(costs))]
        prob.set_mask(full(x))
    return _gauss_newton(lambda z: prob.residuals(full(z), weights),
                         lambda z: _weighted(prob.jacobian(full(z), free), weights), x, lim)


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


def _sigmas(prob: _Problem, offsets: np.ndarray, free: list[int], config: FuseConfig,
            f_scale: float = 3.0) -> np.ndarray:
    """max(Gauss-Newton sigma scaled by the residual variance, linearized block jackknife)."""
    fun = lambda z: prob.residuals(_put(offsets, free, z))  # noqa: E731
    x = offsets[free]
    r = fun(x)
    J = prob.jacobian(offsets, free)
    w = 1.0 / np.sqrt(1 + (r / f_scale) ** 2)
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


def _put(base: np.ndarray, free: list[int], x: np.ndarray) -> np.ndarray:
    o = base.copy()
    o[free] = x
    return o
