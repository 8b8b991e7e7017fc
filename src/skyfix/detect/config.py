"""Detection settings: one validated dataclass, loadable from TOML.

A ``detect.toml`` holds the keys of :class:`DetectConfig` at top level (or under a
``[detect]`` table), plus optional per-site exclusion polygons::

    mode = "lag"             # "diff" | "lag" | "background"
    k_sigma = 5.0
    min_threshold = 10
    elevation_min_deg = 0.0

    [masks]                  # per site: polygons in pixels [[u, v], ...] that are ignored
    A = [[[0, 700], [300, 700], [300, 960], [0, 960]]]

Thresholds adapt to the video: the binarization threshold of the difference image is
``max(min_threshold, k_sigma * sigma)``, where ``sigma`` is the robust (MAD) noise sigma of
the difference image inside the mask, re-estimated every ``noise_update_frames`` frames.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields, replace
from pathlib import Path

from skyfix.errors import ConfigError

__all__ = ["DetectConfig", "MODES"]

MODES = ("diff", "lag", "background")


# the frame rate that the frame-counted time constants (hold_frames, static_frames,
# clutter_frames) are counted at; see DetectConfig.at_frame_rate
REF_FPS = 30.0


@dataclass(frozen=True)
class DetectConfig:
    """Settings of the moving-object detector (defaults work on the simulator and real skies).

    Attributes
    ----------
    mode : "diff" (paper: consecutive frames), "lag" (default; difference against the frame
        ``lag_frames`` back: catches sub-pixel-per-frame motion of distant aircraft at the
        same cost), or "background" (running-average background, ``background_alpha``).
        Chosen on simulator figures (BENCHMARKS.md, "## detect").
    lag_frames : frames back for mode "lag" (>= 1; 1 equals "diff").
    long_lag_frames : mode "lag": a second, longer lag (0: off; else > ``lag_frames``), for
        objects too slow for ``lag_frames`` (a distant aircraft flying head-on, an airliner
        a few km away: a few hundredths of a pixel per frame). Every frame is also
        differenced against the frame this many back, but only its changed pixels where the
        short lag saw no change, in cells the short lag has not changed recently (not a
        swaying tree, not the ghost of a fast object), in small boxes (<= 4 x
        ``hold_max_area_px``), at most ``long_lag_max_blobs`` of them, are measured; an
        object found there must be small (<= ``hold_max_area_px``). With
        ``warmup_backfill`` the first ``long_lag_frames`` frames are kept (not
        ``lag_frames``) and differenced against the frames ``lag_frames`` and
        ``long_lag_frames`` ahead (memory: that many decoded frames, ~1.4 MB each at
        960x960; their luma planes are not copied).
    long_lag_max_blobs : at most this many long-lag boxes are measured per frame (the
        largest first): bounds the cost on a cloudy sky.
    warmup_backfill : "lag" and "diff": the first ``lag_frames`` frames of a video (no
        reference that far back yet) are differenced against the frame ``lag_frames`` ahead
        instead, when it arrives (their rows come out a second late; constant memory).
    background_alpha : weight of the newest frame in the running average (0-1).
    diff_scale : 1 or 2: difference and threshold on frames box-averaged 2x2 (default 2:
        4x less work and 2x less pixel noise; a moving object of >= 2 px keeps its contrast).
        Barycentres are always measured at full resolution.
    k_sigma : threshold in robust noise sigmas of the difference image.
    min_threshold : lowest binarization threshold, grey levels (H.264 removes most noise, so
        the MAD sigma is often < 1 on a clear sky; 10 keeps drifting cloud edges out in "lag"
        mode; 6 finds more of a far aircraft).
    noise_update_frames : re-estimate the noise sigma every this many frames.
    exposure_tolerance : auto-exposure compensation: when the mean level inside the mask of
        the current frame and of the reference differ by more than this fraction, the
        reference is scaled by their ratio before differencing (0: off).
    object_k_sigma : a pixel belongs to the object in the current frame when it differs from
        the local sky (fitted on the box border) by more than this many local noise sigmas
        (and at least ``min_threshold / 2`` grey levels); the barycentre is weighted by that
        contrast, which removes the ghost of the previous position from the centroid.
    join_px : changed pixels in the same or touching cells of this size form one blob (the
        paper's dilation joining fragments; pixels up to ~2 join_px apart are joined).
    min_diff_px : a blob needs at least this many above-threshold difference pixels (drops
        isolated compression-noise pixels before any per-blob work).
    hold_frames : an object found by the difference that then stops changing (sub-pixel
        motion, e.g. an aircraft flying toward the camera) is re-measured in the current
        frame around its last box for up to this many frames (0: off). This,
        ``static_frames`` and ``clutter_frames`` are frames at 30 frames/s: faster video
        gets the same seconds (:meth:`at_frame_rate`).
    hold_max_area_px : only objects up to this area are held.
    hold_min_hits : only objects the difference found in at least this many frames (counting
        through holds) are held: a one-off change (cloud texture) is not.
    static_px, static_frames : a held place measured within ``static_px`` pixels of one
        position for ``static_frames`` frames is static clutter (a flickering skyline corner
        stays within 0.1 px for seconds; the simulator's head-on jet at 930-1000 m, the
        slowest aircraft there is, leaves 0.5 px within 10 frames) and is no longer held
        (0 frames: off). The difference's own detections there are still reported.
    static_gap_px : an object larger than ``hold_max_area_px`` keeps only its pixels within
        this distance (full-resolution px) of a changed pixel of the difference: a static
        dark structure inside the sky mask (a building or mast above the skyline) that a wing
        touches is not part of it (on a 10 s atsugi at 1280 px, site B's roll-out centroid
        19.7 -> 3.5 px RMS, 3D 14.8 -> 2.6 m). 0 = off, the default for now: the departing
        pass it then keeps is placed with an along-track bias by fusion (demo 3D within
        500 m 0.85 -> 1.71 m; BENCHMARKS.md `## locate`, "Wing over a building"). 2 is the
        measured value to use where buildings stand in the sky mask.
    stabilize : measure the camera's small turn in every frame from the static scene ring
        (mount shake: a pole or tripod in the wind; :mod:`skyfix.detect.stabilize`) and move
        each detection to the camera's mean pose (``u_px``, ``v_px``, the ray; the image
        centroid is ``u_px - shake_du_px``). A chunk of frames whose corrections are under
        ``stabilize_min_px`` RMS (px; a still camera measures ~0.015 px of noise) is left
        as it is: a still camera's detections are not moved by the estimator's noise.
        ``stabilize_resample`` (off): a camera seen to shake in the video's first 0.5 s
        also has every frame resampled (bicubic) into the first frame's pose before
        detection, so that the differences do not light up the scene's edges (~4 ms a
        frame at 960 x 960). On six shaking atsugi surveys it restored the far approach
        (clear recall at 500-1000 m 68-75 -> 97-100 % at 0.15 deg) and precision, but
        its 3D error within 500 m was larger than moving the detections alone on 5 of
        the 6 (BENCHMARKS.md "Mount shake"): off by default.
    structure_cut : ``lag`` mode with ``long_lag_frames``: an object larger than
        ``hold_max_area_px`` outside static clutter loses the static structure joined to it
        (a tree block or roof the aircraft passes): its work pixels that look the same in the
        current frame and both lag references (within the object threshold) while those
        differ from the sky plane, in pieces that reach the ROI's border or the mask; then
        what the cut left of the same structure (a swaying crown the references held). Where
        the cut leaves crumbs (its largest piece under 5 % of the object: a jet mostly hidden
        behind a tree block) nothing is measured; where what is left lies mostly where both
        references held non-sky (a hovering helicopter is static too) the object stays as
        it was. True, the default since 2026-12-13: ten atsugi seeds' mean 3D within 500 m
        0.81 -> 0.56 m, seed 1's recall within 250-500 m 95 -> 100 % (BENCHMARKS.md
        `## detect`, "Structure cut on by default").
    clutter_frames : static-clutter map: per ``join_px`` cell of the image, a count of the
        frames in which the difference changed there, decaying with this time constant
        (frames; 0: off). A cell that changed in more than ``clutter_fraction`` of the
        frames (of the last ~``clutter_frames``; known from ``clutter_frames / 5`` frames
        on) is static clutter (a swaying tree): a changed region there whose object the ROI
        border cuts is not searched again wider (it is measured as the ROI shows it).
    clutter_fraction : see ``clutter_frames`` (0-1).
    clutter_suppress : a changed region of more than ``hold_max_area_px`` changed work
        pixels with at least half of them in static-clutter cells (a swaying tree) is not
        measured, nor are the mostly-clutter regions inside its box; its changed pixels
        outside clutter cells (an aircraft or a bird passing the tree) are measured as
        regions of their own. Smaller regions (a distant aircraft, even where its cells
        reached the clutter limit) are always measured. False: measure every region.
    min_area_px, max_area_px : blob area limits (pixels of the object in the current frame).
        ``max_area_px`` is for a lens of 4.807 px/deg at the centre (960 px, 180 deg); a
        sharper lens gets it times (its px/deg / 4.807)^2, the same solid angle.
    elevation_min_deg : ignore pixels below this elevation (horizon, ground clutter).
    lens_margin_px : ignore a band this wide inside the lens circle's rim.
    max_blobs_per_frame : a frame with more changed regions (a codec keyframe's new quantization
        pattern, an exposure jump, rain) is binarized again at a raised threshold (1.5-4 x,
        ``overload_frames`` in done.json); skipped and counted (``skipped_frames``) when no
        threshold brings it under this.
    crop_margin : crops are the bbox grown by this fraction on each side...
    crop_min_px : ...and at least this many pixels on a side.
    crop_max_px : crops larger than this (a tree, an aircraft overhead) are scaled down to it.
    png_compression : PNG compression level of the crops (0-9).
    chunk_frames : rows are written to Parquet every this many frames (constant memory).
    masks : per site, a tuple of exclusion polygons, each a tuple of (u_px, v_px).
    """

    mode: str = "lag"
    lag_frames: int = 30
    long_lag_frames: int = 90
    long_lag_max_blobs: int = 8
    warmup_backfill: bool = True
    background_alpha: float = 0.05
    diff_scale: int = 2
    k_sigma: float = 5.0
    min_threshold: float = 10.0
    noise_update_frames: int = 30
    exposure_tolerance: float = 0.015
    object_k_sigma: float = 3.0
    join_px: int = 6
    min_diff_px: int = 2
    hold_frames: int = 60
    hold_max_area_px: float = 100.0
    hold_min_hits: int = 2
    static_px: float = 0.5
    static_frames: int = 30
    static_gap_px: float = 0.0
    structure_cut: bool = True
    stabilize: bool = True
    stabilize_min_px: float = 0.05
    stabilize_resample: bool = False
    clutter_frames: int = 300
    clutter_fraction: float = 0.5
    clutter_suppress: bool = True
    min_area_px: float = 3.0
    max_area_px: float = 40000.0
    elevation_min_deg: float = 0.0
    lens_margin_px: float = 4.0
    max_blobs_per_frame: int = 300
    crop_margin: float = 0.5
    crop_min_px: int = 16
    crop_max_px: int = 128
    png_compression: int = 1
    chunk_frames: int = 300
    masks: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.validate()

    # validation in one place ------------------------------------------------------------
    def validate(self, file: str | Path | None = None) -> None:
        def num(key, lo=-math.inf, hi=math.inf, integer=False, lo_open=False):
            v = getattr(self, key)
            ok_type = isinstance(v, int) if integer else isinstance(v, (int, float))
            if isinstance(v, bool) or not ok_type or not math.isfinite(v):
                raise ConfigError(file, key, "an integer" if integer else "a finite number", v)
            if v < lo or v > hi or (lo_open and v == lo):
                lo_s = f"({lo}" if lo_open else f"[{lo}"
                raise ConfigError(file, key, f"a number in {lo_s}, {hi}]", v)

        if self.mode not in MODES:
            raise ConfigError(file, "mode", f"one of {list(MODES)}", self.mode)
        num("lag_frames", 1, 300, integer=True)
        num("long_lag_frames", 0, 600, integer=True)
        if 0 < self.long_lag_frames <= self.lag_frames:
            raise ConfigError(file, "long_lag_frames",
                              f"0 (off) or more than lag_frames ({self.lag_frames})",
                              self.long_lag_frames)
        num("long_lag_max_blobs", 1, 10**4, integer=True)
        if not isinstance(self.warmup_backfill, bool):
            raise ConfigError(file, "warmup_backfill", "true or false", self.warmup_backfill)
        if not isinstance(self.structure_cut, bool):
            raise ConfigError(file, "structure_cut", "true or false", self.structure_cut)
        if not isinstance(self.stabilize, bool):
            raise ConfigError(file, "stabilize", "true or false", self.stabilize)
        num("stabilize_min_px", 0.0, 100.0)
        if not isinstance(self.stabilize_resample, bool):
            raise ConfigError(file, "stabilize_resample", "true or false",
                              self.stabilize_resample)
        if not isinstance(self.clutter_suppress, bool):
            raise ConfigError(file, "clutter_suppress", "true or false", self.clutter_suppress)
        num("background_alpha", 0.0, 1.0, lo_open=True)
        if self.diff_scale not in (1, 2) or isinstance(self.diff_scale, bool):
            raise ConfigError(file, "diff_scale", "1 or 2", self.diff_scale)
        num("k_sigma", 0.0, 100.0, lo_open=True)
        num("min_threshold", 1.0, 254.0)
        num("noise_update_frames", 1, 10**6, integer=True)
        num("exposure_tolerance", 0.0, 0.5)
        num("object_k_sigma", 0.0, 100.0, lo_open=True)
        num("join_px", 1, 256, integer=True)
        num("min_diff_px", 1, 10**6, integer=True)
        num("hold_frames", 0, 10**6, integer=True)
        num("hold_max_area_px", 0.0)
        num("hold_min_hits", 1, 10**6, integer=True)
        num("static_px", 0.0, 100.0)
        num("static_frames", 0, 10**6, integer=True)
        num("static_gap_px", 0.0, 64.0)
        num("clutter_frames", 0, 10**6, integer=True)
        num("clutter_fraction", 0.0, 1.0, lo_open=True)
        num("min_area_px", 0.0)
        num("max_area_px", 1.0)
        if self.max_area_px < self.min_area_px:
            raise ConfigError(file, "max_area_px", f"a number >= min_area_px ({self.min_area_px})",
                              self.max_area_px)
        num("elevation_min_deg", -90.0, 90.0)
        num("lens_margin_px", 0.0, 1000.0)
        num("max_blobs_per_frame", 1, 10**6, integer=True)
        num("crop_margin", 0.0, 10.0)
        num("crop_min_px", 1, 4096, integer=True)
        num("crop_max_px", 16, 4096, integer=True)
        num("png_compression", 0, 9, integer=True)
        num("chunk_frames", 1, 10**6, integer=True)
        if not isinstance(self.masks, dict):
            raise ConfigError(file, "masks", "a table of site = [polygons]", self.masks)
        clean = {}
        for site, polys in self.masks.items():
            key = f"masks.{site}"
            if not isinstance(polys, (list, tuple)):
                raise ConfigError(file, key, "a list of polygons [[[u, v], ...], ...]", polys)
            out = []
            for i, poly in enumerate(polys):
                if (not isinstance(poly, (list, tuple)) or len(poly) < 3 or not all(
                        isinstance(p, (list, tuple)) and len(p) == 2
                        and all(isinstance(x, (int, float)) and not isinstance(x, bool)
                                and math.isfinite(x) for x in p) for p in poly)):
                    raise ConfigError(file, f"{key}[{i}]",
                                      "a polygon of at least 3 [u_px, v_px] points", poly)
                out.append(tuple((float(p[0]), float(p[1])) for p in poly))
            clean[str(site)] = tuple(out)
        object.__setattr__(self, "masks", clean)

    # TOML -------------------------------------------------------------------------------
    @classmethod
    def from_dict(cls, d: dict, file: str | Path | None = None) -> "DetectConfig":
        """Build from TOML keys; unknown keys are errors (typos must not pass silently)."""
        if "detect" in d and isinstance(d["detect"], dict):
            d = {**d["detect"], **{k: v for k, v in d.items() if k != "detect"}}
        names = {f.name for f in fields(cls)}
        for k in d:
            if k not in names:
                raise ConfigError(file, k, f"a known key (one of {sorted(names)})", k)
        cfg = cls.__new__(cls)
        for f in fields(cls):
            default = {} if f.name == "masks" else f.default
            object.__setattr__(cfg, f.name, d.get(f.name, default))
        cfg.validate(file)
        return cfg

    def at_frame_rate(self, fps: float) -> "DetectConfig":
        """This config for video at ``fps`` frames/s: ``hold_frames``, ``static_frames`` and
        ``clutter_frames`` count frames at ``REF_FPS`` (30); faster video gets the same
        seconds (more than 5 % faster: 29.97 and jittered 30 frames/s stamps keep them),
        slower video keeps the counts (longer in seconds, as tuned there). At 60 frames/s
        they had halved in time and the far approach was lost (clear recall at 500-1000 m
        89 %, 94 % scaled); at 20 frames/s the same seconds cost the clear-sky survey's
        precision 97.0 -> 94.2 % (BENCHMARKS.md "60 frames/s and a 1920 x 1920 camera").
        The lags stay in frames: longer lags in time at 10 frames/s were better."""
        k = float(fps) / REF_FPS if fps and math.isfinite(fps) and fps > 0 else 1.0
        if k <= 1.05:
            return self
        keys = ("hold_frames", "static_frames", "clutter_frames")
        return replace(self, **{n: (max(1, round(getattr(self, n) * k))
                                    if getattr(self, n) > 0 else 0) for n in keys})

    @classmethod
    def from_toml(cls, path: str | Path) -> "DetectConfig":
        """Load a detect.toml (see module docstring); errors name the file and key."""
        from skyfix.fsutil import load_toml

        path = Path(path)
        return cls.from_dict(load_toml(path), path)

    def to_dict(self) -> dict:
        d = {f.name: getattr(self, f.name) for f in fields(self)}
        d["masks"] = {s: [[list(p) for p in poly] for poly in polys]
                      for s, polys in self.masks.items()}
        return d
