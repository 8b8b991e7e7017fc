"""Lag ghosts rejected before the sky fit (FrameDetector._flat_now), and the per-blob measure's
cheaper arithmetic (flat look-ups, bounding box, contrast, in-place medians) equal to the
plain numpy forms."""

import cv2
import numpy as np
import pytest

import skyfix.detect.core as core
from skyfix.detect.config import DetectConfig
from skyfix.detect.core import FrameDetector, _median, _median_inplace

W = H = 320


def _mask():
    m = np.zeros((H, W), np.uint8)
    cv2.circle(m, (W // 2, H // 2), 150, 255, -1)
    return m


def _sky(rng, sigma=1.2):
    y = np.mgrid[0:H, 0:W][0]
    return 150.0 + 0.05 * y + rng.normal(0, sigma, (H, W))


def _u8(img):
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def _spot(img, u, v, a, r=1.7):
    y, x = np.mgrid[0:H, 0:W]
    img += a * np.exp(-((x - u) ** 2 + (y - v) ** 2) / (2 * r ** 2))


def _work(det, gray):
    return cv2.resize(gray, det.work_shape[::-1], interpolation=cv2.INTER_AREA)


def test_flat_now_rejects_plain_sky_and_keeps_objects_there():
    det = FrameDetector(_mask(), DetectConfig())
    rng = np.random.default_rng(1)
    T = 10.0
    box = (70, 60, 76, 64)  # work px [x0, x1) x [y0, y1); full-res 140-152 x 120-128
    sky = _sky(rng)
    g = _u8(sky)
    assert det._flat_now(g, _work(det, g), *box, T)           # the ghost: plain sky now
    obj = sky.copy()
    _spot(obj, 146.0, 124.0, -40.0)                          # the object is there now
    g = _u8(obj)
    assert not det._flat_now(g, _work(det, g), *box, T)
    # an object outside the box but inside the region the measure looks at (it may reach
    # into the box): not flat either
    obj = sky.copy()
    _spot(obj, 158.0, 124.0, -40.0)
    g = _u8(obj)
    assert not det._flat_now(g, _work(det, g), *box, T)
    # a 2 px object split between work pixels: faint at work scale (the 2x2 means dilute
    # it below GHOST_FRACTION * T), plain at full resolution: the full-resolution guard
    g = _u8(sky)
    g[123, 145] -= 14
    g[124, 146] -= 14
    small = _work(det, g)
    roi = small[57:67, 67:79].astype(float)  # the box grown by 3 work px (6 full-res px)
    border = np.concatenate([roi[:2].ravel(), roi[-2:].ravel(), roi[2:-2, :2].ravel(),
                             roi[2:-2, -2:].ravel()])
    assert np.abs(roi - np.median(border)).max() < core.GHOST_FRACTION * T - 0.5  # faint
    assert not det._flat_now(g, small, *box, T)
    # a bright sky gradient across the region is not flat (measured as before)
    y, x = np.mgrid[0:H, 0:W]
    g = _u8(sky + 0.6 * x)
    assert not det._flat_now(g, _work(det, g), *box, T)


def _frames(n, seed=5):
    """A fast spot (its 30-frame lag ghost far from it), a slow one, sky noise."""
    rng = np.random.default_rng(seed)
    for i in range(n):
        img = _sky(rng)
        _spot(img, 60.0 + 2.2 * i, 90.0 + 1.1 * i, -45.0)
        _spot(img, 200.0 + 0.05 * i, 210.0 + 0.03 * i, -35.0)
        yield _u8(img)


def _run(frames, frac, mode="lag"):
    saved = core.GHOST_FRACTION
    core.GHOST_FRACTION = frac
    try:
        det = FrameDetector(_mask(), DetectConfig(mode=mode))
        out = []
        for i, img in enumerate(frames):
            for k, blobs in det.process_delayed(img, i):
                out.append((k, [tuple(vars(b).values()) for b in blobs]))
        for k, blobs in det.flush_delayed():
            out.append((k, [tuple(vars(b).values()) for b in blobs]))
        return out, det
    finally:
        core.GHOST_FRACTION = saved


@pytest.mark.parametrize("mode", ["lag", "diff"])
def test_ghost_test_drops_only_regions_the_measure_rejects(mode):
    frames = list(_frames(120))
    with_test, det = _run(frames, core.GHOST_FRACTION, mode)
    without, det0 = _run(frames, 0.0, mode)
    assert with_test == without          # the same blobs, to the bit
    assert det0.ghost_regions == 0
    if mode == "lag":                    # the fast spot's ghost, in most frames
        assert det.ghost_regions >= 60
    found = sum(len(b) for _, b in with_test)
    # both spots in most of the 120 frames (lag); the fast one (diff: the slow one does not
    # change from frame to frame)
    assert found >= (200 if mode == "lag" else 100)


def test_median_inplace_and_the_measure_s_look_ups_equal_the_numpy_forms():
    rng = np.random.default_rng(11)
    for n in (1, 2, 7, 100, 101):
        x = rng.normal(0, 3, n)
        assert _median_inplace(x.copy()) == _median(x) == float(np.median(x))
    # flat take == 2-D fancy index; boundingRect == min / max; THRESH_TOZERO sum / count
    # == np.mean of the changed levels
    a = rng.random((37, 53)).astype(np.float32)
    obj = (rng.random((37, 53)) > 0.7).astype(np.uint8)
    pts = cv2.findNonZero(obj).reshape(-1, 2)
    xs, ys = pts[:, 0], pts[:, 1]
    assert np.array_equal(a.ravel().take(ys * a.shape[1] + xs), a[ys, xs])
    bx, by, bw, bh = cv2.boundingRect(pts)
    assert (bx, by, bx + bw - 1, by + bh - 1) == (xs.min(), ys.min(), xs.max(), ys.max())
    d = rng.integers(0, 40, (60, 80)).astype(np.uint8)
    dd = d[5:31, 7:50]  # a strided view, as in _measure
    for T in (10.0, 12.3, 35.5):
        kept = cv2.threshold(dd, int(np.ceil(T)) - 1, 0, cv2.THRESH_TOZERO)[1]
        sel = dd >= np.ceil(T)
        assert cv2.countNonZero(kept) == np.count_nonzero(sel)
        assert cv2.sumElems(kept)[0] / cv2.countNonZero(kept) == \
            float(dd[sel].sum(dtype=np.float64)) / np.count_nonzero(sel)
