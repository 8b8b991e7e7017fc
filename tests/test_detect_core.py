"""Per-frame detector: config validation, noise-adaptive threshold, analytic centroids, ghosts."""

import math

import cv2
import numpy as np
import pytest

from skyfix.detect.config import DetectConfig
from skyfix.detect.core import FrameDetector, robust_sigma_u8
from skyfix.detect.synthetic import SynthObject, render_frames
from skyfix.errors import ConfigError

W = H = 320


def circle_mask(r=140):
    m = np.zeros((H, W), np.uint8)
    cv2.circle(m, (W // 2, H // 2), r, 255, -1)
    return m


def run(objects, config, n=30, noise=2.0, seed=1, mask=None):
    det = FrameDetector(circle_mask() if mask is None else mask, config)
    out = []
    for i, img, truth in render_frames(n, objects, width_px=W, height_px=H, noise_sigma=noise,
                                       seed=seed):
        out.append((i, det.process(img), truth))
    return det, out


def errors(out, obj_id, max_px=3.0):
    errs, fp = [], 0
    for _, blobs, truth in out:
        t = {r["object_id"]: (r["u_px"], r["v_px"]) for r in truth}
        for b in blobs:
            d = {k: math.hypot(b.u_px - u, b.v_px - v) for k, (u, v) in t.items()}
            k = min(d, key=d.get) if d else None
            if k is not None and d[k] <= max_px:
                if k == obj_id:
                    errs.append((b.u_px - t[k][0], b.v_px - t[k][1]))
            else:
                fp += 1
    return np.array(errs), fp


# --- config ---------------------------------------------------------------------------

def test_config_defaults_validate_and_toml_round_trip(tmp_path):
    cfg = DetectConfig()
    assert cfg.mode in ("diff", "lag", "background")
    p = tmp_path / "detect.toml"
    p.write_text('mode = "lag"\nlag_frames = 4\nk_sigma = 4.5\n'
                 '[masks]\nA = [[[0, 0], [10, 0], [10, 10]]]\n')
    c = DetectConfig.from_toml(p)
    assert (c.mode, c.lag_frames, c.k_sigma) == ("lag", 4, 4.5)
    assert c.masks == {"A": (((0.0, 0.0), (10.0, 0.0), (10.0, 10.0)),)}
    # [detect] table form
    p.write_text('[detect]\nmode = "background"\n')
    assert DetectConfig.from_toml(p).mode == "background"


@pytest.mark.parametrize("text,key", [
    ('mode = "mog"\n', "mode"),
    ("k_sigma = -1\n", "k_sigma"),
    ("lag_frames = 0\n", "lag_frames"),
    ("min_threshold = 'x'\n", "min_threshold"),
    ("clutter_fraction = 0\n", "clutter_fraction"),
    ("static_frames = 2.5\n", "static_frames"),
    ("static_px = -0.1\n", "static_px"),
    ("thresold = 3\n", "thresold"),  # typo: unknown key
    ("[masks]\nA = [[[0, 0], [1, 1]]]\n", "masks.A[0]"),
    ("min_area_px = 10\nmax_area_px = 5\n", "max_area_px"),
])
def test_config_errors_name_file_and_key(tmp_path, text, key):
    p = tmp_path / "bad.toml"
    p.write_text(text)
    with pytest.raises(ConfigError) as ei:
        DetectConfig.from_toml(p)
    assert ei.value.key == key and str(p) in str(ei.value)


def test_robust_sigma_of_gaussian_difference():
    rng = np.random.default_rng(0)
    for sigma in (2.0, 5.0, 10.0):
        a = rng.normal(100, sigma, (400, 400))
        b = rng.normal(100, sigma, (400, 400))
        d = np.abs(np.rint(a) - np.rint(b)).astype(np.uint8)
        est = robust_sigma_u8(d)
        true = math.sqrt(2 * sigma ** 2 + 2 / 12)  # quantization adds 1/12 per frame
        assert est == pytest.approx(true, rel=0.05)


# --- detection ------------------------------------------------------------------------

@pytest.mark.parametrize("mode", ["diff", "lag", "background"])
def test_subpixel_centroid_of_moving_ellipse_all_modes(mode):
    # 8 x 6 px ellipse moving 2.37 px/frame: a difference-image centroid would be biased
    # by half the motion (~1.2 px); the current-frame barycentre is not
    obj = SynthObject(60.3, 100.7, 2.37, 0.61, 4.0, 3.0, -50.0)
    det, out = run([obj], DetectConfig(mode=mode))
    e, fp = errors(out, 0)
    assert len(e) >= 25
    rms = math.sqrt((e ** 2).sum(1).mean())
    assert rms < 0.15, rms
    assert np.all(np.abs(e.mean(0)) < 0.08)
    # lag (30 frames) and background modes difference against old positions of the object:
    # those ghost boxes stay for many frames and may, rarely, hold a 3-pixel 4.5-sigma noise
    # cluster in the current frame
    assert fp <= (0 if mode == "diff" else 1)


def test_threshold_adapts_to_noise_level():
    obj = SynthObject(100, 100, 2.0, 0.0, 3.0, 3.0, -60.0)
    thr = {}
    for noise in (1.0, 4.0):
        det, _ = run([obj], DetectConfig(k_sigma=5.0, min_threshold=2.0), noise=noise)
        thr[noise] = det.threshold
    # the difference of two frames has sigma sqrt(2) * noise, halved by 2x2 averaging
    for noise, t in thr.items():
        assert t == pytest.approx(5.0 * math.sqrt(2) * noise / 2, rel=0.15)
    assert thr[4.0] > 3 * thr[1.0]


def test_noise_alone_gives_no_detections_and_faint_object_is_found():
    det, out = run([], DetectConfig(), n=40, noise=3.0)
    assert sum(len(b) for _, b, _ in out) <= 1
    obj = SynthObject(150, 90, 1.5, 1.0, 3.0, 3.0, 25.0)  # bright, 25 grey levels, noise 3
    det, out = run([obj], DetectConfig(), n=40, noise=3.0)
    e, fp = errors(out, 0)
    assert len(e) >= 36 and fp <= 1


def test_stationary_object_is_not_detected_and_lag_mode_catches_slow_motion():
    still = SynthObject(100, 160, 0.0, 0.0, 4.0, 4.0, -60.0)
    _, out = run([still], DetectConfig(mode="diff"))
    assert sum(len(b) for _, b, _ in out) == 0
    # 0.3 px/frame: consecutive frames differ by < threshold at the edge; 6 frames back do not
    slow = SynthObject(100, 160, 0.3, 0.0, 2.0, 2.0, -30.0)
    _, out_d = run([slow], DetectConfig(mode="diff"), n=40)
    _, out_l = run([slow], DetectConfig(mode="lag", lag_frames=6), n=40)
    n_d = len(errors(out_d, 0)[0])
    n_l = len(errors(out_l, 0)[0])
    assert n_l >= 30 and n_l > n_d + 10


def test_ghost_of_far_lag_position_is_rejected():
    # lag 5 at 6 px/frame: the old position is 30 px away and a separate blob; only the
    # current position may be reported
    obj = SynthObject(60, 160, 6.0, 0.0, 3.0, 3.0, -60.0)
    _, out = run([obj], DetectConfig(mode="lag", lag_frames=5), n=30)
    e, fp = errors(out, 0)
    assert fp == 0 and len(e) >= 24


def test_masks_exclude_outside_circle_and_polygon():
    inside = SynthObject(100, 160, 2.0, 0.0, 3.0, 3.0, -60.0)
    outside = SynthObject(5, 5, 1.0, 0.0, 3.0, 3.0, 60.0)  # outside the lens circle mask
    masked = SynthObject(230, 230, 1.0, 1.0, 3.0, 3.0, -60.0)
    mask = circle_mask()
    cv2.fillPoly(mask, [np.array([[200, 200], [280, 200], [280, 280], [200, 280]])], 0)
    _, out = run([inside, outside, masked], DetectConfig(), mask=mask)
    found = {0: 0, 1: 0, 2: 0}
    for _, blobs, truth in out:
        for b in blobs:
            d = [math.hypot(b.u_px - r["u_px"], b.v_px - r["v_px"]) for r in truth]
            found[int(np.argmin(d))] += 1
    assert found[0] >= 25 and found[1] == 0 and found[2] == 0


def test_frame_with_too_many_blobs_is_skipped_and_counted():
    objs = [SynthObject(60 + 20 * i, 80 + 20 * j, 1.5, 0.0, 2.0, 2.0, -60.0)
            for i in range(6) for j in range(6)]
    det, out = run(objs, DetectConfig(max_blobs_per_frame=10), n=5)
    assert det.skipped_frames == 4 and all(len(b) == 0 for _, b, _ in out)


def test_keyframe_pattern_is_binarized_again_not_skipped():
    # from frame 20 on, a codec keyframe's new quantization pattern: one 8 x 8 block in 12
    # of the sky offset by +-11..12.5 grey levels, kept by the following frames (P-frames
    # copy the static sky); against the lag reference (frames before 20) every such block
    # is a changed region. The moving object (60 grey levels) must still be found in those
    # frames, at the threshold raised for them, and no block reported
    obj = SynthObject(90.0, 120.0, 1.5, 0.5, 2.5, 2.5, -60.0)
    rng = np.random.default_rng(3)
    pattern = np.zeros((H, W), np.float32)
    by, bx = np.nonzero(rng.random((H // 8, W // 8)) < 1 / 12)
    for y, x in zip(by, bx):
        pattern[8 * y:8 * y + 8, 8 * x:8 * x + 8] = rng.choice([-1, 1]) * rng.uniform(11, 12.5)
    # none on the object's path: a block beside its lag ghost is structure in the current
    # frame (the sky-plane test measures it), which is not what this test is about
    pattern[104:160, 72:176] = 0
    assert np.count_nonzero(pattern[::8, ::8]) > 60
    cfg = DetectConfig(max_blobs_per_frame=15, hold_frames=0)
    det = FrameDetector(circle_mask(), cfg)
    found = fp = 0
    for i, img, truth in render_frames(50, [obj], width_px=W, height_px=H, seed=4):
        if i >= 20:
            img = np.clip(img.astype(np.float32) + pattern, 0, 255).astype(np.uint8)
        blobs = det.process(img)
        if i >= 20:
            u, v = truth[0]["u_px"], truth[0]["v_px"]
            near = [b for b in blobs if math.hypot(b.u_px - u, b.v_px - v) <= 2.0]
            found += bool(near)
            fp += len(blobs) - len(near)
    assert det.overload_frames >= 20 and det.skipped_frames == 0
    assert found == 30 and fp == 0


def test_hold_keeps_measuring_an_object_that_stops_for_hold_frames():
    # moves 2 px/frame for frames 0-9, then stands still (last position of frame 9)
    class Stop(SynthObject):
        def center(self, i):
            return super().center(min(i, 9))

    obj = Stop(100.3, 150.6, 2.0, 0.5, 3.0, 3.0, -60.0)
    counts = {}
    for hold in (0, 8):
        _, out = run([obj], DetectConfig(mode="diff", hold_frames=hold), n=30)
        e_frames = [i for i, blobs, truth in out for b in blobs
                    if math.hypot(b.u_px - truth[0]["u_px"], b.v_px - truth[0]["v_px"]) < 0.3]
        counts[hold] = e_frames
    assert max(counts[0]) == 9  # the last frame that differs from its predecessor
    assert max(counts[8]) == 17 and set(range(1, 18)) <= set(counts[8])


def test_lag_mode_detects_from_the_second_frame():
    obj = SynthObject(100, 150, 2.0, 0.0, 3.0, 3.0, -60.0)
    _, out = run([obj], DetectConfig(mode="lag", lag_frames=20), n=10)
    assert [i for i, b, _ in out if b] == list(range(1, 10))


def test_extended_two_tone_object_gets_its_area_centroid():
    # a 60 x 16 px object, its left half darker (-80 grey levels) than its right (-60): the
    # contrast-weighted barycentre is pulled ~1.4 px toward the dark half; an extended
    # object's weights are capped at its interior contrast (its silhouette's area centroid)
    from skyfix.detect.core import _coverage_weights

    rng = np.random.default_rng(3)
    sky = np.full((H, W), 150.0)
    x0, y0, w, h = 120, 150, 60, 16
    cur = sky.copy()
    cur[y0:y0 + h, x0:x0 + w // 2] -= 80
    cur[y0:y0 + h, x0 + w // 2:x0 + w] -= 60
    frames = [np.clip(f + rng.normal(0, 1.5, f.shape), 0, 255).astype(np.uint8)
              for f in (sky, cur)]
    det = FrameDetector(circle_mask(), DetectConfig(mode="diff"))
    det.process(frames[0])
    blobs = det.process(frames[1])
    big = max(blobs, key=lambda b: b.area_px)
    u_true = x0 + (w - 1) / 2
    assert abs(big.u_px - u_true) < 0.8, big
    assert abs(big.v_px - (y0 + (h - 1) / 2)) < 0.3, big
    # what plain contrast weighting gives on the same pixels
    a = np.concatenate([np.full(w // 2, 80.0), np.full(w // 2, 60.0)])
    xs = np.arange(w, dtype=float)
    u_contrast = x0 + (xs * a).sum() / a.sum()
    assert abs(u_contrast - u_true) > 1.3
    assert abs(big.u_px - u_true) < 0.6 * abs(u_contrast - u_true)
    # a small blurred dot (no interior) keeps its contrast weights (sub-pixel estimator)
    dot = np.array([10.0, 40.0, 80.0, 41.0, 9.0])
    assert np.array_equal(_coverage_weights(dot), dot)


def test_fast_median_and_quantile_equal_numpy_to_the_bit():
    """The per-blob sky fit and coverage weights use partition-based _median / _quantile25;
    they must give numpy's values exactly (detections unchanged by the speed-up)."""
    from skyfix.detect.core import _median, _quantile25

    rng = np.random.default_rng(7)
    for t in range(3000):
        n = int(rng.integers(1, 300))
        x = rng.normal(0.0, float(rng.choice([0.3, 5.0, 80.0])), n)
        if t % 4 == 0:
            x = np.round(x)  # ties, as in integer grey levels
        assert _median(x.copy()) == float(np.median(x))
        x32 = np.abs(x).astype(np.float32)
        assert _quantile25(x32.copy()) == float(np.quantile(x32, 0.25))


def test_band_cache_matches_the_border_band():
    from skyfix.detect.core import _band

    for hh, ww in [(12, 12), (13, 40), (60, 7), (5, 5), (4, 9), (3, 30)]:
        ys, xs, A, AtA, flat = _band(hh, ww)
        band = np.zeros((hh, ww), bool)
        band[:2] = band[-2:] = True
        band[:, :2] = band[:, -2:] = True
        ey, ex = np.nonzero(band)
        assert np.array_equal(ys, ey) and np.array_equal(xs, ex)
        assert np.array_equal(A, np.stack([np.ones(len(ex)), ex, ey], 1))
        assert np.array_equal(AtA, A.T @ A)
        assert np.array_equal(flat, ys * ww + xs)


def test_plane_closed_form_matches_lstsq():
    """The cached-inverse and the closed-form 3x3 solves give the least-squares plane."""
    from skyfix.detect.core import _band, _plane, _solve3

    rng = np.random.default_rng(3)
    for hh, ww in [(12, 12), (40, 17), (150, 210)]:
        ys, xs, A, AtA, _ = _band(hh, ww)
        z = 80 + 0.3 * xs - 0.7 * ys + rng.normal(0, 2, len(xs))
        ref = np.linalg.lstsq(A, z, rcond=None)[0]
        assert np.allclose(_plane(A, z, AtA), ref, rtol=0, atol=1e-9)
        keep = rng.random(len(xs)) < 0.6
        ref2 = np.linalg.lstsq(A[keep], z[keep], rcond=None)[0]
        assert np.allclose(_plane(A[keep], z[keep]), ref2, rtol=0, atol=1e-9)
    # a degenerate ring (all points on one column): no plane, the median level instead
    A1 = np.stack([np.ones(5), np.full(5, 3.0), np.arange(5.0)], 1)
    assert _solve3(A1.T @ A1, A1.T @ np.arange(5.0)) is None
    assert _plane(A1, np.array([1.0, 2, 9, 4, 5]))[0] == 4.0


# --- static clutter: not held, not searched wider ------------------------------------------

def _spot(img, u, v, amp, sigma=1.5):
    """Add a Gaussian spot of peak ``amp`` grey levels centred at (u, v) (pixel centres)."""
    y, x = np.mgrid[0:img.shape[0], 0:img.shape[1]]
    img += amp * np.exp(-((x - u) ** 2 + (y - v) ** 2) / (2 * sigma ** 2))


def _flicker_frames(n, seed=4):
    """A fixed dark spot whose contrast flickers (-40 / -75 grey levels) in frames 0-3 of
    every 12 (a skyline corner that the difference sees now and then), and one drifting
    0.05 px/frame with the same flicker (a distant aircraft flying nearly head-on)."""
    rng = np.random.default_rng(seed)
    for i in range(n):
        img = np.full((H, W), 150.0) + rng.normal(0, 1.0, (H, W))
        amp = -75.0 if i % 12 in (0, 2) else -40.0
        _spot(img, 100.3, 150.6, amp)
        _spot(img, 200.0 + 0.05 * i, 120.0 + 0.02 * i, amp)
        yield i, np.clip(img, 0, 255).astype(np.uint8)


def test_static_flicker_is_not_held_but_a_slow_drift_is():
    found = {}
    for static in (0, 30):
        cfg = DetectConfig(mode="diff", hold_frames=60, static_frames=static)
        det = FrameDetector(circle_mask(), cfg)
        hits = {"still": set(), "drift": set()}
        for i, img in _flicker_frames(150):
            for b in det.process(img):
                if math.hypot(b.u_px - 100.3, b.v_px - 150.6) < 1.0:
                    hits["still"].add(i)
                if math.hypot(b.u_px - (200.0 + 0.05 * i), b.v_px - (120.0 + 0.02 * i)) < 1.0:
                    hits["drift"].add(i)
        found[static] = {k: len(v & set(range(60, 150))) / 90 for k, v in hits.items()}
    # without the rule both are held in (nearly) every frame between the steps
    assert found[0]["still"] > 0.9 and found[0]["drift"] > 0.9, found
    # with it the still spot is reported only where the difference finds it (the flicker:
    # 4 frames in 12), the drifting one is still held
    assert found[30]["still"] < 0.45, found
    assert found[30]["drift"] > 0.9, found


def test_wide_retry_skipped_at_a_swaying_tree_not_for_an_aircraft():
    """A tree (a swaying crown on a still trunk that reaches beyond the ROI) becomes static
    clutter: its region is no longer searched again wider; a large aircraft crossing open sky
    is measured exactly as without the rule."""
    y, x = np.mgrid[0:H, 0:W]

    def frames(n):
        rng = np.random.default_rng(5)
        for i in range(n):
            img = np.full((H, W), 150.0) + rng.normal(0, 1.0, (H, W))
            du = 3 * ((i % 4) - 1.5)  # the crown sways +-4.5 px
            img[140:290, 94:106] -= 70.0  # the trunk
            img -= 70.0 * (((x - 100 - du) / 25.0) ** 2 + ((y - 140) / 25.0) ** 2 <= 1)
            if i >= 240:  # an aircraft-sized ellipse from frame 240 on, 3 px/frame
                u, v = 190 + 3 * (i - 240), 70.0
                img -= 60.0 * (((x - u) / 22.0) ** 2 + ((y - v) / 6.0) ** 2 <= 1)
            yield i, np.clip(img, 0, 255).astype(np.uint8)

    res = {}
    for cl in (0, 100):
        det = FrameDetector(circle_mask(150), DetectConfig(mode="diff", clutter_frames=cl,
                                                           hold_frames=0))
        wide = {"tree": 0, "air": 0}
        orig = det._object

        def obj(gray, X0, Y0, X1, Y1, x0, y0, x1, y1, orig=orig, wide=wide):
            if 64 in (x0 - X0, X1 - x1, y0 - Y0, Y1 - y1):  # a widened retry
                wide["tree" if x1 < 150 else "air"] += 1
            return orig(gray, X0, Y0, X1, Y1, x0, y0, x1, y1)

        det._object = obj
        air = []
        for i, img in frames(270):
            if i == 150:
                for k in wide:
                    wide[k] = 0  # count from frame 150 on (clutter map built)
            for b in det.process(img):
                if i >= 240 and abs(b.v_px - 70.0) < 3 and b.u_px > 160:
                    air.append((i, b.u_px, b.v_px, b.area_px))
        res[cl] = (dict(wide), air)
        if cl:
            assert det._box_clutter(36, 55, 64, 85)  # the crown's edges, work pixels
            assert not det._box_clutter(95, 30, 125, 40)  # the aircraft's path
            assert det.is_clutter(124.0, 140.0) and not det.is_clutter(230.0, 70.0)
    assert res[0][0]["tree"] > 50, res[0][0]
    assert res[100][0]["tree"] < res[0][0]["tree"] / 4, res[100][0]
    # the aircraft is measured the same with and without the rule
    assert len(res[0][1]) >= 25 and res[0][1] == res[100][1]



def _wing_over_building(gap_px: float):
    """A 60 x 6 px bar (a wing, -30 grey) moving down 2 px/frame behind a static darker
    block (a building above the skyline, inside the sky mask, -45 grey), mode "lag" (8
    frames). Returns per frame 17-23 (the bar touching the block) the centroid error (px)
    of the largest blob near the bar against the bar's visible pixels."""
    rng = np.random.default_rng(11)
    sky = np.full((H, W), 150.0)
    sky[170:186, 150:186] -= 45.0          # the building: static, in every frame
    det = FrameDetector(circle_mask(), DetectConfig(mode="lag", lag_frames=8,
                                                    static_gap_px=gap_px))
    errs = []
    for i in range(24):
        img = sky.copy()
        bar = np.zeros((H, W), bool)
        bar[130 + 2 * i:136 + 2 * i, 110:170] = True
        bar[170:186, 150:186] = False      # hidden behind the building
        img[bar] = 120.0
        frame = np.clip(img + rng.normal(0, 1.5, img.shape), 0, 255).astype(np.uint8)
        blobs = det.process(frame)
        if i >= 17:
            ys, xs = np.nonzero(bar)
            near = [b for b in blobs if abs(b.v_px - ys.mean()) < 30]
            assert near, i
            b = max(near, key=lambda b: b.area_px)
            errs.append(math.hypot(b.u_px - xs.mean(), b.v_px - ys.mean()))
    return np.array(errs)


def test_extended_object_touching_static_structure_keeps_its_own_centroid():
    # the building differs from the sky plane more than the wing does and joins it in the
    # object test; with static_gap_px > 0 only the part near the frame's changed pixels is
    # the object (the atsugi roll-out at site B: centroid 18-40 px off without it)
    errs = _wing_over_building(2.0)
    assert errs.max() < 5.0 and errs.mean() < 3.0, errs
    # the same frames without the rule (the default for now): the building drags the
    # centroid ~20 px
    old = _wing_over_building(0.0)
    assert old.mean() > 10.0, old


def test_band_cache_stays_within_its_byte_budget():
    """Thousands of ROI shapes (a tree-filled 10-minute video) keep the band cache within
    ``_BAND_CACHE_MAX_BYTES``, and a band built again after a clear is the same."""
    from skyfix.detect import core

    first = [a.copy() for a in core._band(40, 70)]
    built = 0
    for hh in range(5, 97):
        for ww in range(5, 97):
            built += sum(a.nbytes for a in core._band(hh, ww))
    assert built > 2 * core._BAND_CACHE_MAX_BYTES  # the budget was needed
    cached = sum(a.nbytes for hit in core._BAND_CACHE.values() for a in hit)
    assert cached == core._band_cache_bytes
    assert 0.5 * core._BAND_CACHE_MAX_BYTES < cached <= core._BAND_CACHE_MAX_BYTES
    assert (96, 96) in core._BAND_CACHE and (40, 70) not in core._BAND_CACHE  # LRU order
    for a, b in zip(core._band(40, 70), first):
        np.testing.assert_array_equal(a, b)
    big = core._band(150, 170)  # a large ROI: built, not cached
    assert (150, 170) not in core._BAND_CACHE and len(big[0]) == 2 * 2 * (150 + 170) - 16


def test_roi_margin_scales_with_the_lens_resolution():
    # MAX_GROW_PX was tuned at REF_PX_PER_DEG; a lens of twice the px/deg (a 1920 px
    # fish-eye) sees a close aircraft twice as many pixels across and gets twice that
    # margin; the smallest margin and the wide retry stay, and a blunter lens keeps them all
    from skyfix.camera import Camera, Equidistant
    from skyfix.detect.core import MAX_GROW_PX, MIN_GROW_PX, REF_PX_PER_DEG, WIDE_GROW_PX
    from skyfix.detect.video_detect import lens_px_per_deg

    cam = Camera(Equidistant(px_per_deg=2 * REF_PX_PER_DEG, cx_px=959.5, cy_px=959.5),
                 width_px=1920, height_px=1920)
    k = lens_px_per_deg(cam) / REF_PX_PER_DEG
    assert k == pytest.approx(2.0)
    sharp = FrameDetector(circle_mask(), DetectConfig(), px_scale=k)
    assert sharp._grow == (MIN_GROW_PX, 2 * MAX_GROW_PX)
    assert sharp._grow_wide == WIDE_GROW_PX
    sharper = FrameDetector(circle_mask(), DetectConfig(), px_scale=3.0)
    assert sharper._grow[1] == sharper._grow_wide == 3 * MAX_GROW_PX
    for blunt in (1.0, 0.5):
        d = FrameDetector(circle_mask(), DetectConfig(), px_scale=blunt)
        assert d._grow == (MIN_GROW_PX, MAX_GROW_PX) and d._grow_wide == WIDE_GROW_PX


def test_largest_blob_scales_with_the_lens_resolution():
    # max_area_px is a solid angle at REF_PX_PER_DEG: an aircraft overhead that a 1920 px
    # lens sees as 60 000 px was dropped as too large at 40 000 px (BENCHMARKS.md "A
    # 1920 x 1920 camera, round 2"); twice the px/deg allows four times the area
    big = SynthObject(100.0, 160.0, 3.0, 0.0, a_px=40.0, b_px=25.0, contrast=-70.0)
    cfg = DetectConfig(max_area_px=1500.0)
    assert math.pi * 40 * 25 > cfg.max_area_px

    def areas(px_scale):
        det = FrameDetector(circle_mask(), cfg, px_scale=px_scale)
        got = []
        for i, img, _ in render_frames(20, [big], width_px=W, height_px=H, noise_sigma=2.0,
                                       seed=3):
            got += [b.area_px for b in det.process(img) if i >= 8]
        return det, got

    det1, blunt = areas(1.0)
    det2, sharp = areas(2.0)
    assert det1.config.max_area_px == 1500.0 and det2.config.max_area_px == 6000.0
    assert cfg.max_area_px == 1500.0  # the caller's config is not changed
    assert not any(a > 1500.0 for a in blunt)
    assert len(sharp) >= 10 and np.median(sharp) == pytest.approx(math.pi * 40 * 25, rel=0.15)


def test_frame_counted_time_constants_follow_the_frame_rate():
    # hold_frames, static_frames and clutter_frames count frames at 30 frames/s: the same
    # seconds at 60 frames/s; 29.97 (or jittered 30) and slower video keep the tuned counts
    c = DetectConfig()
    assert c.at_frame_rate(29.97) is c and c.at_frame_rate(30.6) is c
    assert c.at_frame_rate(10.0) is c and c.at_frame_rate(25.0) is c
    c60 = c.at_frame_rate(60.0)
    assert (c60.hold_frames, c60.static_frames, c60.clutter_frames) == (
        2 * c.hold_frames, 2 * c.static_frames, 2 * c.clutter_frames)
    assert c60.lag_frames == c.lag_frames          # the lags stay in frames
    c50 = c.at_frame_rate(50.0)
    assert c50.hold_frames == 100 * c.hold_frames // 60 and c50.static_frames == 50
    off = DetectConfig(hold_frames=0).at_frame_rate(60.0)
    assert off.hold_frames == 0
