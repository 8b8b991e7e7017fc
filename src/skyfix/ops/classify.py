"""Operation of one located flight judged from its path in the runway frame.

Runway frame (skyfix.frames): x along the runway heading, y to the left, z up, metres, origin
at the survey's runway point. The runway occupies x in [x_start_m, x_end_m] (see
:class:`RunwayGeometry`). Operations:

``hovering helicopter``  at least ``hover_min_s`` seconds with ground speed below
                         ``hover_speed_mps`` (checked first)
``touch-and-go``         aligned with the runway; descends to below ``touch_height_m`` over
                         the runway (interior minimum) and climbs away again
``arrival``              aligned; descends by at least ``min_dz_m`` and ends low
                         (``low_height_m``) or its height-vs-distance line meets the ground
                         within ``extrapolate_m`` of the runway; does not climb away
``departure``            aligned; climbs by at least ``min_dz_m`` and starts low or its line
                         meets the ground within ``extrapolate_m`` of the runway
``low approach``         aligned, V-shaped profile whose lowest point over the runway is
                         above ``touch_height_m`` but below ``low_approach_height_m`` (a
                         go-around or missed approach)
``overflight``           everything else
``unknown``              too short to judge (fewer than 3 points or under ``min_duration_s``)

Aligned: course within ``align_deg`` of the runway axis (either way) and median lateral
offset |y| within ``corridor_m``. The runway direction used is the runway heading the flight
moves along (``x`` increasing: the heading, else the reciprocal), as a designator "09"/"27".
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["RunwayGeometry", "ClassifyParams", "FlightSummary", "classify_flight",
           "runway_designator", "OPERATIONS"]

OPERATIONS = ("arrival", "departure", "touch-and-go", "overflight", "hovering helicopter",
              "low approach", "unknown")


@dataclass(frozen=True)
class RunwayGeometry:
    """Runway heading (deg true), along-runway extent in the runway frame, name."""

    heading_deg: float
    x_start_m: float = -1250.0
    x_end_m: float = 1250.0
    name: str = ""


@dataclass(frozen=True)
class ClassifyParams:
    align_deg: float = 30.0
    corridor_m: float = 600.0
    min_dz_m: float = 15.0
    low_height_m: float = 60.0
    touch_height_m: float = 25.0
    low_approach_height_m: float = 200.0
    over_runway_margin_m: float = 500.0
    extrapolate_m: float = 2000.0
    hover_speed_mps: float = 5.0
    hover_min_s: float = 10.0
    min_duration_s: float = 3.0
    speed_window_s: float = 2.0
    fast_speed_mps: float = 45.0


@dataclass
class FlightSummary:
    operation: str
    runway_direction: str
    course_deg: float
    lowest_height_m: float
    t_lowest_unix_s: float
    x_lowest_m: float
    median_speed_mps: float
    max_speed_mps: float
    hover_s: float
    track_class: str
    aligned: bool
    reason: str


def runway_designator(heading_deg: float) -> str:
    """Runway designator of a heading: 93 deg -> "09", 273 -> "27", 4 -> "36"."""
    n = int(round((heading_deg % 360.0) / 10.0)) % 36
    return f"{36 if n == 0 else n:02d}"


def _ground_speed(t: np.ndarray, p: np.ndarray, window_s: float) -> np.ndarray:
    lo = np.searchsorted(t, t - window_s / 2, side="left")
    hi = np.searchsorted(t, t + window_s / 2, side="right") - 1
    lo = np.minimum(lo, np.maximum(hi - 1, 0))
    hi = np.maximum(hi, np.minimum(lo + 1, len(t) - 1))
    dt = np.maximum(t[hi] - t[lo], 1e-9)
    return np.hypot(p[hi, 0] - p[lo, 0], p[hi, 1] - p[lo, 1]) / dt, \
        np.linalg.norm(p[hi] - p[lo], axis=1) / dt


def _ground_intercept_x(x: np.ndarray, z: np.ndarray) -> float:
    """x where the least-squares line z(x) reaches z = 0 (nan if level)."""
    if np.ptp(x) < 1.0:
        return np.nan
    m, b = np.polyfit(x, z, 1)
    return -b / m if abs(m) > 1e-3 else np.nan


def classify_flight(t_unix_s, p_runway_m, runway: RunwayGeometry,
                    params: ClassifyParams = ClassifyParams()) -> FlightSummary:
    """Judge one flight from times (N,) and runway-frame positions (N, 3); see module doc."""
    t = np.asarray(t_unix_s, float)
    p = np.asarray(p_runway_m, float).reshape(-1, 3)
    o = np.argsort(t, kind="stable")
    t, p = t[o], p[o]
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    i_low = int(np.argmin(z)) if len(z) else 0
    if len(t) < 3 or t[-1] - t[0] < params.min_duration_s:
        return FlightSummary("unknown", "", np.nan, float(z.min()) if len(z) else np.nan,
                             float(t[i_low]) if len(t) else np.nan,
                             float(x[i_low]) if len(x) else np.nan, np.nan, np.nan, 0.0,
                             "", False, "too short to judge")
    gs, s3 = _ground_speed(t, p, params.speed_window_s)
    dt = np.gradient(t)
    hover_s = float(np.sum(dt[gs < params.hover_speed_mps]))
    med_speed = float(np.median(s3))
    max_speed = float(np.percentile(s3, 95))
    d = p[-1] - p[0]
    course_rwy = np.degrees(np.arctan2(-d[1], d[0]))   # clockwise from runway axis
    course = float((runway.heading_deg + course_rwy) % 360.0)
    off_axis = min(abs(course_rwy) % 180.0, 180.0 - abs(course_rwy) % 180.0)
    aligned = bool(off_axis <= params.align_deg and np.median(np.abs(y)) <= params.corridor_m
                   and np.hypot(d[0], d[1]) > 50.0)
    sign = 1.0 if d[0] >= 0 else -1.0
    rwy_dir = runway_designator(runway.heading_deg if sign > 0 else runway.heading_deg + 180.0)
    track_class = ("rotorcraft" if hover_s >= params.hover_min_s else
                   "fast" if med_speed >= params.fast_speed_mps else "slow")
    lo_x = min(runway.x_start_m, runway.x_end_m)
    hi_x = max(runway.x_start_m, runway.x_end_m)

    def over_runway(xv: float, margin: float) -> bool:
        return bool(lo_x - margin <= xv <= hi_x + margin)

    def result(op: str, reason: str, direction: bool = True) -> FlightSummary:
        return FlightSummary(op, rwy_dir if direction else "", course, float(z[i_low]),
                             float(t[i_low]), float(x[i_low]), med_speed, max_speed, hover_s,
                             track_class, aligned, reason)

    if hover_s >= params.hover_min_s:
        return result("hovering helicopter", f"{hover_s:.0f} s below "
                      f"{params.hover_speed_mps:g} m/s ground speed", direction=False)
    if not aligned:
        return result("overflight", f"course {off_axis:.0f} deg off the runway axis or "
                      f"lateral offset {np.median(np.abs(y)):.0f} m", direction=False)
    z0, z1, zmin = float(np.median(z[:3])), float(np.median(z[-3:])), float(z[i_low])
    fall, rise = z0 - zmin, z1 - zmin
    interior = 0 < i_low < len(z) - 1
    if (interior and fall >= params.min_dz_m and rise >= params.min_dz_m
            and over_runway(x[i_low], params.over_runway_margin_m)):
        if zmin <= params.touch_height_m:
            return result("touch-and-go", f"down to {zmin:.0f} m over the runway, then climbs "
                          f"{rise:.0f} m")
        if zmin <= params.low_approach_height_m:
            return result("low approach", f"lowest {zmin:.0f} m over the runway, then climbs")
    before = slice(0, i_low + 1)
    after = slice(i_low, len(z))
    if fall >= params.min_dz_m and rise < params.min_dz_m:
        xi = _ground_intercept_x(x[before], z[before])
        if z1 <= params.low_height_m or (np.isfinite(xi) and over_runway(xi, params.extrapolate_m)):
            return result("arrival", f"descends {fall:.0f} m to {z1:.0f} m"
                          + (f", glide meets the ground at x={xi:.0f} m"
                             if np.isfinite(xi) else ""))
    if rise >= params.min_dz_m and fall < params.min_dz_m:
        xi = _ground_intercept_x(x[after], z[after])
        if z0 <= params.low_height_m or (np.isfinite(xi) and over_runway(xi, params.extrapolate_m)):
            return result("departure", f"climbs {rise:.0f} m from {zmin:.0f} m"
                          + (f", climb line leaves the ground at x={xi:.0f} m"
                             if np.isfinite(xi) else ""))
    return result("overflight", f"aligned but no runway operation (heights {z0:.0f} -> "
                  f"{zmin:.0f} -> {z1:.0f} m)", direction=False)
