"""``skyfix evaluate detect|classify|identify|locate``: measure a stage against ground truth.

The subcommands live in ``_evaluate_<stage>.py`` (detect, classify: the crop classifier,
identify, locate); each defines ``register(subparsers)`` like a top-level command module.
"""

from __future__ import annotations

import importlib


def register(sub) -> None:
    p = sub.add_parser("evaluate", help="measure a stage against ground truth",
                       description=__doc__)
    inner = p.add_subparsers(dest="evaluate_command", metavar="STAGE")
    for name in ("_evaluate_detect", "_evaluate_classify", "_evaluate_identify",
                 "_evaluate_locate"):
        try:
            module = importlib.import_module(f"skyfix.cli.{name}")
        except ModuleNotFoundError as exc:
            if exc.name != f"skyfix.cli.{name}":
                raise
            continue
        module.register(inner)
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])
