"""Store-and-forward upload of spooled segments to the collection server (HTTP(S), httpx).

Protocol (see docs/server.md): PUT the manifest (file names, sizes, SHA-256); the answer says
how many bytes of each file the server already holds; PUT the rest in chunks, each with its
own SHA-256 (``X-Chunk-SHA256``) at an explicit ``offset``; POST ``complete``, where the server
checks every file's SHA-256 and the frames.csv, then catalogues the segment. A repeat of a
finished segment is answered "complete" (no-op), so a node that lost the answer just goes on.

Errors are sorted: network errors, 5xx, 429 and 507 are transient (retry with exponential
backoff and full jitter, forever, in order); 401/403 are retried too, slowly and logged as
errors (a token can be fixed on the server); a 409 on the manifest (a *different* segment
under the same name) and other 4xx are permanent: the segment is set aside.
"""

from __future__ import annotations

import hashlib
import logging
import random
import time
from dataclasses import dataclass

from skyfix.node.segment import LocalSegment, sha256_file

log = logging.getLogger(__name__)

__all__ = ["Uploader", "Backoff", "TransientError", "AuthError", "PermanentError",
           "CorruptLocalError", "API"]

API = "/api/v1"


class UploadError(Exception):
    pass


class TransientError(UploadError):
    """Try again later (network down, server error, server busy)."""


class AuthError(TransientError):
    """The server refused the token (401/403): retried slowly, logged as an error."""


class PermanentError(UploadError):
    """The server will never accept this segment as it is (set it aside)."""


class CorruptLocalError(PermanentError):
    """The local files no longer match their recorded SHA-256 (storage corruption)."""


@dataclass
class Backoff:
    """Exponential backoff with full jitter: attempt n waits U(0.5, 1) * min(max, initial*2^n)."""

    initial_s: float = 1.0
    max_s: float = 300.0
    rng: random.Random | None = None
    attempt: int = 0

    def next_delay_s(self) -> float:
        rng = self.rng or random
        d = min(self.max_s, self.initial_s * (2.0 ** min(self.attempt, 40)))
        self.attempt += 1
        return d * (0.5 + 0.5 * rng.random())

    def reset(self) -> None:
        self.attempt = 0


def _detail(r) -> str:
    try:
        d = r.json()
        return str(d.get("detail", d))
    except ValueError:
        return r.text[:200]


class Uploader:
    """Upload one segment at a time; raises the errors above.

    Parameters
    ----------
    url : server base URL (``https://host:port``)
    token : the node's token
    site : the node's site name
    transport : an httpx transport (tests inject failures here); None: the default
    chunk_bytes : bytes per chunk
    timeout_s : per-request timeout
    verify : TLS verification (True, False or a CA bundle path)
    """

    def __init__(self, url: str, token: str, site: str, *, transport=None,
                 chunk_bytes: int = 1 << 20, timeout_s: float = 30.0, verify=True):
        import httpx  # imported here: a node that only records needs no httpx

        self._httpx = httpx
        self.site = site
        self.chunk_bytes = int(chunk_bytes)
        self.client = httpx.Client(base_url=url.rstrip("/"), transport=transport,
                                   timeout=timeout_s, verify=verify,
                                   headers={"Authorization": f"Bearer {token}",
                                            "User-Agent": "skyfix-node"})
        self.bytes_sent = 0

    def close(self) -> None:
        self.client.close()

    def _request(self, method: str, path: str, **kw):
        try:
            r = self.client.request(method, path, **kw)
        except self._httpx.TransportError as exc:
            raise TransientError(f"{method} {path}: {type(exc).__name__}: {exc}") from None
        if r.status_code >= 500 or r.status_code == 429:
            raise TransientError(f"{method} {path}: HTTP {r.status_code}: {_detail(r)}")
        if r.status_code in (401, 403):
            raise AuthError(f"{method} {path}: HTTP {r.status_code}: {_detail(r)}")
        return r

    def _seg_path(self, name: str) -> str:
        return f"{API}/sites/{self.site}/segments/{name}"

    def upload(self, seg: LocalSegment) -> str:
        """Upload a segment; returns "complete" (newly stored) or "duplicate" (already there)."""
        meta = seg.meta()
        files = list(meta["files"])
        js = seg.json_path
        files.append({"name": js.name, "size": js.stat().st_size, "sha256": sha256_file(js)})
        manifest = {"files": files,
                    "t_start_unix_s": meta.get("t_start_unix_s"),
                    "t_end_unix_s": meta.get("t_end_unix_s"),
                    "n_frames": meta.get("n_frames")}
        for attempt in range(3):
            r = self._request("PUT", self._seg_path(seg.name), json=manifest)
            if r.status_code == 409:
                raise PermanentError(f"server holds a different segment named {seg.name}: "
                                     f"{_detail(r)}")
            if r.status_code >= 400:
                raise PermanentError(f"manifest refused: HTTP {r.status_code}: {_detail(r)}")
            state = r.json()
            if state.get("state") == "complete":
                return "duplicate"
            received = state.get("received", {})
            for f in files:
                self._send_file(seg, f, int(received.get(f["name"], 0)))
            r = self._request("POST", self._seg_path(seg.name) + "/complete")
            if r.status_code == 200:
                return "complete"
            if r.status_code == 422 and r.json().get("rejected"):
                raise PermanentError(f"segment rejected by the server: {_detail(r)}")
            if r.status_code == 422:
                # a full-file checksum failed on the server: are our own files still intact?
                for f in meta["files"]:
                    if sha256_file(seg.spool / f["name"]) != f["sha256"]:
                        raise CorruptLocalError(f"{f['name']}: local file no longer matches "
                                                "its recorded SHA-256")
                log.warning("%s: server checksum failed (%s); sending again", seg.name,
                            _detail(r))
                continue
            if r.status_code == 409:  # incomplete on the server: resume from its offsets
                continue
            raise PermanentError(f"complete refused: HTTP {r.status_code}: {_detail(r)}")
        raise TransientError(f"{seg.name}: not accepted after 3 passes")

    def _send_file(self, seg: LocalSegment, f: dict, offset: int) -> None:
        path = seg.spool / f["name"]
        size = int(f["size"])
        url = f"{self._seg_path(seg.name)}/files/{f['name']}"
        bad_chunks = 0
        with open(path, "rb") as fh:
            while offset < size:
                fh.seek(offset)
                data = fh.read(min(self.chunk_bytes, size - offset))
                if not data:
                    raise CorruptLocalError(f"{path}: shorter than its recorded size {size}")
                r = self._request("PUT", url, params={"offset": offset}, content=data,
                                  headers={"X-Chunk-SHA256": hashlib.sha256(data).hexdigest(),
                                           "Content-Type": "application/octet-stream"})
                if r.status_code == 200:
                    got = r.json()
                    if got.get("state") == "complete":
                        return
                    offset = int(got["received"])
                    self.bytes_sent += len(data)
                elif r.status_code == 409 and "received" in r.json():
                    offset = int(r.json()["received"])  # server holds a different amount
                elif r.status_code == 422:
                    bad_chunks += 1  # corrupted on the way: send it again
                    if bad_chunks > 5:
                        raise TransientError(f"{f['name']}: chunk at {offset} corrupted 6 times")
                elif r.status_code == 404:
                    raise TransientError(f"{f['name']}: upload vanished on the server "
                                         "(restarted?); starting again")
                else:
                    raise PermanentError(f"chunk refused: HTTP {r.status_code}: {_detail(r)}")

    def heartbeat(self, payload: dict) -> None:
        r = self._request("POST", f"{API}/sites/{self.site}/heartbeat", json=payload)
        if r.status_code >= 400:
            raise PermanentError(f"heartbeat refused: HTTP {r.status_code}: {_detail(r)}")

    def register_location(self, lat_deg: float, lon_deg: float, alt_m: float,
                          camera_toml: str | None) -> None:
        body = {"lat_deg": lat_deg, "lon_deg": lon_deg, "alt_m": alt_m,
                "camera_toml": camera_toml, "source": "node"}
        r = self._request("PUT", f"{API}/sites/{self.site}/calibration", json=body)
        if r.status_code >= 400:
            raise PermanentError(f"calibration refused: HTTP {r.status_code}: {_detail(r)}")


def sleep_interruptible(stop, seconds: float) -> bool:
    """Sleep up to ``seconds`` unless ``stop`` (threading.Event) is set; True if stopped."""
    if stop is None:
        time.sleep(seconds)
        return False
    return stop.wait(seconds)
