"""``skyfix plan``: predicted 3D error of a camera layout (geometric dilution of precision).

For planning where to put cameras: given site positions (ENU metres, or a survey.toml), a
pixel error and a lens scale, prints the predicted 1-sigma 3D position error at points of a
horizontal grid at a given height, assuming every site sees every point.
"""

from __future__ import annotations

import argparse

from skyfix.errors import ConfigError


def _site(text: str) -> tuple[float, float, float]:
    try:
        parts = [float(x) for x in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected E,N[,U] in metres, got {text!r}") from None
    if len(parts) not in (2, 3):
        raise argparse.ArgumentTypeError(f"expected E,N[,U] in metres, got {text!r}")
    return (parts[0], parts[1], parts[2] if len(parts) == 3 else 0.0)


def register(sub) -> None:
    p = sub.add_parser("plan", help="predicted position error of a camera layout",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--survey", help="take site positions from this survey.toml")
    p.add_argument("--site", action="append", type=_site, default=[], metavar="E,N[,U]",
                   help="a site position in ENU metres (repeat for each site)")
    p.add_argument("--height-m", type=float, default=150.0, help="height of the grid (default 150)")
    p.add_argument("--extent-m", type=float, default=1000.0, help="grid half-width (default 1000)")
    p.add_argument("--step-m", type=float, default=250.0, help="grid step (default 250)")
    p.add_argument("--sigma-px", type=float, default=0.5, help="centroid 1-sigma, px (default 0.5)")
    p.add_argument("--px-per-deg", type=float, default=4.807,
                   help="lens scale, px/deg (default 4.807, the paper's lens at 960x960)")
    p.set_defaults(func=run)


MAX_GRID_AXIS = 201


def run(args) -> int:
    import numpy as np

    from skyfix.triangulate import predicted_sigma_m

    sites = list(args.site)
    if args.survey:
        from skyfix.survey import load_survey

        sites += [tuple(s.position_enu) for s in load_survey(args.survey).sites]
    if len(sites) < 2:
        raise ConfigError(None, "--site/--survey", "at least two sites", len(sites))
    for flag, v in (("--step-m", args.step_m), ("--extent-m", args.extent_m),
                    ("--sigma-px", args.sigma_px), ("--px-per-deg", args.px_per_deg)):
        if not (np.isfinite(v) and v > 0):
            raise ConfigError(None, flag, "a positive number", v)
    if not np.isfinite(args.height_m):
        raise ConfigError(None, "--height-m", "a finite height in metres", args.height_m)
    n_axis = int(2 * args.extent_m / args.step_m) + 1
    if n_axis > MAX_GRID_AXIS:
        raise ConfigError(None, "--extent-m/--step-m", f"at most {MAX_GRID_AXIS} grid points "
                          "per axis (2 * extent / step + 1; raise --step-m)", n_axis)
    S = np.array(sites, float)
    if not np.all(np.isfinite(S)):
        raise ConfigError(None, "--site", "finite ENU coordinates in metres", sites)
    d = np.linalg.norm(S[:, None, :] - S[None, :, :], axis=-1)
    if d[np.triu_indices(len(S), 1)].max() < 1.0:
        raise ConfigError(None, "--site/--survey", "at least two sites 1 m or more apart "
                          "(coincident sites cannot triangulate)", sites)
    sigma_rad = np.radians(args.sigma_px / args.px_per_deg)
    c = S[:, :2].mean(0)
    xs = c[0] + np.arange(-args.extent_m, args.extent_m + 1e-9, args.step_m)
    ys = c[1] + np.arange(-args.extent_m, args.extent_m + 1e-9, args.step_m)
    E, N = np.meshgrid(xs, ys)
    P = np.stack([E, N, np.full_like(E, args.height_m)], -1)
    sig = predicted_sigma_m(P, S, sigma_rad)
    print(f"predicted 1-sigma 3D error (m) at {args.height_m:.0f} m height, "
          f"{args.sigma_px} px at {args.px_per_deg} px/deg ({np.degrees(sigma_rad) * 3600:.0f} arcsec); "
          f"{len(S)} sites")
    print("north\\east " + " ".join(f"{x:8.0f}" for x in xs))
    for j in range(len(ys) - 1, -1, -1):
        print(f"{ys[j]:10.0f} " + " ".join(f"{v:8.2f}" for v in sig[j]))
    return 0
