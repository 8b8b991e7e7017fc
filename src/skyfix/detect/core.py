"""The per-frame moving-object detector (the paper's section 3.1 chain, made robust).

Per frame, on the grey luma plane:

1. difference against a reference: the previous frame ("diff", the paper), the frame N back
   ("lag") or a running-average background ("background") (:class:`ReferenceModel`), scaled
   first by the exposure ratio when the camera's auto-exposure stepped;
2. mask (lens circle, elevation, site polygons) and binarize at
   ``max(min_threshold, k_sigma * sigma)``, ``sigma`` the robust MAD noise of the difference;
3. join the above-threshold pixels into blobs (the paper's dilation + contours), on a grid
   of ``join_px`` cells so that only the sparse set of changed pixels is ever touched;
4. per blob, at full resolution in the *current* frame: fit the local sky (a plane on the
   border of the blob's box), keep pixels that differ from it by more than
   ``object_k_sigma`` local sigmas, and take their contrast-weighted barycentre (weights
   capped at the interior's contrast for extended objects: their area centroid). This
   removes the ghost of the previous position that biases a difference-image centroid by half
   the motion per frame, and rejects blobs with no object in the current frame (ghosts).

5. hold: a confirmed object that stops changing (a distant aircraft flying head-on) is
   re-measured around its last box for up to ``hold_frames`` frames, unless it is static
   clutter (measured within ``static_px`` of one position for ``static_frames`` frames).

A static-clutter map (per grid cell, the decayed count of frames the difference changed
there) spares the wider re-measure of regions cut by their ROI border inside swaying trees,
and (``clutter_suppress``) the measure of large changed regions that are mostly clutter: only
their pixels outside clutter cells (an aircraft or a bird passing the tree) are measured.

All image-sized work is OpenCV; Python runs once per blob.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field, replace

import cv2
import numpy as np

from skyfix.detect.config import DetectConfig

__all__ = ["ReferenceModel", "PreviousFrame", "LagFrame", "LagView", "RunningAverage",
           "make_reference", "FrameDetector", "Blob", "robust_sigma_u8", "label_boxes"]


MIN_GROW_PX = 6
LONG_THRESHOLD_FRACTION = 0.6  # long-lag binarization: this fraction of min_threshold
LONG_RECENT = 2.0  # clutter count (frames, decayed) above which a cell "changed recently"
LONG_TRIES = 4  # long-lag boxes checked per box measured
LONG_SHARP = 0.3  # long-lag objects: sharpness / contrast at least this (see _long_present)
LONG_GROW_PX = 8  # full-resolution px a long-lag box is grown by before it is measured
MAX_GROW_PX = 24
WIDE_GROW_PX = 64
# the lens resolution at the image centre that MAX_GROW_PX and max_area_px were tuned at
# (px/deg): a sharper lens scales them (FrameDetector's px_scale; the area by its square),
# as a close aircraft is that many more pixels across; MIN_GROW_PX (the sky band's own
# need) and WIDE_GROW_PX (the retry into clutter) stay (BENCHMARKS.md "A 1920 x 1920
# camera" and "..., round 2" under detect)
REF_PX_PER_DEG = 4.807
_K3 = np.ones((3, 3), np.uint8)
_K7 = np.ones((7, 7), np.uint8)
OCC_RING_PX = 2  # outer ring of a blob tested for static structure (_occlusion)
OCC_NEAR_PX = 2  # ... where no changed pixel of the difference lies within this (full-res px)
# the structure cut keeps its result only when its largest piece holds at least this
# fraction of the object it cut (else it left crumbs of the structure: _static_cut)
CUT_MIN_PIECE_FRACTION = 0.05
_K5 = np.ones((2 * OCC_RING_PX + 1, 2 * OCC_RING_PX + 1), np.uint8)
# a changed pixel of a static-clutter region is "clean" (an aircraft or a bird passing the
# tree, measured on its own) where its cell changed in less than a fifth of the frames that
# make a cell clutter (< 10 % of the frames with clutter_fraction 0.5)
CLEAN_FRACTION = 0.2
# a changed region of the (short-lag) difference whose box is flat in the current frame (no
# work pixel GHOST_FRACTION * T or more from the mean of the box's border, GHOST_BORDER_PX
# outside it) is a lag ghost, not measured (FrameDetector._flat_now); 0 turns the test off
GHOST_FRACTION = 0.5
GHOST_BORDER_PX = 2
# a frame with more than max_blobs_per_frame changed regions at the noise threshold (a
# codec's keyframe: a new quantization pattern over the whole sky, 10-20 grey levels in
# blocks) is binarized again at the lowest of these multiples of it above which the count
# of regions falls by less than OVERLOAD_KNEE (what a higher threshold still removes in
# numbers is the pattern; real objects stay), and skipped only when none gets the count
# under the limit (FrameDetector._overload_factor)
OVERLOAD_FACTORS = (1.5, 2.0, 2.5, 3.0, 4.0)
OVERLOAD_KNEE = 0.7


class ReferenceModel:
    """What the current frame is differenced against. ``reference()`` is None while warming up."""

    def reference(self) -> np.ndarray | None:  # pragma: no cover - interface
        raise NotImplementedError

    def update(self, gray: np.ndarray) -> None:  # pragma: no cover - interface
        raise NotImplementedError

    def newest(self) -> np.ndarray | None:  # pragma: no cover - interface
        """The last frame given to ``update`` (work scale)."""
        raise NotImplementedError


class PreviousFrame(ReferenceModel):
    """The paper's frame difference: the previous frame."""

    def __init__(self) -> None:
        self._prev: np.ndarray | None = None

    def reference(self):
        return self._prev

    def newest(self):
        return self._prev

    def update(self, gray):
        if self._prev is None or self._prev.shape != gray.shape:
            self._prev = np.empty_like(gray)
        np.copyto(self._prev, gray)


class LagFrame(ReferenceModel):
    """The frame ``lag`` frames back (ring buffer of copies; fewer at the video's start)."""

    def __init__(self, lag: int) -> None:
        self._buf: deque[np.ndarray] = deque(maxlen=lag)
        self._lag = lag

    def reference(self):
        # while the buffer fills, the oldest frame there is (the video's first frames too)
        return self._buf[0] if self._buf else None

    def newest(self):
        return self._buf[-1] if self._buf else None

    def __len__(self) -> int:
        return len(self._buf)

    def at(self, i: int) -> np.ndarray:
        """The ``i``-th oldest frame kept (0: the oldest, the reference)."""
        return self._buf[i]

    def push(self, buf: np.ndarray) -> np.ndarray | None:
        """Append ``buf`` itself, not a copy (the caller gives it up); returns the buffer
        that left the ring (the oldest, free for reuse), None while the ring fills."""
        old = self._buf.popleft() if len(self._buf) == self._lag else None
        self._buf.append(buf)
        return old

    def update(self, gray):
        if len(self._buf) == self._lag:
            old = self._buf.popleft()  # reuse the oldest buffer
            np.copyto(old, gray)
            self._buf.append(old)
        else:
            self._buf.append(gray.copy())


class LagView(ReferenceModel):
    """The frame ``lag`` back, read from a longer :class:`LagFrame` ring that its owner
    updates (no ring, no copy of its own: with ``long_lag_frames`` on, the short lag's frames
    are the newest ``lag_frames`` of the long ring). The same arrays as ``LagFrame(lag)``
    fed the same frames would return; ``update`` does nothing."""

    def __init__(self, ring: LagFrame, lag: int) -> None:
        self._ring = ring
        self._lag = lag

    def reference(self):
        n = len(self._ring)
        return self._ring.at(max(0, n - self._lag)) if n else None

    def newest(self):
        n = len(self._ring)
        return self._ring.at(n - 1) if n else None

    def update(self, gray):
        pass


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
    sky_sigma: float = 0.0   # noise sigma of the local sky fit (grey levels)
    peak: float = 0.0        # peak |frame - sky| of the object (grey levels)
    occluded_frac: float = 0.0  # fraction of its outer ring that is static structure (0-1)
    # a large object's pixels: (X0, Y0, bool mask) at full resolution (None: its box is its
    # extent); a tree crown's box holds open sky, where an aircraft is still measured
    pixels: tuple | None = field(default=None, repr=False, compare=False)


def _solve3(M: np.ndarray, b: np.ndarray) -> np.ndarray | None:
    """Solve the symmetric 3x3 system ``M c = b`` in closed form (adjugate / determinant);
    None when ``M`` is singular. ~1 us instead of np.linalg.solve's ~10 us of call overhead."""
    (a, p, q), (_, e, r), (_, _, f) = M.tolist()
    b0, b1, b2 = b.tolist()
    # cofactors of the symmetric matrix [[a, p, q], [p, e, r], [q, r, f]]
    c00 = e * f - r * r
    c01 = q * r - p * f
    c02 = p * r - e * q
    det = a * c00 + p * c01 + q * c02
    if not abs(det) > 1e-12 * abs(a * e * f):
        return None
    c11 = a * f - q * q
    c12 = p * q - a * r
    c22 = a * e - p * p
    return np.array([(c00 * b0 + c01 * b1 + c02 * b2) / det,
                     (c01 * b0 + c11 * b1 + c12 * b2) / det,
                     (c02 * b0 + c12 * b1 + c22 * b2) / det])


def _plane(A: np.ndarray, z: np.ndarray, AtA: np.ndarray | None = None) -> np.ndarray:
    """Least-squares plane coefficients (normal equations; A is [1, x, y] with x, y small),
    the 3x3 system solved in closed form; ``AtA``: ``A.T @ A`` when known (cached per ROI
    shape by :func:`_band`). A degenerate ring (one line of points): its median level."""
    # A and z (grey levels) hold integers: these sums are exact in float64 in any order,
    # so ndarray.dot (no matmul ufunc overhead) gives the same bits as ``A.T @ z``
    coef = _solve3(A.T.dot(A) if AtA is None else AtA, A.T.dot(z))
    if coef is None:
        return np.array([float(np.median(z)), 0.0, 0.0])
    return coef


def _median(x: np.ndarray) -> float:
    """``float(np.median(x))`` of a non-empty 1-D float64 array, without np.median's overhead.

    Same partition and the same arithmetic (mean of the two middle values), hence the same
    result to the bit; the per-blob sky fit calls it 2-4 times on ~100-element arrays.
    """
    n = x.size
    k = n >> 1
    p = x.copy()  # np.partition is this copy and its in-place partition (no wrapper)
    if n & 1:
        p.partition(k)
        return float(p[k])
    p.partition((k - 1, k))
    return float((p[k - 1] + p[k]) / 2.0)


def _median_inplace(p: np.ndarray) -> float:
    """:func:`_median` of ``p`` partitioned in place (no copy): for arrays whose order the
    caller no longer needs (the same partition, hence the same value to the bit)."""
    n = p.size
    k = n >> 1
    if n & 1:
        p.partition(k)
        return float(p[k])
    p.partition((k - 1, k))
    return float((p[k - 1] + p[k]) / 2.0)


_BAND_PX = 2
_ARANGE_F32 = np.arange(2048, dtype=np.float32)  # ROI coordinates (larger ROIs: np.arange)
_BAND_CACHE: dict[tuple[int, int], tuple] = {}
# the cache's budget: a tree-filled 10-minute video meets thousands of ROI shapes, large ones
# ~80 KB each (a limit of 4096 shapes let it reach ~100 MB: peak RSS ~600 MB); ROIs over
# _BAND_CACHE_MAX_PX pixels are not cached
_BAND_CACHE_MAX_BYTES = 32 * 2**20
_BAND_CACHE_MAX_PX = 96 * 96
_band_cache_bytes = 0


def _band(hh: int, ww: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray,
                                      np.ndarray]:
    """Row-major (ys, xs) of the ``_BAND_PX`` border band of an (hh, ww) ROI, its plane
    design matrix ``[1, x, y]`` (float64), its normal matrix ``A.T @ A`` (for
    :func:`_plane`) and its flat indices ``ys * ww + xs`` (one ``take`` on the ROI instead
    of a 2-D fancy index), cached per ROI shape up to ``_BAND_CACHE_MAX_PX`` pixels (small
    ROIs repeat shapes a lot) within ``_BAND_CACHE_MAX_BYTES``, the least recently used
    shapes dropped first."""
    global _band_cache_bytes
    key = (hh, ww)
    hit = _BAND_CACHE.pop(key, None)
    if hit is not None:
        _BAND_CACHE[key] = hit  # the most recently used last (the oldest go first)
    else:
        b = _BAND_PX
        if hh > 2 * b and ww > 2 * b:  # built directly: rows 0..b-1, the sides, the last b
            full = np.arange(ww)
            sides = np.r_[np.arange(b), np.arange(ww - b, ww)]
            mid = np.arange(b, hh - b)
            xs = np.concatenate([np.tile(full, b), np.tile(sides, hh - 2 * b),
                                 np.tile(full, b)])
            ys = np.concatenate([np.repeat(np.arange(b), ww), np.repeat(mid, 2 * b),
                                 np.repeat(np.arange(hh - b, hh), ww)])
        else:
            band = np.zeros((hh, ww), bool)
            band[:b] = band[-b:] = True
            band[:, :b] = band[:, -b:] = True
            ys, xs = np.nonzero(band)
        A = np.stack([np.ones(len(xs)), xs, ys], 1).astype(np.float64)
        hit = (ys, xs, A, A.T @ A, ys * ww + xs)
        if hh * ww > _BAND_CACHE_MAX_PX:
            return hit  # rare shapes whose fit costs far more than this
        nbytes = sum(a.nbytes for a in hit)
        while _BAND_CACHE and _band_cache_bytes + nbytes > _BAND_CACHE_MAX_BYTES:
            old = _BAND_CACHE.pop(next(iter(_BAND_CACHE)))
            _band_cache_bytes -= sum(a.nbytes for a in old)
        _BAND_CACHE[key] = hit
        _band_cache_bytes += nbytes
    return hit


COVERAGE_MIN_PX = 25


def _coverage_weights(a: np.ndarray, peak: float | None = None) -> np.ndarray:
    """Barycentre weights of an object's pixels from their contrast ``a`` (grey levels).

    A small object (a blurred dot) is weighted by its contrast: that is the sub-pixel
    estimator of a point's position. An extended object (at least ``COVERAGE_MIN_PX`` pixels
    above half its peak contrast) has an interior of fully covered pixels whose contrast
    follows the paint and the shading (a dark fuselage and engines, lighter wings), not the
    geometry: the weights are capped at the contrast of its faintest covered parts (the lower
    quartile of the pixels above half the peak), so that each covered pixel counts once (the
    silhouette's area centroid) and edge pixels count by their partial coverage. ``peak``:
    ``a.max()`` where the caller has it already.
    """
    if peak is None:
        peak = float(a.max()) if a.size else 0.0
    core = a[a > 0.5 * peak]
    if core.size < COVERAGE_MIN_PX:
        return a
    return np.minimum(a, _quantile25(core))


def _quantile25(x: np.ndarray) -> float:
    """``float(np.quantile(x, 0.25))`` (method "linear") of a non-empty 1-D array, without
    np.quantile's overhead: the same two order statistics and numpy's own interpolation
    formula (``_lerp``, in the array's dtype), hence the same value to the bit."""
    n = x.size
    vi = (n - 1) * 0.25
    i = int(vi)
    if i + 1 >= n:
        return float(x.max())
    g = vi - i
    p = np.partition(x, (i, i + 1))
    a, b = p[i], p[i + 1]
    d = b - a
    return float(b - d * (1 - g)) if g >= 0.5 else float(a + d * g)


def _label_areas(lab: np.ndarray, n: int, u16: bool) -> np.ndarray:
    """Pixel count (n,) of each label 0..n-1 of a label image (uint16 when ``u16``, else
    int32): ``np.bincount(lab.ravel(), minlength=n)``, from cv2.calcHist for 16-bit labels."""
    if u16:
        return cv2.calcHist([lab], [0], None, [n], [0, n]).ravel()
    return np.bincount(lab.ravel(), minlength=n)


def _grid_ok(r: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
    """(``r >= 16``, those values as float64 or None when fewer than 20): the exposure
    ratio's usable reference samples (see FrameDetector._exposure_match)."""
    ok = r >= 16
    if np.count_nonzero(ok) < 20:
        return ok, None
    return ok, r[ok].astype(np.float64)


def label_boxes(pts: np.ndarray, lab: np.ndarray):
    """Group pixels ``pts`` (N >= 1, 2) [x, y] by their label ``lab`` (N,).

    Returns ``order`` (the stable argsort of ``lab``), ``starts`` and ``counts`` of each
    label's run in that order (labels ascending), the sorted ``xs``, ``ys``, and per label
    the box ``x0, y0, x1, y1`` (x1, y1 exclusive). Plain array arithmetic instead of
    ``np.r_`` / ``np.diff`` (~20 us of call overhead a frame, twice).
    """
    order = np.argsort(lab, kind="stable")
    lab_s = lab[order]
    n = lab_s.size
    brk = np.empty(n, bool)
    brk[0] = True
    np.not_equal(lab_s[1:], lab_s[:-1], out=brk[1:])
    starts = np.flatnonzero(brk)
    counts = np.empty_like(starts)
    np.subtract(starts[1:], starts[:-1], out=counts[:-1])
    counts[-1] = n - starts[-1]
    xs, ys = pts[order, 0], pts[order, 1]
    x0 = np.minimum.reduceat(xs, starts)
    x1 = np.maximum.reduceat(xs, starts) + 1
    y0 = np.minimum.reduceat(ys, starts)
    y1 = np.maximum.reduceat(ys, starts) + 1
    return order, starts, counts, xs, ys, x0, y0, x1, y1


def _grow_px(x0: int, y0: int, x1: int, y1: int, lo: int = MIN_GROW_PX,
             hi: int = MAX_GROW_PX) -> int:
    """Margin (px) by which a changed box (full-resolution px) grows into its ROI: its own
    half size, within [lo, hi] (MIN_GROW_PX, MAX_GROW_PX at the reference lens)."""
    return int(min(hi, max(lo, 0.5 * max(x1 - x0, y1 - y0))))


_SQUARES: dict[int, np.ndarray] = {}


def _square(n: int) -> np.ndarray:
    """The n x n all-ones uint8 structuring element (cached)."""
    k = _SQUARES.get(n)
    if k is None:
        k = _SQUARES[n] = np.ones((n, n), np.uint8)
    return k


def _work_window(X0: int, Y0: int, hh: int, ww: int, work_shape: tuple[int, int],
                 s: int) -> tuple[slice, slice]:
    """The work-resolution (scale ``s``) window covering the full-resolution ROI of shape
    (hh, ww) at X0, Y0 (clipped to ``work_shape``), as (rows, columns) slices."""
    Hw, Ww = work_shape
    wx0, wy0 = X0 // s, Y0 // s
    return (slice(wy0, min(Hw, -(-(Y0 + hh) // s))), slice(wx0, min(Ww, -(-(X0 + ww) // s))))


def _roi_from_work(m: np.ndarray, win: tuple[slice, slice], X0: int, Y0: int, hh: int,
                   ww: int, s: int) -> np.ndarray:
    """Work-resolution image ``m`` over window ``win`` (:func:`_work_window`) as a bool
    full-resolution ROI (hh, ww) at X0, Y0 (each work pixel repeated s x s; False where the
    window ends before the ROI)."""
    if s > 1:
        m = np.repeat(np.repeat(m, s, 0), s, 1)
    oy, ox = Y0 - win[0].start * s, X0 - win[1].start * s
    out = np.zeros((hh, ww), bool)
    part = m[oy:oy + hh, ox:ox + ww] > 0
    out[:part.shape[0], :part.shape[1]] = part
    return out


def _near_pixels(o: Blob, x0: int, y0: int, x1: int, y1: int, margin: int) -> bool:
    """Whether a pixel of ``o`` lies within ``margin`` px of the full-resolution box
    [x0, x1) x [y0, y1) (for an object without ``pixels``: its box does)."""
    if o.pixels is None:
        return (o.x - margin < x1 and x0 < o.x + o.w + margin
                and o.y - margin < y1 and y0 < o.y + o.h + margin)
    X0, Y0, m = o.pixels
    h, w = m.shape
    a0, b0 = max(0, x0 - margin - X0), max(0, y0 - margin - Y0)
    a1, b1 = min(w, x1 + margin - X0), min(h, y1 + margin - Y0)
    return a0 < a1 and b0 < b1 and bool(m[b0:b1, a0:a1].any())


def _covers(o: Blob, x0: int, y0: int, x1: int, y1: int, margin: int) -> bool:
    """Whether object ``o`` covers the full-resolution box [x0, x1) x [y0, y1): the box lies
    inside ``o``'s box and, for a large object (``pixels``), one of its pixels lies within
    ``margin`` px of the box (a branch of the tree it measured, not the sky beside it)."""
    return (o.x <= x0 and o.y <= y0 and x1 <= o.x + o.w and y1 <= o.y + o.h
            and (o.pixels is None or _near_pixels(o, x0, y0, x1, y1, margin)))


def _overlap(a: Blob, b: Blob) -> bool:
    """Boxes overlap (with a 2 px margin); a large object's box counts only where its
    pixels are (an aircraft in the sky inside a tree crown's box does not overlap it)."""
    return (_near_pixels(a, b.x, b.y, b.x + b.w, b.y + b.h, 2)
            and (b.pixels is None or _near_pixels(b, a.x, a.y, a.x + a.w, a.y + a.h, 2)))


def _same(a: Blob, b: Blob) -> bool:
    """Two changed regions (e.g. the leading and trailing edge) that found one object."""
    return abs(a.u_px - b.u_px) < 0.5 and abs(a.v_px - b.v_px) < 0.5 and a.area_px == b.area_px


class FrameDetector:
    """Stateful detector for one video stream.

    Parameters
    ----------
    mask : (H, W) uint8, 255 where detection is allowed (lens circle, elevation, polygons)
    config : :class:`DetectConfig`
    px_scale : the lens's px/deg at the image centre / ``REF_PX_PER_DEG`` (what the
        defaults were tuned at); above 1 the ROI's largest margin grows with it and
        ``max_area_px`` with its square (:attr:`config` holds the scaled value)

    ``process(gray)`` returns the frame's :class:`Blob` list. Counters: ``skipped_frames``
    (more than ``max_blobs_per_frame`` blobs), ``threshold`` (current binarization level).
    """

    def __init__(self, mask: np.ndarray, config: DetectConfig, px_scale: float = 1.0) -> None:
        # the ROI's largest margin and the largest blob for the lens: px_scale = its px/deg
        # at the centre / REF_PX_PER_DEG (no smaller than tuned: a blunter lens keeps them);
        # at 9.6 px/deg the aircraft overhead at 35 m is 60 000 px, over max_area_px
        k = max(1.0, float(px_scale))
        if k > 1.0:
            config = replace(config, max_area_px=config.max_area_px * k * k)
        self.config = config
        self._grow = (MIN_GROW_PX, round(MAX_GROW_PX * k))
        self._grow_wide = max(WIDE_GROW_PX, self._grow[1])
        self.mask = np.ascontiguousarray(mask, np.uint8)
        H, W = self.mask.shape
        self.shape = (H, W)
        self.s = s = config.diff_scale
        self._hw = (H // s * s, W // s * s)
        self.work_shape = (H // s, W // s)
        if s == 1:
            self._mask_w = self.mask
        else:  # a work pixel is allowed only if all the pixels it averages are
            m = cv2.resize(self.mask[:self._hw[0], :self._hw[1]], self.work_shape[::-1],
                           interpolation=cv2.INTER_AREA)
            self._mask_w = np.where(m == 255, 255, 0).astype(np.uint8)
        self.ref = make_reference(config)
        step = max(1, 4 // s)
        self._mask_sub = np.ascontiguousarray(self._mask_w[::step, ::step])
        self._step = step
        self._cell = max(1, int(config.join_px) // s)
        h, w = self.work_shape
        self._grid = np.zeros((-(-h // self._cell), -(-w // self._cell)), np.uint8)
        # static-clutter map: decayed count of the frames each grid cell changed in
        self.clutter = np.zeros(self._grid.shape, np.float32)
        nc = config.clutter_frames
        self._clutter_on = nc > 0
        self._clutter_decay = np.float32(np.exp(-1.0 / nc)) if nc > 0 else np.float32(0)
        self._clutter_n = 0  # frames counted so far
        self._clutter_limit = np.inf  # no cell is clutter until clutter_frames / 5 frames
        self._in_early = False
        # the image-sized passes (differences, mask, thresholds, pixel lists) run on the
        # bounding box of the allowed work pixels only: outside it the mask is 0, so the
        # masked differences and the binary image are 0 there for good (zero-filled here)
        bx, by, bw, bh = cv2.boundingRect(self._mask_w)
        if bw == 0 or bh == 0:  # nothing allowed: the whole image (all passes find nothing)
            bx, by, bw, bh = 0, 0, w, h
        self._roi = (slice(by, by + bh), slice(bx, bx + bw))
        self._roi_xy = np.array([bx, by], np.int32) if (bx, by) != (0, 0) else None
        self._d = np.zeros((h, w), np.uint8)
        self._b = np.zeros((h, w), np.uint8)
        self._mask_roi = self._mask_w[self._roi]
        self._small = np.empty((h, w), np.uint8) if s > 1 else None
        self._ref_scaled = np.empty((h, w), np.uint8)
        self.gain = 1.0
        gy, gx = np.nonzero(self._mask_w[8::16, 8::16])  # ~700 points on a 960 px frame
        self._gain_grid = (gy * 16 + 8, gx * 16 + 8)
        self._gain_flat = (gy * 16 + 8) * w + (gx * 16 + 8)  # the same, in a raveled frame
        # (frame, its grid samples as float64, as read): see _exposure_match, _update_refs
        self._gain_cur: tuple | None = None
        # id(reference buffer) -> (buffer, its grid samples, _grid_ok of them): noted when
        # the buffer is filled
        self._grid_samples: dict[int, tuple] = {}
        # masked full-resolution pixels, summed (cv2.integral): an ROI without any is tested
        # in O(1) and its mask look-ups skipped (see _unmasked)
        self._masked_ii = cv2.integral((self.mask == 0).view(np.uint8))
        self.exposure_frames = 0
        self.sigma = None
        self.threshold = float(config.min_threshold)
        self._since_noise = 0
        self.skipped_frames = 0
        self.overload_frames = 0  # frames binarized again at a higher threshold (too many blobs)
        self.frames_processed = 0
        self.clutter_regions = 0  # changed regions not measured as static clutter
        self.ghost_regions = 0  # changed regions not measured: flat in the current frame
        self._regions = None
        # hold state: (blob, age, hits, anchor u, anchor v, frames within static_px of it)
        self._held: list[tuple] = []
        self._held_early: list[tuple] = []
        self._early: list[tuple[np.ndarray, object]] = []  # warm-up frames (process_delayed)
        self._n_seen = 0
        self._small_early = np.empty((h, w), np.uint8) if s > 1 else None
        # second, longer lag (mode "lag"; see _long_lag): a ring of work-scale frames
        self._long = config.long_lag_frames if config.mode == "lag" else 0
        self._long_ring = LagFrame(self._long) if self._long else None
        if self._long_ring is not None:  # the short lag reads the long ring: no second copy
            self.ref = LagView(self._long_ring, config.lag_frames)
        self._ref_long: np.ndarray | None = None  # set just before _detect
        # (current work frame, its short and long lag references) while _detect measures a
        # frame with a full long ring, for _static_cut; None otherwise
        self._static_refs: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        self._d2 = np.zeros((h, w), np.uint8) if self._long else None
        self.long_lag_found = 0  # objects found by the long lag only
        self._sigma2: float | None = None  # noise sigma of the long difference
        self._since_noise2 = 0

    def _update_threshold(self, d: np.ndarray) -> None:
        st = self._step
        sub = np.ascontiguousarray(d[::st, ::st])
        self.sigma = robust_sigma_u8(sub, self._mask_sub)
        self.threshold = max(self.config.min_threshold, self.config.k_sigma * self.sigma)

    def _exposure_match(self, small: np.ndarray, ref: np.ndarray) -> np.ndarray:
        """The reference scaled by the exposure ratio of the current frame to it.

        A camera's auto-exposure steps the whole image's gain by a few percent: against an
        unscaled reference (``lag``, ``background``) every cloud, the skyline and the ground
        then show up as "changes". The ratio is the median of the per-pixel ratios on a
        16-pixel grid inside the mask (robust to a large aircraft or a tree covering part of
        the image; dark pixels, whose ratios are too coarse, left out); within
        ``exposure_tolerance`` (the usual case: 1.5 % of a bright sky is less than
        ``min_threshold``) the reference is used as it is. ``gain`` keeps the last ratio,
        ``exposure_frames`` counts the frames whose reference was scaled.
        """
        tol = self.config.exposure_tolerance
        if tol <= 0:
            return ref
        ok, r_ok = self._ref_grid(ref)
        if r_ok is None:
            return ref
        cur = self._gain_cur
        if cur is None or cur[0] is not small:  # the short and the long lag share these
            # (reset by _detect for every frame)
            u8 = self._grid_at(small)
            cur = self._gain_cur = (small, u8.astype(np.float64), u8)
        gain = _median(cur[1][ok] / r_ok)
        self.gain = gain
        if abs(gain - 1.0) <= tol:
            return ref
        self.exposure_frames += 1
        cv2.convertScaleAbs(ref, dst=self._ref_scaled, alpha=gain)
        return self._ref_scaled

    def _ref_grid(self, ref: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """A reference's exposure-grid samples that are bright enough for a ratio (``ok``,
        >= 16: the ratios of dark pixels, ground and lens surround, are too coarse) and
        their values as float64 (None when fewer than 20): noted with the buffer
        (:meth:`_update_refs`) or computed now."""
        hit = self._grid_samples.get(id(ref))
        if hit is not None and hit[0] is ref:
            return hit[2]
        return _grid_ok(self._grid_at(ref))

    def _grid_at(self, img: np.ndarray) -> np.ndarray:
        """``img[self._gain_grid]`` (a work-scale frame's values on the exposure grid): noted
        when ``img`` is a reference buffer (:meth:`_update_refs`), else one ``take`` on the
        raveled frame when it is contiguous (3x cheaper than the fancy index)."""
        hit = self._grid_samples.get(id(img))
        if hit is not None and hit[0] is img:
            return hit[1]
        if img.flags.c_contiguous:
            return img.ravel().take(self._gain_flat)
        return img[self._gain_grid]

    def _nonzero(self, roi_img: np.ndarray) -> np.ndarray | None:
        """The non-zero pixels (N, 2) [x, y] (row-major, work-image coordinates) of a binary
        image restricted to ``self._roi``; None when there is none."""
        pts = cv2.findNonZero(roi_img)
        if pts is None:
            return None
        pts = pts.reshape(-1, 2)
        return pts if self._roi_xy is None else pts + self._roi_xy

    def _unmasked(self, X0: int, Y0: int, X1: int, Y1: int) -> bool:
        """Whether the full-resolution box [X0, X1) x [Y0, Y1) has no masked pixel."""
        ii = self._masked_ii
        return int(ii[Y1, X1]) - int(ii[Y0, X1]) - int(ii[Y1, X0]) + int(ii[Y0, X0]) == 0

    def _work(self, gray: np.ndarray) -> np.ndarray:
        if self.s == 1:
            return gray
        h, w = self._hw
        cv2.resize(gray[:h, :w], self.work_shape[::-1], dst=self._small,
                   interpolation=cv2.INTER_AREA)
        return self._small

    def process(self, gray: np.ndarray) -> list[Blob]:
        """Detect the moving objects of one grey frame (uint8 (H, W)); updates the state.

        The first frames are differenced against the oldest frame there is (see
        :meth:`process_delayed` for the form that waits for a full lag instead).
        """
        if gray.shape != self.shape:
            raise ValueError(f"frame shape {gray.shape} differs from the mask's {self.shape}")
        small = self._work(gray)
        ref = self.ref.reference()
        if ref is None:
            self._update_refs(small)
            return []
        self._ref_long = self._long_reference()
        out = self._detect(gray, small, ref)
        self._update_refs(small)
        return out

    def _update_refs(self, small: np.ndarray) -> None:
        """Give the current work frame to the reference model and the long-lag ring.

        With the long lag on, the work buffer ``small`` itself goes into the long ring (see
        :meth:`LagFrame.push`; the buffer that leaves it is the next work buffer). The
        exposure-grid samples of the newest ring buffers are noted now, from the frame just
        made (in cache), for :meth:`_grid_at`: taken from the buffer itself 30 or 90 frames
        later they cost ~700 cache misses (a third of the exposure check).
        """
        self.ref.update(small)
        ring = self._long_ring
        if ring is not None and small is self._small:
            # our own work buffer: the ring takes it as it is (no copy of 0.23 MB a frame)
            # and the buffer that left the ring is the next frame's work buffer
            old = ring.push(small)
            if old is not None:
                self._grid_samples.pop(id(old), None)  # its samples are stale from now on
            self._small = old if old is not None else np.empty_like(small)
        elif ring is not None:
            ring.update(small)
        if self.config.exposure_tolerance <= 0:
            return
        noted = None
        # the current frame's samples, taken by _exposure_match for this very frame
        cur, self._gain_cur = self._gain_cur, None
        for model in (self.ref, ring):
            if isinstance(model, (LagFrame, PreviousFrame)):  # newest() holds small's copy
                buf = model.newest()
                if noted is None:
                    samples = cur[2] if cur is not None and cur[0] is small else \
                        self._grid_at(small)
                    noted = (samples, _grid_ok(samples))
                self._grid_samples[id(buf)] = (buf, *noted)

    def _long_reference(self) -> np.ndarray | None:
        """The long lag's reference for the current frame: the frame ``long_lag_frames``
        back (the oldest there is, once that is further back than ``lag_frames``)."""
        ring = self._long_ring
        if ring is None or len(ring) <= self.config.lag_frames:
            return None
        return ring.at(0)

    def process_delayed(self, gray: np.ndarray, payload=None, *,
                        copy: bool = True) -> list[tuple[object, list[Blob]]]:
        """:meth:`process` with a full lag from the first frame: ``[(payload, blobs), ...]``
        of the frames finished now (in frame order), possibly none.

        In ``lag`` mode (and ``diff``) the first ``lag_frames`` frames have no reference that
        far back: a nearly still object (a distant aircraft flying head-on) cannot be told
        from the sky against the frames just before. They are kept (grey copies and
        ``payload``) and differenced against the frame ``lag_frames`` *ahead* when it
        arrives (the ghost is then at its future position, and rejected as it is in the
        current frame's measure), each with its own hold state. Memory stays constant (at
        most ``lag_frames`` frames). :meth:`flush_delayed` finishes the kept frames of a
        video shorter than ``lag_frames`` frames.

        ``copy=False``: a warm-up frame's ``gray`` is kept as it is, not copied; the caller
        guarantees that it is not changed while its payload waits (``iter_video_detections``
        passes the decoded frame's own luma plane, which the decoded frame in the payload
        keeps alive: ~0.9 MB less per kept frame at 960x960).
        """
        if gray.shape != self.shape:
            raise ValueError(f"frame shape {gray.shape} differs from the mask's {self.shape}")
        cfg = self.config
        L = cfg.lag_frames if cfg.mode == "lag" else 1
        if not cfg.warmup_backfill or cfg.mode == "background":
            return [(payload, self.process(gray))]
        # with the long lag on, the first long_lag_frames frames wait for the frame that far
        # ahead (and are differenced against the frame L ahead too, kept in the long ring)
        Wn = self._long or L
        small = self._work(gray)
        if self._n_seen < Wn:  # a warm-up frame: kept until the frame Wn ahead arrives
            self._n_seen += 1
            self._early.append((gray.copy() if copy else gray, payload))
            self._update_refs(small)
            return []
        self._n_seen += 1
        done = []
        if self._early:
            g0, p0 = self._early.pop(0)
            if self._long:  # frame k: the ring holds frames k ... k + Wn - 1
                self._ref_long = small
                # frame k's work image is the ring's oldest (the same resize, kept)
                ring = self._long_ring
                done.append((p0, self._detect_early(g0, ring.at(L), ring.at(0))))
            else:
                done.append((p0, self._detect_early(g0, small)))
        ref = self.ref.reference()
        self._ref_long = self._long_reference()
        done.append((payload, self._detect(gray, small, ref)))
        self._update_refs(small)
        return done

    @property
    def backfill_pending(self) -> bool:
        """Warm-up frames kept by :meth:`process_delayed` and not finished yet."""
        return bool(self._early)

    def flush_delayed(self) -> list[tuple[object, list[Blob]]]:
        """Finish the warm-up frames still kept at the end of a video shorter than
        ``2 * lag_frames``: each against the newest frame (the newest against the first)."""
        if not self._early:
            return []
        frames, self._early = self._early, []
        newest = self.ref.newest().copy()
        kept_newest = self._n_seen <= len(frames)  # the video had no frame after them
        n, L = self._n_seen, self.config.lag_frames
        k0 = min(n, self._long or L) - len(frames)  # frame index of frames[0]
        done = []
        for k, (g, p) in enumerate(frames):
            self._ref_long = None  # (left set by a skipped frame's early return)
            if kept_newest and k == len(frames) - 1:
                if k == 0:  # a one-frame video: nothing to difference against
                    done.append((p, []))
                    continue
                ref_small = self._work_copy(frames[0][0])
            elif self._long and k0 + k + L < n - 1:
                # long lag on: the frame L ahead (in the ring) and the newest as the long lag
                ring = self._long_ring
                ref_small = ring.at(k0 + k + L - (n - len(ring)))
                self._ref_long = newest
            else:
                ref_small = newest
            done.append((p, self._detect_early(g, ref_small)))
        return done

    def _work_copy(self, gray: np.ndarray) -> np.ndarray:
        return self._work(gray).copy()

    def _detect_early(self, gray: np.ndarray, ref_small: np.ndarray,
                      small: np.ndarray | None = None) -> list[Blob]:
        """Detect in a kept warm-up frame against ``ref_small`` (a later frame, work scale),
        with the warm-up frames' own hold state; ``small``: its work image when kept."""
        if small is None and self.s == 1:
            small = gray
        elif small is None:
            h, w = self._hw
            small = cv2.resize(gray[:h, :w], self.work_shape[::-1], dst=self._small_early,
                               interpolation=cv2.INTER_AREA)
        held, self._held = self._held, self._held_early
        self._in_early = True  # the clutter map counts each frame once: in its own turn
        try:
            return self._detect(gray, small, ref_small)
        finally:
            self._held_early, self._held = self._held, held
            self._in_early = False

    def _detect(self, gray: np.ndarray, small: np.ndarray, ref: np.ndarray) -> list[Blob]:
        cfg = self.config
        d = self._d
        # the current frame's exposure-grid samples: taken once for both lags of this frame
        # (``small`` is a reused buffer: never kept beyond this call)
        self._gain_cur = None
        ring = self._long_ring
        self._static_refs = None
        if (cfg.structure_cut and ring is not None and not self._in_early
                and self._ref_long is not None and len(ring) == self._long):
            self._static_refs = (small, ref, self._ref_long)
        ref = self._exposure_match(small, ref)
        r = self._roi
        dr = d[r]
        cv2.absdiff(small[r], ref[r], dst=dr)
        cv2.bitwise_and(dr, self._mask_roi, dst=dr)
        if self.sigma is None or self._since_noise >= cfg.noise_update_frames:
            self._update_threshold(d)
            self._since_noise = 0
        self._since_noise += 1
        self.frames_processed += 1
        T = self.threshold
        # THRESH_BINARY keeps d > thresh: pass ceil(T) - 1 so that d >= ceil(T) survives
        br = self._b[r]
        cv2.threshold(dr, math.ceil(T) - 1, 255, cv2.THRESH_BINARY, dst=br)
        pts = self._nonzero(br)
        out: list[Blob] = []
        s = self.s
        if pts is not None:
            boxes = self._group(pts, cfg.max_blobs_per_frame)
            f = None if boxes is not None else self._overload_factor(dr, br, T)
            if f is not None:
                # the whole frame is measured at the raised threshold
                T = f * T
                self.overload_frames += 1
                cv2.threshold(dr, math.ceil(T) - 1, 255, cv2.THRESH_BINARY, dst=br)
                pts = self._nonzero(br)
                if pts is not None:
                    boxes = self._group(pts)
            if pts is not None and boxes is None:
                self.skipped_frames += 1
                self._clutter_update(None)
                self._held = []
                self._static_refs = None
                return []
        if pts is None:
            self._clutter_update(None)
        else:
            bx0, by0, bx1, by1 = boxes
            # large changed regions first: the smaller pieces of one object (the swaying
            # branches of a tree) then fall inside its box, next to its pixels, and are not
            # measured again; a region in the open sky of a tree crown's box (an aircraft
            # passing it) is (_covers; a stable sort: equal areas keep the regions' order)
            todo = sorted(zip(bx0, by0, bx1, by1, range(len(bx0))),
                          key=lambda b: (b[0] - b[2]) * (b[3] - b[1]))
            # static clutter (see _region_clutter) is not measured; its changed box covers the
            # smaller clutter regions inside it as a measured object's box does
            suppress = cfg.clutter_suppress and self._regions is not None
            cl_boxes = []
            todo.reverse()
            while todo:
                x0, y0, x1, y1, k = todo.pop()
                if any(_covers(o, x0 * s, y0 * s, x1 * s, y1 * s, cfg.join_px) for o in out):
                    continue
                if suppress and k >= 0:
                    big, mostly = self._region_clutter(k)
                    if mostly and any(c[0] <= x0 and c[1] <= y0 and x1 <= c[2] and y1 <= c[3]
                                      for c in cl_boxes):
                        continue
                    if big and mostly:
                        # the box its measure would have covered (its ROI, work pixels)
                        gw = _grow_px(x0 * s, y0 * s, x1 * s, y1 * s, *self._grow) // s
                        cl_boxes.append((x0 - gw, y0 - gw, x1 + gw, y1 + gw))
                        self.clutter_regions += 1
                        # its changed pixels outside clutter cells (an aircraft or a bird that
                        # joined the tree's region) are measured as regions of their own
                        todo += [b + (-1,) for b in self._clean_parts(k)[::-1]]
                        continue
                x0, y0, x1, y1 = int(x0), int(y0), int(x1), int(y1)
                if self._flat_now(gray, small, x0, y0, x1, y1, T):
                    self.ghost_regions += 1  # a lag ghost: nothing there in this frame
                    continue
                blob = self._measure(gray, d, x0, y0, x1, y1, T, s)
                if blob is not None and not any(_same(blob, o) for o in out):
                    out.append(blob)
        self._static_refs = None
        if self._ref_long is not None:
            self._long_lag(gray, small, T, out)
        return self._hold(gray, d, T, out)

    def _long_lag(self, gray: np.ndarray, small: np.ndarray, T: float, out: list[Blob]) -> None:
        """Add to ``out`` the small objects that only the long lag sees (``long_lag_frames``).

        A distant aircraft flying head-on moves ~0.02-0.03 px per frame: less than a pixel in
        ``lag_frames`` (its difference stays under the threshold), a few pixels in the long
        lag. The long difference costs one more absdiff and threshold of the work frame; only
        its changed pixels where the short lag's are not (``_b``) and in grid cells the short
        lag has not changed recently (clutter count < ``LONG_RECENT``: not a swaying tree,
        not the long lag's ghost of a fast object, whose path the short lag changed) are
        grouped; boxes up to 4 x ``hold_max_area_px`` (full-resolution px), at most
        ``long_lag_max_blobs`` of them (the most changed pixels first), are measured in the
        current frame as the short lag's are; objects up to ``hold_max_area_px`` are kept.
        Their hits count for the hold as the short lag's do.
        """
        cfg = self.config
        ref, self._ref_long = self._ref_long, None
        gain, nexp = self.gain, self.exposure_frames  # the exposure counters: short lag's
        ref = self._exposure_match(small, ref)
        self.gain, self.exposure_frames = gain, nexp
        d2 = self._d2
        r = self._roi
        d2r = d2[r]
        cv2.absdiff(small[r], ref[r], dst=d2r)
        cv2.bitwise_and(d2r, self._mask_roi, dst=d2r)
        if self._sigma2 is None or self._since_noise2 >= cfg.noise_update_frames:
            st = self._step
            self._sigma2 = robust_sigma_u8(np.ascontiguousarray(d2[::st, ::st]), self._mask_sub)
            self._since_noise2 = 0
        self._since_noise2 += 1
        # a lower threshold than the short lag's: a head-on jet that grows by a pixel in 3 s
        # changes 1-2 work pixels by 15-18 grey levels; what passes is then checked in the
        # current frame against T itself (_long_present)
        T2 = max(cfg.k_sigma * self._sigma2, LONG_THRESHOLD_FRACTION * cfg.min_threshold)
        # binarized into the short lag's buffer (its pixels are found already); what the
        # short lag changed (d >= ceil(T): ``_b`` was that) is its own, dropped by a look-up
        # of the changed pixels instead of one more pass over the image
        Tc = math.ceil(T)
        b2 = self._b[r]
        cv2.threshold(d2r, math.ceil(T2) - 1, 255, cv2.THRESH_BINARY, dst=b2)
        pts = self._nonzero(b2)
        if pts is None:
            return
        pf = pts[:, 1] * d2.shape[1] + pts[:, 0]  # flat pixel indices (d, d2 contiguous)
        keep = self._d.ravel().take(pf) < Tc
        ci, cx, cy = self._cells_of(pts)
        if self._clutter_on:
            keep &= self.clutter.ravel().take(ci) < LONG_RECENT
        if not keep.all():
            pts, pf, cx, cy = pts[keep], pf[keep], cx[keep], cy[keep]
            if not len(pts):
                return
        # hysteresis (below): a box passes only with a pixel >= T; none at all (40 % of the
        # frames of a clean sky) - nothing to group
        level = d2.ravel().take(pf)
        if level.max() < Tc:
            return
        lab = self._cell_labels(cx, cy)
        order, starts, counts, xs, ys, x0, y0, x1, y1 = label_boxes(pts, lab)
        peak = np.maximum.reduceat(level[order], starts)
        s = self.s
        ok = ((counts >= cfg.min_diff_px) & (peak >= Tc)  # hysteresis: one >= T
              & ((x1 - x0) * (y1 - y0) * (s * s) <= 4 * cfg.hold_max_area_px))
        idx = np.flatnonzero(ok)
        if not len(idx):
            return
        # the most changed boxes first; at most LONG_TRIES per long_lag_max_blobs are
        # checked (_long_present, ~20 us), at most long_lag_max_blobs measured (~0.3 ms)
        idx = idx[np.argsort(-counts[idx], kind="stable")][:LONG_TRIES * cfg.long_lag_max_blobs]
        n_measured = 0
        S = cfg.static_frames if cfg.static_frames > 0 else np.inf
        live = [e for e in self._held if e[2] >= cfg.hold_min_hits
                and e[1] < cfg.hold_frames and e[0].area_px <= cfg.hold_max_area_px]
        held = out + [e[0] for e in live if e[5] < S]  # the hold measures these
        static = [e for e in live if e[5] >= S]         # static clutter (see _hold)
        r2 = cfg.static_px ** 2
        for i in idx:
            bx0, by0, bx1, by1 = int(x0[i]), int(y0[i]), int(x1[i]), int(y1[i])
            # what the short lag found, and what the hold measures (or knows as static
            # clutter) in this frame, are not measured again
            if any(_near_pixels(o, bx0 * s, by0 * s, bx1 * s, by1 * s, 2) for o in held):
                continue
            if not self._long_present(small, ref, bx0, by0, bx1, by1, T):
                continue
            if n_measured >= cfg.long_lag_max_blobs:
                break
            n_measured += 1
            blob = self._measure(gray, d2, bx0, by0, bx1, by1, T2, s)
            if blob is not None:
                # the long lag may change only a part of a slow object (a wing tip of the
                # head-on jet): measured again around the box grown by LONG_GROW_PX, the
                # whole object is taken if it contains that part (not cloud texture nearby)
                hw, ww = self.work_shape
                gp = max(1, LONG_GROW_PX // s)
                big = self._measure(gray, d2, max(0, bx0 - gp), max(0, by0 - gp),
                                    min(ww, bx1 + gp), min(hw, by1 + gp), T2, s)
                if (big is not None and blob.area_px < big.area_px <= cfg.hold_max_area_px
                        and big.x <= blob.u_px <= big.x + big.w
                        and big.y <= blob.v_px <= big.y + big.h):
                    blob = big
                # at a static place, only an object that left its anchor (a slow aircraft
                # drifts; a flickering skyline corner does not)
                if blob is not None and any(
                        _overlap(e[0], blob)
                        and (blob.u_px - e[3]) ** 2 + (blob.v_px - e[4]) ** 2 <= r2
                        for e in static):
                    continue
            if (blob is not None and blob.area_px <= cfg.hold_max_area_px
                    and not any(_overlap(blob, o) for o in out)):
                out.append(blob)
                self.long_lag_found += 1

    def _hold(self, gray, d, T, found: list[Blob]) -> list[Blob]:
        """Keep measuring, for up to ``hold_frames`` frames, objects that stopped changing.

        A distant aircraft flying toward the camera moves a few hundredths of a pixel per
        frame: once the difference image has found it in at least ``hold_min_hits`` frames
        (a confirmed object, not a one-off cloud texture), it is re-measured in the current
        frame around its last box (the same sky-fit barycentre) until it changes again.

        Static clutter is not held: each tracked place keeps an anchor (its position when it
        last moved by more than ``static_px``); a place measured within ``static_px`` of its
        anchor for ``static_frames`` frames (a flickering skyline corner, a tree's edge: the
        same sub-pixel position for seconds, where even a head-on aircraft drifts) is
        remembered as static while the difference keeps finding it, and not re-measured. The
        difference's own detections there are still reported.
        """
        cfg = self.config
        if cfg.hold_frames <= 0:
            return found
        r2 = cfg.static_px ** 2
        S = cfg.static_frames if cfg.static_frames > 0 else np.inf
        held = self._held
        # per found blob: the held entry (found earlier) it continues, if any
        state = []
        for b in found:
            prev = [e for e in held if _overlap(e[0], b)]
            if prev:
                e = max(prev, key=lambda e: e[2])
                nhit = 1 + e[2]
                if (b.u_px - e[3]) ** 2 + (b.v_px - e[4]) ** 2 <= r2:
                    state.append((b, 0, nhit, e[3], e[4], e[5] + 1))
                else:  # it moved: a new anchor
                    state.append((b, 0, nhit, b.u_px, b.v_px, 0))
            else:
                state.append((b, 0, 1, b.u_px, b.v_px, 0))
        s = self.s
        H, W = self.shape
        for blob, age, nhit, u0, v0, span in held:
            if (age >= cfg.hold_frames or nhit < cfg.hold_min_hits
                    or blob.area_px > cfg.hold_max_area_px):
                continue
            if any(_overlap(blob, o) for o in found):
                continue
            if span >= S:  # static clutter: remembered, not measured
                state.append((blob, age + 1, nhit, u0, v0, span + 1))
                continue
            wx0, wy0 = blob.x // s, blob.y // s
            wx1 = min(W // s, -(-(blob.x + blob.w) // s))
            wy1 = min(H // s, -(-(blob.y + blob.h) // s))
            b = self._measure(gray, d, wx0, wy0, wx1, wy1, T, s)
            if (b is not None and abs(b.u_px - blob.u_px) <= 0.5 * blob.w + 2
                    and abs(b.v_px - blob.v_px) <= 0.5 * blob.h + 2
                    and not any(_overlap(b, o) for o in found)):
                found.append(b)
                if (b.u_px - u0) ** 2 + (b.v_px - v0) ** 2 <= r2:
                    state.append((b, age + 1, nhit, u0, v0, span + 1))
                else:
                    state.append((b, age + 1, nhit, b.u_px, b.v_px, 0))
        self._held = state
        return found

    def _flat_now(self, gray, small, x0, y0, x1, y1, T) -> bool:
        """Whether the region of interest of the changed work box [x0, x1) x [y0, y1) (the
        box grown as :meth:`_measure` grows it) is flat in the current frame: none of its
        work pixels differs from the mean of its border (``GHOST_BORDER_PX`` wide) by
        ``GHOST_FRACTION * T`` or more, nor any full-resolution pixel of the box by
        ``0.75 * min_threshold`` (1.5 x the lowest threshold of :meth:`_object`'s peak test).

        A lag ghost (the object's position ``lag_frames`` ago, plain sky now) changed the
        difference by at least ``T`` there, all of it in the reference; an object in the
        current frame that changed it, or that reaches into the box, differs from the sky
        around it by about ``T`` or more. Rejected here a ghost costs a few us instead of the
        sky-plane fit of :meth:`_object` that rejects it otherwise.
        """
        frac = GHOST_FRACTION
        if frac <= 0:
            return False
        s = self.s
        h, w = small.shape
        g = -(-_grow_px(x0 * s, y0 * s, x1 * s, y1 * s, *self._grow) // s)
        X0, Y0, X1, Y1 = max(0, x0 - g), max(0, y0 - g), min(w, x1 + g), min(h, y1 + g)
        b = GHOST_BORDER_PX
        if Y1 - Y0 <= 2 * b or X1 - X0 <= 2 * b:
            return False
        n_in = (Y1 - Y0 - 2 * b) * (X1 - X0 - 2 * b)
        roi = small[Y0:Y1, X0:X1]
        # the border's mean: the ROI's sum less its inner part's (sums of integers: exact)
        s_all = cv2.sumElems(roi)[0]
        s_in = cv2.sumElems(roi[b:-b, b:-b])[0]
        sky = (s_all - s_in) / (roi.size - n_in)
        mn, mx, _, _ = cv2.minMaxLoc(roi)
        lim = frac * T
        if mx - sky >= lim or sky - mn >= lim:
            return False
        # nor at full resolution in the changed box (a 1-3 px object can fall apart between
        # work pixels and look faint at work scale)
        mn, mx, _, _ = cv2.minMaxLoc(gray[y0 * s:y1 * s, x0 * s:x1 * s])
        lim = 0.75 * self.config.min_threshold
        return mx - sky < lim and sky - mn < lim

    @staticmethod
    def _long_present(small, ref, x0, y0, x1, y1, T) -> bool:
        """Whether a long-lag change at work box [x0, x1) x [y0, y1) is a small, sharp
        object in the current frame as much as in the reference.

        A slow object is in both frames, nearly at the same place; the long lag's ghost of
        something that has gone (a bird, an aircraft seen ``long_lag_frames`` ago) is in the
        reference only, and cloud texture there would pass the sky fit as an object; cloud
        texture drifting with the wind is in both, but smooth. So: in the box grown by 2 px,
        the current frame's peak |level - border median| is at least ``T`` and at least half
        the reference's, and its peak |level - Gaussian blur (sigma 1 px)| (a point's
        sharpness: about half its contrast for an object of a few pixels, a fifth or less
        for a cloud's edge) at least ``LONG_SHARP`` of that peak.
        """
        h, w = small.shape
        X0, Y0, X1, Y1 = max(0, x0 - 2), max(0, y0 - 2), min(w, x1 + 2), min(h, y1 + 2)
        peaks = []
        for img in (small, ref):
            roi = img[Y0:Y1, X0:X1].astype(np.float64)
            border = np.concatenate([roi[0], roi[-1], roi[1:-1, 0], roi[1:-1, -1]])
            peaks.append(float(np.abs(roi - _median(border)).max()))
        if not (peaks[0] >= T and peaks[0] >= 0.5 * peaks[1]):
            return False
        # sharpness on the box grown by 2 more px (the blur's support), edges replicated
        Xa, Ya, Xb, Yb = max(0, X0 - 2), max(0, Y0 - 2), min(w, X1 + 2), min(h, Y1 + 2)
        roi = small[Ya:Yb, Xa:Xb].astype(np.float32)
        hp = cv2.absdiff(roi, cv2.GaussianBlur(roi, (5, 5), 1.0))
        return float(hp[Y0 - Ya:Y1 - Ya, X0 - Xa:X1 - Xa].max()) >= LONG_SHARP * peaks[0]

    def _clutter_update(self, cells) -> None:
        """Count this frame's changed grid cells (flat indices, see :meth:`_cells_of`; None:
        none) in the clutter map.

        The limit is ``clutter_fraction`` of the count a cell changed in every frame so far
        would have (``clutter_fraction * clutter_frames`` in the steady state), so a tree is
        known as clutter from ``clutter_frames / 5`` frames (10 s / 5 = 2 s) on.
        """
        if not self._clutter_on or self._in_early:
            return
        self.clutter *= self._clutter_decay
        if cells is not None:
            self.clutter.ravel()[cells] += 1.0  # once per cell (buffered fancy-index add)
        self._clutter_n += 1
        nc = self.config.clutter_frames
        if 5 * self._clutter_n >= nc:
            full = (1.0 - float(self._clutter_decay) ** self._clutter_n) / (
                1.0 - float(self._clutter_decay))
            self._clutter_limit = self.config.clutter_fraction * full

    def is_clutter(self, u_px: float, v_px: float) -> bool:
        """Whether full-resolution pixel (u, v) lies in a static-clutter cell (see
        ``DetectConfig.clutter_frames``)."""
        c = self._cell * self.s
        gy, gx = int(v_px) // c, int(u_px) // c
        gh, gw = self.clutter.shape
        return 0 <= gy < gh and 0 <= gx < gw and self.clutter[gy, gx] >= self._clutter_limit

    def _box_clutter(self, wx0: int, wy0: int, wx1: int, wy1: int) -> bool:
        """Whether the changed work box [wx0, wx1) x [wy0, wy1) lies in static clutter: at
        least half of its grid cells that changed in the last ``clutter_frames`` frames are
        static-clutter cells (a swaying tree, whose trunk and crown also fill the box)."""
        if not self._clutter_on:
            return False
        g = self._cell
        cells = self.clutter[wy0 // g:(wy1 - 1) // g + 1, wx0 // g:(wx1 - 1) // g + 1]
        recent = np.count_nonzero(cells >= 1.0)
        return recent > 0 and 2 * np.count_nonzero(cells >= self._clutter_limit) >= recent

    def _cut_is_clutter(self, sel: np.ndarray, X0: int, Y0: int) -> bool:
        """Whether the object pixels ``sel`` (an ROI at full-resolution X0, Y0) that lie on
        the ROI's border are mostly in static-clutter cells: what the border cut off is then
        a tree or the skyline, and a wider search would only measure more of it."""
        if not self._clutter_on:
            return False
        hh, ww = sel.shape
        ys = [np.flatnonzero(sel[:, 0]), np.flatnonzero(sel[:, -1]),
              np.zeros(np.count_nonzero(sel[0]), np.intp),
              np.full(np.count_nonzero(sel[-1]), hh - 1)]
        xs = [np.zeros(ys[0].size, np.intp), np.full(ys[1].size, ww - 1),
              np.flatnonzero(sel[0]), np.flatnonzero(sel[-1])]
        c = self._cell * self.s
        gy = (Y0 + np.concatenate(ys)) // c
        gx = (X0 + np.concatenate(xs)) // c
        gh, gw = self.clutter.shape
        np.minimum(gy, gh - 1, out=gy)
        np.minimum(gx, gw - 1, out=gx)
        v = self.clutter[gy, gx]
        return v.size > 0 and 2 * np.count_nonzero(v >= self._clutter_limit) > v.size

    def _region_clutter(self, k: int) -> tuple[bool, bool]:
        """(large, mostly clutter) of this frame's changed region ``k`` (of :meth:`_group`):
        more than ``hold_max_area_px`` changed work pixels (the size guard: a distant slow
        aircraft, whose cells can reach the clutter limit, is smaller), and at least half of
        them in static-clutter cells."""
        n_px, n_clutter = self._regions[0][k], self._regions[1][k]
        return n_px > self.config.hold_max_area_px, 2 * n_clutter >= n_px

    def _clean_parts(self, k: int) -> list[tuple[int, int, int, int]]:
        """Work boxes (x0, y0, x1, y1) of the changed pixels of region ``k`` that lie outside
        static-clutter cells, joined as :meth:`_group` joins them (touching ``join_px``
        cells), with at least ``min_diff_px`` pixels each."""
        counts, _, starts, xs, ys, dirty = self._regions
        i0 = starts[k]
        sl = slice(i0, i0 + counts[k])
        clean = ~dirty[sl]
        if np.count_nonzero(clean) < self.config.min_diff_px:
            return []
        px, py = xs[sl][clean], ys[sl][clean]
        g = self._cell
        cx, cy = px // g, py // g
        gx0, gy0 = int(cx.min()), int(cy.min())
        grid = np.zeros((int(cy.max()) - gy0 + 1, int(cx.max()) - gx0 + 1), np.uint8)
        grid[cy - gy0, cx - gx0] = 255
        n, labels = cv2.connectedComponents(grid, connectivity=8, ltype=cv2.CV_32S)
        lab = labels[cy - gy0, cx - gx0]
        out = []
        for j in range(1, n):
            sel = lab == j
            if np.count_nonzero(sel) >= self.config.min_diff_px:
                qx, qy = px[sel], py[sel]
                out.append((int(qx.min()), int(qy.min()), int(qx.max()) + 1, int(qy.max()) + 1))
        # larger parts first, as in _detect
        out.sort(key=lambda b: -(b[2] - b[0]) * (b[3] - b[1]))
        return out

    def _cells_of(self, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The ``join_px`` grid cells of the work pixels ``pts`` (N, 2) [x, y]: their flat
        indices into the grid (and the clutter map), their columns and rows (N,) each."""
        c = pts // self._cell
        cx, cy = c[:, 0], c[:, 1]
        return cy * self._grid.shape[1] + cx, cx, cy

    @staticmethod
    def _cell_labels(cx: np.ndarray, cy: np.ndarray) -> np.ndarray:
        """8-connected component labels (N,) of the grid cells (cx, cy) (N >= 1), as
        ``cv2.connectedComponents`` of the whole grid numbers them.

        Labelled on the cells' bounding window only (the grid is sparse: ~100 us a call for
        the whole 160 x 160 grid of a 960 px frame against a few us); the window starts at
        an even row and column, so that OpenCV's 2 x 2 block scan (Spaghetti / BBDT) meets
        the components in the same order, hence with the same numbers, as on the whole grid
        (tests/test_detect_perframe.py checks this on random grids).
        """
        gx0, gy0 = int(cx.min()) & ~1, int(cy.min()) & ~1
        ww = int(cx.max()) + 1 - gx0
        flat = (cy - gy0) * ww + (cx - gx0)
        win = np.zeros((int(cy.max()) + 1 - gy0, ww), np.uint8)
        win.ravel()[flat] = 255
        _, labels = cv2.connectedComponents(win, connectivity=8, ltype=cv2.CV_32S)
        return labels.ravel().take(flat)

    def _overload_factor(self, dr: np.ndarray, br: np.ndarray, T: float) -> float | None:
        """The threshold factor (of ``OVERLOAD_FACTORS``) for a frame whose difference ``dr``
        (work ROI) has more than ``max_blobs_per_frame`` changed regions at ``T``: the lowest
        whose count is within the limit and falls by less than ``OVERLOAD_KNEE`` at the next
        factor, else the highest within the limit; None when none is (the frame is skipped).
        ``br`` is the binary buffer (overwritten); the clutter map is not touched."""
        limit = self.config.max_blobs_per_frame
        prev = None
        for f in OVERLOAD_FACTORS:
            cv2.threshold(dr, math.ceil(f * T) - 1, 255, cv2.THRESH_BINARY, dst=br)
            pts = self._nonzero(br)
            n = 0 if pts is None else self._count_regions(pts)
            if prev is not None and prev[1] <= limit and n >= OVERLOAD_KNEE * prev[1]:
                return prev[0]
            prev = (f, n)
        return prev[0] if prev[1] <= limit else None

    def _label_regions(self, pts: np.ndarray):
        """Cell index of each changed pixel ``pts`` and :func:`label_boxes` of their cells'
        8-connected regions (order, starts, counts, xs, ys, x0, y0, x1, y1)."""
        ci, cx, cy = self._cells_of(pts)
        return ci, label_boxes(pts, self._cell_labels(cx, cy))

    def _count_regions(self, pts: np.ndarray) -> int:
        """How many regions :meth:`_group` would make of the changed pixels ``pts``."""
        return int(np.count_nonzero(self._label_regions(pts)[1][2] >= self.config.min_diff_px))

    def _group(self, pts: np.ndarray, max_blobs: int | None = None) -> list[list[int]] | None:
        """Join above-threshold pixels (N, 2) [x, y] into blobs; returns the lists x0, y0,
        x1, y1 (M each) of their boxes (x1, y1 exclusive), or None (and the clutter map
        left as it was) when there are more than ``max_blobs`` of them.

        Pixels are binned into cells of ``join_px``; cells that touch (8-connectivity) form
        one blob (the paper's dilation, done on a grid ``join_px`` times smaller). Blobs with
        fewer than ``min_diff_px`` pixels are dropped here, before any per-blob work.
        """
        ci, (order, starts, counts, xs, ys, x0, y0, x1, y1) = self._label_regions(pts)
        keep = counts >= self.config.min_diff_px
        if max_blobs is not None and np.count_nonzero(keep) > max_blobs:
            return None
        self._clutter_update(ci)
        # per kept region: changed pixels, those in static-clutter cells (this frame counted),
        # first pixel in the label-sorted xs, ys; per pixel: not clean (CLEAN_FRACTION); for
        # :meth:`_region_clutter` and :meth:`_clean_parts`
        if self._clutter_on and math.isfinite(self._clutter_limit):
            cv = self.clutter.ravel().take(ci)[order]
            inc = cv >= self._clutter_limit
            self._regions = (counts[keep].tolist(),
                             np.add.reduceat(inc.astype(np.intp), starts)[keep].tolist(),
                             starts[keep].tolist(), xs, ys,
                             cv >= CLEAN_FRACTION * self._clutter_limit)
        else:
            self._regions = None
        if keep.all():
            return [x0.tolist(), y0.tolist(), x1.tolist(), y1.tolist()]
        return [x0[keep].tolist(), y0[keep].tolist(), x1[keep].tolist(), y1[keep].tolist()]

    def _measure(self, gray, d, wx0, wy0, wx1, wy1, T, s) -> Blob | None:
        """Barycentre of the object in the current frame around work box [wx0, wx1) x ...

        The region of interest is the changed box grown by its own size (at least
        ``MIN_GROW_PX``, at most ``MAX_GROW_PX``), so that an object whose difference image
        shows only its moving edges (slow or large objects) is measured whole. The local sky
        is a plane fitted to the ROI's border band; object pixels are the connected pieces of
        ``|frame - sky| > thr`` that reach into the changed box.
        """
        cfg = self.config
        x0, y0, x1, y1 = wx0 * s, wy0 * s, wx1 * s, wy1 * s
        H, W = self.shape
        g = _grow_px(x0, y0, x1, y1, *self._grow)
        for _attempt in range(2):
            X0, Y0 = max(0, x0 - g), max(0, y0 - g)
            X1, Y1 = min(W, x1 + g), min(H, y1 + g)
            res = self._object(gray, X0, Y0, X1, Y1, x0, y0, x1, y1)
            if res is None:
                return None
            obj, a, touches, sky_sigma, allowed, sky, thr = res
            if not touches or g >= self._grow_wide:
                break
            # what the ROI border cut off is a tree or the skyline (static clutter): looking
            # wider would measure more of it at ~10x the cost (73 % of the time in clutter).
            # Not for objects of a distant aircraft's size: a slow one keeps its cells
            # changing as a tree does (the head-on jet on atsugi reaches the limit)
            if (np.count_nonzero(obj) > cfg.hold_max_area_px
                    and (self._box_clutter(wx0, wy0, wx1, wy1)
                         or self._cut_is_clutter(obj, X0, Y0))):
                break
            g = self._grow_wide  # the object reaches the ROI border: look wider once
        area = int(np.count_nonzero(obj))
        if (self._static_refs is not None and area > cfg.hold_max_area_px
                and (touches or not self._unmasked(X0, Y0, X1, Y1))
                and not self._box_clutter(wx0, wy0, wx1, wy1)):
            obj = self._static_cut(obj, sky, thr, X0, Y0, max(2, cfg.min_area_px), d, T)
            area = int(np.count_nonzero(obj))
        if cfg.static_gap_px > 0 and cfg.hold_max_area_px < area <= cfg.max_area_px:
            # an extended object joined to static structure (a wing over a building's edge):
            # only the part near this frame's changed pixels is the object (the size limit
            # still applies to the whole: what exceeds it is clutter, not trimmed into range)
            obj = self._moving_part(obj, d, X0, Y0, T, s, max(2, cfg.min_area_px),
                                    cfg.static_gap_px)
            area = int(np.count_nonzero(obj))
        if area < max(1, cfg.min_area_px) or area > cfg.max_area_px:
            return None
        # object pixels in row-major order, as np.nonzero gives them (~5x faster)
        pts = cv2.findNonZero(obj.view(np.uint8)).reshape(-1, 2)
        xs, ys = pts[:, 0], pts[:, 1]
        # a[ys, xs] as one look-up of flat indices (``a`` is a contiguous ROI image)
        a_obj = a.ravel().take(ys * a.shape[1] + xs)
        a_peak = float(a_obj.max())
        wgt = _coverage_weights(a_obj, a_peak)
        sw = float(wgt.sum())
        u = X0 + float((xs * wgt).sum()) / sw
        v = Y0 + float((ys * wgt).sum()) / sw
        # the object pixels' bounding box (the same ints as their min / max)
        bx0, by0, bw, bh = cv2.boundingRect(pts)
        bx1, by1 = bx0 + bw - 1, by0 + bh - 1
        dd = d[wy0:wy1, wx0:wx1]
        # the mean of the changed levels (d >= ceil(T) >= 1): their sum (exact: integers, in
        # float64 as np.mean's) over their count, from the levels kept by THRESH_TOZERO
        Tc = math.ceil(T)
        kept = cv2.threshold(dd, Tc - 1, 0, cv2.THRESH_TOZERO)[1]
        nsel = cv2.countNonZero(kept)
        if nsel:
            contrast = cv2.sumElems(kept)[0] / nsel
        else:
            contrast = float(dd.max())
        occ = self._occlusion(obj, allowed, d, X0, Y0, T, s, bx0, by0, bx1, by1)
        # a large object's pixels, for the regions inside its box (_covers)
        pix = ((X0 + bx0, Y0 + by0, obj[by0:by1 + 1, bx0:bx1 + 1].astype(bool))
               if area > cfg.hold_max_area_px else None)
        return Blob(u, v, X0 + bx0, Y0 + by0, bw, bh, float(area), contrast,
                    float(sky_sigma), a_peak, occ, pix)

    def _object(self, gray, X0, Y0, X1, Y1, x0, y0, x1, y1):
        cfg = self.config
        g8 = gray[Y0:Y1, X0:X1]
        mv = self.mask[Y0:Y1, X0:X1]
        hh, ww = g8.shape
        cur = g8.astype(np.float32)
        _, _, bA, bAtA, bflat = _band(hh, ww)
        # the usual case: no masked pixel in the ROI (then every mask test below is true)
        full = self._unmasked(X0, Y0, X1, Y1)
        inside = None if full else mv.take(bflat) > 0
        if full or np.count_nonzero(inside) == len(bflat):  # the whole band is unmasked
            flat, A, AtA = bflat, bA, bAtA
        elif np.count_nonzero(inside) >= 6:
            flat, A = bflat[inside], bA[inside]
            AtA = None
        else:
            ring = (mv > 0) & ~self._inner(hh, ww, X0, Y0, x0, y0, x1, y1)
            if ring.sum() < 6:
                return None
            flat = np.flatnonzero(ring)  # row-major, as np.nonzero
            ys, xs = np.divmod(flat, ww)
            A = np.stack([np.ones(len(xs)), xs, ys], 1).astype(np.float64)
            AtA = None
        # grey levels in float64 (the same values as float32, exactly; the fit and
        # residuals are float64 either way, without the mixed-type casts)
        vals = cur.take(flat).astype(np.float64)
        # local sky: least-squares plane on the ring, once refitted without outliers
        coef = _plane(A, vals, AtA)
        r = vals - A @ coef
        dev = np.abs(r - _median(r))
        sigma = max(0.5, 1.4826 * _median(dev))
        ok = dev <= 3 * sigma
        if 6 <= np.count_nonzero(ok) < len(r):
            A, vals = A[ok], vals[ok]
            coef = _plane(A, vals)
            r = vals - A @ coef
            # medians of multisets: r and |r - m| partitioned in place (no copies)
            m = _median_inplace(r)
            sigma = max(0.5, 1.4826 * _median_inplace(np.abs(r - m)))
        # the plane in float64 (row + column terms, as (c0 + c1 x) + c2 y), rounded once to
        # float32 on output; then |cur - sky| in one OpenCV pass (same float32 arithmetic)
        xr = _ARANGE_F32[:ww] if ww <= _ARANGE_F32.size else np.arange(ww, dtype=np.float32)
        yr = _ARANGE_F32[:hh] if hh <= _ARANGE_F32.size else np.arange(hh, dtype=np.float32)
        row = coef[0] + coef[1] * xr
        col = coef[2] * yr
        thr = max(cfg.object_k_sigma * sigma, 0.5 * cfg.min_threshold)
        # the peak test first, on the changed box alone (the same float32 values as the whole
        # ROI's): a ghost or a faint change (~40 % of the regions in clutter) stops here
        bx0, by0, bx1, by1 = x0 - X0, y0 - Y0, x1 - X0, y1 - Y0
        sky_b = np.empty((by1 - by0, bx1 - bx0), np.float32)
        np.add(row[None, bx0:bx1], col[by0:by1, None], out=sky_b, casting="unsafe")
        a_b = cv2.absdiff(cur[by0:by1, bx0:bx1], sky_b)
        # at least one pixel at 1.5x the noise threshold (4.5 sigma)
        if full:  # the largest |frame - sky| is the peak (thr >= 0: the test is the same)
            peak = float(a_b.max())
        else:
            allowed_b = (a_b > thr) & (mv[by0:by1, bx0:bx1] > 0)
            peak = float(a_b[allowed_b].max()) if allowed_b.any() else 0.0
        if peak <= 1.5 * thr:
            return None
        sky = np.empty((hh, ww), np.float32)
        np.add(row[None, :], col[:, None], out=sky, casting="unsafe")
        a = cv2.absdiff(cur, sky)
        # seed: pixels above half the object's peak contrast (in the changed box), so that
        # cloud texture next to a contrasty aircraft does not join it; then grow the seed by
        # one pixel into the pixels above the noise threshold (the soft, partly covered edge)
        if full:
            allowed = a > thr
            seed = (a > max(thr, 0.5 * peak)).view(np.uint8)
        else:
            m = mv > 0
            allowed = (a > thr) & m
            seed = ((a > max(thr, 0.5 * peak)) & m).view(np.uint8)
        # 16-bit labels where they cannot overflow (an h x w image has at most
        # ceil(h/2) ceil(w/2) 8-connected pieces): cheaper look-ups and histograms
        small = ((hh + 1) // 2) * ((ww + 1) // 2) < 65535
        ltype = cv2.CV_16U if small else cv2.CV_32S
        n, lab = cv2.connectedComponents(seed, connectivity=8, ltype=ltype)
        # the peak pixel lies in the box and in the seed (peak > 1.5 thr > 0), so its piece
        # reaches into the box: one piece (n == 2, the usual case) is the whole seed
        if n > 2:
            lut = np.zeros(n, np.uint8)
            lut[lab[by0:by1, bx0:bx1].ravel()] = 1  # the seed pieces that reach into the box
            lut[0] = 0
        # every seed piece reaches into the box (the usual case): dilate the seed itself
        # (0/1 images: the dilation is 0/1 too, viewed as bool without a compare pass)
        grown = cv2.dilate(seed if n == 2 or lut[1:].all() else np.take(lut, lab),
                           _K3).view(bool)
        obj = (grown & allowed).view(np.uint8)
        min_px = max(2, cfg.min_area_px)
        if n == 2:
            # one seed piece: grown by one pixel within ``allowed`` (which contains the seed)
            # it stays one 8-connected piece, so no second labelling is needed
            if np.count_nonzero(obj) < min_px:
                return None
            sel = obj.view(bool)
        else:
            # the pieces of at least min_px pixels (areas from a histogram of the labels:
            # ~1/4 the cost of connectedComponentsWithStats, which also computes centroids)
            n, lab = cv2.connectedComponents(obj, connectivity=8, ltype=ltype)
            area = _label_areas(lab, n, small)
            lut = area >= min_px
            lut[0] = False
            if not lut.any():
                return None
            # all pieces kept (the usual case): the object is ``obj`` as it is
            sel = obj.view(bool) if lut[1:].all() else np.take(lut, lab)
        # a kept piece touches an ROI side iff one of its pixels lies on that side
        touches = bool((X0 > 0 and sel[:, 0].any()) or (Y0 > 0 and sel[0].any())
                       or (X1 < self.shape[1] and sel[:, -1].any())
                       or (Y1 < self.shape[0] and sel[-1].any()))
        return sel, a, touches, sigma, allowed, sky, thr

    def _occlusion(self, obj, allowed, d, X0, Y0, T, s, bx0, by0, bx1, by1) -> float:
        """Fraction of the ``OCC_RING_PX`` outer ring of object ``obj`` (bool ROI at
        full-resolution X0, Y0; its bbox [bx0, bx1] x [by0, by1] in the ROI) that is static
        structure: masked out, cut by the ROI border, or differing from the sky plane
        (``allowed``: ``_object``'s unmasked ``|frame - sky| > thr`` of the ROI) without a
        changed pixel of ``d`` within ``OCC_NEAR_PX``.

        Seen from the ground, static structure (a tree, a building, the skyline, the mask's
        edge) stands in front of an aircraft: a moving object that touches it is probably
        partly hidden, and its centroid is not the aircraft's.
        """
        r = OCC_RING_PX
        hh, ww = obj.shape
        H, W = self.shape
        qx0, qy0 = max(0, bx0 - r), max(0, by0 - r)
        qx1, qy1 = min(ww, bx1 + r + 1), min(hh, by1 + r + 1)
        o = obj[qy0:qy1, qx0:qx1].view(np.uint8)
        # the ring beyond the ROI's sides that are not the image's (the ROI border cut the
        # object there): a zero margin of that width, dilated with the window in one pass
        pl = max(0, min(r - bx0, X0))
        pt = max(0, min(r - by0, Y0))
        pr = max(0, min(bx1 + r + 1 - ww, W - X0 - ww))
        pb = max(0, min(by1 + r + 1 - hh, H - Y0 - hh))
        cut = 0
        if pl or pt or pr or pb:
            big = cv2.copyMakeBorder(o, pt, pb, pl, pr, cv2.BORDER_CONSTANT, value=0)
            bring = cv2.dilate(big, _K5) > big
            ring = bring[pt:pt + o.shape[0], pl:pl + o.shape[1]]
            n = int(np.count_nonzero(ring))
            if n == 0:
                return 0.0
            cut = int(np.count_nonzero(bring)) - n
            ring = ring.copy()
        else:
            ring = cv2.dilate(o, _K5) > o
            n = int(np.count_nonzero(ring))
            if n == 0:
                return 0.0
        FX0, FY0 = X0 + qx0, Y0 + qy0
        qh, qw = o.shape
        k = 0
        if not self._unmasked(FX0, FY0, FX0 + qw, FY0 + qh):
            masked = ring & (self.mask[FY0:FY0 + qh, FX0:FX0 + qw] == 0)
            k = int(np.count_nonzero(masked))
            ring &= ~masked
        # non-sky ring pixels (usually none: a free blob's ring is sky) ...
        pts = cv2.findNonZero((ring & allowed[qy0:qy1, qx0:qx1]).view(np.uint8))
        if pts is not None:
            # ... that are static: no changed pixel of the difference (work resolution)
            # within OCC_NEAR_PX (floor division is monotonic: the window of their work
            # pixels is the work window of their bounding box)
            rw = -(-OCC_NEAR_PX // s)
            Hw, Ww = d.shape
            bx, by, bw, bh = cv2.boundingRect(pts)
            wy0, wx0 = max(0, (FY0 + by) // s - rw), max(0, (FX0 + bx) // s - rw)
            wy1 = min(Hw, (FY0 + by + bh - 1) // s + rw + 1)
            wx1 = min(Ww, (FX0 + bx + bw - 1) // s + rw + 1)
            ch = (d[wy0:wy1, wx0:wx1] >= np.ceil(T)).view(np.uint8)
            if rw > 0:
                ch = cv2.dilate(ch, _square(2 * rw + 1))
            w = (pts.reshape(-1, 2) + (FX0, FY0)) // s
            w -= (wx0, wy0)
            # ch[w[:, 1], w[:, 0]] as one look-up of flat indices (ch is contiguous)
            ch = np.ascontiguousarray(ch)
            k += len(w) - int(np.count_nonzero(ch.ravel().take(w[:, 1] * ch.shape[1] + w[:, 0])))
        return min(1.0, (k + cut) / (n + cut))

    def _static_cut(self, obj, sky, thr, X0, Y0, min_px, d, T):
        """Object ``obj`` (bool ROI at full-resolution X0, Y0; ``sky`` its sky plane, float32;
        ``thr`` the object threshold) without the static structure joined to it
        (``DetectConfig.structure_cut``).

        A tree, a roof or a treeline that the aircraft passes differs from the sky plane as
        much as the aircraft does, so the object test takes it in, and its pixels drag the
        centroid (14-18 px at 200 m on atsugi site B). Unlike the aircraft it looks the same
        in the lag references: a work pixel is static where the current work frame differs
        from both the short and the long lag reference by at most ``thr`` and both differ
        from the sky plane by more than ``thr`` (a moving object's place held sky then).
        Static pieces of ``obj`` that reach the ROI's border or touch a masked pixel (the
        structure goes on beyond the object: not the still core of a slow object) are
        removed; ``obj`` is returned as it is when fewer than ``min_px`` pixels would be
        left. Then the swaying parts of the same structure that the cut left
        (:meth:`_drop_held_pieces`; ``d``, ``T``: the work-resolution difference and its
        threshold, which mark the moving part). Of what is left: when its largest piece
        holds under ``CUT_MIN_PIECE_FRACTION`` of ``obj`` (crumbs) an empty object is
        returned; when it lies mostly where both references held non-sky (nothing new: a
        hovering helicopter is static too), ``obj`` as it is. The caller measures only
        objects larger than ``hold_max_area_px`` outside static clutter this way (a swaying
        tree's own blob is left as it is).
        """
        cur_w, ref_s, ref_l = self._static_refs
        s = self.s
        hh, ww = obj.shape
        win = _work_window(X0, Y0, hh, ww, cur_w.shape, s)
        c = cur_w[win].astype(np.float32)
        # the sky plane at the work pixels (the full-resolution plane at their first pixel,
        # within half a pixel's gradient of their mean; the work window may start before
        # the ROI)
        ys = np.clip(np.arange(c.shape[0]) * s + (win[0].start * s - Y0), 0, hh - 1)
        xs = np.clip(np.arange(c.shape[1]) * s + (win[1].start * s - X0), 0, ww - 1)
        sk = sky[np.ix_(ys, xs)]
        static = np.ones(c.shape, bool)
        held = np.ones(c.shape, bool)
        for ref in (ref_s, ref_l):
            r = ref[win].astype(np.float32)
            not_sky = np.abs(r - sk) > thr
            held &= not_sky
            static &= (np.abs(c - r) <= thr) & not_sky
        if not static.any():
            return obj
        cand = (_roi_from_work(static, win, X0, Y0, hh, ww, s) & obj).view(np.uint8)
        if not cand.any():
            return obj
        n, lab = cv2.connectedComponents(cand, connectivity=8)
        # pieces that reach the ROI's border or touch a masked pixel
        edge = np.zeros(n, bool)
        edge[lab[0]] = edge[lab[-1]] = edge[lab[:, 0]] = edge[lab[:, -1]] = True
        if not self._unmasked(X0, Y0, X0 + ww, Y0 + hh):
            near_mask = cv2.dilate((self.mask[Y0:Y0 + hh, X0:X0 + ww] == 0).view(np.uint8),
                                   _K3).view(bool)
            edge[lab[near_mask]] = True
        edge[0] = False
        if not edge.any():
            return obj
        removed = np.take(edge, lab)
        keep = obj & ~removed
        if np.count_nonzero(keep) < min_px:
            return obj
        # d is a work image like cur_w: the same window
        changed = _roi_from_work(d[win] >= np.ceil(T), win, X0, Y0, hh, ww, s)
        held_roi = _roi_from_work(held, win, X0, Y0, hh, ww, s)
        kept = self._drop_held_pieces(keep, removed, held_roi, changed)
        if np.count_nonzero(kept) < min_px:
            kept = keep
        # crumbs: an aircraft mostly hidden behind the structure leaves scattered pieces of
        # the structure's swaying edge, whose centroid is no object's (10-20 px beside the
        # visible part of a jet sinking behind a tree block): nothing is measured here
        n, lab = cv2.connectedComponents(kept.view(np.uint8), connectivity=8)
        largest = int(np.bincount(lab.ravel(), minlength=n)[1:].max()) if n > 1 else 0
        if largest < CUT_MIN_PIECE_FRACTION * np.count_nonzero(obj):
            return np.zeros_like(obj)
        # what is left was there before (mostly where both lag references held something
        # other than sky): a hovering helicopter is static too, and the cut would leave the
        # swaying crown beside it. The object stays as it was
        if 2 * np.count_nonzero(kept & held_roi) > np.count_nonzero(kept):
            return obj
        return kept

    @staticmethod
    def _drop_held_pieces(keep, removed, held, changed):
        """``keep`` (bool ROI, the object after the structure cut) without the pieces left
        of the same structure.

        A piece within 3 px of the ``removed`` structure goes when most of it lies where
        both lag references held something other than sky (``held``; a tree's swaying
        crown fails the static test pixel by pixel, but it was there before the aircraft
        came), or when it is under a tenth of the largest piece (a rim). The piece with
        the most ``changed`` pixels stays. When that piece is held too (a slow aircraft
        held its own place in the references), so does any piece that changed at least
        half as densely; when it is free, a held piece goes however densely it sways (a
        crown beside a hovering helicopter). Nothing is dropped when every piece would
        be.
        """
        n, lab = cv2.connectedComponents(keep.view(np.uint8), connectivity=8)
        if n <= 2:
            return keep
        near = cv2.dilate(removed.view(np.uint8), _K7).view(bool)
        touch = np.zeros(n, bool)
        touch[lab[near & keep]] = True
        area = np.bincount(lab.ravel(), minlength=n)
        in_held = np.bincount(lab[held], minlength=n)
        area[0] = 0
        drop = touch & ((2 * in_held > area) | (10 * area < area.max()))
        n_ch = np.bincount(lab[changed & keep], minlength=n)
        n_ch[0] = 0
        top = int(np.argmax(n_ch))
        if n_ch[top] > 0:
            if 2 * in_held[top] > area[top]:
                # the most changed piece was there before too: a slow aircraft that held
                # its own place; pieces that changed as densely may be more of it
                dens = n_ch / np.maximum(area, 1)
                drop &= 2 * dens < dens[top]
            # (else the aircraft is the free piece: structure stands in front of it, so a
            # held piece, however densely it sways, is the structure's)
            drop[top] = False
        drop[0] = False
        if not drop.any() or drop[1:].all():
            return keep
        return keep & ~np.take(drop, lab)

    @staticmethod
    def _inner(hh, ww, X0, Y0, x0, y0, x1, y1):
        inner = np.zeros((hh, ww), bool)
        inner[y0 - Y0:y1 - Y0, x0 - X0:x1 - X0] = True
        return inner

    @staticmethod
    def _moving_part(obj, d, X0, Y0, T, s, min_px, gap_px):
        """The pixels of object ``obj`` (bool ROI at full-resolution X0, Y0) within
        ``gap_px`` (full resolution) of a changed pixel of the difference ``d`` (work resolution,
        scale ``s``, ``d >= ceil(T)``); ``obj`` itself when fewer than ``min_px`` are.

        A static dark structure inside the sky mask (a building or mast above the skyline)
        joins the object whose wing passes over it: it differs from the sky plane as much as
        the aircraft does, so the object test alone takes it in, and its pixels drag the
        centroid (18-40 px on the atsugi roll-out at site B). It does not change between the
        frame and its reference, while the moving object's pixels do (or lie within a few
        pixels of its changing edges).
        """
        hh, ww = obj.shape
        win = _work_window(X0, Y0, hh, ww, d.shape, s)
        ch = (d[win] >= np.ceil(T)).view(np.uint8)
        r = max(1, int(-(-gap_px // s)))
        ch = cv2.dilate(ch, np.ones((2 * r + 1, 2 * r + 1), np.uint8))
        keep = obj & _roi_from_work(ch, win, X0, Y0, hh, ww, s)
        return keep if np.count_nonzero(keep) >= min_px else obj
