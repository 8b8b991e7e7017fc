"""An aircraft in the open sky inside a large object's box (a tree crown, a building's
outline) is measured: only changed regions next to that object's pixels are its own."""

import cv2
import numpy as np

from skyfix.detect.config import DetectConfig
from skyfix.detect.core import FrameDetector, _covers, Blob

W = H = 320


def _scene(n_frames: int = 60):
    """A tree seen against the sky: a crown (a disk of radius 12 px, -40 grey on a 150 sky)
    swaying 1-2 px, and two static boughs 4 px thick reaching 80 px right and down from it,
    so that the tree's box holds open sky; and a 4 x 3 px aircraft (-50 grey) crossing that
    sky, 25 px or more from the tree, at 0.8 px a frame. Yields (frame index, frame, the
    aircraft's centre, the mask)."""
    rng = np.random.default_rng(3)
    mask = np.zeros((H, W), np.uint8)
    cv2.circle(mask, (W // 2, H // 2), 150, 255, -1)
    yy, xx = np.mgrid[0:H, 0:W]
    for i in range(n_frames):
        dx = 1.5 * np.sin(2 * np.pi * i / 9)
        img = np.full((H, W), 150.0)
        img[(xx - 100 - dx) ** 2 + (yy - 100) ** 2 <= 144] = 110.0
        img[98:102, 110:190] = 110.0
        img[110:190, 98:102] = 110.0
        u, v = 130.0 + 0.75 * i, 125.0 + 0.25 * i
        img[((xx - u) / 4.0) ** 2 + ((yy - v) / 3.0) ** 2 <= 1.0] -= 50.0
        frame = np.clip(img + rng.normal(0, 1.5, img.shape), 0, 255).astype(np.uint8)
        yield i, frame, (u, v), mask


def test_aircraft_inside_a_large_objects_box_is_measured():
    cfg = DetectConfig(mode="lag", lag_frames=6, long_lag_frames=0, clutter_frames=0,
                       warmup_backfill=False)
    det = None
    found, tree_seen, n = 0, 0, 0
    for i, frame, (u, v), mask in _scene():
        det = det or FrameDetector(mask, cfg)
        blobs = det.process(frame)
        if i < 8:
            continue
        n += 1
        big = [b for b in blobs if b.area_px > cfg.hold_max_area_px]
        # the structure is measured as one object whose box holds the aircraft
        tree_seen += any(b.x <= u <= b.x + b.w and b.y <= v <= b.y + b.h for b in big)
        found += any(abs(b.u_px - u) < 1.0 and abs(b.v_px - v) < 1.0 for b in blobs)
    assert tree_seen >= 0.5 * n
    assert found >= 0.95 * n


def test_covers_uses_a_large_objects_pixels():
    m = np.zeros((50, 40), bool)
    m[:, :5] = True                       # an object's left edge only
    big = Blob(30.0, 40.0, 10, 20, 40, 50, float(m.sum()), 30.0, pixels=(10, 20, m))
    box_only = Blob(30.0, 40.0, 10, 20, 40, 50, float(m.sum()), 30.0)
    far = (35, 30, 40, 35)                # inside the box, 20 px right of the pixels
    near = (17, 30, 20, 35)               # 2 px right of them
    assert _covers(box_only, *far, 6)
    assert not _covers(big, *far, 6)
    assert _covers(big, *near, 6)
    assert not _covers(big, 5, 30, 12, 35, 6)   # not inside the box at all
