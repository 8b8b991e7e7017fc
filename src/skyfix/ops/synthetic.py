"""Simulated airfield traffic in the runway frame, for tests and demonstrations.

Each generator returns (t_s (N,), p_runway_m (N, 3)) for one whole flight, starting at
t = 0, for a runway of ``length_m`` centred on the runway point, moving along +x (use
:func:`reverse` for the reciprocal direction). :func:`camera_view` keeps the part a camera
site would locate (within range and above a minimum elevation).
"""

from __future__ import annotations

import numpy as np

__all__ = ["arrival", "departure", "touch_and_go", "overflight", "hover", "reverse",
           "camera_view"]

_RATE_HZ = 2.0


def _profile(x: np.ndarray, z: np.ndarray, speed: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Resample a path given at dense x (with speeds) in time."""
    ds = np.hypot(np.diff(x), np.diff(z))
    t = np.concatenate([[0.0], np.cumsum(ds / (0.5 * (speed[1:] + speed[:-1])))])
    tt = np.arange(0.0, t[-1], 1.0 / _RATE_HZ)
    return tt, np.column_stack([np.interp(tt, t, x), np.zeros_like(tt), np.interp(tt, t, z)])


def arrival(length_m: float = 2500.0, glide_deg: float = 3.0, speed_mps: float = 65.0,
            start_m: float = 6000.0, roll: bool = True):
    """Straight-in arrival on a ``glide_deg`` glide path, touchdown 300 m past the threshold."""
    x_td = -length_m / 2 + 300.0
    x = np.linspace(x_td - start_m, x_td, 2000)
    z = np.tan(np.radians(glide_deg)) * (x_td - x)
    v = np.full_like(x, speed_mps)
    if roll:
        xr = np.linspace(x_td, x_td + 1200.0, 400)[1:]
        x, z = np.concatenate([x, xr]), np.concatenate([z, np.zeros_like(xr)])
        v = np.concatenate([v, np.linspace(speed_mps, 15.0, len(xr))])
    return _profile(x, z, v)


def departure(length_m: float = 2500.0, climb_deg: float = 7.0, speed_mps: float = 75.0,
              end_m: float = 6000.0):
    """Take-off roll from the threshold, lift-off after 1000 m, constant climb."""
    x0 = -length_m / 2 + 50.0
    xr = np.linspace(x0, x0 + 1000.0, 300)
    xa = np.linspace(x0 + 1000.0, x0 + 1000.0 + end_m, 2000)[1:]
    x = np.concatenate([xr, xa])
    z = np.concatenate([np.zeros_like(xr), np.tan(np.radians(climb_deg)) * (xa - xr[-1])])
    v = np.concatenate([np.linspace(10.0, speed_mps, len(xr)), np.full_like(xa, speed_mps)])
    return _profile(x, z, v)


def touch_and_go(length_m: float = 2500.0, glide_deg: float = 3.0, climb_deg: float = 6.0,
                 speed_mps: float = 40.0, start_m: float = 4000.0):
    """Approach on the glide path, 600 m on the runway, climb away."""
    x_td = -length_m / 2 + 300.0
    xa = np.linspace(x_td - start_m, x_td, 1500)
    xr = np.linspace(x_td, x_td + 600.0, 200)[1:]
    xc = np.linspace(x_td + 600.0, x_td + 600.0 + start_m, 1500)[1:]
    x = np.concatenate([xa, xr, xc])
    z = np.concatenate([np.tan(np.radians(glide_deg)) * (x_td - xa), np.zeros_like(xr),
                        np.tan(np.radians(climb_deg)) * (xc - xr[-1])])
    return _profile(x, z, np.full_like(x, speed_mps))


def overflight(course_offset_deg: float = 70.0, height_m: float = 400.0, offset_m: float = 0.0,
               speed_mps: float = 90.0, half_length_m: float = 5000.0, climb_deg: float = 0.0):
    """Straight pass at ``course_offset_deg`` from the runway axis, passing ``offset_m`` to
    the left of the runway point at ``height_m``."""
    a = np.radians(course_offset_deg)
    s = np.arange(-half_length_m, half_length_m, speed_mps / _RATE_HZ)
    t = (s - s[0]) / speed_mps
    p = np.column_stack([s * np.cos(a) - offset_m * np.sin(a),
                         -s * np.sin(a) + offset_m * np.cos(a),
                         height_m + np.tan(np.radians(climb_deg)) * s])
    return t, p


def hover(x_m: float = 300.0, y_m: float = 500.0, height_m: float = 40.0, hover_s: float = 60.0,
          speed_mps: float = 35.0, seed: int = 0):
    """Helicopter: arrives at ``speed_mps``, hovers ``hover_s`` seconds (slight drift), leaves."""
    rng = np.random.default_rng(seed)
    dt = 1.0 / _RATE_HZ
    leg = np.arange(-2000.0, 0.0, speed_mps * dt)
    p_in = np.column_stack([x_m + leg, np.full_like(leg, y_m), height_m + 0.05 * -leg])
    nh = int(hover_s / dt)
    drift = np.cumsum(rng.normal(0, 0.15, (nh, 3)), axis=0) * [1, 1, 0.3]
    p_h = np.array([x_m, y_m, height_m]) + drift
    p_out = np.column_stack([p_h[-1, 0] + np.zeros_like(leg), p_h[-1, 1] - leg[::-1] - 2000,
                             p_h[-1, 2] + 0.05 * (-leg[::-1] - 2000) * -1])
    p = np.vstack([p_in, p_h, p_out])
    return np.arange(len(p)) * dt, p


def reverse(path):
    """The same flight in the reciprocal runway direction (rotated 180 deg about z)."""
    t, p = path
    return t, p * np.array([-1.0, -1.0, 1.0])


def camera_view(path, site_m=(0.0, 400.0, 0.0), range_m: float = 2500.0,
                min_elevation_deg: float = 1.0):
    """The part of a flight a camera at ``site_m`` (runway frame) would locate."""
    t, p = path
    d = p - np.asarray(site_m, float)
    h = np.hypot(d[:, 0], d[:, 1])
    el = np.degrees(np.arctan2(d[:, 2], h))
    keep = (h <= range_m) & ((el >= min_elevation_deg) | (h < 300.0))
    idx = np.flatnonzero(keep)
    if len(idx) == 0:
        return t[:0], p[:0]
    return t[idx[0]: idx[-1] + 1], p[idx[0]: idx[-1] + 1]
