"""``skyfix validate survey.toml``: load a survey and check every file it names."""

from __future__ import annotations

import sys


def register(sub) -> None:
    p = sub.add_parser("validate", help="check a survey (survey.toml, cameras, frames, videos)",
                       description="Load a survey in format v1 and check every camera.toml, "
                                   "frames.csv and (with --videos) each video's frame count.")
    p.add_argument("survey", help="survey.toml")
    p.add_argument("--videos", action="store_true",
                   help="also decode headers to compare each video's frame count with its frames.csv")
    p.set_defaults(func=run)


def run(args) -> int:
    import numpy as np

    from skyfix.survey import load_survey

    s = load_survey(args.survey, check_videos=args.videos)
    print(f"survey {s.name!r}: origin {s.origin.lat_deg:.6f}, {s.origin.lon_deg:.6f}, "
          f"{s.origin.alt_m:.1f} m; {len(s.sites)} sites")
    for site in s.sites:
        n = sum(len(v.timestamps()) for v in site.videos)
        e, nn, u = site.position_enu
        cam = site.camera.lens.name if site.camera else "centre from video"
        print(f"  {site.name}: ENU ({e:.1f}, {nn:.1f}, {u:.1f}) m, camera {cam}, "
              f"{len(site.videos)} videos, {n} frames")
    if len(s.sites) > 1:
        d = np.linalg.norm(s.sites_enu[:, None] - s.sites_enu[None], axis=-1)
        print(f"  baselines: {', '.join(f'{d[i, j]:.0f} m' for i in range(len(d)) for j in range(i + 1, len(d)))}")
    if s.runway:
        print(f"  runway {s.runway.name or ''} heading {s.runway.heading_deg:.1f} deg")
    warnings = []
    if len(s.sites) < 2:
        warnings.append("only one site: skyfix locate needs at least two sites to triangulate")
    elif d[np.triu_indices(len(d), 1)].max() < 1.0:
        warnings.append("all sites lie within 1 m of each other: no baseline to triangulate")
    for w in warnings:
        print(f"skyfix validate: warning: {args.survey}: {w}", file=sys.stderr)
    print("ok" + (f" ({len(warnings)} warning{'s' * (len(warnings) > 1)})" if warnings else ""))
    return 0
