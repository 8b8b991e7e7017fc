"""Reference frames: WGS84 geodetic, ECEF, local ENU at a survey origin, and a runway frame.

Pure, vectorized functions over numpy arrays. Vectors are arrays of shape (..., 3).
Heights are WGS84 ellipsoidal heights in metres. The WGS84 maths is pymap3d's.

Frames
------
``ecef``: Earth-centred, Earth-fixed, metres.
``enu``: east, north, up (metres) at a :class:`Geodetic` origin, tangent to the ellipsoid.
``runway``: origin at a runway point, x along the runway heading, y to the left, z up.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pymap3d

from skyfix.errors import GeometryError

__all__ = [
    "Geodetic", "Runway",
    "geodetic_to_ecef", "ecef_to_geodetic", "geodetic_to_enu", "enu_to_geodetic",
    "ecef_to_enu", "enu_to_ecef", "az_el_to_unit_enu", "unit_enu_to_az_el",
    "enu_to_runway", "runway_to_enu", "as_vectors", "body_axes",
]


def as_vectors(x: np.ndarray, name: str = "vectors") -> np.ndarray:
    """Return ``x`` as a float array of shape (..., 3), or raise GeometryError naming it."""
    a = np.asarray(x, dtype=float)
    if a.ndim < 1 or a.shape[-1] != 3:
        raise GeometryError(f"{name} must have shape (..., 3), got {a.shape}")
    return a


@dataclass(frozen=True)
class Geodetic:
    """A WGS84 position: latitude and longitude in degrees, ellipsoidal height in metres."""

    lat_deg: float
    lon_deg: float
    alt_m: float = 0.0

    def __post_init__(self) -> None:
        if not (-90.0 <= self.lat_deg <= 90.0) or not np.isfinite(self.lat_deg):
            raise GeometryError(f"lat_deg must be in [-90, 90], got {self.lat_deg}")
        if not (-180.0 <= self.lon_deg <= 360.0) or not np.isfinite(self.lon_deg):
            raise GeometryError(f"lon_deg must be in [-180, 360], got {self.lon_deg}")
        if not np.isfinite(self.alt_m):
            raise GeometryError(f"alt_m must be finite, got {self.alt_m}")


def geodetic_to_ecef(lat_deg, lon_deg, alt_m) -> np.ndarray:
    """WGS84 geodetic to ECEF; returns (..., 3) metres."""
    x, y, z = pymap3d.geodetic2ecef(np.asarray(lat_deg, float), np.asarray(lon_deg, float),
                                    np.asarray(alt_m, float))
    return np.stack(np.broadcast_arrays(x, y, z), axis=-1)


def ecef_to_geodetic(xyz_ecef) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """ECEF (..., 3) metres to WGS84 (lat_deg, lon_deg, alt_m)."""
    p = as_vectors(xyz_ecef, "xyz_ecef")
    lat, lon, alt = pymap3d.ecef2geodetic(p[..., 0], p[..., 1], p[..., 2])
    return np.asarray(lat), np.asarray(lon), np.asarray(alt)


def geodetic_to_enu(lat_deg, lon_deg, alt_m, origin: Geodetic) -> np.ndarray:
    """WGS84 geodetic to local ENU (..., 3) metres at ``origin``."""
    e, n, u = pymap3d.geodetic2enu(np.asarray(lat_deg, float), np.asarray(lon_deg, float),
                                   np.asarray(alt_m, float),
                                   origin.lat_deg, origin.lon_deg, origin.alt_m)
    return np.stack(np.broadcast_arrays(e, n, u), axis=-1)


def enu_to_geodetic(p_enu, origin: Geodetic) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Local ENU (..., 3) metres at ``origin`` to WGS84 (lat_deg, lon_deg, alt_m)."""
    p = as_vectors(p_enu, "p_enu")
    lat, lon, alt = pymap3d.enu2geodetic(p[..., 0], p[..., 1], p[..., 2],
                                         origin.lat_deg, origin.lon_deg, origin.alt_m)
    return np.asarray(lat), np.asarray(lon), np.asarray(alt)


def ecef_to_enu(xyz_ecef, origin: Geodetic) -> np.ndarray:
    """ECEF (..., 3) to local ENU (..., 3) at ``origin``, metres."""
    p = as_vectors(xyz_ecef, "xyz_ecef")
    e, n, u = pymap3d.ecef2enu(p[..., 0], p[..., 1], p[..., 2],
                               origin.lat_deg, origin.lon_deg, origin.alt_m)
    return np.stack(np.broadcast_arrays(e, n, u), axis=-1)


def enu_to_ecef(p_enu, origin: Geodetic) -> np.ndarray:
    """Local ENU (..., 3) at ``origin`` to ECEF (..., 3), metres."""
    p = as_vectors(p_enu, "p_enu")
    x, y, z = pymap3d.enu2ecef(p[..., 0], p[..., 1], p[..., 2],
                               origin.lat_deg, origin.lon_deg, origin.alt_m)
    return np.stack(np.broadcast_arrays(x, y, z), axis=-1)


def az_el_to_unit_enu(azimuth_rad, elevation_rad) -> np.ndarray:
    """Unit ENU direction (..., 3) from azimuth (clockwise from north) and elevation, radians."""
    az = np.asarray(azimuth_rad, float)
    el = np.asarray(elevation_rad, float)
    ce = np.cos(el)
    return np.stack(np.broadcast_arrays(ce * np.sin(az), ce * np.cos(az), np.sin(el)), axis=-1)


def unit_enu_to_az_el(d_enu) -> tuple[np.ndarray, np.ndarray]:
    """Azimuth in [0, 2 pi) clockwise from north and elevation in [-pi/2, pi/2], radians.

    ``d_enu`` (..., 3) need not be normalized.
    """
    d = as_vectors(d_enu, "d_enu")
    az = np.mod(np.arctan2(d[..., 0], d[..., 1]), 2 * np.pi)
    el = np.arctan2(d[..., 2], np.hypot(d[..., 0], d[..., 1]))
    return az, el


@dataclass(frozen=True)
class Runway:
    """A runway frame: origin (ENU metres) and heading (degrees clockwise from true north).

    x points along ``heading_deg``, y to the left of it, z up.
    """

    origin_enu: tuple[float, float, float]
    heading_deg: float
    name: str = ""

    @property
    def R_enu_runway(self) -> np.ndarray:
        """Rotation (3, 3) whose columns are the runway axes in ENU."""
        h = np.radians(self.heading_deg)
        x = np.array([np.sin(h), np.cos(h), 0.0])
        y = np.array([-np.cos(h), np.sin(h), 0.0])
        return np.column_stack([x, y, np.array([0.0, 0.0, 1.0])])


def enu_to_runway(p_enu, runway: Runway) -> np.ndarray:
    """Points (..., 3) from ENU to the runway frame, metres."""
    p = as_vectors(p_enu, "p_enu") - np.asarray(runway.origin_enu, float)
    return p @ runway.R_enu_runway


def runway_to_enu(p_runway, runway: Runway) -> np.ndarray:
    """Points (..., 3) from the runway frame to ENU, metres."""
    p = as_vectors(p_runway, "p_runway")
    return p @ runway.R_enu_runway.T + np.asarray(runway.origin_enu, float)


def body_axes(vel_enu: np.ndarray, fallback_heading_deg: float = 0.0,
              min_speed_mps: float = 0.5) -> np.ndarray:
    """Body axes (T, 3, 3) of an aircraft: columns forward, left, up (ENU), for velocities (T, 3).

    Forward follows the velocity (with its climb angle); no bank. Below ``min_speed_mps``
    the horizontal heading ``fallback_heading_deg`` is used.
    """
    v = np.asarray(vel_enu, float).reshape(-1, 3)
    h = float(np.radians(fallback_heading_deg))
    fb = np.array([np.sin(h), np.cos(h), 0.0])
    speed = np.linalg.norm(v, axis=1)
    hs = np.hypot(v[:, 0], v[:, 1])
    fwd = np.where((speed > min_speed_mps)[:, None] & (hs > 1e-3)[:, None],
                   v / np.maximum(speed, 1e-9)[:, None], fb)
    up0 = np.array([0.0, 0.0, 1.0])
    left = np.cross(up0, fwd)
    left /= np.maximum(np.linalg.norm(left, axis=1), 1e-9)[:, None]
    up = np.cross(fwd, left)
    return np.stack([fwd, left, up], axis=-1)
