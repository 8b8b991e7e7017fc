"""The fish-eye image circle: Hough transform (the paper), edge-fit fallback, trust check.

:func:`find_lens_circle` averages a few grey frames (moving objects and noise average out),
then

1. measures the rim: along 360 rays from the bright disk's centroid, the outermost sub-pixel
   crossing of the level half-way between the dark rim and the sky (Otsu's threshold);
2. runs ``cv2.HoughCircles`` for a circle that fits in the frame; the candidate is
   trusted when the rim points lie on it (RMS residual <= ``max_residual_px``);
3. otherwise fits a circle to the rim points by least squares with outlier rejection (works
   when the circle is cut by the frame edges, where the Hough search does not look);
4. raises :class:`skyfix.errors.DataError` when neither is trustworthy (no dark rim, too few
   rim points, large residual).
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


def rim_points(img: np.ndarray, n_rays: int = 360) -> tuple[np.ndarray, float, float]:
    """Sub-pixel rim points (N, 2) [u, v] of the bright disk, and the (dark, bright) levels.

    Rays start at the centroid of the bright region; on each, the outermost crossing of the
    mid level from bright to dark is kept. Rays that reach the frame edge while still bright
    (a circle cut by the frame) give no point.
    """
    img = np.asarray(img, np.float32)
    H, W = img.shape
    u8 = np.clip(img, 0, 255).astype(np.uint8)
    otsu, _ = cv2.threshold(u8, 0, 255, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
    bright = img > otsu
    if bright.sum() < 100 or (~bright).sum() < 100:
        return np.empty((0, 2)), 0.0, 0.0
    dark_level = float(np.median(img[~bright]))
    bright_level = float(np.median(img[bright]))
    level = 0.5 * (dark_level + bright_level)
    m = cv2.moments(bright.astype(np.uint8), binaryImage=True)
    cu, cv_ = m["m10"] / m["m00"], m["m01"] / m["m00"]
    ang = np.linspace(0, 2 * np.pi, n_rays, endpoint=False)
    r = np.arange(0, math.hypot(W, H), 0.5, dtype=np.float32)
    uu = (cu + np.cos(ang)[:, None] * r[None, :]).astype(np.float32)
    vv = (cv_ + np.sin(ang)[:, None] * r[None, :]).astype(np.float32)
    inside = (uu >= 0) & (uu <= W - 1) & (vv >= 0) & (vv <= H - 1)
    prof = cv2.remap(img, uu, vv, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                     borderValue=-1.0)
    pts = []
    for i in range(n_rays):
        ok = inside[i]
        last = int(np.flatnonzero(ok)[-1]) if ok.any() else -1
        if last < 2:
            continue
        p = prof[i, :last + 1]
        above = p > level
        # outermost bright->dark crossing; the ray must end dark (else the circle is cut)
        if above[-1]:
            continue
        idx = np.flatnonzero(above[:-1] & ~above[1:])
        if idx.size == 0:
            continue
        j = int(idx[-1])
        # refine on the ray's own levels (a sky gradient shifts a global mid level)
        lo_i, hi_i = max(0, j - 4), min(len(p) - 1, j + 5)
        loc = 0.5 * (p[lo_i] + p[hi_i])
        win = p[lo_i:hi_i + 1] > loc
        cross = np.flatnonzero(win[:-1] & ~win[1:])
        if cross.size:
            j = lo_i + int(cross[-1])
            level_j = loc
        else:
            level_j = level
        f = (p[j] - level_j) / max(p[j] - p[j + 1], 1e-6)
        rr = r[j] + f * (r[j + 1] - r[j])
        pts.append((cu + math.cos(ang[i]) * rr, cv_ + math.sin(ang[i]) * rr))
    return np.asarray(pts, float).reshape(-1, 2), dark_level, bright_level


def fit_circle(pts: np.ndarray, n_iter: int = 5, k: float = 3.0):
    """Least-squares circle (Kasa, then geometric refinement) with MAD outlier rejection.

    Returns (cx, cy, r, rms_residual_px, inlier mask).
    """
    from scipy.optimize import least_squares

    pts = np.asarray(pts, float)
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
                     method: str = "auto", source: str | Path | None = None) -> LensCircle:
    """Find the fish-eye image circle in grey frames (a few, e.g. the first 30).

    Parameters
    ----------
    frames_gray : list of (H, W) uint8 grey frames of one video
    max_residual_px : RMS distance of the rim points from the circle to trust it
    min_rim_fraction : fraction of the 360 rays that must find a rim crossing
    min_rim_contrast : grey levels between the sky and the rim
    method : "auto" (Hough, else edge fit), "hough" or "edge-fit"
    source : file named in errors

    Raises
    ------
    DataError : when neither method gives a trustworthy circle.
    """
    img = _mean_frame(frames_gray)
    pts, dark, bright = rim_points(img)
    if bright - dark < min_rim_contrast:
        raise DataError(source, f"no lens circle: sky and rim differ by {bright - dark:.1f} grey "
                        f"levels (need >= {min_rim_contrast}); set center_px in camera.toml")
    if len(pts) < min_rim_fraction * 360:
        raise DataError(source, f"no lens circle: a dark rim was found on only {len(pts)} of 360 "
                        f"rays (need {int(min_rim_fraction * 360)}); set center_px in camera.toml")
    reasons = []
    if method in ("auto", "hough"):
        hc = _hough(img)
        if hc is not None:
            # refine the Hough circle with the rim points near it (sub-pixel), keep its label
            d = np.abs(np.hypot(pts[:, 0] - hc[0], pts[:, 1] - hc[1]) - hc[2])
            near = pts[d < 3.0]
            if len(near) >= min_rim_fraction * 360:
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
        if keep.sum() >= min_rim_fraction * 360 and rms <= max_residual_px:
            return LensCircle(cx, cy, r, rms, "edge-fit", int(keep.sum()))
        reasons.append(f"edge fit residual {rms:.2f} px on {int(keep.sum())} points")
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
