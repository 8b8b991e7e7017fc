"""The fish-eye image circle: Hough transform (the paper), edge-fit fallback, trust check.

:func:`find_lens_circle` averages a few grey frames (moving objects and noise average out;
the rim does not move, the scene does), then

1. measures the rim, the edge of the image against the black lens surround (never the
   sky/ground edge, which moves with the camera's tilt): along 360 rays from the centroid of
   the non-surround region, on each ray that ends in the surround, the sub-pixel crossing of
   the level half-way between the surround and the image just inside the outermost
   non-surround sample;
2. runs ``cv2.HoughCircles`` for a circle that fits in the frame; the candidate is
   trusted when the rim points lie on it (RMS residual <= ``max_residual_px``);
3. otherwise fits a circle to the rim points (RANSAC, then least squares with outlier
   rejection): works when the circle is cut by the frame, e.g. a 220-degree lens on a square
   sensor whose rim shows only in the four corners;
4. raises :class:`skyfix.errors.DataError` when neither is trustworthy (no dark surround, too
   few rim points, large residual, rim seen on too short an arc).
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np

from skyfix.errors import DataError

__all__ = ["LensCircle", "find_lens_circle", "rim_points", "fit_circle",
           "read_lens_circle_json", "write_lens_circle_json", "lens_circle_mask"]


@dataclass(frozen=True)
class LensCircle:
    """Image circle of a fish-eye lens: centre (px), radius (px), RMS rim residual (px)."""

    cx_px: float
    cy_px: float
    radius_px: float
    residual_px: float
    method: str  # "hough" | "edge-fit"
    n_points: int = 0

    def to_dict(self) -> dict:
        return asdict(self)


def _mean_frame(frames_gray: list[np.ndarray]) -> np.ndarray:
    if not frames_gray:
        raise DataError(None, "no frames to find the lens circle in")
    shape = frames_gray[0].shape
    acc = np.zeros(shape, np.float32)
    for f in frames_gray:
        if f.shape != shape or f.ndim != 2:
            raise DataError(None, "lens circle frames must be grey (H, W) of one size, "
                            f"got {f.shape}")
        cv2.accumulate(f, acc)
    return acc / len(frames_gray)


def _surround_level(img: np.ndarray) -> tuple[float, float]:
    """Grey level of the black lens surround (the darkest 1% of the frame) and a step above it
    that counts as "not surround" (noise level, at least 3 grey levels)."""
    dark = float(np.percentile(img, 1.0))
    low = img[img <= dark + 3.0]
    sd = float(np.std(low)) if low.size > 10 else 0.0
    return dark, dark + max(3.0, 5.0 * sd)


def rim_points(img: np.ndarray, n_rays: int = 360) -> tuple[np.ndarray, float, float, int]:
    """Sub-pixel points (N, 2) [u, v] of the lens rim: the edge of the image against the black
    surround; also the (surround, image) levels and the number of rays that end in the surround.

    Rays start at the centroid of the non-surround region. On each ray that ends (at the frame
    edge) in the surround, the outermost sample above the surround is found, and the rim is the
    sub-pixel crossing of the level half-way between the surround and the image just inside
    (that ray's own levels: vignetting and the ground ring are darker than the sky). Only this
    last image-to-surround step counts, so the sky/ground (horizon) edge, which moves with the
    camera's tilt, is never taken for the rim. Rays that reach the frame edge still inside the
    image (a circle cut by the frame) give no point.
    """
    img = np.asarray(img, np.float32)
    H, W = img.shape
    dark, t_lo = _surround_level(img)
    body = img > t_lo
    if body.sum() < 100 or (~body).sum() < 100:
        return np.empty((0, 2)), dark, dark, 0
    bright_level = float(np.median(img[body]))
    m = cv2.moments(body.astype(np.uint8), binaryImage=True)
    cu, cv_ = m["m10"] / m["m00"], m["m01"] / m["m00"]
    step = 0.5
    ang = np.linspace(0, 2 * np.pi, n_rays, endpoint=False)
    r = np.arange(0, math.hypot(W, H), step, dtype=np.float32)
    uu = (cu + np.cos(ang)[:, None] * r[None, :]).astype(np.float32)
    vv = (cv_ + np.sin(ang)[:, None] * r[None, :]).astype(np.float32)
    inside = (uu >= 0) & (uu <= W - 1) & (vv >= 0) & (vv <= H - 1)
    prof = cv2.remap(img, uu, vv, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    # where the image ends is decided on the profile smoothed over 3 px (a running median):
    # a dark camera's surround carries codec noise a few grey levels high, whose single
    # bright samples would otherwise be taken for the outermost image sample
    from scipy.ndimage import median_filter

    prof_s = median_filter(prof, size=(1, int(round(3.0 / step)) | 1), mode="nearest")
    w_in = (int(round(2.0 / step)), int(round(6.0 / step)))   # image level: 2-6 px inside
    n_tail = int(round(1.0 / step))                            # >= 1 px of surround beyond
    pts = []
    n_dark_rays = 0
    for i in range(n_rays):
        ok = inside[i]
        if not ok.any():
            continue
        last = int(np.flatnonzero(ok)[-1])
        p = prof[i, :last + 1]
        ps = prof_s[i, :last + 1]
        if ps[-1] > t_lo:         # ray ends in the image: circle cut by the frame here
            continue
        n_dark_rays += 1
        above = np.flatnonzero(ps > t_lo)
        if above.size == 0:
            continue
        j0 = int(above[-1])       # outermost sample brighter than the surround
        if j0 - w_in[1] < 0 or last - j0 < n_tail:
            continue
        img_level = float(np.median(p[j0 - w_in[1]:j0 - w_in[0] + 1]))
        tail = p[j0 + 1 + w_in[0]:j0 + 1 + w_in[1]]
        dark_level = float(np.median(tail)) if tail.size >= 3 else dark
        if img_level - dark_level < 1.5 * (t_lo - dark):
            continue              # too faint a step to place half-way
        level = 0.5 * (img_level + dark_level)
        seg = p[j0 - w_in[1]:]
        cross = np.flatnonzero((seg[:-1] > level) & (seg[1:] <= level))
        if cross.size == 0:
            continue
        j = j0 - w_in[1] + int(cross[-1])
        f = (p[j] - level) / max(p[j] - p[j + 1], 1e-6)
        rr = r[j] + f * step
        pts.append((cu + math.cos(ang[i]) * rr, cv_ + math.sin(ang[i]) * rr))
    return np.asarray(pts, float).reshape(-1, 2), dark, bright_level, n_dark_rays


def _ransac_circle(pts: np.ndarray, tol_px: float = 2.0, n_iter: int = 300, seed: int = 0):
    """Inlier mask of the circle through 3 points that most points lie on (within ``tol_px``)."""
    n = len(pts)
    if n < 6:
        return np.ones(n, bool)
    rng = np.random.default_rng(seed)
    idx = np.array([rng.choice(n, 3, replace=False) for _ in range(n_iter)])
    a, b, c = pts[idx[:, 0]], pts[idx[:, 1]], pts[idx[:, 2]]
    # circumcentre of each triple (vectorized)
    d = 2 * (a[:, 0] * (b[:, 1] - c[:, 1]) + b[:, 0] * (c[:, 1] - a[:, 1])
             + c[:, 0] * (a[:, 1] - b[:, 1]))
    good = np.abs(d) > 1e-9
    if not good.any():
        return np.ones(n, bool)
    a, b, c, d = a[good], b[good], c[good], d[good]
    sa, sb, sc = (a ** 2).sum(1), (b ** 2).sum(1), (c ** 2).sum(1)
    ux = (sa * (b[:, 1] - c[:, 1]) + sb * (c[:, 1] - a[:, 1]) + sc * (a[:, 1] - b[:, 1])) / d
    uy = (sa * (c[:, 0] - b[:, 0]) + sb * (a[:, 0] - c[:, 0]) + sc * (b[:, 0] - a[:, 0])) / d
    rad = np.hypot(a[:, 0] - ux, a[:, 1] - uy)
    res = np.abs(np.hypot(pts[None, :, 0] - ux[:, None], pts[None, :, 1] - uy[:, None])
                 - rad[:, None])
    score = (res <= tol_px).sum(1)
    best = int(np.argmax(score))
    return res[best] <= tol_px


def fit_circle(pts: np.ndarray, n_iter: int = 5, k: float = 3.0, ransac: bool = True):
    """Least-squares circle (Kasa, then geometric refinement) with MAD outlier rejection,
    started from a RANSAC inlier set (robust to a large share of outliers).

    Returns (cx, cy, r, rms_residual_px, inlier mask).
    """
    from scipy.optimize import least_squares

    pts = np.asarray(pts, float)
    keep = _ransac_circle(pts) if ransac else np.ones(len(pts), bool)
    if keep.sum() < 3:
        keep = np.ones(len(pts), bool)
    cx = cy = r = float("nan")
    for _ in range(n_iter):
        p = pts[keep]
        if len(p) < 3:
            break
        A = np.c_[2 * p, np.ones(len(p))]
        b = (p ** 2).sum(1)
        sol, *_ = np.linalg.lstsq(A, b, rcond=None)
        cx, cy = sol[0], sol[1]
        r = math.sqrt(max(sol[2] + cx * cx + cy * cy, 0.0))
        res = least_squares(lambda q: np.hypot(p[:, 0] - q[0], p[:, 1] - q[1]) - q[2],
                            [cx, cy, r])
        cx, cy, r = map(float, res.x)
        d = np.hypot(pts[:, 0] - cx, pts[:, 1] - cy) - r
        mad = 1.4826 * np.median(np.abs(d[keep]))
        new = np.abs(d) <= max(k * mad, 0.5)
        if np.array_equal(new, keep):
            break
        keep = new
    d = np.hypot(pts[:, 0] - cx, pts[:, 1] - cy) - r
    rms = float(np.sqrt(np.mean(d[keep] ** 2))) if keep.any() else float("inf")
    return cx, cy, r, rms, keep


def _max_angle_gap_deg(pts: np.ndarray, cx: float, cy: float) -> float:
    if len(pts) < 2:
        return 360.0
    a = np.sort(np.degrees(np.arctan2(pts[:, 1] - cy, pts[:, 0] - cx)))
    return float(np.max(np.diff(np.r_[a, a[0] + 360.0])))


def _hough(img: np.ndarray):
    H, W = img.shape
    u8 = cv2.GaussianBlur(np.clip(img, 0, 255).astype(np.uint8), (5, 5), 1.5)
    rmax = int(0.5 * min(H, W) * 1.02)
    circles = cv2.HoughCircles(u8, cv2.HOUGH_GRADIENT, dp=1, minDist=min(H, W),
                               param1=60, param2=30, minRadius=int(0.25 * min(H, W)),
                               maxRadius=rmax)
    if circles is None:
        return None
    return tuple(map(float, circles[0, 0]))


def find_lens_circle(frames_gray: list[np.ndarray], *, max_residual_px: float = 1.5,
                     min_rim_fraction: float = 0.4, min_rim_contrast: float = 20.0,
                     max_gap_deg: float = 150.0, method: str = "auto",
                     source: str | Path | None = None) -> LensCircle:
    """Find the fish-eye image circle in grey frames (a few, e.g. the first 30).

    Parameters
    ----------
    frames_gray : list of (H, W) uint8 grey frames of one video
    max_residual_px : RMS distance of the rim points from the circle to trust it
    min_rim_fraction : fraction of the rays that end in the dark surround (all 360 when the
        circle fits in the frame) that must find a rim crossing (and at least 10% of all)
    min_rim_contrast : grey levels between the image (median) and the dark surround
    max_gap_deg : largest angle around the centre without rim points for an edge fit (a cut
        circle is fitted to the arcs that remain; one short arc does not fix a circle)
    method : "auto" (Hough, else edge fit), "hough" or "edge-fit"
    source : file named in errors

    Raises
    ------
    DataError : when neither method gives a trustworthy circle.
    """
    img = _mean_frame(frames_gray)
    n_rays = 360
    pts, dark, bright, n_dark = rim_points(img, n_rays)
    if bright - dark < min_rim_contrast:
        raise DataError(source, f"no lens circle: image and dark surround differ by "
                        f"{bright - dark:.1f} grey levels (need >= {min_rim_contrast}); "
                        "set center_px in camera.toml")
    # a circle cut by the frame shows its rim only on the rays that end in the surround
    need = max(min_rim_fraction * n_dark, 0.1 * n_rays)
    if len(pts) < need:
        raise DataError(source, f"no lens circle: a dark rim was found on only {len(pts)} of "
                        f"{n_rays} rays ({n_dark} end in a dark surround; need {math.ceil(need)}); "
                        "set center_px in camera.toml")
    reasons = []
    if method in ("auto", "hough"):
        hc = _hough(img)
        if hc is not None:
            # refine the Hough circle with the rim points near it (sub-pixel), keep its label
            d = np.abs(np.hypot(pts[:, 0] - hc[0], pts[:, 1] - hc[1]) - hc[2])
            near = pts[d < 3.0]
            if len(near) >= need:
                cx, cy, r, rms, keep = fit_circle(near)
                if rms <= max_residual_px and math.hypot(cx - hc[0], cy - hc[1]) < 3.0:
                    return LensCircle(cx, cy, r, rms, "hough", int(keep.sum()))
                reasons.append(f"Hough circle residual {rms:.2f} px")
            else:
                reasons.append(f"Hough circle matches only {len(near)} rim points")
        else:
            reasons.append("Hough found no circle inside the frame")
    if method in ("auto", "edge-fit"):
        cx, cy, r, rms, keep = fit_circle(pts)
        gap = _max_angle_gap_deg(pts[keep], cx, cy)
        if keep.sum() >= need and rms <= max_residual_px and gap <= max_gap_deg:
            return LensCircle(cx, cy, r, rms, "edge-fit", int(keep.sum()))
        reasons.append(f"edge fit residual {rms:.2f} px on {int(keep.sum())} points, "
                       f"largest gap in the rim {gap:.0f} deg (need <= {max_gap_deg:g})")
    raise DataError(source, "no trustworthy lens circle (" + "; ".join(reasons)
                    + f"; need residual <= {max_residual_px} px); set center_px in camera.toml")


def lens_circle_mask(shape: tuple[int, int], circle: LensCircle, margin_px: float) -> np.ndarray:
    """uint8 mask, 255 inside the circle shrunk by ``margin_px``."""
    H, W = shape
    v, u = np.ogrid[0:H, 0:W]
    r = circle.radius_px - margin_px
    inside = (u - circle.cx_px) ** 2 + (v - circle.cy_px) ** 2 <= r * r
    return np.where(inside, 255, 0).astype(np.uint8)


def write_lens_circle_json(path: str | Path, circle: LensCircle, **extra) -> Path:
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps({**circle.to_dict(), **extra}, indent=2) + "\n")
    tmp.replace(path)
    return path


def read_lens_circle_json(path: str | Path) -> LensCircle:
    path = Path(path)
    try:
        d = json.loads(path.read_text())
        return LensCircle(float(d["cx_px"]), float(d["cy_px"]), float(d["radius_px"]),
                          float(d["residual_px"]), str(d["method"]), int(d.get("n_points", 0)))
    except (ValueError, KeyError, TypeError) as exc:
        raise DataError(path, f"not a lens_circle.json ({exc})") from None
