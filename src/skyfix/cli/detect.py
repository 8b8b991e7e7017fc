"""``skyfix detect survey.toml -o OUT``: moving-object detection for every site's videos.

Writes OUT/detect/<site>/<video_stem>.parquet (+ .csv with --csv) and .done.json; finished
videos are not redone. Exit status 1 when a video was incomplete (truncated, frames.csv
mismatch) or a site's lens circle was not found; its detections so far are kept and marked
incomplete.
"""

from __future__ import annotations

import sys


def register(sub) -> None:
    p = sub.add_parser("detect", help="detect moving objects in a survey's videos",
                       description=__doc__)
    p.add_argument("survey", help="survey.toml")
    p.add_argument("-o", "--out", required=True, help="run folder OUT")
    p.add_argument("--site", action="append", dest="sites", metavar="NAME",
                   help="only this site (repeatable)")
    p.add_argument("--csv", action="store_true", help="also write CSV tables (without crops)")
    p.add_argument("--config", metavar="detect.toml", help="detection settings (docs/detect.md)")
    p.add_argument("--workers", type=int, default=None,
                   help="local worker processes (default: CPU count)")
    p.add_argument("--dask", metavar="tcp://HOST:PORT", default=None,
                   help="run on a Dask distributed scheduler")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args) -> int:
    from skyfix.detect import DetectConfig, detect_survey
    from skyfix.detect.survey_run import describe_failure
    from skyfix.errors import ConfigError
    from skyfix.survey import load_survey

    if args.workers is not None and args.workers < 1:
        raise ConfigError(None, "--workers", "a positive integer", args.workers)
    # without --config, the survey's [detect] table (or the defaults)
    config = DetectConfig.from_toml(args.config) if args.config else None
    survey = load_survey(args.survey)
    res = detect_survey(survey, args.out, sites=args.sites, config=config,
                        workers=args.workers, dask_address=args.dask,
                        progress=not args.no_progress and sys.stderr.isatty(),
                        write_csv=args.csv)
    by_site: dict[str, list] = {}
    for s in res.statuses:
        by_site.setdefault(s["site"], []).append(s)
    for site in res:
        st = by_site.get(site, [])
        n_det = sum(s["n_detections"] for s in st)
        n_frames = sum(s["frames_decoded"] for s in st)
        n_bad = sum(1 for s in st if not s["complete"])
        n_dec = sum(len(s["decode_errors"]) for s in st)
        line = (f"{site}: {len(st)} video(s), {n_frames} frames, {n_det} detections")
        if st and st[0].get("lens_circle"):
            c = st[0]["lens_circle"]
            line += (f"; lens circle ({c['cx_px']:.2f}, {c['cy_px']:.2f}) r={c['radius_px']:.1f}"
                     f" px by {c['method']}, residual {c['residual_px']:.2f} px")
        if n_dec:
            line += f"; {n_dec} frame(s) failed to decode"
        n_over = sum(s.get("overload_frames", 0) for s in st)
        n_skip = sum(s.get("skipped_frames", 0) for s in st)
        if n_over:
            line += (f"; {n_over} frame(s) at a raised threshold (more than "
                     "max_blobs_per_frame changed regions: codec keyframes, noise bursts)")
        if n_skip:
            line += (f"; {n_skip} frame(s) skipped (too many changed regions at every "
                     "threshold: exposure jumps, rain)")
        shaking = [s for s in st if s.get("shaking") and s.get("shake_rms_deg")]
        if shaking:
            rms = max(max(s["shake_rms_deg"][:2]) for s in shaking)
            line += (f"; mount shake in {len(shaking)} video(s), up to {rms:.3f} deg RMS: "
                     "detections moved to the mean pose")
        if n_bad:
            line += f"; {n_bad} video(s) INCOMPLETE"
        print(line)
    for f in res.failed:
        print(f"skyfix detect: error: {describe_failure(f)}", file=sys.stderr)
    print(f"wrote {args.out}/detect/")
    return 1 if res.failed else 0
