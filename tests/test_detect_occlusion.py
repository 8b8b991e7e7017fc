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
