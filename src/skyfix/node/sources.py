"""Camera sources behind one small interface.

A source yields :class:`CapturedFrame` (image, host stamp, optional sensor time) from
:meth:`FrameSource.read` until it returns None (end of a file, camera gone). Sources:

- :class:`Picamera2Source`: Raspberry Pi cameras through libcamera (``picamera2``), with the
  sensor timestamp of each frame (``SensorTimestamp``, ns on CLOCK_BOOTTIME).
- :class:`OpenCVSource`: V4L2/USB cameras (index or /dev/videoN), RTSP/HTTP URLs, GStreamer
  pipelines; the buffer time (CAP_PROP_POS_MSEC) is taken as sensor time when it advances.
- :class:`FileSource`: a video file; stamps from its frames.csv when there is one, else a
  simulated clock from ``start_unix_s``; paced at the frame rate when ``realtime``.
- :class:`SyntheticSource`: a moving bright object on a sky gradient, for tests; its host
  stamps are true time + a random non-negative delay, with dropped frames, so the timing fit
  can be checked against truth (``true_t_unix_s``).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import cv2
import numpy as np

from skyfix.errors import ConfigError, VideoError

log = logging.getLogger(__name__)

__all__ = ["CapturedFrame", "FrameSource", "Picamera2Source", "OpenCVSource", "FileSource",
           "SyntheticSource", "open_source", "fit_to_size"]


@dataclass
class CapturedFrame:
    """One frame: ``image`` grey (H, W) or BGR (H, W, 3) uint8; ``t_host_unix_s`` the system
    clock when the frame arrived; ``sensor_t_s`` the camera's own time for it, or None."""

    image: np.ndarray
    t_host_unix_s: float
    sensor_t_s: float | None = None


class FrameSource(Protocol):
    fps: float

    def read(self) -> CapturedFrame | None: ...

    def close(self) -> None: ...


def fit_to_size(image: np.ndarray, width_px: int, height_px: int) -> np.ndarray:
    """Centre-crop to the target aspect ratio, then scale (INTER_AREA) to width x height."""
    h, w = image.shape[:2]
    if (w, h) == (width_px, height_px):
        return image
    target = width_px / height_px
    if w / h > target:  # too wide
        cw = int(round(h * target))
        x0 = (w - cw) // 2
        image = image[:, x0:x0 + cw]
    elif w / h < target:
        ch = int(round(w / target))
        y0 = (h - ch) // 2
        image = image[y0:y0 + ch]
    return cv2.resize(image, (width_px, height_px), interpolation=cv2.INTER_AREA)


class _Pacer:
    def __init__(self, fps: float, realtime: bool):
        self.period = 1.0 / fps
        self.realtime = realtime
        self.t0 = None
        self.n = 0

    def wait(self) -> None:
        if not self.realtime:
            return
        now = time.monotonic()
        if self.t0 is None:
            self.t0 = now
        target = self.t0 + self.n * self.period
        if target > now:
            time.sleep(target - now)
        self.n += 1


class SyntheticSource:
    """A synthetic sky with one moving object (tests and demos; no camera needed).

    Parameters
    ----------
    width_px, height_px, fps : geometry
    realtime : pace at fps and stamp from the system clock; otherwise a simulated clock
        starting at ``start_unix_s`` (fast, deterministic)
    seed : random seed of the delays and drops
    delay_scale_s : mean of the exponential host delay (seconds)
    drop_probability : probability that a frame is lost
    max_frames : stop after this many frames (None: endless)
    noise_sigma : Gaussian sensor noise, grey levels (makes the video realistically large)
    """

    def __init__(self, width_px=960, height_px=960, fps=30.0, *, realtime=True, seed=0,
                 start_unix_s: float | None = None, delay_scale_s=0.003,
                 drop_probability=0.0, max_frames: int | None = None,
                 noise_sigma: float = 0.0):
        self.w, self.h, self.fps = int(width_px), int(height_px), float(fps)
        self.realtime = realtime
        self.rng = np.random.default_rng(seed)
        self.delay_scale_s = delay_scale_s
        self.drop_probability = drop_probability
        self.max_frames = max_frames
        self.noise_sigma = float(noise_sigma)
        self.start_unix_s = time.time() if start_unix_s is None else float(start_unix_s)
        self._t0_mono = None
        self.k = 0          # true frame number (counting dropped)
        self.emitted = 0
        self.true_t_unix_s: list[float] = []
        yy = np.arange(self.h, dtype=float)[:, None] * np.ones((1, self.w))
        self._bg = (90 + 60 * yy / max(1, self.h - 1)).astype(np.uint8)

    def _image(self, k: int) -> np.ndarray:
        img = self._bg.copy()
        ang = 2 * np.pi * k / (self.fps * 20)
        cx = self.w / 2 + 0.35 * self.w * np.cos(ang)
        cy = self.h / 2 + 0.35 * self.h * np.sin(ang)
        r = max(2, self.w // 60)
        x0, x1 = int(max(0, cx - r)), int(min(self.w, cx + r + 1))
        y0, y1 = int(max(0, cy - r)), int(min(self.h, cy + r + 1))
        img[y0:y1, x0:x1] = 20
        img[0, 0] = k % 256  # a frame counter pixel
        if self.noise_sigma > 0:
            img = np.clip(img + self.rng.normal(0, self.noise_sigma, img.shape), 0,
                          255).astype(np.uint8)
        return img

    def read(self) -> CapturedFrame | None:
        if self.max_frames is not None and self.emitted >= self.max_frames:
            return None
        period = 1.0 / self.fps
        while True:
            k = self.k
            self.k += 1
            if self.realtime:
                if self._t0_mono is None:
                    self._t0_mono = time.monotonic()
                    self.start_unix_s = time.time()
                target = self._t0_mono + k * period
                now = time.monotonic()
                if target > now:
                    time.sleep(target - now)
            if self.drop_probability and self.rng.random() < self.drop_probability:
                continue
            break
        true_t = self.start_unix_s + k * period
        if self.realtime:
            stamp = time.time()
        else:
            stamp = true_t + float(self.rng.exponential(self.delay_scale_s))
        self.true_t_unix_s.append(true_t)
        self.emitted += 1
        return CapturedFrame(self._image(k), stamp, None)

    def close(self) -> None:
        pass


class FileSource:
    """Frames of a video file (replay). Stamps from its frames.csv, else simulated."""

    def __init__(self, path: str | Path, *, realtime=False, start_unix_s: float | None = None,
                 fps: float | None = None):
        from skyfix.survey import frames_csv_for, read_frames_csv
        from skyfix.video import VideoReader

        self.path = Path(path)
        self._reader = VideoReader(self.path)
        self.fps = float(fps or self._reader.fps)
        fc = frames_csv_for(self.path)
        self._stamps = read_frames_csv(fc) if fc.is_file() else None
        self._start = time.time() if start_unix_s is None else float(start_unix_s)
        self._it = iter(self._reader)
        self._i = 0
        self._pacer = _Pacer(self.fps, realtime)

    def read(self) -> CapturedFrame | None:
        try:
            f = next(self._it)
        except StopIteration:
            return None
        self._pacer.wait()
        i = self._i
        self._i += 1
        if self._stamps is not None and i < len(self._stamps):
            t = float(self._stamps[i])
        else:
            t = self._start + i / self.fps
        return CapturedFrame(f.gray.copy(), t, None)

    def close(self) -> None:
        self._reader.close()


class OpenCVSource:
    """A camera through OpenCV: device index, /dev/videoN, RTSP/HTTP URL or GStreamer pipeline."""

    def __init__(self, device: str, width_px: int, height_px: int, fps: float):
        if device.isdigit():
            self._cap = cv2.VideoCapture(int(device), cv2.CAP_V4L2)
        elif "!" in device:
            self._cap = cv2.VideoCapture(device, cv2.CAP_GSTREAMER)
        else:
            self._cap = cv2.VideoCapture(device)
        if not self._cap.isOpened():
            raise VideoError(device, "cannot open the camera (OpenCV VideoCapture)")
        self._cap.set(cv2.CAP_PROP_FRAME_WIDTH, width_px)
        self._cap.set(cv2.CAP_PROP_FRAME_HEIGHT, height_px)
        self._cap.set(cv2.CAP_PROP_FPS, fps)
        got = self._cap.get(cv2.CAP_PROP_FPS)
        self.fps = float(got) if got and 0 < got < 1000 else float(fps)
        self.device = device
        self._last_ms = -1.0

    def read(self) -> CapturedFrame | None:
        ok, img = self._cap.read()
        t = time.time()
        if not ok:
            return None
        ms = float(self._cap.get(cv2.CAP_PROP_POS_MSEC) or 0.0)
        sensor = None
        if ms > 0 and ms > self._last_ms:
            sensor = ms / 1000.0
            self._last_ms = ms
        return CapturedFrame(img, t, sensor)

    def close(self) -> None:
        self._cap.release()


class Picamera2Source:
    """A Raspberry Pi camera through picamera2 (libcamera), with sensor timestamps."""

    def __init__(self, width_px: int, height_px: int, fps: float):
        try:
            from picamera2 import Picamera2  # type: ignore
        except ImportError:
            raise ConfigError(None, "camera.source", "picamera2 importable (apt install "
                              "python3-picamera2 on Raspberry Pi OS), or another source",
                              "picamera2") from None
        self._cam = Picamera2()
        frame_us = int(round(1e6 / fps))
        cfg = self._cam.create_video_configuration(
            main={"size": (width_px, height_px), "format": "YUV420"},
            controls={"FrameDurationLimits": (frame_us, frame_us)})
        self._cam.configure(cfg)
        self._cam.start()
        self.fps = float(fps)
        self.h, self.w = height_px, width_px

    def read(self) -> CapturedFrame | None:
        request = self._cam.capture_request()
        try:
            t = time.time()
            yuv = request.make_array("main")
            meta = request.get_metadata()
        finally:
            request.release()
        gray = np.ascontiguousarray(yuv[: self.h, : self.w])  # rows may be padded
        ts = meta.get("SensorTimestamp")
        return CapturedFrame(gray, t, ts / 1e9 if ts else None)

    def close(self) -> None:
        self._cam.stop()
        self._cam.close()


def open_source(cam) -> FrameSource:
    """The source a :class:`skyfix.node.config.CameraConfig` names."""
    if cam.source == "synthetic":
        return SyntheticSource(cam.width_px, cam.height_px, cam.fps, realtime=cam.realtime,
                               seed=cam.seed, noise_sigma=cam.noise_sigma)
    if cam.source == "file":
        return FileSource(cam.path, realtime=cam.realtime, fps=cam.fps)
    if cam.source == "opencv":
        return OpenCVSource(cam.device, cam.width_px, cam.height_px, cam.fps)
    return Picamera2Source(cam.width_px, cam.height_px, cam.fps)
