"""noise.toml: receivers, their recordings, the atmosphere and analysis options.

::

    [atmosphere]
    temperature_c = 15.0        # air temperature, C
    humidity_pct = 70.0         # relative humidity, %
    pressure_kpa = 101.325      # ambient pressure, kPa

    [analysis]                  # all optional
    ground = "none"             # none | +3 | +6 | image
    ref_distance_m = 100.0
    min_snr_db = 10.0           # rows/bands less than this above the L90 background: invalid
    subtract_background = true  # energetic subtraction of the L90 background
    angle_bin_deg = 10.0
    la_absorption_hz = 1000.0   # absorption frequency used when only LA was measured
    bands = "octave"            # octave | third  (WAV analysis)
    interval_s = 0.125          # WAV analysis interval
    band_min_hz = 50.0
    band_max_hz = 10000.0

    [[receivers]]
    name = "M1"
    lat_deg = 35.0              # WGS84; or east_m, north_m, up_m in the survey's ENU frame
    lon_deg = 139.0
    alt_m = 12.0                # ellipsoidal height of the microphone
    height_m = 1.2              # microphone height above ground (image ground model)
    level_sigma_db = 0.5        # 1-sigma of the measured levels (sound level meter)
    levels = "m1_levels.csv"    # a level table (see skyfix.noise.levels), or:
    # wav = "m1.wav"; start_unix_s = 1.7e9; calibration_db = 120.0; channel = 0
    # or calibration_wav = "cal.wav"; calibrator_db = 94.0; calibrator_hz = 1000.0
    stamp = "centre"            # level table times mark interval centre | start | end

Paths are relative to the file's folder.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

from skyfix.fsutil import load_toml
from skyfix.errors import ConfigError
from skyfix.frames import Geodetic
from skyfix.noise.analysis import Atmosphere, NoiseOptions, Receiver
from skyfix.noise.propagation import GROUND_MODELS

__all__ = ["NoiseConfig", "load_noise_config", "build_receiver"]


@dataclass
class NoiseConfig:
    atmosphere: Atmosphere
    options: NoiseOptions
    receivers: list[Receiver]
    fraction: int = 1
    interval_s: float = 0.125


def _num(d: dict, key: str, file, where: str, default=None, lo=-math.inf, hi=math.inf) -> float:
    full = f"{where}.{key}" if where else key
    if key not in d:
        if default is None:
            raise ConfigError(file, full, "a number (missing key)")
        return float(default)
    v = d[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ConfigError(file, full, "a finite number", v)
    if not lo <= v <= hi:
        raise ConfigError(file, full, f"a number in [{lo}, {hi}]", v)
    return float(v)


RECEIVER_KEYS = frozenset({
    "name", "lat_deg", "lon_deg", "alt_m", "east_m", "north_m", "up_m", "height_m",
    "level_sigma_db", "levels", "wav", "start_unix_s", "calibration_db", "channel",
    "calibration_wav", "calibrator_db", "calibrator_hz", "stamp"})
ANALYSIS_KEYS = frozenset({
    "ground", "ref_distance_m", "min_snr_db", "subtract_background", "angle_bin_deg",
    "la_absorption_hz", "bands", "interval_s", "band_min_hz", "band_max_hz",
    "level_sigma_db"})
ATMOSPHERE_KEYS = frozenset({"temperature_c", "humidity_pct", "pressure_kpa"})
TOP_KEYS = frozenset({"atmosphere", "analysis", "receivers"})


def _known(d: dict, keys, file, where: str) -> None:
    """A key not in ``keys`` (a typo would silently fall back to a default) is an error."""
    import difflib

    for k in d:
        if k not in keys:
            near = difflib.get_close_matches(k, sorted(keys), n=1)
            hint = f" (did you mean {near[0]!r}?)" if near else ""
            raise ConfigError(file, f"{where}.{k}" if where else k,
                              f"one of the keys {sorted(keys)}{hint}", k)


def _recording(root: Path, spec: dict, key: str, file, where: str) -> Path:
    p = root / str(spec[key])
    if not p.is_file():  # without a file the spec came from command-line flags
        raise ConfigError(file, f"{where}.{key}" if file else "--" + key.replace("_", "-"),
                          "an existing file"
                          + (" (relative paths: to the noise.toml's folder)" if file else ""),
                          str(p))
    return p


def build_receiver(spec: dict, file, where: str, root: Path, *, fraction: int, interval_s: float,
                   band_range_hz: tuple[float, float], level_sigma_db: float = 0.0) -> Receiver:
    """One receiver from a dict of noise.toml keys (see module docstring); reads its levels."""
    from skyfix.noise.filters import analyse_wav, calibration_from_wav
    from skyfix.noise.levels import levels_from_frame, read_levels_csv

    if file is not None:
        _known(spec, RECEIVER_KEYS, file, where)
    name = spec.get("name", where)
    if not isinstance(name, str) or not name:
        raise ConfigError(file, f"{where}.name", "a non-empty string", name)
    geo = enu = None
    if "lat_deg" in spec or "lon_deg" in spec:
        geo = Geodetic(_num(spec, "lat_deg", file, where, lo=-90, hi=90),
                       _num(spec, "lon_deg", file, where, lo=-180, hi=360),
                       _num(spec, "alt_m", file, where))
    elif "east_m" in spec:
        enu = tuple(_num(spec, k, file, where) for k in ("east_m", "north_m", "up_m"))
    else:
        raise ConfigError(file, where, "a position: lat_deg, lon_deg, alt_m or east_m, north_m, "
                                       "up_m")
    stamp = spec.get("stamp", "centre")
    if stamp not in ("centre", "start", "end"):
        raise ConfigError(file, f"{where}.stamp", "'centre', 'start' or 'end'", stamp)
    if "levels" in spec:
        lv = read_levels_csv(_recording(root, spec, "levels", file, where), stamp)
    elif "wav" in spec:
        t0 = _num(spec, "start_unix_s", file, where)
        if "calibration_db" in spec:
            cal = _num(spec, "calibration_db", file, where)
        elif "calibration_wav" in spec:
            cal = calibration_from_wav(_recording(root, spec, "calibration_wav", file, where),
                                       _num(spec, "calibrator_db", file, where, 94.0),
                                       _num(spec, "calibrator_hz", file, where, 1000.0))
        else:
            raise ConfigError(file, f"{where}.calibration_db",
                              "calibration_db, or calibration_wav with calibrator_db")
        ch = spec.get("channel", 0)
        if isinstance(ch, bool) or not isinstance(ch, int) or ch < 0:
            raise ConfigError(file, f"{where}.channel", "a channel number 0, 1, ...", ch)
        df = analyse_wav(_recording(root, spec, "wav", file, where), cal, t0_unix_s=t0,
                         fraction=fraction,
                         interval_s=interval_s, f_lo_hz=band_range_hz[0],
                         f_hi_hz=band_range_hz[1], channel=ch)
        lv = levels_from_frame(df, root / str(spec["wav"]))
    else:
        raise ConfigError(file, where, "a recording: levels = \"file.csv\" or wav = \"file.wav\"")
    return Receiver(name, lv, geodetic=geo, enu_m=enu,
                    height_m=_num(spec, "height_m", file, where, 1.2, lo=0.0),
                    level_sigma_db=_num(spec, "level_sigma_db", file, where, level_sigma_db,
                                        lo=0.0))


def parse_options(a: dict, file) -> tuple[NoiseOptions, int, float, tuple[float, float], float]:
    _known(a, ANALYSIS_KEYS, file, "analysis")
    ground = str(a.get("ground", "none"))
    if ground not in GROUND_MODELS:
        raise ConfigError(file, "analysis.ground", f"one of {GROUND_MODELS}", ground)
    bands = a.get("bands", "octave")
    if bands not in ("octave", "third"):
        raise ConfigError(file, "analysis.bands", "'octave' or 'third'", bands)
    snr = a.get("min_snr_db", 10.0)
    if snr is not None and (isinstance(snr, bool) or not isinstance(snr, (int, float))):
        raise ConfigError(file, "analysis.min_snr_db", "a number", snr)
    sub = a.get("subtract_background", True)
    if not isinstance(sub, bool):
        raise ConfigError(file, "analysis.subtract_background", "true or false", sub)
    opts = NoiseOptions(
        ground=ground,
        ref_distance_m=_num(a, "ref_distance_m", file, "analysis", 100.0, lo=1e-3),
        min_snr_db=None if snr is None else float(snr),
        angle_bin_deg=_num(a, "angle_bin_deg", file, "analysis", 10.0, lo=0.1, hi=180.0),
        la_absorption_hz=_num(a, "la_absorption_hz", file, "analysis", 1000.0, lo=1.0),
        subtract_background=sub)
    rng = (_num(a, "band_min_hz", file, "analysis", 50.0, lo=10.0),
           _num(a, "band_max_hz", file, "analysis", 10000.0, hi=20000.0))
    return (opts, 1 if bands == "octave" else 3,
            _num(a, "interval_s", file, "analysis", 0.125, lo=1e-3, hi=60.0), rng,
            _num(a, "level_sigma_db", file, "analysis", 0.0, lo=0.0))


def load_noise_config(path: str | Path) -> NoiseConfig:
    """Load and validate a noise.toml; reads (and for WAV files analyses) every recording."""
    path = Path(path)
    doc = load_toml(path)
    _known(doc, TOP_KEYS, path, "")
    a = doc.get("atmosphere", {})
    if not isinstance(a, dict):
        raise ConfigError(path, "atmosphere", "a table [atmosphere]")
    _known(a, ATMOSPHERE_KEYS, path, "atmosphere")
    atm = Atmosphere(_num(a, "temperature_c", path, "atmosphere", 15.0, lo=-60, hi=60),
                     _num(a, "humidity_pct", path, "atmosphere", 70.0, lo=0, hi=100),
                     _num(a, "pressure_kpa", path, "atmosphere", 101.325, lo=20, hi=120))
    an = doc.get("analysis", {})
    if not isinstance(an, dict):
        raise ConfigError(path, "analysis", "a table [analysis]")
    opts, fraction, interval, rng, lsig = parse_options(an, path)
    recs = doc.get("receivers")
    if not isinstance(recs, list) or not recs:
        raise ConfigError(path, "receivers", "at least one [[receivers]] table")
    for i, r in enumerate(recs):
        if not isinstance(r, dict):
            raise ConfigError(path, f"receivers[{i}]", "a [[receivers]] table", r)
    receivers = [build_receiver(r, path, f"receivers[{i}]", path.parent, fraction=fraction,
                                interval_s=interval, band_range_hz=rng, level_sigma_db=lsig)
                 for i, r in enumerate(recs)]
    names = [r.name for r in receivers]
    if len(set(names)) != len(names):
        raise ConfigError(path, "receivers", "unique receiver names", names)
    return NoiseConfig(atm, opts, receivers, fraction, interval)
