"""The paper's boundary band and hue-histogram screening (section 3.2-3.3)."""

import math

import cv2
import numpy as np
import pytest

from skyfix.errors import ConfigError
from skyfix.identify.screen import (BoundaryBand, hist_correlation, hue_histogram,
                                    hue_histograms, hue_screen)


def _ray(az_deg, el_deg):
    a, e = np.radians(az_deg), np.radians(el_deg)
    return np.stack(np.broadcast_arrays(np.cos(e) * np.sin(a), np.cos(e) * np.cos(a),
                                        np.sin(e)), axis=-1)


def _crop(hue, sat=200, size=16, seed=0, spread=3):
    rng = np.random.default_rng(seed)
    h = np.clip(rng.normal(hue, spread, (size, size)), 0, 179).astype(np.uint8)
    hsv = np.dstack([h, np.full_like(h, sat), np.full_like(h, 180)])
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2BGR)


def test_hist_correlation_is_opencv_correl():
    rng = np.random.default_rng(3)
    a = rng.random((5, 32)).astype(np.float32)
    b = rng.random((4, 32)).astype(np.float32)
    c = hist_correlation(a, b)
    for i in range(5):
        for j in range(4):
            assert c[i, j] == pytest.approx(cv2.compareHist(a[i], b[j], cv2.HISTCMP_CORREL),
                                            abs=1e-6)


def test_hue_histogram_counts_every_pixel_in_the_hue_bin():
    h = hue_histogram(_crop(60, spread=0), bins=18)  # hue 60 of [0, 180) -> bin 6 of 18
    assert h.sum() == 16 * 16
    assert h[6] == 16 * 16
    assert hue_histogram(b"") is None


def test_screening_reproduces_the_paper_rule():
    # t: seed (CNN aircraft in the band) at 0; same-hue crops at 1.5 s and 3.4 s (chained
    # through 1.5 s: the reference is updated), 10 s (too late), a different hue at 0.5 s.
    crops = [_crop(20, seed=0), _crop(20, seed=1), _crop(20, seed=2), _crop(20, seed=3),
             _crop(110, seed=4)]
    t = np.array([0.0, 1.5, 3.4, 10.0, 0.5])
    seed = np.array([True, False, False, False, False])
    hists = hue_histograms(crops)
    lab = hue_screen(t, hists, seed)
    assert lab.tolist() == [True, True, True, False, False]
    # backward in time too: a seed at the end labels what came just before it
    lab = hue_screen(t[::-1].copy() * -1, hists[::-1], seed[::-1])
    assert lab[::-1].tolist() == [True, True, True, False, False]


def test_screening_threshold_and_window_are_inclusive_limits():
    base = np.zeros(10)
    base[2] = 1.0
    rng = np.random.default_rng(0)
    # construct histograms with a prescribed correlation to `base`
    def with_corr(r):
        n = rng.normal(size=10)
        n -= n.mean()
        b = base - base.mean()
        n -= b * (n @ b) / (b @ b)
        x = r * b / np.linalg.norm(b) + math.sqrt(1 - r * r) * n / np.linalg.norm(n)
        return x + 5.0
    hists = np.stack([base, with_corr(0.86), with_corr(0.84)])
    assert hist_correlation(hists[:1], hists[1:]).ravel() == pytest.approx([0.86, 0.84])
    lab = hue_screen(np.array([0.0, 2.0, 1.0]), hists, np.array([True, False, False]))
    assert lab.tolist() == [True, True, False]  # 0.86 >= 0.85 at exactly 2 s; 0.84 is not
    lab = hue_screen(np.array([0.0, 2.01, 1.0]), hists, np.array([True, False, False]))
    assert lab.tolist() == [True, False, False]


def test_elevation_band_and_line_band():
    band = BoundaryBand(elevation_deg=30.0)
    r = _ray(np.array([10.0, 10.0, 200.0, 5.0]), np.array([31.9, 32.1, 28.5, 60.0]))
    assert band.contains(r).tolist() == [True, False, True, False]
    # a track jumping across the band between two frames crosses it
    assert band.crossed_by(_ray(np.array([0.0, 0.0]), np.array([25.0, 35.0])))
    assert not band.crossed_by(_ray(np.array([0.0, 0.0]), np.array([35.0, 45.0])))
    # a line across the sky from azimuth 80 to 100 at 10 deg elevation
    line = BoundaryBand(line_deg=((80.0, 10.0), (100.0, 10.0)), half_width_deg=2.0)
    assert line.contains(_ray(np.array([90.0, 90.0, 270.0]), np.array([10.0, 14.0, 10.0]))
                         ).tolist() == [True, False, False]


def test_band_config_errors_name_the_key():
    with pytest.raises(ConfigError, match="band.line"):
        BoundaryBand.from_dict({"line": [[0, 10]]})
    with pytest.raises(ConfigError, match="half_width_deg"):
        BoundaryBand.from_dict({"elevation_deg": 30, "half_width_deg": -2})
    with pytest.raises(ConfigError, match="band"):
        BoundaryBand.from_dict({})
    assert BoundaryBand.from_dict({"elevation_deg": 20}).half_width_deg == 2.0
