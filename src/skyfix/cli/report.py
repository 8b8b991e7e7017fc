"""``skyfix report OUT``: figures (PNG) and a self-contained OUT/report.html."""

from __future__ import annotations


def register(sub) -> None:
    p = sub.add_parser("report", help="write OUT/report.html with the run's figures",
                       description=__doc__)
    p.add_argument("out", help="run folder (skyfix locate -o OUT)")
    p.add_argument("--survey", help="survey.toml (sites and runway for the flight paths)")
    p.add_argument("--calibration", help="calibration JSON (default OUT/calibration.json)")
    p.set_defaults(func=run)


def run(args) -> int:
    from skyfix.report import write_report

    path = write_report(args.out, args.survey, calibration=args.calibration)
    print(f"wrote {path}")
    return 0
