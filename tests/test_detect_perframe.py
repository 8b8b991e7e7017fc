"""Per-frame work of the detector made cheaper with the same outputs: the short lag read from
the long ring, work buffers handed to the ring, warm-up frames kept uncopied, exposure-grid
samples noted when a frame enters the ring, the box grouping, the mask-free ROI test, the
grid labelled on its occupied window, the long lag's one pass less."""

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


def _sparse_cells(rng, gh, gw):
    """Clustered random grid cells (cx, cy) in a (gh, gw) grid, like a frame's changes."""
    n, k = int(rng.integers(1, 200)), int(rng.integers(1, 8))
    cent = rng.integers(0, [gh, gw], (k, 2))
    spread = int(rng.integers(1, 15))
    c = cent[rng.integers(0, k, n)] + rng.integers(-spread, spread + 1, (n, 2))
    c = np.clip(c, 0, [gh - 1, gw - 1]).astype(np.int32)
    return c[:, 1], c[:, 0]


@pytest.mark.parametrize("threads", [1, 2])
def test_cell_labels_number_components_as_the_whole_grid_does(threads):
    """The window labelling gives every cell the label connectedComponents of the whole grid
    gives it (the numbering sets the order blobs are measured and reported in); a window at
    an odd offset would not (the 2 x 2 block scan meets components in another order)."""
    rng = np.random.default_rng(11)
    gh = gw = 160
    n_odd_differs = 0
    old = cv2.getNumThreads()
    cv2.setNumThreads(threads)
    try:
        for _ in range(400):
            cx, cy = _sparse_cells(rng, gh, gw)
            grid = np.zeros((gh, gw), np.uint8)
            grid[cy, cx] = 255
            _, whole = cv2.connectedComponents(grid, connectivity=8, ltype=cv2.CV_32S)
            assert np.array_equal(FrameDetector._cell_labels(cx, cy), whole[cy, cx])
            x0, y0 = int(cx.min()), int(cy.min())
            win = grid[y0:, x0:]
            _, lab = cv2.connectedComponents(np.ascontiguousarray(win), connectivity=8,
                                             ltype=cv2.CV_32S)
            n_odd_differs += not np.array_equal(lab[cy - y0, cx - x0], whole[cy, cx])
    finally:
        cv2.setNumThreads(old)
    assert n_odd_differs > 0  # the alignment is what makes the numbering the same


def test_long_lag_lookup_of_the_short_changes_equals_its_binary_image():
    """The long lag drops the pixels the short lag changed by a look-up ``d < ceil(T)`` of the
    short difference instead of subtracting the short lag's binary image (one pass less):
    the two are the same set, on every frame of a scene with a fast and a slow spot (the
    long lag finds pixels the short lag did not change, and shares some with it)."""
    cfg = DetectConfig(lag_frames=5, long_lag_frames=15)
    det = FrameDetector(_mask(), cfg)
    orig = det._long_lag
    n_calls, n_shared = 0, 0

    def checked(gray, small, T, out):
        nonlocal n_calls, n_shared
        short = det._d >= np.ceil(T)
        assert np.array_equal(det._b > 0, short)  # what the look-up relies on
        d2 = cv2.bitwise_and(cv2.absdiff(small, det._ref_long), det._mask_w)
        n_shared += bool(np.any(short & (d2 >= 6)))
        n_calls += 1
        return orig(gray, small, T, out)

    det._long_lag = checked
    for f in _frames(40):
        det.process(f)
    assert n_calls > 20  # every frame once the long ring holds more than lag_frames
    assert n_shared > 0


def test_passes_on_the_mask_bounding_box_find_what_whole_image_passes_find():
    """The differences, thresholds and pixel lists run on the bounding box of the allowed
    pixels (an off-centre lens circle here: the box starts at x = 31, y = 26 work px); the
    same detections as with the box forced to the whole image; an empty mask finds none."""
    m = np.zeros((H, W), np.uint8)
    cv2.circle(m, (170, 160), 110, 255, -1)
    cfg = DetectConfig(lag_frames=5, long_lag_frames=15)
    boxed, whole = FrameDetector(m, cfg), FrameDetector(m, cfg)
    assert boxed._roi_xy is not None and tuple(boxed._roi_xy) == (31, 26)
    h, w = whole.work_shape
    whole._roi, whole._roi_xy = (slice(0, h), slice(0, w)), None
    whole._mask_roi = whole._mask_w
    frames = list(_frames(45))
    got = _blobs(boxed, frames)
    assert got == _blobs(whole, frames)
    assert sum(len(b) for _, b in got) > 20  # the fast spot inside the circle, found
    empty = FrameDetector(np.zeros((H, W), np.uint8), cfg)
    assert all(not b for _, b in _blobs(empty, frames))


def test_unmasked_box_test_equals_the_mask_itself():
    det = FrameDetector(_mask(), DetectConfig())
    rng = np.random.default_rng(1)
    for _ in range(500):
        X0, Y0 = rng.integers(0, W - 1, 2)
        X1, Y1 = X0 + rng.integers(1, 60), Y0 + rng.integers(1, 60)
        X1, Y1 = min(W, X1), min(H, Y1)
        assert det._unmasked(X0, Y0, X1, Y1) == bool((det.mask[Y0:Y1, X0:X1] > 0).all())
