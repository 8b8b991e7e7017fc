"""Video input and output on PyAV (FFmpeg).

:class:`VideoReader` streams frames as the luma (grey) plane without a colour conversion;
colour is made only for the crops that need it (:meth:`DecodedFrame.crop_bgr`).
:class:`VideoWriter` encodes H.264 (libx264) or MPEG-4 Part 2 from grey or BGR frames.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np

from skyfix.errors import VideoError

log = logging.getLogger(__name__)

__all__ = ["DecodedFrame", "VideoReader", "VideoWriter"]


@dataclass
class DecodedFrame:
    """One decoded frame: ``index`` (0-based), ``gray`` (H, W) uint8 luma, and the source."""

    index: int
    gray: np.ndarray
    _frame: object  # av.VideoFrame
    _chroma: tuple | None = field(default=None, repr=False, compare=False)

    def crop_bgr(self, x: int, y: int, w: int, h: int) -> np.ndarray:
        """BGR uint8 crop (h, w, 3) of the frame; only this region is colour-converted."""
        f = self._frame
        H, W = self.gray.shape
        x0, y0 = max(0, x), max(0, y)
        x1, y1 = min(W, x + w), min(H, y + h)
        if self._chroma is None and f.format.name in ("yuv420p", "yuvj420p"):
            # wrapped once per frame, not per crop (reading PyAV's format costs ~8 us)
            self._chroma = (_plane(f, 1, H // 2, W // 2), _plane(f, 2, H // 2, W // 2))
        if self._chroma is not None:
            # align to even pixels so the chroma planes line up
            x0e, y0e = x0 & ~1, y0 & ~1
            x1e, y1e = min(W, (x1 + 1) & ~1), min(H, (y1 + 1) & ~1)
            if x1e - x0e < 2 or y1e - y0e < 2:
                return np.zeros((max(0, y1 - y0), max(0, x1 - x0), 3), np.uint8)
            Y = self.gray[y0e:y1e, x0e:x1e]
            U = self._chroma[0][y0e // 2:y1e // 2, x0e // 2:x1e // 2]
            V = self._chroma[1][y0e // 2:y1e // 2, x0e // 2:x1e // 2]
            up = lambda p: cv2.resize(p, (x1e - x0e, y1e - y0e), interpolation=cv2.INTER_NEAREST)
            yuv = cv2.merge([Y, up(U), up(V)])  # (OpenCV takes Y's row stride as it is)
            bgr = cv2.cvtColor(yuv, cv2.COLOR_YUV2BGR)
            return bgr[y0 - y0e:y1 - y0e, x0 - x0e:x1 - x0e]
        img = f.to_ndarray(format="bgr24")
        return img[y0:y1, x0:x1]

    def bgr(self) -> np.ndarray:
        """The whole frame as BGR (H, W, 3) uint8 (slow; for tools, not the hot path)."""
        return self._frame.to_ndarray(format="bgr24")


def _plane(frame, i: int, h: int, w: int) -> np.ndarray:
    p = frame.planes[i]
    return np.frombuffer(p, np.uint8).reshape(-1, p.line_size)[:h, :w]


class VideoReader:
    """Stream the frames of a video file.

    Parameters
    ----------
    path : video file
    threads : decoder threads (1 for one-core measurement, 0 to let FFmpeg choose)

    Iterating yields :class:`DecodedFrame`. ``decode_errors`` counts packets that failed
    to decode (reported, not silently skipped); a broken container raises VideoError
    naming the file and the frame.
    """

    def __init__(self, path: str | Path, threads: int = 1):
        import av

        self.path = Path(path)
        try:
            self._container = av.open(str(self.path))
            self._stream = self._container.streams.video[0]
        except (av.error.FFmpegError, IndexError, OSError) as exc:
            raise VideoError(self.path, f"cannot open video: {exc}") from None
        cc = self._stream.codec_context
        if threads != 1:
            self._stream.thread_type = "AUTO"
            cc.thread_count = threads
        else:
            cc.thread_count = 1
        self.width_px = cc.width
        self.height_px = cc.height
        rate = self._stream.average_rate
        self.fps = float(rate) if rate else 30.0
        self.decode_errors: list[tuple[int, str]] = []
        self.frames_read = 0

    def __iter__(self) -> Iterator[DecodedFrame]:
        import av

        index = 0
        try:
            for packet in self._container.demux(self._stream):
                try:
                    frames = packet.decode()
                except av.error.FFmpegError as exc:
                    self.decode_errors.append((index, str(exc)))
                    log.warning("%s: frame %d failed to decode: %s", self.path, index, exc)
                    continue
                for frame in frames:
                    if frame.format.name in ("yuv420p", "yuvj420p", "gray", "yuv444p"):
                        gray = _plane(frame, 0, frame.height, frame.width)
                    else:
                        gray = frame.to_ndarray(format="gray")
                    yield DecodedFrame(index, gray, frame)
                    index += 1
                    self.frames_read = index
        except av.error.FFmpegError as exc:
            raise VideoError(self.path, f"decoding stopped: {exc}", frame=index) from None

    def close(self) -> None:
        self._container.close()

    def __enter__(self) -> "VideoReader":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class VideoWriter:
    """Encode frames to a video file.

    Parameters
    ----------
    path : output file (.mp4, .mkv)
    width_px, height_px, fps : stream geometry
    codec : "libx264" (H.264) or "mpeg4"
    bitrate_bps : target bitrate (a Raspberry Pi camera at 960x960: ~2-4 Mbit/s)
    preset : libx264 preset (speed/size trade-off)
    """

    def __init__(self, path: str | Path, width_px: int, height_px: int, fps: float = 30.0,
                 codec: str = "libx264", bitrate_bps: int = 3_000_000,
                 preset: str = "ultrafast", threads: int = 1):
        import av
        from fractions import Fraction

        self.path = Path(path)
        self._container = av.open(str(self.path), mode="w")
        rate = Fraction(fps).limit_denominator(1001)
        self._stream = self._container.add_stream(codec, rate=rate)
        self._stream.width = width_px
        self._stream.height = height_px
        self._stream.pix_fmt = "yuv420p"
        self._stream.bit_rate = int(bitrate_bps)
        self._stream.codec_context.thread_count = threads
        if codec == "libx264":
            self._stream.options = {"preset": preset, "tune": "zerolatency",
                                    "x264-params": "keyint=60:min-keyint=60:scenecut=0"}
        self._w, self._h = width_px, height_px
        self.frames_written = 0

    def write(self, image: np.ndarray) -> None:
        """Append one frame: grey (H, W) or BGR (H, W, 3) uint8."""
        h, w = self._h, self._w
        if image.ndim == 2:
            yuv = np.empty((h * 3 // 2, w), np.uint8)
            yuv[:h] = image
            yuv[h:] = 128
        else:
            yuv = cv2.cvtColor(image, cv2.COLOR_BGR2YUV_I420)
        self._encode_i420(yuv)

    def write_planes(self, Y: np.ndarray, U: np.ndarray, V: np.ndarray) -> None:
        """Append one frame from Y (H, W) and U, V (H/2, W/2) uint8 planes (no conversion)."""
        h, w = self._h, self._w
        yuv = np.empty((h * 3 // 2, w), np.uint8)
        yuv[:h] = Y
        q = h // 4
        yuv[h:h + q] = U.reshape(q, w)
        yuv[h + q:] = V.reshape(q, w)
        self._encode_i420(yuv)

    def _encode_i420(self, yuv: np.ndarray) -> None:
        import av

        frame = av.VideoFrame.from_ndarray(yuv, format="yuv420p")
        frame.pts = self.frames_written
        for packet in self._stream.encode(frame):
            self._container.mux(packet)
        self.frames_written += 1

    def close(self) -> None:
        for packet in self._stream.encode():
            self._container.mux(packet)
        self._container.close()

    def __enter__(self) -> "VideoWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
