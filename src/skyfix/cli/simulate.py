"""``skyfix simulate``: render a synthetic survey with ground truth, or classifier crops.

    skyfix simulate SCENARIO.toml|NAME -o DIR [--seed N]
    skyfix simulate crops -o CROPS_DIR [--n N] [--seed N]
    skyfix simulate --list
"""

from __future__ import annotations

import sys


def register(sub) -> None:
    p = sub.add_parser("simulate", help="render a synthetic multi-site survey with ground truth",
                       description=__doc__,
                       formatter_class=__import__("argparse").RawDescriptionHelpFormatter)
    p.add_argument("scenario", nargs="?", help="scenario TOML file, a built-in name "
                   "(atsugi, crossing, three_sites, tiny), or 'crops'")
    p.add_argument("-o", "--out", help="output folder")
    p.add_argument("--seed", type=int, default=None, help="random seed (default: the "
                   "scenario's seed key, else 0)")
    p.add_argument("--n", type=int, default=1000, help="crops: number per class (default 1000)")
    p.add_argument("--size", type=int, default=None, help="crops: resize to SIZE x SIZE px")
    p.add_argument("--workers", type=int, default=None, help="processes (default: one per "
                   "site up to the CPU count)")
    p.add_argument("--list", action="store_true", help="list the built-in scenarios")
    p.add_argument("--progress", action="store_true", help="show progress bars")
    p.set_defaults(func=run)


def run(args) -> int:
    from skyfix.errors import ConfigError
    from skyfix.fsutil import ensure_output_dir

    if args.list:
        from skyfix.simulate import builtin_scenarios

        print("\n".join(builtin_scenarios()))
        return 0
    if not args.scenario:
        raise ConfigError(None, "SCENARIO", "a scenario file, a built-in name, or 'crops'")
    if not args.out:
        raise ConfigError(None, "-o/--out", "an output folder")
    if args.seed is not None and args.seed < 0:
        raise ConfigError(None, "--seed", "a non-negative integer", args.seed)
    if args.workers is not None and args.workers < 0:
        raise ConfigError(None, "--workers", "a non-negative number of processes", args.workers)
    if args.scenario == "crops":
        from skyfix.simulate import export_crops

        if args.n < 1:
            raise ConfigError(None, "--n", "a positive number of crops per class", args.n)
        if args.size is not None and not 4 <= args.size <= 1024:
            raise ConfigError(None, "--size", "a crop size in [4, 1024] px", args.size)
        ensure_output_dir(args.out, "-o/--out")
        res = export_crops(args.out, n_per_class=args.n, seed=args.seed or 0,
                           size_px=args.size)
        print(f"wrote {res} crops to {args.out}")
        return 0
    import tomllib

    from skyfix.simulate import load_scenario, simulate

    scen = load_scenario(args.scenario)
    ensure_output_dir(args.out, "-o/--out")
    seed = args.seed
    if seed is None:
        seed = int(tomllib.loads(scen.text).get("seed", 0)) if scen.text else 0
    res = simulate(scen, args.out, seed=seed, progress=args.progress, workers=args.workers)
    frames = ", ".join(f"{k}: {v}" for k, v in res.n_frames.items())
    print(f"wrote {res.survey_path} (frames {frames}) and {res.truth_dir} "
          f"in {res.wall_s:.1f} s", file=sys.stdout)
    return 0
