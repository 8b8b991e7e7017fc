"""Detections partly hidden behind static structure are flagged (Blob.occluded_frac)."""

import cv2
import numpy as np
import pytest

from skyfix.detect.config import DetectConfig
from skyfix.detect.core import FrameDetector
from skyfix.fuse.config import FuseConfig

W = H = 320


def _circle():
    m = np.zeros((H, W), np.uint8)
    cv2.circle(m, (W // 2, H // 2), 150, 255, -1)
    return m


def _run(hide: str, gap_px: float):
    """Two 30 x 8 px dark objects (-35 grey on a 150 sky), mode "lag" (12 frames).

    ``hide == "mask"``: both move right 3 px/frame; the first along a masked-out band (the
    skyline's mask polygon) that covers its lower half. ``hide == "block"``: both sink
    0.5 px/frame; the first behind a static block inside the sky mask (-20 grey: a
    building, a treeline) that hides more and more of it. The second flies free.
    Returns per frame (visible fraction of the first, the largest occluded_frac of its
    blobs or None, occluded_frac of the free one's blob or None)."""
    rng = np.random.default_rng(5)
    sky = np.full((H, W), 150.0)
    mask = _circle()
    if hide == "mask":
        mask[85:130] = 0
    else:
        sky[74:120, 110:230] -= 20.0
    det = FrameDetector(mask, DetectConfig(mode="lag", lag_frames=12, static_gap_px=gap_px))
    out = []
    for i in range(60):
        if hide == "mask":
            x0, y0 = int(60 + 3 * i), 81
        else:
            x0, y0 = 140, int(50 + 0.5 * i)
        img = sky.copy()
        a = np.zeros((H, W), bool)
        a[y0:y0 + 8, x0:x0 + 30] = True
        full = int(a.sum())
        if hide == "block":
            a[74:120, 110:230] = False  # behind the building
        vis = np.count_nonzero(a & (mask > 0)) / full
        img[a] = 115.0
        b = np.zeros((H, W), bool)
        b[y0 + 120:y0 + 128, x0:x0 + 30] = True
        img[b] = 115.0
        frame = np.clip(img + rng.normal(0, 1.5, img.shape), 0, 255).astype(np.uint8)
        blobs = det.process(frame)
        if i < 12:
            continue
        hid = [x for x in blobs if abs(x.v_px - (y0 + 4)) < 12 and abs(x.u_px - x0 - 15) < 20]
        free = [x for x in blobs if abs(x.v_px - y0 - 124) < 6 and abs(x.u_px - x0 - 15) < 4]
        out.append((vis, max((x.occluded_frac for x in hid), default=None),
                    free[0].occluded_frac if free else None))
    return out


@pytest.mark.parametrize("gap_px", [0.0, 2.0])
@pytest.mark.parametrize("hide", ["mask", "block"])
def test_partly_hidden_object_is_flagged_and_free_one_is_not(hide, gap_px):
    out = _run(hide, gap_px)
    free = [f for _, _, f in out if f is not None]
    assert len(free) >= 40
    # the free object's ring is sky: nothing static there
    assert max(free) < 0.05, free
    part = np.array([o for vis, o, _ in out if vis <= 0.8 and o is not None])
    assert len(part) >= 6, out
    # every partly hidden blob is over fusion's default limit (FuseConfig.occluded_frac_max)
    assert part.min() > FuseConfig().occluded_frac_max, part
    if hide == "mask":
        assert np.median(part) > 0.3, part


def test_old_detection_tables_read_with_occluded_frac_zero(tmp_path):
    import pyarrow as pa
    import pyarrow.parquet as pq

    from skyfix.detect import DETECTION_SCHEMA, read_detections

    old = pa.schema([f for f in DETECTION_SCHEMA if f.name != "occluded_frac"])
    t = old.empty_table()
    row = {f.name: pa.array([None], f.type) for f in old}
    row.update(site=pa.array(["A"]), det_id=pa.array([1], pa.int64()),
               u_px=pa.array([1.0]), t_unix_s=pa.array([2.0]))
    t = pa.Table.from_pydict(row, schema=old)
    d = tmp_path / "detect" / "A"
    d.mkdir(parents=True)
    pq.write_table(t, d / "seg-0001.parquet")
    df = read_detections(tmp_path, "A")
    assert list(df.columns) == DETECTION_SCHEMA.names
    assert df["occluded_frac"].tolist() == [0.0]
    df = read_detections(tmp_path, "A", columns=["u_px", "occluded_frac"])
    assert df["occluded_frac"].tolist() == [0.0] and df["u_px"].tolist() == [1.0]


def _occlusion_oracle(det, obj, allowed, d, X0, Y0, T, s):
    """occluded_frac by its definition, on whole-image canvases: the 5 x 5 ring of the
    object; ring pixels beyond the ROI (inside the image) are cut; inside the ROI, masked
    ones and unmasked non-sky (``allowed``) ones with no changed work pixel within
    ``ceil(OCC_NEAR_PX / s)`` work px are static."""
    from skyfix.detect.core import OCC_NEAR_PX
    H, W = det.shape
    hh, ww = obj.shape
    big = np.zeros((H, W), np.uint8)
    big[Y0:Y0 + hh, X0:X0 + ww] = obj
    ring = (cv2.dilate(big, np.ones((5, 5), np.uint8)) > 0) & (big == 0)
    in_roi = np.zeros((H, W), bool)
    in_roi[Y0:Y0 + hh, X0:X0 + ww] = True
    n = int(np.count_nonzero(ring & in_roi))
    if n == 0:
        return 0.0
    cut = int(np.count_nonzero(ring & ~in_roi))
    masked = ring & in_roi & (det.mask == 0)
    al = np.zeros((H, W), bool)
    al[Y0:Y0 + hh, X0:X0 + ww] = allowed
    rw = -(-OCC_NEAR_PX // s)
    near = cv2.dilate((d >= np.ceil(T)).astype(np.uint8), np.ones((2 * rw + 1,) * 2, np.uint8))
    yy, xx = np.mgrid[0:H, 0:W]
    near_full = near[np.minimum(yy // s, d.shape[0] - 1), np.minimum(xx // s, d.shape[1] - 1)]
    static = ring & in_roi & ~masked & al & (near_full == 0)
    k = int(np.count_nonzero(masked)) + int(np.count_nonzero(static))
    return min(1.0, (k + cut) / (n + cut))


@pytest.mark.parametrize("s", [1, 2])
def test_occlusion_equals_its_definition_near_roi_and_image_borders(s):
    """Random objects in ROIs at the image's corners and inside it, cut by the ROI's sides,
    partly masked, with non-sky ring pixels near and far from changed pixels: the fast
    ``_occlusion`` (one dilation with a margin for the cut sides, bounding-box window of the
    difference) equals the whole-image definition exactly."""
    rng = np.random.default_rng(11 + s)
    mask = _circle()
    mask[:, :40] = 0  # a straight masked edge too
    det = FrameDetector(mask, DetectConfig(diff_scale=s))
    n_cut = n_masked = n_static = 0
    for t in range(300):
        hh, ww = int(rng.integers(6, 60)), int(rng.integers(6, 60))
        X0 = int(rng.choice([0, W - ww, rng.integers(0, W - ww + 1)]))
        Y0 = int(rng.choice([0, H - hh, rng.integers(0, H - hh + 1)]))
        yy, xx = np.mgrid[0:hh, 0:ww]
        obj = np.zeros((hh, ww), bool)
        for _ in range(int(rng.integers(1, 3))):
            cx, cy = rng.uniform(-3, ww + 3), rng.uniform(-3, hh + 3)
            a, b = rng.uniform(0.5, 10), rng.uniform(0.5, 10)
            obj |= ((xx - cx) / a) ** 2 + ((yy - cy) / b) ** 2 <= 1
        obj &= mask[Y0:Y0 + hh, X0:X0 + ww] > 0
        if not obj.any():
            continue
        allowed = (rng.random((hh, ww)) < rng.uniform(0, 0.6)) | obj
        allowed &= mask[Y0:Y0 + hh, X0:X0 + ww] > 0
        d = np.where(rng.random((H // s, W // s)) < rng.uniform(0, 0.02), 40, 0).astype(np.uint8)
        T = float(rng.uniform(5, 30))
        ys, xs = np.nonzero(obj)
        got = det._occlusion(obj, allowed, d, X0, Y0, T, s, int(xs.min()), int(ys.min()),
                             int(xs.max()), int(ys.max()))
        want = _occlusion_oracle(det, obj.view(np.uint8), allowed, d, X0, Y0, T, s)
        assert got == want, (t, got, want)
        n_cut += (xs.min() < 2 < X0 + 2) or (ys.min() < 2 < Y0 + 2)
        n_masked += not det._unmasked(X0, Y0, X0 + ww, Y0 + hh)
        n_static += 0 < got < 1
    assert n_cut > 20 and n_masked > 20 and n_static > 50, (n_cut, n_masked, n_static)
