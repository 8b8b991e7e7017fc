"""Emission time, emission geometry and back-propagation of levels to the source.

Coordinates are receiver-local Cartesian metres (the receiver at the origin, z up); any
Cartesian frame works for the emission time and angle. Times are UTC POSIX seconds.

Model (free field above an optional ground plane)::

    t_r - t_e = |p(t_e) - receiver| / c(T)                       (emission time)
    L_p,b = L_W,b - 10 log10(4 pi r^2) - alpha_b r + dL_ground,b  (band b)

with alpha_b from ISO 9613-1 at the band's exact midband frequency.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Path3D", "solve_emission_time", "emission_geometry", "ground_correction_db",
           "spreading_db", "GROUND_MODELS"]

GROUND_MODELS = ("none", "+3", "+6", "image")


@dataclass
class Path3D:
    """A flight path: sorted times (N,), positions (N, 3) m, velocities (N, 3) m/s.

    Positions are interpolated linearly between samples; velocities are smoothed node
    velocities (central differences over about ``window_s``), interpolated linearly.
    """

    t_s: np.ndarray
    p_m: np.ndarray
    v_mps: np.ndarray

    @classmethod
    def from_samples(cls, t_s, p_m, v_mps=None, window_s: float = 1.0) -> "Path3D":
        t = np.asarray(t_s, float)
        p = np.asarray(p_m, float).reshape(-1, 3)
        order = np.argsort(t, kind="stable")
        t, p = t[order], p[order]
        keep = np.concatenate([[True], np.diff(t) > 0])
        t, p = t[keep], p[keep]
        if len(t) < 2:
            raise ValueError("a path needs at least two distinct times")
        lo = np.searchsorted(t, t - window_s / 2, side="left")
        hi = np.searchsorted(t, t + window_s / 2, side="right") - 1
        lo = np.minimum(lo, np.maximum(hi - 1, 0))
        hi = np.maximum(hi, np.minimum(lo + 1, len(t) - 1))
        v = (p[hi] - p[lo]) / (t[hi] - t[lo])[:, None]
        if v_mps is not None:  # given velocities where finite, differences elsewhere
            vg = np.asarray(v_mps, float).reshape(-1, 3)[order][keep]
            ok = np.all(np.isfinite(vg), axis=1)
            v[ok] = vg[ok]
        return cls(t, p, v)

    @property
    def t_start(self) -> float:
        return float(self.t_s[0])

    @property
    def t_end(self) -> float:
        return float(self.t_s[-1])

    def position(self, t) -> np.ndarray:
        """Positions (..., 3) at times ``t``; linear extrapolation outside the span."""
        t = np.asarray(t, float)
        i = np.clip(np.searchsorted(self.t_s, t) - 1, 0, len(self.t_s) - 2)
        w = (t - self.t_s[i]) / (self.t_s[i + 1] - self.t_s[i])
        return self.p_m[i] + w[..., None] * (self.p_m[i + 1] - self.p_m[i])

    def velocity(self, t) -> np.ndarray:
        """Smoothed velocities (..., 3) at times ``t`` (held constant outside the span)."""
        t = np.clip(np.asarray(t, float), self.t_s[0], self.t_s[-1])
        return np.stack([np.interp(t, self.t_s, self.v_mps[:, j]) for j in range(3)], axis=-1)


def solve_emission_time(path: Path3D, t_reception_s, receiver_m, c_mps: float,
                        tol_s: float = 1e-8, max_iter: int = 50) -> tuple[np.ndarray, np.ndarray]:
    """Emission times t_e with t_r - t_e = |p(t_e) - receiver| / c, vectorized.

    Newton iterations on f(t_e) = t_r - t_e - r(t_e)/c, whose derivative -1 - (v . u)/c is
    negative for a subsonic source, so the root is unique.

    Returns
    -------
    t_e : (N,) emission times, s
    inside : (N,) bool, the emission time lies within the path's time span
    """
    t_ref = path.t_start  # work in seconds since the path start: 1e-9 s resolution, not 2e-7
    ts = path.t_s - t_ref
    tr = np.atleast_1d(np.asarray(t_reception_s, float)) - t_ref
    rcv = np.asarray(receiver_m, float)

    def pos(t):
        i = np.clip(np.searchsorted(ts, t) - 1, 0, len(ts) - 2)
        w = (t - ts[i]) / (ts[i + 1] - ts[i])
        return i, path.p_m[i] + w[:, None] * (path.p_m[i + 1] - path.p_m[i])

    te = tr - np.linalg.norm(pos(tr)[1] - rcv, axis=-1) / c_mps
    for _ in range(max_iter):
        i, p = pos(te)
        d = p - rcv
        r = np.linalg.norm(d, axis=-1)
        f = tr - te - r / c_mps
        # slope of the piecewise-linear path on the current segment
        vseg = (path.p_m[i + 1] - path.p_m[i]) / (ts[i + 1] - ts[i])[:, None]
        dfdt = -1.0 - np.sum(vseg * d, axis=-1) / (np.maximum(r, 1e-9) * c_mps)
        step = f / np.minimum(dfdt, -1e-3)
        te = te - step
        if np.all(np.abs(step) < tol_s):
            break
    te = te + t_ref
    inside = (te >= path.t_start) & (te <= path.t_end)
    return te, inside


def emission_geometry(path: Path3D, t_emission_s, receiver_m):
    """Source position, slant range, emission angle and elevation seen from the receiver.

    The emission angle is the angle at the source between the flight direction (velocity)
    and the direction from the source to the receiver: 0 deg ahead, 90 deg broadside,
    180 deg behind.

    Returns
    -------
    p_m (N, 3), range_m (N,), emission_angle_rad (N,), elevation_rad (N,) (of the source
    above the receiver's horizontal plane), speed_mps (N,)
    """
    p = path.position(t_emission_s)
    d = np.asarray(receiver_m, float) - p
    r = np.linalg.norm(d, axis=-1)
    v = path.velocity(t_emission_s)
    speed = np.linalg.norm(v, axis=-1)
    cosang = np.sum(v * d, axis=-1) / np.maximum(speed * r, 1e-12)
    ang = np.arccos(np.clip(cosang, -1.0, 1.0))
    ang = np.where(speed > 1e-6, ang, np.nan)
    el = np.arctan2(-d[..., 2], np.hypot(d[..., 0], d[..., 1]))
    return p, r, ang, el, speed


def sideline_angle(path: Path3D, t_emission_s, receiver_m) -> np.ndarray:
    """Angle of the receiver around the flight axis, radians: 0 straight below the path,
    positive to the left of the flight direction, +-pi above (the azimuthal directivity
    angle that goes with the polar emission angle)."""
    p = path.position(t_emission_s)
    d = np.asarray(receiver_m, float) - p
    v = path.velocity(t_emission_s)
    vh = v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-12)
    left = np.cross(np.array([0.0, 0.0, 1.0]), vh)
    left /= np.maximum(np.linalg.norm(left, axis=-1, keepdims=True), 1e-12)
    down = np.cross(left, vh)
    return np.arctan2(np.sum(d * left, axis=-1), np.sum(d * down, axis=-1))


def spreading_db(range_m) -> np.ndarray:
    """Spherical spreading loss 10 log10(4 pi r^2), dB (L_p = L_W - this)."""
    return 10.0 * np.log10(4.0 * np.pi * np.asarray(range_m, float) ** 2)


def ground_correction_db(model: str, source_m, receiver_m, height_m: float,
                         alpha_db_per_m) -> np.ndarray:
    """Level added by the ground at the receiver, dB, shape (N, B) for alpha (B,).

    ``none``: free field (0 dB). ``+3``: incoherent reflection from hard ground (+3 dB, the
    usual allowance for a microphone at 1.2-1.5 m). ``+6``: pressure doubling (a microphone
    mounted on a ground plate, as in aircraft noise certification). ``image``: incoherent
    image source for rigid flat ground at ``height_m`` below the receiver:
    10 log10(1 + (r1/r2)^2 10^(-alpha (r2 - r1)/10)); no interference, which band
    averaging mostly smooths out except at low frequencies with low microphones.
    """
    alpha = np.atleast_1d(np.asarray(alpha_db_per_m, float))
    src = np.asarray(source_m, float).reshape(-1, 3)
    n = len(src)
    if model == "none":
        return np.zeros((n, len(alpha)))
    if model == "+3":
        return np.full((n, len(alpha)), 10.0 * np.log10(2.0))
    if model == "+6":
        return np.full((n, len(alpha)), 20.0 * np.log10(2.0))
    if model == "image":
        rcv = np.asarray(receiver_m, float)
        img = rcv - np.array([0.0, 0.0, 2.0 * height_m])
        r1 = np.linalg.norm(src - rcv, axis=-1)[:, None]
        r2 = np.linalg.norm(src - img, axis=-1)[:, None]
        return 10.0 * np.log10(1.0 + (r1 / r2) ** 2 * 10.0 ** (-alpha * (r2 - r1) / 10.0))
    raise ValueError(f"ground model must be one of {GROUND_MODELS}, got {model!r}")
