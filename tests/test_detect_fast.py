"""Per-blob fast path of the detector: equal to the straightforward measure, static-clutter
regions not measured while aircraft next to them are."""

import math

import cv2
import numpy as np
import pytest

from skyfix.detect.config import DetectConfig
from skyfix.detect.core import FrameDetector, _label_areas, _median, _plane, _band
from skyfix.errors import ConfigError

W = H = 320


def circle_mask(r=150):
    m = np.zeros((H, W), np.uint8)
    cv2.circle(m, (W // 2, H // 2), r, 255, -1)
    return m


def _object_reference(det, gray, X0, Y0, X1, Y1, x0, y0, x1, y1):
    """The measure as written before the fast path (sky on the whole ROI first, second
    labelling with connectedComponentsWithStats): the oracle for FrameDetector._object."""
    cfg = det.config
    cur = gray[Y0:Y1, X0:X1].astype(np.float32)
    m = det.mask[Y0:Y1, X0:X1] > 0
    hh, ww = cur.shape
    bys, bxs, bA, bAtA, _ = _band(hh, ww)
    inside = m[bys, bxs]
    n_ring = int(np.count_nonzero(inside))
    if n_ring == len(bys):
        ys, xs, A, AtA = bys, bxs, bA, bAtA
    elif n_ring >= 6:
        ys, xs, A, AtA = bys[inside], bxs[inside], bA[inside], None
    else:
        inner = np.zeros((hh, ww), bool)
        inner[y0 - Y0:y1 - Y0, x0 - X0:x1 - X0] = True
        ring = m & ~inner
        if ring.sum() < 6:
            return None
        ys, xs = np.nonzero(ring)
        A = np.stack([np.ones(len(xs)), xs, ys], 1).astype(np.float64)
        AtA = None
    vals = cur[ys, xs]
    coef = _plane(A, vals, AtA)
    r = vals - A @ coef
    med = _median(r)
    sigma = max(0.5, 1.4826 * _median(np.abs(r - med)))
    ok = np.abs(r - med) <= 3 * sigma
    if 6 <= ok.sum() < len(r):
        coef = _plane(A[ok], vals[ok])
        r = vals[ok] - A[ok] @ coef
        sigma = max(0.5, 1.4826 * _median(np.abs(r - _median(r))))
    row = coef[0] + coef[1] * np.arange(ww, dtype=np.float32)
    col = coef[2] * np.arange(hh, dtype=np.float32)
    sky = np.empty((hh, ww), np.float32)
    np.add(row[None, :], col[:, None], out=sky, casting="unsafe")
    a = cv2.absdiff(cur, sky)
    thr = max(cfg.object_k_sigma * sigma, 0.5 * cfg.min_threshold)
    allowed = (a > thr) & m
    bx0, by0, bx1, by1 = x0 - X0, y0 - Y0, x1 - X0, y1 - Y0
    box_a = np.where(allowed[by0:by1, bx0:bx1], a[by0:by1, bx0:bx1], 0.0)
    peak = float(box_a.max()) if box_a.size else 0.0
    if peak <= 1.5 * thr:
        return None
    seed = ((a > max(thr, 0.5 * peak)) & m).astype(np.uint8)
    n, lab = cv2.connectedComponents(seed, connectivity=8, ltype=cv2.CV_32S)
    lut = np.zeros(n, np.uint8)
    lut[np.unique(lab[by0:by1, bx0:bx1])] = 1
    lut[0] = 0
    if not lut.any():
        return None
    obj = ((cv2.dilate(lut[lab], np.ones((3, 3), np.uint8)) > 0) & allowed).astype(np.uint8)
    n, lab, st, _ = cv2.connectedComponentsWithStats(obj, connectivity=8, ltype=cv2.CV_32S)
    keep = st[:, cv2.CC_STAT_AREA] >= max(2, cfg.min_area_px)
    keep[0] = False
    if not keep.any():
        return None
    sel = keep[lab]
    touches = bool((X0 > 0 and sel[:, 0].any()) or (Y0 > 0 and sel[0].any())
                   or (X1 < det.shape[1] and sel[:, -1].any())
                   or (Y1 < det.shape[0] and sel[-1].any()))
    return sel, a, touches, sigma


def test_label_areas_equal_bincount_for_16_and_32_bit_labels():
    rng = np.random.default_rng(3)
    img = (cv2.GaussianBlur(rng.normal(0, 1, (97, 131)), (0, 0), 2) > 0.1).astype(np.uint8)
    for ltype, u16 in ((cv2.CV_16U, True), (cv2.CV_32S, False)):
        n, lab = cv2.connectedComponents(img, connectivity=8, ltype=ltype)
        assert n > 10
        ref = np.bincount(lab.ravel().astype(np.int64), minlength=n)
        assert np.array_equal(_label_areas(lab, n, u16), ref)
        assert _label_areas(lab, n, u16).sum() == img.size


def test_fast_object_measure_equals_the_straightforward_one():
    """Random scenes (blobs of many sizes and contrasts, split objects, faint ghosts, sky
    gradients, masked corners, ROIs cut by the image edge): the fast _object returns the same
    object pixels, contrast image, border flag and sky sigma as the reference, to the bit."""
    rng = np.random.default_rng(11)
    mask = circle_mask(140)
    mask[20:90, 200:300] = 0  # a polygon
    det = FrameDetector(mask, DetectConfig())
    y, x = np.mgrid[0:H, 0:W]
    n_found = n_none = n_multi = 0
    for t in range(300):
        img = 140.0 + rng.normal(0, rng.choice([0.7, 2.0, 4.0]), (H, W))
        img += rng.normal(0, 0.05) * x + rng.normal(0, 0.05) * y  # sky gradient
        cu, cv = rng.uniform(0, W), rng.uniform(0, H)
        for _ in range(int(rng.integers(0, 4))):  # object pieces near (cu, cv)
            u, v = cu + rng.normal(0, 6), cv + rng.normal(0, 6)
            a, b = rng.uniform(0.6, 12), rng.uniform(0.6, 8)
            img -= rng.uniform(3, 80) * (((x - u) / a) ** 2 + ((y - v) / b) ** 2 <= 1)
        gray = np.clip(img, 0, 255).astype(np.uint8)
        w, h = int(rng.integers(2, 60)), int(rng.integers(2, 60))
        x0 = int(np.clip(cu - w / 2, 0, W - w)) // 2 * 2
        y0 = int(np.clip(cv - h / 2, 0, H - h)) // 2 * 2
        x1, y1 = min(W, x0 + w), min(H, y0 + h)
        g = int(rng.choice([6, 12, 24, 64]))
        X0, Y0, X1, Y1 = max(0, x0 - g), max(0, y0 - g), min(W, x1 + g), min(H, y1 + g)
        ref = _object_reference(det, gray, X0, Y0, X1, Y1, x0, y0, x1, y1)
        got = det._object(gray, X0, Y0, X1, Y1, x0, y0, x1, y1)
        assert (ref is None) == (got is None), t
        if ref is None:
            n_none += 1
            continue
        n_found += 1
        n, _ = cv2.connectedComponents(ref[0].astype(np.uint8), connectivity=8)
        n_multi += n > 2
        assert np.array_equal(got[0], ref[0]), t
        assert np.array_equal(got[1], ref[1]) and got[2] == ref[2] and got[3] == ref[3], t
        # the mask _occlusion reuses: unmasked |frame - sky| above the noise threshold
        thr = max(det.config.object_k_sigma * ref[3], 0.5 * det.config.min_threshold)
        assert np.array_equal(got[4], (ref[1] > thr) & (det.mask[Y0:Y1, X0:X1] > 0)), t
    assert n_found > 100 and n_none > 30 and n_multi > 10, (n_found, n_none, n_multi)


def _tree_scene(i, rng, aircraft=None):
    """A swaying crown (radius 55 px, +-6 px) on a still trunk; ``aircraft(i)``: (u, v) or
    None."""
    y, x = np.mgrid[0:H, 0:W]
    img = np.full((H, W), 150.0) + rng.normal(0, 1.0, (H, W))
    du = 4 * ((i % 4) - 1.5)
    img[150:290, 92:108] -= 70.0
    img -= 70.0 * (((x - 100 - du) / 55.0) ** 2 + ((y - 150) / 55.0) ** 2 <= 1)
    pos = aircraft(i) if aircraft else None
    if pos is not None:
        u, v = pos
        img -= 60.0 * (((x - u) / 8.0) ** 2 + ((y - v) / 3.0) ** 2 <= 1)
    return np.clip(img, 0, 255).astype(np.uint8)


def _run_tree(suppress, aircraft=None, n=270):
    det = FrameDetector(circle_mask(150), DetectConfig(mode="diff", clutter_frames=100,
                                                       hold_frames=0,
                                                       clutter_suppress=suppress))
    rng = np.random.default_rng(5)
    tree, air = 0, {}
    for i in range(n):
        for b in det.process(_tree_scene(i, rng, aircraft)):
            pos = aircraft(i) if aircraft else None
            if pos is not None and math.hypot(b.u_px - pos[0], b.v_px - pos[1]) < 3:
                air[i] = (b.u_px, b.v_px, b.area_px)
            elif i >= 150 and abs(b.u_px - 100) < 70 and b.v_px > 90:
                tree += 1
    return det, tree, air


def test_swaying_tree_is_not_measured_once_it_is_static_clutter():
    det_off, tree_off, _ = _run_tree(False)
    det_on, tree_on, _ = _run_tree(True)
    assert det_off.clutter_regions == 0
    assert tree_off >= 60, tree_off  # frames 150-269: the crown is measured (most frames)
    assert det_on.clutter_regions >= 100
    assert tree_on <= tree_off / 4, (tree_on, tree_off)


def test_aircraft_in_open_sky_and_beside_the_tree_is_measured_as_without_suppression():
    """An aircraft crossing open sky is measured exactly as without suppression; one that
    passes just above the swaying crown (its changed pixels join the tree's region) is found
    by the parts of the region outside clutter cells, at its true position."""
    def open_sky(i):
        return (100 + 2.0 * (i - 200), 60.0) if i >= 200 else None

    _, _, air_off = _run_tree(False, open_sky)
    _, _, air_on = _run_tree(True, open_sky)
    assert len(air_off) >= 60 and air_on == air_off

    def beside(i):  # 4 px/frame left to right, 7 px above the crown's top
        return (20 + 4.0 * (i - 200), 88.0) if 200 <= i < 250 else None

    _, _, air_off = _run_tree(False, beside)
    _, _, air_on = _run_tree(True, beside)
    # found in every frame it was found without suppression, and in more (where its pixels
    # joined the crown's changed region, measured before as part of the tree)
    assert set(air_off) <= set(air_on) and len(air_on) > len(air_off) >= 20, (
        sorted(air_off), sorted(air_on))
    err = [math.hypot(air_on[i][0] - beside(i)[0], air_on[i][1] - beside(i)[1])
           for i in air_on]
    assert np.median(err) < 0.5, err


def test_small_slow_object_in_clutter_cells_is_still_measured():
    """The size guard: an aircraft-sized object that keeps its cells changing (a slow, far
    aircraft: its cells reach the clutter limit as a tree's do) is never suppressed."""
    cfg = DetectConfig(mode="diff", clutter_frames=50, hold_frames=0)
    det = FrameDetector(circle_mask(150), cfg)
    rng = np.random.default_rng(2)
    y, x = np.mgrid[0:H, 0:W]
    found = 0
    for i in range(200):
        u = 200 + 1.5 * math.sin(i * 2.1)  # jitters in place: the same cells change
        img = 150.0 + rng.normal(0, 1.0, (H, W))
        img -= 40.0 * (((x - u) / 2.5) ** 2 + ((y - 200) / 1.5) ** 2 <= 1)
        blobs = det.process(np.clip(img, 0, 255).astype(np.uint8))
        if i >= 100:
            found += any(abs(b.u_px - u) < 1.5 and abs(b.v_px - 200) < 1.5 for b in blobs)
    assert det.is_clutter(200.0, 200.0)  # its cell is clutter...
    assert found >= 90 and det.clutter_regions == 0  # ...and it is measured all the same


def test_clutter_suppress_must_be_a_bool(tmp_path):
    p = tmp_path / "d.toml"
    p.write_text("clutter_suppress = 1\n")
    with pytest.raises(ConfigError) as ei:
        DetectConfig.from_toml(p)
    assert ei.value.key == "clutter_suppress"
