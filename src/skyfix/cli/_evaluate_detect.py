"""``skyfix evaluate detect OUT DIR/truth``: detection recall, precision and centroid error.

Per-frame aircraft detection recall and precision, and centroid error (px), overall and
binned by slant range and by contrast, from simulator truth labels. Recall is printed for
every visible aircraft label and again for "clear" ones (unoccluded, against open sky,
inside the detection mask), with the misses counted by condition; unfinished videos are
flagged first.
"""

from __future__ import annotations


def register(sub) -> None:
    p = sub.add_parser("detect", help="detections vs simulator truth", description=__doc__)
    p.add_argument("out", help="run folder OUT (after skyfix detect)")
    p.add_argument("truth", help="the simulator's DIR/truth folder")
    p.add_argument("--site", action="append", dest="sites", metavar="NAME",
                   help="only this site (repeatable)")
    p.add_argument("--min-size-px", type=float, default=5.0,
                   help="centroid RMS over aircraft at least this large (default 5)")
    p.add_argument("--json", metavar="FILE", help="also write the figures as JSON")
    p.set_defaults(func=run)


def run(args) -> int:
    import json

    from skyfix.detect.evaluate import evaluate_detections

    ev = evaluate_detections(args.out, args.truth, sites=args.sites,
                             min_size_px=args.min_size_px)
    print(ev.format())
    if args.json:
        doc = {"overall": ev.overall,
               "by_range": ev.by_range.to_dict(orient="records"),
               "by_contrast": ev.by_contrast.to_dict(orient="records"),
               "clear_by_range": ev.clear_by_range.to_dict(orient="records")}
        with open(args.json, "w", encoding="utf-8") as fh:
            json.dump(doc, fh, indent=2, default=float)
    return 0
