"""``skyfix compare OUT/trajectory.csv adsb.csv``: camera trajectory against ADS-B.

Puts both paths in the survey's ENU and runway frames, estimates the ADS-B time offset,
prints the paper's figures (RMS in the vertical profile and the horizontal plane) and more,
and writes OUT/compare.json (+ compare_pairs.csv, compare_adsb.csv) beside the trajectory.
The ADS-B file may be the CSV of ``skyfix adsb`` or any format that command reads.
"""

from __future__ import annotations


def register(sub) -> None:
    p = sub.add_parser("compare", help="compare a located trajectory with ADS-B",
                       description=__doc__)
    p.add_argument("trajectory", help="OUT/trajectory.csv")
    p.add_argument("adsb", help="ADS-B table (skyfix adsb output) or any ADS-B file")
    p.add_argument("--survey", help="survey.toml: origin, runway and sites")
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    p.add_argument("--icao", help="ADS-B aircraft to compare (default: the closest)")
    p.add_argument("--track", type=int, action="append", dest="tracks",
                   help="camera track_id to use (repeatable; default all)")
    p.add_argument("--offset", type=float,
                   help="fixed time offset ADS-B minus camera, s (default: estimate)")
    p.add_argument("--max-offset", type=float, default=2.0,
                   help="search the offset within +- this many seconds (default 2)")
    p.add_argument("--vertical-offset", default="auto",
                   help="'auto' (remove an estimated offset for non-geometric ADS-B "
                        "altitudes), 'none', or metres added to ADS-B heights")
    p.add_argument("--geoid-undulation", type=float,
                   help="geoid height N, m: QNH altitudes + N = ellipsoidal height")
    p.add_argument("-o", "--output", help="folder for compare.json (default: the "
                                          "trajectory's folder)")
    p.set_defaults(func=run)


def run(args) -> int:
    import json
    import math
    from pathlib import Path

    from skyfix.adsb import read_adsb
    from skyfix.compare import compare, write_compare_json
    from skyfix.errors import ConfigError
    from skyfix.fsutil import ensure_output_dir
    from skyfix.survey import load_survey
    from skyfix.trajectory import read_trajectory_csv

    traj_path = Path(args.trajectory)
    if args.offset is not None and not math.isfinite(args.offset):
        raise ConfigError(None, "--offset", "a finite time offset in seconds", args.offset)
    if not (math.isfinite(args.max_offset) and args.max_offset > 0):
        raise ConfigError(None, "--max-offset", "a positive number of seconds",
                          args.max_offset)
    if args.geoid_undulation is not None and not (math.isfinite(args.geoid_undulation)
                                                  and abs(args.geoid_undulation) <= 120):
        raise ConfigError(None, "--geoid-undulation", "a geoid height N in [-120, 120] m",
                          args.geoid_undulation)
    vo = args.vertical_offset
    if vo not in ("auto", "none"):
        try:
            vo = float(vo)
        except ValueError:
            raise ConfigError(None, "--vertical-offset", "'auto', 'none' or metres",
                              vo) from None
        if not math.isfinite(vo):
            raise ConfigError(None, "--vertical-offset", "'auto', 'none' or finite metres",
                              args.vertical_offset)
    traj = read_trajectory_csv(traj_path)
    adsb, report = read_adsb(args.adsb)
    survey = load_survey(args.survey) if args.survey else None
    out_dir = ensure_output_dir(Path(args.output) if args.output else traj_path.parent, "-o")
    result = compare(traj, adsb, survey, icao=args.icao, track_ids=args.tracks,
                     offset_s=args.offset, max_offset_s=args.max_offset, vertical_offset=vo,
                     geoid_undulation_m=args.geoid_undulation, trajectory_file=traj_path,
                     adsb_file=args.adsb)
    path = write_compare_json(result, out_dir, inputs={
        "trajectory": traj_path.resolve(), "adsb": Path(args.adsb).resolve(),
        "survey": Path(args.survey).resolve() if args.survey else ""},
        adsb_read=report.to_dict())
    if args.json:
        print(json.dumps(result.to_dict(), indent=2))
    else:
        if report.n_bad:
            print(f"ADS-B: {report.n_bad} bad records skipped ({dict(report.bad)})")
        print(result.table())
        print(f"wrote {path}")
    return 0
