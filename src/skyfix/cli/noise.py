"""``skyfix noise``: sound power along the located path, and single-event metrics.

Reads the located trajectory (a run folder's trajectory.csv), one or more receivers'
sound level recordings (level CSV or calibrated WAV) and the atmosphere; writes
``OUT/noise/`` (emission.csv, directivity.csv, events.csv, level_vs_angle_track<id>.png,
noise.json). Either give a noise.toml (``--config``, several receivers) or one receiver
with the flags. See docs/noise.md.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def _triple(text: str, what: str) -> tuple[float, float, float]:
    try:
        v = tuple(float(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{what}: expected three comma-separated numbers, "
                                         f"got {text!r}") from None
    if len(v) != 3:
        raise argparse.ArgumentTypeError(f"{what}: expected three numbers, got {text!r}")
    return v  # type: ignore[return-value]


def register(sub) -> None:
    p = sub.add_parser("noise", help="sound power along the located path, event metrics",
                       description=__doc__,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run", help="run folder with trajectory.csv, or a trajectory CSV")
    p.add_argument("-o", "--out", help="output folder (default RUN/noise)")
    p.add_argument("--config", help="noise.toml with receivers, atmosphere and options")
    g = p.add_argument_group("one receiver without a config file")
    g.add_argument("--levels", help="level CSV (t_unix_s, LA_dB and/or L_<f>Hz columns)")
    g.add_argument("--wav", help="calibrated WAV recording")
    g.add_argument("--wav-start-unix-s", type=float, help="UTC time of the WAV's first sample")
    g.add_argument("--calibration-db", type=float,
                   help="level (dB re 20 uPa) of a WAV signal with mean square 1 (full scale)")
    g.add_argument("--calibration-wav", help="recording of an acoustic calibrator")
    g.add_argument("--calibrator-db", type=float, default=94.0)
    g.add_argument("--receiver", type=lambda s: _triple(s, "--receiver"),
                   metavar="LAT,LON,ALT", help="microphone WGS84 position (deg, deg, m)")
    g.add_argument("--receiver-enu", type=lambda s: _triple(s, "--receiver-enu"),
                   metavar="E,N,U", help="microphone position in the survey ENU frame, m")
    g.add_argument("--name", default="M1", help="receiver name")
    g.add_argument("--height-m", type=float, default=1.2, help="microphone height above ground")
    g.add_argument("--level-sigma-db", type=float, default=0.0,
                   help="1-sigma uncertainty of the measured levels")
    g.add_argument("--stamp", choices=("centre", "start", "end"), default="centre",
                   help="what the level CSV's t_unix_s marks")
    g.add_argument("--bands", choices=("octave", "third"), default="octave",
                   help="WAV analysis bands")
    g.add_argument("--interval-s", type=float, default=0.125, help="WAV analysis interval")
    a = p.add_argument_group("atmosphere and options (override the config file)")
    a.add_argument("--temperature-c", type=float)
    a.add_argument("--humidity-pct", type=float)
    a.add_argument("--pressure-kpa", type=float)
    a.add_argument("--ground", choices=("none", "+3", "+6", "image"))
    a.add_argument("--ref-distance-m", type=float)
    a.add_argument("--min-snr-db", type=float)
    a.add_argument("--angle-bin-deg", type=float)
    p.set_defaults(func=run)


def _check_flags(args) -> None:
    """Range checks of the numeric flags, naming the flag (before any file is read)."""
    import math

    from skyfix.errors import ConfigError

    checks = (("--temperature-c", args.temperature_c, -60, 60, "a temperature in [-60, 60] C"),
              ("--humidity-pct", args.humidity_pct, 0, 100, "a relative humidity in [0, 100] %"),
              ("--pressure-kpa", args.pressure_kpa, 20, 120, "a pressure in [20, 120] kPa"),
              ("--ref-distance-m", args.ref_distance_m, 1e-9, math.inf, "a positive distance"),
              ("--angle-bin-deg", args.angle_bin_deg, 1e-9, 180, "a bin width in (0, 180] deg"),
              ("--min-snr-db", args.min_snr_db, -math.inf, math.inf, "a finite number of dB"),
              ("--interval-s", args.interval_s, 1e-9, 3600, "an interval in (0, 3600] s"),
              ("--height-m", args.height_m, 0, 1000, "a height in [0, 1000] m"),
              ("--level-sigma-db", args.level_sigma_db, 0, 20, "a 1-sigma in [0, 20] dB"),
              ("--calibration-db", args.calibration_db, 0, 200, "a level in [0, 200] dB"),
              ("--calibrator-db", args.calibrator_db, 0, 200, "a level in [0, 200] dB"))
    for flag, v, lo, hi, what in checks:
        if v is not None and not (math.isfinite(v) and lo <= v <= hi):
            raise ConfigError(None, flag, what, v)


def run(args) -> int:
    from dataclasses import replace

    from skyfix.errors import ConfigError, DataError
    from skyfix.fsutil import ensure_output_dir
    from skyfix.noise.analysis import Atmosphere, NoiseOptions, analyse_noise
    from skyfix.noise.config import build_receiver, load_noise_config
    from skyfix.noise.output import write_noise_outputs
    from skyfix.trajectory import read_trajectory_csv

    run_path = Path(args.run)
    traj_path = run_path / "trajectory.csv" if run_path.is_dir() else run_path
    if not traj_path.is_file():
        raise DataError(traj_path, "no trajectory table here (run `skyfix locate` first, or "
                                   "give a trajectory CSV)")
    _check_flags(args)
    out = ensure_output_dir(Path(args.out) if args.out else traj_path.parent / "noise",
                            "-o/--out")
    traj = read_trajectory_csv(traj_path)
    if args.config:
        cfg = load_noise_config(args.config)
        atm, opts, receivers = cfg.atmosphere, cfg.options, cfg.receivers
    else:
        if not (args.levels or args.wav):
            raise ConfigError(None, "--levels/--wav", "a recording (or --config noise.toml)")
        if (args.receiver is None) == (args.receiver_enu is None):
            raise ConfigError(None, "--receiver/--receiver-enu",
                              "exactly one microphone position")
        spec: dict = {"name": args.name, "height_m": args.height_m,
                      "level_sigma_db": args.level_sigma_db, "stamp": args.stamp}
        if args.receiver is not None:
            spec.update(zip(("lat_deg", "lon_deg", "alt_m"), args.receiver))
        else:
            spec.update(zip(("east_m", "north_m", "up_m"), args.receiver_enu))
        if args.levels:
            spec["levels"] = str(Path(args.levels).resolve())
        else:
            if args.wav_start_unix_s is None:
                raise ConfigError(None, "--wav-start-unix-s", "the UTC time of the first sample")
            spec.update(wav=str(Path(args.wav).resolve()), start_unix_s=args.wav_start_unix_s)
            if args.calibration_db is not None:
                spec["calibration_db"] = args.calibration_db
            elif args.calibration_wav:
                spec.update(calibration_wav=str(Path(args.calibration_wav).resolve()),
                            calibrator_db=args.calibrator_db)
            else:
                raise ConfigError(None, "--calibration-db", "a calibration offset or "
                                                            "--calibration-wav")
        receivers = [build_receiver(spec, None, "receiver", Path.cwd(),
                                    fraction=1 if args.bands == "octave" else 3,
                                    interval_s=args.interval_s,
                                    band_range_hz=(50.0, 10000.0))]
        atm, opts = Atmosphere(), NoiseOptions()
    atm = Atmosphere(
        atm.temperature_c if args.temperature_c is None else args.temperature_c,
        atm.humidity_pct if args.humidity_pct is None else args.humidity_pct,
        atm.pressure_kpa if args.pressure_kpa is None else args.pressure_kpa)
    # ranges: flags in _check_flags, noise.toml values in load_noise_config
    over = {k: getattr(args, k) for k in ("ground", "ref_distance_m", "min_snr_db",
                                         "angle_bin_deg") if getattr(args, k) is not None}
    try:
        opts = replace(opts, **over)
    except ValueError as exc:
        raise ConfigError(None, ",".join(over), str(exc)) from None
    result = analyse_noise(traj, receivers, atm, opts)
    if result.emission.empty:
        raise DataError(traj_path, "no reception interval of any recording has its emission "
                                   "time on a located track (check the recording times)")
    write_noise_outputs(result, out, atm, opts, receivers)
    n_valid = int(result.emission["valid"].sum())
    print(f"noise: {len(result.emission)} reception intervals on "
          f"{result.emission.track_id.nunique()} tracks ({n_valid} valid), "
          f"{len(result.events)} events -> {out}")
    print(f"  atmosphere: {atm.temperature_c:g} C, {atm.humidity_pct:g} % RH, "
          f"{atm.pressure_kpa:g} kPa (c = {atm.c_mps:.1f} m/s); ground model {opts.ground}")
    for _, e in result.events.iterrows():
        print(f"  track {e.track_id} @ {e.receiver}: LAmax {e.LAmax_dB:.1f} dB, SEL "
              f"{e.SEL_dB:.1f} dB, t10 {e.t10_s:.1f} s"
              + ("" if e.complete else " (incomplete: record ends within 10 dB of LAmax)"))
    return 0
