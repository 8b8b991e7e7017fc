"""``skyfix survey``: count and classify flights over many located runs.

One row per flight (time, operation: arrival / departure / touch-and-go / overflight /
hovering helicopter / low approach, runway direction used, lowest height, speed, track
class, and whether ADS-B saw it), summaries per hour, day, hour of day and runway direction,
as CSV and PNG. See docs/ops.md.
"""

from __future__ import annotations

import argparse


def register(sub) -> None:
    p = sub.add_parser("survey", help="count and classify flights over many located runs",
                       description=__doc__,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("runs", nargs="+", metavar="RUN_DIR",
                   help="run folders with trajectory.csv (or trajectory CSV files)")
    p.add_argument("--runway",
                   help="survey.toml with a [runway] table, or LAT,LON,ALT,HEADING[,NAME]; "
                        "default: a survey.toml in the first run folder or its parent")
    p.add_argument("--runway-length-m", type=float, help="runway length (default 2500 m or "
                                                         "[runway] length_m)")
    p.add_argument("--runway-reference", choices=("centre", "threshold"),
                   help="where the runway point lies (default centre)")
    p.add_argument("--adsb", help="normalized ADS-B table (CSV or Parquet): t_unix_s, icao, "
                                  "callsign, lat_deg, lon_deg, alt_m")
    p.add_argument("--adsb-horizontal-m", type=float, default=300.0,
                   help="largest median horizontal distance of an ADS-B match")
    p.add_argument("--adsb-vertical-m", type=float, default=200.0,
                   help="largest median height difference of an ADS-B match")
    p.add_argument("--timezone", default="UTC", help="IANA time zone for the summaries")
    p.add_argument("-o", "--out", required=True, help="output folder")
    p.set_defaults(func=run)


def run(args) -> int:
    import math
    from zoneinfo import ZoneInfo, ZoneInfoNotFoundError

    from skyfix.errors import ConfigError
    from skyfix.fsutil import ensure_output_dir
    from skyfix.ops.adsb_match import MatchParams, read_adsb_table
    from skyfix.ops.survey import (
        find_trajectories, runway_from_text, survey_flights, write_survey_outputs,
    )

    try:
        ZoneInfo(args.timezone)
    except (ZoneInfoNotFoundError, ValueError):
        raise ConfigError(None, "--timezone", "an IANA time zone name such as Europe/Berlin",
                          args.timezone) from None
    if args.runway_length_m is not None and not 100 <= args.runway_length_m <= 10000:
        raise ConfigError(None, "--runway-length-m", "a length in [100, 10000] m",
                          args.runway_length_m)
    for flag, v in (("--adsb-horizontal-m", args.adsb_horizontal_m),
                    ("--adsb-vertical-m", args.adsb_vertical_m)):
        if not (math.isfinite(v) and v > 0):
            raise ConfigError(None, flag, "a positive distance in metres", v)
    runs = find_trajectories(args.runs)
    ensure_output_dir(args.out, "-o/--out")
    spec = args.runway
    if spec is None:
        first = runs[0][1].parent
        found = [d / "survey.toml" for d in (first, first.parent) if (d / "survey.toml").is_file()]
        if not found:
            raise ConfigError(None, "--runway", "a runway (survey.toml with [runway], or "
                                                "LAT,LON,ALT,HEADING): none found beside the runs")
        spec = str(found[0])
    runway = runway_from_text(spec, args.runway_length_m, args.runway_reference)
    adsb = read_adsb_table(args.adsb) if args.adsb else None
    match = MatchParams(horizontal_m=args.adsb_horizontal_m, vertical_m=args.adsb_vertical_m)
    flights, paths = survey_flights(runs, runway, adsb, match=match)
    if flights.empty:
        print(f"survey: no located flights in {len(runs)} runs")
        return 1
    write_survey_outputs(flights, paths, runway, args.out, args.timezone)
    counts = flights.operation.value_counts()
    print(f"survey: {len(flights)} flights in {len(runs)} runs -> {args.out}")
    for op, n in counts.items():
        print(f"  {op}: {n}")
    if adsb is not None:
        print(f"  not seen by ADS-B: {int((~flights.adsb_seen).sum())}")
    return 0
