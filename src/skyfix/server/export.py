"""Build a survey (survey format v1) from the server's catalogue.

``export_survey(data_dir, t_from, t_to, out_dir)`` writes::

    OUT/survey.toml            name, [origin] (mean of the sites, or given), [[sites]]
    OUT/SITE/camera.toml       the site's registered calibration
    OUT/SITE/NAME.mp4          every complete segment overlapping [t_from, t_to] (whole
    OUT/SITE/NAME.frames.csv   segments: not cut at the interval's ends)
    OUT/SITE/NAME.json         the node's segment JSON (clock state, timing fit)

The folder is built under a temporary name and renamed when :func:`skyfix.survey.load_survey`
has loaded it, so a half-written export never looks like a survey.
"""

from __future__ import annotations

import os
import shutil
from datetime import datetime, timezone
from pathlib import Path

from skyfix.errors import ConfigError, DataError
from skyfix.fsutil import blocking_file
from skyfix.server.catalogue import open_catalogue

__all__ = ["export_survey", "parse_time"]


def parse_time(text: str, what: str = "time") -> float:
    """UTC POSIX seconds from ISO 8601 (``2026-12-12T07:00:00Z``; naive means UTC) or a number."""
    try:
        return float(text)
    except ValueError:
        pass
    try:
        dt = datetime.fromisoformat(text.replace("Z", "+00:00"))
    except ValueError:
        raise ConfigError(None, what, "an ISO 8601 time (2026-12-12T07:00:00Z) or POSIX "
                          "seconds", text) from None
    if dt.tzinfo is None:
        dt = dt.replace(tzinfo=timezone.utc)
    return dt.timestamp()


def _link_or_copy(src: Path, dst: Path) -> None:
    try:
        os.link(src, dst)
    except OSError:
        shutil.copy2(src, dst)


def export_survey(data_dir: str | Path, t_from_unix_s: float, t_to_unix_s: float,
                  out_dir: str | Path, *, sites: list[str] | None = None,
                  db_url: str | None = None, origin: tuple[float, float, float] | None = None,
                  name: str | None = None, skip_uncalibrated: bool = False,
                  catalogue=None) -> Path:
    """Export a survey; returns the path of its survey.toml.

    Raises ConfigError/DataError when the interval is empty, a site has no registered
    calibration (unless ``skip_uncalibrated``), or the output folder is not empty.
    """
    from skyfix.survey import load_survey

    data_dir = Path(data_dir)
    out_dir = Path(out_dir)
    if t_to_unix_s <= t_from_unix_s:
        raise ConfigError(None, "--to", f"a time after --from ({t_from_unix_s})", t_to_unix_s)
    blocker = blocking_file(out_dir)
    if blocker is not None:
        raise ConfigError(None, "-o", f"a new or empty folder ({blocker} is a file)",
                          str(out_dir))
    if out_dir.exists() and any(out_dir.iterdir()):
        raise ConfigError(None, "-o", "a new or empty folder", str(out_dir))
    cat = catalogue or open_catalogue(data_dir, db_url)
    try:
        segs = cat.segments(None, t_from_unix_s, t_to_unix_s)
        by_site: dict[str, list[dict]] = {}
        for s in segs:
            if sites is None or s["site"] in sites:
                by_site.setdefault(s["site"], []).append(s)
        if not by_site:
            raise DataError(data_dir, f"no complete segments between {t_from_unix_s} and "
                            f"{t_to_unix_s}" + (f" for sites {sites}" if sites else ""))
        cals = {}
        missing = []
        for site in sorted(by_site):
            cal = cat.calibration(site, at_unix_s=t_to_unix_s)
            if cal is None or not cal.get("camera_toml"):
                missing.append(site)
            else:
                cals[site] = cal
        if missing and not skip_uncalibrated:
            raise DataError(data_dir, f"no calibration (position and camera.toml) registered "
                            f"for site(s) {missing}: register one with 'skyfix server sites "
                            "register' or the node's [location], or pass --skip-uncalibrated")
        if not cals:
            raise DataError(data_dir, "no calibrated site has segments in the interval")
    finally:
        if catalogue is None:
            cat.close()
    tmp = out_dir.with_name(f".{out_dir.name}.partial")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    if origin is None:
        n = len(cals)
        origin = (sum(c["lat_deg"] for c in cals.values()) / n,
                  sum(c["lon_deg"] for c in cals.values()) / n,
                  sum(c["alt_m"] for c in cals.values()) / n)
    lines = [f'name = "{name or out_dir.name}"',
             f"# exported by skyfix server export from {data_dir}",
             f"exported_from_unix_s = {t_from_unix_s!r}",
             f"exported_to_unix_s = {t_to_unix_s!r}", "",
             "[origin]", f"lat_deg = {origin[0]!r}", f"lon_deg = {origin[1]!r}",
             f"alt_m = {origin[2]!r}", ""]
    for site, cal in sorted(cals.items()):
        sd = tmp / site
        sd.mkdir()
        (sd / "camera.toml").write_text(cal["camera_toml"], encoding="utf-8")
        src = data_dir / "sites" / site / "segments"
        for s in by_site[site]:
            for f in (s["video_file"], s["frames_file"], s["meta_file"]):
                if f:
                    _link_or_copy(src / f, sd / f)
        exts = sorted({Path(s["video_file"]).suffix for s in by_site[site]})
        vids = ", ".join(f'"{site}/*{e}"' for e in exts)
        lines += ["[[sites]]", f'name = "{site}"', f"lat_deg = {cal['lat_deg']!r}",
                  f"lon_deg = {cal['lon_deg']!r}", f"alt_m = {cal['alt_m']!r}",
                  f'camera = "{site}/camera.toml"', f"videos = [{vids}]",
                  f"segments = {len(by_site[site])}", ""]
    (tmp / "survey.toml").write_text("\n".join(lines), encoding="utf-8")
    load_survey(tmp / "survey.toml")  # raises if what we wrote is not a survey
    if out_dir.exists():
        out_dir.rmdir()
    os.replace(tmp, out_dir)
    return out_dir / "survey.toml"
