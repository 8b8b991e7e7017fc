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

__all__ = ["TriangulationFlag", "Triangulation", "triangulate", "predicted_sigma_m",
           "paper_forward_intersection", "inv3_sym"]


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


def inv3_sym(A: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Inverse and determinant of symmetric (..., 3, 3) matrices by the adjugate (fast)."""
    a, b, c = A[..., 0, 0], A[..., 0, 1], A[..., 0, 2]
    d, e, f = A[..., 1, 1], A[..., 1, 2], A[..., 2, 2]
    c00 = d * f - e * e
    c01 = c * e - b * f
    c02 = b * e - c * d
    c11 = a * f - c * c
    c12 = b * c - a * e
    c22 = a * d - b * b
    det = a * c00 + b * c01 + c * c02
    with np.errstate(divide="ignore", invalid="ignore"):
        inv_det = 1.0 / det
    inv = np.stack([np.stack([c00, c01, c02], -1),
                    np.stack([c01, c11, c12], -1),
                    np.stack([c02, c12, c22], -1)], -2) * inv_det[..., None, None]
    return inv, det


def _perp_basis(d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors (..., 3) orthogonal to unit d and to each other."""
    helper = np.where((np.abs(d[..., 2:3]) < 0.9), [0.0, 0.0, 1.0], [1.0, 0.0, 0.0])
    b1 = np.cross(d, helper)
    b1 /= np.linalg.norm(b1, axis=-1, keepdims=True)
    return b1, np.cross(d, b1)


def triangulate(origins_enu, rays_enu, sigma_rad=1e-3, valid=None, *, iterations: int = 3,
                min_convergence_deg: float = 2.0, ground_up_m: float | None = None
                ) -> Triangulation:
    """Intersect N >= 2 rays per epoch.

    Parameters
    ----------
    origins_enu : array (..., N, 3) or (N, 3), site positions, ENU metres
    rays_enu : array (..., N, 3), unit directions from each site, ENU
    sigma_rad : scalar or array broadcastable to (..., N), 1-sigma angular error per ray
    valid : bool array (..., N) or None; False rays are ignored (a site that did not see it)
    iterations : Gauss-Newton iterations after the linear solution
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
    d = d / np.linalg.norm(d, axis=-1, keepdims=True)
    sig = np.broadcast_to(np.asarray(sigma_rad, float), d.shape[:-1])
    ok = np.isfinite(d).all(-1) & np.isfinite(o).all(-1) & np.isfinite(sig) & (sig > 0)
    if valid is not None:
        ok &= np.broadcast_to(np.asarray(valid, bool), ok.shape)
    w = np.where(ok, 1.0 / np.where(ok, sig, 1.0) ** 2, 0.0)
    d0 = np.where(ok[..., None], d, 0.0)
    o0 = np.where(ok[..., None], o, 0.0)
    eye = np.eye(3)

    # linear closest point: sum_i w_i (I - d d^T)(X - o_i) = 0
    P = eye - d0[..., :, None] * d0[..., None, :]
    Pw = P * w[..., None, None]
    A = Pw.sum(-3)
    b = np.einsum("...nij,...nj->...i", Pw, o0)
    Ainv, det = inv3_sym(A)
    X = np.einsum("...ij,...j->...i", Ainv, b)

    # Gauss-Newton on angular residuals (tangent-plane components, radians)
    b1, b2 = _perp_basis(np.where(ok[..., None], d, [0.0, 0.0, 1.0]))
    H = A
    for _ in range(iterations + 1):
        v = X[..., None, :] - o0
        rho = np.linalg.norm(v, axis=-1)
        rho = np.where(ok & (rho > 0), rho, 1.0)
        uvec = v / rho[..., None]
        r1 = np.einsum("...i,...i->...", b1, uvec)
        r2 = np.einsum("...i,...i->...", b2, uvec)
        Pu = (eye - uvec[..., :, None] * uvec[..., None, :]) / rho[..., None, None]
        J1 = np.einsum("...i,...ij->...j", b1, Pu)
        J2 = np.einsum("...i,...ij->...j", b2, Pu)
        wk = w[..., None]
        H = np.einsum("...ni,...nj->...ij", J1 * wk, J1) + np.einsum("...ni,...nj->...ij", J2 * wk, J2)
        g = (J1 * (w * r1)[..., None] + J2 * (w * r2)[..., None]).sum(-2)
        Hinv, det = inv3_sym(H)
        if _ == iterations:
            break
        X = X - np.einsum("...ij,...j->...i", Hinv, g)

    n = ok.sum(-1)
    few = (n < 2) | ~np.isfinite(det) | (np.abs(det) == 0)
    v = X[..., None, :] - o
    cosang = np.einsum("...i,...i->...", v, d) / np.linalg.norm(v, axis=-1)
    resid = np.where(ok, np.arccos(np.clip(cosang, -1.0, 1.0)), np.nan)
    behind = np.any(ok & (np.einsum("...i,...i->...", v, d) < 0), axis=-1)
    dots = np.einsum("...ni,...mi->...nm", d0, d0)
    pair_ok = ok[..., :, None] & ok[..., None, :]
    conv = np.degrees(np.arccos(np.clip(np.where(pair_ok, dots, 1.0), -1.0, 1.0))).max(axis=(-2, -1))
    if ground_up_m is None:
        lowest = np.where(ok, o[..., 2], np.inf).min(-1)
        ground = lowest - 5.0
    else:
        ground = ground_up_m
    flags = np.zeros(n.shape, dtype=np.int64)
    flags |= np.where(few, int(TriangulationFlag.FEW_RAYS), 0)
    flags |= np.where(conv < min_convergence_deg, int(TriangulationFlag.ILL_CONDITIONED), 0)
    flags |= np.where(behind, int(TriangulationFlag.BEHIND_CAMERA), 0)
    flags |= np.where(X[..., 2] < ground, int(TriangulationFlag.BELOW_GROUND), 0)
    X = np.where(few[..., None], np.nan, X)
    cov = np.where(few[..., None, None], np.nan, Hinv)
    return Triangulation(point_enu=X, cov_enu=cov, residuals_rad=resid, convergence_deg=conv,
                         flags=flags, n_rays=n)


def predicted_sigma_m(points_enu, sites_enu, sigma_rad: float) -> np.ndarray:
    """Predicted 1-sigma 3D error (m) of triangulating ``points_enu`` (..., 3) from all sites.

    ``sites_enu`` (N, 3); every site is assumed to see every point with isotropic angular
    sigma ``sigma_rad``. This is sqrt(trace) of the inverse Fisher information, usable for
    planning where to place cameras (a geometric dilution of precision times sigma).
    """
    p = as_vectors(points_enu, "points_enu")
    s = as_vectors(sites_enu, "sites_enu")
    v = p[..., None, :] - s
    rho = np.linalg.norm(v, axis=-1)
    u = v / rho[..., None]
    P = (np.eye(3) - u[..., :, None] * u[..., None, :]) / (rho ** 2 * sigma_rad ** 2)[..., None, None]
    inv, _ = inv3_sym(P.sum(-3))
    return np.sqrt(np.trace(inv, axis1=-2, axis2=-1))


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
