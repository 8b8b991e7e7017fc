"""Detection over one video: streaming, constant memory, angles, crops, bad-input handling."""

from __future__ import annotations

import functools

import logging
import math
from dataclasses import asdict, dataclass, field
from typing import Callable, Iterator

import cv2
import numpy as np
import pandas as pd
import pyarrow as pa

from skyfix.camera import Camera
from skyfix.detect.config import DetectConfig
from skyfix.detect.core import REF_PX_PER_DEG, FrameDetector
from skyfix.detect.lens_circle import LensCircle
from skyfix.detect.stabilize import VideoStabilization
from skyfix.errors import DataError, SkyfixError, VideoError
from skyfix.frames import unit_enu_to_az_el
from skyfix.survey import VideoSegment

log = logging.getLogger(__name__)

__all__ = ["DETECTION_SCHEMA", "VideoStatus", "DetectionError", "build_mask",
           "iter_video_detections",
           "detect_video", "DET_ID_STRIDE"]

DET_ID_STRIDE = 10_000_000
STABILIZE_MEAN_S = 60.0  # rows of a stabilized video wait for this many seconds of frames

DETECTION_SCHEMA = pa.schema([
    ("site", pa.string()), ("video", pa.string()), ("frame_index", pa.int64()),
    ("t_unix_s", pa.float64()), ("det_id", pa.int64()),
    ("u_px", pa.float64()), ("v_px", pa.float64()),
    ("bbox_x_px", pa.int32()), ("bbox_y_px", pa.int32()),
    ("bbox_w_px", pa.int32()), ("bbox_h_px", pa.int32()),
    ("area_px", pa.float64()), ("contrast", pa.float64()),
    ("occluded_frac", pa.float32()),
    ("shake_du_px", pa.float32()), ("shake_dv_px", pa.float32()),
    ("azimuth_deg", pa.float64()), ("elevation_deg", pa.float64()),
    ("ray_e", pa.float64()), ("ray_n", pa.float64()), ("ray_u", pa.float64()),
    ("crop_png", pa.binary()),
])


class DetectionError(DataError):
    """A video could not be fully detected; the message names the file and frame."""

    def __init__(self, message: str):
        SkyfixError.__init__(self, message)
        self.file = None
        self.line = None


@dataclass
class VideoStatus:
    """What happened while detecting one video (written to its .done.json)."""

    video: str
    frames_expected: int = 0
    frames_decoded: int = 0
    decode_errors: list = field(default_factory=list)  # [[frame_index, message], ...]
    skipped_frames: int = 0  # frames with too many changed regions at every threshold tried
    overload_frames: int = 0  # frames binarized at a raised threshold (too many regions)
    exposure_frames: int = 0  # frames whose reference was scaled for an exposure change
    clutter_regions: int = 0  # changed regions not measured as static clutter (trees)
    stabilize_points: int = 0  # scene corners followed for mount shake (0: not stabilized)
    stabilized_frames: int = 0  # frames whose turn was measured
    warped_frames: int = 0  # frames resampled into the first frame's pose before detection
    shaking: bool = False  # the camera was seen to shake: its detections were moved
    shake_rms_deg: list | None = None  # RMS of the measured turn, per axis (x, y, z), deg
    shake_noise_deg: list | None = None  # median 1-sigma of a frame's measured turn, deg
    n_detections: int = 0
    complete: bool = False
    error: str | None = None
    noise_sigma: float | None = None
    threshold: float | None = None

    def to_dict(self) -> dict:
        return asdict(self)


def lens_px_per_deg(camera: Camera) -> float:
    """The lens's radial resolution at the image centre, px per degree."""
    return float(camera.lens.radial_scale_px_per_rad(0.0)) * math.pi / 180.0


def _inside_circle(shape: tuple[int, int], circle: LensCircle, margin_px: float) -> np.ndarray:
    """(H, W) bool: within the found lens circle shrunk by ``margin_px``."""
    H, W = shape
    v, u = np.ogrid[0:H, 0:W]
    rr = circle.radius_px - margin_px
    return (u - circle.cx_px) ** 2 + (v - circle.cy_px) ** 2 <= rr * rr


def _lens_mask(camera: Camera, circle: LensCircle | None) -> np.ndarray | None:
    """255 inside the found lens circle (less 4 px), None when no circle was found."""
    if circle is None:
        return None
    inside = _inside_circle((camera.height_px, camera.width_px), circle, 4.0)
    return np.where(inside, 255, 0).astype(np.uint8)


def build_mask(camera: Camera, config: DetectConfig, site: str,
               circle: LensCircle | None = None) -> np.ndarray:
    """uint8 (H, W) mask, 255 where detections are allowed.

    Inside the lens circle shrunk by ``lens_margin_px`` (or, without a found circle, where the
    lens model's theta <= max_theta_deg), above ``elevation_min_deg`` (through the camera
    model with orientation), outside the site's polygons.
    """
    H, W = camera.height_px, camera.width_px
    step = 4
    vs = np.arange(0, H, step) + (step - 1) / 2
    us = np.arange(0, W, step) + (step - 1) / 2
    uu, vv = np.meshgrid(us, vs)
    d_cam = camera.lens.pixel_to_ray(uu, vv)
    theta_deg = np.degrees(np.arctan2(np.hypot(d_cam[..., 0], d_cam[..., 1]), d_cam[..., 2]))
    el_deg = np.degrees(unit_enu_to_az_el(d_cam @ camera.R_enu_cam.T)[1])
    ok = (el_deg >= config.elevation_min_deg) & (theta_deg <= camera.lens.max_theta_deg)
    small = np.where(ok, 255, 0).astype(np.uint8)
    mask = cv2.resize(small, (W, H), interpolation=cv2.INTER_NEAREST)
    if circle is not None:
        mask[~_inside_circle((H, W), circle, config.lens_margin_px)] = 0
    elif config.lens_margin_px > 0:
        k = int(math.ceil(config.lens_margin_px))
        mask = cv2.erode(mask, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * k + 1, 2 * k + 1)),
                         borderType=cv2.BORDER_CONSTANT, borderValue=0)
    for poly in config.masks.get(site, ()):
        cv2.fillPoly(mask, [np.round(np.asarray(poly)).astype(np.int32)], 0)
    return mask


@functools.lru_cache(maxsize=None)
def _png_params(png_compression: int) -> tuple[int, ...]:
    """imencode parameters of the crops: zlib level ``png_compression`` with the PNG "sub"
    filter and zlib's run-length strategy (lossless; 0.64x the time of OpenCV's default
    adaptive filter at 1.1x the bytes, BENCHMARKS.md "## detect"); cached per level."""
    p = [cv2.IMWRITE_PNG_COMPRESSION, png_compression]
    if png_compression > 0:
        p += [cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_RLE]
        if hasattr(cv2, "IMWRITE_PNG_FILTER"):  # OpenCV >= 4.11
            p += [cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_SUB]
    return tuple(p)


def _crop_png(frame, x: int, y: int, w: int, h: int, config: DetectConfig) -> bytes:
    """PNG bytes of the BGR crop: bbox grown by crop_margin per side, >= crop_min_px a side."""
    m = config.crop_margin
    cw = max(config.crop_min_px, int(math.ceil(w * (1 + 2 * m))))
    ch = max(config.crop_min_px, int(math.ceil(h * (1 + 2 * m))))
    cx, cy = x + w / 2.0, y + h / 2.0
    x0, y0 = int(round(cx - cw / 2.0)), int(round(cy - ch / 2.0))
    crop = frame.crop_bgr(x0, y0, cw, ch)
    if crop.size == 0:
        return b""
    big = max(crop.shape[:2])
    if big > config.crop_max_px:  # a tree or a close aircraft: keep the PNG small and fast
        f = config.crop_max_px / big
        size = (max(1, round(crop.shape[1] * f)), max(1, round(crop.shape[0] * f)))
        # halve with pyrDown (low-passed) while more than 2x too large, then bilinear: the
        # same anti-aliasing as INTER_AREA at a tenth of its cost for non-integer factors
        while crop.shape[0] >= 2 * size[1] and crop.shape[1] >= 2 * size[0]:
            crop = cv2.pyrDown(crop)
        crop = cv2.resize(crop, size, interpolation=cv2.INTER_LINEAR)
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(crop),
                           _png_params(config.png_compression))
    return buf.tobytes() if ok else b""


class _Rows:
    def __init__(self) -> None:
        self.clear()

    def clear(self) -> None:
        self.frame_index, self.t, self.u, self.v = [], [], [], []
        self.bx, self.by, self.bw, self.bh = [], [], [], []
        self.area, self.contrast, self.png = [], [], []
        self.occ = []

    def __len__(self) -> int:
        return len(self.u)


def _add_rows(rows: _Rows, index: int, t_unix_s: float, frame, blobs, config) -> None:
    for b in blobs:
        rows.frame_index.append(index)
        rows.t.append(t_unix_s)
        rows.u.append(b.u_px)
        rows.v.append(b.v_px)
        rows.bx.append(b.x)
        rows.by.append(b.y)
        rows.bw.append(b.w)
        rows.bh.append(b.h)
        rows.area.append(b.area_px)
        rows.contrast.append(b.contrast)
        rows.occ.append(b.occluded_frac)
        rows.png.append(_crop_png(frame, b.x, b.y, b.w, b.h, config))


def _table(rows: _Rows, site: str, video: str, camera: Camera, first_id: int,
           stab: VideoStabilization | None = None) -> pa.Table:
    """Arrow rows of a chunk; ``stab`` moves ``u_px, v_px`` (and the rays) of a shaking
    camera's detections to its mean pose (``shake_d*_px``: the correction)."""
    n = len(rows)
    fi = np.asarray(rows.frame_index, np.int64)
    if n and np.any(fi[1:] < fi[:-1]):  # warm-up frames finished late: back in frame order
        order = np.argsort(fi, kind="stable")
        for name in ("frame_index", "t", "u", "v", "bx", "by", "bw", "bh", "area", "contrast",
                     "occ", "png"):
            col = getattr(rows, name)
            setattr(rows, name, [col[i] for i in order])
    u = np.asarray(rows.u, float)
    v = np.asarray(rows.v, float)
    du = dv = np.zeros(n)
    if stab is not None:
        u, v, du, dv = stab.correct(np.asarray(rows.frame_index, np.int64), u, v)
    if n:
        rays = camera.pixel_to_ray_enu(u, v).reshape(n, 3)
        az, el = unit_enu_to_az_el(rays)
        az_deg, el_deg = np.degrees(az), np.degrees(el)
    else:
        rays = np.empty((0, 3))
        az_deg = el_deg = np.empty(0)
    cols = {
        "site": pa.array([site] * n, pa.string()),
        "video": pa.array([video] * n, pa.string()),
        "frame_index": pa.array(rows.frame_index, pa.int64()),
        "t_unix_s": pa.array(rows.t, pa.float64()),
        "det_id": pa.array(first_id + np.arange(n, dtype=np.int64), pa.int64()),
        "u_px": pa.array(u), "v_px": pa.array(v),
        "bbox_x_px": pa.array(rows.bx, pa.int32()), "bbox_y_px": pa.array(rows.by, pa.int32()),
        "bbox_w_px": pa.array(rows.bw, pa.int32()), "bbox_h_px": pa.array(rows.bh, pa.int32()),
        "area_px": pa.array(rows.area, pa.float64()),
        "contrast": pa.array(rows.contrast, pa.float64()),
        "occluded_frac": pa.array(rows.occ, pa.float32()),
        "shake_du_px": pa.array(np.asarray(du, np.float32)),
        "shake_dv_px": pa.array(np.asarray(dv, np.float32)),
        "azimuth_deg": pa.array(az_deg), "elevation_deg": pa.array(el_deg),
        "ray_e": pa.array(rays[:, 0]), "ray_n": pa.array(rays[:, 1]), "ray_u": pa.array(rays[:, 2]),
        "crop_png": _binary_array(rows.png),
    }
    return pa.Table.from_pydict(cols, schema=DETECTION_SCHEMA)


def _binary_array(items: list[bytes]) -> pa.Array:
    """``pa.array(items, pa.binary())`` built from one joined buffer and its offsets: the
    same array at about half the cost (no per-object conversion of the PNG crops)."""
    n = len(items)
    offsets = np.zeros(n + 1, np.int64)
    np.cumsum(np.fromiter(map(len, items), np.int64, n), out=offsets[1:])
    if offsets[-1] >= 2 ** 31:  # pragma: no cover - binary's int32 offsets: pyarrow's way
        return pa.array(items, pa.binary())
    return pa.Array.from_buffers(pa.binary(), n, [None, pa.py_buffer(offsets.astype(np.int32)),
                                                  pa.py_buffer(b"".join(items))])


def iter_video_detections(segment: VideoSegment, camera: Camera, site: str,
                          config: DetectConfig | None = None, *, status: VideoStatus | None = None,
                          circle: LensCircle | None = None, video_ordinal: int = 0,
                          progress: Callable[[int], None] | None = None,
                          threads: int = 1) -> Iterator[pa.Table]:
    """Detect moving objects in one video, yielding Arrow tables of rows every chunk.

    Memory stays constant whatever the video length (one frame, the reference model and at
    most ``chunk_frames`` frames of rows). Problems do not raise: they are recorded in
    ``status`` (``complete`` False, ``error`` naming file and frame), and the rows found so
    far have been yielded. ``progress(n)`` is called with the frames done since its last call.
    """
    from skyfix.video import VideoReader

    config = config or DetectConfig()
    status = status if status is not None else VideoStatus(segment.video.name)
    cv2.setNumThreads(1)
    try:
        t_unix = segment.timestamps()
    except SkyfixError as exc:
        status.error = str(exc)
        return
    status.frames_expected = len(t_unix)
    if (camera.width_px, camera.height_px) == (0, 0):  # pragma: no cover - guarded by Camera
        raise DataError(segment.video, "camera has no image size")
    mask = build_mask(camera, config, site, circle)
    steps = np.diff(t_unix)
    if len(steps):
        config = config.at_frame_rate(1.0 / float(np.median(steps)))
    px_scale = lens_px_per_deg(camera) / REF_PX_PER_DEG
    dt_frame = float(np.median(steps)) if len(steps) else 1.0 / 30.0
    det = FrameDetector(mask, config, px_scale=px_scale)
    stab = None
    if config.stabilize:
        stab = VideoStabilization(camera, _lens_mask(camera, circle), len(t_unix),
                                  1.0 / dt_frame, px_scale, config.stabilize_min_px,
                                  config.stabilize_resample)
    rows = _Rows()
    next_id = video_ordinal * DET_ID_STRIDE
    frames_in_chunk = 0
    name = segment.video.name
    try:
        reader = VideoReader(segment.video, threads=threads)
    except VideoError as exc:
        status.error = str(exc)
        return
    try:
        if (reader.width_px, reader.height_px) != (camera.width_px, camera.height_px):
            status.error = str(DataError(
                segment.video, f"frames are {reader.width_px}x{reader.height_px} px but "
                f"camera.toml says {camera.width_px}x{camera.height_px}"))
            return
        n_err = 0
        index = -1
        try:
            for frame in reader:
                if len(reader.decode_errors) != n_err:
                    n_err = len(reader.decode_errors)
                # a packet that failed to decode is a lost frame: keep timestamps aligned
                index = frame.index + n_err
                if index >= len(t_unix):
                    status.error = str(DataError(
                        segment.frames_csv, f"has {len(t_unix)} rows but {name} has more "
                        f"frames (frame {index} has no timestamp)"))
                    break
                # the luma plane may have a row stride (line_size > width): OpenCV takes it
                # as it is, no copy; a warm-up frame keeps it uncopied (copy=False): the
                # decoded frame in the payload owns it and the decoder never reuses a
                # buffer a frame still references (a resampled one is the detector's own)
                ready = (stab.push(index, frame, frame.gray) if stab is not None
                         else [(index, frame, frame.gray)])
                for i, fr, gray in ready:
                    for (fi, fr2), blobs in det.process_delayed(gray, (i, fr), copy=False):
                        _add_rows(rows, fi, float(t_unix[fi]), fr2, blobs, config)
                status.frames_decoded = index + 1 - n_err
                frames_in_chunk += 1
                # warm-up frames still waiting for their reference: their rows come later
                # a shaking camera's mean pose is the mean over the frames so far: rows wait
                # for STABILIZE_MEAN_S of them (a 10 s mean is ~0.01 deg off at 0.05 deg)
                if (frames_in_chunk >= config.chunk_frames and not det.backfill_pending
                        and not (stab is not None and stab.is_shaking
                                 and index + 1 < STABILIZE_MEAN_S / dt_frame)):
                    if len(rows):
                        if len(rows) + next_id % DET_ID_STRIDE >= DET_ID_STRIDE:
                            raise DataError(segment.video, f"more than {DET_ID_STRIDE - 1} "
                                            "detections in one video; raise the thresholds")
                        yield _table(rows, site, name, camera, next_id, stab)
                        next_id += len(rows)
                        status.n_detections += len(rows)
                        rows.clear()
                    if progress:
                        progress(frames_in_chunk)
                    frames_in_chunk = 0
        except VideoError as exc:
            status.error = str(exc)
        status.decode_errors = [[int(i + k), str(m)] for k, (i, m) in
                                enumerate(reader.decode_errors)]
        if status.decode_errors:
            log.warning("%s: %d frame(s) failed to decode", segment.video,
                        len(status.decode_errors))
        total = status.frames_decoded + len(status.decode_errors)
        if status.error is None and total != len(t_unix):
            status.error = str(VideoError(
                segment.video, f"video ends after {total} frames but "
                f"{segment.frames_csv.name} has {len(t_unix)} rows (truncated video or "
                "wrong frames.csv)", frame=total))
    finally:
        reader.close()
        for i, fr, gray in (stab.finish() if stab is not None else []):
            for (fi, fr2), blobs in det.process_delayed(gray, (i, fr), copy=False):
                _add_rows(rows, fi, float(t_unix[fi]), fr2, blobs, config)
        for (fi, fr), blobs in det.flush_delayed():
            _add_rows(rows, fi, float(t_unix[fi]), fr, blobs, config)
        if len(rows):
            yield _table(rows, site, name, camera, next_id, stab)
            status.n_detections += len(rows)
            rows.clear()
        if progress and frames_in_chunk:
            progress(frames_in_chunk)
        status.skipped_frames = det.skipped_frames
        status.overload_frames = det.overload_frames
        status.exposure_frames = det.exposure_frames
        status.clutter_regions = det.clutter_regions
        if stab is not None:
            for k, val in stab.summary().items():
                setattr(status, k, val)
        status.noise_sigma = det.sigma
        status.threshold = det.threshold
    status.complete = status.error is None


def detect_video(segment: VideoSegment, camera: Camera, site: str,
                 config: DetectConfig | None = None, *, circle: LensCircle | None = None,
                 video_ordinal: int = 0, on_error: str = "raise") -> pd.DataFrame:
    """Detections of one video as a DataFrame (the detection table schema).

    Parameters
    ----------
    segment : the video and its frames.csv
    camera : the site's camera (with lens centre and orientation)
    site : site name (column ``site``; selects the site's polygon masks)
    config : :class:`DetectConfig` (defaults if None)
    circle : lens circle found from the video (restricts the mask to it)
    video_ordinal : the video's position in the site (det_id = ordinal * 10^7 + n)
    on_error : "raise" (DataError/VideoError) or "keep" (return the rows so far; the frame
        has ``attrs["skyfix"]`` with the status, ``complete`` False)
    """
    status = VideoStatus(segment.video.name)
    tables = list(iter_video_detections(segment, camera, site, config, status=status,
                                        circle=circle, video_ordinal=video_ordinal))
    if status.error and on_error == "raise":
        raise DetectionError(status.error)
    table = pa.concat_tables(tables) if tables else DETECTION_SCHEMA.empty_table()
    df = table.to_pandas()
    df.attrs["skyfix"] = status.to_dict()
    return df
