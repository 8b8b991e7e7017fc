"""The per-frame moving-object detector (the paper's section 3.1 chain, made robust).

Per frame, on the grey luma plane:

1. difference against a reference: the previous frame ("diff", the paper), the frame N back
   ("lag") or a running-average background ("background") (:class:`ReferenceModel`);
2. mask (lens circle, elevation, site polygons) and binarize at
   ``max(min_threshold, k_sigma * sigma)``, ``sigma`` the robust MAD noise of the difference;
3. join the above-threshold pixels into blobs (the paper's dilation + contours), on a grid
   of ``join_px`` cells so that only the sparse set of changed pixels is ever touched;
4. per blob, at full resolution in the *current* frame: fit the local sky (a plane on the
   border of the blob's box), keep pixels that differ from it by more than
   ``object_k_sigma`` local sigmas, and take their contrast-weighted barycentre. This
   removes the ghost of the previous position that biases a difference-image centroid by half
   the motion per frame, and rejects blobs with no object in the current frame (ghosts).

All image-sized work is OpenCV; Python runs once per blob.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import cv2
import numpy as np

from skyfix.detect.config import DetectConfig

__all__ = ["ReferenceModel", "PreviousFrame", "LagFrame", "RunningAverage", "make_reference",
           "FrameDetector", "Blob", "robust_sigma_u8"]


class ReferenceModel:
    """What the current frame is differenced against. ``reference()`` is None while warming up."""

    def reference(self) -> np.ndarray | None:  # pragma: no cover - interface
        raise NotImplementedError

    def update(self, gray: np.ndarray) -> None:  # pragma: no cover - interface
        raise NotImplementedError


class PreviousFrame(ReferenceModel):
    """The paper's frame difference: the previous frame."""

    def __init__(self) -> None:
        self._prev: np.ndarray | None = None

    def reference(self):
        return self._prev

    def update(self, gray):
        if self._prev is None or self._prev.shape != gray.shape:
            self._prev = np.empty_like(gray)
        np.copyto(self._prev, gray)


class LagFrame(ReferenceModel):
    """The frame ``lag`` frames back (ring buffer of copies)."""

    def __init__(self, lag: int) -> None:
        self._buf: deque[np.ndarray] = deque(maxlen=lag)
        self._lag = lag

    def reference(self):
        return self._buf[0] if len(self._buf) == self._lag else None

    def update(self, gray):
        if len(self._buf) == self._lag:
            old = self._buf.popleft()  # reuse the oldest buffer
            np.copyto(old, gray)
            self._buf.append(old)
        else:
            self._buf.append(gray.copy())


class RunningAverage(ReferenceModel):
    """Running-average background ``bg = (1 - alpha) bg + alpha frame`` (float32)."""

    def __init__(self, alpha: float) -> None:
        self._alpha = alpha
        self._bg: np.ndarray | None = None
        self._bg_u8: np.ndarray | None = None

    def reference(self):
        return self._bg_u8

    def update(self, gray):
        if self._bg is None:
            self._bg = gray.astype(np.float32)
            self._bg_u8 = gray.copy()
            return
        cv2.accumulateWeighted(gray, self._bg, self._alpha)
        cv2.convertScaleAbs(self._bg, dst=self._bg_u8)


def make_reference(config: DetectConfig) -> ReferenceModel:
    if config.mode == "diff":
        return PreviousFrame()
    if config.mode == "lag":
        return LagFrame(config.lag_frames)
    return RunningAverage(config.background_alpha)


def robust_sigma_u8(diff: np.ndarray, mask: np.ndarray | None = None) -> float:
    """Robust Gaussian sigma of a uint8 absolute-difference image: 1.4826 * median(|d|).

    The median comes from a 256-bin histogram with linear interpolation inside the median bin
    (``|d|`` is an integer, so the plain median would be quantized to whole grey levels).
    """
    hist = cv2.calcHist([diff], [0], mask, [256], [0, 256]).ravel()
    total = hist.sum()
    if total <= 0:
        return 0.0
    cum = np.cumsum(hist)
    half = total / 2.0
    m = int(np.searchsorted(cum, half))
    before = cum[m - 1] if m > 0 else 0.0
    lo = 0.0 if m == 0 else m - 0.5
    width = 0.5 if m == 0 else 1.0
    med = lo + width * (half - before) / max(hist[m], 1.0)
    return 1.4826 * float(med)


@dataclass
class Blob:
    """One detection in one frame (pixel units, full resolution)."""

    u_px: float
    v_px: float
    x: int
    y: int
    w: int
    h: int
    area_px: float
    contrast: float


class FrameDetector:
    """Stateful detector for one video stream.

    Parameters
    ----------
    mask : (H, W) uint8, 255 where detection is allowed (lens circle, elevation, polygons)
    config : :class:`DetectConfig`

    ``process(gray)`` returns the frame's :class:`Blob` list. Counters: ``skipped_frames``
    (more than ``max_blobs_per_frame`` blobs), ``threshold`` (current binarization level).
    """

    def __init__(self, mask: np.ndarray, config: DetectConfig) -> None:
        self.config = config
        self.mask = np.ascontiguousarray(mask, np.uint8)
        H, W = self.mask.shape
        self.shape = (H, W)
        self.ref = make_reference(config)
        self._mask_sub = np.ascontiguousarray(self.mask[::4, ::4])
        self._cell = int(config.join_px)
        self._grid = np.zeros((-(-H // self._cell), -(-W // self._cell)), np.uint8)
        self._d = np.empty((H, W), np.uint8)
        self._b = np.empty((H, W), np.uint8)
        self.sigma = None
        self.threshold = float(config.min_threshold)
        self._since_noise = 0
        self.skipped_frames = 0
        self.frames_processed = 0

    def _update_threshold(self, d: np.ndarray) -> None:
        sub = np.ascontiguousarray(d[::4, ::4])
        self.sigma = robust_sigma_u8(sub, self._mask_sub)
        self.threshold = max(self.config.min_threshold, self.config.k_sigma * self.sigma)

    def process(self, gray: np.ndarray) -> list[Blob]:
        cfg = self.config
        if gray.shape != self.shape:
            raise ValueError(f"frame shape {gray.shape} differs from the mask's {self.shape}")
        ref = self.ref.reference()
        if ref is None:
            self.ref.update(gray)
            return []
        d = self._d
        cv2.absdiff(gray, ref, dst=d)
        cv2.bitwise_and(d, self.mask, dst=d)
        if self.sigma is None or self._since_noise >= cfg.noise_update_frames:
            self._update_threshold(d)
            self._since_noise = 0
        self._since_noise += 1
        self.frames_processed += 1
        T = self.threshold
        # THRESH_BINARY keeps d > thresh: pass ceil(T) - 1 so that d >= ceil(T) survives
        cv2.threshold(d, np.ceil(T) - 1, 255, cv2.THRESH_BINARY, dst=self._b)
        pts = cv2.findNonZero(self._b)
        self.ref.update(gray)
        if pts is None:
            return []
        boxes = self._group(pts.reshape(-1, 2))
        if len(boxes) > cfg.max_blobs_per_frame:
            self.skipped_frames += 1
            return []
        out = []
        for x0, y0, x1, y1 in boxes:
            blob = self._measure(gray, d, int(x0), int(y0), int(x1), int(y1), T)
            if blob is not None:
                out.append(blob)
        return out

    def _group(self, pts: np.ndarray) -> np.ndarray:
        """Join above-threshold pixels (N, 2) [x, y] into blobs; returns (M, 4) x0, y0, x1, y1.

        Pixels are binned into cells of ``join_px``; cells that touch (8-connectivity) form
        one blob (the paper's dilation, done on a grid ``join_px`` times smaller). Blobs with
        fewer than ``min_diff_px`` pixels are dropped here, before any per-blob work.
        """
        g = self._cell
        cx = pts[:, 0] // g
        cy = pts[:, 1] // g
        grid = self._grid
        grid[cy, cx] = 255
        n, labels, _, _ = cv2.connectedComponentsWithStats(grid, connectivity=8,
                                                           ltype=cv2.CV_32S)
        lab = labels[cy, cx]
        grid[cy, cx] = 0  # reset the (sparse) grid for the next frame
        order = np.argsort(lab, kind="stable")
        lab_s = lab[order]
        starts = np.flatnonzero(np.r_[True, lab_s[1:] != lab_s[:-1]])
        counts = np.diff(np.r_[starts, len(lab_s)])
        xs, ys = pts[order, 0], pts[order, 1]
        x0 = np.minimum.reduceat(xs, starts)
        x1 = np.maximum.reduceat(xs, starts) + 1
        y0 = np.minimum.reduceat(ys, starts)
        y1 = np.maximum.reduceat(ys, starts) + 1
        keep = counts >= self.config.min_diff_px
        return np.stack([x0, y0, x1, y1], 1)[keep]

    def _measure(self, gray, d, x0, y0, x1, y1, T) -> Blob | None:
        """Barycentre of the object in the current frame inside box [x0, x1) x [y0, y1)."""
        cfg = self.config
        H, W = self.shape
        pad = 3
        X0, Y0, X1, Y1 = max(0, x0 - pad), max(0, y0 - pad), min(W, x1 + pad), min(H, y1 + pad)
        cur = gray[Y0:Y1, X0:X1].astype(np.float32)
        m = self.mask[Y0:Y1, X0:X1] > 0
        hh, ww = cur.shape
        yy, xx = np.mgrid[0:hh, 0:ww]
        inner = np.zeros((hh, ww), bool)
        inner[y0 - Y0:y1 - Y0, x0 - X0:x1 - X0] = True
        ring = ~inner & m
        if ring.sum() < 6:
            ring = m.copy()
            if ring.sum() < 6:
                return None
        # local sky: least-squares plane on the ring
        A = np.stack([np.ones(ring.sum(), np.float32), xx[ring].astype(np.float32),
                      yy[ring].astype(np.float32)], 1)
        coef, *_ = np.linalg.lstsq(A, cur[ring], rcond=None)
        sky = coef[0] + coef[1] * xx + coef[2] * yy
        resid = cur - sky
        rr = resid[ring]
        sigma = max(0.5, 1.4826 * float(np.median(np.abs(rr - np.median(rr)))))
        thr = max(cfg.object_k_sigma * sigma, 0.5 * cfg.min_threshold)
        a = np.abs(resid)
        obj = (a > thr) & inner & m
        area = int(obj.sum())
        if area < max(1, cfg.min_area_px) or area > cfg.max_area_px:
            return None
        wgt = a[obj]
        sw = float(wgt.sum())
        ys, xs = yy[obj], xx[obj]
        u = X0 + float((xs * wgt).sum()) / sw
        v = Y0 + float((ys * wgt).sum()) / sw
        bx0, bx1 = int(xs.min()), int(xs.max())
        by0, by1 = int(ys.min()), int(ys.max())
        dd = d[y0:y1, x0:x1]
        sel = dd >= np.ceil(T)
        contrast = float(dd[sel].mean()) if sel.any() else float(dd.max())
        return Blob(u, v, X0 + bx0, Y0 + by0, bx1 - bx0 + 1, by1 - by0 + 1, float(area), contrast)
