"""``skyfix node run|check|status``: the camera node agent (see docs/node.md)."""

from __future__ import annotations

import argparse


def register(sub) -> None:
    p = sub.add_parser("node", help="camera node agent: capture, segments, upload",
                       description=__doc__)
    inner = p.add_subparsers(dest="node_command", metavar="ACTION")
    r = inner.add_parser("run", help="record segments and upload them (the systemd service)")
    r.add_argument("--config", required=True, help="node.toml")
    r.add_argument("--max-segments", type=int, default=None,
                   help="stop after recording this many segments")
    r.add_argument("--max-runtime-s", type=float, default=None,
                   help="stop after this many seconds")
    r.add_argument("--exit-when-uploaded", action="store_true",
                   help="after capture stops, wait until the spool is uploaded, then exit")
    r.set_defaults(func=_run)
    c = inner.add_parser("check", help="validate node.toml and show the clock state")
    c.add_argument("--config", required=True)
    c.set_defaults(func=_check)
    s = inner.add_parser("status", help="show the spool: queue, partial segments")
    s.add_argument("--config", required=True)
    s.set_defaults(func=_status)
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])


def _run(args: argparse.Namespace) -> int:
    import math
    import signal

    from skyfix.errors import ConfigError
    from skyfix.fsutil import ensure_output_dir
    from skyfix.node.agent import NodeAgent
    from skyfix.node.config import load_node_config

    cfg = load_node_config(args.config)
    if args.max_segments is not None and args.max_segments < 1:
        raise ConfigError(None, "--max-segments", "a positive integer", args.max_segments)
    if args.max_runtime_s is not None and not (math.isfinite(args.max_runtime_s)
                                               and args.max_runtime_s > 0):
        raise ConfigError(None, "--max-runtime-s", "a positive number of seconds",
                          args.max_runtime_s)
    try:
        ensure_output_dir(cfg.data_dir, "data_dir")
    except ConfigError as exc:
        raise ConfigError(args.config, "data_dir", exc.expected, exc.got) from None
    agent = NodeAgent(cfg)

    def stop(signum, frame):
        agent.stop_event.set()

    signal.signal(signal.SIGTERM, stop)
    signal.signal(signal.SIGINT, stop)
    stats = agent.run(max_segments=args.max_segments, max_runtime_s=args.max_runtime_s,
                      exit_when_uploaded=args.exit_when_uploaded)
    print(f"recorded {stats.segments_recorded} segment(s), {stats.frames_recorded} frames; "
          f"uploaded {stats.segments_uploaded} ({stats.duplicates} already on the server); "
          f"set aside {len(stats.set_aside)}; partial at start {len(stats.recovered_partial)}; "
          f"pending {len(agent.spool.pending())}", flush=True)
    return 0


def _check(args: argparse.Namespace) -> int:
    import json

    from skyfix.node.clock import clock_sync_state
    from skyfix.node.config import load_node_config
    from skyfix.node.health import cpu_temperature_c

    cfg = load_node_config(args.config)
    print(f"{args.config}: OK (site {cfg.site}, source {cfg.camera.source}, "
          f"{cfg.camera.width_px}x{cfg.camera.height_px} @ {cfg.camera.fps:g} fps, "
          f"segments {cfg.segment.duration_s:g} s, upload "
          f"{cfg.upload.url or 'disabled'})")
    print("clock:", json.dumps(clock_sync_state()))
    print("cpu temperature (C):", cpu_temperature_c())
    return 0


def _status(args: argparse.Namespace) -> int:
    import json

    from skyfix.node.config import load_node_config
    from skyfix.node.health import health_payload
    from skyfix.node.segment import Spool

    cfg = load_node_config(args.config)
    spool = Spool(cfg.data_dir)
    print(json.dumps(health_payload(cfg.site, spool, {"source": "not probed"},
                                    recording=False), indent=2))
    return 0
