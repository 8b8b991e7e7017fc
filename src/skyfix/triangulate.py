"""N-view triangulation of rays from known sites, with honest covariance.

Works on unit bearing vectors only: never the tangent of an azimuth, never a division by z.
Everything is vectorized over leading "epoch" axes: ``origins_enu`` (..., N, 3) and
``rays_enu`` (..., N, 3) for N >= 2 sites, metres and unit vectors in ENU.

Method: the linear least-squares closest point to all rays (the midpoint generalized to N
rays), then Gauss-Newton on the angular residuals weighted by each ray's 1-sigma angular
error. The returned covariance is the inverse Gauss-Newton normal matrix, so with isotropic
angular noise of the stated sigma, the normalized estimation error squared is chi-square
with 3 degrees of freedom (mean 3).

Also: the paper's two-site forward intersection (eqs. 3-7) as a reference, and the
predicted 3D error (geometric dilution of precision) for planning site placement.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np

from skyfix.errors import GeometryError
from skyfix.frames import as_vectors

__all__ = ["TriangulationFlag", "Triangulation", "triangulate", "orientation_jacobian",
           "orientation_covariance",
           "predicted_sigma_m", "paper_forward_intersection"]


class TriangulationFlag(enum.IntFlag):
    """Bit flags on a triangulated point."""

    OK = 0
    FEW_RAYS = 1          #: fewer than two valid rays: no point
    ILL_CONDITIONED = 2   #: largest ray convergence angle below ``min_convergence_deg``
    BEHIND_CAMERA = 4     #: the point lies behind at least one ray's origin
    BELOW_GROUND = 8      #: the point lies below ``ground_up_m``


@dataclass(frozen=True)
class Triangulation:
    """Result of :func:`triangulate`; leading shape ``...`` is that of the epochs.

    Attributes
    ----------
    point_enu : (..., 3) m
    cov_enu : (..., 3, 3) m^2
    residuals_rad : (..., N) angle between each ray and the direction to the point (NaN
        for invalid rays)
    convergence_deg : (...,) largest angle between two valid rays
    flags : (...,) int, :class:`TriangulationFlag` bits
    n_rays : (...,) number of valid rays used
    """

    point_enu: np.ndarray
    cov_enu: np.ndarray
    residuals_rad: np.ndarray
    convergence_deg: np.ndarray
    flags: np.ndarray
    n_rays: np.ndarray

    @property
    def sigma_m(self) -> np.ndarray:
        """1-sigma 3D error sqrt(trace(cov)), metres."""
        return np.sqrt(np.trace(self.cov_enu, axis1=-2, axis2=-1))


_CHUNK = 4096  # epochs per chunk (measured: 4096 fastest of 4096..all at once)


def _sym3_solve(a, b, c, d, e, f, g0, g1, g2):
    """Solve [[a b c] [b d e] [c e f]] x = g for component arrays; returns x and the inverse."""
    c00 = d * f - e * e
    c01 = c * e - b * f
    c02 = b * e - c * d
    c11 = a * f - c * c
    c12 = b * c - a * e
    c22 = a * d - b * b
    det = a * c00 + b * c01 + c * c02
    with np.errstate(divide="ignore", invalid="ignore"):
        k = 1.0 / det
    inv = (c00 * k, c01 * k, c02 * k, c11 * k, c12 * k, c22 * k)
    x0 = inv[0] * g0 + inv[1] * g1 + inv[2] * g2
    x1 = inv[1] * g0 + inv[3] * g1 + inv[4] * g2
    x2 = inv[2] * g0 + inv[4] * g1 + inv[5] * g2
    return (x0, x1, x2), inv, det


def _normal_matrix(w, dx, dy, dz):
    """Entries of sum_n w (I - d d^T) over the ray axis (first)."""
    return ((w * (1 - dx * dx)).sum(0), (-w * dx * dy).sum(0), (-w * dx * dz).sum(0),
            (w * (1 - dy * dy)).sum(0), (-w * dy * dz).sum(0), (w * (1 - dz * dz)).sum(0))


def triangulate(origins_enu, rays_enu, sigma_rad=1e-3, valid=None, *, iterations: int = 1,
                min_convergence_deg: float = 2.0, ground_up_m: float | None = None
                ) -> Triangulation:
    """Intersect N >= 2 rays per epoch.

    Parameters
    ----------
    origins_enu : array (..., N, 3) or (N, 3), site positions, ENU metres
    rays_enu : array (..., N, 3), directions from each site, ENU (normalized here)
    sigma_rad : scalar or array broadcastable to (..., N), 1-sigma angular error per ray
    valid : bool array (..., N) or None; False rays are ignored (a site that did not see it)
    iterations : Gauss-Newton iterations after the (range-reweighted) linear solution
    min_convergence_deg : below this largest convergence angle, flag ILL_CONDITIONED
    ground_up_m : flag BELOW_GROUND under this height; default 5 m below the lowest site

    Returns
    -------
    Triangulation
    """
    d = as_vectors(rays_enu, "rays_enu")
    o = np.broadcast_to(as_vectors(origins_enu, "origins_enu"), d.shape)
    if d.ndim < 2 or d.shape[-2] < 2:
        raise GeometryError(f"need at least 2 rays per epoch, got shape {d.shape}")
    lead, n_rays = d.shape[:-2], d.shape[-2]
    sig = np.broadcast_to(np.asarray(sigma_rad, float), d.shape[:-1])
    val = None if valid is None else np.broadcast_to(np.asarray(valid, bool), d.shape[:-1])
    m = int(np.prod(lead))
    if m > _CHUNK:
        # work in cache-sized chunks: the maths is memory-bound, temporaries stay in cache
        d, o = d.reshape(m, n_rays, 3), o.reshape(m, n_rays, 3)
        sig = sig.reshape(m, n_rays)
        val = None if val is None else val.reshape(m, n_rays)
        parts = [triangulate(o[i:i + _CHUNK], d[i:i + _CHUNK], sig[i:i + _CHUNK],
                             None if val is None else val[i:i + _CHUNK], iterations=iterations,
                             min_convergence_deg=min_convergence_deg, ground_up_m=ground_up_m)
                 for i in range(0, m, _CHUNK)]
        cat = lambda name, tail: np.concatenate([getattr(p, name) for p in parts]).reshape(lead + tail)
        return Triangulation(point_enu=cat("point_enu", (3,)), cov_enu=cat("cov_enu", (3, 3)),
                             residuals_rad=cat("residuals_rad", (n_rays,)),
                             convergence_deg=cat("convergence_deg", ()), flags=cat("flags", ()),
                             n_rays=cat("n_rays", ()))
    sigma_rad, valid = sig, val
    # component arrays of shape (N, ...): the ray axis first, so that sums over rays are
    # adds of long contiguous rows (a reduction over a short last axis is slow in numpy)
    D = np.ascontiguousarray(np.moveaxis(d, (-1, -2), (0, 1)))
    O = np.ascontiguousarray(np.moveaxis(o, (-1, -2), (0, 1)))
    norm = np.sqrt(D[0] ** 2 + D[1] ** 2 + D[2] ** 2)
    dx, dy, dz = D[0] / norm, D[1] / norm, D[2] / norm
    ox, oy, oz = O[0], O[1], O[2]
    sig = np.moveaxis(sigma_rad, -1, 0)
    ok = np.isfinite(dx + dy + dz + ox + oy + oz + sig) & (sig > 0)
    if valid is not None:
        ok &= np.moveaxis(valid, -1, 0)
    if not ok.all():
        dx, dy, dz = np.where(ok, dx, 0.0), np.where(ok, dy, 0.0), np.where(ok, dz, 1.0)
        ox, oy, oz = np.where(ok, ox, 0.0), np.where(ok, oy, 0.0), np.where(ok, oz, 0.0)
    w = np.where(ok, 1.0 / np.where(ok, sig, 1.0) ** 2, 0.0)

    # linear closest point: sum_i w_i (I - d d^T)(X - o_i) = 0, then reweighted by 1/range^2
    def linear_point(w_lin):
        a, b, c, dd, e, f = _normal_matrix(w_lin, dx, dy, dz)
        po = dx * ox + dy * oy + dz * oz
        g0 = (w_lin * (ox - dx * po)).sum(0)
        g1 = (w_lin * (oy - dy * po)).sum(0)
        g2 = (w_lin * (oz - dz * po)).sum(0)
        return _sym3_solve(a, b, c, dd, e, f, g0, g1, g2)[0]

    X = linear_point(w)
    vx, vy, vz = X[0] - ox, X[1] - oy, X[2] - oz
    r2 = vx * vx + vy * vy + vz * vz
    X = linear_point(w / np.where(ok & (r2 > 0), r2, 1.0))

    # Gauss-Newton on angular residuals. With the tangent basis b1, b2 of each ray, the
    # residual Jacobians satisfy J1 J1^T + J2 J2^T = P_u (I - d d^T) P_u / rho^2.
    for it in range(iterations + 1):
        vx, vy, vz = X[0] - ox, X[1] - oy, X[2] - oz
        rho = np.sqrt(vx * vx + vy * vy + vz * vz)
        rho = np.where(ok & (rho > 0), rho, 1.0)
        ux, uy, uz = vx / rho, vy / rho, vz / rho
        # q = (I - d d^T) u : the residual direction, |q| ~ angle
        du = dx * ux + dy * uy + dz * uz
        qx, qy, qz = ux - dx * du, uy - dy * du, uz - dz * du
        # gradient of 0.5 |q|^2 w.r.t. X is P_u q / rho (q is orthogonal to d)
        uq = ux * qx + uy * qy + uz * qz
        sx, sy, sz = (qx - ux * uq) / rho, (qy - uy * uq) / rho, (qz - uz * uq) / rho
        # Hessian: P_u (I - d d^T) P_u / rho^2 = (P_u - (P_u d)(P_u d)^T) / rho^2
        pdx, pdy, pdz = dx - ux * du, dy - uy * du, dz - uz * du
        wr = w / (rho * rho)
        a = (wr * (1 - ux * ux - pdx * pdx)).sum(0)
        b = (wr * (-ux * uy - pdx * pdy)).sum(0)
        c = (wr * (-ux * uz - pdx * pdz)).sum(0)
        dd = (wr * (1 - uy * uy - pdy * pdy)).sum(0)
        e = (wr * (-uy * uz - pdy * pdz)).sum(0)
        f = (wr * (1 - uz * uz - pdz * pdz)).sum(0)
        if it == iterations:
            step, inv, det = _sym3_solve(a, b, c, dd, e, f, 0.0, 0.0, 0.0)
            break
        step, inv, det = _sym3_solve(a, b, c, dd, e, f, (w * sx).sum(0), (w * sy).sum(0),
                                     (w * sz).sum(0))
        X = (X[0] - step[0], X[1] - step[1], X[2] - step[2])

    Xa = np.stack(X, -1)
    cov = np.stack([np.stack([inv[0], inv[1], inv[2]], -1),
                    np.stack([inv[1], inv[3], inv[4]], -1),
                    np.stack([inv[2], inv[4], inv[5]], -1)], -2)
    n = ok.sum(0)
    few = (n < 2) | ~np.isfinite(det) | (det == 0)
    # residual angle of each ray and the point-behind test, from the final point
    vx, vy, vz = X[0] - O[0], X[1] - O[1], X[2] - O[2]
    along = vx * dx + vy * dy + vz * dz
    cross = np.sqrt((vy * dz - vz * dy) ** 2 + (vz * dx - vx * dz) ** 2 + (vx * dy - vy * dx) ** 2)
    resid = np.moveaxis(np.where(ok, np.arctan2(cross, along), np.nan), 0, -1)
    behind = np.any(ok & (along < 0), axis=0)
    # largest convergence angle between two valid rays
    N = dx.shape[0]
    best = np.ones(n.shape)
    for i in range(N):
        for j in range(i + 1, N):
            dot = dx[i] * dx[j] + dy[i] * dy[j] + dz[i] * dz[j]
            best = np.minimum(best, np.where(ok[i] & ok[j], dot, 1.0))
    conv = np.degrees(np.arccos(np.clip(best, -1.0, 1.0)))
    if ground_up_m is None:
        ground = np.where(ok, O[2], np.inf).min(0) - 5.0
    else:
        ground = ground_up_m
    flags = np.zeros(n.shape, dtype=np.int64)
    flags |= np.where(few, int(TriangulationFlag.FEW_RAYS), 0)
    flags |= np.where(conv < min_convergence_deg, int(TriangulationFlag.ILL_CONDITIONED), 0)
    flags |= np.where(behind, int(TriangulationFlag.BEHIND_CAMERA), 0)
    flags |= np.where(Xa[..., 2] < ground, int(TriangulationFlag.BELOW_GROUND), 0)
    Xa = np.where(few[..., None], np.nan, Xa)
    cov = np.where(few[..., None, None], np.nan, cov)
    return Triangulation(point_enu=Xa, cov_enu=cov, residuals_rad=resid, convergence_deg=conv,
                         flags=flags, n_rays=n)


def orientation_jacobian(origins_enu, rays_enu, points_enu, sigma_rad, valid=None
                         ) -> np.ndarray:
    """First-order response (..., N, 3, 3) m/rad of triangulated points to the sites' rotations.

    Entry ``[..., k, j, :]`` is dX / dw_kj: how far the point of :func:`triangulate` moves per
    radian of site ``k``'s camera turned about ENU axis ``j`` (east, north, up), which turns
    each of its rays by ``w x d``: ``dX = H^-1 sum_i (w_i x d_i) / (sigma_i^2 rho_i)``, with
    ``H = sum_i (I - d_i d_i^T) / (sigma_i rho_i)^2`` and ``rho_i`` the range. NaN where the
    point is not determined (fewer than two valid rays); zero for invalid rays.

    Parameters
    ----------
    origins_enu : (..., N, 3) or (N, 3) site positions, m
    rays_enu : (..., N, 3) unit directions from each site, ENU
    points_enu : (..., 3) the triangulated points, m
    sigma_rad : scalar or (..., N) the rays' angular 1-sigma (their relative weights)
    valid : (..., N) bool or None; invalid rays take no part
    """
    d = as_vectors(rays_enu, "rays_enu")
    o = np.broadcast_to(as_vectors(origins_enu, "origins_enu"), d.shape)
    X = as_vectors(points_enu, "points_enu")
    sig = np.broadcast_to(np.asarray(sigma_rad, float), d.shape[:-1])
    ok = np.isfinite(d).all(-1) & np.isfinite(sig) & (sig > 0) & np.isfinite(X[..., None, 0])
    if valid is not None:
        ok &= np.broadcast_to(np.asarray(valid, bool), d.shape[:-1])
    d = np.where(ok[..., None], d, [0.0, 0.0, 1.0])
    rho = np.linalg.norm(np.nan_to_num(X)[..., None, :] - o, axis=-1)
    rho = np.where(ok & (rho > 0), rho, 1.0)
    w = np.where(ok, 1.0 / (np.where(ok, sig, 1.0) * rho) ** 2, 0.0)       # (..., N)
    P = np.eye(3) - d[..., :, None] * d[..., None, :]                      # (..., N, 3, 3)
    H = np.einsum("...n,...nij->...ij", w, P)
    with np.errstate(invalid="ignore", divide="ignore"):
        det = np.linalg.det(H)
        good = np.isfinite(det) & (np.abs(det) > 0) & (ok.sum(-1) >= 2)
        Hinv = np.linalg.inv(np.where(good[..., None, None], H, np.eye(3)))
    # e_j x d for the three axes: (..., N, 3 axes, 3)
    turned = np.moveaxis(np.cross(np.eye(3)[:, None, :], d[..., None, :, :]), -3, -2)
    J = np.einsum("...ik,...njk->...nji", Hinv, (w * rho)[..., None, None] * turned)
    return np.where(good[..., None, None, None], J, np.nan)


def orientation_covariance(origins_enu, rays_enu, points_enu, sigma_rad, rot_sigma_rad,
                           valid=None) -> np.ndarray:
    """Covariance (..., 3, 3) m^2 of triangulated points from the sites' orientation errors.

    ``sum_kj s_kj^2 J_kj J_kj^T`` with ``J`` of :func:`orientation_jacobian`: each site's
    rotation is one error shared by all its rays (a bias of the whole track, which no
    smoothing averages away); the sites' rotations are independent.

    Parameters
    ----------
    origins_enu, rays_enu, points_enu, sigma_rad, valid : as :func:`orientation_jacobian`
    rot_sigma_rad : (N, 3) per site, 1-sigma of its rotation about east, north and up (rad):
        two tilt components and the heading
    """
    n = np.shape(rays_enu)[-2]
    s_rot = np.asarray(rot_sigma_rad, float)
    if s_rot.shape != (n, 3):
        raise GeometryError(f"rot_sigma_rad must be (N, 3) = ({n}, 3), got {s_rot.shape}")
    J = orientation_jacobian(origins_enu, rays_enu, points_enu, sigma_rad, valid)
    return np.einsum("...nji,...njk,nj->...ik", J, J, s_rot ** 2)


def predicted_sigma_m(points_enu, sites_enu, sigma_rad: float) -> np.ndarray:
    """Predicted 1-sigma 3D error (m) of triangulating ``points_enu`` (..., 3) from all sites.

    ``sites_enu`` (N, 3); every site is assumed to see every point with isotropic angular
    sigma ``sigma_rad``. This is sqrt(trace) of the inverse Fisher information, usable for
    planning where to place cameras (a geometric dilution of precision times sigma).
    """
    p = as_vectors(points_enu, "points_enu")
    s = as_vectors(sites_enu, "sites_enu")
    v = np.moveaxis(p[..., None, :] - s, (-1, -2), (0, 1))  # (3, N, ...)
    rho2 = (v ** 2).sum(0)
    u = v / np.sqrt(rho2)
    _, inv, _ = _sym3_solve(*_normal_matrix(1.0 / (rho2 * sigma_rad ** 2), *u), 0.0, 0.0, 0.0)
    return np.sqrt(inv[0] + inv[3] + inv[5])


def paper_forward_intersection(site_a_enu, site_b_enu, azimuth_a_deg, elevation_a_deg,
                               azimuth_b_deg) -> np.ndarray:
    """The paper's two-site forward intersection, equations (3)-(5), as a reference.

    Surveying axes: x = north, y = east, azimuths read clockwise from x, so
    ``m = tan(azimuth)`` is the slope dy/dx of a horizontal ray. Height from site A only:
    ``Pz = Az + D tan(elevation_A)``. Breaks down (divides by ~0 or by infinity) when both
    azimuths approach 90 or 270 degrees, or when the two azimuths are equal. The paper's
    "measure" equations (6)-(7) are printed identical to (3)-(4), so they add nothing here.

    Returns ENU points (..., 3), metres.
    """
    a = as_vectors(site_a_enu, "site_a_enu")
    b = as_vectors(site_b_enu, "site_b_enu")
    Ax, Ay, Az = a[..., 1], a[..., 0], a[..., 2]
    Bx, By = b[..., 1], b[..., 0]
    m1 = np.tan(np.radians(azimuth_a_deg))
    m2 = np.tan(np.radians(azimuth_b_deg))
    m3 = np.tan(np.radians(elevation_a_deg))
    with np.errstate(divide="ignore", invalid="ignore"):
        Px = (m2 * Bx - m1 * Ax + Ay - By) / (m2 - m1)   # eq. (3)
        Py = m1 * (Px - Ax) + Ay                          # eq. (4)
    D = np.hypot(Px - Ax, Py - Ay)
    Pz = Az + D * m3                                      # eq. (5)
    return np.stack(np.broadcast_arrays(Py, Px, Pz), axis=-1)
