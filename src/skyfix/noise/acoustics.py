"""Acoustic reference formulas: bands, A-weighting, speed of sound, ISO 9613-1 absorption.

Pure, vectorized functions. Frequencies in Hz, levels in dB, temperatures in degrees Celsius
at the edges (``temperature_c``) and kelvin inside.

References
----------
IEC 61260-1:2014 (base-ten octave ratio G = 10^(3/10), exact midband frequencies),
IEC 61672-1:2013 Annex E (A-weighting), ISO 9613-1:1993 (atmospheric absorption).
"""

from __future__ import annotations

import math
import re

import numpy as np

__all__ = [
    "G_BASE10", "P_REF_PA", "NOMINAL_THIRD_OCTAVE_HZ", "exact_midband_hz", "band_index",
    "nominal_hz", "band_edges_hz", "band_label", "parse_band_label", "a_weighting_db",
    "speed_of_sound_mps", "air_absorption_db_per_m",
]

G_BASE10 = 10.0 ** 0.3          # octave frequency ratio, IEC 61260-1 base-ten system
P_REF_PA = 20e-6                # reference sound pressure, Pa

# Nominal (preferred) midband frequencies of the one-third-octave bands, IEC 61260-1 Annex E;
# band index k: exact midband = 1000 * G^(k/3).
NOMINAL_THIRD_OCTAVE_HZ: dict[int, float] = dict(zip(range(-20, 14), (
    10.0, 12.5, 16.0, 20.0, 25.0, 31.5, 40.0, 50.0, 63.0, 80.0, 100.0, 125.0, 160.0, 200.0,
    250.0, 315.0, 400.0, 500.0, 630.0, 800.0, 1000.0, 1250.0, 1600.0, 2000.0, 2500.0, 3150.0,
    4000.0, 5000.0, 6300.0, 8000.0, 10000.0, 12500.0, 16000.0, 20000.0)))


def exact_midband_hz(k) -> np.ndarray:
    """Exact midband frequency of one-third-octave band index ``k`` (k=0: 1 kHz), Hz."""
    return 1000.0 * G_BASE10 ** (np.asarray(k, float) / 3.0)


def band_index(f_hz) -> np.ndarray:
    """One-third-octave band index of a nominal or exact midband frequency (int array)."""
    return np.rint(10.0 * np.log10(np.asarray(f_hz, float) / 1000.0)).astype(int)


def nominal_hz(k: int) -> float:
    """Nominal midband frequency of one-third-octave band index ``k`` (10 Hz .. 20 kHz)."""
    if k not in NOMINAL_THIRD_OCTAVE_HZ:
        raise ValueError(f"band index {k} outside 10 Hz .. 20 kHz")
    return NOMINAL_THIRD_OCTAVE_HZ[k]


def band_edges_hz(fm_hz, fraction: int) -> tuple[np.ndarray, np.ndarray]:
    """Lower and upper band-edge frequencies of 1/``fraction``-octave bands at ``fm_hz``."""
    fm = np.asarray(fm_hz, float)
    g = G_BASE10 ** (1.0 / (2.0 * fraction))
    return fm / g, fm * g


def band_label(k: int) -> str:
    """Column label of band ``k``: ``63Hz``, ``1000Hz``, ``31.5Hz``."""
    f = nominal_hz(k)
    return f"{f:g}Hz"


_LABEL_RE = re.compile(r"^(\d+(?:\.\d+)?)(k?)Hz$")


def parse_band_label(label: str) -> int | None:
    """Band index of a label such as ``63Hz``, ``1000Hz``, ``1kHz``, ``31.5Hz``; else None."""
    m = _LABEL_RE.match(label)
    if not m:
        return None
    f = float(m.group(1)) * (1000.0 if m.group(2) else 1.0)
    if f <= 0:
        return None
    k = int(band_index(f))
    if k not in NOMINAL_THIRD_OCTAVE_HZ or abs(math.log10(f / NOMINAL_THIRD_OCTAVE_HZ[k])) > 0.02:
        return None
    return k


# IEC 61672-1:2013 Annex E, equations (E.1)-(E.6).
_F1, _F2, _F3, _F4 = 20.598997, 107.65265, 737.86223, 12194.217
_A1000 = -2.000


def a_weighting_db(f_hz) -> np.ndarray:
    """A-weighting relative response in dB at ``f_hz`` (IEC 61672-1 Annex E, 0 dB at 1 kHz)."""
    f2 = np.asarray(f_hz, float) ** 2
    with np.errstate(divide="ignore"):
        ra = (_F4 ** 2 * f2 ** 2) / ((f2 + _F1 ** 2) * np.sqrt((f2 + _F2 ** 2) * (f2 + _F3 ** 2))
                                     * (f2 + _F4 ** 2))
        return 20.0 * np.log10(ra) - _A1000


def a_weighting_zpk() -> tuple[np.ndarray, np.ndarray, float]:
    """Analog A-weighting filter (zeros, poles, gain) in rad/s, 0 dB at 1 kHz."""
    w = 2.0 * np.pi * np.array([_F1, _F2, _F3, _F4])
    z = np.zeros(4)
    p = -np.array([w[0], w[0], w[1], w[2], w[3], w[3]])
    k = w[3] ** 2 * 10.0 ** (-_A1000 / 20.0)
    return z, p, float(k)


def speed_of_sound_mps(temperature_c) -> np.ndarray:
    """Speed of sound in dry air, c = 331.3 sqrt(1 + T/273.15) m/s, ``temperature_c`` in C."""
    t = np.asarray(temperature_c, float)
    if np.any(t <= -273.15):
        raise ValueError(f"temperature_c must be above absolute zero, got {temperature_c}")
    return 331.3 * np.sqrt(1.0 + t / 273.15)


# ISO 9613-1:1993 constants.
_T0_K = 293.15      # reference air temperature
_T01_K = 273.16     # triple-point isotherm temperature
_PR_KPA = 101.325   # reference ambient pressure


def air_absorption_db_per_m(f_hz, temperature_c, humidity_pct, pressure_kpa=101.325) -> np.ndarray:
    """Pure-tone atmospheric absorption coefficient alpha in dB/m after ISO 9613-1:1993.

    Equations (3)-(5) and Annex B (B.1)-(B.3): oxygen and nitrogen relaxation frequencies
    from the molar concentration of water vapour, which comes from relative humidity via the
    saturation vapour pressure. For a fractional-octave band, evaluate at the exact midband
    frequency (ISO 9613-1 clause 8.2.1).

    Parameters
    ----------
    f_hz : frequency, Hz
    temperature_c : air temperature, degrees Celsius
    humidity_pct : relative humidity, percent (0-100)
    pressure_kpa : ambient atmospheric pressure, kPa
    """
    f = np.asarray(f_hz, float)
    t = np.asarray(temperature_c, float) + 273.15
    hr = np.asarray(humidity_pct, float)
    pa = np.asarray(pressure_kpa, float)
    if np.any(hr < 0) or np.any(hr > 100):
        raise ValueError(f"humidity_pct must be in [0, 100], got {humidity_pct}")
    if np.any(pa <= 0):
        raise ValueError(f"pressure_kpa must be positive, got {pressure_kpa}")
    c = -6.8346 * (_T01_K / t) ** 1.261 + 4.6151            # (B.3)
    h = hr * 10.0 ** c * (_PR_KPA / pa)                        # (B.1), percent
    pr = pa / _PR_KPA
    fro = pr * (24.0 + 4.04e4 * h * (0.02 + h) / (0.391 + h))                       # (3)
    frn = pr * (t / _T0_K) ** -0.5 * (9.0 + 280.0 * h * np.exp(
        -4.170 * ((t / _T0_K) ** (-1.0 / 3.0) - 1.0)))                               # (4)
    return 8.686 * f ** 2 * (                                                        # (5)
        1.84e-11 / pr * (t / _T0_K) ** 0.5
        + (t / _T0_K) ** -2.5 * (0.01275 * np.exp(-2239.1 / t) / (fro + f ** 2 / fro)
                                 + 0.1068 * np.exp(-3352.0 / t) / (frn + f ** 2 / frn)))
