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

    for hh, ww in [(12, 12), (13, 40), (60, 7)]:
        ys, xs, A = _band(hh, ww)
        band = np.zeros((hh, ww), bool)
        band[:2] = band[-2:] = True
        band[:, :2] = band[:, -2:] = True
        ey, ex = np.nonzero(band)
        assert np.array_equal(ys, ey) and np.array_equal(xs, ex)
        assert np.array_equal(A, np.stack([np.ones(len(ex)), ex, ey], 1))
