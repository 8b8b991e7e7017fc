"""Frame timing: fit frame time against frame number (or sensor time) on the lower envelope.

Host-side stamps (``time.time()`` when a frame reaches the program) are the true capture
time plus a delay that is never negative and jitters by milliseconds. Like meteor-camera
stations, we fit a straight line ``t = a + b * x`` (x = frame number counting dropped frames,
or the camera's own sensor clock) through the *least-delayed* frames: a low-quantile linear
regression (``quantile`` 0.05; 0 would be the strict lower envelope), solved as a linear
programme. The fitted stamps carry the jitter-free timing of the sensor; the constant part of
the delay (the minimum latency) remains, like any fixed offset of the site clock.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["TimingFit", "fit_frame_times", "quantile_line"]


@dataclass
class TimingFit:
    """Result of :func:`fit_frame_times`.

    Attributes
    ----------
    method : "frame_number" (host stamps vs frame number) or "sensor" (vs sensor time)
        or "raw" (too few frames to fit)
    frame_number : (N,) int, nominal frame number from the first frame, dropped ones counted
    t_fitted_unix_s : (N,) fitted stamps, strictly increasing
    period_s : fitted frame period (seconds per frame number)
    dropped_frames : frames missing between the first and the last
    delay_* : host stamp minus fitted stamp (seconds): median, 95th percentile, max
    """

    method: str
    frame_number: np.ndarray
    t_fitted_unix_s: np.ndarray
    intercept_unix_s: float
    slope: float
    period_s: float
    dropped_frames: int
    delay_median_s: float
    delay_p95_s: float
    delay_max_s: float
    quantile: float

    def summary(self) -> dict:
        return {"method": self.method, "intercept_unix_s": self.intercept_unix_s,
                "slope": self.slope, "period_s": self.period_s, "quantile": self.quantile,
                "dropped_frames": int(self.dropped_frames),
                "delay_median_s": self.delay_median_s, "delay_p95_s": self.delay_p95_s,
                "delay_max_s": self.delay_max_s}


def quantile_line(x: np.ndarray, y: np.ndarray, quantile: float = 0.05) -> tuple[float, float]:
    """Linear quantile regression ``y ~ a + b x`` (minimizes the pinball loss).

    Solved exactly as a linear programme (HiGHS). Returns (a, b).
    """
    from scipy.optimize import linprog
    from scipy.sparse import csr_matrix, hstack, identity

    x = np.asarray(x, float)
    y = np.asarray(y, float)
    n = len(x)
    xm, xs = x.mean(), (x.std() or 1.0)
    ym = y.min()
    xn = (x - xm) / xs
    yn = y - ym
    # variables: a, b (free), u+ (n), u- (n) >= 0 ;  a + b xn + u+ - u- = yn
    c = np.concatenate([[0.0, 0.0], np.full(n, quantile), np.full(n, 1.0 - quantile)])
    A = hstack([csr_matrix(np.column_stack([np.ones(n), xn])), identity(n, format="csr"),
                -identity(n, format="csr")], format="csr")
    bounds = [(None, None), (None, None)] + [(0, None)] * (2 * n)
    res = linprog(c, A_eq=A, b_eq=yn, bounds=bounds, method="highs")
    if not res.success:  # pragma: no cover - LP is always feasible
        b = np.polyfit(xn, yn, 1)
        a0, b0 = float(b[1]), float(b[0])
    else:
        a0, b0 = float(res.x[0]), float(res.x[1])
    slope = b0 / xs
    return a0 + ym - slope * xm, slope


def _summary_delays(d: np.ndarray) -> tuple[float, float, float]:
    return float(np.median(d)), float(np.quantile(d, 0.95)), float(d.max())


def _assign(t: np.ndarray, a: float, b: float) -> np.ndarray:
    """Frame numbers of stamps ``t`` given the line ``t = a + b n``.

    Delays are >= 0 above the lower envelope: a frame up to 0.8 periods late keeps its
    number, one 0.2 periods early (below the quantile line) too. A collision means the
    earlier frame was late (delays only make frames look later): walking backwards, it is
    pushed down so numbers stay strictly increasing.
    """
    guess = np.floor((t - a) / b + 0.2).astype(np.int64)
    for i in range(len(t) - 2, -1, -1):
        if guess[i] >= guess[i + 1]:
            guess[i] = guess[i + 1] - 1
    return guess - guess[0]


def fit_frame_times(t_host_unix_s, nominal_fps: float, sensor_t_s=None,
                    quantile: float = 0.05) -> TimingFit:
    """Fit the frame times of one segment.

    Parameters
    ----------
    t_host_unix_s : (N,) host stamps at capture, UTC POSIX seconds
    nominal_fps : the camera's nominal frame rate (frames per second)
    sensor_t_s : (N,) the camera's own frame times (any epoch, seconds), or None. Used when
        finite and strictly increasing: host time is then fitted against sensor time.
    quantile : quantile of the delay the line runs through (small: least-delayed frames)
    """
    t = np.asarray(t_host_unix_s, float)
    n = len(t)
    period = 1.0 / float(nominal_fps)
    if n == 0:
        raise ValueError("fit_frame_times: no frames")
    sensor = None
    if sensor_t_s is not None:
        s = np.asarray(sensor_t_s, float)
        if len(s) == n and np.all(np.isfinite(s)) and (n < 2 or np.all(np.diff(s) > 0)):
            sensor = s
    if n < 3:
        num = np.arange(n)
        if sensor is not None and n == 2:
            num = np.array([0, max(1, int(round((sensor[1] - sensor[0]) / period)))])
        elif n == 2:
            num = np.array([0, max(1, int(round((t[1] - t[0]) / period)))])
        fitted = t.copy()
        if n == 2 and fitted[1] <= fitted[0]:
            fitted[1] = fitted[0] + period * num[1]
        return TimingFit("raw", num, fitted, float(t[0]), period, period,
                         int(num[-1] - (n - 1)), 0.0, 0.0, 0.0, quantile)
    if sensor is not None:
        a, b = quantile_line(sensor - sensor[0], t, quantile)
        fitted = a + b * (sensor - sensor[0])
        sensor_period = float(np.median(np.diff(sensor)))
        num = np.rint((sensor - sensor[0]) / sensor_period).astype(np.int64)
        num = np.maximum.accumulate(np.maximum(num, np.arange(n)))  # strictly increasing
        for i in range(1, n):
            if num[i] <= num[i - 1]:
                num[i] = num[i - 1] + 1
        d = t - fitted
        med, p95, mx = _summary_delays(d)
        return TimingFit("sensor", num, fitted, float(a), float(b), float(b * sensor_period),
                         int(num[-1] - (n - 1)), med, p95, mx, quantile)
    # host stamps vs frame number. Bootstrap over growing windows: number the frames with
    # the current line, fit the line through the least-delayed ones, widen the window. A
    # window is short enough that the nominal period's error cannot shift a frame number.
    end = min(n, 32)
    r = t[:end] - t[0]
    b = period
    a = float(t[0] + np.min(r - b * np.rint(r / b)))  # least-delayed phase of the first frames
    while True:
        num = _assign(t[:end], a, b)
        a, b = quantile_line(num, t[:end], quantile)
        if end == n:
            break
        end = min(n, end * 4)
    for _ in range(3):
        guess = _assign(t, a, b)
        if np.array_equal(guess, num):
            break
        num = guess
        a, b = quantile_line(num, t, quantile)
    fitted = a + b * num
    d = t - fitted
    med, p95, mx = _summary_delays(d)
    return TimingFit("frame_number", num, fitted, float(a), float(b), float(b),
                     int(num[-1] - (n - 1)), med, p95, mx, quantile)
