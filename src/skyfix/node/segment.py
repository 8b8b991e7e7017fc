"""Segments on the node: atomic writer and the spool they wait in until uploaded.

Layout under ``data_dir``::

    spool/incoming/NAME.mp4          being recorded (never uploaded from here)
    spool/NAME.mp4                   complete video
    spool/NAME.frames.csv            survey format v1 frames file (fitted or raw stamps)
    spool/NAME.json                  written LAST: the completion marker (timing fit, clock
                                     state, per-frame raw stamps, SHA-256 of the two files)
    spool/NAME.uploaded              the server confirmed the checksums
    partial/NAME/                    interrupted (power cut, kill) or rejected segments with a
                                     REASON.json; kept for inspection, never uploaded

Every file is written under a temporary name, fsync'ed, renamed, and the folder fsync'ed, so
after a power cut a segment is either whole (its JSON exists and the sizes match) or is moved
to ``partial/`` by :meth:`Spool.recover` at the next start.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
import time
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from skyfix.fsutil import atomic_write_bytes, fsync_dir
from skyfix.node.timing import fit_frame_times

log = logging.getLogger(__name__)

__all__ = ["SegmentWriter", "Spool", "LocalSegment", "segment_name", "sha256_file",
           "fsync_dir", "atomic_write_bytes", "SEGMENT_FORMAT"]

SEGMENT_FORMAT = "skyfix-node-segment/1"


def segment_name(t_unix_s: float) -> str:
    """Name of a segment starting at ``t_unix_s``: ``YYYYmmddTHHMMSS_mmmZ`` (UTC)."""
    dt = datetime.fromtimestamp(t_unix_s, tz=timezone.utc)
    return dt.strftime("%Y%m%dT%H%M%S") + f"_{dt.microsecond // 1000:03d}Z"


def sha256_file(path: Path, bufsize: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while chunk := fh.read(bufsize):
            h.update(chunk)
    return h.hexdigest()


def _fsync_file(path: Path) -> None:
    with open(path, "rb+") as fh:
        os.fsync(fh.fileno())


@dataclass(frozen=True)
class LocalSegment:
    """A complete segment in the spool."""

    name: str
    spool: Path

    @property
    def json_path(self) -> Path:
        return self.spool / f"{self.name}.json"

    def meta(self) -> dict:
        return json.loads(self.json_path.read_text(encoding="utf-8"))

    def files(self) -> list[Path]:
        m = self.meta()
        return [self.spool / f["name"] for f in m["files"]] + [self.json_path]

    @property
    def uploaded(self) -> bool:
        return (self.spool / f"{self.name}.uploaded").exists()

    def size_bytes(self) -> int:
        return sum(p.stat().st_size for p in self.files() if p.exists())


class SegmentWriter:
    """Record one segment: ``add()`` frames, then ``close()`` (or ``abort()``).

    Parameters
    ----------
    spool : the spool folder
    site : site name (recorded in the JSON)
    t_first_unix_s : host stamp of the first frame (names the segment)
    width_px, height_px, fps, codec, bitrate_bps, preset : video (skyfix.video.VideoWriter)
    stamps : "fitted" or "raw": which stamps go into frames.csv (both are in the JSON)
    fit_quantile : quantile of the timing fit
    clock_state : clock synchronization state at the start (skyfix.node.clock)
    """

    def __init__(self, spool: Path, site: str, t_first_unix_s: float, width_px: int,
                 height_px: int, fps: float, *, codec="libx264", bitrate_bps=3_000_000,
                 preset="ultrafast", stamps="fitted", fit_quantile=0.05,
                 clock_state: dict | None = None):
        from skyfix.video import VideoWriter

        self.spool = Path(spool)
        self.incoming = self.spool / "incoming"
        self.incoming.mkdir(parents=True, exist_ok=True)
        name = segment_name(t_first_unix_s)
        k = 1
        while (self.spool / f"{name}.json").exists() or (self.incoming / f"{name}.mp4").exists():
            name = f"{segment_name(t_first_unix_s)}-{k}"
            k += 1
        self.name = name
        self.site = site
        self.w, self.h, self.fps = width_px, height_px, float(fps)
        self.stamps, self.fit_quantile = stamps, fit_quantile
        self.clock_start = clock_state or {"source": "unknown"}
        self.codec = codec
        self._video_tmp = self.incoming / f"{name}.mp4"
        self._writer = VideoWriter(self._video_tmp, width_px, height_px, fps, codec=codec,
                                   bitrate_bps=bitrate_bps, preset=preset)
        self._t: list[float] = []
        self._sensor: list[float | None] = []
        self.opened_unix_s = time.time()

    @property
    def n_frames(self) -> int:
        return len(self._t)

    @property
    def t_first(self) -> float | None:
        return self._t[0] if self._t else None

    def add(self, image: np.ndarray, t_host_unix_s: float, sensor_t_s: float | None = None):
        self._writer.write(image)
        self._t.append(float(t_host_unix_s))
        self._sensor.append(sensor_t_s)

    def abort(self) -> None:
        try:
            self._writer.close()
        except Exception:  # noqa: BLE001 - best effort
            pass
        for p in self.incoming.glob(f"{self.name}.*"):
            p.unlink(missing_ok=True)

    def close(self, clock_state: dict | None = None) -> LocalSegment | None:
        """Finish the segment atomically; returns it, or None if it has no frames."""
        from skyfix.survey import write_frames_csv

        self._writer.close()
        if not self._t:
            self.abort()
            return None
        _fsync_file(self._video_tmp)
        t_raw = np.asarray(self._t)
        sensor = None
        if all(s is not None for s in self._sensor):
            sensor = np.asarray(self._sensor, float)
        fit = fit_frame_times(t_raw, self.fps, sensor, self.fit_quantile)
        t_out = fit.t_fitted_unix_s
        stamps = "fitted"
        if self.stamps == "raw":
            if len(t_raw) < 2 or np.all(np.diff(t_raw) > 0):
                t_out, stamps = t_raw, "raw"
            else:
                log.warning("%s: raw stamps not strictly increasing; frames.csv gets the "
                            "fitted stamps", self.name)
        frames_tmp = self.incoming / f"{self.name}.frames.csv"
        write_frames_csv(frames_tmp, t_out)
        _fsync_file(frames_tmp)
        video = self.spool / f"{self.name}.mp4"
        frames = self.spool / f"{self.name}.frames.csv"
        meta = {
            "format": SEGMENT_FORMAT, "site": self.site, "name": self.name,
            "t_start_unix_s": float(t_out[0]), "t_end_unix_s": float(t_out[-1]),
            "n_frames": int(len(t_raw)), "fps_nominal": self.fps,
            "width_px": self.w, "height_px": self.h, "codec": self.codec,
            "frames_csv_stamps": stamps, "timing": fit.summary(),
            "clock": {"at_start": self.clock_start, "at_end": clock_state or self.clock_start},
            "written_unix_s": time.time(),
            "files": [
                {"name": video.name, "size": self._video_tmp.stat().st_size,
                 "sha256": sha256_file(self._video_tmp)},
                {"name": frames.name, "size": frames_tmp.stat().st_size,
                 "sha256": sha256_file(frames_tmp)}],
            "frames": {"t_raw_unix_s": [round(x, 6) for x in t_raw.tolist()],
                       "t_fitted_unix_s": [round(x, 6) for x in fit.t_fitted_unix_s.tolist()],
                       "frame_number": fit.frame_number.tolist(),
                       "sensor_t_s": None if sensor is None else sensor.tolist()},
        }
        os.replace(self._video_tmp, video)
        os.replace(frames_tmp, frames)
        fsync_dir(self.spool)
        atomic_write_bytes(self.spool / f"{self.name}.json",
                           json.dumps(meta, separators=(",", ":")).encode())
        return LocalSegment(self.name, self.spool)


class Spool:
    """The node's queue of complete segments (oldest first) and its partial folder."""

    def __init__(self, data_dir: Path):
        self.data_dir = Path(data_dir)
        self.dir = self.data_dir / "spool"
        self.partial_dir = self.data_dir / "partial"
        self.dir.mkdir(parents=True, exist_ok=True)
        (self.dir / "incoming").mkdir(exist_ok=True)

    def segments(self) -> list[LocalSegment]:
        """Complete segments, oldest first (names sort by start time)."""
        names = sorted(p.name[:-5] for p in self.dir.glob("*.json") if not p.name.startswith("."))
        return [LocalSegment(n, self.dir) for n in names]

    def pending(self) -> list[LocalSegment]:
        return [s for s in self.segments() if not s.uploaded]

    def mark_uploaded(self, seg: LocalSegment) -> None:
        atomic_write_bytes(self.dir / f"{seg.name}.uploaded", b"")

    def delete(self, seg: LocalSegment) -> int:
        """Delete a segment (JSON first, so a crash never leaves a complete-looking one)."""
        freed = 0
        paths = seg.files()
        js = seg.json_path
        freed += js.stat().st_size
        js.unlink()
        fsync_dir(self.dir)
        for p in paths + [self.dir / f"{seg.name}.uploaded"]:
            if p.exists() and p != js:
                freed += p.stat().st_size
                p.unlink()
        return freed

    def move_to_partial(self, name: str, paths: list[Path], reason: str) -> Path:
        dest = self.partial_dir / name
        k = 1
        while dest.exists():
            dest = self.partial_dir / f"{name}-{k}"
            k += 1
        dest.mkdir(parents=True)
        for p in paths:
            if p.exists():
                shutil.move(str(p), dest / p.name)
        atomic_write_bytes(dest / "REASON.json", json.dumps(
            {"segment": name, "reason": reason, "moved_unix_s": time.time()}).encode())
        log.error("segment %s moved to %s: %s", name, dest, reason)
        return dest

    def usage_bytes(self) -> int:
        total = 0
        for root in (self.dir, self.partial_dir):
            if root.exists():
                for p in root.rglob("*"):
                    try:
                        if p.is_file():
                            total += p.stat().st_size
                    except FileNotFoundError:  # renamed or deleted meanwhile
                        pass
        return total

    def recover(self) -> list[str]:
        """At start-up: move interrupted or inconsistent segments to partial/; returns names."""
        moved = []
        incoming = self.dir / "incoming"
        by_name: dict[str, list[Path]] = {}
        for p in incoming.iterdir():
            stem = p.name.split(".")[0]
            by_name.setdefault(stem, []).append(p)
        for name, paths in sorted(by_name.items()):
            self.move_to_partial(name, paths, "interrupted while recording (power cut or "
                                 "kill): the video was never closed")
            moved.append(name)
        for p in list(self.dir.glob(".*.tmp")):
            p.unlink()
        complete = {s.name for s in self.segments()}
        loose: dict[str, list[Path]] = {}
        for p in self.dir.iterdir():
            if p.is_file() and p.suffix in (".mp4", ".csv") and not p.name.startswith("."):
                stem = p.name.split(".")[0]
                if stem not in complete:
                    loose.setdefault(stem, []).append(p)
        for p in self.dir.glob("*.uploaded"):  # marker of a segment deleted before a crash
            if p.name[: -len(".uploaded")] not in complete:
                p.unlink()
        for name, paths in sorted(loose.items()):
            self.move_to_partial(name, paths, "files without the segment JSON (interrupted "
                                 "while finishing)")
            moved.append(name)
        for seg in self.segments():
            try:
                meta = seg.meta()
                bad = [f["name"] for f in meta["files"]
                       if not (self.dir / f["name"]).is_file()
                       or (self.dir / f["name"]).stat().st_size != f["size"]]
            except (ValueError, KeyError, TypeError) as exc:
                bad = [f"unreadable JSON ({exc})"]
            if bad:
                paths = [p for p in self.dir.iterdir() if p.name.split(".")[0] == seg.name]
                self.move_to_partial(seg.name, paths, f"inconsistent files: {bad}")
                moved.append(seg.name)
        return moved
