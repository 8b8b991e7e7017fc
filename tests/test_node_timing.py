"""Frame timing fit, clock state parsing, CPU temperature, backoff."""

import random

import numpy as np
import pytest

from skyfix.node.clock import (clock_sync_state, parse_chronyc_tracking_csv,
                               parse_timesync_status)
from skyfix.node.health import cpu_temperature_c
from skyfix.node.timing import fit_frame_times, quantile_line
from skyfix.node.uploader import Backoff

MS = 1e-3


def synthetic_stamps(seed, n=1800, fps_true=30.0, drops=50, outlier_rate=0.01):
    rng = np.random.default_rng(seed)
    k = np.sort(rng.choice(n + drops, n, replace=False))
    true = 1.8e9 + k / fps_true
    host = true + rng.exponential(3 * MS, n)
    host += (rng.random(n) < outlier_rate) * rng.uniform(0, 30 * MS, n)
    return k - k[0], true, host


def test_quantile_line_exact_on_a_line_with_positive_noise():
    x = np.arange(200.0)
    rng = np.random.default_rng(3)
    y = 5.0 + 0.25 * x + np.where(rng.random(200) < 0.5, 0.0, rng.uniform(0, 2, 200))
    a, b = quantile_line(x, y, 0.02)
    assert a == pytest.approx(5.0, abs=1e-6) and b == pytest.approx(0.25, abs=1e-8)


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("fps_true", [30.0, 29.97])
def test_fit_recovers_frame_numbers_drops_and_sub_ms_timing(seed, fps_true):
    k, true, host = synthetic_stamps(seed, fps_true=fps_true)
    fit = fit_frame_times(host, nominal_fps=30.0)
    assert fit.method == "frame_number"
    np.testing.assert_array_equal(fit.frame_number, k)
    assert fit.dropped_frames == k[-1] - (len(k) - 1)
    err = fit.t_fitted_unix_s - true
    # a constant latency (the delay quantile) remains; the jitter is gone
    assert np.std(host - true) > 3 * MS
    assert np.abs(err - np.median(err)).max() < 0.2 * MS
    assert 0 <= np.median(err) < 1 * MS
    assert fit.period_s == pytest.approx(1 / fps_true, rel=1e-5)
    assert np.all(np.diff(fit.t_fitted_unix_s) > 0)


def test_fit_against_sensor_time():
    rng = np.random.default_rng(7)
    k = np.sort(rng.choice(650, 600, replace=False))
    sensor = 1234.5 + k / 30.0 * (1 + 40e-6)  # sensor clock runs 40 ppm fast
    true = 1.8e9 + k / 30.0
    host = true + rng.exponential(4 * MS, 600)
    fit = fit_frame_times(host, 30.0, sensor_t_s=sensor)
    assert fit.method == "sensor"
    assert fit.dropped_frames == k[-1] - k[0] - 599
    err = fit.t_fitted_unix_s - true
    assert np.abs(err - np.median(err)).max() < 0.3 * MS


def test_fit_tiny_segments():
    f1 = fit_frame_times([10.0], 30)
    assert f1.t_fitted_unix_s.tolist() == [10.0] and f1.dropped_frames == 0
    f2 = fit_frame_times([10.0, 10.0 + 2 / 30], 30)
    assert f2.dropped_frames == 1


CHRONY = ("A29FC87B,ntp1.example.org,2,1797060000.123456789,0.000012000,-0.000003,0.000020,"
          "-11.5,-0.002,0.015,0.004000,0.000500,1025.3,Normal\n")
TIMESYNC = """       Server: 192.168.1.1 (ntp.example.org)
Poll interval: 34min 8s (min: 32s; max 34min 8s)
         Leap: normal
      Stratum: 3
Root distance: 12.5ms (max: 5s)
       Offset: -1.234ms
        Delay: 5.678ms
"""


def test_parse_chrony():
    s = parse_chronyc_tracking_csv(CHRONY)
    assert s["source"] == "chrony" and s["stratum"] == 2 and s["synchronized"] is True
    assert s["offset_s"] == pytest.approx(-12e-6)  # clock 12 us slow -> offset -12 us
    assert s["max_error_s"] == pytest.approx(12e-6 + 0.0005 + 0.002)


def test_parse_timesyncd():
    s = parse_timesync_status(TIMESYNC)
    assert s["stratum"] == 3 and s["offset_s"] == pytest.approx(-1.234e-3)
    assert s["root_distance_s"] == pytest.approx(12.5e-3)


def test_clock_state_falls_back_and_never_raises():
    def runner(outputs):
        return lambda cmd: outputs.get(cmd[0] + " " + cmd[1])

    assert clock_sync_state(runner({"chronyc -c": CHRONY}))["source"] == "chrony"
    assert clock_sync_state(runner({"chronyc -c": "garbage",
                                    "timedatectl timesync-status": TIMESYNC}))["source"] == "timesyncd"
    s = clock_sync_state(runner({}))
    assert s["source"] == "unknown" and s["offset_s"] is None


def test_cpu_temperature(tmp_path):
    for i, (kind, milli) in enumerate([("acpitz", "30000"), ("cpu-thermal", "51234")]):
        z = tmp_path / f"thermal_zone{i}"
        z.mkdir()
        (z / "type").write_text(kind + "\n")
        (z / "temp").write_text(milli + "\n")
    assert cpu_temperature_c(tmp_path) == pytest.approx(51.234)
    assert cpu_temperature_c(tmp_path / "none") is None


def test_backoff_exponential_with_jitter_and_cap():
    b = Backoff(1.0, 30.0, rng=random.Random(0))
    d = [b.next_delay_s() for _ in range(10)]
    for i, x in enumerate(d):
        cap = min(30.0, 2.0 ** i)
        assert 0.5 * cap <= x <= cap
    assert len(set(round(x, 6) for x in d)) == len(d)  # jittered
    b.reset()
    assert b.next_delay_s() <= 1.0
