"""Rauch-Tung-Striebel smoother on a constant-velocity (white-noise acceleration) model.

State ``[east, north, up, ve, vn, vu]`` (m, m/s); measurements are triangulated points with
their full 3x3 covariance (long along the rays' bisector when rays converge at small
angles, which a Kalman update weights correctly). The process noise spectral density ``q``
(m^2/s^3; the variance of the velocity's random walk per second) is chosen by maximum
likelihood of the innovations over a grid, so the amount of smoothing follows the data: a
steady approach gets long effective windows, a turning or accelerating aircraft short ones.
:func:`local_process_noise` chooses it per epoch, from the innovations within a window
around it, so that a stretch of worse rays (a close pass) does not set the smoothing of
the whole track.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["SmoothResult", "rts_smooth", "local_process_noise"]

D2_CAP = 16.27   # chi-square(3) quantile 0.999
# the robust filter's down-weighting stops after this long (s) of consecutive gated epochs:
# a run that long is the motion model failing (a turn under a small process noise), not
# outliers, and down-weighting it would let the filter drift away for good
ROBUST_MAX_RUN_S = 1.0


@dataclass(frozen=True)
class SmoothResult:
    """Smoothed states at the measurement times.

    p_enu (E, 3) m, v_enu (E, 3) m/s, cov (E, 6, 6) (position block first), q (m^2/s^3)
    chosen (the largest, where it varies along the track), loglik (per q in the grid),
    q_epoch (E,) the density used for the step into each epoch.
    """

    p_enu: np.ndarray
    v_enu: np.ndarray
    cov: np.ndarray
    q: float
    loglik: np.ndarray
    q_epoch: np.ndarray | None = None


def _FQ(dt, q: np.ndarray):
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


def _filter(t, z, R, q, v_sigma0, d2_cap: float = np.inf, robust: bool = False):
    """Kalman filter for K process-noise hypotheses at once. ``q`` (K,) constant densities or
    (E, K), row k being the density of the step into epoch k. Returns predicted and
    filtered states and covariances (E, K, ...) and the innovation log-likelihood of each
    epoch (E, K) (0 at the first), its squared Mahalanobis distance capped at ``d2_cap``.
    ``robust``: an epoch whose innovation's squared distance d2 exceeds ``d2_cap`` has its
    measurement covariance scaled by d2 / d2_cap (a Huber-type weight), so that it moves
    the state as a measurement on that gate would; not beyond ``ROBUST_MAX_RUN_S`` of
    consecutive such epochs (the model, not the measurements, is then wrong)."""
    E = len(t)
    q = np.asarray(q, float)
    qe = np.broadcast_to(q, (E, q.shape[-1]))
    K = qe.shape[1]
    x = np.zeros((K, 6))
    x[:, :3] = z[0]
    P = np.zeros((K, 6, 6))
    P[:, :3, :3] = R[0]
    P[:, 3:, 3:] = v_sigma0 ** 2 * np.eye(3)
    xs_p = np.empty((E, K, 6))
    Ps_p = np.empty((E, K, 6, 6))
    xs_f = np.empty((E, K, 6))
    Ps_f = np.empty((E, K, 6, 6))
    ll = np.zeros((E, K))
    I6 = np.eye(6)
    run0 = np.full(K, np.nan)   # time of the first epoch of the current gated run
    for k in range(E):
        if k:
            F, Q = _FQ(t[k] - t[k - 1], qe[k])
            x = np.einsum("kij,kj->ki", F, x)
            P = F @ P @ F.transpose(0, 2, 1) + Q
        xs_p[k], Ps_p[k] = x, P
        if k == 0:
            xs_f[k], Ps_f[k] = x, P
            continue
        Rk = np.broadcast_to(R[k], (K, 3, 3))
        S = P[:, :3, :3] + Rk
        nu = z[k] - x[:, :3]
        Sinv = np.linalg.inv(S)
        if robust:
            d2 = np.einsum("ki,kij,kj->k", nu, Sinv, nu)
            w = np.maximum(1.0, d2 / d2_cap)
            gated = w > 1
            run0 = np.where(gated, np.where(np.isnan(run0), t[k], run0), np.nan)
            w = np.where(gated & (t[k] - run0 > ROBUST_MAX_RUN_S), 1.0, w)
            if np.any(w > 1):
                Rk = Rk * w[:, None, None]
                S = P[:, :3, :3] + Rk
                Sinv = np.linalg.inv(S)
        G = P[:, :, :3] @ Sinv                       # Kalman gain (K, 6, 3)
        x = x + np.einsum("kij,kj->ki", G, nu)
        IKH = I6 - np.concatenate([G, np.zeros((K, 6, 3))], axis=2)
        P = IKH @ P @ IKH.transpose(0, 2, 1) + G @ Rk @ G.transpose(0, 2, 1)
        _, logdet = np.linalg.slogdet(S)
        d2 = np.minimum(np.einsum("ki,kij,kj->k", nu, Sinv, nu), d2_cap)
        ll[k] = -0.5 * (d2 + logdet + 3 * math.log(2 * math.pi))
        xs_f[k], Ps_f[k] = x, P
    return xs_p, Ps_p, xs_f, Ps_f, ll


def _inputs(t_s, z_enu, R_enu) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Times (E,), points (E, 3) and their covariances (E, 3, 3), symmetrized, as float."""
    R = np.asarray(R_enu, float)
    return np.asarray(t_s, float), np.asarray(z_enu, float), 0.5 * (R + R.transpose(0, 2, 1))


def _peak_log(grid: np.ndarray, ll: np.ndarray) -> np.ndarray:
    """The maximum of ``ll`` (..., K) over the grid, refined by a parabola in log(q) through
    the best point and its neighbours (clipped to the grid's ends). Returns q (...)."""
    lg = np.log(grid)
    j = np.argmax(ll, axis=-1)
    out = lg[j].astype(float)
    if len(grid) < 3:
        return np.exp(out)
    jc = np.clip(j, 1, len(grid) - 2)
    y0 = np.take_along_axis(ll, (jc - 1)[..., None], -1)[..., 0]
    y1 = np.take_along_axis(ll, jc[..., None], -1)[..., 0]
    y2 = np.take_along_axis(ll, (jc + 1)[..., None], -1)[..., 0]
    x0, x1, x2 = lg[jc - 1], lg[jc], lg[jc + 1]
    # vertex of the parabola through three (generally unevenly spaced) points
    d = (x0 - x1) * (x0 - x2) * (x1 - x2)
    a = (x2 * (y1 - y0) + x1 * (y0 - y2) + x0 * (y2 - y1))
    b = (x2 ** 2 * (y0 - y1) + x1 ** 2 * (y2 - y0) + x0 ** 2 * (y1 - y2))
    inner = (j == jc) & (a * d < 0)                  # concave: a maximum
    with np.errstate(divide="ignore", invalid="ignore"):
        xv = np.where(inner, -b / (2 * np.where(a == 0, 1, a)), out)
    xv = np.clip(xv, x0, x2)
    return np.exp(np.where(inner, xv, out))


def local_process_noise(t_s, z_enu, R_enu, grid, window_s: float, stride: int = 1,
                        v_sigma0_mps: float = 150.0) -> np.ndarray:
    """Process-noise density (m^2/s^3) for each epoch (E,): the maximum likelihood over the
    innovations within +-``window_s`` / 2 of it, on a log-q parabola through the grid.

    The likelihood is judged on every ``stride``-th epoch (several phases), where the
    measurement errors are about independent (see skyfix.fuse.core); ``R_enu`` should hold
    their full covariance. ``window_s`` = inf gives one value for the track (the global
    maximum). With fewer than 8 epochs per phase, the whole track is one window.

    Robust to a few bad epochs: each innovation's squared Mahalanobis distance counts at
    most ``D2_CAP`` (chi-square(3) 0.999), so that one outlier the triangulation let through
    cannot buy a large q for its window (a manoeuvre raises many epochs' innovations and
    still does).
    """
    t, z, R = _inputs(t_s, z_enu, R_enu)
    g = np.asarray(grid, float)
    E = len(t)
    if E < 2 or len(g) < 2:
        return np.full(E, float(g[0]) if len(g) == 1 else float(np.median(g)))
    stride = max(1, int(stride))
    if E // stride < 8:
        stride = 1
    ll_t, ll_v = [], []
    for phase in range(0, stride, max(1, stride // 4)):
        idx = np.arange(phase, E, stride)
        if len(idx) < 8 and stride > 1:
            continue
        *_, ll = _filter(t[idx], z[idx], R[idx], g, v_sigma0_mps, D2_CAP)
        # the first epochs' innovations carry the velocity prior: left out
        ll_t.append(t[idx][2:])
        ll_v.append(ll[2:])
    if not ll_t:
        return np.full(E, float(g[0]))
    tt = np.concatenate(ll_t)
    vv = np.concatenate(ll_v)
    o = np.argsort(tt, kind="stable")
    tt, vv = tt[o], vv[o]
    cs = np.vstack([np.zeros((1, len(g))), np.cumsum(vv, axis=0)])
    if not np.isfinite(window_s):
        return np.full(E, float(_peak_log(g, cs[-1])))
    lo = np.searchsorted(tt, t - window_s / 2, side="left")
    hi = np.searchsorted(tt, t + window_s / 2, side="right")
    return _peak_log(g, cs[hi] - cs[lo])


def rts_smooth(t_s, z_enu, R_enu, q_grid=(0.003, 0.03, 0.3, 3.0, 30.0),
               v_sigma0_mps: float = 150.0, q_epoch=None, robust: bool = False
               ) -> SmoothResult:
    """Smooth triangulated points ``z_enu`` (E, 3) with covariances ``R_enu`` (E, 3, 3).

    ``t_s`` (E,) strictly increasing. The process noise density is the grid value of
    highest innovation likelihood, or ``q_epoch`` (E,) (m^2/s^3, the density of the step
    into each epoch, e.g. from :func:`local_process_noise`) where given. ``robust``: an
    epoch whose innovation lies beyond the chi-square(3) 0.999 gate is down-weighted to it
    (its covariance scaled up), a few outliers the triangulation let through then pull the
    track less. Returns positions, velocities and covariances at ``t_s``.
    """
    t, z, R = _inputs(t_s, z_enu, R_enu)
    q = np.asarray(q_grid, float)
    E = len(t)
    if E < 2:
        cov = np.zeros((E, 6, 6))
        cov[:, :3, :3] = R
        cov[:, 3:, 3:] = v_sigma0_mps ** 2 * np.eye(3)
        q0 = float(q[0]) if q_epoch is None or not E else float(np.asarray(q_epoch)[0])
        return SmoothResult(z.copy(), np.zeros_like(z), cov, q0, np.zeros(len(q)),
                            np.full(E, q0))
    if q_epoch is None:
        *_, ll = _filter(t, z, R, q, v_sigma0_mps)
        ll = ll.sum(0)
        best = int(np.argmax(ll))
        qe = np.full((E, 1), q[best])
    else:
        qe = np.asarray(q_epoch, float).reshape(E, 1)
        if not np.all(np.isfinite(qe)) or np.any(qe <= 0):
            raise ValueError("q_epoch must be positive and finite")
    xp, Pp, xf, Pf, ll1 = _filter(t, z, R, qe, v_sigma0_mps, D2_CAP if robust else np.inf,
                                  robust)
    if q_epoch is not None:
        ll = np.array([ll1.sum()])
    xs = xf[:, 0].copy()
    Ps = Pf[:, 0].copy()
    for k in range(E - 2, -1, -1):
        F, _Q = _FQ(t[k + 1] - t[k], qe[k + 1])
        C = Pf[k, 0] @ F[0].T @ np.linalg.inv(Pp[k + 1, 0])
        xs[k] = xf[k, 0] + C @ (xs[k + 1] - xp[k + 1, 0])
        Ps[k] = Pf[k, 0] + C @ (Ps[k + 1] - Pp[k + 1, 0]) @ C.T
    Ps = 0.5 * (Ps + Ps.transpose(0, 2, 1))
    return SmoothResult(xs[:, :3], xs[:, 3:], Ps, float(qe.max()), ll, qe[:, 0].copy())
