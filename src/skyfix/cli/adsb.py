"""``skyfix adsb FILE -o adsb.csv``: normalize an ADS-B recording into one table."""

from __future__ import annotations

import math


def parse_time(value: str | None, what: str) -> float | None:
    """UTC POSIX seconds from a number or an ISO-8601 time (UTC unless it has an offset)."""
    if value is None:
        return None
    from skyfix.errors import ConfigError

    try:
        x = float(value)
        if math.isfinite(x):
            return x
    except ValueError:
        pass
    import pandas as pd

    try:
        ts = pd.Timestamp(value)
    except (ValueError, TypeError):
        raise ConfigError(None, what, "UTC POSIX seconds or an ISO-8601 time", value) from None
    if ts.tzinfo is None:
        ts = ts.tz_localize("UTC")
    return ts.timestamp()


def register(sub) -> None:
    from skyfix.adsb import FORMATS  # light: no pyModeS, no pandas work

    p = sub.add_parser("adsb", help="normalize an ADS-B recording (SBS, readsb, OpenSky, "
                                    "hex, Beast) into one CSV table",
                       description=__doc__)
    p.add_argument("file", help="ADS-B file, or a folder of aircraft.json history files")
    p.add_argument("-o", "--output", default="adsb.csv", help="output CSV (default adsb.csv)")
    p.add_argument("--format", default="auto", choices=FORMATS)
    p.add_argument("--icao", help="ICAO address(es) to keep, comma separated")
    p.add_argument("--callsign", help="callsign(s) to keep, comma separated")
    p.add_argument("--from", dest="t_from", help="start time: POSIX s or ISO-8601 (UTC)")
    p.add_argument("--to", dest="t_to", help="end time: POSIX s or ISO-8601 (UTC)")
    p.add_argument("--qnh", type=float, help="QNH in hPa: convert barometric altitudes")
    p.add_argument("--alt-source", default="auto", choices=("auto", "geometric", "barometric"),
                   help="altitude kind for alt_m (default: geometric where known)")
    p.add_argument("--sbs-utc-offset", type=float, default=0.0, metavar="HOURS",
                   help="SBS times are local time this many hours ahead of UTC")
    p.add_argument("--receiver", help="receiver LAT,LON in degrees (local CPR decoding)")
    p.add_argument("--t0", type=float, help="UTC POSIX time of a Beast/AVR counter's zero")
    p.add_argument("--trajectory", metavar="CSV",
                   help="also write one aircraft's path (t_unix_s, lat_deg, lon_deg, alt_m; "
                        "--icao or the most seen) for skyfix simulate")
    p.set_defaults(func=run)


def run(args) -> int:
    from pathlib import Path

    from skyfix.adsb import read_adsb, write_adsb_csv
    from skyfix.errors import ConfigError
    from skyfix.fsutil import ensure_output_file

    receiver = None
    if args.receiver:
        try:
            lat, lon = (float(x) for x in args.receiver.split(","))
        except ValueError:
            raise ConfigError(None, "--receiver", "LAT,LON in degrees", args.receiver) from None
        if not (math.isfinite(lat) and math.isfinite(lon) and abs(lat) <= 90
                and -180 <= lon <= 360):
            raise ConfigError(None, "--receiver", "LAT in [-90, 90] and LON in [-180, 360] "
                                                  "degrees", args.receiver)
        receiver = (lat, lon)
    t_from, t_to = parse_time(args.t_from, "--from"), parse_time(args.t_to, "--to")
    if t_from is not None and t_to is not None and t_to <= t_from:
        raise ConfigError(None, "--to", f"a time after --from ({t_from})", t_to)
    if not (math.isfinite(args.sbs_utc_offset) and abs(args.sbs_utc_offset) <= 14):
        raise ConfigError(None, "--sbs-utc-offset", "hours in [-14, 14]", args.sbs_utc_offset)
    if args.t0 is not None and not math.isfinite(args.t0):
        raise ConfigError(None, "--t0", "a finite UTC POSIX time", args.t0)
    if args.qnh is not None and not (850.0 <= args.qnh <= 1100.0):
        raise ConfigError(None, "--qnh", "a QNH in hPa between 850 and 1100", args.qnh)
    if not Path(args.file).exists():  # before any output folder is made
        raise FileNotFoundError(2, "No such file or directory", str(args.file))
    ensure_output_file(args.output, "-o/--output")
    if args.trajectory:
        ensure_output_file(args.trajectory, "--trajectory")
    df, report = read_adsb(args.file, format=args.format, icao=args.icao,
                           callsign=args.callsign, t_from=t_from,
                           t_to=t_to, qnh_hpa=args.qnh,
                           sbs_utc_offset_h=args.sbs_utc_offset, alt_source=args.alt_source,
                           receiver=receiver, counter_t0_unix_s=args.t0)
    write_adsb_csv(df, args.output)
    print(report.summary())
    print(f"wrote {len(df)} rows to {args.output}")
    if df.empty:
        print("warning: no positions kept (check the selection and the bad-record counts)")
        return 1
    if args.trajectory:
        from skyfix.adsb import to_trajectory_table

        first = args.icao.split(",")[0] if args.icao else None
        tr = to_trajectory_table(df, icao=first)
        tr.to_csv(args.trajectory, index=False, float_format="%.7f")
        print(f"wrote the path of {tr.attrs['icao']} ({len(tr)} points, altitude "
              f"{tr.attrs['alt_kind']}) to {args.trajectory}")
        if tr.attrs["alt_kind"] != "geometric":
            print("warning: these altitudes are not ellipsoidal heights; the simulator "
                  "takes alt_m as WGS84 height (give --qnh, or use geometric altitudes)")
    return 0
