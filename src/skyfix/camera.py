"""Fish-eye camera models and orientation.

Conventions (survey format v1, see ``docs/conventions.md``)
-----------------------------------------------------------
The camera frame ``cam`` is OpenCV's: x right, y down (in the image), z along the optical
axis, into the sky. ``theta`` is the angle of a ray from +z. An untilted camera with heading
H has +z = up and its image top pointing to azimuth H (clockwise from true north), so east
appears to the LEFT of north: a direction of azimuth A and zenith angle theta lands at
``u = cx - r sin(A - H)``, ``v = cy - r cos(A - H)``, ``r = r(theta)`` (the paper's eq. 1).
Tilt: ``R_enu_cam = R_tilt @ R_heading``; R_tilt turns +z by ``tilt_deg`` toward azimuth
``tilt_azimuth_deg``.

A lens model maps camera-frame unit rays (..., 3) to pixels and back. Models are small frozen
dataclasses behind :class:`LensModel`; :class:`Camera` adds orientation and image size. A new
model (double sphere, an OCamCalib import) is one more subclass registered in ``LENS_MODELS``:
it brings its own ``from_dict``/``to_dict`` for camera.toml, and no caller changes.
"""

from __future__ import annotations

import difflib
import math
from abc import ABC, abstractmethod
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import ClassVar

import numpy as np
from scipy.spatial.transform import Rotation

from skyfix.errors import ConfigError, GeometryError
from skyfix.frames import as_vectors, unit_enu_to_az_el

__all__ = [
    "LensModel", "Equidistant", "KannalaBrandt", "Camera", "LENS_MODELS",
    "R_enu_cam_from", "load_camera_toml", "camera_from_dict", "camera_to_toml",
    "paper_eq1_azimuth_deg", "paper_eq2_zenith_deg", "pixel_rotation_jacobian",
]

_NEWTON_ITERS = 30


def _theta_from_ray(d_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """theta = atan2(rho, z) (valid beyond 90 deg) and the unit azimuthal direction (cx, cy)."""
    x, y, z = d_cam[..., 0], d_cam[..., 1], d_cam[..., 2]
    rho = np.hypot(x, y)
    theta = np.arctan2(rho, z)
    safe = np.where(rho > 0, rho, 1.0)
    return theta, np.where(rho > 0, x / safe, 0.0), np.where(rho > 0, y / safe, 0.0)


def _ray_from_theta(theta: np.ndarray, cos_phi: np.ndarray, sin_phi: np.ndarray) -> np.ndarray:
    s = np.sin(theta)
    return np.stack([s * cos_phi, s * sin_phi, np.cos(theta)], axis=-1)


class LensModel(ABC):
    """Interface of a lens (intrinsic) model: camera-frame rays <-> pixels.

    Subclasses are frozen dataclasses with ``cx_px``, ``cy_px`` and a class attribute
    ``name`` (the ``model`` key in camera.toml).
    """

    name: ClassVar[str]
    toml_keys: ClassVar[frozenset[str]]  # this model's own camera.toml keys
    cx_px: float
    cy_px: float
    max_theta_deg: float

    @abstractmethod
    def ray_to_pixel(self, d_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Project camera-frame directions (..., 3) to pixel coordinates (u_px, v_px)."""

    @abstractmethod
    def pixel_to_ray(self, u_px, v_px) -> np.ndarray:
        """Back-project pixels to camera-frame unit rays (..., 3)."""

    @abstractmethod
    def radial_scale_px_per_rad(self, theta_rad) -> np.ndarray:
        """dr/dtheta at ``theta_rad`` (px/rad), for converting pixel errors to angles."""

    @abstractmethod
    def to_dict(self) -> dict:
        """camera.toml keys of this model (without orientation and image size)."""

    @classmethod
    @abstractmethod
    def from_dict(cls, d: dict, file, cx_px: float, cy_px: float,
                  max_theta_deg: float) -> "LensModel":
        """Build the model from its camera.toml keys; ConfigError naming ``file`` and key."""

    def with_center(self, cx_px: float, cy_px: float) -> "LensModel":
        return replace(self, cx_px=float(cx_px), cy_px=float(cy_px))


@dataclass(frozen=True)
class Equidistant(LensModel):
    """The paper's equidistant lens: ``r_px = px_per_deg * theta_raw_deg``.

    ``theta_correction`` is the paper's section-4 table ``[[theta_deg, add_deg], ...]``: the
    true zenith angle is ``theta_raw + add(theta_raw)``, ``add`` linearly interpolated over
    ``theta_raw`` (degrees, held constant outside the table).
    """

    name: ClassVar[str] = "equidistant"
    toml_keys: ClassVar[frozenset[str]] = frozenset({"px_per_deg", "theta_correction"})
    px_per_deg: float
    cx_px: float
    cy_px: float
    theta_correction: tuple[tuple[float, float], ...] = ()
    max_theta_deg: float = 110.0

    def __post_init__(self) -> None:
        if not (self.px_per_deg > 0 and math.isfinite(self.px_per_deg)):
            raise GeometryError(f"px_per_deg must be a positive number, got {self.px_per_deg}")
        if self.theta_correction:
            t = np.asarray(self.theta_correction, float)
            if t.ndim != 2 or t.shape[1] != 2 or not np.all(np.isfinite(t)):
                raise GeometryError("theta_correction must be [[theta_deg, add_deg], ...]")
            if np.any(np.diff(t[:, 0]) <= 0):
                raise GeometryError("theta_correction theta_deg values must increase")
            slope = np.diff(t[:, 1]) / np.diff(t[:, 0])
            if np.any(slope <= -1):
                raise GeometryError("theta_correction must keep theta monotonic (slope > -1)")

    def _add_deg(self, theta_raw_deg):
        if not self.theta_correction:
            return np.zeros_like(theta_raw_deg)
        t = np.asarray(self.theta_correction, float)
        return np.interp(theta_raw_deg, t[:, 0], t[:, 1])

    def _raw_from_true_deg(self, theta_deg: np.ndarray) -> np.ndarray:
        if not self.theta_correction:
            return theta_deg
        # theta_raw + add(theta_raw) is piecewise linear and increasing: invert it exactly
        t = np.asarray(self.theta_correction, float)
        knots_raw = np.concatenate([[t[0, 0] - 1e3], t[:, 0], [t[-1, 0] + 1e3]])
        add = np.concatenate([[t[0, 1]], t[:, 1], [t[-1, 1]]])
        return np.interp(theta_deg, knots_raw + add, knots_raw)

    def ray_to_pixel(self, d_cam):
        d = as_vectors(d_cam, "d_cam")
        theta, c, s = _theta_from_ray(d)
        r = self.px_per_deg * self._raw_from_true_deg(np.degrees(theta))
        return self.cx_px + r * c, self.cy_px + r * s

    def pixel_to_ray(self, u_px, v_px):
        du = np.asarray(u_px, float) - self.cx_px
        dv = np.asarray(v_px, float) - self.cy_px
        r = np.hypot(du, dv)
        raw = r / self.px_per_deg
        theta = np.radians(raw + self._add_deg(raw))
        safe = np.where(r > 0, r, 1.0)
        return _ray_from_theta(theta, np.where(r > 0, du / safe, 1.0), np.where(r > 0, dv / safe, 0.0))

    def radial_scale_px_per_rad(self, theta_rad):
        th = np.degrees(np.asarray(theta_rad, float))
        if not self.theta_correction:
            return np.full_like(th, self.px_per_deg * 180.0 / np.pi)
        h = 1e-3
        raw1, raw0 = self._raw_from_true_deg(th + h), self._raw_from_true_deg(th - h)
        return self.px_per_deg * (raw1 - raw0) / (2 * h) * 180.0 / np.pi

    @classmethod
    def from_dict(cls, d, file, cx_px, cy_px, max_theta_deg):
        corr = d.get("theta_correction", [])
        if not isinstance(corr, list) or not all(
                isinstance(r, list) and len(r) == 2
                and all(isinstance(x, (int, float)) for x in r) for r in corr):
            raise ConfigError(file, "theta_correction", "[[theta_deg, add_deg], ...]", corr)
        return cls(px_per_deg=_number(d, "px_per_deg", file, positive=True), cx_px=cx_px,
                   cy_px=cy_px, theta_correction=tuple((float(a), float(b)) for a, b in corr),
                   max_theta_deg=max_theta_deg)

    def to_dict(self) -> dict:
        d = {"model": self.name, "px_per_deg": self.px_per_deg,
             "center_px": [self.cx_px, self.cy_px]}
        if self.theta_correction:
            d["theta_correction"] = [list(map(float, row)) for row in self.theta_correction]
        return d


@dataclass(frozen=True)
class KannalaBrandt(LensModel):
    """Kannala-Brandt / OpenCV fisheye model, valid beyond 90 degrees.

    ``d = theta (1 + k1 theta^2 + k2 theta^4 + k3 theta^6 + k4 theta^8)``;
    ``u = fx d x/rho + cx``, ``v = fy d y/rho + cy``, with ``theta = atan2(rho, z)``. For
    theta < 90 deg this equals ``cv2.fisheye.projectPoints`` (zero skew).
    """

    name: ClassVar[str] = "kannala_brandt"
    toml_keys: ClassVar[frozenset[str]] = frozenset({"fx", "fy", "k"})
    fx: float
    fy: float
    cx_px: float
    cy_px: float
    k: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    max_theta_deg: float = 110.0

    def __post_init__(self) -> None:
        if not (self.fx > 0 and self.fy > 0):
            raise GeometryError(f"fx, fy must be positive, got {self.fx}, {self.fy}")
        if len(self.k) != 4:
            raise GeometryError(f"k must have 4 coefficients, got {len(self.k)}")
        th = np.radians(np.linspace(0, self.max_theta_deg, 512))
        if np.any(self._ddist(th) <= 0):
            raise GeometryError("distortion polynomial is not monotonic up to max_theta_deg")

    def _dist(self, th):
        k1, k2, k3, k4 = self.k
        t2 = th * th
        return th * (1 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4))))

    def _ddist(self, th):
        k1, k2, k3, k4 = self.k
        t2 = th * th
        return 1 + t2 * (3 * k1 + t2 * (5 * k2 + t2 * (7 * k3 + t2 * 9 * k4)))

    def ray_to_pixel(self, d_cam):
        d = as_vectors(d_cam, "d_cam")
        theta, c, s = _theta_from_ray(d)
        r = self._dist(theta)
        return self.fx * r * c + self.cx_px, self.fy * r * s + self.cy_px

    def pixel_to_ray(self, u_px, v_px):
        a = (np.asarray(u_px, float) - self.cx_px) / self.fx
        b = (np.asarray(v_px, float) - self.cy_px) / self.fy
        rd = np.hypot(a, b)
        th = rd.copy()  # Newton on dist(theta) = rd from the undistorted guess
        for _ in range(_NEWTON_ITERS):
            step = (self._dist(th) - rd) / self._ddist(th)
            th = th - step
            if np.all(np.abs(step) < 1e-13):
                break
        safe = np.where(rd > 0, rd, 1.0)
        return _ray_from_theta(th, np.where(rd > 0, a / safe, 1.0), np.where(rd > 0, b / safe, 0.0))

    def radial_scale_px_per_rad(self, theta_rad):
        return np.sqrt(self.fx * self.fy) * self._ddist(np.asarray(theta_rad, float))

    @classmethod
    def from_dict(cls, d, file, cx_px, cy_px, max_theta_deg):
        k = d.get("k", [0.0, 0.0, 0.0, 0.0])
        if (not isinstance(k, list) or len(k) != 4
                or not all(isinstance(x, (int, float)) and math.isfinite(x) for x in k)):
            raise ConfigError(file, "k", "[k1, k2, k3, k4], four finite numbers", k)
        return cls(fx=_number(d, "fx", file, positive=True), fy=_number(d, "fy", file, positive=True),
                   cx_px=cx_px, cy_px=cy_px, k=tuple(float(x) for x in k),
                   max_theta_deg=max_theta_deg)

    def to_dict(self) -> dict:
        return {"model": self.name, "fx": self.fx, "fy": self.fy,
                "center_px": [self.cx_px, self.cy_px], "k": list(map(float, self.k))}


LENS_MODELS: dict[str, type[LensModel]] = {m.name: m for m in (Equidistant, KannalaBrandt)}


def R_enu_cam_from(heading_deg: float, tilt_deg: float = 0.0,
                   tilt_azimuth_deg: float = 0.0) -> np.ndarray:
    """Camera-to-ENU rotation (3, 3): columns are the camera axes in ENU."""
    h = math.radians(heading_deg)
    # untilted: x_cam -> azimuth H-90, y_cam -> azimuth H+180, z_cam -> up
    R_heading = np.array([[-math.cos(h), -math.sin(h), 0.0],
                          [math.sin(h), -math.cos(h), 0.0],
                          [0.0, 0.0, 1.0]])
    if tilt_deg == 0.0:
        return R_heading
    ta = math.radians(tilt_azimuth_deg)
    toward = np.array([math.sin(ta), math.cos(ta), 0.0])
    axis = np.cross([0.0, 0.0, 1.0], toward)
    R_tilt = Rotation.from_rotvec(math.radians(tilt_deg) * axis).as_matrix()
    return R_tilt @ R_heading


@dataclass(frozen=True)
class Camera:
    """A lens model plus orientation and image size.

    ``heading_deg``: azimuth of the image top; ``tilt_deg`` toward ``tilt_azimuth_deg``.
    ``heading_sigma_deg`` and ``tilt_sigma_deg`` (1-sigma of each horizontal component of the
    tilt) state how well the orientation is known (0: not stated); fusion adds the position
    error they imply to ``sigma_m``.
    """

    lens: LensModel
    width_px: int = 960
    height_px: int = 960
    heading_deg: float = 0.0
    tilt_deg: float = 0.0
    tilt_azimuth_deg: float = 0.0
    heading_sigma_deg: float = 0.0
    tilt_sigma_deg: float = 0.0
    R_enu_cam: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "R_enu_cam",
                           R_enu_cam_from(self.heading_deg, self.tilt_deg, self.tilt_azimuth_deg))

    # ENU <-> pixel -------------------------------------------------------------------
    def enu_to_pixel(self, d_enu) -> tuple[np.ndarray, np.ndarray]:
        """Pixel (u_px, v_px) of ENU directions (..., 3) (need not be unit)."""
        d = as_vectors(d_enu, "d_enu")
        return self.lens.ray_to_pixel(d @ self.R_enu_cam)

    def pixel_to_ray_enu(self, u_px, v_px) -> np.ndarray:
        """Unit ENU rays (..., 3) of pixels."""
        return self.lens.pixel_to_ray(u_px, v_px) @ self.R_enu_cam.T

    def pixel_to_az_el_deg(self, u_px, v_px) -> tuple[np.ndarray, np.ndarray]:
        """(azimuth_deg in [0, 360), elevation_deg) of pixels."""
        az, el = unit_enu_to_az_el(self.pixel_to_ray_enu(u_px, v_px))
        return np.degrees(az), np.degrees(el)

    def in_view(self, d_enu) -> np.ndarray:
        """True where ENU directions are within the lens's max theta and inside the image."""
        d = as_vectors(d_enu, "d_enu")
        dc = d @ self.R_enu_cam
        theta = np.arctan2(np.hypot(dc[..., 0], dc[..., 1]), dc[..., 2])
        u, v = self.lens.ray_to_pixel(dc)
        return ((theta <= math.radians(self.lens.max_theta_deg))
                & (u >= 0) & (u <= self.width_px - 1) & (v >= 0) & (v <= self.height_px - 1))

    def angular_sigma_rad(self, u_px, v_px, sigma_px: float) -> np.ndarray:
        """Angular 1-sigma (rad) of a ray for an isotropic pixel sigma, radial scale."""
        dc = self.lens.pixel_to_ray(u_px, v_px)
        theta = np.arctan2(np.hypot(dc[..., 0], dc[..., 1]), dc[..., 2])
        return sigma_px / self.lens.radial_scale_px_per_rad(theta)

    def orientation_sigma_rad(self) -> np.ndarray:
        """(3,) 1-sigma (rad) of small rotations of the camera about the ENU east, north and
        up axes: the tilt's two components and the heading (independent)."""
        t, h = math.radians(self.tilt_sigma_deg), math.radians(self.heading_sigma_deg)
        return np.array([t, t, h])

    def with_orientation_sigma(self, heading_sigma_deg: float, tilt_sigma_deg: float
                               ) -> "Camera":
        return replace(self, heading_sigma_deg=float(heading_sigma_deg),
                       tilt_sigma_deg=float(tilt_sigma_deg))

    def with_lens(self, lens: LensModel) -> "Camera":
        return replace(self, lens=lens)

    def with_orientation(self, heading_deg: float, tilt_deg: float = 0.0,
                         tilt_azimuth_deg: float = 0.0) -> "Camera":
        return replace(self, heading_deg=heading_deg, tilt_deg=tilt_deg,
                       tilt_azimuth_deg=tilt_azimuth_deg)

    def to_dict(self) -> dict:
        d = self.lens.to_dict()
        d.update({"width_px": self.width_px, "height_px": self.height_px,
                  "heading_deg": self.heading_deg})
        if self.lens.max_theta_deg != 110.0:
            d["max_theta_deg"] = float(self.lens.max_theta_deg)
        if self.tilt_deg:
            d.update({"tilt_deg": self.tilt_deg, "tilt_azimuth_deg": self.tilt_azimuth_deg})
        if self.heading_sigma_deg or self.tilt_sigma_deg:
            d.update({"heading_sigma_deg": self.heading_sigma_deg,
                      "tilt_sigma_deg": self.tilt_sigma_deg})
        return d


# camera.toml ---------------------------------------------------------------------------

def _number(d: dict, key: str, file, *, positive=False, default=...) -> float:
    if key not in d:
        if default is ...:
            raise ConfigError(file, key, "a number (missing key)")
        return default
    v = d[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ConfigError(file, key, "a finite number", v)
    if positive and v <= 0:
        raise ConfigError(file, key, "a positive number", v)
    return float(v)


#: camera.toml keys common to every lens model (each model adds its own ``toml_keys``)
CAMERA_KEYS = frozenset({"model", "width_px", "height_px", "center_px", "max_theta_deg",
                         "heading_deg", "tilt_deg", "tilt_azimuth_deg", "heading_sigma_deg",
                         "tilt_sigma_deg"})


def camera_from_dict(d: dict, file: str | Path | None = None,
                     center_px: tuple[float, float] | None = None) -> Camera:
    """Build a :class:`Camera` from camera.toml keys, validating every value.

    ``center_px`` supplies the lens centre when the file has none (found from the video);
    without either, ConfigError.
    """
    model = d.get("model")
    if model not in LENS_MODELS:
        raise ConfigError(file, "model", f"one of {sorted(LENS_MODELS)}", model)
    known = CAMERA_KEYS | LENS_MODELS[model].toml_keys
    for key in d:
        if key not in known:
            near = difflib.get_close_matches(key, sorted(known), n=1)
            hint = f" (did you mean '{near[0]}'?)" if near else ""
            raise ConfigError(file, key, f"a camera.toml key of a {model} camera, one of "
                                         f"{sorted(known)}{hint}", d[key])
    width = _number(d, "width_px", file, positive=True)
    height = _number(d, "height_px", file, positive=True)
    if "center_px" in d:
        c = d["center_px"]
        if (not isinstance(c, list) or len(c) != 2
                or not all(isinstance(x, (int, float)) and math.isfinite(x) for x in c)):
            raise ConfigError(file, "center_px", "[cx, cy], two finite numbers", c)
        cx, cy = float(c[0]), float(c[1])
    elif center_px is not None:
        cx, cy = map(float, center_px)
    else:
        raise ConfigError(file, "center_px", "[cx, cy] (or let detect find the lens circle)")
    max_theta = _number(d, "max_theta_deg", file, positive=True, default=110.0)
    try:
        lens = LENS_MODELS[model].from_dict(d, file, cx, cy, max_theta)
    except GeometryError as exc:
        raise ConfigError(file, None, f"a valid {model} lens ({exc})") from None
    tilt = _number(d, "tilt_deg", file, default=0.0)
    sig = {}
    for key in ("heading_sigma_deg", "tilt_sigma_deg"):
        sig[key] = _number(d, key, file, default=0.0)
        if not 0.0 <= sig[key] <= 30.0:
            raise ConfigError(file, key, "a 1-sigma angle in degrees, 0 to 30", d[key])
    return Camera(lens=lens, width_px=int(width), height_px=int(height),
                  heading_deg=_number(d, "heading_deg", file),
                  tilt_deg=tilt, tilt_azimuth_deg=_number(d, "tilt_azimuth_deg", file, default=0.0),
                  **sig)


def load_camera_toml(path: str | Path, center_px: tuple[float, float] | None = None) -> Camera:
    """Load and validate a camera.toml file."""
    from skyfix.fsutil import load_toml

    path = Path(path)
    return camera_from_dict(load_toml(path), path, center_px)


def camera_to_toml(camera: Camera) -> str:
    """camera.toml text for ``camera`` (round-trips through :func:`load_camera_toml`)."""
    lines = []
    for key, value in camera.to_dict().items():
        if isinstance(value, str):
            lines.append(f'{key} = "{value}"')
        elif isinstance(value, list):
            lines.append(f"{key} = {_toml_list(value)}")
        else:
            lines.append(f"{key} = {value!r}")
    return "\n".join(lines) + "\n"


def pixel_rotation_jacobian(lens: LensModel, u_px, v_px, step_rad: float = 1e-4) -> np.ndarray:
    """How a small turn of the camera body moves what each pixel sees, px per rad.

    ``J[..., i, :]`` is d(u_px, v_px)/d(delta_i) of the pixel that the unturned camera has
    for the ray that pixel (u_px, v_px) of a camera turned by ``delta_i`` about its own axis
    i (x, y, z of ``cam``) sees: ``q ~= p + sum_i delta_i J_i(p)``, and an image point at q
    appears at ``p ~= q - sum_i delta_i J_i(q)`` in the turned camera's image. Central
    differences of ``step_rad``; NaN where the turned ray leaves the lens model.

    Returns
    -------
    (..., 3, 2) float64
    """
    u = np.asarray(u_px, float)
    v = np.asarray(v_px, float)
    d = lens.pixel_to_ray(u, v)
    J = np.empty(u.shape + (3, 2))
    for i in range(3):
        rv = np.zeros(3)
        rv[i] = step_rad
        R = Rotation.from_rotvec(rv).as_matrix()
        up = lens.ray_to_pixel(d @ R.T)
        dn = lens.ray_to_pixel(d @ R)  # the inverse turn
        J[..., i, 0] = (up[0] - dn[0]) / (2 * step_rad)
        J[..., i, 1] = (up[1] - dn[1]) / (2 * step_rad)
    return J


def _toml_list(v) -> str:
    return "[" + ", ".join(_toml_list(x) if isinstance(x, list) else repr(float(x)) for x in v) + "]"


# The paper's equations (1) and (2) as reference functions ------------------------------

def paper_eq1_azimuth_deg(Fx, Fy, Ox, Oy, heading_deg: float = 0.0) -> np.ndarray:
    """Paper eq. (1): azimuth = arctan(Fx - Ox, Fy - Oy) (two-argument), plus the heading.

    (Fx, Fy) is the lens centre and (Ox, Oy) the object's barycentre, pixels. Returns
    degrees in [0, 360).
    """
    a = np.degrees(np.arctan2(np.asarray(Fx, float) - Ox, np.asarray(Fy, float) - Oy))
    return np.mod(a + heading_deg, 360.0)


def paper_eq2_zenith_deg(Fx, Fy, Ox, Oy, p_ave: float = 4.807) -> np.ndarray:
    """Paper eq. (2): angle from the lens axis = pixel distance / p_ave (px/deg).

    The paper calls it the inclination angle measured from the dome centre (90 deg at the
    centre), so elevation = 90 - this value for an untilted camera.
    """
    return np.hypot(np.asarray(Fx, float) - Ox, np.asarray(Fy, float) - Oy) / p_ave
