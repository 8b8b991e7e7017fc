"""``skyfix server``: the collection server (``server`` extra: FastAPI + uvicorn).

    skyfix server --data DIR [--host 127.0.0.1] [--port 8000] [--public-read]
    skyfix server tokens add SITE --data DIR        (prints a new token once)
    skyfix server tokens add --admin NAME --data DIR
    skyfix server tokens add --user NAME --data DIR   (web page: read and label only)
    skyfix server tokens list|revoke ID --data DIR  (revoke site:SITE: every token of a site)
    skyfix server sites register SITE --lat-deg --lon-deg --alt-m [--camera camera.toml]
    skyfix server sites list --data DIR             (segments, gaps, health)
    skyfix server export --data DIR --from T1 --to T2 -o SURVEY_DIR
"""

from __future__ import annotations

import argparse
import os


def _data_arg(p, suppress: bool) -> None:
    p.add_argument("--data", default=argparse.SUPPRESS if suppress else os.environ.get(
        "SKYFIX_DATA"), help="the server's data folder (env SKYFIX_DATA)")
    p.add_argument("--db", default=argparse.SUPPRESS if suppress else None,
                   help="catalogue URL: sqlite:///PATH (default DATA/catalogue.sqlite) or "
                        "postgresql://...")


def register(sub) -> None:
    p = sub.add_parser("server", help="collection server: receive segments, catalogue, export",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    _data_arg(p, False)
    p.add_argument("--host", default="127.0.0.1", help="listen address (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=8000)
    p.add_argument("--public-read", action="store_true",
                   help="read endpoints need no token (trusted networks only)")
    p.add_argument("--max-chunk-mb", type=float, default=16.0)
    p.add_argument("--max-file-mb", type=float, default=4096.0)
    p.add_argument("--ssl-certfile", default=None)
    p.add_argument("--ssl-keyfile", default=None)
    p.set_defaults(func=_serve)
    inner = p.add_subparsers(dest="server_command", metavar="ACTION")

    t = inner.add_parser("tokens", help="node and admin tokens")
    tk = t.add_subparsers(dest="tokens_command", metavar="ACTION")
    a = tk.add_parser("add", help="make a token (printed once; only its hash is stored)")
    a.add_argument("site", help="site name (or a label with --admin)")
    a.add_argument("--admin", action="store_true", help="an admin token (all sites)")
    a.add_argument("--user", action="store_true",
                   help="a user token NAME: reads and labels crops on the web page, uploads "
                        "nothing (docs/web.md)")
    _data_arg(a, True)
    a.set_defaults(func=_tokens_add)
    ls = tk.add_parser("list", help="list tokens (ids, roles, sites; never the tokens)")
    _data_arg(ls, True)
    ls.set_defaults(func=_tokens_list)
    rv = tk.add_parser("revoke", help="revoke a token by id, or site:SITE for all of a site")
    rv.add_argument("token_id")
    _data_arg(rv, True)
    rv.set_defaults(func=_tokens_revoke)
    t.set_defaults(func=lambda args: (t.print_help(), 2)[1])

    s = inner.add_parser("sites", help="register site calibration; list sites")
    sk = s.add_subparsers(dest="sites_command", metavar="ACTION")
    rg = sk.add_parser("register", help="register a site's position and camera.toml")
    rg.add_argument("site")
    rg.add_argument("--lat-deg", type=float, required=True)
    rg.add_argument("--lon-deg", type=float, required=True)
    rg.add_argument("--alt-m", type=float, required=True, help="WGS84 ellipsoidal height")
    rg.add_argument("--camera", default=None, help="camera.toml of the site")
    _data_arg(rg, True)
    rg.set_defaults(func=_sites_register)
    sl = sk.add_parser("list", help="sites, segments, gaps and node health")
    sl.add_argument("--min-gap-s", type=float, default=1.0)
    _data_arg(sl, True)
    sl.set_defaults(func=_sites_list)
    s.set_defaults(func=lambda args: (s.print_help(), 2)[1])

    e = inner.add_parser("export", help="build a survey from the catalogue")
    e.add_argument("--from", dest="t_from", required=True, help="ISO 8601 UTC or POSIX s")
    e.add_argument("--to", dest="t_to", required=True)
    e.add_argument("-o", "--output", required=True, help="survey folder (new or empty)")
    e.add_argument("--sites", default=None, help="comma-separated site names (default all)")
    e.add_argument("--origin", default=None, help="LAT_DEG,LON_DEG,ALT_M (default: mean)")
    e.add_argument("--skip-uncalibrated", action="store_true")
    _data_arg(e, True)
    e.set_defaults(func=_export)


def _data(args) -> str:
    from skyfix.errors import ConfigError

    from skyfix.fsutil import ensure_output_dir

    d = getattr(args, "data", None)
    if not d:
        raise ConfigError(None, "--data", "the server's data folder (or env SKYFIX_DATA)")
    ensure_output_dir(d, "--data")
    return d


def _catalogue(args):
    from skyfix.server.catalogue import open_catalogue

    return open_catalogue(_data(args), getattr(args, "db", None))


def _serve(args) -> int:
    from skyfix.errors import ConfigError

    try:
        import uvicorn

        from skyfix.server.app import create_app
        from skyfix.server.storage import Limits
    except ImportError as exc:
        raise ConfigError(None, "skyfix[server]", "the server extra installed (pip install "
                          "'skyfix[server]')", str(exc)) from None
    import math
    from pathlib import Path

    if not 1 <= args.port <= 65535:
        raise ConfigError(None, "--port", "a TCP port in [1, 65535]", args.port)
    for flag, v in (("--max-chunk-mb", args.max_chunk_mb), ("--max-file-mb", args.max_file_mb)):
        if not (math.isfinite(v) and v > 0):
            raise ConfigError(None, flag, "a positive size in MB", v)
    if args.max_chunk_mb > args.max_file_mb:
        raise ConfigError(None, "--max-chunk-mb", f"at most --max-file-mb ({args.max_file_mb})",
                          args.max_chunk_mb)
    if args.ssl_keyfile is not None and args.ssl_certfile is None:
        raise ConfigError(None, "--ssl-keyfile", "--ssl-certfile with it (the certificate)",
                          args.ssl_keyfile)
    for flag, f in (("--ssl-certfile", args.ssl_certfile), ("--ssl-keyfile", args.ssl_keyfile)):
        if f is not None and not Path(f).is_file():
            raise ConfigError(None, flag, "an existing PEM file", f)
    limits = Limits(max_chunk_bytes=int(args.max_chunk_mb * 2**20),
                    max_file_bytes=int(args.max_file_mb * 2**20))
    app = create_app(_data(args), db_url=args.db, public_read=args.public_read, limits=limits)
    uvicorn.run(app, host=args.host, port=args.port, log_level="warning",
                ssl_certfile=args.ssl_certfile, ssl_keyfile=args.ssl_keyfile,
                timeout_graceful_shutdown=5)
    return 0


def _tokens_add(args) -> int:
    from skyfix.errors import ConfigError
    from skyfix.survey import SITE_NAME_RE

    if not SITE_NAME_RE.match(args.site):
        raise ConfigError(None, "SITE", "a site name of 1-64 letters, digits, _ or -",
                          args.site)
    cat = _catalogue(args)
    try:
        if args.admin:
            tid, token = cat.add_token("admin", None, args.site)
        elif getattr(args, "user", False):
            tid, token = cat.add_token("user", None, args.site)
        else:
            tid, token = cat.add_token("site", args.site)
    finally:
        cat.close()
    print(token)
    import sys
    kind = "admin" if args.admin else "user" if getattr(args, "user", False) else "site"
    print(f"token id {tid} ({kind} {args.site}); "
          "store it now: it is not shown again", file=sys.stderr)
    return 0


def _tokens_list(args) -> int:
    import time

    cat = _catalogue(args)
    try:
        for t in cat.list_tokens():
            state = "revoked " + time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(
                t.revoked_unix_s)) if t.revoked else "active"
            print(f"{t.token_id}  {t.role:5s}  {t.site or t.label or '-':20s}  {state}")
    finally:
        cat.close()
    return 0


def _tokens_revoke(args) -> int:
    from skyfix.errors import ConfigError

    cat = _catalogue(args)
    try:
        n = cat.revoke_token(args.token_id)
    finally:
        cat.close()
    if n == 0:
        raise ConfigError(None, "token_id", "the id of an active token (skyfix server tokens "
                          "list) or site:SITE", args.token_id)
    print(f"revoked {n} token(s)")
    return 0


def _sites_register(args) -> int:
    from pathlib import Path

    from skyfix.camera import load_camera_toml
    from skyfix.errors import ConfigError

    from skyfix.fsutil import load_toml

    for k, lo, hi in (("lat_deg", -90, 90), ("lon_deg", -180, 360), ("alt_m", -1000, 10000)):
        v = getattr(args, k)
        if not lo <= v <= hi:  # also rejects nan
            raise ConfigError(None, f"--{k.replace('_', '-')}", f"a number in [{lo}, {hi}]", v)
    cam_text = None
    if args.camera:
        doc = load_toml(args.camera)  # names the file: missing, a folder, not TOML
        load_camera_toml(args.camera, center_px=None if "center_px" in doc else (0.0, 0.0))
        cam_text = Path(args.camera).read_text(encoding="utf-8")
    cat = _catalogue(args)
    try:
        cat.add_calibration(args.site, args.lat_deg, args.lon_deg, args.alt_m, cam_text, "cli")
    finally:
        cat.close()
    print(f"site {args.site} registered" + (" with camera.toml" if cam_text else ""))
    return 0


def _sites_list(args) -> int:
    import time

    def iso(t):
        return "-" if t is None else time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(t))

    cat = _catalogue(args)
    try:
        for site in cat.sites():
            d = cat.site_summary(site)
            gaps = cat.gaps(site, min_gap_s=args.min_gap_s)
            hb = d["health"] or {}
            print(f"{site}: {d['segments']} segments {iso(d['first_unix_s'])} .. "
                  f"{iso(d['last_unix_s'])}, {d['bytes'] / 1e6:.1f} MB, "
                  f"{len(gaps)} gap(s) ({sum(g['duration_s'] for g in gaps):.0f} s), "
                  f"calibrated {'yes' if d['calibrated'] else 'NO'}; last heartbeat "
                  f"{iso(hb.get('received_unix_s'))} queue {hb.get('queue_length', '-')} "
                  f"disk free {hb.get('disk_free_bytes', '-')} "
                  f"clock offset {hb.get('clock_offset_s', '-')}")
    finally:
        cat.close()
    return 0


def _export(args) -> int:
    from skyfix.errors import ConfigError
    from skyfix.server.export import export_survey, parse_time

    origin = None
    if args.origin:
        try:
            origin = tuple(float(x) for x in args.origin.split(","))
            assert len(origin) == 3
        except (ValueError, AssertionError):
            raise ConfigError(None, "--origin", "LAT_DEG,LON_DEG,ALT_M", args.origin) from None
    path = export_survey(_data(args), parse_time(args.t_from, "--from"),
                         parse_time(args.t_to, "--to"), args.output,
                         sites=args.sites.split(",") if args.sites else None,
                         db_url=getattr(args, "db", None), origin=origin,
                         skip_uncalibrated=args.skip_uncalibrated)
    print(f"wrote {path}")
    return 0
