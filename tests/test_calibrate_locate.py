"""Locating with the recovered calibration is as good as with the true one (within 20%)."""

import numpy as np
import pytest

from skyfix.calibrate.experiment import locate_experiment


@pytest.mark.slow
def test_recovered_calibration_locates_within_20_percent_of_true():
    # three sites, each with the install errors, each calibrated from one ADS-B pass
    # (3 m position noise, 25-ft altitude steps); a different flight is then located
    runs = [locate_experiment(seed=s) for s in range(5)]
    ratios = np.array([r.ratio for r in runs])
    # every seed within 20 % (the target; 20 of 20 seeds in bench/bench_calibrate.py)
    assert ratios.max() <= 1.2
    for r in runs:
        # the written (uncalibrated) install is far worse: the comparison can fail
        assert r.rms_written_m > 5 * r.rms_true_m
    assert np.median([max(abs(h) for h in r.heading_err_deg) for r in runs]) < 0.05
