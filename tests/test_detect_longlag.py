"""The second, longer lag (``long_lag_frames``): objects too slow for ``lag_frames``.

A blurred spot drifting 0.02 px/frame (a distant aircraft flying nearly head-on) changes by
less than the threshold in 30 frames; against the frame 90 back it is found. Its ghost,
static clutter and drifting cloud texture must not become detections.
"""

import math

import cv2
import numpy as np
import pytest

from skyfix.detect.config import DetectConfig
from skyfix.detect.core import FrameDetector
from skyfix.errors import ConfigError

W = H = 320
U0, V0, DU, DV = 120.3, 150.6, 0.016, 0.012  # 0.02 px/frame


def _mask():
    m = np.zeros((H, W), np.uint8)
    cv2.circle(m, (W // 2, H // 2), 140, 255, -1)
    return m


def _spot(img, u, v, amp, sigma=1.6):
    y, x = np.mgrid[0:H, 0:W]
    img += amp * np.exp(-((x - u) ** 2 + (y - v) ** 2) / (2 * sigma ** 2))


def _slow_frames(n, seed=5, sky=None, extra=None):
    """Frames of a flat noisy sky (sigma 1) with a dark blurred spot drifting 0.02 px/frame."""
    rng = np.random.default_rng(seed)
    for i in range(n):
        img = (np.full((H, W), 160.0) if sky is None else sky(i).astype(np.float64))
        img = img + rng.normal(0, 1.0, (H, W))
        _spot(img, U0 + DU * i, V0 + DV * i, -30.0)
        if extra is not None:
            extra(img, i)
        yield i, np.clip(np.rint(img), 0, 255).astype(np.uint8)


def _at(blobs, i, tol=1.0):
    return [b for b in blobs if math.hypot(b.u_px - (U0 + DU * i), b.v_px - (V0 + DV * i)) < tol]


def test_config_long_lag_validation():
    assert DetectConfig().long_lag_frames == 90
    DetectConfig(long_lag_frames=0)
    with pytest.raises(ConfigError, match="long_lag_frames"):
        DetectConfig(long_lag_frames=30)  # not longer than lag_frames
    with pytest.raises(ConfigError, match="long_lag_max_blobs"):
        DetectConfig(long_lag_max_blobs=0)


def test_long_lag_finds_an_object_moving_0_02_px_per_frame():
    found, false = {}, {}
    for long_lag in (0, 90):
        det = FrameDetector(_mask(), DetectConfig(long_lag_frames=long_lag))
        hits, fp = set(), 0
        for i, img in _slow_frames(240):
            blobs = det.process(img)
            if i >= 100:
                ok = _at(blobs, i)
                hits |= {i} if ok else set()
                fp += len(blobs) - len(ok)
        found[long_lag], false[long_lag] = len(hits) / 140, fp
    # lag 30 alone (hold and all): 0.6 px in 30 frames is below the threshold
    assert found[0] < 0.1, found
    assert found[90] > 0.95, found
    assert false == {0: 0, 90: 0}, false


def test_long_lag_warmup_finds_the_first_frames_in_order():
    def run(long_lag):
        det = FrameDetector(_mask(), DetectConfig(long_lag_frames=long_lag))
        order, hits = [], set()
        for i, img in _slow_frames(200):
            for k, blobs in det.process_delayed(img, i):
                order.append(k)
                if _at(blobs, k):
                    hits.add(k)
        for k, blobs in det.flush_delayed():
            order.append(k)
        return order, hits, det

    order, hits, det = run(90)
    assert order[:3] == [0, 90, 1] and sorted(order) == list(range(200))
    assert not det.backfill_pending and det.long_lag_found > 0
    assert len(hits & set(range(90))) >= 85          # the first 3 s, against 90 frames ahead
    assert len(hits & set(range(90, 200))) >= 105  # the live stream from frame 90 on
    _, hits0, _ = run(0)
    assert len(hits0 & set(range(90))) <= 10


def test_long_lag_short_video_is_flushed_against_the_newest_frame():
    # 120 frames with long_lag 90: frames 30-89 never see the frame 90 ahead; they are
    # finished at the end of the video, the spot still found (against the newest frame)
    det = FrameDetector(_mask(), DetectConfig(long_lag_frames=90))
    got = {}
    for i, img in _slow_frames(120):
        for k, blobs in det.process_delayed(img, i):
            got[k] = blobs
    for k, blobs in det.flush_delayed():
        got[k] = blobs
    assert sorted(got) == list(range(120))
    assert sum(bool(_at(got[k], k)) for k in range(0, 60)) >= 55


def test_long_lag_ghost_static_flicker_and_drifting_clouds_are_not_detected():
    # a fast object crosses cloud texture (its ghost 90 frames later lies on the texture);
    # a fixed spot flickers (static clutter); soft cloud puffs of 20-40 grey levels drift
    # 0.06 px/frame: 1.9 px in 30 frames (under the threshold), 5.6 px in 90 (over it)
    rng = np.random.default_rng(11)
    tex = np.zeros((H + 64, W + 64), np.float32)
    for _ in range(60):
        u, v = rng.uniform(0, W + 64, 2)
        cv2.circle(tex, (int(u), int(v)), int(rng.uniform(6, 20)), float(rng.uniform(20, 40)),
                   -1)
    tex = cv2.GaussianBlur(tex, (0, 0), 5)

    def sky(i):
        M = np.float32([[1, 0, -16 - 0.05 * i], [0, 1, -16 - 0.0375 * i]])
        return 160.0 + cv2.warpAffine(tex, M, (W, H), flags=cv2.INTER_LINEAR)

    def extra(img, i):
        _spot(img, 80.0 + 1.2 * i, 100.0 + 0.7 * i, -45.0, sigma=1.8)        # fast
        _spot(img, 230.3, 220.6, -75.0 if i % 12 in (0, 2) else -40.0)      # flicker

    res = {}
    for long_lag in (0, 90):
        det = FrameDetector(_mask(), DetectConfig(long_lag_frames=long_lag))
        fp, slow = 0, 0
        for i, img in _slow_frames(260, seed=7, sky=sky, extra=extra):
            for k, blobs in det.process_delayed(img, i):
                for b in blobs:
                    if _at([b], k):
                        slow += 1
                    elif (math.hypot(b.u_px - 80.0 - 1.2 * k, b.v_px - 100.0 - 0.7 * k) > 3.0
                          and math.hypot(b.u_px - 230.3, b.v_px - 220.6) > 1.0):
                        fp += 1
        res[long_lag] = (fp, slow, det.long_lag_found)
    # lag 30 alone: ~1 false detection (the fast object's first frame); the long lag sees
    # the drifting puffs change (hundreds of boxes) but reports none of them
    assert res[0][0] <= 2 and res[90][0] <= res[0][0] + 1, res
    assert res[90][1] >= 230 and res[0][1] == 0, res
    assert res[90][2] <= 20, res  # long-lag objects: the slow spot's first frames only
