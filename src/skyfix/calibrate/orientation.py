"""Camera orientation (heading, tilt) and optionally lens centre and scale, from known directions.

The paper levels its cameras by hand with a compass and a water level and lists installation
error as an open issue. Here the orientation is estimated by weighted least squares from
pixel observations of things whose direction is known:

* landmarks with surveyed WGS84 positions (:func:`landmark_observations`);
* the sun's track against its ephemeris (:func:`sun_observations`; PyEphem, offline);
* an aircraft pass recorded by ADS-B (:func:`adsb_observations`), with the site's clock
  offset as an extra parameter and each point weighted by ADS-B's position error seen as an
  angle (large for close passes);
* bright stars at night (:func:`star_observations`, :func:`match_stars`; PyEphem's built-in
  catalogue of 115 bright stars).

Directions are in the site's own local ENU frame (true north at the site). Parameters:
``heading_deg``, the tilt as a small-rotation vector ``(tilt_e_deg, tilt_n_deg)`` (the tilt
magnitude toward an azimuth, without the singular azimuth at zero tilt), optional
``cx_px, cy_px`` and ``log_scale`` (radial scale of the lens), and for ADS-B the clock offset
``offset_s`` (site stamp = true time + offset). Residuals are pixel differences divided by each
observation's total pixel sigma: ``sigma_px`` of the detection and the direction's own
angular sigma times the lens's radial scale, in quadrature. A robust first pass (soft L1)
finds outliers (beyond 5 robust sigmas), a plain least-squares pass on the inliers gives
the estimate, and its covariance is ``(J^T J)^-1`` scaled by the reduced chi-square (not
below 1 with grouped ADS-B observations, whose error the residuals cannot show). The lens
centre can be fitted with a prior from the lens circle (``center_prior``); the fit then
reports how well the data alone separate centre and tilt (``extra["separability"]``) and
warns when they do not.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Callable, Sequence

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from skyfix.camera import Camera, Equidistant, KannalaBrandt, LensModel, R_enu_cam_from
from skyfix.errors import DataError, GeometryError, SkyfixError
from skyfix.frames import Geodetic, as_vectors, geodetic_to_enu

__all__ = [
    "ObservationSet", "OrientationFit", "fit_orientation",
    "landmark_observations", "sun_direction_enu", "sun_observations", "adsb_observations",
    "star_catalogue", "star_direction_enu", "star_observations", "match_stars",
    "find_sun_px", "detect_point_sources", "sun_track_from_video", "scale_lens",
    "gate_observations", "smooth_track",
]



@dataclass
class ObservationSet:
    """Pixel observations of directions known in the site's local ENU frame.

    Attributes
    ----------
    source : label ("landmark", "sun", "adsb", "star")
    u_px, v_px : (N,) observed pixel positions
    direction : callable ``offset_s -> (N, 3)`` unit ENU directions (the argument matters
        only for sources with ``uses_offset``)
    sigma_dir_rad : (N,) 1-sigma angular error of the known direction
    sigma_px : (N,) 1-sigma pixel error of the observation
    uses_offset : True when the direction depends on the site clock offset (ADS-B)
    labels : optional (N,) names (star names, landmark ids)
    range_m : optional (N,) distance to the observed object (landmarks, aircraft)
    group : optional (N,) ints; observations sharing a group share their direction error
        (the detections interpolated between the same two ADS-B positions): that error is
        counted once (its variance spread over the group), and the covariance is not shrunk
        below what the stated sigmas imply
    """

    source: str
    u_px: np.ndarray
    v_px: np.ndarray
    direction: Callable[[float], np.ndarray]
    sigma_dir_rad: np.ndarray
    sigma_px: np.ndarray
    uses_offset: bool = False
    labels: np.ndarray | None = None
    range_m: np.ndarray | None = None
    group: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.u_px = np.asarray(self.u_px, float).ravel()
        self.v_px = np.asarray(self.v_px, float).ravel()
        n = self.u_px.size
        self.sigma_dir_rad = np.broadcast_to(np.asarray(self.sigma_dir_rad, float), (n,)).copy()
        self.sigma_px = np.broadcast_to(np.asarray(self.sigma_px, float), (n,)).copy()
        if self.v_px.size != n:
            raise GeometryError(f"{self.source}: u_px and v_px differ in length")

    def __len__(self) -> int:
        return self.u_px.size

    def subset(self, keep: np.ndarray) -> "ObservationSet":
        keep = np.asarray(keep)
        fn = self.direction
        return ObservationSet(self.source, self.u_px[keep], self.v_px[keep],
                              lambda off, fn=fn, keep=keep: fn(off)[keep],
                              self.sigma_dir_rad[keep], self.sigma_px[keep], self.uses_offset,
                              None if self.labels is None else self.labels[keep],
                              None if self.range_m is None else self.range_m[keep],
                              None if self.group is None else self.group[keep])


def _fixed(d_enu: np.ndarray) -> Callable[[float], np.ndarray]:
    d = as_vectors(d_enu, "d_enu")
    d = d / np.linalg.norm(d, axis=-1, keepdims=True)
    return lambda offset_s: d


def scale_lens(lens: LensModel, scale: float) -> LensModel:
    """The lens with its radial mapping multiplied by ``scale`` (same centre)."""
    if isinstance(lens, KannalaBrandt):
        return replace(lens, fx=lens.fx * scale, fy=lens.fy * scale)
    if isinstance(lens, Equidistant):
        return replace(lens, px_per_deg=lens.px_per_deg * scale)
    raise GeometryError(f"cannot scale a {type(lens).__name__} lens")


def _R_from(heading_deg: float, tilt_e_deg: float, tilt_n_deg: float) -> np.ndarray:
    R_h = R_enu_cam_from(heading_deg)
    R_t = Rotation.from_rotvec(np.radians([-tilt_n_deg, tilt_e_deg, 0.0])).as_matrix()
    return R_t @ R_h


def _tilt_polar(te: float, tn: float) -> tuple[float, float]:
    tilt = math.hypot(te, tn)
    az = math.degrees(math.atan2(te, tn)) % 360.0 if tilt > 0 else 0.0
    return tilt, az


@dataclass
class OrientationFit:
    """Result of :func:`fit_orientation`.

    ``params`` / ``sigmas``: heading_deg, tilt_deg, tilt_azimuth_deg, tilt_e_deg, tilt_n_deg,
    and where fitted cx_px, cy_px, scale, offset_s. ``residual_px`` (N, 2) and
    ``residual_deg`` (N,) are per observation (all, outliers included), ``inlier`` (N,) bool.
    """

    camera: Camera
    params: dict
    sigmas: dict
    covariance: np.ndarray
    param_names: list
    rms_px: float
    rms_deg: float
    chi2_reduced: float
    n_used: int
    n_outliers: int
    per_source: dict
    residual_px: np.ndarray
    residual_deg: np.ndarray
    inlier: np.ndarray
    sources: np.ndarray
    success: bool = True
    message: str = ""
    extra: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return {"params": self.params, "sigmas": self.sigmas, "param_names": self.param_names,
                "covariance": self.covariance.tolist(), "rms_px": self.rms_px,
                "rms_deg": self.rms_deg, "chi2_reduced": self.chi2_reduced,
                "n_used": self.n_used, "n_outliers": self.n_outliers,
                "per_source": self.per_source, "success": self.success,
                "message": self.message, **self.extra}

    @property
    def warnings(self) -> list:
        """Warnings about the fit (e.g. centre and tilt not separable by the data)."""
        return list(self.extra.get("warnings", []))


def fit_orientation(camera: Camera, observations: Sequence[ObservationSet], *,
                    fit_center: bool = False, fit_scale: bool = False,
                    fit_offset: bool | None = None, offset_s: float = 0.0,
                    center_sigma_px: float | None = None,
                    center_prior: tuple[float, float, float] | None = None,
                    outlier_sigma: float = 5.0,
                    separability_threshold: float = 0.9,
                    tilt_sigma_warn_deg: float = 0.025) -> OrientationFit:
    """Estimate heading and tilt (and optionally centre, scale, clock offset).

    Parameters
    ----------
    camera : initial camera (its lens model is kept; orientation is the starting point)
    observations : one or more :class:`ObservationSet`
    fit_center, fit_scale : also estimate the lens centre (px) / a radial scale factor
    fit_offset : estimate the site clock offset (s); default: when any set uses it
    offset_s : initial (or fixed) clock offset
    center_sigma_px : with ``fit_center``, the 1-sigma of the initial centre (e.g. the lens
        circle's residual): a prior that keeps the centre from trading off against tilt when
        the observations alone cannot separate them (one straight aircraft pass)
    center_prior : ``(cx_px, cy_px, sigma_px)``: an independent measurement of the lens
        centre (the lens circle of the same video, :mod:`skyfix.calibrate.center`) and its
        1-sigma; implies ``fit_center``, and the fit starts from it. The sigma should cover how
        far the principal point may sit from the rim's centre, not only the rim fit's residual.
    outlier_sigma : observations whose normalized residual exceeds this many robust sigmas
        after the robust pass are left out of the final fit
    separability_threshold, tilt_sigma_warn_deg : with the centre fitted, a warning is
        added to ``extra["warnings"]`` when, from the observations alone (without the prior),
        the largest canonical correlation between centre and tilt exceeds
        ``separability_threshold`` and the tilt's sigma exceeds ``tilt_sigma_warn_deg``
        (half the issue's 0.05-degree target: many stars all over the sky correlate the two
        at 0.95 yet pin the tilt to 0.01 degree)

    Notes
    -----
    Near the optical axis a centre shift of d px and a tilt of d / (px per rad) move the image
    alike; they differ at large zenith angles (a centre shift moves azimuths by
    ``d sin(phi) / (f theta)``, a tilt by ``tau sin(phi) cot(theta)``), so observations
    spread in azimuth at low elevation separate them and one straight pass or one day of sun
    does so only along some directions. ``extra["separability"]`` reports, from the
    observations alone, the canonical correlation between centre and tilt, the tilt's sigma
    without the prior and the direction in the image along which the centre is least
    determined.

    Returns
    -------
    OrientationFit
    """
    obs = [o for o in observations if len(o)]
    if not obs:
        raise SkyfixError("orientation: no observations to fit")
    if fit_offset is None:
        fit_offset = any(o.uses_offset for o in obs)
    prior_sigma = None
    if center_prior is not None:
        try:
            pcx, pcy, prior_sigma = (float(c) for c in center_prior)
        except (TypeError, ValueError):
            raise GeometryError("center_prior must be (cx_px, cy_px, sigma_px), got "
                                f"{center_prior!r}") from None
        if not (math.isfinite(pcx) and math.isfinite(pcy) and prior_sigma > 0):
            raise GeometryError(f"center_prior must be finite with a positive sigma, got "
                                f"{center_prior!r}")
        fit_center = True
        camera = camera.with_lens(camera.lens.with_center(pcx, pcy))
    elif fit_center and center_sigma_px is not None:
        if not center_sigma_px > 0:
            raise GeometryError(f"center_sigma_px must be positive, got {center_sigma_px}")
        prior_sigma = float(center_sigma_px)
    names = ["heading_deg", "tilt_e_deg", "tilt_n_deg"]
    tilt_az = math.radians(camera.tilt_azimuth_deg)
    x0 = [camera.heading_deg, camera.tilt_deg * math.sin(tilt_az),
          camera.tilt_deg * math.cos(tilt_az)]
    if fit_center:
        names += ["cx_px", "cy_px"]
        x0 += [camera.lens.cx_px, camera.lens.cy_px]
    if fit_scale:
        names += ["log_scale"]
        x0 += [0.0]
    if fit_offset:
        names += ["offset_s"]
        x0 += [offset_s]
    x0 = np.asarray(x0, float)
    n_params = len(names)

    u = np.concatenate([o.u_px for o in obs])
    v = np.concatenate([o.v_px for o in obs])
    src = np.concatenate([[o.source] * len(o) for o in obs])
    gsize = []   # size of each observation's group (observations sharing a direction error)
    for o in obs:
        g = np.arange(len(o)) if o.group is None else np.unique(o.group, return_inverse=True)[1]
        gsize.append(np.bincount(g)[g])
    gsize = np.concatenate(gsize).astype(float)
    clustered = any(o.group is not None for o in obs)
    sig_px = np.concatenate([o.sigma_px for o in obs])
    sig_dir = np.concatenate([o.sigma_dir_rad for o in obs])
    # radial scale (px/rad) at each observation, from the initial lens: converts the
    # direction's angular sigma into pixels
    lens0 = camera.lens
    d0 = lens0.pixel_to_ray(u, v)
    th0 = np.arctan2(np.hypot(d0[:, 0], d0[:, 1]), d0[:, 2])
    scale_px = lens0.radial_scale_px_per_rad(th0)
    # a direction error shared by a group of observations (the detections between the same
    # two ADS-B positions) counts once: its variance is spread over the group, so 15 fps of
    # detections do not weigh as 15 independent ADS-B positions
    sigma_tot = np.sqrt(sig_px ** 2 + gsize * (sig_dir * scale_px) ** 2)
    if 2 * u.size <= n_params:
        raise SkyfixError(f"orientation: {u.size} observations cannot determine "
                          f"{n_params} parameters ({', '.join(names)})")

    def unpack(x):
        p = dict(zip(names, x))
        lens = lens0
        if fit_center:
            lens = lens.with_center(p["cx_px"], p["cy_px"])
        if fit_scale:
            lens = scale_lens(lens, math.exp(p["log_scale"]))
        return p, lens

    def directions(off: float) -> np.ndarray:
        return np.concatenate([o.direction(off) for o in obs])

    static_dirs = directions(offset_s) if not fit_offset else None

    def predict(x):
        p, lens = unpack(x)
        R = _R_from(p["heading_deg"], p["tilt_e_deg"], p["tilt_n_deg"])
        d = directions(p["offset_s"]) if fit_offset else static_dirs
        return lens.ray_to_pixel(d @ R)

    use_prior = fit_center and prior_sigma is not None
    c0 = np.array([lens0.cx_px, lens0.cy_px])

    def resid(x, keep):
        pu, pv = predict(x)
        r = np.nan_to_num(np.stack([(pu - u) / sigma_tot, (pv - v) / sigma_tot],
                                   axis=-1)[keep], nan=1e3).ravel()
        if use_prior:
            i = names.index("cx_px")
            r = np.concatenate([r, (x[i:i + 2] - c0) / prior_sigma])
        return r

    keep = np.ones(u.size, bool)
    x_scale = np.array([0.1 if n.endswith("_deg") else 1.0 if n.endswith("_px")
                        else 1e-3 if n == "log_scale" else 0.1 for n in names])
    if fit_center:
        # staged start: heading, tilt (and offset) with the centre held at its start, then
        # everything from there: the joint fit then starts near the valley along which centre
        # and tilt trade off instead of 2 deg of heading away from it
        free = np.array([n not in ("cx_px", "cy_px") for n in names])

        def resid_held(xf, keep):
            xx = x0.copy()
            xx[free] = xf
            return resid(xx, keep)

        r0 = least_squares(resid_held, x0[free], args=(keep,), loss="soft_l1", f_scale=3.0,
                           x_scale=x_scale[free], method="trf")
        x0 = x0.copy()
        x0[free] = r0.x
    r1 = least_squares(resid, x0, args=(keep,), loss="soft_l1", f_scale=3.0,
                       x_scale=x_scale, method="trf")
    e = np.hypot(*resid(r1.x, np.ones(u.size, bool))[:2 * u.size].reshape(-1, 2).T)
    robust_sigma = max(np.median(e) / 1.1774, 1e-9)  # median of a Rayleigh(1) is 1.1774
    keep = e <= outlier_sigma * max(robust_sigma, 1.0)
    if 2 * keep.sum() <= n_params:
        raise SkyfixError(f"orientation: only {keep.sum()} of {u.size} observations agree "
                          "with any orientation; check the inputs and the initial camera")
    r2 = least_squares(resid, r1.x, args=(keep,), x_scale=x_scale, method="trf")
    x = r2.x
    dof = max(2 * keep.sum() + 2 * use_prior - n_params, 1)
    chi2_red = float(2 * r2.cost / dof)
    J = r2.jac
    # With grouped (ADS-B) observations the residuals cannot show the ADS-B error: the
    # smoothed track's error is slow and the fit absorbs much of it, so the residual scatter
    # (chi2 < 1) would shrink the sigmas below what the stated ADS-B error implies. The
    # stated sigmas (each ADS-B position's error counted once) set the floor.
    cov_scale = max(chi2_red, 1.0) if clustered else chi2_red
    try:
        cov = np.linalg.inv(J.T @ J) * cov_scale
    except np.linalg.LinAlgError:
        cov = np.full((n_params, n_params), np.nan)
    sd = np.sqrt(np.clip(np.diag(cov), 0, None))
    separability = None
    warnings: list[str] = []
    if fit_center:
        separability = _separability(J[:2 * int(keep.sum())], cov_scale, names)
        if use_prior:
            separability["prior_sigma_px"] = prior_sigma
            separability["prior_center_px"] = [float(c0[0]), float(c0[1])]
        rho = separability["canonical_correlation"]
        if not (rho <= separability_threshold
                or separability["tilt_sigma_data_only_deg"] <= tilt_sigma_warn_deg):
            dirn = separability["weak_center_direction_deg"]
            s_t = separability["tilt_sigma_data_only_deg"]
            if use_prior:
                warnings.append(
                    f"the observations cannot separate the lens centre from the tilt "
                    f"(centre-tilt correlation {rho:.3f} from the data alone; along image "
                    f"direction {dirn:.0f} deg the tilt sigma from the data alone is "
                    f"{s_t:.3g} deg): the tilt rests on the centre prior "
                    f"(+-{prior_sigma:.3g} px, about "
                    f"{prior_sigma / _px_per_deg(lens0):.3f} deg of tilt per sigma); add observations at low elevation in other azimuths "
                    "(another pass, stars) to free it")
            else:
                warnings.append(
                    f"the observations cannot separate the lens centre from the tilt "
                    f"(centre-tilt correlation {rho:.3f}; tilt sigma {s_t:.3g} deg): give the "
                    "lens-circle centre as a prior (center_prior / --center-prior) or add "
                    "observations at low elevation in other azimuths")

    p, lens = unpack(x)
    tilt, tilt_az_deg = _tilt_polar(p["tilt_e_deg"], p["tilt_n_deg"])
    cam = Camera(lens=lens, width_px=camera.width_px, height_px=camera.height_px,
                 heading_deg=float(p["heading_deg"] % 360.0), tilt_deg=float(tilt),
                 tilt_azimuth_deg=float(tilt_az_deg))
    params = {"heading_deg": cam.heading_deg, "tilt_deg": tilt, "tilt_azimuth_deg": tilt_az_deg,
              "tilt_e_deg": p["tilt_e_deg"], "tilt_n_deg": p["tilt_n_deg"]}
    i_e, i_n = names.index("tilt_e_deg"), names.index("tilt_n_deg")
    sigmas = {"heading_deg": sd[0], "tilt_e_deg": sd[i_e], "tilt_n_deg": sd[i_n]}
    # the camera carries its orientation's uncertainty (camera.toml; fusion's sigma_m)
    cam = cam.with_orientation_sigma(float(sd[0]), float(max(sd[i_e], sd[i_n])))
    if tilt > 0:
        g_t = np.zeros(n_params)
        g_t[[i_e, i_n]] = [p["tilt_e_deg"] / tilt, p["tilt_n_deg"] / tilt]
        g_a = np.zeros(n_params)
        g_a[[i_e, i_n]] = [p["tilt_n_deg"] / tilt ** 2, -p["tilt_e_deg"] / tilt ** 2]
        sigmas["tilt_deg"] = float(np.sqrt(g_t @ cov @ g_t))
        sigmas["tilt_azimuth_deg"] = float(np.degrees(np.sqrt(g_a @ cov @ g_a)))
    if fit_center:
        params.update(cx_px=p["cx_px"], cy_px=p["cy_px"])
        sigmas.update(cx_px=sd[names.index("cx_px")], cy_px=sd[names.index("cy_px")])
    if fit_scale:
        params["scale"] = math.exp(p["log_scale"])
        sigmas["scale"] = params["scale"] * sd[names.index("log_scale")]
    if fit_offset:
        params["offset_s"] = p["offset_s"]
        sigmas["offset_s"] = sd[names.index("offset_s")]
    params = {k: float(val) for k, val in params.items()}
    sigmas = {k: float(val) for k, val in sigmas.items()}

    pu, pv = predict(x)
    res_px = np.stack([pu - u, pv - v], axis=-1)
    d_obs = cam.pixel_to_ray_enu(u, v)
    d_true = directions(params.get("offset_s", offset_s))
    res_deg = np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", d_obs, d_true), -1, 1)))
    per_source = {}
    for s in dict.fromkeys(src):
        m = (src == s) & keep
        per_source[s] = {"n": int((src == s).sum()), "n_used": int(m.sum()),
                         "rms_px": _rms(np.hypot(*res_px[m].T)),
                         "rms_deg": _rms(res_deg[m])}
    return OrientationFit(
        camera=cam, params=params, sigmas=sigmas, covariance=cov, param_names=names,
        rms_px=_rms(np.hypot(*res_px[keep].T)), rms_deg=_rms(res_deg[keep]),
        chi2_reduced=chi2_red, n_used=int(keep.sum()), n_outliers=int((~keep).sum()),
        per_source=per_source, residual_px=res_px, residual_deg=res_deg, inlier=keep,
        sources=src, success=bool(r2.success), message=str(r2.message),
        extra={"warnings": warnings,
               **({"separability": separability,
                   "correlation_center_tilt": _corr_block(cov, names)}
                  if fit_center else {})})


def _px_per_deg(lens: LensModel) -> float:
    """Radial scale near the axis, px per degree."""
    return float(lens.radial_scale_px_per_rad(np.array([1e-3]))[0]) * math.pi / 180.0


def _corr_block(cov: np.ndarray, names: list) -> dict:
    """Correlations of (cx_px, cy_px) with (tilt_e_deg, tilt_n_deg) in ``cov``."""
    sd = np.sqrt(np.clip(np.diag(cov), 1e-300, None))
    out = {}
    for a in ("cx_px", "cy_px"):
        for b in ("tilt_e_deg", "tilt_n_deg"):
            i, j = names.index(a), names.index(b)
            out[f"{a}:{b}"] = float(cov[i, j] / (sd[i] * sd[j]))
    return out


def _separability(J_data: np.ndarray, chi2_red: float, names: list) -> dict:
    """How well the observations alone (no centre prior) separate centre and tilt.

    From the data rows of the Jacobian: the largest canonical correlation between the
    centre (cx, cy) and the tilt (e, n) blocks of ``(J^T J)^-1``, the tilt's 1-sigma without
    the prior (largest axis, deg), and the image direction (deg from +u toward +v) of the
    centre's least-determined axis.
    """
    ic = [names.index("cx_px"), names.index("cy_px")]
    it = [names.index("tilt_e_deg"), names.index("tilt_n_deg")]
    H = J_data.T @ J_data
    try:
        C = np.linalg.inv(H) * max(chi2_red, 1e-12)
        Caa, Cbb, Cab = C[np.ix_(ic, ic)], C[np.ix_(it, it)], C[np.ix_(ic, it)]
        M = np.linalg.solve(Caa, Cab) @ np.linalg.solve(Cbb, Cab.T)
        rho = float(np.sqrt(np.clip(np.max(np.real(np.linalg.eigvals(M))), 0.0, 1.0)))
        wt, vt = np.linalg.eigh(Cbb)
        wc, vc = np.linalg.eigh(Caa)
        s_tilt = float(np.sqrt(max(wt[-1], 0.0)))
        weak = vc[:, -1]
        s_c = float(np.sqrt(max(wc[-1], 0.0)))
        if not np.all(np.isfinite(C)) or np.linalg.cond(H) > 1e15:
            raise np.linalg.LinAlgError
    except np.linalg.LinAlgError:
        return {"canonical_correlation": 1.0, "tilt_sigma_data_only_deg": math.inf,
                "center_sigma_data_only_px": math.inf, "weak_center_direction_deg": math.nan}
    return {"canonical_correlation": rho, "tilt_sigma_data_only_deg": s_tilt,
            "center_sigma_data_only_px": s_c,
            "weak_center_direction_deg": float(math.degrees(math.atan2(weak[1], weak[0]))
                                               % 180.0)}


def _rms(a) -> float:
    a = np.asarray(a, float)
    return float(np.sqrt(np.mean(a ** 2))) if a.size else math.nan


# Landmarks -------------------------------------------------------------------------------

def landmark_observations(u_px, v_px, lat_deg, lon_deg, alt_m, site: Geodetic, *,
                          sigma_px: float = 1.0, sigma_m: float = 0.5,
                          labels=None) -> ObservationSet:
    """Observations of landmarks with known WGS84 positions seen from ``site``.

    ``sigma_m``: 1-sigma position error of each landmark (its angular sigma is
    ``sigma_m / range``).
    """
    p = geodetic_to_enu(lat_deg, lon_deg, alt_m, site)
    rng = np.linalg.norm(p, axis=-1)
    if np.any(rng < 1.0):
        raise GeometryError("a landmark is within 1 m of the site; its direction is undefined")
    return ObservationSet("landmark", u_px, v_px, _fixed(p), sigma_m / rng, sigma_px,
                          labels=None if labels is None else np.asarray(labels), range_m=rng)


# Sun and stars (PyEphem, offline) --------------------------------------------------------

def _ephem():
    try:
        import ephem
    except ImportError:
        raise SkyfixError("the sun and star ephemerides need PyEphem: pip install "
                          "'skyfix[astro]'") from None
    return ephem


def _observer(site: Geodetic, refraction: bool):
    ephem = _ephem()
    obs = ephem.Observer()
    obs.lat = math.radians(site.lat_deg)
    obs.lon = math.radians(site.lon_deg)
    obs.elevation = float(site.alt_m)
    if not refraction:
        obs.pressure = 0.0
    return obs


_EPHEM_UNIX_EPOCH = 25567.5  # ephem.Date('1970/1/1 00:00:00') (Dublin Julian days)


def _az_alt_enu(az, alt) -> np.ndarray:
    az = np.asarray(az, float)
    alt = np.asarray(alt, float)
    return np.stack([np.cos(alt) * np.sin(az), np.cos(alt) * np.cos(az), np.sin(alt)], -1)


def sun_direction_enu(t_unix_s, site: Geodetic, *, refraction: bool = True) -> np.ndarray:
    """Apparent topocentric unit ENU direction (N, 3) of the sun's centre at UTC times.

    PyEphem (VSOP87); ``refraction`` adds standard atmospheric refraction (15 C, 1010 hPa),
    which is what a camera sees.
    """
    ephem = _ephem()
    obs = _observer(site, refraction)
    sun = ephem.Sun()
    t = np.atleast_1d(np.asarray(t_unix_s, float))
    az = np.empty(t.size)
    alt = np.empty(t.size)
    for i, ti in enumerate(t):
        obs.date = _EPHEM_UNIX_EPOCH + ti / 86400.0
        sun.compute(obs)
        az[i], alt[i] = float(sun.az), float(sun.alt)
    return _az_alt_enu(az, alt)


def sun_observations(t_unix_s, u_px, v_px, site: Geodetic, *, sigma_px: float = 1.0,
                     sigma_deg: float = 0.005, refraction: bool = True,
                     min_elevation_deg: float = 3.0) -> ObservationSet:
    """The sun's pixel track against its ephemeris.

    Points with the sun below ``min_elevation_deg`` (where refraction is uncertain) are
    dropped. ``sigma_deg`` is the ephemeris and timing error.
    """
    t = np.asarray(t_unix_s, float).ravel()
    d = sun_direction_enu(t, site, refraction=refraction)
    keep = d[:, 2] > math.sin(math.radians(min_elevation_deg))
    u = np.asarray(u_px, float).ravel()
    v = np.asarray(v_px, float).ravel()
    return ObservationSet("sun", u[keep], v[keep], _fixed(d[keep]), math.radians(sigma_deg),
                          sigma_px)


def star_catalogue() -> list[str]:
    """Names of the bright stars in PyEphem's built-in catalogue, one name per star (the
    catalogue lists a few stars twice under other spellings: Sirrah/Alpheratz, Hadar/Agena)."""
    _ephem()
    import ephem.stars

    seen: dict[tuple[float, float], str] = {}
    for name, body in sorted(ephem.stars.stars.items()):
        key = (round(float(body._ra), 6), round(float(body._dec), 6))
        seen.setdefault(key, name)
    return sorted(seen.values())


def star_direction_enu(names, t_unix_s, site: Geodetic, *, refraction: bool = True
                       ) -> tuple[np.ndarray, np.ndarray]:
    """Apparent unit ENU directions (N, 3) and visual magnitudes (N,) of named stars.

    ``t_unix_s`` is one time or one per name.
    """
    ephem = _ephem()
    import ephem.stars

    names = np.atleast_1d(np.asarray(names, dtype=str))
    t = np.broadcast_to(np.asarray(t_unix_s, float), names.shape)
    obs = _observer(site, refraction)
    az = np.empty(names.size)
    alt = np.empty(names.size)
    mag = np.empty(names.size)
    for i, (name, ti) in enumerate(zip(names, t)):
        if name not in ephem.stars.stars:
            raise DataError(None, f"unknown star {name!r}: expected a name from PyEphem's "
                            "catalogue (skyfix.calibrate.orientation.star_catalogue())")
        obs.date = _EPHEM_UNIX_EPOCH + float(ti) / 86400.0
        body = ephem.star(str(name))
        body.compute(obs)
        az[i], alt[i], mag[i] = float(body.az), float(body.alt), float(body.mag)
    return _az_alt_enu(az, alt), mag


def star_observations(names, t_unix_s, u_px, v_px, site: Geodetic, *, sigma_px: float = 0.5,
                      refraction: bool = True, min_elevation_deg: float = 5.0
                      ) -> ObservationSet:
    """Identified stars: names, times and pixel positions."""
    d, _ = star_direction_enu(names, t_unix_s, site, refraction=refraction)
    keep = d[:, 2] > math.sin(math.radians(min_elevation_deg))
    u = np.asarray(u_px, float).ravel()
    v = np.asarray(v_px, float).ravel()
    return ObservationSet("star", u[keep], v[keep], _fixed(d[keep]), 1e-5, sigma_px,
                          labels=np.atleast_1d(np.asarray(names, str))[keep])


def match_stars(u_px, v_px, t_unix_s: float, site: Geodetic, camera: Camera, *,
                mag_limit: float = 3.0, gate_px: float = 25.0, min_elevation_deg: float = 5.0,
                refraction: bool = True, sigma_px: float = 0.5,
                rounds: int = 3) -> tuple[ObservationSet, OrientationFit | None]:
    """Identify point sources of one night image with catalogue stars, refining as it goes.

    Catalogue stars brighter than ``mag_limit`` above ``min_elevation_deg`` are projected
    with ``camera``; each is paired with the nearest point source within the gate (one to
    one, by linear assignment). After each round heading and tilt are refitted from the
    pairs and the gate shrinks, so a camera a few degrees off is still matched.

    Returns the identified :class:`ObservationSet` and the last fit (None if too few).
    """
    from scipy.optimize import linear_sum_assignment

    names = np.asarray(star_catalogue())
    d, mag = star_direction_enu(names, t_unix_s, site, refraction=refraction)
    up = (d[:, 2] > math.sin(math.radians(min_elevation_deg))) & (mag <= mag_limit)
    names, d = names[up], d[up]
    u = np.asarray(u_px, float).ravel()
    v = np.asarray(v_px, float).ravel()
    cam = camera
    fit = None
    gate = gate_px
    chosen = None
    for _ in range(max(1, rounds)):
        pu, pv = cam.enu_to_pixel(d)
        vis = cam.in_view(d)
        D = np.hypot(pu[vis, None] - u[None, :], pv[vis, None] - v[None, :])
        cost = np.where(D <= gate, D, 1e6)
        rows, cols = linear_sum_assignment(cost)
        ok = cost[rows, cols] <= gate
        idx_star = np.flatnonzero(vis)[rows[ok]]
        chosen = (idx_star, cols[ok])
        if len(idx_star) < 3:
            return ObservationSet("star", u[:0], v[:0], _fixed(np.zeros((0, 3))), 1e-5,
                                  sigma_px), None
        obs = ObservationSet("star", u[cols[ok]], v[cols[ok]], _fixed(d[idx_star]), 1e-5,
                             sigma_px, labels=names[idx_star])
        fit = fit_orientation(cam, [obs])
        cam = replace(camera, heading_deg=fit.camera.heading_deg, tilt_deg=fit.camera.tilt_deg,
                      tilt_azimuth_deg=fit.camera.tilt_azimuth_deg)
        gate = max(3.0, min(gate, 6.0 * max(fit.rms_px, 0.5)))
    idx_star, idx_pt = chosen
    return ObservationSet("star", u[idx_pt], v[idx_pt], _fixed(d[idx_star]), 1e-5, sigma_px,
                          labels=names[idx_star]), fit


# ADS-B -----------------------------------------------------------------------------------

def adsb_observations(t_det_unix_s, u_px, v_px, t_adsb_unix_s, lat_deg, lon_deg, alt_m,
                      site: Geodetic, *, sigma_px: float = 1.0, sigma_pos_m: float = 10.0,
                      sigma_alt_m: float = 10.0, sigma_t_s: float = 0.05,
                      max_gap_s: float = 5.0, max_offset_s: float = 5.0,
                      smooth: bool = True) -> ObservationSet:
    """One site's detections of an aircraft against its ADS-B positions.

    Positions are interpolated linearly in time (in the site's ENU) at the detection's true
    time ``t_det - offset_s`` (site stamp = true time + offset). Each detection's direction
    sigma is ADS-B's position error (horizontal ``sigma_pos_m``, vertical ``sigma_alt_m``,
    plus speed times ``sigma_t_s``) divided by the range, so close passes weigh little.
    Detections outside the ADS-B coverage (with a ``max_offset_s`` margin) or inside a gap
    longer than ``max_gap_s`` are dropped. With ``smooth`` the ADS-B positions of each
    stretch without gaps are first smoothed (:func:`smooth_track`): by the lowest-degree
    polynomial in time (1 to 3) whose residuals match the track's own noise level, else by a
    cubic smoothing spline chosen by generalized cross-validation: it averages out position
    noise and the 25-ft altitude steps without assuming a straight path.
    """
    ta = np.asarray(t_adsb_unix_s, float).ravel()
    t_ref = float(ta.min()) if ta.size else 0.0
    ta = ta - t_ref  # relative times: offsets of microseconds stay resolvable in float64
    order = np.argsort(ta, kind="stable")
    ta = ta[order]
    if ta.size < 2:
        raise DataError(None, "ADS-B: need at least two positions of the aircraft")
    if np.any(np.diff(ta) <= 0):
        keep_a = np.concatenate([[True], np.diff(ta) > 0])
        order, ta = order[keep_a], ta[keep_a]
    p = geodetic_to_enu(np.asarray(lat_deg, float).ravel()[order],
                        np.asarray(lon_deg, float).ravel()[order],
                        np.asarray(alt_m, float).ravel()[order], site)
    if smooth and ta.size >= 8:
        # altitude reported in steps (25 ft): it changes in whole steps and often not at all;
        # its scatter about a smooth path is step^2 / 12 (for the up component, ~ altitude)
        alt_sorted = np.asarray(alt_m, float).ravel()[order]
        da = np.abs(np.diff(alt_sorted))
        nz = da > 1e-3
        floor = np.zeros(3)
        if nz.any() and np.mean(~nz) > 0.3:
            floor[2] = float(da[nz].min()) ** 2 / 12.0
        # smooth each stretch without gaps on its own
        cuts = np.flatnonzero(np.diff(ta) > max_gap_s) + 1
        ps = p.copy()
        for seg in np.split(np.arange(ta.size), cuts):
            if seg.size >= 8:
                ps[seg] = smooth_track(ta[seg], p[seg], noise_floor_m2=floor)[0]
        p = ps
    td = np.asarray(t_det_unix_s, float).ravel() - t_ref
    u = np.asarray(u_px, float).ravel()
    v = np.asarray(v_px, float).ravel()
    # coverage and gaps, judged at zero offset with a margin
    j = np.searchsorted(ta, td)
    inside = (td >= ta[0] + max_offset_s) & (td <= ta[-1] - max_offset_s)
    jj = np.clip(j, 1, ta.size - 1)
    gap = ta[jj] - ta[jj - 1]
    keep = inside & (gap <= max_gap_s)
    td, u, v = td[keep], u[keep], v[keep]

    def positions(off: float) -> np.ndarray:
        t = td - off
        return np.stack([np.interp(t, ta, p[:, k]) for k in range(3)], axis=-1)

    def direction(off: float) -> np.ndarray:
        q = positions(off)
        return q / np.linalg.norm(q, axis=-1, keepdims=True)

    q0 = positions(0.0)
    rng = np.linalg.norm(q0, axis=-1)
    vel = (positions(-0.5) - positions(0.5))  # metres per second (1 s apart)
    speed = np.linalg.norm(vel, axis=-1)
    # angular sigma: position error across the line of sight (a vertical error is seen
    # times the cosine of the elevation; a horizontal one, conservatively, in full)
    cos_el = np.hypot(q0[:, 0], q0[:, 1]) / rng
    sig_m = np.sqrt(sigma_pos_m ** 2 + (sigma_alt_m * cos_el) ** 2 + (speed * sigma_t_s) ** 2)
    return ObservationSet("adsb", u, v, direction, sig_m / rng, sigma_px, uses_offset=True,
                          range_m=rng, group=jj[keep])


def smooth_track(t_s: np.ndarray, p: np.ndarray, *, max_degree: int = 3,
                 confidence: float = 0.99, noise_floor_m2=None) -> tuple[np.ndarray, str]:
    """Smoothed positions (N, 3) of one gap-free ADS-B stretch and the method used.

    The noise of each component is estimated without a model, from second differences
    (for white noise ``var(y[i-1] - 2 y[i] + y[i+1]) = 6 sigma^2``, taken robustly by the
    median), at least ``noise_floor_m2`` per component (the altitude's ``step^2 / 12`` when it
    comes in 25-ft steps, which second differences of a slow climb do not see). The
    lowest-degree polynomial in time (1..``max_degree``) whose residual variance
    is within the chi-square bound (``confidence``) of that noise in every component is
    used: a straight or gently curving pass is averaged over its whole length. Otherwise
    (a turn) each component gets a cubic smoothing spline with its strength chosen by
    generalized cross-validation (``scipy.interpolate.make_smoothing_spline``).
    """
    from scipy.interpolate import make_smoothing_spline
    from scipy.stats import chi2

    t = np.asarray(t_s, float)
    p = np.asarray(p, float)
    n = t.size
    tc = (t - t.mean()) / max(float(np.ptp(t)), 1e-9)
    # noise from second differences of (possibly uneven) samples, divided-difference form
    h1, h2 = np.diff(t)[:-1], np.diff(t)[1:]
    w = np.stack([h2, -(h1 + h2), h1], -1) / (h1 + h2)[:, None]  # zero on any line
    norm2 = np.sum(w ** 2, -1)
    d2 = (w[:, 0, None] * p[:-2] + w[:, 1, None] * p[1:-1] + w[:, 2, None] * p[2:])
    # robust: median of squares / median of chi2(1) = 0.455, per unit weight norm
    q = d2 ** 2 / norm2[:, None]
    sig2 = np.median(q, axis=0) / 0.4549
    if noise_floor_m2 is not None:
        sig2 = np.maximum(sig2, np.asarray(noise_floor_m2, float))
    sig2 = np.maximum(sig2, 1e-6)
    for deg in range(1, max_degree + 1):
        if n <= deg + 3:
            break
        V = np.vander(tc, deg + 1)
        coef, *_ = np.linalg.lstsq(V, p, rcond=None)
        fit = V @ coef
        dof = n - deg - 1
        bound = chi2.ppf(confidence, dof) / dof
        if np.all(np.sum((p - fit) ** 2, 0) / dof <= sig2 * bound):
            return fit, f"polynomial degree {deg}"
    return (np.stack([make_smoothing_spline(t, p[:, k])(t) for k in range(p.shape[1])], -1),
            "smoothing spline")


# Finding the sun and stars in images -----------------------------------------------------

def find_sun_px(gray: np.ndarray, *, min_level: int = 240, min_area_px: int = 4
                ) -> tuple[float, float] | None:
    """Centroid (u_px, v_px) of the sun: the largest blob at the image's brightest level.

    Returns None when nothing reaches ``min_level`` (clouds, night).
    """
    import cv2

    g = np.asarray(gray)
    if g.ndim != 2:
        raise GeometryError(f"gray image must be 2-D, got shape {g.shape}")
    top = int(g.max())
    if top < min_level:
        return None
    mask = (g >= max(min_level, top - 8)).astype(np.uint8)
    n, lab, stats, cent = cv2.connectedComponentsWithStats(mask, connectivity=8)
    if n < 2:
        return None
    k = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    if stats[k, cv2.CC_STAT_AREA] < min_area_px:
        return None
    return float(cent[k, 0]), float(cent[k, 1])


def detect_point_sources(gray: np.ndarray, *, k_sigma: float = 6.0, max_sources: int = 300,
                         max_area_px: int = 60) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Point sources (stars) in a night image: (u_px, v_px, flux), brightest first.

    Background by a 15-px median filter; noise from the median absolute deviation; blobs
    above ``k_sigma`` noise and smaller than ``max_area_px``; flux-weighted centroids.
    """
    import cv2

    g = np.asarray(gray)
    if g.ndim != 2:
        raise GeometryError(f"gray image must be 2-D, got shape {g.shape}")
    g8 = g if g.dtype == np.uint8 else np.clip(g, 0, 255).astype(np.uint8)
    bg = cv2.medianBlur(g8, 15).astype(np.float32)
    sig = g8.astype(np.float32) - bg
    noise = 1.4826 * float(np.median(np.abs(sig - np.median(sig)))) + 0.5
    mask = (sig > k_sigma * noise).astype(np.uint8)
    n, lab, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    if n < 2:
        return np.zeros(0), np.zeros(0), np.zeros(0)
    w = np.clip(sig, 0, None).ravel()
    labf = lab.ravel()
    H, W = g.shape
    yy, xx = np.divmod(np.arange(H * W), W)
    flux = np.bincount(labf, weights=w, minlength=n)
    su = np.bincount(labf, weights=w * xx, minlength=n)
    sv = np.bincount(labf, weights=w * yy, minlength=n)
    ids = np.arange(1, n)
    ids = ids[(stats[ids, cv2.CC_STAT_AREA] <= max_area_px) & (flux[ids] > 0)]
    ids = ids[np.argsort(-flux[ids])][:max_sources]
    return su[ids] / flux[ids], sv[ids] / flux[ids], flux[ids]


def sun_track_from_video(video, frames_csv, *, every_n: int = 30, min_level: int = 240
                         ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The sun's pixel track in a video: (t_unix_s, u_px, v_px) of every ``every_n``-th frame.

    Frames where no saturated blob is found (clouds) are skipped.
    """
    from skyfix.survey import read_frames_csv
    from skyfix.video import VideoReader

    t_all = read_frames_csv(frames_csv)
    ts, us, vs = [], [], []
    with VideoReader(video) as reader:
        for frame in reader:
            if frame.index % every_n:
                continue
            if frame.index >= t_all.size:
                raise DataError(frames_csv, f"has {t_all.size} rows but the video has more "
                                "frames")
            c = find_sun_px(frame.gray, min_level=min_level)
            if c is not None:
                ts.append(t_all[frame.index])
                us.append(c[0])
                vs.append(c[1])
    return np.asarray(ts), np.asarray(us), np.asarray(vs)


def gate_observations(obs: ObservationSet, camera: Camera, gate_px: float,
                      offset_s: float = 0.0) -> ObservationSet:
    """Keep the observations within ``gate_px`` of where ``camera`` predicts them (drops
    detections of other objects before a fit; the gate must exceed the initial error)."""
    d = obs.direction(offset_s)
    pu, pv = camera.enu_to_pixel(d)
    keep = np.flatnonzero(np.hypot(pu - obs.u_px, pv - obs.v_px) <= gate_px)
    return obs.subset(keep)
