"""Source sound power along the located flight path, and single-event noise metrics.

See docs/noise.md. Main entry points: :func:`skyfix.noise.analysis.analyse_noise`,
:func:`skyfix.noise.levels.read_levels_csv`, :func:`skyfix.noise.filters.analyse_wav`,
:func:`skyfix.noise.acoustics.air_absorption_db_per_m`.
"""

from skyfix.noise.acoustics import (
    a_weighting_db, air_absorption_db_per_m, exact_midband_hz, speed_of_sound_mps,
)
from skyfix.noise.analysis import Atmosphere, NoiseOptions, NoiseResult, Receiver, analyse_noise
from skyfix.noise.levels import LevelSeries, read_levels_csv
from skyfix.noise.metrics import EventMetrics, event_metrics
from skyfix.noise.propagation import Path3D, solve_emission_time

__all__ = [
    "a_weighting_db", "air_absorption_db_per_m", "exact_midband_hz", "speed_of_sound_mps",
    "Atmosphere", "NoiseOptions", "NoiseResult", "Receiver", "analyse_noise", "LevelSeries",
    "read_levels_csv", "EventMetrics", "event_metrics", "Path3D", "solve_emission_time",
]
