"""``skyfix demo [-o DIR]``: simulate the Atsugi case study, locate it, compare with truth."""

from __future__ import annotations


def register(sub) -> None:
    p = sub.add_parser(
        "demo", help="simulate the paper's Atsugi case study and locate it",
        description="Simulate a built-in scenario (default: atsugi, two sites near the "
                    "runway threshold), run `locate` on it, and print the RMS error against "
                    "the simulator's truth (vertical, horizontal, 3D) beside the paper's "
                    "two-site formula on the same data, and the estimated clock offsets. "
                    "Needs no network.")
    p.add_argument("-o", "--out", default="skyfix-demo", metavar="DIR",
                   help="output folder (default: ./skyfix-demo)")
    p.add_argument("--scenario", default="atsugi",
                   help="built-in scenario name or scenario file (default: atsugi)")
    p.add_argument("--seed", type=int, default=0, help="simulation seed (default 0)")
    p.add_argument("--workers", type=int, metavar="N", help="processes (default: CPU count)")
    p.add_argument("--quiet", action="store_true", help="no progress output")
    p.set_defaults(func=run)


def run(args) -> int:
    from skyfix.errors import ConfigError

    if args.seed < 0:
        raise ConfigError(None, "--seed", "a non-negative integer", args.seed)
    if args.workers is not None and args.workers < 1:
        raise ConfigError(None, "--workers", "a positive integer", args.workers)
    from skyfix.pipeline import demo

    res = demo(args.out, scenario=args.scenario, seed=args.seed, workers=args.workers,
               progress=not args.quiet)
    return 0 if len(res.trajectory) else 1
