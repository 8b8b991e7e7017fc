"""Survey format v1: loading and validation.

::

    survey.toml                 # name; [origin] lat_deg, lon_deg, alt_m (WGS84 ellipsoidal);
                                # [[sites]] name, lat_deg, lon_deg, alt_m, camera, videos
                                # optional [runway] lat_deg, lon_deg, alt_m, heading_deg, name
    A/camera.toml               # one per site (see skyfix.camera)
    A/seg-0001.mp4              # any video OpenCV/FFmpeg decodes
    A/seg-0001.frames.csv       # header frame_index,t_unix_s; one row per frame, UTC POSIX
                                # seconds as the site's own clock stamped it

Paths in survey.toml are relative to the survey.toml's folder. ``videos`` is a list of glob
patterns; each video's frames file is the video path with its suffix replaced by
``.frames.csv``. Every error names the file, the key or line, and what was expected.
"""

from __future__ import annotations

import glob
import logging
import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from skyfix.camera import Camera, camera_from_dict
from skyfix.errors import ConfigError, DataError
from skyfix.frames import Geodetic, Runway, geodetic_to_enu
from skyfix.fsutil import load_toml

__all__ = ["Survey", "Site", "VideoSegment", "load_survey", "read_frames_csv",
           "write_frames_csv", "frames_csv_for", "video_frame_count", "SITE_NAME_RE"]

log = logging.getLogger(__name__)
_SITE_KEYS = {"name", "lat_deg", "lon_deg", "alt_m", "camera", "videos"}
SITE_NAME_RE = re.compile(r"^[A-Za-z0-9_-]{1,64}$")
MAX_T_UNIX_S = 4.1e9  # 2099-12-08: a larger frames.csv time is not POSIX seconds
VIDEO_SUFFIXES = (".mp4", ".mkv", ".avi", ".mov", ".h264", ".webm", ".ts")


@dataclass(frozen=True)
class VideoSegment:
    """One video file and its per-frame timestamps file."""

    video: Path
    frames_csv: Path

    def timestamps(self) -> np.ndarray:
        """The frames.csv times, (n_frames,) UTC POSIX seconds, validated."""
        return read_frames_csv(self.frames_csv)


@dataclass(frozen=True)
class Site:
    """A camera site: WGS84 position, ENU position at the survey origin, camera, videos.

    ``camera`` is None when camera.toml has no ``center_px``: the detect stage finds the lens
    circle from the video and builds it from ``camera_dict``.
    """

    name: str
    lat_deg: float
    lon_deg: float
    alt_m: float
    position_enu: np.ndarray
    camera_path: Path
    camera_dict: dict
    camera: Camera | None
    videos: tuple[VideoSegment, ...]

    def camera_with_center(self, center_px: tuple[float, float]) -> Camera:
        """This site's camera with the lens centre found from the video."""
        return camera_from_dict(self.camera_dict, self.camera_path, center_px)


@dataclass(frozen=True)
class Survey:
    """A loaded survey (see module docstring)."""

    name: str
    path: Path
    origin: Geodetic
    sites: tuple[Site, ...]
    runway: Runway | None = None
    extra: dict = field(default_factory=dict)

    @property
    def root(self) -> Path:
        return self.path.parent

    def site(self, name: str) -> Site:
        for s in self.sites:
            if s.name == name:
                return s
        raise ConfigError(self.path, "sites", f"a site named {name!r} "
                          f"(have {[s.name for s in self.sites]})")

    @property
    def sites_enu(self) -> np.ndarray:
        """(N, 3) ENU positions of the sites, metres."""
        return np.stack([s.position_enu for s in self.sites])


def _num(d: dict, key: str, file, where: str, *, lo=-math.inf, hi=math.inf) -> float:
    full = f"{where}.{key}" if where else key
    if key not in d:
        raise ConfigError(file, full, "a number (missing key)")
    v = d[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ConfigError(file, full, "a finite number", v)
    if not lo <= v <= hi:
        raise ConfigError(file, full, f"a number in [{lo}, {hi}]", v)
    return float(v)


def frames_csv_for(video: Path) -> Path:
    """The frames file of a video: same path, suffix replaced by ``.frames.csv``."""
    return video.with_suffix(".frames.csv")


def read_frames_csv(path: str | Path) -> np.ndarray:
    """Read a frames.csv (header ``frame_index,t_unix_s``); returns t_unix_s (n_frames,).

    Checks the header, that frame_index runs 0, 1, 2, ... without gaps or duplicates, and
    that times are finite and strictly increasing. Raises DataError naming file and line.
    """
    path = Path(path)
    try:
        with path.open("r", encoding="utf-8") as fh:
            header = fh.readline().strip().replace(" ", "")
            if header != "frame_index,t_unix_s":
                raise DataError(path, f"header must be 'frame_index,t_unix_s', got {header!r}",
                                line=1)
            rows = fh.read().splitlines()
    except UnicodeDecodeError as exc:
        raise DataError(path, f"not UTF-8 text (byte {exc.start}): expected a CSV with header "
                              "'frame_index,t_unix_s'") from None
    except IsADirectoryError:
        raise DataError(path, "is a folder: expected a frames.csv file") from None
    idx = np.empty(len(rows), np.int64)
    t = np.empty(len(rows), float)
    n = 0
    for lineno, row in enumerate(rows, start=2):
        if not row.strip():
            continue
        parts = row.split(",")
        if len(parts) != 2:
            raise DataError(path, f"expected 2 fields 'frame_index,t_unix_s', got {len(parts)}: "
                                  f"{row!r}", line=lineno)
        try:
            idx[n] = int(parts[0])
            t[n] = float(parts[1])
        except ValueError:
            raise DataError(path, f"expected an integer and a number, got {row!r}",
                            line=lineno) from None
        if not math.isfinite(t[n]):
            raise DataError(path, f"t_unix_s must be finite, got {parts[1]!r}", line=lineno)
        if t[n] > MAX_T_UNIX_S:
            raise DataError(path, f"t_unix_s {parts[1].strip()} is after the year 2099: expected "
                                  "UTC POSIX seconds (milliseconds or microseconds?)", line=lineno)
        if idx[n] != n:
            what = "duplicate" if n and idx[n] == idx[n - 1] else "out of order or missing"
            raise DataError(path, f"frame_index {idx[n]} is {what}: expected {n}", line=lineno)
        if n and t[n] <= t[n - 1]:
            what = "duplicate" if t[n] == t[n - 1] else "non-monotonic"
            raise DataError(path, f"{what} timestamp {float(t[n])!r} (previous "
                                  f"{float(t[n - 1])!r}): expected t_unix_s strictly increasing",
                            line=lineno)
        n += 1
    if n == 0:
        raise DataError(path, "no frames (expected one row per video frame)")
    return t[:n]


def write_frames_csv(path: str | Path, t_unix_s) -> Path:
    """Write a frames.csv; atomic (temporary name, then rename)."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    t = np.asarray(t_unix_s, float)
    with tmp.open("w", encoding="utf-8") as fh:
        fh.write("frame_index,t_unix_s\n")
        fh.writelines(f"{i},{ti:.6f}\n" for i, ti in enumerate(t))
    tmp.replace(path)
    return path


def video_frame_count(path: str | Path) -> int:
    """Number of frames in a video, by decoding packets' headers (PyAV; exact)."""
    import av

    path = Path(path)
    try:
        with av.open(str(path)) as container:
            stream = container.streams.video[0]
            return sum(1 for p in container.demux(stream) if p.size)
    except (av.error.FFmpegError, IndexError) as exc:
        raise DataError(path, f"not a readable video: {exc}") from None


def load_survey(path: str | Path, *, check_videos: bool = False, sites=None) -> Survey:
    """Load and validate a survey.toml and every site's camera.toml and frames.csv.

    Parameters
    ----------
    path : survey.toml
    check_videos : also count each video's frames and compare with its frames.csv (slower)
    sites : names of the sites to load (default all); the other sites' cameras and videos
        are not read, so a survey with one broken or empty site can still run without it.
        A name not in the survey raises ConfigError listing the survey's sites.
    """
    path = Path(path).resolve()
    doc = load_toml(path)
    root = path.parent
    name = doc.get("name", path.parent.name)
    if not isinstance(name, str):
        raise ConfigError(path, "name", "a string", name)
    o = doc.get("origin")
    if not isinstance(o, dict):
        raise ConfigError(path, "origin", "a table [origin] with lat_deg, lon_deg, alt_m")
    origin = Geodetic(_num(o, "lat_deg", path, "origin", lo=-90, hi=90),
                      _num(o, "lon_deg", path, "origin", lo=-180, hi=360),
                      _num(o, "alt_m", path, "origin"))
    raw_sites = doc.get("sites")
    if not isinstance(raw_sites, list) or not raw_sites:
        raise ConfigError(path, "sites", "at least one [[sites]] table")
    only = None if sites is None else list(dict.fromkeys(sites))
    sites = []
    seen = set()
    for i, s in enumerate(raw_sites):
        where = f"sites[{i}]"
        if not isinstance(s, dict):
            raise ConfigError(path, where, "a [[sites]] table with name, lat_deg, lon_deg, "
                                           "alt_m, camera, videos", s)
        unknown = sorted(set(s) - _SITE_KEYS)
        if unknown:
            log.warning("%s: key '%s.%s' is not a survey site key (known: %s): ignored",
                        path, where, unknown[0], ", ".join(sorted(_SITE_KEYS)))
        sname = s.get("name")
        if not isinstance(sname, str) or not SITE_NAME_RE.match(sname):
            raise ConfigError(path, f"{where}.name", "a site name of letters, digits, _ or -", sname)
        if sname in seen:
            raise ConfigError(path, f"{where}.name", "a unique site name", sname)
        seen.add(sname)
        if only is not None and sname not in only:
            continue
        lat = _num(s, "lat_deg", path, where, lo=-90, hi=90)
        lon = _num(s, "lon_deg", path, where, lo=-180, hi=360)
        alt = _num(s, "alt_m", path, where)
        cam_rel = s.get("camera")
        if not isinstance(cam_rel, str):
            raise ConfigError(path, f"{where}.camera", "a path to the site's camera.toml", cam_rel)
        cam_path = (root / cam_rel).resolve()
        if not cam_path.is_file():
            raise ConfigError(path, f"{where}.camera", "an existing camera.toml file", str(cam_path))
        cam_dict = load_toml(cam_path)
        camera = camera_from_dict(cam_dict, cam_path) if "center_px" in cam_dict else None
        if camera is None:  # still validate everything but the centre
            camera_from_dict(cam_dict, cam_path, center_px=(0.0, 0.0))
        patterns = s.get("videos")
        if isinstance(patterns, str):
            patterns = [patterns]
        if not isinstance(patterns, list) or not patterns or not all(isinstance(p, str) for p in patterns):
            raise ConfigError(path, f"{where}.videos", "a list of glob patterns", patterns)
        videos = []
        for pat in patterns:
            matches = sorted(Path(m) for m in glob.glob(str(root / pat))
                             if Path(m).suffix.lower() in VIDEO_SUFFIXES)
            if not matches:
                raise ConfigError(path, f"{where}.videos", "a glob matching at least one video "
                                  "(to run without this site: --sites)", pat)
            for v in matches:
                fc = frames_csv_for(v)
                if not fc.is_file():
                    raise DataError(v, f"has no frames file (expected {fc.name} beside it)")
                seg = VideoSegment(v.resolve(), fc.resolve())
                t = seg.timestamps()
                if check_videos:
                    n = video_frame_count(v)
                    if n != len(t):
                        raise DataError(fc, f"has {len(t)} rows but {v.name} has {n} frames")
                videos.append(seg)
        sites.append(Site(sname, lat, lon, alt, geodetic_to_enu(lat, lon, alt, origin),
                          cam_path, cam_dict, camera, tuple(videos)))
    if only is not None:
        unknown = [n for n in only if n not in seen]
        if unknown:
            raise ConfigError(path, "sites", f"a site named {unknown[0]!r} "
                              f"(have {[str(s.get('name')) for s in raw_sites]})")
    runway = None
    if "runway" in doc:
        r = doc["runway"]
        if not isinstance(r, dict):
            raise ConfigError(path, "runway", "a table [runway]")
        p = geodetic_to_enu(_num(r, "lat_deg", path, "runway", lo=-90, hi=90),
                            _num(r, "lon_deg", path, "runway", lo=-180, hi=360),
                            _num(r, "alt_m", path, "runway"), origin)
        runway = Runway(tuple(map(float, p)), _num(r, "heading_deg", path, "runway"),
                        str(r.get("name", "")))
    known = {"name", "origin", "sites", "runway"}
    return Survey(name, path, origin, tuple(sites), runway,
                  {k: v for k, v in doc.items() if k not in known})
