"""node.toml: the node agent's configuration, loaded and validated in one place.

::

    site = "A"                          # [A-Za-z0-9_-]{1,64}
    data_dir = "/var/lib/skyfix-node"   # spool, partial segments (relative: to node.toml)

    [camera]
    source = "picamera2"                # picamera2 | opencv | file | synthetic
    device = "0"                        # opencv: index, /dev/videoN, rtsp://... or a GStreamer pipeline
    path = "clip.mp4"                   # file: a video (its .frames.csv, if any, gives the stamps)
    width_px = 960                      # segment geometry (frames are centre-cropped and scaled)
    height_px = 960
    fps = 30.0
    realtime = true                     # file/synthetic: pace at fps (false: simulated clock)
    seed = 0                            # synthetic: random seed
    noise_sigma = 0.0                   # synthetic: sensor noise, grey levels

    [segment]
    duration_s = 60.0
    codec = "libx264"                   # or h264_v4l2m2m (Raspberry Pi hardware encoder), mpeg4
    bitrate_bps = 3000000
    preset = "ultrafast"
    stamps = "fitted"                   # frames.csv: fitted (default) or raw host stamps
    fit_quantile = 0.05                 # quantile of the lower-envelope fit

    [upload]
    url = "https://collect.example.org:8000"   # empty: record only
    token_file = "/etc/skyfix/token"    # or token = "..."
    chunk_bytes = 1048576
    timeout_s = 30.0
    backoff_initial_s = 1.0
    backoff_max_s = 300.0
    verify_tls = true                   # or a CA bundle path: ca_file = "..."

    [disk]
    budget_bytes = 20_000_000_000       # most the spool may hold
    min_free_bytes = 500_000_000        # always leave this much free on the file system
    full_policy = "stop"                # stop | overwrite_oldest

    [heartbeat]
    interval_s = 60.0

    [location]                          # optional: registered on the server at start
    lat_deg = 52.0
    lon_deg = 4.0
    alt_m = 10.0
    camera_toml = "camera.toml"         # calibration to register (optional)
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

from skyfix.fsutil import blocking_file, load_toml
from skyfix.errors import ConfigError
from skyfix.survey import SITE_NAME_RE

__all__ = ["NodeConfig", "CameraConfig", "SegmentConfig", "UploadConfig", "DiskConfig",
           "HeartbeatConfig", "LocationConfig", "load_node_config", "node_config_from_dict"]

SOURCES = ("picamera2", "opencv", "file", "synthetic")
POLICIES = ("stop", "overwrite_oldest")


@dataclass(frozen=True)
class CameraConfig:
    source: str = "picamera2"
    device: str = "0"
    path: Path | None = None
    width_px: int = 960
    height_px: int = 960
    fps: float = 30.0
    realtime: bool = True
    seed: int = 0
    noise_sigma: float = 0.0


@dataclass(frozen=True)
class SegmentConfig:
    duration_s: float = 60.0
    codec: str = "libx264"
    bitrate_bps: int = 3_000_000
    preset: str = "ultrafast"
    stamps: str = "fitted"
    fit_quantile: float = 0.05


@dataclass(frozen=True)
class UploadConfig:
    url: str = ""
    token: str = ""
    chunk_bytes: int = 1 << 20
    timeout_s: float = 30.0
    backoff_initial_s: float = 1.0
    backoff_max_s: float = 300.0
    verify_tls: bool = True
    ca_file: Path | None = None

    @property
    def enabled(self) -> bool:
        return bool(self.url)


@dataclass(frozen=True)
class DiskConfig:
    budget_bytes: int = 20_000_000_000
    min_free_bytes: int = 500_000_000
    full_policy: str = "stop"


@dataclass(frozen=True)
class HeartbeatConfig:
    interval_s: float = 60.0


@dataclass(frozen=True)
class LocationConfig:
    lat_deg: float
    lon_deg: float
    alt_m: float
    camera_toml: Path | None = None


@dataclass(frozen=True)
class NodeConfig:
    """A validated node.toml (see module docstring)."""

    site: str
    data_dir: Path
    camera: CameraConfig = field(default_factory=CameraConfig)
    segment: SegmentConfig = field(default_factory=SegmentConfig)
    upload: UploadConfig = field(default_factory=UploadConfig)
    disk: DiskConfig = field(default_factory=DiskConfig)
    heartbeat: HeartbeatConfig = field(default_factory=HeartbeatConfig)
    location: LocationConfig | None = None
    path: Path | None = None

    @property
    def spool_dir(self) -> Path:
        return self.data_dir / "spool"

    @property
    def partial_dir(self) -> Path:
        return self.data_dir / "partial"


class _Table:
    """Typed access to one TOML table; every error names the file and the dotted key."""

    def __init__(self, d, file, where: str, known: set[str]):
        if not isinstance(d, dict):
            raise ConfigError(file, where, "a table", d)
        self.d, self.file, self.where = d, file, where
        unknown = sorted(set(d) - known)
        if unknown:
            raise ConfigError(file, self.key(unknown[0]), f"one of the keys {sorted(known)}",
                              unknown[0])

    def key(self, k: str) -> str:
        return f"{self.where}.{k}" if self.where else k

    def number(self, k, default, *, lo=-math.inf, hi=math.inf, integer=False, strict_lo=False):
        if k not in self.d:
            return default
        v = self.d[k]
        kind = "an integer" if integer else "a finite number"
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ConfigError(self.file, self.key(k), kind, v)
        if integer and (not float(v).is_integer()):
            raise ConfigError(self.file, self.key(k), kind, v)
        if (v <= lo if strict_lo else v < lo) or v > hi:
            rng = f"({lo}, {hi}]" if strict_lo else f"[{lo}, {hi}]"
            raise ConfigError(self.file, self.key(k), f"{kind} in {rng}", v)
        return int(v) if integer else float(v)

    def string(self, k, default, *, choices=None):
        if k not in self.d:
            return default
        v = self.d[k]
        if isinstance(v, int) and not isinstance(v, bool) and choices is None:
            v = str(v)  # e.g. device = 0
        if not isinstance(v, str):
            raise ConfigError(self.file, self.key(k), "a string", v)
        if choices is not None and v not in choices:
            raise ConfigError(self.file, self.key(k), f"one of {list(choices)}", v)
        return v

    def boolean(self, k, default):
        if k not in self.d:
            return default
        v = self.d[k]
        if not isinstance(v, bool):
            raise ConfigError(self.file, self.key(k), "true or false", v)
        return v

    def path(self, k, base: Path):
        v = self.string(k, None)
        if v is None or v == "":
            return None
        p = Path(v).expanduser()
        return p if p.is_absolute() else (base / p)


def node_config_from_dict(doc: dict, file: str | Path | None = None) -> NodeConfig:
    """Validate a parsed node.toml; relative paths are taken from the file's folder."""
    base = Path(file).resolve().parent if file is not None else Path.cwd()
    top = _Table(doc, file, "", {"site", "data_dir", "camera", "segment", "upload", "disk",
                                "heartbeat", "location"})
    site = doc.get("site")
    if not isinstance(site, str) or not SITE_NAME_RE.match(site):
        raise ConfigError(file, "site", "a site name of 1-64 letters, digits, _ or -", site)
    data_dir = top.path("data_dir", base)
    if data_dir is None:
        raise ConfigError(file, "data_dir", "a folder for the spool (missing key)")
    blocker = blocking_file(data_dir)
    if blocker is not None:
        raise ConfigError(file, "data_dir", f"a folder for the spool ({blocker} is a file)",
                          str(data_dir))

    c = _Table(doc.get("camera", {}), file, "camera",
               {"source", "device", "path", "width_px", "height_px", "fps", "realtime", "seed",
                "noise_sigma"})
    camera = CameraConfig(
        source=c.string("source", "picamera2", choices=SOURCES),
        device=c.string("device", "0"),
        path=c.path("path", base),
        width_px=c.number("width_px", 960, lo=16, hi=8192, integer=True),
        height_px=c.number("height_px", 960, lo=16, hi=8192, integer=True),
        fps=c.number("fps", 30.0, lo=0, hi=1000, strict_lo=True),
        realtime=c.boolean("realtime", True),
        seed=c.number("seed", 0, lo=0, integer=True),
        noise_sigma=c.number("noise_sigma", 0.0, lo=0, hi=100))
    if camera.source == "file" and camera.path is None:
        raise ConfigError(file, "camera.path", "a video file for source = \"file\" (missing key)")
    if camera.source == "file" and not camera.path.is_file():
        raise ConfigError(file, "camera.path", "an existing video file", str(camera.path))
    if camera.width_px % 2 or camera.height_px % 2:
        raise ConfigError(file, "camera.width_px", "even width_px and height_px (H.264 4:2:0)",
                          (camera.width_px, camera.height_px))

    s = _Table(doc.get("segment", {}), file, "segment",
               {"duration_s", "codec", "bitrate_bps", "preset", "stamps", "fit_quantile"})
    segment = SegmentConfig(
        duration_s=s.number("duration_s", 60.0, lo=0, hi=3600, strict_lo=True),
        codec=s.string("codec", "libx264", choices=("libx264", "h264_v4l2m2m", "h264_omx",
                                                     "mpeg4")),
        bitrate_bps=s.number("bitrate_bps", 3_000_000, lo=10_000, hi=100_000_000, integer=True),
        preset=s.string("preset", "ultrafast"),
        stamps=s.string("stamps", "fitted", choices=("fitted", "raw")),
        fit_quantile=s.number("fit_quantile", 0.05, lo=0, hi=0.5, strict_lo=True))

    u = _Table(doc.get("upload", {}), file, "upload",
               {"url", "token", "token_file", "chunk_bytes", "timeout_s", "backoff_initial_s",
                "backoff_max_s", "verify_tls", "ca_file"})
    url = u.string("url", "").rstrip("/")
    if url and not url.startswith(("http://", "https://")):
        raise ConfigError(file, "upload.url", "an http:// or https:// URL", url)
    token = u.string("token", "")
    token_file = u.path("token_file", base)
    if token and token_file:
        raise ConfigError(file, "upload.token_file", "either token or token_file, not both")
    if token_file is not None:
        try:
            token = token_file.read_text(encoding="utf-8").strip()
        except OSError as exc:
            raise ConfigError(file, "upload.token_file", "a readable file holding the token",
                              f"{token_file}: {exc.strerror}") from None
    if url and not token:
        raise ConfigError(file, "upload.token", "the node's token (skyfix server tokens add "
                          f"{site}) when upload.url is set")
    upload = UploadConfig(
        url=url, token=token,
        chunk_bytes=u.number("chunk_bytes", 1 << 20, lo=1024, hi=16 << 20, integer=True),
        timeout_s=u.number("timeout_s", 30.0, lo=0, hi=3600, strict_lo=True),
        backoff_initial_s=u.number("backoff_initial_s", 1.0, lo=0, hi=3600, strict_lo=True),
        backoff_max_s=u.number("backoff_max_s", 300.0, lo=0, hi=86400, strict_lo=True),
        verify_tls=u.boolean("verify_tls", True),
        ca_file=u.path("ca_file", base))
    if upload.backoff_max_s < upload.backoff_initial_s:
        raise ConfigError(file, "upload.backoff_max_s", "a number >= upload.backoff_initial_s",
                          upload.backoff_max_s)

    d = _Table(doc.get("disk", {}), file, "disk", {"budget_bytes", "min_free_bytes",
                                                   "full_policy"})
    disk = DiskConfig(
        budget_bytes=d.number("budget_bytes", 20_000_000_000, lo=1, integer=True),
        min_free_bytes=d.number("min_free_bytes", 500_000_000, lo=0, integer=True),
        full_policy=d.string("full_policy", "stop", choices=POLICIES))

    h = _Table(doc.get("heartbeat", {}), file, "heartbeat", {"interval_s"})
    heartbeat = HeartbeatConfig(interval_s=h.number("interval_s", 60.0, lo=0, hi=86400,
                                                    strict_lo=True))
    location = None
    if "location" in doc:
        loc = _Table(doc["location"], file, "location", {"lat_deg", "lon_deg", "alt_m",
                                                         "camera_toml"})
        for k in ("lat_deg", "lon_deg", "alt_m"):
            if k not in doc["location"]:
                raise ConfigError(file, f"location.{k}", "a number (missing key)")
        cam = loc.path("camera_toml", base)
        if cam is not None and not cam.is_file():
            raise ConfigError(file, "location.camera_toml", "an existing camera.toml", str(cam))
        location = LocationConfig(loc.number("lat_deg", 0, lo=-90, hi=90),
                                  loc.number("lon_deg", 0, lo=-180, hi=360),
                                  loc.number("alt_m", 0, lo=-1000, hi=20000), cam)
    return NodeConfig(site=site, data_dir=data_dir, camera=camera, segment=segment,
                      upload=upload, disk=disk, heartbeat=heartbeat, location=location,
                      path=Path(file) if file is not None else None)


def load_node_config(path: str | Path) -> NodeConfig:
    """Load and validate a node.toml; raises ConfigError naming the file and key."""
    path = Path(path)
    doc = load_toml(path)
    return node_config_from_dict(doc, path)
