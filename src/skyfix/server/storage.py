"""The server's data folder and the upload state machine (no web framework here).

::

    DATA/catalogue.sqlite                 the catalogue (skyfix.server.catalogue)
    DATA/incoming/SITE/NAME/manifest.json an upload in progress (survives restarts)
    DATA/incoming/SITE/NAME/FILE.part     bytes received so far (each chunk fsync'ed)
    DATA/sites/SITE/segments/FILE         finished, verified segment files
    DATA/exports/                         default place for surveys built by export

A segment is catalogued only after every file's SHA-256 matched its manifest, the frames.csv
validated and the video's frame count equalled its rows; files are fsync'ed and renamed into
place before the catalogue row is committed, so a crash never leaves a catalogued segment
without its files; the upload folder a crash leaves after that commit is removed when the
server starts, or when the segment is sent again. Errors raise :class:`UploadRefused` with
the HTTP status to answer.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import re
import shutil
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from skyfix.fsutil import atomic_write_bytes, fsync_dir

from skyfix.errors import DataError
from skyfix.survey import SITE_NAME_RE

log = logging.getLogger(__name__)

__all__ = ["Storage", "Limits", "UploadRefused", "SEGMENT_NAME_RE", "check_site",
           "check_segment_name"]

SEGMENT_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_-]{0,95}$")
VIDEO_EXTS = (".mp4", ".mkv")
FILE_EXTS = VIDEO_EXTS + (".frames.csv", ".json")
SHA_RE = re.compile(r"^[0-9a-f]{64}$")


@dataclass(frozen=True)
class Limits:
    """Size limits of the upload API."""

    max_chunk_bytes: int = 16 << 20
    max_file_bytes: int = 4 << 30
    max_manifest_bytes: int = 64 << 10
    max_heartbeat_bytes: int = 64 << 10
    max_camera_toml_bytes: int = 64 << 10
    min_free_bytes: int = 100 << 20


class UploadRefused(Exception):
    """A request the server refuses: ``status`` is the HTTP status, ``detail`` the reason."""

    def __init__(self, status: int, detail: str, **extra):
        super().__init__(detail)
        self.status = status
        self.detail = detail
        self.extra = extra


def check_site(site: str) -> str:
    if not isinstance(site, str) or not SITE_NAME_RE.match(site):
        raise UploadRefused(400, f"bad site name {site[:80]!r}: expected 1-64 letters, "
                            "digits, _ or -")
    return site


def check_segment_name(name: str) -> str:
    if not isinstance(name, str) or not SEGMENT_NAME_RE.match(name):
        raise UploadRefused(400, f"bad segment name {name[:80]!r}: expected 1-96 letters, "
                            "digits, _ or -, starting with a letter or digit")
    return name


def _check_file_name(segment: str, fname: str) -> str:
    if not isinstance(fname, str) or not any(fname == segment + e for e in FILE_EXTS):
        raise UploadRefused(400, f"bad file name {str(fname)[:120]!r}: expected "
                            f"{segment}{{{','.join(FILE_EXTS)}}}")
    return fname


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while chunk := fh.read(1 << 20):
            h.update(chunk)
    return h.hexdigest()


def validate_manifest(segment: str, body, limits: Limits) -> dict:
    """Check a manifest: {"files": [{"name", "size", "sha256"}], optional times}."""
    if not isinstance(body, dict) or not isinstance(body.get("files"), list):
        raise UploadRefused(400, "manifest must be a JSON object with a 'files' list")
    files = body["files"]
    if not 2 <= len(files) <= 3:
        raise UploadRefused(400, f"manifest: expected 2 or 3 files (video, frames.csv, "
                            f"optional JSON), got {len(files)}")
    seen = set()
    out = []
    for i, f in enumerate(files):
        if not isinstance(f, dict):
            raise UploadRefused(400, f"manifest files[{i}]: expected an object")
        name = _check_file_name(segment, f.get("name"))
        size = f.get("size")
        if isinstance(size, bool) or not isinstance(size, int) or size < 0:
            raise UploadRefused(400, f"manifest files[{i}].size: expected a non-negative "
                                f"integer, got {size!r}")
        if size > limits.max_file_bytes:
            raise UploadRefused(413, f"{name}: {size} bytes is over the limit of "
                                f"{limits.max_file_bytes}")
        sha = f.get("sha256")
        if not isinstance(sha, str) or not SHA_RE.match(sha):
            raise UploadRefused(400, f"manifest files[{i}].sha256: expected 64 lower-case "
                                f"hex digits, got {str(sha)[:80]!r}")
        if name in seen:
            raise UploadRefused(400, f"manifest: {name} listed twice")
        seen.add(name)
        out.append({"name": name, "size": size, "sha256": sha})
    if sum(n.endswith(VIDEO_EXTS) for n in seen) != 1 or f"{segment}.frames.csv" not in seen:
        raise UploadRefused(400, "manifest: expected exactly one video "
                            f"({'/'.join(VIDEO_EXTS)}) and {segment}.frames.csv")
    return {"files": sorted(out, key=lambda f: f["name"])}


class Storage:
    """Upload state machine over the data folder and the catalogue."""

    def __init__(self, data_dir: Path, catalogue, limits: Limits = Limits()):
        self.data_dir = Path(data_dir)
        self.cat = catalogue
        self.limits = limits
        self.incoming = self.data_dir / "incoming"
        self.sites_dir = self.data_dir / "sites"
        self.incoming.mkdir(parents=True, exist_ok=True)
        self.sites_dir.mkdir(parents=True, exist_ok=True)
        self._locks: dict[tuple[str, str], threading.Lock] = {}
        self._locks_lock = threading.Lock()
        self._drop_leftovers()

    def _drop_leftovers(self) -> None:
        """Remove the upload folders of segments already catalogued: what a server killed
        between cataloguing a segment and removing its upload folder leaves behind."""
        for d in self.incoming.glob("*/*"):
            if d.is_dir() and self.cat.get_segment(d.parent.name, d.name) is not None:
                log.info("%s/%s: removing the upload folder of a catalogued segment",
                         d.parent.name, d.name)
                shutil.rmtree(d, ignore_errors=True)

    def lock(self, site: str, name: str) -> threading.Lock:
        with self._locks_lock:
            return self._locks.setdefault((site, name), threading.Lock())

    def segment_dir(self, site: str) -> Path:
        return self.sites_dir / site / "segments"

    def _up_dir(self, site: str, name: str) -> Path:
        return self.incoming / site / name

    def _manifest(self, site: str, name: str) -> dict | None:
        p = self._up_dir(site, name) / "manifest.json"
        if not p.is_file():
            return None
        return json.loads(p.read_text(encoding="utf-8"))

    def _received(self, site: str, name: str, manifest: dict) -> dict[str, int]:
        d = self._up_dir(site, name)
        out = {}
        for f in manifest["files"]:
            p = d / (f["name"] + ".part")
            out[f["name"]] = p.stat().st_size if p.exists() else 0
        return out

    # -- manifest ----------------------------------------------------------------------
    def start(self, site: str, name: str, body) -> tuple[int, dict]:
        """PUT manifest: (status, answer)."""
        manifest = validate_manifest(name, body, self.limits)
        with self.lock(site, name):
            done = self.cat.get_segment(site, name)
            if done is not None:
                if done["manifest"]["files"] == manifest["files"]:
                    shutil.rmtree(self._up_dir(site, name), ignore_errors=True)
                    return 200, {"state": "complete", "site": site, "name": name}
                raise UploadRefused(409, f"segment {site}/{name} was already received with "
                                    "different content; refusing to replace it")
            current = self._manifest(site, name)
            d = self._up_dir(site, name)
            if current is not None and current["files"] == manifest["files"]:
                return 200, {"state": "uploading", "site": site, "name": name,
                             "received": self._received(site, name, current)}
            if current is not None:
                log.warning("%s/%s: a different manifest replaces an unfinished upload",
                            site, name)
                shutil.rmtree(d)
            total = sum(f["size"] for f in manifest["files"])
            free = shutil.disk_usage(self.data_dir).free
            if free - total < self.limits.min_free_bytes:
                raise UploadRefused(507, f"server disk nearly full ({free} bytes free)")
            d.mkdir(parents=True, exist_ok=True)
            manifest["started_unix_s"] = time.time()
            for k in ("t_start_unix_s", "t_end_unix_s", "n_frames"):
                if isinstance(body.get(k), (int, float)) and not isinstance(body.get(k), bool):
                    manifest[k] = body[k]
            atomic_write_bytes(d / "manifest.json", json.dumps(manifest).encode())
            return 201, {"state": "uploading", "site": site, "name": name,
                         "received": {f["name"]: 0 for f in manifest["files"]}}

    def status(self, site: str, name: str) -> dict:
        done = self.cat.get_segment(site, name)
        if done is not None:
            return {"state": "complete", "site": site, "name": name,
                    "files": done["manifest"]["files"]}
        m = self._manifest(site, name)
        if m is None:
            raise UploadRefused(404, f"no segment or upload {site}/{name}")
        return {"state": "uploading", "site": site, "name": name, "files": m["files"],
                "received": self._received(site, name, m)}

    # -- chunks ------------------------------------------------------------------------
    def write_chunk(self, site: str, name: str, fname: str, offset: int, data: bytes,
                    chunk_sha256: str | None) -> dict:
        _check_file_name(name, fname)
        if not chunk_sha256 or not SHA_RE.match(chunk_sha256):
            raise UploadRefused(400, "header X-Chunk-SHA256: expected the chunk's SHA-256 as "
                                "64 lower-case hex digits")
        if hashlib.sha256(data).hexdigest() != chunk_sha256:
            raise UploadRefused(422, f"{fname}: chunk at offset {offset} does not match its "
                                "X-Chunk-SHA256 (corrupted on the way); send it again")
        with self.lock(site, name):
            if self.cat.get_segment(site, name) is not None:
                return {"state": "complete", "received": None}
            m = self._manifest(site, name)
            if m is None:
                raise UploadRefused(404, f"no upload {site}/{name}: PUT the manifest first")
            f = next((f for f in m["files"] if f["name"] == fname), None)
            if f is None:
                raise UploadRefused(400, f"{fname} is not in the manifest of {site}/{name}")
            p = self._up_dir(site, name) / (fname + ".part")
            cur = p.stat().st_size if p.exists() else 0
            if offset != cur:
                raise UploadRefused(409, f"{fname}: offset {offset} but {cur} bytes received; "
                                    "resume at the received offset", received=cur)
            if cur + len(data) > f["size"]:
                raise UploadRefused(413, f"{fname}: chunk ends at {cur + len(data)}, past the "
                                    f"declared size {f['size']}")
            with open(p, "ab") as fh:
                fh.write(data)
                fh.flush()
                os.fsync(fh.fileno())
            return {"state": "uploading", "received": cur + len(data)}

    # -- finish ------------------------------------------------------------------------
    def complete(self, site: str, name: str) -> dict:
        """Verify and catalogue an upload; idempotent."""
        from skyfix.survey import read_frames_csv, video_frame_count

        with self.lock(site, name):
            done = self.cat.get_segment(site, name)
            if done is not None:
                shutil.rmtree(self._up_dir(site, name), ignore_errors=True)
                return {"state": "complete", "site": site, "name": name, "new": False}
            m = self._manifest(site, name)
            if m is None:
                raise UploadRefused(404, f"no upload {site}/{name}: PUT the manifest first")
            d = self._up_dir(site, name)
            dest = self.segment_dir(site)
            dest.mkdir(parents=True, exist_ok=True)
            received = self._received(site, name, m)
            final = {}
            for f in m["files"]:
                part, out = d / (f["name"] + ".part"), dest / f["name"]
                if not part.exists() and out.exists() and _sha256(out) == f["sha256"]:
                    final[f["name"]] = out  # moved before a crash; catalogue below
                    continue
                if received[f["name"]] != f["size"]:
                    raise UploadRefused(409, f"{f['name']}: {received[f['name']]} of "
                                        f"{f['size']} bytes received", received=received)
                if _sha256(part) != f["sha256"]:
                    part.unlink()
                    raise UploadRefused(422, f"{f['name']}: SHA-256 of the received file does "
                                        "not match the manifest; its bytes were discarded, "
                                        "send the file again", file=f["name"])
                final[f["name"]] = part
            video = next(n for n in final if n.endswith(VIDEO_EXTS))
            frames = f"{name}.frames.csv"
            meta_name = f"{name}.json" if f"{name}.json" in final else None
            try:
                t = read_frames_csv(final[frames])
                n_video = video_frame_count(final[video])
            except DataError as exc:
                shutil.rmtree(d, ignore_errors=True)
                raise UploadRefused(422, f"segment rejected: {exc}".replace(str(d), site),
                                    rejected=True) from None
            if n_video != len(t):
                shutil.rmtree(d, ignore_errors=True)
                raise UploadRefused(422, f"segment rejected: {frames} has {len(t)} rows but "
                                    f"{video} has {n_video} frames", rejected=True)
            meta = {}
            if meta_name:
                try:
                    meta = json.loads(final[meta_name].read_text(encoding="utf-8"))
                    if not isinstance(meta, dict):
                        raise ValueError("not an object")
                except (ValueError, UnicodeDecodeError) as exc:
                    shutil.rmtree(d, ignore_errors=True)
                    raise UploadRefused(422, f"segment rejected: {meta_name} is not a JSON "
                                        f"object ({exc})", rejected=True) from None
            for fname, src in final.items():
                if src.parent != dest:
                    os.replace(src, dest / fname)
            fsync_dir(dest)
            timing = meta.get("timing") if isinstance(meta.get("timing"), dict) else {}
            dropped = timing.get("dropped_frames")
            fps = meta.get("fps_nominal")
            row = {"site": site, "name": name, "t_start_unix_s": float(t[0]),
                   "t_end_unix_s": float(t[-1]), "n_frames": int(len(t)),
                   "dropped_frames": int(dropped) if isinstance(dropped, int) else None,
                   "fps": float(fps) if isinstance(fps, (int, float)) else None,
                   "video_file": video, "frames_file": frames, "meta_file": meta_name,
                   "total_bytes": sum(f["size"] for f in m["files"]),
                   "manifest": json.dumps({"files": m["files"]}),
                   "clock": json.dumps(meta.get("clock")) if meta.get("clock") else None,
                   "received_unix_s": time.time()}
            new = self.cat.add_segment(row)
            shutil.rmtree(d, ignore_errors=True)
            log.info("segment %s/%s catalogued (%d frames)", site, name, len(t))
            return {"state": "complete", "site": site, "name": name, "new": new,
                    "n_frames": int(len(t))}

    def file_path(self, site: str, name: str, fname: str) -> Path:
        _check_file_name(name, fname)
        seg = self.cat.get_segment(site, name)
        if seg is None or fname not in {f["name"] for f in seg["manifest"]["files"]}:
            raise UploadRefused(404, f"no file {fname} in segment {site}/{name}")
        return self.segment_dir(site) / fname
