"""Lens calibration from markers at known angles: the paper's section-4 experiment.

The paper photographs markers on a wall and ceiling every 10 degrees of elevation from -20 to
+90 (the lens axis), from six camera rotations 60 degrees apart. Figure 11 is the pixel
distance between markers 10 degrees apart (90 to 80, 80 to 70, ...), averaged over the
rotations; the mean of those distances, 48.07 px, gives ``p_ave = 4.807 px/deg`` and the
per-angle differences from the mean are added as corrections.

:func:`paper_calibration` reproduces that, and turns the differences into the
``theta_correction`` table of :class:`skyfix.camera.Equidistant` (the cumulative difference
at each marker: true zenith angle minus ``r / p_ave``), so the paper's lens model is usable
as it is. :func:`fit_kannala_brandt_markers` fits the smooth
:class:`skyfix.camera.KannalaBrandt` model to the same markers (a shared centre and lens,
one heading per camera rotation) with residuals and parameter sigmas.

Input table (CSV): ``u_px, v_px, elevation_deg, rotation`` and optionally ``azimuth_deg``
(the marker's azimuth in the room; without it all markers of a rotation are taken to lie on
one vertical line, as in the paper). Elevation is measured from the lens base plane, 90 at
the lens axis; -20 is 110 degrees off axis.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.optimize import least_squares

from skyfix.calibrate._io import read_numeric_csv
from skyfix.camera import Equidistant, KannalaBrandt
from skyfix.errors import DataError

__all__ = ["Markers", "read_markers_csv", "PaperCalibration", "paper_calibration",
           "MarkerFit", "fit_kannala_brandt_markers", "plot_figure11", "calibration_json",
           "markers_from_image", "concat_markers"]


@dataclass(frozen=True)
class Markers:
    """Marker observations: pixel, known angles (degrees) and the camera rotation id."""

    u_px: np.ndarray
    v_px: np.ndarray
    elevation_deg: np.ndarray
    azimuth_deg: np.ndarray      # NaN where not given
    rotation: np.ndarray         # str ids
    line: np.ndarray = field(default=None)  # source line numbers (for messages)
    file: str | None = None

    def __post_init__(self) -> None:
        n = np.asarray(self.u_px).size
        if self.line is None:
            object.__setattr__(self, "line", np.arange(2, n + 2))


def read_markers_csv(path: str | Path) -> Markers:
    """Read a markers CSV (``u_px, v_px, elevation_deg, rotation[, azimuth_deg]``)."""
    t = read_numeric_csv(path, required=("u_px", "v_px", "elevation_deg", "rotation"),
                         optional=("azimuth_deg",), text=("rotation",), min_rows=3)
    el = t["elevation_deg"]
    bad = np.flatnonzero((el > 90.0) | (el < -90.0))
    if bad.size:
        raise DataError(path, f"elevation_deg must be in [-90, 90], got {el[bad[0]]}",
                        line=int(t["_line"][bad[0]]))
    empty = np.flatnonzero(np.char.str_len(t["rotation"]) == 0)
    if empty.size:
        raise DataError(path, "rotation must be an id of the camera rotation, got ''",
                        line=int(t["_line"][empty[0]]))
    az = t.get("azimuth_deg", np.full(el.size, np.nan))
    return Markers(t["u_px"], t["v_px"], el, az, t["rotation"], t["_line"], str(path))


def _lines(m: Markers) -> dict[tuple[str, float], np.ndarray]:
    """Marker indices grouped into lines (rotation, azimuth), 90-degree markers shared."""
    groups: dict[tuple[str, float], list[int]] = {}
    top = m.elevation_deg >= 90.0 - 1e-9
    for rot in dict.fromkeys(m.rotation):
        in_rot = m.rotation == rot
        az = np.where(np.isnan(m.azimuth_deg), 0.0, np.round(m.azimuth_deg, 6))
        for a in dict.fromkeys(az[in_rot & ~top]):
            idx = np.flatnonzero(in_rot & ((az == a) | top))
            groups[(str(rot), float(a))] = idx[np.argsort(-m.elevation_deg[idx], kind="stable")]
    return groups


@dataclass
class PaperCalibration:
    """The paper's result: p_ave, the step table and the Equidistant lens it implies.

    ``steps``: list of dicts ``from_deg, to_deg, pixel_distance_px`` (mean over lines),
    ``std_px`` (over lines), ``n``, ``difference_px`` (from the mean step, the Figure 11
    labels), ``difference_deg`` (``difference_px / p_ave``). ``theta_correction``: the
    Equidistant table ``[[theta_raw_deg, add_deg], ...]``.
    """

    p_ave_px_per_deg: float
    mean_step_px: float
    step_deg: float
    steps: list
    theta_correction: list
    center_px: tuple[float, float]
    center_spread_px: float
    max_rotation_deviation_px: float
    regression: tuple[float, float]
    lens: Equidistant
    residual_deg: np.ndarray

    @property
    def rms_residual_deg(self) -> float:
        return float(np.sqrt(np.mean(self.residual_deg ** 2)))


def paper_calibration(m: Markers, center_px: tuple[float, float] | None = None
                      ) -> PaperCalibration:
    """Reproduce the paper's section-4 analysis.

    Parameters
    ----------
    m : markers; every rotation needs its 90-degree (lens axis) marker unless ``center_px``
    center_px : lens centre to start each line from instead of the 90-degree markers
    """
    lines = _lines(m)
    if not lines:
        raise DataError(m.file, "no marker lines: expected markers below 90 degrees")
    per_step: dict[tuple[float, float], list[float]] = {}
    per_step_rot: dict[tuple[float, float], dict[str, list[float]]] = {}
    tops = []
    for (rot, _az), idx in lines.items():
        el = m.elevation_deg[idx]
        u, v = m.u_px[idx], m.v_px[idx]
        if el[0] < 90.0 - 1e-9:
            if center_px is None:
                raise DataError(m.file, f"rotation {rot!r} has no 90-degree (lens axis) marker "
                                "to start from: add it or give the lens centre")
            u = np.concatenate([[center_px[0]], u])
            v = np.concatenate([[center_px[1]], v])
            el = np.concatenate([[90.0], el])
        else:
            tops.append((u[0], v[0]))
        if np.any(np.diff(el) == 0):
            i = idx[int(np.flatnonzero(np.diff(el) == 0)[0])]
            raise DataError(m.file, f"two markers at elevation {m.elevation_deg[i]} in one "
                            f"line of rotation {rot!r}", line=int(m.line[i]))
        d = np.hypot(np.diff(u), np.diff(v))
        for a, b, di in zip(el[:-1], el[1:], d):
            key = (float(a), float(b))
            per_step.setdefault(key, []).append(float(di))
            per_step_rot.setdefault(key, {}).setdefault(rot, []).append(float(di))
    keys = sorted(per_step, key=lambda k: -k[0])
    # the steps must chain from 90 degrees down without gaps
    for k0, k1 in zip(keys[:-1], keys[1:]):
        if k0[1] != k1[0]:
            raise DataError(m.file, f"marker steps do not chain: {k0[0]:g}->{k0[1]:g} then "
                            f"{k1[0]:g}->{k1[1]:g}; every line needs the same elevations")
    if keys[0][0] != 90.0:
        raise DataError(m.file, "marker steps must start at 90 degrees")
    widths = np.array([a - b for a, b in keys])
    means = np.array([np.mean(per_step[k]) for k in keys])
    per_deg = means / widths
    p_ave = float(np.mean(per_deg))
    step_deg = float(np.median(widths))
    mean_step = p_ave * step_deg
    steps = []
    max_dev = 0.0
    for k, w, mu in zip(keys, widths, means):
        rot_means = np.array([np.mean(x) for x in per_step_rot[k].values()])
        max_dev = max(max_dev, float(np.max(np.abs(rot_means - mu))))
        vals = np.array(per_step[k])
        steps.append({"from_deg": k[0], "to_deg": k[1], "pixel_distance_px": float(mu),
                      "std_px": float(vals.std(ddof=1)) if vals.size > 1 else math.nan,
                      "n": int(vals.size), "difference_px": float(mu - p_ave * w),
                      "difference_deg": float((mu - p_ave * w) / p_ave)})
    # cumulative: true zenith angle at each marker vs r / p_ave
    R = np.concatenate([[0.0], np.cumsum(means)])
    theta_true = np.concatenate([[0.0], 90.0 - np.array([k[1] for k in keys])])
    theta_raw = R / p_ave
    corr = [[float(a), float(b)] for a, b in zip(theta_raw, theta_true - theta_raw)]
    if center_px is not None:
        c = (float(center_px[0]), float(center_px[1]))
        spread = math.nan
    else:
        tu, tv = np.array(tops).T
        c = (float(tu.mean()), float(tv.mean()))
        spread = float(np.max(np.hypot(tu - c[0], tv - c[1])))
    x = np.arange(len(keys), dtype=float)
    slope, icpt = np.polyfit(x, means, 1) if len(keys) > 1 else (0.0, float(means[0]))
    lens = Equidistant(px_per_deg=p_ave, cx_px=c[0], cy_px=c[1],
                       theta_correction=tuple(map(tuple, corr)),
                       max_theta_deg=float(max(theta_true.max(), 1.0)))
    # residual of the paper's model at every marker (radius from the centre)
    r = np.hypot(m.u_px - c[0], m.v_px - c[1])
    raw = r / p_ave
    theta_model = raw + np.interp(raw, theta_raw, theta_true - theta_raw)
    resid = theta_model - (90.0 - m.elevation_deg)
    return PaperCalibration(p_ave, mean_step, step_deg, steps, corr, c, spread, max_dev,
                            (float(slope), float(icpt)), lens, resid)


# Kannala-Brandt fit ----------------------------------------------------------------------

def _kb_radius(th, k):
    t2 = th * th
    poly = 0.0
    for kk in reversed(k):
        poly = (poly + kk) * t2
    return th * (1.0 + poly)


@dataclass
class MarkerFit:
    """Kannala-Brandt fit to markers: the lens, per-rotation headings, residuals, sigmas."""

    lens: KannalaBrandt
    headings_deg: dict
    params: dict
    sigmas: dict
    residual_px: np.ndarray        # (N, 2) predicted - observed
    residual_deg: np.ndarray       # (N,) angle between observed and true ray
    rms_px: float
    max_px: float
    rms_deg: float
    chi2_reduced: float

    def to_dict(self) -> dict:
        return {**self.lens.to_dict(), "max_theta_deg": self.lens.max_theta_deg,
                "headings_deg": self.headings_deg, "sigmas": self.sigmas,
                "rms_px": self.rms_px, "max_px": self.max_px, "rms_deg": self.rms_deg,
                "chi2_reduced": self.chi2_reduced}


def fit_kannala_brandt_markers(m: Markers, *, n_k: int = 4, equal_focal: bool = True,
                               center_px: tuple[float, float] | None = None
                               ) -> MarkerFit:
    """Least-squares Kannala-Brandt lens from markers at known angles.

    Unknowns: focal length (``fx = fy`` unless ``equal_focal`` is False), centre,
    ``k1..k_{n_k}`` and one heading per camera rotation (the camera is assumed level on its
    tripod, turned about its axis). Residuals are pixel differences; sigmas come from the
    Jacobian scaled by the reduced chi-square.
    """
    if not 0 <= n_k <= 4:
        raise ValueError(f"n_k must be 0..4, got {n_k}")
    rots = list(dict.fromkeys(m.rotation))
    rot_idx = np.array([rots.index(r) for r in m.rotation])
    az = np.radians(np.where(np.isnan(m.azimuth_deg), 0.0, m.azimuth_deg))
    el = np.radians(m.elevation_deg)
    theta = np.pi / 2 - el
    if center_px is None:
        top = m.elevation_deg >= 90.0 - 1e-9
        if top.any():
            center_px = (float(m.u_px[top].mean()), float(m.v_px[top].mean()))
        else:
            center_px = (float(np.mean(m.u_px)), float(np.mean(m.v_px)))
    paper = None
    try:
        paper = paper_calibration(m, center_px)
        f0 = paper.p_ave_px_per_deg * 180.0 / math.pi
    except DataError:
        r = np.hypot(m.u_px - center_px[0], m.v_px - center_px[1])
        ok = theta > 0.05
        f0 = float(np.median(r[ok] / theta[ok])) if ok.any() else 300.0
    # initial heading of each rotation from the image direction of its markers
    h0 = []
    for j in range(len(rots)):
        sel = (rot_idx == j) & (theta > 0.05)
        du = m.u_px[sel] - center_px[0]
        dv = m.v_px[sel] - center_px[1]
        ang = az[sel] - np.arctan2(-du, -dv)
        h0.append(math.atan2(np.mean(np.sin(ang)), np.mean(np.cos(ang))) if sel.any() else 0.0)
    nf = 1 if equal_focal else 2
    x0 = np.concatenate([[f0] * nf, center_px, np.zeros(n_k), h0])
    n_obs = m.u_px.size
    if 2 * n_obs <= x0.size:
        raise DataError(m.file, f"{n_obs} markers cannot determine {x0.size} lens parameters")

    def split(x):
        fx = x[0]
        fy = x[1] if nf == 2 else x[0]
        cx, cy = x[nf], x[nf + 1]
        k = x[nf + 2:nf + 2 + n_k]
        h = x[nf + 2 + n_k:]
        return fx, fy, cx, cy, k, h

    def project(x):
        fx, fy, cx, cy, k, h = split(x)
        a = az - h[rot_idx]  # azimuth relative to the image top
        r = _kb_radius(theta, k)
        # u = cx - r sin(A - H), v = cy - r cos(A - H) (architecture convention)
        return cx - fx * r * np.sin(a), cy - fy * r * np.cos(a)

    def resid(x):
        pu, pv = project(x)
        return np.concatenate([pu - m.u_px, pv - m.v_px])

    xs = np.concatenate([[10.0] * nf, [1.0, 1.0], [0.01] * n_k, [0.01] * len(rots)])
    res = least_squares(resid, x0, x_scale=xs, method="lm" if 2 * n_obs > x0.size else "trf")
    x = res.x
    dof = max(2 * n_obs - x.size, 1)
    chi2 = float(np.sum(res.fun ** 2) / dof)
    try:
        cov = np.linalg.inv(res.jac.T @ res.jac) * chi2
        sd = np.sqrt(np.clip(np.diag(cov), 0, None))
    except np.linalg.LinAlgError:
        sd = np.full(x.size, np.nan)
    fx, fy, cx, cy, k, h = split(x)
    k4 = tuple(float(c) for c in np.concatenate([k, np.zeros(4 - n_k)]))
    max_theta = float(max(np.degrees(theta.max()), 1.0))
    lens = KannalaBrandt(fx=float(fx), fy=float(fy), cx_px=float(cx), cy_px=float(cy), k=k4,
                         max_theta_deg=max_theta)
    pu, pv = project(x)
    rp = np.stack([pu - m.u_px, pv - m.v_px], axis=-1)
    # angular residual: the observed pixel's ray against the marker's true ray
    from skyfix.camera import Camera
    from skyfix.frames import az_el_to_unit_enu

    rdeg = np.empty(n_obs)
    for j in range(len(rots)):
        sel = rot_idx == j
        cam = Camera(lens, heading_deg=float(np.degrees(h[j])))
        d_obs = cam.pixel_to_ray_enu(m.u_px[sel], m.v_px[sel])
        d_true = az_el_to_unit_enu(az[sel], el[sel])
        rdeg[sel] = np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", d_obs, d_true), -1, 1)))
    names = (["f_px"] if nf == 1 else ["fx_px", "fy_px"]) + ["cx_px", "cy_px"] + \
        [f"k{i + 1}" for i in range(n_k)]
    params = {n: float(val) for n, val in zip(names, x)}
    sigmas = {n: float(s) for n, s in zip(names, sd)}
    headings = {str(r): float(np.degrees(hh) % 360.0) for r, hh in zip(rots, h)}
    sigmas.update({f"heading_deg[{r}]": float(np.degrees(s))
                   for r, s in zip(rots, sd[len(names):])})
    e = np.hypot(rp[:, 0], rp[:, 1])
    return MarkerFit(lens, headings, params, sigmas, rp, rdeg, float(np.sqrt(np.mean(e ** 2))),
                     float(e.max()), float(np.sqrt(np.mean(rdeg ** 2))), chi2)


# Outputs ---------------------------------------------------------------------------------

def plot_figure11(cal: PaperCalibration, path: str | Path, title: str | None = None) -> Path:
    """The paper's Figure 11: pixel distance of each 10-degree step, its mean, its linear
    regression, and each step's difference from the mean as labels. PNG (matplotlib Agg)."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    from matplotlib.figure import Figure

    path = Path(path)
    fig = Figure(figsize=(8, 4.5), dpi=110)
    ax = fig.add_subplot(1, 1, 1)
    labels = [f"{s['from_deg']:g}\u2192{s['to_deg']:g}" for s in cal.steps]
    x = np.arange(len(labels))
    y = np.array([s["pixel_distance_px"] for s in cal.steps])
    err = np.array([s["std_px"] for s in cal.steps])
    ax.errorbar(x, y, yerr=np.nan_to_num(err), fmt="o-", color="C0", capsize=3,
                label="mean over camera rotations (std as bars)")
    ax.axhline(cal.mean_step_px, color="k", ls=":",
               label=f"mean {cal.mean_step_px:.2f} px (p_ave {cal.p_ave_px_per_deg:.3f} px/deg)")
    slope, icpt = cal.regression
    ax.plot(x, icpt + slope * x, "--", color="C1", lw=1, label="linear regression")
    for xi, yi, s in zip(x, y, cal.steps):
        ax.annotate(f"{s['difference_px']:+.2f}", (xi, yi), textcoords="offset points",
                    xytext=(0, 8), ha="center", fontsize=8)
    ax.set_xticks(x)
    ax.set_xticklabels(labels, rotation=45, ha="right")
    ax.set_xlabel("inclination angle step (deg)")
    ax.set_ylabel("pixel distance (px)")
    ax.set_title(title or "Lens calibration (paper Fig. 11 method)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="best")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    return path


def calibration_json(cal: PaperCalibration, fit: MarkerFit | None, m: Markers) -> dict:
    """The calibration record (``OUT/calibration.json``) for the report stage."""
    d = {
        "method": "markers (paper section 4)",
        "p_ave_px_per_deg": cal.p_ave_px_per_deg,
        "mean_step_px": cal.mean_step_px,
        "step_deg": cal.step_deg,
        "steps": cal.steps,
        "theta_correction": cal.theta_correction,
        "center_px": list(cal.center_px),
        "center_spread_px": cal.center_spread_px,
        "max_rotation_deviation_px": cal.max_rotation_deviation_px,
        "regression_px_per_step": {"slope": cal.regression[0], "intercept": cal.regression[1]},
        "equidistant": {**cal.lens.to_dict(), "rms_residual_deg": cal.rms_residual_deg},
        "n_markers": int(m.u_px.size),
        "rotations": sorted(map(str, dict.fromkeys(m.rotation))),
    }
    if fit is not None:
        d["kannala_brandt"] = fit.to_dict()
        d["residuals"] = [
            {"line": int(ln), "rotation": str(r), "elevation_deg": float(e),
             "du_px": float(a), "dv_px": float(b), "error_deg": float(g)}
            for ln, r, e, (a, b), g in zip(m.line, m.rotation, m.elevation_deg,
                                          fit.residual_px, fit.residual_deg)]
    return d


def markers_from_image(gray: np.ndarray, elevations_deg, rotation: str, *,
                       center_px: tuple[float, float] | None = None,
                       k_sigma: float = 6.0) -> Markers:
    """Marker pixels from one image of the paper's set-up (one line of bright markers).

    Point sources are found (:func:`skyfix.calibrate.orientation.detect_point_sources`),
    the ``len(elevations_deg)`` brightest kept and ordered outward from the lens axis: the
    axis marker is the one nearest ``center_px`` (default: the image centre); elevations are
    assigned in decreasing order. Raises DataError when fewer markers are found.
    """
    from skyfix.calibrate.orientation import detect_point_sources

    el = np.sort(np.asarray(elevations_deg, float))[::-1]
    u, v, _ = detect_point_sources(gray, k_sigma=k_sigma, max_sources=len(el))
    if u.size < el.size:
        raise DataError(None, f"rotation {rotation!r}: found {u.size} markers in the image, "
                        f"expected {el.size}")
    H, W = np.asarray(gray).shape
    c = center_px if center_px is not None else ((W - 1) / 2.0, (H - 1) / 2.0)
    i0 = int(np.argmin(np.hypot(u - c[0], v - c[1])))
    order = np.argsort(np.hypot(u - u[i0], v - v[i0]), kind="stable")
    return Markers(u[order], v[order], el, np.full(el.size, np.nan),
                   np.full(el.size, str(rotation)))


def concat_markers(parts) -> Markers:
    """One :class:`Markers` from several (e.g. one per camera rotation)."""
    parts = list(parts)
    return Markers(*(np.concatenate([getattr(p, f) for p in parts])
                     for f in ("u_px", "v_px", "elevation_deg", "azimuth_deg", "rotation")))
