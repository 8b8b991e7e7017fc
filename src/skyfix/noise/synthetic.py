"""Forward model: levels a receiver records from a moving point source of known power.

Used to test the back-propagation and to check a measurement set-up. The model runs forward
in emission time (no root finding): for each emission time t_e the source at p(t_e) with
band power levels L_W,b(theta) reaches the receiver at t_r = t_e + r/c with
L_p,b = L_W,b - 10 log10(4 pi r^2) - alpha_b r + dL_ground. Intensities are interpolated
onto a fine reception-time grid and averaged in energy over each interval.
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from skyfix.noise.acoustics import a_weighting_db, exact_midband_hz
from skyfix.noise.levels import LevelSeries, energy_sum_db
from skyfix.noise.propagation import ground_correction_db, spreading_db

__all__ = ["simulate_levels"]


def simulate_levels(position: Callable, velocity: Callable, t_emission_s: tuple[float, float],
                    receiver_m, bands: list[int], lw_db: Callable, atmosphere, *,
                    interval_s: float = 0.1, step_s: float = 0.002, ground: str = "none",
                    height_m: float = 1.2, background_db: float | None = 20.0,
                    record_s: tuple[float, float] | None = None) -> LevelSeries:
    """Simulate band levels at ``receiver_m`` (same Cartesian frame as ``position``).

    Parameters
    ----------
    position, velocity : callables t (N,) -> (N, 3), metres and m/s
    t_emission_s : (t0, t1) emission times the source sounds
    bands : one-third-octave band indices
    lw_db : callable (emission_angle_rad (N,), band index) -> L_W (N,), dB re 1 pW
    atmosphere : :class:`skyfix.noise.analysis.Atmosphere`
    background_db : steady background level added to every band (None: silence)
    record_s : (t0, t1) reception times recorded; default: while the source is heard
    """
    rcv = np.asarray(receiver_m, float)
    te = np.arange(t_emission_s[0], t_emission_s[1], step_s / 4)
    p = position(te)
    v = velocity(te)
    d = rcv - p
    r = np.linalg.norm(d, axis=-1)
    ang = np.arccos(np.clip(np.sum(v * d, -1) / (np.linalg.norm(v, axis=-1) * r), -1, 1))
    tr = te + r / atmosphere.c_mps
    f = exact_midband_hz(bands)
    alpha = atmosphere.alpha_db_per_m(f)
    gnd = ground_correction_db(ground, p, rcv, height_m, alpha)
    r0, r1 = (tr[0], tr[-1]) if record_s is None else record_s
    t0 = np.ceil(r0 / interval_s) * interval_s
    n_int = int(np.floor((r1 - t0) / interval_s))
    sub = int(round(interval_s / step_s))
    grid = t0 + (np.arange(n_int * sub) + 0.5) * (interval_s / sub)
    levels = np.empty((n_int, len(bands)))
    for b, k in enumerate(bands):
        lp = lw_db(ang, k) - spreading_db(r) - alpha[b] * r + gnd[:, b]
        inten = np.interp(grid, tr, 10.0 ** (lp / 10.0), left=0.0, right=0.0)
        if background_db is not None:
            inten = inten + 10.0 ** (background_db / 10.0)
        with np.errstate(divide="ignore"):
            levels[:, b] = 10.0 * np.log10(inten.reshape(n_int, sub).mean(axis=1))
    t = t0 + (np.arange(n_int) + 0.5) * interval_s
    la = energy_sum_db(levels + a_weighting_db(f)[None, :], axis=1)
    return LevelSeries(t, np.full(n_int, interval_s), la, list(bands), levels, None, "synthetic")
