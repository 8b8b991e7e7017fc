"""RTS smoother and its process-noise choice (skyfix.fuse.smooth) on analytic tracks."""

import numpy as np
import pytest

from skyfix.errors import ConfigError
from skyfix.fuse.config import FuseConfig
from skyfix.fuse.smooth import _peak_log, local_process_noise, rts_smooth

GRID = (0.003, 0.03, 0.3, 3.0, 30.0)


def _track(seed=0, dt=0.1, n=400, sigma=1.0, turn_from=None, accel=15.0):
    """A 70 m/s straight flight; from epoch ``turn_from`` on, a turn at ``accel`` m/s^2
    (a circle). Returns t, truth (E, 3), measurements, R (E, 3, 3)."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) * dt
    v = 70.0
    p = np.column_stack([v * t, np.zeros(n), 100 + 0 * t])
    if turn_from is not None:
        t0 = t[turn_from]
        r = v ** 2 / accel
        a = (t[turn_from:] - t0) * v / r
        p[turn_from:, 0] = v * t0 + r * np.sin(a)
        p[turn_from:, 1] = r * (1 - np.cos(a))
    R = np.tile(sigma ** 2 * np.eye(3), (n, 1, 1))
    return t, p, p + rng.normal(0, sigma, (n, 3)), R


def test_peak_log_recovers_the_vertex_of_a_parabola_in_log_q():
    g = np.array(GRID)
    for q0 in (0.01, 0.2, 7.0):
        ll = -(np.log(g) - np.log(q0)) ** 2
        assert _peak_log(g, ll) == pytest.approx(q0, rel=1e-9)
    # at the grid's end: the end value (no extrapolation)
    assert _peak_log(g, -(np.log(g) - np.log(1e-6)) ** 2) == pytest.approx(g[0])
    assert _peak_log(g, -(np.log(g) - np.log(1e3)) ** 2) == pytest.approx(g[-1])


def test_q_epoch_constant_equals_the_one_value_grid():
    t, _, z, R = _track()
    a = rts_smooth(t, z, R, (0.3,))
    b = rts_smooth(t, z, R, q_epoch=np.full(len(t), 0.3))
    np.testing.assert_allclose(a.p_enu, b.p_enu, atol=1e-9)
    np.testing.assert_allclose(a.cov, b.cov, atol=1e-9)
    assert b.q == pytest.approx(0.3)
    with pytest.raises(ValueError):
        rts_smooth(t, z, R, q_epoch=np.full(len(t), -1.0))


def test_local_q_is_low_on_the_straight_part_and_high_in_the_turn():
    t, _, z, R = _track(turn_from=200, accel=3.0)
    q = local_process_noise(t, z, R, GRID, window_s=6.0)
    assert np.median(q[:120]) < 0.1
    assert np.median(q[280:]) > 3.0
    qg = local_process_noise(t, z, R, GRID, window_s=np.inf)
    assert np.ptp(qg) == 0 and q[:120].max() < qg[0] < q[280:].min()


def test_local_q_smooths_the_straight_part_better_than_one_q_per_track():
    t, p, z, R = _track(seed=3, turn_from=200, accel=3.0)
    glob = rts_smooth(t, z, R, GRID)
    loc = rts_smooth(t, z, R, q_epoch=local_process_noise(t, z, R, GRID, window_s=6.0))

    def rms(s, sl):
        return np.sqrt(np.mean(np.sum((s.p_enu[sl] - p[sl]) ** 2, -1)))

    straight, turn = slice(0, 150), slice(250, None)
    assert rms(loc, straight) < 0.8 * rms(glob, straight)
    assert rms(loc, turn) < 1.1 * rms(glob, turn)
    # not overconfident where q was lowered (the truth's q is 0 there, the grid's floor not)
    e2 = np.sum((loc.p_enu[straight] - p[straight]) ** 2, -1).mean()
    tr = np.trace(loc.cov[straight, :3, :3], axis1=1, axis2=2).mean()
    assert e2 / tr < 1.3


def test_local_q_finds_the_density_of_a_random_walk_and_its_covariance_is_honest():
    # truth drawn from the model itself: white acceleration of density q_true
    rng = np.random.default_rng(7)
    dt, n, q_true, sigma = 0.1, 3000, 0.3, 0.5
    v = np.array([70.0, 0.0, 0.0]) + np.cumsum(rng.normal(0, np.sqrt(q_true * dt), (n, 3)), 0)
    p = np.cumsum(v * dt, 0)
    t = np.arange(n) * dt
    R = np.tile(sigma ** 2 * np.eye(3), (n, 1, 1))
    z = p + rng.normal(0, sigma, (n, 3))
    q = local_process_noise(t, z, R, GRID, window_s=30.0)
    assert 0.1 < np.median(q) < 0.9
    sm = rts_smooth(t, z, R, q_epoch=q)
    e2 = np.sum((sm.p_enu - p) ** 2, -1).mean()
    tr = np.trace(sm.cov[:, :3, :3], axis1=1, axis2=2).mean()
    assert 0.8 < e2 / tr < 1.25
    # smoothing helps: well below the raw measurement error (3 sigma^2)
    assert e2 < 0.5 * 3 * sigma ** 2


def test_window_key_is_validated():
    assert FuseConfig.from_dict({"process_noise_window_s": 8}).process_noise_window_s == 8.0
    with pytest.raises(ConfigError):
        FuseConfig.from_dict({"process_noise_window_s": -1})


def test_robust_smoother_down_weights_an_outlier_the_gate_would_reject():
    t, p, z, R = _track(seed=5, sigma=0.5)
    z = z.copy()
    z[200] += (0.0, 0.0, 20.0)            # one point 40 sigma off
    q = np.full(len(t), 0.003)
    plain = rts_smooth(t, z, R, q_epoch=q)
    rob = rts_smooth(t, z, R, q_epoch=q, robust=True)
    near = slice(190, 211)
    e_plain = np.abs(plain.p_enu[near, 2] - p[near, 2]).max()
    e_rob = np.abs(rob.p_enu[near, 2] - p[near, 2]).max()
    assert e_plain > 0.3 and e_rob < 0.2 * e_plain
    # no outlier: robust and plain agree (the 0.999 gate is rarely reached)
    t, p, z, R = _track(seed=6, sigma=0.5)
    a = rts_smooth(t, z, R, q_epoch=np.full(len(t), 0.003))
    b = rts_smooth(t, z, R, q_epoch=np.full(len(t), 0.003), robust=True)
    assert np.abs(a.p_enu - b.p_enu).max() < 0.05


def test_robust_smoother_does_not_lose_a_turn_its_process_noise_did_not_expect(monkeypatch):
    # a 15 m/s^2 turn from epoch 200 under a process noise set for straight flight: every
    # innovation of the turn is beyond the gate; down-weighting them all would let the
    # filter coast straight on, ever farther from the measurements (a circuit's track in
    # BENCHMARKS "Low signal-to-noise blobs and tree pieces", 483 m off); after
    # ROBUST_MAX_RUN_S of them it takes them in
    import skyfix.fuse.smooth as sm

    t, p, z, R = _track(seed=7, sigma=0.3, turn_from=200)
    q = np.full(len(t), 0.003)
    plain = rts_smooth(t, z, R, q_epoch=q)
    rob = rts_smooth(t, z, R, q_epoch=q, robust=True)
    e_plain = np.linalg.norm(plain.p_enu - p, axis=1)
    e_rob = np.linalg.norm(rob.p_enu - p, axis=1)
    assert e_rob[250:].max() < 2.0 * e_plain[250:].max() + 1.0, (e_rob.max(), e_plain.max())
    monkeypatch.setattr(sm, "ROBUST_MAX_RUN_S", np.inf)
    lost = rts_smooth(t, z, R, q_epoch=q, robust=True)
    e_lost = np.linalg.norm(lost.p_enu - p, axis=1)
    assert e_lost[250:].max() > 10 * e_rob[250:].max(), (e_lost.max(), e_rob.max())
