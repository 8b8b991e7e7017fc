"""``skyfix identify OUT``: tracks, classes and confidences for every site's detections."""

from __future__ import annotations

DESCRIPTION = """Link each site's detections (OUT/detect) into tracks, classify them aircraft /
other (CNN votes along the track plus track features, or the paper's boundary band and hue
screening with method = "paper"), and write OUT/identify/<site>.parquet and
OUT/identify/<site>_tracks.csv.
"""


def register(sub) -> None:
    p = sub.add_parser("identify", help="tracks and aircraft / other classes (after detect)",
                       description=DESCRIPTION)
    p.add_argument("out", metavar="OUT", help="run folder with detect/<site>/")
    p.add_argument("--survey", metavar="survey.toml", default=None,
                   help="the survey (its sites, and their positions for the cross-site "
                        "confirmation, which is skipped without it; an [identify] table "
                        "configures this stage)")
    p.add_argument("--config", metavar="identify.toml", default=None,
                   help="identify settings (see docs/identify.md)")
    p.add_argument("--method", choices=("track", "paper"), default=None,
                   help="override the config's method")
    p.add_argument("--model", default=None, help="ONNX classifier (default: shipped model)")
    p.add_argument("--workers", type=int, default=None, metavar="N",
                   help="processes, one site each (default: one per site up to the CPU count)")
    p.add_argument("-q", "--quiet", action="store_true")
    p.set_defaults(func=run)


def run(args) -> int:
    import dataclasses
    from pathlib import Path

    from skyfix.identify.config import IdentifyConfig, load_identify_config
    from skyfix.identify.run import identify_run

    survey = None
    if args.survey:
        from skyfix.survey import load_survey

        survey = load_survey(args.survey)
    config = None
    if args.config:
        config = load_identify_config(args.config)
    elif survey is not None and isinstance(survey.extra.get("identify"), dict):
        config = IdentifyConfig.from_dict(survey.extra["identify"], survey.path, "identify")
    if args.method or args.model:
        config = config or IdentifyConfig()
        if args.method:
            config = dataclasses.replace(config, method=args.method)
        if args.model:
            config = dataclasses.replace(config, model=Path(args.model))
    if args.workers is not None and args.workers < 1:
        from skyfix.errors import ConfigError
        raise ConfigError(None, "--workers", "a positive integer", args.workers)
    paths = identify_run(args.out, survey, config=config, progress=not args.quiet,
                         workers=args.workers)
    for site, p in paths.items():
        print(f"{site}: {p}  {p.with_name(site + '_tracks.csv')}")
    return 0
