"""The node agent: a capture loop writing segments and an upload loop draining the spool.

Capture runs in the calling thread; upload and heartbeats in a second thread. SIGTERM or
SIGINT stop both: the segment being recorded is closed (it is whole, just shorter). A kill
or power cut leaves it in ``spool/incoming``, and the next start moves it to ``partial/``.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

from skyfix.node.clock import clock_sync_state
from skyfix.node.config import NodeConfig
from skyfix.node.disk import enforce_budget
from skyfix.node.health import health_payload
from skyfix.node.segment import SegmentWriter, Spool
from skyfix.node.sources import fit_to_size, open_source
from skyfix.node.uploader import (AuthError, Backoff, PermanentError, TransientError,
                                  Uploader)

log = logging.getLogger(__name__)

__all__ = ["NodeAgent", "AgentStats"]


@dataclass
class AgentStats:
    segments_recorded: int = 0
    frames_recorded: int = 0
    segments_uploaded: int = 0
    duplicates: int = 0
    set_aside: list[str] = field(default_factory=list)
    upload_errors: int = 0
    recovered_partial: list[str] = field(default_factory=list)


class NodeAgent:
    """Run a node.

    Parameters
    ----------
    config : a validated NodeConfig
    source : a frame source (default: the one the config names)
    transport : httpx transport for the uploader (tests)
    clock_probe : callable returning the clock state (default: chrony/timedatectl)
    """

    def __init__(self, config: NodeConfig, *, source=None, transport=None, clock_probe=None):
        self.cfg = config
        self.spool = Spool(config.data_dir)
        self.stats = AgentStats()
        self.stop_event = threading.Event()
        self.capture_done = threading.Event()
        self._new_segment = threading.Event()
        self._source = source
        self._transport = transport
        self._clock_probe = clock_probe or clock_sync_state
        self.clock = {"source": "unknown"}
        self.recording = False
        self.last_error: str | None = None
        self.started_unix_s = time.time()
        self._closed = 0
        self._finisher = ThreadPoolExecutor(max_workers=1, thread_name_prefix="skyfix-close")
        self._segment_bytes_estimate = int(config.segment.bitrate_bps / 8
                                           * config.segment.duration_s * 1.5) + (1 << 16)

    # -- capture -----------------------------------------------------------------------
    def _probe_clock(self) -> dict:
        try:
            self.clock = self._clock_probe()
        except Exception as exc:  # noqa: BLE001 - never stop recording for this
            self.clock = {"source": "unknown", "note": f"probe failed: {exc}"}
        return self.clock

    def capture(self, max_segments: int | None = None, max_runtime_s: float | None = None):
        cfg = self.cfg
        source = self._source or open_source(cfg.camera)
        fps = float(getattr(source, "fps", cfg.camera.fps) or cfg.camera.fps)
        deadline = None if max_runtime_s is None else time.monotonic() + max_runtime_s
        writer: SegmentWriter | None = None
        try:
            while not self.stop_event.is_set():
                if deadline is not None and time.monotonic() > deadline:
                    break
                if max_segments is not None and self._closed >= max_segments:
                    break
                frame = source.read()
                if frame is None:
                    log.warning("camera source ended")
                    break
                if writer is not None and (frame.t_host_unix_s - writer.t_first
                                           >= cfg.segment.duration_s):
                    self._finish(writer)
                    writer = None
                    if max_segments is not None and self._closed >= max_segments:
                        break
                if writer is None:
                    res = enforce_budget(self.spool, cfg.disk.budget_bytes,
                                         cfg.disk.min_free_bytes, cfg.disk.full_policy,
                                         self._segment_bytes_estimate)
                    if not res.ok:
                        self.recording = False
                        self.last_error = res.message
                        self.stop_event.wait(1.0)
                        continue
                    writer = SegmentWriter(
                        self.spool.dir, cfg.site, frame.t_host_unix_s, cfg.camera.width_px,
                        cfg.camera.height_px, fps, codec=cfg.segment.codec,
                        bitrate_bps=cfg.segment.bitrate_bps, preset=cfg.segment.preset,
                        stamps=cfg.segment.stamps, fit_quantile=cfg.segment.fit_quantile,
                        clock_state=self._probe_clock())
                    self.recording = True
                img = fit_to_size(frame.image, cfg.camera.width_px, cfg.camera.height_px)
                writer.add(img, frame.t_host_unix_s, frame.sensor_t_s)
                self.stats.frames_recorded += 1
        finally:
            if writer is not None:
                self._finish(writer)
            self._finisher.shutdown(wait=True)
            self.recording = False
            try:
                source.close()
            except Exception:  # noqa: BLE001
                pass
            self.capture_done.set()
            self._new_segment.set()

    def _finish(self, writer: SegmentWriter) -> None:
        """Close a segment in the background: the encoder flush, timing fit, hashes and
        fsyncs take a while (SD cards), and the camera must not wait for them."""
        self._closed += 1
        self._finisher.submit(self._close_segment, writer)

    def _close_segment(self, writer: SegmentWriter) -> None:
        try:
            seg = writer.close(self._probe_clock())
        except Exception as exc:  # noqa: BLE001 - the files stay in incoming/ -> partial/
            self.last_error = f"closing segment {writer.name} failed: {exc}"
            log.exception("closing segment %s failed", writer.name)
            return
        if seg is not None:
            self.stats.segments_recorded += 1
            log.info("segment %s: %d frames", seg.name, writer.n_frames)
            self._new_segment.set()

    # -- upload ------------------------------------------------------------------------
    def upload_loop(self, exit_when_drained: bool = False,
                    max_runtime_s: float | None = None) -> None:
        cfg = self.cfg
        if not cfg.upload.enabled:
            return
        verify = str(cfg.upload.ca_file) if cfg.upload.ca_file else cfg.upload.verify_tls
        up = Uploader(cfg.upload.url, cfg.upload.token, cfg.site, transport=self._transport,
                      chunk_bytes=cfg.upload.chunk_bytes, timeout_s=cfg.upload.timeout_s,
                      verify=verify)
        backoff = Backoff(cfg.upload.backoff_initial_s, cfg.upload.backoff_max_s)
        deadline = None if max_runtime_s is None else time.monotonic() + max_runtime_s
        next_beat = 0.0
        registered = cfg.location is None
        try:
            while not self.stop_event.is_set():
                if deadline is not None and time.monotonic() > deadline:
                    break
                now = time.monotonic()
                if now >= next_beat:
                    next_beat = now + cfg.heartbeat.interval_s
                    self._heartbeat(up)
                if not registered:
                    registered = self._register(up)
                pending = self.spool.pending()
                if not pending:
                    if exit_when_drained and self.capture_done.is_set():
                        if not self.spool.pending():
                            self._heartbeat(up)
                            break
                    self._new_segment.wait(min(1.0, cfg.heartbeat.interval_s))
                    self._new_segment.clear()
                    continue
                seg = pending[0]  # oldest first, never skipped on a transient error
                try:
                    result = up.upload(seg)
                except PermanentError as exc:
                    self.last_error = f"{seg.name}: {exc}"
                    self.stats.set_aside.append(seg.name)
                    self.spool.move_to_partial(seg.name, [p for p in seg.files()],
                                               f"set aside, not uploaded: {exc}")
                    continue
                except TransientError as exc:
                    self.stats.upload_errors += 1
                    self.last_error = f"{seg.name}: {exc}"
                    delay = backoff.next_delay_s()
                    if isinstance(exc, AuthError):
                        delay = max(delay, min(cfg.upload.backoff_max_s, 10 * backoff.initial_s))
                        log.error("upload of %s refused (token?): %s; retry in %.1f s",
                                  seg.name, exc, delay)
                    else:
                        log.warning("upload of %s failed: %s; retry in %.2f s", seg.name, exc,
                                    delay)
                    if self.stop_event.wait(delay):
                        break
                    continue
                backoff.reset()
                self.spool.mark_uploaded(seg)
                self.last_error = None
                if result == "duplicate":
                    self.stats.duplicates += 1
                self.stats.segments_uploaded += 1
                log.info("uploaded %s (%s)", seg.name, result)
        finally:
            up.close()

    def _register(self, up: Uploader) -> bool:
        loc = self.cfg.location
        cam = loc.camera_toml.read_text(encoding="utf-8") if loc.camera_toml else None
        try:
            up.register_location(loc.lat_deg, loc.lon_deg, loc.alt_m, cam)
            return True
        except PermanentError as exc:
            log.error("site location/calibration refused by the server: %s", exc)
            return True
        except TransientError:
            return False

    def _heartbeat(self, up: Uploader) -> None:
        payload = health_payload(self.cfg.site, self.spool, self.clock,
                                 recording=self.recording, last_error=self.last_error,
                                 started_unix_s=self.started_unix_s,
                                 interval_s=self.cfg.heartbeat.interval_s)
        log.debug("heartbeat %s", json.dumps(payload))
        try:
            up.heartbeat(payload)
        except (TransientError, PermanentError) as exc:
            log.debug("heartbeat not delivered: %s", exc)

    # -- run ---------------------------------------------------------------------------
    def run(self, *, max_segments: int | None = None, max_runtime_s: float | None = None,
            exit_when_uploaded: bool = False) -> AgentStats:
        """Recover the spool, then capture and upload until stopped or a limit is reached."""
        if self.cfg.upload.enabled:
            try:
                import httpx  # noqa: F401
            except ImportError:
                from skyfix.errors import ConfigError
                raise ConfigError(self.cfg.path, "upload.url", "httpx installed for uploads "
                                  "(pip install httpx), or no upload.url") from None
        self.stats.recovered_partial = self.spool.recover()
        self._probe_clock()
        t = threading.Thread(target=self.upload_loop, name="skyfix-upload",
                             kwargs={"exit_when_drained": exit_when_uploaded,
                                     "max_runtime_s": max_runtime_s}, daemon=True)
        t.start()
        try:
            self.capture(max_segments, max_runtime_s)
            if exit_when_uploaded and self.cfg.upload.enabled:
                t.join(None if max_runtime_s is None else max(
                    0.0, max_runtime_s - (time.time() - self.started_unix_s)) + 1.0)
        finally:
            self.stop_event.set()
            self._new_segment.set()
            t.join(timeout=30)
        return self.stats
