"""Scenario files: what the simulator renders (TOML, validated in one place).

A scenario names a start time and duration, a survey origin, optional runway, the sites (each
with the camera it *writes* to camera.toml and the true camera it renders with), the clocks,
the aircraft and their paths, the sky and the distractors. See ``docs/simulate.md`` for every
key. Every bad value raises :class:`skyfix.errors.ConfigError` naming the file and the key.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import numpy as np

from skyfix.camera import Camera, camera_from_dict
from skyfix.errors import ConfigError
from skyfix.frames import Geodetic, enu_to_geodetic, geodetic_to_enu
from skyfix.survey import SITE_NAME_RE

__all__ = ["Scenario", "SiteSpec", "AircraftSpec", "SkySpec", "DistractorSpec", "VideoSpec",
           "RunwaySpec", "load_scenario", "builtin_scenarios", "scenario_from_dict",
           "AIRCRAFT_KINDS", "PATH_TYPES"]

AIRCRAFT_KINDS = ("jet", "prop", "helicopter", "drone")
PATH_TYPES = ("approach", "departure", "level", "transit", "hover", "waypoints", "file")
_DEFAULT_SPAN_M = {"jet": 34.0, "prop": 20.0, "helicopter": 14.0, "drone": 0.8}
_LENGTH_RATIO = {"jet": 1.05, "prop": 0.75, "helicopter": 1.1, "drone": 1.0}


class _T:
    """A TOML table with its file and dotted location, for validated reads."""

    def __init__(self, d: dict, file, where: str = ""):
        if not isinstance(d, dict):
            raise ConfigError(file, where or None, "a table", d)
        self.d, self.file, self.where = d, file, where
        self.used: set[str] = set()

    def key(self, k: str) -> str:
        return f"{self.where}.{k}" if self.where else k

    def has(self, k: str) -> bool:
        return k in self.d

    def raw(self, k: str, default=...):
        self.used.add(k)
        if k not in self.d:
            if default is ...:
                raise ConfigError(self.file, self.key(k), "a value (missing key)")
            return default
        return self.d[k]

    def num(self, k: str, default=..., lo=-math.inf, hi=math.inf, *, lo_open=False) -> float:
        v = self.raw(k, default)
        if v is None:
            return v
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ConfigError(self.file, self.key(k), "a finite number", v)
        if v < lo or v > hi or (lo_open and v == lo):
            rng = f"{'(' if lo_open else '['}{lo}, {hi}]"
            raise ConfigError(self.file, self.key(k), f"a number in {rng}", v)
        return float(v)

    def int(self, k: str, default=..., lo=0, hi=10**9) -> int:
        v = self.raw(k, default)
        if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
            raise ConfigError(self.file, self.key(k), f"an integer in [{lo}, {hi}]", v)
        return int(v)

    def str(self, k: str, default=..., choices=None) -> str:
        v = self.raw(k, default)
        if not isinstance(v, str) or (choices is not None and v not in choices):
            exp = f"one of {list(choices)}" if choices is not None else "a string"
            raise ConfigError(self.file, self.key(k), exp, v)
        return v

    def bool(self, k: str, default=...) -> bool:
        v = self.raw(k, default)
        if not isinstance(v, bool):
            raise ConfigError(self.file, self.key(k), "true or false", v)
        return v

    def vec(self, k: str, n: int, default=...) -> tuple[float, ...]:
        v = self.raw(k, default)
        if (not isinstance(v, list) or len(v) != n or not all(
                isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)
                for x in v)):
            raise ConfigError(self.file, self.key(k), f"a list of {n} finite numbers", v)
        return tuple(float(x) for x in v)

    def table(self, k: str, default=...) -> "_T":
        v = self.raw(k, default)
        if v is None:
            return None
        return _T(v, self.file, self.key(k))

    def done(self) -> None:
        """Reject unknown keys (typos must not pass silently)."""
        extra = sorted(set(self.d) - self.used)
        if extra:
            raise ConfigError(self.file, self.key(extra[0]), "a known key (unknown key; "
                              "see docs/simulate.md)", extra[0])


@dataclass(frozen=True)
class RunwaySpec:
    """A runway threshold (WGS84) and landing heading; ENU position at the survey origin."""

    lat_deg: float
    lon_deg: float
    alt_m: float
    heading_deg: float
    name: str
    length_m: float
    position_enu: tuple[float, float, float]


@dataclass(frozen=True)
class SiteSpec:
    """One camera site: position, written and true cameras, clock, dropped frames."""

    name: str
    lat_deg: float
    lon_deg: float
    alt_m: float
    position_enu: tuple[float, float, float]
    camera: Camera            # what camera.toml says
    camera_true: Camera       # what renders (install errors applied)
    write_center: bool
    clock_offset_s: float
    clock_jitter_s: float
    clock_drift_ppm: float
    drop_rate: float
    dropped_frames: tuple[int, ...]
    start_phase_s: float | None
    camera_height_m: float
    shake_rms_deg: float = 0.0     # mount shake, per axis (simulate.shake)
    shake_tau_s: float = 0.3       # its correlation time


@dataclass(frozen=True)
class AircraftSpec:
    """One aircraft: silhouette kind and size, path parameters, contrast against the sky."""

    object_id: int
    kind: str
    wingspan_m: float
    length_m: float
    path: dict                 # validated path parameters, "type" key included
    contrast: float            # > 0 darker than the sky, < 0 brighter (fraction of sky luma)
    t_start_s: float
    t_end_s: float
    label: str = ""


@dataclass(frozen=True)
class SkySpec:
    brightness: float = 170.0      # luma of the overcast sky at the zenith (0-255)
    overcast: float = 0.7          # 0 clear blue sky, 1 fully overcast
    cloud_cover: float = 0.45      # fraction of sky in clouds (0-1)
    cloud_contrast: float = 0.12   # cloud luma change, fraction of sky luma
    cloud_height_m: float = 1500.0
    cloud_scale_m: float = 900.0   # typical cloud size
    wind_mps: tuple[float, float] = (6.0, 2.0)   # cloud drift (east, north)
    cloud_evolution_s: float = 40.0  # time scale of cloud shape change
    sun: bool = False
    sun_azimuth_deg: float = 200.0
    sun_elevation_deg: float = 55.0
    glare: float = 0.6
    vignetting: float = 0.35       # fractional luma loss at the lens edge
    noise_sigma: float = 1.8       # sensor noise, grey levels
    visibility_m: float = 15000.0  # atmospheric extinction of object contrast
    skyline_scale: float = 1.0     # scales the skyline (tree line, buildings: ~1-10 deg)
    exposure_changes_per_min: float = 0.0  # auto-exposure steps (gain +-3..10 %, 0.3 s ramp)


@dataclass(frozen=True)
class DistractorSpec:
    """Counts per site (each site gets its own random distractors)."""

    birds: int = 4
    insects: int = 1
    ground: int = 3
    trees: int = 6
    bird_range_m: tuple[float, float] = (20.0, 250.0)
    # [from, to] clockwise, or a tuple of such sectors: no trees there
    tree_free_azimuth_deg: tuple | None = None


@dataclass(frozen=True)
class VideoSpec:
    codec: str = "libx264"
    bitrate_bps: int = 3_000_000
    preset: str = "ultrafast"
    segment_s: float = 0.0         # 0: one video per site


@dataclass(frozen=True)
class Scenario:
    """A validated scenario (see module docstring)."""

    name: str
    source: str                    # file path or "builtin:<name>"
    text: str                      # the TOML text (copied to truth/scenario.toml)
    start_unix_s: float
    duration_s: float
    fps: float
    origin: Geodetic
    runway: RunwaySpec | None
    sites: tuple[SiteSpec, ...]
    aircraft: tuple[AircraftSpec, ...]
    sky: SkySpec = field(default_factory=SkySpec)
    distractors: DistractorSpec = field(default_factory=DistractorSpec)
    video: VideoSpec = field(default_factory=VideoSpec)

    @property
    def n_frames(self) -> int:
        """Nominal frames per site (before drops)."""
        return int(round(self.duration_s * self.fps))

    def site(self, name: str) -> SiteSpec:
        for s in self.sites:
            if s.name == name:
                return s
        raise KeyError(name)


# ------------------------------------------------------------------------------------

def _scenario_dir():
    return resources.files("skyfix.simulate").joinpath("scenarios")


def builtin_scenarios() -> list[str]:
    """Names of the built-in scenarios (``skyfix simulate NAME``)."""
    return sorted(p.name[:-5] for p in _scenario_dir().iterdir() if p.name.endswith(".toml"))


def load_scenario(path_or_name: str | Path) -> Scenario:
    """Load and validate a scenario file, or a built-in scenario by name.

    Parameters
    ----------
    path_or_name : a TOML file, or one of :func:`builtin_scenarios` (e.g. ``"atsugi"``)

    Raises ConfigError naming the file and key for any bad value.
    """
    p = Path(path_or_name)
    name = str(path_or_name)
    if not p.is_file() and p.suffix.lower() != ".toml" and name in builtin_scenarios():
        text = _scenario_dir().joinpath(name + ".toml").read_text(encoding="utf-8")
        source, base = f"builtin:{name}", None
    elif p.is_file():
        text = p.read_text(encoding="utf-8")
        source, base = str(p), p.resolve().parent
    elif p.suffix.lower() == ".toml":
        raise ConfigError(p, None, "an existing scenario TOML file")
    else:
        raise ConfigError(None, None, f"a scenario file or one of {builtin_scenarios()}", name)
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(source, None, f"valid TOML ({exc})") from None
    return scenario_from_dict(doc, source=source, text=text, base_dir=base)


def _geodetic_or_enu(t: _T, origin: Geodetic | None, what: str):
    """Position from lat_deg/lon_deg/alt_m, or from east_m/north_m/up_m at the origin."""
    if t.has("lat_deg"):
        g = Geodetic(t.num("lat_deg", lo=-90, hi=90), t.num("lon_deg", lo=-180, hi=360),
                     t.num("alt_m"))
        if origin is None:
            return g, (0.0, 0.0, 0.0)
        return g, tuple(map(float, geodetic_to_enu(g.lat_deg, g.lon_deg, g.alt_m, origin)))
    if t.has("east_m") or t.has("north_m"):
        enu = (t.num("east_m", 0.0), t.num("north_m", 0.0), t.num("up_m", 0.0))
        lat, lon, alt = enu_to_geodetic(np.array(enu), origin)
        return Geodetic(float(lat), float(lon), float(alt)), enu
    raise ConfigError(t.file, t.where, f"{what} position: lat_deg, lon_deg, alt_m "
                                       "or east_m, north_m, up_m")


def _camera(t: _T, fallback_size: tuple[int, int]) -> Camera:
    d = dict(t.d)
    t.used.update(d)
    d.setdefault("width_px", fallback_size[0])
    d.setdefault("height_px", fallback_size[1])
    d.setdefault("heading_deg", 0.0)
    if "center_px" not in d:
        d["center_px"] = [(d["width_px"] - 1) / 2.0, (d["height_px"] - 1) / 2.0]
    known = {"model", "px_per_deg", "center_px", "theta_correction", "max_theta_deg", "fx",
             "fy", "k", "width_px", "height_px", "heading_deg", "tilt_deg", "tilt_azimuth_deg"}
    bad = sorted(set(d) - known)
    if bad:
        raise ConfigError(t.file, t.key(bad[0]), "a camera.toml key", bad[0])
    try:
        return camera_from_dict(d, t.file)
    except ConfigError as exc:  # re-key under this table
        key = t.key(exc.key) if exc.key else t.where
        raise ConfigError(t.file, key, exc.expected, exc.got) from None


def _true_camera(cam: Camera, err: _T | None) -> Camera:
    if err is None:
        return cam
    dh = err.num("heading_deg", 0.0, -180, 180)
    tilt = err.num("tilt_deg", 0.0, 0, 30)
    tilt_az = err.num("tilt_azimuth_deg", 0.0, -360, 360)
    dcx = err.num("center_dx_px", 0.0, -200, 200)
    dcy = err.num("center_dy_px", 0.0, -200, 200)
    scale = err.num("px_per_deg_scale", 1.0, 0.5, 2.0)
    err.done()
    from dataclasses import replace

    lens = cam.lens.with_center(cam.lens.cx_px + dcx, cam.lens.cy_px + dcy)
    if scale != 1.0:
        if hasattr(lens, "px_per_deg"):
            lens = replace(lens, px_per_deg=lens.px_per_deg * scale)
        else:
            lens = replace(lens, fx=lens.fx * scale, fy=lens.fy * scale)
    if cam.tilt_deg and tilt:
        raise ConfigError(err.file, err.key("tilt_deg"),
                          "no install tilt when the written camera already has a tilt", tilt)
    return Camera(lens=lens, width_px=cam.width_px, height_px=cam.height_px,
                  heading_deg=(cam.heading_deg + dh) % 360.0,
                  tilt_deg=tilt or cam.tilt_deg,
                  tilt_azimuth_deg=tilt_az if tilt else cam.tilt_azimuth_deg)


def _path(t: _T, scen_runway: RunwaySpec | None, origin: Geodetic, base_dir, duration_s) -> dict:
    ptype = t.str("type", choices=PATH_TYPES)
    p: dict = {"type": ptype}
    if ptype in ("approach", "departure"):
        if scen_runway is None:
            raise ConfigError(t.file, t.key("type"), f"a [runway] table for a {ptype} path",
                              ptype)
        p["speed_mps"] = t.num("speed_mps", 70.0, 1, 400, lo_open=True)
        p["lateral_m"] = t.num("lateral_m", 0.0)
        p["heading_offset_deg"] = t.num("heading_offset_deg", 0.0, -45, 45)
        if ptype == "approach":
            p["glide_deg"] = t.num("glide_deg", 3.0, 0.5, 15)
            p["aim_m"] = t.num("aim_m", 400.0, -5000, 5000)
            # time (scenario seconds) at which the aircraft is over the threshold
            p["t_threshold_s"] = t.num("t_threshold_s", duration_s / 2)
        else:
            p["climb_deg"] = t.num("climb_deg", 8.0, 0.5, 30)
            p["rotate_m"] = t.num("rotate_m", 1200.0, -5000, 5000)
            p["t_rotate_s"] = t.num("t_rotate_s", duration_s / 2)
        p["wheel_height_m"] = t.num("wheel_height_m", 3.0, 0, 20)
    elif ptype in ("level", "transit"):
        p["start_enu_m"] = t.vec("start_enu_m", 3)
        p["heading_deg"] = t.num("heading_deg", lo=-360, hi=360)
        p["speed_mps"] = t.num("speed_mps", 60.0, 0, 400)
        p["climb_mps"] = t.num("climb_mps", 0.0, -50, 50)
        p["t0_s"] = t.num("t0_s", 0.0)
    elif ptype == "hover":
        p["center_enu_m"] = t.vec("center_enu_m", 3)
        p["heading_deg"] = t.num("heading_deg", 0.0, -360, 360)
        p["drift_radius_m"] = t.num("drift_radius_m", 3.0, 0, 500)
        p["drift_period_s"] = t.num("drift_period_s", 20.0, 0.1, 1e5, lo_open=True)
        p["bob_m"] = t.num("bob_m", 0.5, 0, 50)
    elif ptype == "waypoints":
        w = t.raw("points")
        if (not isinstance(w, list) or len(w) < 2 or not all(
                isinstance(r, list) and len(r) == 4 and all(isinstance(x, (int, float))
                                                            for x in r) for r in w)):
            raise ConfigError(t.file, t.key("points"),
                              "at least two [t_s, east_m, north_m, up_m] rows", w)
        a = np.asarray(w, float)
        if np.any(np.diff(a[:, 0]) <= 0):
            raise ConfigError(t.file, t.key("points"), "increasing t_s", a[:, 0].tolist())
        p["points"] = a.tolist()
    elif ptype == "file":
        f = t.str("file")
        fp = Path(f)
        if not fp.is_absolute() and base_dir is not None:
            fp = Path(base_dir) / fp
        if not fp.is_file():
            raise ConfigError(t.file, t.key("file"), "an existing trajectory file", str(fp))
        p["file"] = str(fp)
        p["format"] = t.str("format", "auto")
        p["time_offset_s"] = t.num("time_offset_s", 0.0)
        p["select"] = t.str("select", "")
        p["select_column"] = t.str("select_column", "")
        from skyfix.simulate.paths import TRAJECTORY_READERS

        if p["format"] not in ("auto", *TRAJECTORY_READERS):
            raise ConfigError(t.file, t.key("format"),
                              f"one of {['auto', *TRAJECTORY_READERS]}", p["format"])
    t.done()
    return p


def _sectors(k: "_T", key: str):
    """[from, to] (degrees, clockwise) or a list of such pairs."""
    v = k.raw(key)
    if isinstance(v, list) and v and all(isinstance(x, list) for x in v):
        out = []
        for x in v:
            if (len(x) != 2 or not all(isinstance(y, (int, float)) and not isinstance(y, bool)
                                       and math.isfinite(y) for y in x)):
                raise ConfigError(k.file, k.key(key),
                                  "[from_deg, to_deg] or a list of [from_deg, to_deg]", v)
            out.append((float(x[0]), float(x[1])))
        return tuple(out)
    if (not isinstance(v, list) or len(v) != 2 or not all(
            isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)
            for x in v)):
        raise ConfigError(k.file, k.key(key), "[from_deg, to_deg] or a list of [from_deg, to_deg]",
                          v)
    return (float(v[0]), float(v[1]))


def scenario_from_dict(doc: dict, *, source: str = "<scenario>", text: str = "",
                       base_dir: str | Path | None = None) -> Scenario:
    """Validate a parsed scenario document (see :func:`load_scenario`)."""
    top = _T(doc, source)
    name = top.str("name", "scenario")
    start = top.num("start_unix_s", 1_653_030_000.0, 0, 4.1e9)
    duration = top.num("duration_s", lo=0, hi=3600, lo_open=True)
    fps = top.num("fps", 30.0, 1, 240)
    top.int("seed", 0)  # documented default seed (the API's seed argument wins)
    o = top.table("origin")
    origin = Geodetic(o.num("lat_deg", lo=-90, hi=90), o.num("lon_deg", lo=-180, hi=360),
                      o.num("alt_m", 0.0))
    o.done()
    runway = None
    if top.has("runway"):
        r = top.table("runway")
        g, enu = _geodetic_or_enu(r, origin, "runway")
        runway = RunwaySpec(g.lat_deg, g.lon_deg, g.alt_m, r.num("heading_deg", lo=0, hi=360),
                            r.str("name", ""), r.num("length_m", 2400.0, 0, 10000), enu)
        r.done()
    width_px = top.int("width_px", 960, 16, 8192)
    height_px = top.int("height_px", width_px, 16, 8192)
    if width_px % 2 or height_px % 2:
        raise ConfigError(source, "width_px", "even frame sizes (yuv420p)", (width_px, height_px))

    sites_raw = top.raw("sites")
    if not isinstance(sites_raw, list) or not sites_raw:
        raise ConfigError(source, "sites", "at least one [[sites]] table")
    sites = []
    for i, sd in enumerate(sites_raw):
        s = _T(sd, source, f"sites[{i}]")
        sname = s.str("name")
        if not SITE_NAME_RE.match(sname) or any(x.name == sname for x in sites):
            raise ConfigError(source, s.key("name"), "a unique site name of letters, digits, "
                                                     "_ or -", sname)
        g, enu = _geodetic_or_enu(s, origin, "site")
        for k in ("lat_deg", "lon_deg", "alt_m", "east_m", "north_m", "up_m"):
            s.used.add(k)
        cam_t = s.table("camera", {"model": "equidistant", "px_per_deg": 4.807 * width_px / 960})
        cam = _camera(cam_t, (width_px, height_px))
        if (cam.width_px, cam.height_px) != (width_px, height_px):
            raise ConfigError(source, cam_t.key("width_px"),
                              f"the scenario frame size {width_px}x{height_px}",
                              (cam.width_px, cam.height_px))
        cam_true = _true_camera(cam, s.table("install_error", None))
        dropped = s.raw("dropped_frames", [])
        if not isinstance(dropped, list) or not all(isinstance(x, int) and x > 0 for x in dropped):
            raise ConfigError(source, s.key("dropped_frames"),
                              "a list of positive nominal frame numbers", dropped)
        phase = s.raw("start_phase_s", None)
        if phase is not None:
            phase = s.num("start_phase_s", lo=0, hi=1.0 / fps)
        sites.append(SiteSpec(
            name=sname, lat_deg=g.lat_deg, lon_deg=g.lon_deg, alt_m=g.alt_m,
            position_enu=tuple(map(float, enu)), camera=cam, camera_true=cam_true,
            write_center=s.bool("write_center", True),
            clock_offset_s=s.num("clock_offset_s", 0.0, -3600, 3600),
            clock_jitter_s=s.num("clock_jitter_s", 0.0005, 0, 0.01),
            clock_drift_ppm=s.num("clock_drift_ppm", 0.0, -1000, 1000),
            drop_rate=s.num("drop_rate", 0.0, 0, 0.5),
            dropped_frames=tuple(sorted(set(dropped))),
            start_phase_s=phase,
            camera_height_m=s.num("camera_height_m", 1.5, 0, 100),
            shake_rms_deg=s.num("shake_rms_deg", 0.0, 0, 1.0),
            shake_tau_s=s.num("shake_tau_s", 0.3, 0.01, 10.0)))
        s.done()

    aircraft = []
    for i, ad in enumerate(top.raw("aircraft", [])):
        a = _T(ad, source, f"aircraft[{i}]")
        kind = a.str("kind", "jet", choices=AIRCRAFT_KINDS)
        span = a.num("wingspan_m", _DEFAULT_SPAN_M[kind], 0.2, 90)
        oid = a.int("object_id", i + 1, 1, 999)
        if any(x.object_id == oid for x in aircraft):
            raise ConfigError(source, a.key("object_id"), "a unique object_id", oid)
        path = _path(a.table("path"), runway, origin, base_dir, duration)
        aircraft.append(AircraftSpec(
            object_id=oid, kind=kind, wingspan_m=span,
            length_m=a.num("length_m", span * _LENGTH_RATIO[kind], 0.2, 100),
            path=path, contrast=a.num("contrast", 0.45, -1.0, 0.95),
            t_start_s=a.num("t_start_s", 0.0), t_end_s=a.num("t_end_s", duration),
            label=a.str("label", "")))
        a.done()

    sky = SkySpec()
    if top.has("sky"):
        k = top.table("sky")
        sky = SkySpec(
            brightness=k.num("brightness", sky.brightness, 10, 250),
            overcast=k.num("overcast", sky.overcast, 0, 1),
            cloud_cover=k.num("cloud_cover", sky.cloud_cover, 0, 1),
            cloud_contrast=k.num("cloud_contrast", sky.cloud_contrast, 0, 1),
            cloud_height_m=k.num("cloud_height_m", sky.cloud_height_m, 50, 20000),
            cloud_scale_m=k.num("cloud_scale_m", sky.cloud_scale_m, 10, 1e5),
            wind_mps=k.vec("wind_mps", 2, list(sky.wind_mps)),
            cloud_evolution_s=k.num("cloud_evolution_s", sky.cloud_evolution_s, 1, 1e5),
            sun=k.bool("sun", sky.sun),
            sun_azimuth_deg=k.num("sun_azimuth_deg", sky.sun_azimuth_deg, -360, 360),
            sun_elevation_deg=k.num("sun_elevation_deg", sky.sun_elevation_deg, -10, 90),
            glare=k.num("glare", sky.glare, 0, 2),
            vignetting=k.num("vignetting", sky.vignetting, 0, 0.9),
            noise_sigma=k.num("noise_sigma", sky.noise_sigma, 0, 30),
            visibility_m=k.num("visibility_m", sky.visibility_m, 100, 1e6),
            skyline_scale=k.num("skyline_scale", sky.skyline_scale, 0, 5),
            exposure_changes_per_min=k.num("exposure_changes_per_min",
                                           sky.exposure_changes_per_min, 0, 120))
        k.done()
    dis = DistractorSpec()
    if top.has("distractors"):
        k = top.table("distractors")
        dis = DistractorSpec(
            birds=k.int("birds", dis.birds, 0, 200), insects=k.int("insects", dis.insects, 0, 50),
            ground=k.int("ground", dis.ground, 0, 100), trees=k.int("trees", dis.trees, 0, 100),
            bird_range_m=k.vec("bird_range_m", 2, list(dis.bird_range_m)),
            tree_free_azimuth_deg=(_sectors(k, "tree_free_azimuth_deg")
                                   if k.has("tree_free_azimuth_deg") else None))
        if not 1 <= dis.bird_range_m[0] < dis.bird_range_m[1]:
            raise ConfigError(source, k.key("bird_range_m"), "[near_m, far_m], 1 <= near < far",
                              list(dis.bird_range_m))
        k.done()
    vid = VideoSpec()
    if top.has("video"):
        k = top.table("video")
        vid = VideoSpec(codec=k.str("codec", vid.codec, choices=("libx264", "mpeg4")),
                        bitrate_bps=k.int("bitrate_bps", vid.bitrate_bps, 50_000, 100_000_000),
                        preset=k.str("preset", vid.preset),
                        segment_s=k.num("segment_s", vid.segment_s, 0, 3600))
        k.done()
    top.done()
    return Scenario(name=name, source=source, text=text, start_unix_s=start, duration_s=duration,
                    fps=fps, origin=origin, runway=runway, sites=tuple(sites),
                    aircraft=tuple(aircraft), sky=sky, distractors=dis, video=vid)
