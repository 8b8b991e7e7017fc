"""``skyfix locate survey.toml -o OUT``: detect, identify and fuse a survey end to end."""

from __future__ import annotations


def register(sub) -> None:
    p = sub.add_parser(
        "locate", help="3D flight paths from a survey (detect, identify, fuse)",
        description="Run detection, aircraft identification and multi-site fusion on a "
                    "survey and write OUT/trajectory.csv (.geojson, .kml), OUT/fuse/ and "
                    "OUT/summary.txt. Finished stages in OUT are reused. Exit status 1 "
                    "when a video could not be detected whole (summary.txt says INCOMPLETE).")
    p.add_argument("survey", help="the survey.toml")
    p.add_argument("-o", "--out", required=True, metavar="OUT", help="run folder")
    p.add_argument("--sites", nargs="+", metavar="SITE", help="use only these sites")
    p.add_argument("--workers", type=int, metavar="N",
                   help="local detection processes (default: CPU count)")
    p.add_argument("--dask", metavar="ADDR", help="Dask scheduler, e.g. tcp://host:8786")
    p.add_argument("--quiet", action="store_true", help="no progress output")
    p.set_defaults(func=run)


def run(args) -> int:
    from pathlib import Path

    from skyfix.errors import ConfigError

    if args.workers is not None and args.workers < 1:
        raise ConfigError(None, "--workers", "a positive integer", args.workers)
    if not Path(args.survey).is_file():
        raise ConfigError(args.survey, None, "an existing survey.toml file")
    from skyfix.pipeline import locate

    res = locate(args.survey, args.out, sites=args.sites, workers=args.workers,
                 dask_address=args.dask, progress=not args.quiet)
    import sys

    from skyfix.detect.survey_run import describe_failure

    print((Path(args.out) / "summary.txt").read_text(), end="")
    if not len(res.trajectory):
        print("no aircraft located (see OUT/fuse/pairs.csv and OUT/identify)")
    for f in res.failed:
        print(f"skyfix locate: error: {describe_failure(f)}", file=sys.stderr)
    return 0 if res.complete else 1
