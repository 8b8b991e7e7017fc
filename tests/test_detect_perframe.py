"""Per-frame work of the detector made cheaper with the same outputs: the short lag read from
the long ring, work buffers handed to the ring, warm-up frames kept uncopied, exposure-grid
samples noted when a frame enters the ring, the box grouping, the mask-free ROI test."""

import cv2
import numpy as np
import pytest

from skyfix.detect.config import DetectConfig
from skyfix.detect.core import FrameDetector, LagFrame, LagView, label_boxes
from skyfix.detect.synthetic import SynthObject, make_synthetic_video
from skyfix.survey import VideoSegment, frames_csv_for
from skyfix.video import VideoReader

W = H = 320


def _mask():
    m = np.zeros((H, W), np.uint8)
    cv2.circle(m, (W // 2, H // 2), 150, 255, -1)
    return m


def _frames(n, seed=3, gain_step_at=None):
    """A noisy sky with a drifting cloud band, a fast and a slow dark spot; optionally an
    auto-exposure step of +6 % from frame ``gain_step_at`` (the exposure check then scales)."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:H, 0:W]
    for i in range(n):
        img = 150.0 + 25.0 * np.exp(-((y - 120.0 - 0.3 * i) / 30.0) ** 2)
        for (u0, v0, du, dv, a) in ((60.0, 90.0, 1.8, 0.9, -45.0),
                                    (200.0, 210.0, 0.03, 0.02, -35.0)):
            u, v = u0 + du * i, v0 + dv * i
            img += a * np.exp(-((x - u) ** 2 + (y - v) ** 2) / (2 * 1.7 ** 2))
        if gain_step_at is not None and i >= gain_step_at:
            img *= 1.06
        img += rng.normal(0, 1.2, img.shape)
        yield np.clip(np.rint(img), 0, 255).astype(np.uint8)


def _blobs(det, frames, copy=True):
    out = []
    for i, img in enumerate(frames):
        for k, blobs in det.process_delayed(img, i, copy=copy):
            out.append((k, [tuple(vars(b).values()) for b in blobs]))
    for k, blobs in det.flush_delayed():
        out.append((k, [tuple(vars(b).values()) for b in blobs]))
    return out


def test_lag_view_returns_what_a_lag_ring_of_its_own_would():
    long, short = LagFrame(9), LagFrame(4)
    view = LagView(long, 4)
    assert view.reference() is None and view.newest() is None
    rng = np.random.default_rng(0)
    for i in range(20):
        f = rng.integers(0, 256, (6, 5), dtype=np.uint8)
        long.update(f)
        short.update(f)
        view.update(f)  # a no-op: the long ring's owner updates it
        assert np.array_equal(view.reference(), short.reference()), i
        assert np.array_equal(view.newest(), short.newest()), i


def test_lag_frame_push_takes_the_buffer_and_returns_the_one_that_left():
    ring = LagFrame(3)
    bufs = [np.full((2, 2), i, np.uint8) for i in range(5)]
    assert [ring.push(b) for b in bufs[:3]] == [None, None, None]
    assert ring.push(bufs[3]) is bufs[0] and ring.push(bufs[4]) is bufs[1]
    assert ring.at(0) is bufs[2] and ring.newest() is bufs[4] and len(ring) == 3


@pytest.mark.parametrize("long_lag", [0, 90])
def test_work_buffers_and_noted_samples_give_the_plain_path_s_detections(long_lag):
    # the plain path: every reference a copy in a ring of its own, exposure samples gathered
    # from the buffers each time; against it, the fast path (LagView, push, noted samples)
    # must give the same blobs to the bit, here with an exposure step (the ratio is used)
    cfg = DetectConfig(long_lag_frames=long_lag, lag_frames=30)
    frames = list(_frames(200, gain_step_at=120))
    fast = FrameDetector(_mask(), cfg)
    plain = FrameDetector(_mask(), cfg)
    plain.ref = LagFrame(cfg.lag_frames)            # a short ring of its own
    plain._grid_samples = type("NoNotes", (dict,), {"__setitem__": lambda *a: None})()

    def copy_into_rings(small):
        plain.ref.update(small)
        if plain._long_ring is not None:
            plain._long_ring.update(small)

    plain._update_refs = copy_into_rings
    a, b = _blobs(fast, frames), _blobs(plain, frames)
    assert fast.exposure_frames == plain.exposure_frames >= 20
    assert a == b
    assert sum(len(x) for _, x in a) > 300  # something was found to compare


def test_warm_up_frames_kept_uncopied_give_the_same_detections():
    frames = list(_frames(130))
    cfg = DetectConfig()
    assert _blobs(FrameDetector(_mask(), cfg), frames, copy=False) == \
        _blobs(FrameDetector(_mask(), cfg), frames, copy=True)


@pytest.mark.parametrize("threads", [1, 2])
def test_decoded_luma_planes_stay_unchanged_while_their_frames_are_kept(tmp_path, threads):
    # iter_video_detections keeps the first long_lag_frames decoded frames' luma planes
    # uncopied (process_delayed(copy=False)): the decoder must not reuse their buffers
    make_synthetic_video(tmp_path / "v.mp4", 60, [SynthObject(50.0, 60.0, 2.0, 1.0, 4.0, 3.0,
                                                              -50.0)])
    kept, copies = [], []
    with VideoReader(VideoSegment(tmp_path / "v.mp4", frames_csv_for(tmp_path / "v.mp4")).video,
                     threads=threads) as r:
        for f in r:
            if f.index < 40:
                kept.append(f)
                copies.append(f.gray.copy())
    assert len(kept) == 40
    assert all(np.array_equal(f.gray, c) for f, c in zip(kept, copies))
    assert not all(np.array_equal(copies[0], c) for c in copies[1:])  # frames do differ


def test_label_boxes_equals_a_per_label_loop():
    rng = np.random.default_rng(7)
    for _ in range(50):
        n = int(rng.integers(1, 300))
        pts = rng.integers(0, 480, (n, 2)).astype(np.int32)
        lab = rng.integers(1, 12, n).astype(np.int32)
        order, starts, counts, xs, ys, x0, y0, x1, y1 = label_boxes(pts, lab)
        assert np.array_equal(order, np.argsort(lab, kind="stable"))
        labels = np.unique(lab)
        assert len(starts) == len(labels) and counts.sum() == n
        for j, L in enumerate(labels):
            p = pts[lab == L]
            assert counts[j] == len(p)
            assert (x0[j], y0[j], x1[j], y1[j]) == (p[:, 0].min(), p[:, 1].min(),
                                                    p[:, 0].max() + 1, p[:, 1].max() + 1)
            assert np.array_equal(xs[starts[j]:starts[j] + counts[j]], p[:, 0])


def test_unmasked_box_test_equals_the_mask_itself():
    det = FrameDetector(_mask(), DetectConfig())
    rng = np.random.default_rng(1)
    for _ in range(500):
        X0, Y0 = rng.integers(0, W - 1, 2)
        X1, Y1 = X0 + rng.integers(1, 60), Y0 + rng.integers(1, 60)
        X1, Y1 = min(W, X1), min(H, Y1)
        assert det._unmasked(X0, Y0, X1, Y1) == bool((det.mask[Y0:Y1, X0:X1] > 0).all())
