"""Digital A-weighting and fractional-octave band filters, and calibrated WAV analysis.

Filters are scipy.signal designs in second-order sections:

- A-weighting: the IEC 61672-1 analog prototype (four zeros at 0, poles at 20.6, 107.7,
  737.9 and 12194 Hz) mapped by the bilinear transform. Tested against the standard's
  table; the bilinear transform's warping limits it near Nyquist (use fs >= 44.1 kHz).
- Bands: order-3 Butterworth band-pass filters (6 poles) with -3 dB points at the
  IEC 61260-1 band edges fm * G^(+-1/(2b)), tested against the class 1 attenuation limits.
  Low bands are filtered after decimation (factors of 2, FIR anti-alias filter) so that every
  band is designed at a sample rate of at least 16 times its upper edge where possible.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy import signal
from scipy.io import wavfile

from skyfix.errors import DataError
from skyfix.noise.acoustics import (
    a_weighting_zpk, band_edges_hz, band_index, band_label, exact_midband_hz,
)

__all__ = ["a_weighting_sos", "band_sos", "band_indices", "read_wav", "calibration_from_wav",
           "analyse_wav", "analyse_signal"]


def a_weighting_sos(fs_hz: float) -> np.ndarray:
    """A-weighting digital filter (SOS) at sample rate ``fs_hz``, 0 dB at 1 kHz."""
    z, p, k = a_weighting_zpk()
    zd, pd, kd = signal.bilinear_zpk(z, p, k, fs_hz)
    sos = signal.zpk2sos(zd, pd, kd)
    _, h = signal.sosfreqz(sos, worN=[1000.0], fs=fs_hz)
    sos[0, :3] /= abs(h[0])  # exact 0 dB at 1 kHz despite warping
    return sos


def band_sos(k: int, fraction: int, fs_hz: float, order: int | None = None) -> np.ndarray:
    """Butterworth band-pass SOS for band index ``k`` (1/``fraction`` octave) at ``fs_hz``.

    Order 3 (6 poles) by default, 4 when the upper edge is above fs/6, where the bilinear
    transform's warping would otherwise cost the lower stop band its class 1 margin.
    """
    fm = float(exact_midband_hz(k))
    lo, hi = band_edges_hz(fm, fraction)
    if hi >= 0.5 * fs_hz:
        raise ValueError(f"band {band_label(k)} upper edge {hi:.0f} Hz is above Nyquist "
                         f"({0.5 * fs_hz:.0f} Hz)")
    if order is None:
        order = 4 if hi > fs_hz / 6 else 3
    return signal.butter(order, [float(lo), float(hi)], btype="bandpass", fs=fs_hz, output="sos")


def band_indices(fraction: int, f_lo_hz: float = 50.0, f_hi_hz: float = 10000.0) -> list[int]:
    """Band indices (one-third-octave numbering) of 1/``fraction`` octave bands in a range."""
    if fraction not in (1, 3):
        raise ValueError(f"fraction must be 1 (octave) or 3 (one-third octave), got {fraction}")
    ks = range(-20, 14)
    ks = [k for k in ks if f_lo_hz * 0.99 <= exact_midband_hz(k) <= f_hi_hz * 1.01]
    return [k for k in ks if fraction == 3 or k % 3 == 0]


def read_wav(path: str | Path, channel: int = 0) -> tuple[float, np.ndarray]:
    """Read a WAV file; returns (fs_hz, samples of ``channel`` normalized to full scale +-1)."""
    path = Path(path)
    try:
        fs, x = wavfile.read(path)
    except FileNotFoundError:
        raise
    except Exception as exc:
        raise DataError(path, f"not a readable WAV file: {exc}") from None
    if x.ndim == 2:
        if not 0 <= channel < x.shape[1]:
            raise DataError(path, f"has {x.shape[1]} channels; channel {channel} asked for")
        x = x[:, channel]
    elif channel != 0:
        raise DataError(path, f"is mono; channel {channel} asked for")
    if x.dtype == np.uint8:
        y = (x.astype(float) - 128.0) / 128.0
    elif np.issubdtype(x.dtype, np.integer):
        y = x.astype(float) / float(-np.iinfo(x.dtype).min)
    else:
        y = x.astype(float)
    if len(y) == 0:
        raise DataError(path, "WAV file has no samples")
    return float(fs), y


def calibration_from_wav(path: str | Path, calibrator_db: float, calibrator_hz: float = 1000.0
                         ) -> float:
    """Calibration offset (dB) from a recording of an acoustic calibrator.

    The offset C is such that ``L = 10 log10(mean(x^2)) + C`` for normalized samples x; the
    calibrator tone is isolated with the one-third-octave band filter around ``calibrator_hz``.
    """
    fs, x = read_wav(path)
    y = signal.sosfilt(band_sos(int(band_index(calibrator_hz)), 3, fs), x)
    y = y[int(0.5 * fs):] if len(y) > fs else y  # drop the filter's start transient
    ms = float(np.mean(y ** 2))
    if ms <= 0:
        raise DataError(path, "calibrator recording is silent")
    return float(calibrator_db - 10.0 * np.log10(ms))


def _decimated(x: np.ndarray, fs: float, q: int, cache: dict) -> tuple[np.ndarray, float]:
    if q == 1:
        return x, fs
    if q not in cache:
        prev, _ = _decimated(x, fs, q // 2, cache)
        cache[q] = signal.resample_poly(prev, 1, 2)  # Kaiser FIR, flat pass band
    return cache[q], fs / q


def analyse_signal(x: np.ndarray, fs_hz: float, calibration_db: float, *, fraction: int = 1,
                   interval_s: float = 0.125, f_lo_hz: float = 50.0, f_hi_hz: float = 10000.0,
                   t0_unix_s: float = 0.0):
    """Analyse a calibrated pressure signal into short-interval levels.

    Parameters
    ----------
    x : normalized samples (full scale +-1); pressure in Pa is ``x * 10^((C - 94)/20)``
    fs_hz : sample rate
    calibration_db : C, the level (dB re 20 uPa) of a signal with mean square 1
    fraction : 1 for octave, 3 for one-third-octave bands
    interval_s : averaging interval of each row
    t0_unix_s : time of the first sample

    Returns
    -------
    DataFrame with ``t_unix_s`` (interval centre), ``dt_s``, ``LA_dB`` (LAeq of the
    interval), ``LAFmax_dB`` (max of the fast, 125 ms, A-weighted level in the interval) and
    one ``L_<band>`` column per band (Leq of the interval, dB re 20 uPa).
    """
    import pandas as pd

    n_int = int(round(interval_s * fs_hz))
    if n_int < 1:
        raise ValueError(f"interval_s {interval_s} is shorter than one sample")
    n_rows = len(x) // n_int
    if n_rows < 1:
        raise ValueError("signal is shorter than one analysis interval")
    x = np.asarray(x, float)[: n_rows * n_int]

    def leq(y2: np.ndarray, n: int) -> np.ndarray:
        ms = y2[: n_rows * n].reshape(n_rows, n).mean(axis=1)
        with np.errstate(divide="ignore"):
            return 10.0 * np.log10(ms) + calibration_db

    out = {"t_unix_s": t0_unix_s + (np.arange(n_rows) + 0.5) * n_int / fs_hz,
           "dt_s": np.full(n_rows, n_int / fs_hz)}
    # A-weighting at >= 96 kHz, so that the bilinear warping stays small up to 16 kHz
    up = max(1, int(np.ceil(96000.0 / fs_hz)))
    xa = signal.resample_poly(x, up, 1) if up > 1 else x
    ya2 = signal.sosfilt(a_weighting_sos(fs_hz * up), xa) ** 2
    ms_a = ya2.reshape(n_rows, n_int * up).mean(axis=1)
    a = np.exp(-1.0 / (fs_hz * up * 0.125))
    laf = signal.lfilter([1.0 - a], [1.0, -a], ya2)
    with np.errstate(divide="ignore"):
        out["LA_dB"] = 10.0 * np.log10(ms_a) + calibration_db
        out["LAFmax_dB"] = (10.0 * np.log10(laf.reshape(n_rows, n_int * up).max(axis=1))
                            + calibration_db)
    cache: dict = {}
    for k in band_indices(fraction, f_lo_hz, f_hi_hz):
        _, hi = band_edges_hz(float(exact_midband_hz(k)), fraction)
        q = 1
        while fs_hz / (2 * q) >= 16 * hi and n_int % (2 * q) == 0 and q < 256:
            q *= 2
        if hi >= 0.45 * fs_hz:
            continue  # band not representable at this sample rate
        xq, fsq = _decimated(x, fs_hz, q, cache)
        y = signal.sosfilt(band_sos(k, fraction, fsq), xq)
        out[f"L_{band_label(k)}"] = leq(y ** 2, n_int // q)
    return pd.DataFrame(out)


def analyse_wav(path: str | Path, calibration_db: float, *, t0_unix_s: float, fraction: int = 1,
                interval_s: float = 0.125, f_lo_hz: float = 50.0, f_hi_hz: float = 10000.0,
                channel: int = 0):
    """Read a calibrated WAV file and analyse it with :func:`analyse_signal`."""
    fs, x = read_wav(path, channel)
    try:
        return analyse_signal(x, fs, calibration_db, fraction=fraction, interval_s=interval_s,
                              f_lo_hz=f_lo_hz, f_hi_hz=f_hi_hz, t0_unix_s=t0_unix_s)
    except ValueError as exc:
        raise DataError(path, str(exc)) from None

