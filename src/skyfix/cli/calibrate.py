"""``skyfix calibrate center|markers|checkerboard|orientation|check``.

Thin layer over :mod:`skyfix.calibrate`; see ``docs/calibrate.md``.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

from skyfix.errors import ConfigError, SkyfixError


def register(sub) -> None:
    p = sub.add_parser("calibrate", help="lens centre, lens model, orientation, run check",
                       description=__doc__)
    inner = p.add_subparsers(dest="calibrate_command", metavar="WHAT")

    c = inner.add_parser("center", help="lens centre from the image circle")
    c.add_argument("source", type=Path, help="video or image of the sky through the lens")
    c.add_argument("--camera", type=Path, help="camera.toml to update (center_px)")
    c.add_argument("--write", action="store_true", help="write center_px into --camera")
    c.add_argument("-o", "--output", type=Path, help="write the updated camera.toml here")
    c.add_argument("--frames", type=int, default=30, help="video frames to average (30)")
    c.add_argument("--json", type=Path, help="write the circle as JSON")
    c.set_defaults(func=_center)

    m = inner.add_parser("markers", help="the paper's marker experiment (p_ave, Fig. 11)")
    m.add_argument("markers", type=Path,
                   help="CSV: u_px, v_px, elevation_deg, rotation[, azimuth_deg]")
    m.add_argument("-o", "--out", type=Path, default=Path("calibration"),
                   help="output folder (calibration.json, figure11.png, camera.toml)")
    m.add_argument("--camera", type=Path, help="camera.toml to take image size/heading from")
    m.add_argument("--image-size", type=int, nargs=2, metavar=("W", "H"))
    m.add_argument("--model", choices=("kannala_brandt", "equidistant"),
                   default="kannala_brandt", help="lens model written to camera.toml")
    m.add_argument("--center", type=float, nargs=2, metavar=("CX", "CY"),
                   help="lens centre (default: the 90-degree markers)")
    m.add_argument("--n-k", type=int, default=4, help="Kannala-Brandt coefficients (0-4)")
    m.set_defaults(func=_markers)

    k = inner.add_parser("checkerboard", help="intrinsics from checkerboard views")
    k.add_argument("images", nargs="*", type=Path, help="checkerboard images")
    k.add_argument("--corners", type=Path,
                   help="detected corners: OpenCV FileStorage XML/YAML or CSV")
    k.add_argument("--board", help="inner corners COLSxROWS, e.g. 9x6 (with images)")
    k.add_argument("--square-m", type=float, default=0.025, help="square size, metres")
    k.add_argument("--image-size", type=int, nargs=2, metavar=("W", "H"))
    k.add_argument("--method", choices=("auto", "opencv", "lsq"), default="auto")
    k.add_argument("--fov-deg", type=float, default=180.0,
                   help="approximate full field of view (start of the lsq fit)")
    k.add_argument("--equal-focal", action="store_true", help="fit fx = fy")
    k.add_argument("--fix-k", type=int, default=0, help="hold the last N of k1..k4 at 0")
    k.add_argument("--no-cv", action="store_true", help="skip the cross-validation")
    k.add_argument("--camera", type=Path, help="camera.toml whose orientation is kept")
    k.add_argument("-o", "--out", type=Path, default=Path("calibration"),
                   help="output folder (checkerboard.json, camera.toml)")
    k.set_defaults(func=_checkerboard)

    o = inner.add_parser("orientation", help="heading and tilt from known directions")
    o.add_argument("--camera", type=Path, required=True, help="camera.toml to start from")
    o.add_argument("--survey", type=Path, help="survey.toml (site position)")
    o.add_argument("--site", help="site name in --survey")
    o.add_argument("--site-lat", type=float)
    o.add_argument("--site-lon", type=float)
    o.add_argument("--site-alt", type=float, help="WGS84 ellipsoidal height, m")
    o.add_argument("--landmarks", type=Path, help="CSV: u_px, v_px, lat_deg, lon_deg, alt_m")
    o.add_argument("--sun", type=Path, help="CSV of the sun's track: t_unix_s, u_px, v_px")
    o.add_argument("--sun-video", type=Path, nargs="+",
                   help="videos to find the sun in (frames.csv beside each)")
    o.add_argument("--adsb", type=Path,
                   help="ADS-B table (CSV/Parquet): t_unix_s, lat_deg, lon_deg, alt_m")
    o.add_argument("--icao", help="aircraft to use from --adsb (column icao24)")
    o.add_argument("--detections", type=Path,
                   help="one site's detections (Parquet/CSV): t_unix_s, u_px, v_px")
    o.add_argument("--track-id", type=int, help="use only this track_id of --detections")
    o.add_argument("--stars", type=Path, help="CSV: name, t_unix_s, u_px, v_px")
    o.add_argument("--star-image", type=Path, help="night image to find and match stars in")
    o.add_argument("--time", type=float, help="t_unix_s of --star-image")
    o.add_argument("--center-prior", metavar="U,V,SIGMA",
                   help="lens centre measured independently (px) and its 1-sigma: the centre "
                        "is fitted jointly, held by this prior")
    o.add_argument("--center-from", type=Path, metavar="VIDEO_OR_IMAGE",
                   help="measure the centre prior as the lens circle of this video/image "
                        "(default: --sun-video, else the detect stage's lens_circle.json "
                        "beside --detections, else the site's first video in --survey)")
    o.add_argument("--center-prior-sigma-px", type=float, default=0.2,
                   help="how far the principal point may sit from the lens circle's centre "
                        "(1-sigma, px; added in quadrature to the rim fit's own error; "
                        "default 0.2)")
    o.add_argument("--fixed-center", action="store_true",
                   help="keep the camera.toml centre fixed (no prior, no centre fit)")
    o.add_argument("--fit-center", action="store_true",
                   help="fit the lens centre (without a prior: only where the data separate "
                        "it from the tilt, e.g. stars all over the sky)")
    o.add_argument("--center-sigma-px", type=float,
                   help="with --fit-center: prior 1-sigma of the camera.toml centre")
    o.add_argument("--fit-scale", action="store_true", help="also fit a radial scale")
    o.add_argument("--sigma-px", type=float, default=1.0, help="detection pixel sigma")
    o.add_argument("--adsb-sigma-m", type=float, default=10.0,
                   help="ADS-B horizontal position 1-sigma, m")
    o.add_argument("--adsb-alt-sigma-m", type=float, default=10.0)
    o.add_argument("--gate-px", type=float, default=80.0,
                   help="drop detections this far from the starting prediction")
    o.add_argument("--no-refraction", action="store_true")
    o.add_argument("-o", "--output", type=Path, help="write the corrected camera.toml here")
    o.add_argument("--json", type=Path, help="write the fit (parameters, sigmas) as JSON")
    o.set_defaults(func=_orientation)

    h = inner.add_parser("check", help="per-site residuals against located aircraft")
    h.add_argument("out", type=Path, help="run folder of 'skyfix locate'")
    h.add_argument("--survey", type=Path, required=True)
    h.add_argument("--rms-threshold-deg", type=float, default=1.0,
                   help="flag a site whose RMS residual exceeds this (a gross check)")
    h.add_argument("--bias-threshold-deg", type=float, default=0.15,
                   help="flag a mean azimuth or elevation residual beyond this (and 3 SE)")
    h.add_argument("--gate-px", type=float, default=40.0)
    h.add_argument("--json", type=Path, help="write the result as JSON")
    h.set_defaults(func=_check)

    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])


# helpers ----------------------------------------------------------------------------------

def _require(flag: str, value, lo: float, hi: float, what: str) -> None:
    """ConfigError naming ``flag`` unless ``value`` is None or a finite number in [lo, hi]."""
    if value is None:
        return
    vals = value if isinstance(value, (list, tuple)) else [value]
    if not all(math.isfinite(v) and lo <= v <= hi for v in vals):
        raise ConfigError(None, flag, what, value)


def _outputs(files=(), dirs=()) -> None:
    """Check output paths before any work: (flag, path) pairs; None paths are skipped."""
    from skyfix.fsutil import ensure_output_dir, ensure_output_file

    for flag, p in files:
        if p is not None:
            ensure_output_file(p, flag)
    for flag, p in dirs:
        if p is not None:
            ensure_output_dir(p, flag)


def _write_text(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text, encoding="utf-8")
    tmp.replace(path)


def _camera_toml(cam) -> str:
    """camera.toml text of ``cam`` (includes max_theta_deg when it is not the default)."""
    from skyfix.camera import camera_to_toml

    return camera_to_toml(cam)


def _load_camera(path: Path, center=None, need_center: bool = False):
    """Load a camera.toml; without center_px (and not ``need_center``) the image centre
    stands in (only the image size and orientation are used)."""
    from skyfix.camera import camera_from_dict
    from skyfix.fsutil import load_toml

    if not path.exists():
        raise FileNotFoundError(2, "No such file", str(path))
    d = load_toml(path)  # a folder, a binary or a syntax error: ConfigError naming the file
    if "center_px" not in d and center is None and not need_center:
        d["center_px"] = [(d.get("width_px", 960) - 1) / 2.0, (d.get("height_px", 960) - 1) / 2.0]
    return camera_from_dict(d, path, center)


# center -----------------------------------------------------------------------------------

def _center(args) -> int:
    from skyfix.calibrate._io import write_json
    from skyfix.calibrate.center import lens_center
    if args.write and not args.camera:
        raise SkyfixError("--write needs --camera camera.toml")
    if args.output and not args.camera:
        raise SkyfixError("-o needs --camera (the camera.toml to take the lens model from)")
    _require("--frames", args.frames, 1, 100000, "a positive number of frames")
    _outputs(files=(("--json", args.json), ("-o/--output", args.output)))
    if args.camera:
        _load_camera(args.camera)  # a bad camera.toml fails before the video is read
    try:
        circle = lens_center(args.source, args.frames)
    except ImportError:
        raise SkyfixError("the lens-circle finder (skyfix.detect.lens_circle) is not "
                          "installed") from None
    print(f"lens circle ({circle.method}): center_px = [{circle.cx_px:.2f}, {circle.cy_px:.2f}]"
          f"  radius {circle.radius_px:.2f} px  residual {circle.residual_px:.3f} px"
          f"  ({circle.n_points} rim points)")
    if args.json:
        write_json(args.json, {**circle.to_dict(), "source": str(args.source)})
    if args.camera:
        cam = _load_camera(args.camera)
        old = (cam.lens.cx_px, cam.lens.cy_px)
        cam = cam.with_lens(cam.lens.with_center(circle.cx_px, circle.cy_px))
        print(f"{args.camera}: center_px was [{old[0]:.2f}, {old[1]:.2f}] "
              f"(moved {math.hypot(circle.cx_px - old[0], circle.cy_px - old[1]):.2f} px)")
        target = args.output or (args.camera if args.write else None)
        if target:
            _write_text(target, _camera_toml(cam))
            print(f"wrote {target}")
    elif args.output:
        raise SkyfixError("-o needs --camera (the camera.toml to take the lens model from)")
    return 0


# markers ----------------------------------------------------------------------------------

def _markers(args) -> int:
    from skyfix.calibrate._io import write_json
    from skyfix.calibrate.markers import (calibration_json, fit_kannala_brandt_markers,
                                          paper_calibration, plot_figure11, read_markers_csv)
    from skyfix.camera import Camera

    _require("--n-k", args.n_k, 0, 4, "a number of Kannala-Brandt coefficients in 0..4")
    _require("--image-size", args.image_size, 1, 100000, "a positive width and height in px")
    _require("--center", args.center, -1e5, 1e5, "a finite lens centre CX CY in px")
    _outputs(dirs=(("-o/--out", args.out),))
    if args.camera:
        _load_camera(args.camera)
    m = read_markers_csv(args.markers)
    center = tuple(args.center) if args.center else None
    cal = paper_calibration(m, center)
    fit = fit_kannala_brandt_markers(m, n_k=args.n_k, center_px=center)
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    rec = calibration_json(cal, fit, m)
    write_json(out / "calibration.json", rec)
    plot_figure11(cal, out / "figure11.png", title=f"Lens calibration: {args.markers.name}")
    print(f"p_ave = {cal.p_ave_px_per_deg:.4f} px/deg (mean step {cal.mean_step_px:.2f} px per "
          f"{cal.step_deg:g} deg, {len(set(m.rotation))} rotations, {m.u_px.size} markers)")
    print(f"{'step':>12} {'pixel_px':>9} {'std_px':>7} {'diff_px':>8} {'diff_deg':>8}")
    for s in cal.steps:
        print(f"{s['from_deg']:>5g} -> {s['to_deg']:<4g} {s['pixel_distance_px']:9.2f} "
              f"{s['std_px']:7.2f} {s['difference_px']:+8.2f} {s['difference_deg']:+8.3f}")
    print(f"paper model (p_ave + corrections): RMS {cal.rms_residual_deg:.3f} deg at the markers;"
          f" largest rotation deviation {cal.max_rotation_deviation_px:.2f} px")
    print(f"kannala_brandt fit: RMS {fit.rms_px:.3f} px ({fit.rms_deg:.4f} deg), max "
          f"{fit.max_px:.3f} px; f {fit.lens.fx:.2f} px, centre ({fit.lens.cx_px:.2f}, "
          f"{fit.lens.cy_px:.2f}), k {', '.join(f'{x:.3g}' for x in fit.lens.k)}")
    lens = fit.lens if args.model == "kannala_brandt" else cal.lens
    base = _load_camera(args.camera) if args.camera else None
    if base is not None:
        cam = Camera(lens, base.width_px, base.height_px, base.heading_deg, base.tilt_deg,
                     base.tilt_azimuth_deg)
    elif args.image_size:
        cam = Camera(lens, args.image_size[0], args.image_size[1])
    else:
        cam = None
    if cam is not None:
        _write_text(out / "camera.toml", _camera_toml(cam))
        print(f"wrote {out / 'calibration.json'}, {out / 'figure11.png'}, {out / 'camera.toml'}")
    else:
        print(f"wrote {out / 'calibration.json'}, {out / 'figure11.png'} (no camera.toml: give "
              "--camera or --image-size)")
    return 0


# checkerboard -----------------------------------------------------------------------------

def _checkerboard(args) -> int:
    from skyfix.calibrate._io import write_json
    from skyfix.calibrate.checkerboard import (calibrate_checkerboard, detect_corners,
                                               read_corners)
    from skyfix.camera import Camera

    if bool(args.images) == bool(args.corners):
        raise SkyfixError("give checkerboard IMAGES or --corners FILE (one of them)")
    _require("--square-m", args.square_m, 1e-6, 10, "a square size in (0, 10] m")
    _require("--image-size", args.image_size, 1, 100000, "a positive width and height in px")
    _require("--fov-deg", args.fov_deg, 1, 360, "a field of view in [1, 360] deg")
    _require("--fix-k", args.fix_k, 0, 4, "a number of held coefficients in 0..4")
    _outputs(dirs=(("-o/--out", args.out),))
    if args.corners:
        cs = read_corners(args.corners)
    else:
        if not args.board:
            raise SkyfixError("--board COLSxROWS (inner corners) is needed with images")
        try:
            cols, rows = (int(x) for x in args.board.lower().split("x"))
        except ValueError:
            raise SkyfixError(f"--board must be COLSxROWS like 9x6, got {args.board!r}") from None
        cs = detect_corners(args.images, (cols, rows), args.square_m)
    size = tuple(args.image_size) if args.image_size else cs.image_size
    base = _load_camera(args.camera) if args.camera else None
    if size is None and base is not None:
        size = (base.width_px, base.height_px)
    res = calibrate_checkerboard(cs, image_size=size, method=args.method, fov_deg=args.fov_deg,
                                 equal_focal=args.equal_focal, fix_k=args.fix_k,
                                 cross_validate=not args.no_cv)
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "checkerboard.json", res.to_dict())
    L = res.lens
    print(f"{res.n_views} views, {res.n_points} corners, up to {res.max_theta_deg:.1f} deg off "
          f"axis; method {res.method}")
    for name, val in (("fx", L.fx), ("fy", L.fy), ("cx_px", L.cx_px), ("cy_px", L.cy_px),
                      *zip(("k1", "k2", "k3", "k4"), L.k)):
        print(f"  {name:6s} {val:12.6g}  +- {res.sigmas.get(name, float('nan')):.3g}")
    print(f"reprojection RMS {res.rms_px:.3f} px; held-out (leave-one-view-out) RMS "
          + (f"{res.cv_rms_px:.3f} px" if res.cv_rms_px is not None else "not computed"))
    for n in res.notes:
        print(f"note: {n}")
    size = size or (int(round(2 * L.cx_px + 1)), int(round(2 * L.cy_px + 1)))
    cam = Camera(L, int(size[0]), int(size[1]),
                 *((base.heading_deg, base.tilt_deg, base.tilt_azimuth_deg) if base else ()))
    _write_text(out / "camera.toml", _camera_toml(cam))
    print(f"wrote {out / 'checkerboard.json'}, {out / 'camera.toml'}")
    return 0


# orientation ------------------------------------------------------------------------------

def _site(args):
    from skyfix.frames import Geodetic

    if args.survey:
        from skyfix.survey import load_survey

        if not args.site:
            raise SkyfixError("--survey needs --site NAME")
        s = load_survey(args.survey).site(args.site)
        return Geodetic(s.lat_deg, s.lon_deg, s.alt_m)
    if args.site_lat is None or args.site_lon is None or args.site_alt is None:
        raise SkyfixError("give the site position: --survey S --site NAME, or --site-lat, "
                          "--site-lon and --site-alt")
    try:
        return Geodetic(args.site_lat, args.site_lon, args.site_alt)
    except SkyfixError as exc:
        raise SkyfixError(f"site position: {exc}") from None


def _parse_center_prior(text: str):
    try:
        u, v, s = (float(x) for x in text.split(","))
    except ValueError:
        raise ConfigError(None, "--center-prior", "U,V,SIGMA (three numbers, px)",
                          text) from None
    if not (math.isfinite(u) and math.isfinite(v) and s > 0):
        raise ConfigError(None, "--center-prior", "finite U,V and a positive SIGMA", text)
    return u, v, s


def _lens_circle_json_near(detections: Path | None, site: str | None):
    """The detect stage's lens_circle.json for these detections, if there is one
    (``OUT/detect/<site>/`` for ``OUT/identify/<site>.parquet`` or ``OUT/detect/<site>/*``)."""
    if detections is None:
        return None
    d = Path(detections)
    cands = [d.parent / "lens_circle.json"]
    for name in filter(None, (site, d.stem)):
        cands.append(d.parent.parent / "detect" / name / "lens_circle.json")
    return next((c for c in cands if c.is_file()), None)


def _center_prior(args):
    """(u, v, sigma, where from) of the centre prior, or None."""
    if args.fixed_center:
        return None
    if args.center_prior:
        return (*_parse_center_prior(args.center_prior), "--center-prior")
    if not args.center_prior_sigma_px > 0:
        raise ConfigError(None, "--center-prior-sigma-px", "a positive number (px)",
                          args.center_prior_sigma_px)
    src, explicit = args.center_from, args.center_from is not None
    if src is None and args.sun_video:
        src = args.sun_video[0]
    # the detect stage already fitted this site's lens circle: reuse it rather than decode
    # the survey's video a second time
    j = _lens_circle_json_near(args.detections, args.site) if src is None else None
    if src is None and j is None and args.survey and args.site:
        from skyfix.survey import load_survey

        vids = load_survey(args.survey).site(args.site).videos
        src = vids[0].video if vids else None
    if j is not None:
        from skyfix.detect.lens_circle import read_lens_circle_json

        circle = read_lens_circle_json(j)
        where = f"lens circle in {j}"
    elif src is not None:
        from skyfix.calibrate.center import lens_center

        try:
            circle = lens_center(src)
        except SkyfixError as exc:
            if explicit:
                raise
            # found automatically: a video without a usable rim (night, no dark surround)
            # is not an error, the fit goes on without the prior
            print(f"note: no centre prior from {src}: {exc}")
            return None
        where = f"lens circle of {src}"
    else:
        return None
    # the rim fit's own error (RMS residual over ~n points on the circle) and the assumed
    # offset of the principal point from the rim's centre, in quadrature
    n = max(int(getattr(circle, "n_points", 0) or 0), 3)
    s_fit = circle.residual_px * math.sqrt(2.0 / n)
    sigma = math.hypot(s_fit, args.center_prior_sigma_px)
    return (circle.cx_px, circle.cy_px, sigma,
            f"{where}, {circle.method}, rim residual {circle.residual_px:.3f} px; sigma = rim "
            f"fit {s_fit:.3f} (+) principal-point offset {args.center_prior_sigma_px:g}")


def _orientation(args) -> int:
    import numpy as np

    from skyfix.calibrate import orientation as O
    from skyfix.calibrate._io import read_numeric_csv, read_table, write_json
    from skyfix.errors import DataError

    _require("--sigma-px", args.sigma_px, 1e-6, 1e4, "a positive pixel sigma")
    _require("--gate-px", args.gate_px, 1e-6, 1e5, "a positive gate in px")
    _require("--adsb-sigma-m", args.adsb_sigma_m, 1e-6, 1e5, "a positive sigma in m")
    _require("--adsb-alt-sigma-m", args.adsb_alt_sigma_m, 1e-6, 1e5, "a positive sigma in m")
    _require("--center-prior-sigma-px", args.center_prior_sigma_px, 1e-6, 1e4,
             "a positive sigma in px")
    _require("--center-sigma-px", args.center_sigma_px, 1e-6, 1e4, "a positive sigma in px")
    _outputs(files=(("--json", args.json), ("-o/--output", args.output)))
    cam = _load_camera(args.camera, need_center=True)
    site = _site(args)
    refr = not args.no_refraction
    obs = []
    if args.landmarks:
        t = read_numeric_csv(args.landmarks, ("u_px", "v_px", "lat_deg", "lon_deg", "alt_m"),
                             text=("name",))
        obs.append(O.landmark_observations(t["u_px"], t["v_px"], t["lat_deg"], t["lon_deg"],
                                           t["alt_m"], site, sigma_px=args.sigma_px,
                                           labels=t.get("name")))
    if args.sun:
        t = read_numeric_csv(args.sun, ("t_unix_s", "u_px", "v_px"))
        obs.append(O.sun_observations(t["t_unix_s"], t["u_px"], t["v_px"], site,
                                      sigma_px=args.sigma_px, refraction=refr))
    for video in args.sun_video or ():
        from skyfix.survey import frames_csv_for

        ts, us, vs = O.sun_track_from_video(video, frames_csv_for(video))
        print(f"{video}: sun found in {ts.size} sampled frames")
        if ts.size:
            obs.append(O.sun_observations(ts, us, vs, site, sigma_px=args.sigma_px,
                                          refraction=refr))
    if bool(args.adsb) != bool(args.detections):
        raise SkyfixError("--adsb and --detections go together")
    if args.adsb:
        a = read_table(args.adsb, ("t_unix_s", "lat_deg", "lon_deg", "alt_m"), text=("icao24",))
        if args.icao:
            if "icao24" not in a:
                raise DataError(args.adsb, "no column 'icao24' to select --icao from")
            sel = np.char.lower(a["icao24"].astype(str)) == args.icao.lower()
            if not sel.any():
                raise DataError(args.adsb, f"no rows with icao24 {args.icao!r}")
            a = {k: v[sel] for k, v in a.items()}
        elif "icao24" in a and len(set(a["icao24"])) > 1:
            raise DataError(args.adsb, f"{len(set(a['icao24']))} aircraft in the table: pick "
                            "one with --icao")
        d = read_table(args.detections, ("t_unix_s", "u_px", "v_px"), ("track_id",),
                       text=("class",))
        keep = np.ones(d["u_px"].size, bool)
        if "class" in d:
            keep &= d["class"] == "aircraft"
        if args.track_id is not None:
            if "track_id" not in d:
                raise DataError(args.detections, "no column 'track_id' for --track-id")
            keep &= d["track_id"] == args.track_id
        ob = O.adsb_observations(d["t_unix_s"][keep], d["u_px"][keep], d["v_px"][keep],
                                 a["t_unix_s"], a["lat_deg"], a["lon_deg"], a["alt_m"], site,
                                 sigma_px=args.sigma_px, sigma_pos_m=args.adsb_sigma_m,
                                 sigma_alt_m=args.adsb_alt_sigma_m)
        n0 = len(ob)
        ob = O.gate_observations(ob, cam, args.gate_px)
        print(f"ADS-B pass: {len(ob)} of {n0} detections within {args.gate_px:g} px of the "
              "starting prediction")
        obs.append(ob)
    if args.stars:
        t = read_numeric_csv(args.stars, ("t_unix_s", "u_px", "v_px"), text=("name",))
        if "name" not in t:
            raise DataError(args.stars, "missing column 'name' (the star's name)", line=1)
        obs.append(O.star_observations(t["name"], t["t_unix_s"], t["u_px"], t["v_px"], site,
                                       sigma_px=min(args.sigma_px, 0.5), refraction=refr))
    if args.star_image:
        if args.time is None:
            raise SkyfixError("--star-image needs --time T_UNIX_S (when it was taken)")
        from skyfix.calibrate.center import read_gray_frames

        g = read_gray_frames(args.star_image, 1)[0]
        su, sv, _ = O.detect_point_sources(g)
        st, _ = O.match_stars(su, sv, args.time, site, cam, gate_px=max(args.gate_px / 3, 10),
                              refraction=refr)
        print(f"{args.star_image}: {su.size} point sources, {len(st)} identified stars")
        obs.append(st)
    if not obs or not any(len(o) for o in obs):
        raise SkyfixError("no observations: give --landmarks, --sun, --sun-video, --adsb with "
                          "--detections, --stars or --star-image")
    prior = _center_prior(args)
    if prior is not None:
        print(f"centre prior: ({prior[0]:.2f}, {prior[1]:.2f}) +- {prior[2]:.3g} px "
              f"({prior[3]}); camera.toml had ({cam.lens.cx_px:.2f}, {cam.lens.cy_px:.2f})")
        fit = O.fit_orientation(cam, obs, center_prior=prior[:3], fit_scale=args.fit_scale)
    else:
        if not args.fit_center and not args.fixed_center:
            print("note: no centre prior (give --center-prior, --center-from, --sun-video or "
                  "--survey with videos): the camera.toml centre is held fixed")
        fit = O.fit_orientation(cam, obs, fit_center=args.fit_center and not args.fixed_center,
                                fit_scale=args.fit_scale, center_sigma_px=args.center_sigma_px)
    P, S = fit.params, fit.sigmas
    print(f"heading_deg      {P['heading_deg']:10.4f} +- {S['heading_deg']:.4f}  (was "
          f"{cam.heading_deg:.4f})")
    print(f"tilt_deg         {P['tilt_deg']:10.4f} +- {S.get('tilt_deg', float('nan')):.4f}  "
          f"toward {P['tilt_azimuth_deg']:.2f} +- {S.get('tilt_azimuth_deg', float('nan')):.2f}"
          " deg azimuth")
    for key in ("cx_px", "cy_px", "scale", "offset_s"):
        if key in P:
            print(f"{key:16s} {P[key]:10.4f} +- {S[key]:.4f}")
    for src, st in fit.per_source.items():
        print(f"  {src:8s} {st['n_used']:5d}/{st['n']:<5d} used  RMS {st['rms_px']:.3f} px  "
              f"{st['rms_deg']:.4f} deg")
    print(f"overall RMS {fit.rms_px:.3f} px ({fit.rms_deg:.4f} deg), reduced chi2 "
          f"{fit.chi2_reduced:.2f}, {fit.n_outliers} outliers left out")
    if "separability" in fit.extra:
        c = fit.extra["correlation_center_tilt"]
        sep = fit.extra["separability"]
        print("correlation centre/tilt (fit): " + "  ".join(
            f"{k.replace('_px', '').replace('_deg', '')} {val:+.3f}" for k, val in c.items()))
        print(f"from the data alone: centre-tilt canonical correlation "
              f"{sep['canonical_correlation']:.3f}, tilt sigma "
              f"{sep['tilt_sigma_data_only_deg']:.3g} deg, centre sigma "
              f"{sep['center_sigma_data_only_px']:.3g} px along image direction "
              f"{sep['weak_center_direction_deg']:.0f} deg")
    sys.stdout.flush()
    for w in fit.warnings:
        print(f"warning: {w}", file=sys.stderr)
    sys.stderr.flush()
    if args.json:
        write_json(args.json, fit.to_dict())
    if args.output:
        _write_text(args.output, _camera_toml(fit.camera))
        print(f"wrote {args.output}")
    return 0


# check ------------------------------------------------------------------------------------

def _check(args) -> int:
    from skyfix.calibrate._io import write_json
    from skyfix.calibrate.check import check_run
    from skyfix.survey import load_survey

    _require("--rms-threshold-deg", args.rms_threshold_deg, 1e-9, 180, "a positive angle in deg")
    _require("--bias-threshold-deg", args.bias_threshold_deg, 1e-9, 180,
             "a positive angle in deg")
    _require("--gate-px", args.gate_px, 1e-6, 1e5, "a positive gate in px")
    _outputs(files=(("--json", args.json),))
    survey = load_survey(args.survey)
    res = check_run(args.out, survey, gate_px=args.gate_px,
                    rms_threshold_deg=args.rms_threshold_deg,
                    bias_threshold_deg=args.bias_threshold_deg)
    print(f"{'site':10s} {'n':>6s} {'rms_deg':>8s} {'bias_az':>8s} {'bias_el':>8s}  verdict")
    for r in res:
        print(f"{r.site:10s} {r.n:6d} {r.rms_deg:8.3f} {r.bias_az_deg:+8.3f} "
              f"{r.bias_el_deg:+8.3f}  {'BUMPED? ' if r.flagged else ''}{r.reason}")
        if r.flagged and r.correction:
            c = r.correction
            print(f"{'':10s} refit against the located aircraft: heading "
                  f"{c['heading_deg']:.3f} ({c['delta_heading_deg']:+.3f}), tilt "
                  f"{c['tilt_deg']:.3f} toward {c['tilt_azimuth_deg']:.1f}")
    if args.json:
        write_json(args.json, {"sites": [r.to_dict() for r in res]})
    return 1 if any(r.flagged for r in res) else 0

