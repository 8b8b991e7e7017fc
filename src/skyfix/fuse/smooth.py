"""Rauch-Tung-Striebel smoother on a constant-velocity (white-noise acceleration) model.

State ``[east, north, up, ve, vn, vu]`` (m, m/s); measurements are triangulated points with
their full 3x3 covariance (long along the rays' bisector when rays converge at small
angles, which a Kalman update weights correctly). The process noise spectral density ``q``
(m^2/s^3; the variance of the velocity's random walk per second) is chosen by maximum
likelihood of the innovations over a grid, so the amount of smoothing follows the data: a
steady approach gets long effective windows, a turning or accelerating aircraft short ones.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["SmoothResult", "rts_smooth"]


@dataclass(frozen=True)
class SmoothResult:
    """Smoothed states at the measurement times.

    p_enu (E, 3) m, v_enu (E, 3) m/s, cov (E, 6, 6) (position block first), q (m^2/s^3)
    chosen, loglik (per q in the grid).
    """

    p_enu: np.ndarray
    v_enu: np.ndarray
    cov: np.ndarray
    q: float
    loglik: np.ndarray


def _FQ(dt: np.ndarray, q: np.ndarray):
    """Transition (K, 6, 6) and process noise (K, 6, 6) for a step dt and densities q (K,)."""
    K = len(q)
    F = np.tile(np.eye(6), (K, 1, 1))
    F[:, :3, 3:] = dt * np.eye(3)
    Q = np.zeros((K, 6, 6))
    e = np.eye(3)
    Q[:, :3, :3] = (q * dt ** 3 / 3)[:, None, None] * e
    Q[:, :3, 3:] = (q * dt ** 2 / 2)[:, None, None] * e
    Q[:, 3:, :3] = Q[:, :3, 3:]
    Q[:, 3:, 3:] = (q * dt)[:, None, None] * e
    return F, Q


def _filter(t, z, R, q, v_sigma0):
    K, E = len(q), len(t)
    x = np.zeros((K, 6))
    x[:, :3] = z[0]
    P = np.zeros((K, 6, 6))
    P[:, :3, :3] = R[0]
    P[:, 3:, 3:] = v_sigma0 ** 2 * np.eye(3)
    xs_p = np.empty((E, K, 6))
    Ps_p = np.empty((E, K, 6, 6))
    xs_f = np.empty((E, K, 6))
    Ps_f = np.empty((E, K, 6, 6))
    ll = np.zeros(K)
    I6 = np.eye(6)
    for k in range(E):
        if k:
            F, Q = _FQ(t[k] - t[k - 1], q)
            x = np.einsum("kij,kj->ki", F, x)
            P = F @ P @ F.transpose(0, 2, 1) + Q
        xs_p[k], Ps_p[k] = x, P
        if k == 0:
            xs_f[k], Ps_f[k] = x, P
            continue
        S = P[:, :3, :3] + R[k]
        nu = z[k] - x[:, :3]
        Sinv = np.linalg.inv(S)
        G = P[:, :, :3] @ Sinv                       # Kalman gain (K, 6, 3)
        x = x + np.einsum("kij,kj->ki", G, nu)
        IKH = I6 - np.concatenate([G, np.zeros((K, 6, 3))], axis=2)
        P = IKH @ P @ IKH.transpose(0, 2, 1) + G @ R[k] @ G.transpose(0, 2, 1)
        _, logdet = np.linalg.slogdet(S)
        ll -= 0.5 * (np.einsum("ki,kij,kj->k", nu, Sinv, nu) + logdet + 3 * math.log(2 * math.pi))
        xs_f[k], Ps_f[k] = x, P
    return xs_p, Ps_p, xs_f, Ps_f, ll


def rts_smooth(t_s, z_enu, R_enu, q_grid=(0.003, 0.03, 0.3, 3.0, 30.0),
               v_sigma0_mps: float = 150.0) -> SmoothResult:
    """Smooth triangulated points ``z_enu`` (E, 3) with covariances ``R_enu`` (E, 3, 3).

    ``t_s`` (E,) strictly increasing. The process noise density is the grid value of
    highest innovation likelihood. Returns positions, velocities and covariances at ``t_s``.
    """
    t = np.asarray(t_s, float)
    z = np.asarray(z_enu, float)
    R = np.asarray(R_enu, float)
    R = 0.5 * (R + R.transpose(0, 2, 1))
    q = np.asarray(q_grid, float)
    E = len(t)
    if E < 2:
        cov = np.zeros((E, 6, 6))
        cov[:, :3, :3] = R
        cov[:, 3:, 3:] = v_sigma0_mps ** 2 * np.eye(3)
        return SmoothResult(z.copy(), np.zeros_like(z), cov, float(q[0]), np.zeros(len(q)))
    _, _, _, _, ll = _filter(t, z, R, q, v_sigma0_mps)
    best = int(np.argmax(ll))
    qb = q[best:best + 1]
    xp, Pp, xf, Pf, _ = _filter(t, z, R, qb, v_sigma0_mps)
    xs = xf[:, 0].copy()
    Ps = Pf[:, 0].copy()
    for k in range(E - 2, -1, -1):
        F, _Q = _FQ(t[k + 1] - t[k], qb)
        C = Pf[k, 0] @ F[0].T @ np.linalg.inv(Pp[k + 1, 0])
        xs[k] = xf[k, 0] + C @ (xs[k + 1] - xp[k + 1, 0])
        Ps[k] = Pf[k, 0] + C @ (Ps[k + 1] - Pp[k + 1, 0]) @ C.T
    Ps = 0.5 * (Ps + Ps.transpose(0, 2, 1))
    return SmoothResult(xs[:, :3], xs[:, 3:], Ps, float(q[best]), ll)
