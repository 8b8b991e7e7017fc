"""``skyfix evaluate identify OUT DIR``: aircraft identification against simulator truth.

Detection level: every detection of ``OUT/identify/<site>.parquet`` is matched to the
simulator's labels (the same matcher as ``evaluate detect``) and the aircraft / other
decision is laid out as the paper's Table 3 (recall, precision, total accuracy); partial
second detections inside an aircraft's box, and blobs of an aircraft that is mostly hidden
(under 20 % of it unhidden: not required for recall), count neither way. Track level: aircraft passes
found (an aircraft-class track whose majority object is that aircraft) and false aircraft
tracks, per site and in all.
"""

from __future__ import annotations


def register(sub) -> None:
    p = sub.add_parser("identify", help="aircraft identification vs simulator truth",
                       description=__doc__)
    p.add_argument("out", help="run folder OUT (after skyfix identify or locate)")
    p.add_argument("truth", help="the simulator's DIR or DIR/truth")
    p.add_argument("--site", action="append", dest="sites", metavar="NAME",
                   help="only this site (repeatable)")
    p.add_argument("--json", metavar="FILE", help="also write the figures as JSON")
    p.set_defaults(func=run)


def run(args) -> int:
    import json
    from pathlib import Path

    from skyfix.errors import DataError
    from skyfix.identify.evaluate import evaluate_identify, format_table3

    out, truth = Path(args.out), Path(args.truth)
    idir = out / "identify"
    if not any(idir.glob("*.parquet")):
        raise DataError(idir, "no identify tables (<site>.parquet) here: run "
                              "`skyfix identify OUT` or `skyfix locate` first")
    tdir = truth / "truth" if (truth / "truth").is_dir() else truth
    if not (tdir / "sites.toml").is_file():
        raise DataError(tdir / "sites.toml", "no simulator truth here (expected "
                                             "DIR/truth/sites.toml, written by skyfix simulate)")
    sites = args.sites or sorted(p.stem for p in idir.glob("*.parquet"))
    for s in sites:
        for need in (idir / f"{s}.parquet", tdir / s / "labels.parquet"):
            if not need.is_file():
                raise DataError(need, f"missing for site {s!r}")
    res = evaluate_identify(out, tdir, sites=sites)
    print(f"detections, all sites ({', '.join(sites)}):")
    print(format_table3(res["detections"]))
    print()
    print("      site  passes found  false aircraft tracks  aircraft tracks  tracks")
    rows = list(res["per_site"].items()) + [("all", res["tracks"])]
    for name, r in rows:
        print(f"  {name:>8s}  {r['passes_found']:5d} / {r['n_aircraft_passes']:<5d}"
              f"  {r['false_aircraft_tracks']:21d}  {r['n_aircraft_tracks']:15d}"
              f"  {r['n_tracks']:6d}")
    if args.json:
        path = Path(args.json)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(res, indent=2, default=float) + "\n")
    return 0
