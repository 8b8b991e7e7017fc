"""``skyfix evaluate locate OUT DIR``: a locate run's trajectory against simulator truth.

Prints what ``skyfix demo`` prints for its own run: RMS error (vertical, horizontal, 3D) and
the RMS of the reported sigma, binned by the aircraft's largest distance to the sites,
beside the paper's two-site formula (eqs. 3-5) on the same rays, and the estimated clock
offsets against the true ones.
"""

from __future__ import annotations


def register(sub) -> None:
    p = sub.add_parser("locate", help="trajectory vs simulator truth (and the paper's formula)",
                       description=__doc__)
    p.add_argument("out", help="run folder OUT (after skyfix locate)")
    p.add_argument("truth", help="the simulator's DIR or DIR/truth")
    p.add_argument("--survey", metavar="SURVEY.toml",
                   help="the run's survey (default: DIR/survey.toml beside the truth)")
    p.add_argument("--json", metavar="FILE", help="also write the figures as JSON")
    p.set_defaults(func=run)


def run(args) -> int:
    import json
    from pathlib import Path

    from skyfix.pipeline import evaluate_locate

    ev = evaluate_locate(args.out, args.truth, survey_path=args.survey)
    print(ev.report, end="")
    if args.json:
        doc = {"errors": ev.errors.to_dict(orient="records"),
               "paper_errors": ev.paper_errors.to_dict(orient="records"),
               "clock": ev.clock.to_dict(orient="records")}
        path = Path(args.json)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(doc, indent=2, default=float) + "\n")
    return 0 if len(ev.trajectory) else 1
