"""The paper's boundary band and hue-histogram screening (section 3.2-3.3), as options.

Boundary band: the CNN is run only on moving objects inside a band of +-``half_width_deg``
around an elevation circle (``elevation_deg``) or around a line on the sky (a great-circle
arc between two (azimuth, elevation) points: a straight line on the ground through the camera,
like the paper's red lines across the runway path).

Hue screening: hue histograms (``cv2.calcHist`` on the H channel of HSV) of every detection's
crop; starting from the detections the CNN judged aircraft inside the band, a detection within
``window_s`` (2 s) of an aircraft detection whose histogram correlates with it at
``threshold`` (0.85, ``cv2.compareHist`` HISTCMP_CORREL) or more becomes aircraft too, and its
histogram joins the references ("updating the original histogram information"). This runs
forward and backward in time.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from skyfix.errors import ConfigError
from skyfix.identify.classify import decode_crop

__all__ = ["BoundaryBand", "hue_histogram", "hue_histograms", "hist_correlation",
           "hue_screen"]


@dataclass(frozen=True)
class BoundaryBand:
    """A band on the sky: an elevation circle or a great-circle arc, +-``half_width_deg``.

    Give either ``elevation_deg`` or ``line_deg = ((az1, el1), (az2, el2))`` (degrees).
    """

    elevation_deg: float | None = None
    line_deg: tuple[tuple[float, float], tuple[float, float]] | None = None
    half_width_deg: float = 2.0

    def __post_init__(self) -> None:
        if (self.elevation_deg is None) == (self.line_deg is None):
            raise ConfigError(None, "band", "either elevation_deg or line = [[az, el], [az, el]]")
        if not (0 < self.half_width_deg < 90):
            raise ConfigError(None, "band.half_width_deg", "a number in (0, 90)",
                              self.half_width_deg)
        if self.line_deg is not None:
            a, b = self._ends()
            if np.linalg.norm(np.cross(a, b)) < 1e-6:
                raise ConfigError(None, "band.line", "two distinct, non-opposite directions",
                                  self.line_deg)

    @classmethod
    def from_dict(cls, d: dict, file=None, where: str = "band") -> "BoundaryBand":
        known = {"elevation_deg", "line", "half_width_deg"}
        for k in d:
            if k not in known:
                raise ConfigError(file, f"{where}.{k}", f"one of {sorted(known)}", k)
        hw = d.get("half_width_deg", 2.0)
        if isinstance(hw, bool) or not isinstance(hw, (int, float)) or not 0 < hw < 90:
            raise ConfigError(file, f"{where}.half_width_deg", "a number in (0, 90)", hw)
        if "elevation_deg" in d and "line" in d:
            raise ConfigError(file, where, "either elevation_deg or line, not both")
        if "elevation_deg" in d:
            e = d["elevation_deg"]
            if isinstance(e, bool) or not isinstance(e, (int, float)) or not -90 < e < 90:
                raise ConfigError(file, f"{where}.elevation_deg", "a number in (-90, 90)", e)
            return cls(elevation_deg=float(e), half_width_deg=float(hw))
        if "line" in d:
            ln = d["line"]
            ok = (isinstance(ln, list) and len(ln) == 2 and all(
                isinstance(p, list) and len(p) == 2 and all(
                    isinstance(v, (int, float)) and not isinstance(v, bool) for v in p) for p in ln))
            if not ok:
                raise ConfigError(file, f"{where}.line",
                                  "[[azimuth_deg, elevation_deg], [azimuth_deg, elevation_deg]]", ln)
            try:
                return cls(line_deg=(tuple(map(float, ln[0])), tuple(map(float, ln[1]))),
                           half_width_deg=float(hw))
            except ConfigError as exc:
                raise ConfigError(file, f"{where}.line", exc.expected, ln) from None
        raise ConfigError(file, where, "elevation_deg or line = [[az, el], [az, el]]")

    def _ends(self) -> tuple[np.ndarray, np.ndarray]:
        out = []
        for az, el in self.line_deg:
            a, e = math.radians(az), math.radians(el)
            out.append(np.array([math.cos(e) * math.sin(a), math.cos(e) * math.cos(a), math.sin(e)]))
        return out[0], out[1]

    def signed_offset_rad(self, rays: np.ndarray) -> np.ndarray:
        """Signed angular offset (N,) of unit ENU rays from the band's centre line, radians."""
        r = np.asarray(rays, float).reshape(-1, 3)
        if self.elevation_deg is not None:
            return np.arcsin(np.clip(r[:, 2], -1, 1)) - math.radians(self.elevation_deg)
        a, b = self._ends()
        n = np.cross(a, b)
        n /= np.linalg.norm(n)
        return np.arcsin(np.clip(r @ n, -1, 1))

    def _on_arc(self, rays: np.ndarray) -> np.ndarray:
        if self.elevation_deg is not None:
            return np.ones(len(rays), bool)
        a, b = self._ends()
        n = np.cross(a, b)
        n /= np.linalg.norm(n)
        q = rays - np.outer(rays @ n, n)
        return (np.cross(a, q) @ n >= 0) & (np.cross(q, b) @ n >= 0)

    def contains(self, rays: np.ndarray) -> np.ndarray:
        """True (N,) for rays inside the band (and, for a line, along its arc)."""
        r = np.asarray(rays, float).reshape(-1, 3)
        return (np.abs(self.signed_offset_rad(r)) <= math.radians(self.half_width_deg)) \
            & self._on_arc(r)

    def crossed_by(self, rays: np.ndarray) -> bool:
        """True when a time-ordered sequence of rays enters the band or jumps across it."""
        r = np.asarray(rays, float).reshape(-1, 3)
        if len(r) == 0:
            return False
        if self.contains(r).any():
            return True
        s = np.sign(self.signed_offset_rad(r))
        arc = self._on_arc(r)
        return bool(np.any((s[1:] * s[:-1] < 0) & arc[1:] & arc[:-1]))


def hue_histogram(crop, bins: int = 32) -> np.ndarray | None:
    """Hue histogram (bins,) float32 of a BGR crop or PNG bytes; None if the crop is empty."""
    img = decode_crop(crop)
    if img is None:
        return None
    hsv = cv2.cvtColor(img, cv2.COLOR_BGR2HSV)
    return cv2.calcHist([hsv], [0], None, [bins], [0, 180]).ravel()


def hue_histograms(crops, bins: int = 32) -> np.ndarray:
    """Hue histograms (N, bins) float32; rows of NaN for empty crops."""
    crops = list(crops)
    out = np.full((len(crops), bins), np.nan, np.float32)
    for i, c in enumerate(crops):
        h = hue_histogram(c, bins)
        if h is not None:
            out[i] = h
    return out


def hist_correlation(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """cv2.compareHist(HISTCMP_CORREL) between rows of a (n, k) and b (m, k): (n, m).

    Pearson correlation of the bin counts; 1 when both are constant and equal, 0 when one
    is constant (as OpenCV does: it returns 1 for zero variance in both).
    """
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    da = a - a.mean(axis=1, keepdims=True)
    db = b - b.mean(axis=1, keepdims=True)
    num = da @ db.T
    den = np.sqrt(np.outer((da * da).sum(1), (db * db).sum(1)))
    with np.errstate(invalid="ignore", divide="ignore"):
        c = np.where(den > np.finfo(float).eps, num / np.where(den > 0, den, 1), 1.0)
    c = np.where(np.isfinite(c), c, 0.0)
    return c


def _pass(order: np.ndarray, t: np.ndarray, hist: np.ndarray, label: np.ndarray,
          threshold: float, window_s: float) -> None:
    ref_t: list[float] = []
    ref_h: list[np.ndarray] = []
    valid = np.all(np.isfinite(hist), axis=1)
    i = 0
    n = len(order)
    while i < n:
        j = i
        while j < n and t[order[j]] == t[order[i]]:
            j += 1
        rows = order[i:j]
        tt = t[rows[0]]
        keep = [k for k, tr in enumerate(ref_t) if abs(tt - tr) <= window_s]
        ref_t = [ref_t[k] for k in keep]
        ref_h = [ref_h[k] for k in keep]
        new = []
        cand = [r for r in rows if not label[r] and valid[r]]
        if cand and ref_h:
            c = hist_correlation(hist[cand], np.stack(ref_h))
            for r, ok in zip(cand, (c >= threshold).any(axis=1)):
                if ok:
                    label[r] = True
        for r in rows:
            if label[r] and valid[r]:
                new.append(r)
        ref_t += [tt] * len(new)
        ref_h += [hist[r] for r in new]
        i = j


def hue_screen(t_unix_s: np.ndarray, hists: np.ndarray, seed: np.ndarray, *,
               threshold: float = 0.85, window_s: float = 2.0) -> np.ndarray:
    """The paper's screening: aircraft labels (N,) spread from ``seed`` by hue correlation.

    Parameters
    ----------
    t_unix_s : (N,) detection times
    hists : (N, bins) hue histograms (NaN rows: no crop, never labelled by correlation)
    seed : (N,) bool, detections the CNN judged aircraft inside the boundary band
    threshold : correlation at or above which a detection is aircraft (paper: 0.85)
    window_s : a reference histogram counts within this time (paper: 2 s)
    """
    t = np.asarray(t_unix_s, float)
    label = np.asarray(seed, bool).copy()
    order = np.argsort(t, kind="stable")
    _pass(order, t, hists, label, threshold, window_s)
    _pass(order[::-1], t, hists, label, threshold, window_s)
    return label
