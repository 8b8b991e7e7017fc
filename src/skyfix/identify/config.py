"""Configuration of the identify stage (dataclasses, validated in one place).

TOML (``--config identify.toml``, or an ``[identify]`` table in survey.toml)::

    method = "track"            # "track" (default: tracks + CNN votes + track features)
                                # or "paper" (boundary band + CNN + hue screening, sec. 3.3)
    model = "my_model.onnx"     # default: the shipped model
    threads = 1                 # ONNX Runtime threads
    max_votes_per_track = 48    # CNN crops per track (evenly spread along it)
    cnn_scope = "all"           # "all" or "band" (CNN only on detections inside the band)

    [tracker]                   # skyfix.identify.track.TrackerConfig fields
    sigma_meas_deg = 0.25

    [decision]                  # DecisionConfig fields
    min_duration_s = 1.0

    [confirm]                   # ConfirmConfig fields (below; skyfix.identify.confirm): a track
    min_speed_mps = 30.0        # another site's rays meet as an aircraft is one
    enabled = true

    [hue]                       # the paper's screening
    threshold = 0.85
    window_s = 2.0
    bins = 32

    [band]                      # for every site (the paper's +-2 deg boundary band) ...
    elevation_deg = 30.0        # ... an elevation circle, or
    # line = [[az1, el1], [az2, el2]]   a great-circle arc on the sky
    half_width_deg = 2.0

    [sites.A.band]              # per-site band (overrides [band])
    line = [[150.0, 5.0], [210.0, 5.0]]
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from pathlib import Path

from skyfix.fsutil import load_toml
from skyfix.errors import ConfigError
from skyfix.identify.screen import BoundaryBand
from skyfix.identify.track import TrackerConfig

__all__ = ["IdentifyConfig", "DecisionConfig", "HueConfig", "ConfirmConfig",
           "load_identify_config"]


def _positive(v, file, key, *, allow_zero=False, integer=False):
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) \
            or (v < 0 if allow_zero else v <= 0):
        raise ConfigError(file, key, "a non-negative number" if allow_zero else
                          "a positive number", v)
    if integer and int(v) != v:
        raise ConfigError(file, key, "an integer", v)
    return int(v) if integer else float(v)


@dataclass(frozen=True)
class DecisionConfig:
    """Track-level decision: class from CNN votes plus track features.

    ``z = prior_logit + w_cnn * mean(logit p - logit p_zero) * min(1, n_votes / full_votes)
    (p_zero: ``cnn_reference_prob`` (0.4) for blobs from ``small_blob_px`` up,
    ``cnn_dot_reference_prob`` (0.25) up to ``cnn_full_size_px``, logit-linear in between;
    0 = the model's own ``skyfix:threshold``. Tuned with the shipped model on the training
    surveys: a crop threshold chosen for 99.5 % crop precision is set by sub-pixel birds and
    is far too strict as a track's zero point)
    * clip((size_median_px - cnn_dot_px) / (cnn_full_size_px - cnn_dot_px), 0, 1)`` (a blob a
    few pixels wide is a dot: a bird and an aircraft look the same, so its votes count less)
    - short_penalty [duration < min_duration_s or fewer than min_detections]
    - w_gc * min(gc_cap, max(0, gc_residual_deg - gc_tolerance_deg) / gc_tolerance_deg)
    - w_speed * min(speed_cap, max(0, lengths_per_s / speed_tolerance_per_s - 1))
    - w_net * max(0, net_tolerance - net_ratio) / net_tolerance`` (the last for tracks of
    at least ``net_min_duration_s``; net_ratio: a pass moves on, a tree sways back)
    - w_slow * max(0, slow_tolerance_per_s - lengths_per_s) / slow_tolerance_per_s (a tree,
    a cloud edge or a ground object barely moves against its own size; aircraft move >= 1)
    - w_curv * min(curv_cap, max(0, ln(curvature_deg_per_deg / curv_tolerance_deg_per_deg)))
    (a straight flight projects onto a great circle: no turning; a bird wheels, a tree's
    blob jitters in place)
    - w_jitter * min(jitter_cap, max(0, size_jitter - jitter_tolerance) / jitter_tolerance)
    (size_jitter: spread of ln blob area about its 0.5 s running median; a flapping bird
    pulses, an aircraft grows or shrinks smoothly)
    - w_dot * max(0, 1 - size_median_px / cnn_full_size_px) * max(0, 1 - duration_s /
    dot_duration_s) (a dot has no appearance evidence: only a long steady track says aircraft)
    - w_fraction * max(0, fraction_tolerance - detection_fraction) / fraction_tolerance (a
    small bird near the detection limit flickers; an aircraft is seen in nearly every frame)
    - w_climb * min(climb_cap, max(0, elevation_lengths_per_s - speed_tolerance_per_s *
    sin(max_elevation) - climb_tolerance_per_s * cos(min_elevation)) / climb_tolerance_per_s)
    (elevation_lengths_per_s: net elevation change / duration / blob size; level flight at
    v body lengths/s moves v sin(el) lengths/s in elevation, a climb or descent of w
    lengths/s adds w cos(el): a dot diving straight down the low sky is a bird)
    (the last three only for tracks of blobs up to ``small_blob_px``: on large blobs frame
    differencing itself splits and merges the silhouette, which drives them)
    - w_wobble * max(0, 1 - size_median_px / cnn_full_size_px) * min(wobble_cap, max(0,
    wobble_px - tol) / tol), tol = wobble_tolerance_px + wobble_size_fraction *
    size_median_px (wobble_px: RMS residual of the track's directions about a quadratic in
    time over 4 s windows, pixels; a steady flight is smooth to centroid noise, a bird
    changes heading and speed within a second; only for dots, whose centroid is their
    direction: a dot has no appearance evidence, so its motion must carry the decision);
    confidence = sigmoid(confidence_slope * z) (slope fitted on simulator tracks).
    (lengths_per_s: body lengths per second, range-free: aircraft ~1-4, birds 5-30);
    aircraft when z >= 0.
    Untracked detections are aircraft when their own CNN probability >=
    ``untracked_min_prob`` (1, the default: never by the CNN alone, which calls birds
    aircraft; only on an aircraft track's gated path).

    Gated path (``extend_*``): the class of an aircraft track is given to every other
    detection (in another track, a part, or untracked) whose blob contains the track's
    direction at that frame: inside the track's span its direction interpolated between
    its own detections; beyond its ends (up to ``extend_s``) its direction extrapolated at
    the rate fitted over its last/first ``extend_fit_s``, within a radius
    ``extend_sigma_deg + extend_rate_fraction * rate * dt + extend_accel_deg_s2 * dt^2 / 2``
    (the growth at most ``extend_max_deg``; beyond it the extrapolation stops) plus half the
    track's blob size; the extrapolation stops after ``extend_coast_s`` without such a
    detection, and where another of the aircraft tracks is present. ``extend_s = 0`` turns it off.
    With ``extend_max_size_ratio > 0`` a blob is claimed only when its angular size and the
    track's (interpolated, or its smallest over the fit window beyond the ends) differ by at
    most that factor, sizes below ``extend_size_floor_deg`` counting as that (the tracker's
    size gate: a 2 px bird is no part of a 250 px aircraft).

    Merged blobs (``merged_*``): after the gated path, a detection of an aircraft track (or
    a part) whose area exceeds ``merged_area_ratio`` times the lower quartile of the track's
    own detection areas within ``merged_window_s`` (at least 5 of them) is the aircraft
    merged with clutter: it leaves the track (track_id and part_of_track -1) as "other"
    (an aircraft's image grows as 1 / range^2, a few times over 1.5 s even on a close pass;
    a merge adds a tree's or a cloud edge's area at once). ``merged_area_ratio = 0``: off.

    Merged with structure (``structure_*``; ``run.structure_merges``): a detection labelled
    aircraft whose area exceeds ``structure_area_ratio`` (2) times the lower quartile of an
    aircraft track's own areas within ``merged_window_s``, whose direction lies off that
    track's path (fitted over ``structure_fit_s`` on its not-enlarged detections) by more
    than ``structure_offset_fraction`` (0.35) of its blob size plus ``structure_offset_px``,
    yet holds the aircraft, and that begins (or ends) with such a jump in area against the
    track's nearest own blob within ``structure_step_s`` (a close pass grows smoothly), is
    the aircraft merged with a tree or a building: it leaves the track as "other". Another
    aircraft track inside the track's span that moved less than ``structure_anchor_ratio``
    of it (anchored to the structure) is tested the same way; a track at least half of
    whose detections are such merges goes whole. ``structure_area_ratio = 0``: off.

    Lag ghosts (``ghost_*``; ``run.lag_ghosts``): an aircraft track lasting at most
    ``ghost_duration_ratio`` of another's whose detections (at least
    ``ghost_path_fraction_min`` of them) lie within ``ghost_path_fraction`` of the other's
    blob size of where it was ``ghost_min_delay_s`` to ``ghost_max_delay_s`` before is the
    frame-difference ghost of that aircraft (the object in detect's reference frame): class
    other. ``ghost_max_delay_s = 0``: off.

    A still piece cut off a moving track (``[tracker] stop_min_s``; ``still_piece`` in the
    track features) scores ``w_still`` less (0 = off): it is the static clutter the
    aircraft merged into, whose crops may still show part of the aircraft.

    A faint extended track (median blob area at least ``faint_min_area_px``, median
    difference contrast under ``faint_contrast`` grey levels; ``faint_extended`` in the
    track features) scores ``w_faint`` less (0 = off) and is no candidate for cross-site
    confirmation: a drifting cloud's soft edge changes the lag difference by barely the
    detection threshold (detect's ``min_threshold``, 10) over hundreds of pixels, while an
    aircraft close enough to span them moves by a good part of its size between the lag
    frames and changes it by its contrast against the sky (median 22-50 grey levels on the
    tuned surveys' aircraft tracks of >= 150 px; clouds of a clear sky 10-13). Not faint: a
    track of at least ``faint_moving_min_detections`` that moves at least
    ``faint_max_lengths_per_s`` body lengths a second (an aircraft in a dark sky, whose
    contrast is that of a cloud's edge in a bright one; clouds drift at 0.02-0.6, and the
    faint fragments that seem faster last 7-15 detections).
    """

    prior_logit: float = 0.0
    w_cnn: float = 1.0
    cnn_reference_prob: float = 0.4
    cnn_dot_reference_prob: float = 0.25
    vote_clip: float = 0.02
    full_votes: int = 5
    min_duration_s: float = 1.0
    min_detections: int = 5
    short_penalty: float = 6.0
    gc_tolerance_deg: float = 2.0
    w_gc: float = 1.0
    gc_cap: float = 4.0
    speed_tolerance_per_s: float = 4.0
    w_speed: float = 2.5
    speed_cap: float = 4.0
    net_tolerance: float = 0.7
    w_net: float = 5.0
    net_min_duration_s: float = 1.0
    slow_tolerance_per_s: float = 0.5
    w_slow: float = 1.0
    curv_tolerance_deg_per_deg: float = 8.0
    w_curv: float = 2.0
    curv_cap: float = 4.0
    cnn_full_size_px: float = 8.0
    cnn_dot_px: float = 0.0
    dot_duration_s: float = 10.0
    w_dot: float = 4.0
    small_blob_px: float = 12.0
    jitter_tolerance: float = 0.2
    w_jitter: float = 2.0
    jitter_cap: float = 4.0
    fraction_tolerance: float = 0.6
    w_fraction: float = 4.0
    climb_tolerance_per_s: float = 2.0
    w_climb: float = 4.0
    climb_cap: float = 4.0
    confidence_slope: float = 1.5
    untracked_min_prob: float = 1.0
    extend_s: float = 3.0
    extend_coast_s: float = 0.5
    extend_fit_s: float = 1.0
    extend_rate_fraction: float = 0.15
    extend_accel_deg_s2: float = 2.0
    extend_sigma_deg: float = 0.75
    extend_max_deg: float = 3.0
    extend_max_size_ratio: float = 30.0
    extend_size_floor_deg: float = 1.0
    w_still: float = 8.0
    faint_min_area_px: float = 150.0
    faint_contrast: float = 16.0
    faint_max_lengths_per_s: float = 1.0
    faint_moving_min_detections: int = 30
    w_faint: float = 8.0
    wobble_tolerance_px: float = 0.2
    wobble_size_fraction: float = 0.1
    w_wobble: float = 2.0
    wobble_cap: float = 4.0
    merged_area_ratio: float = 16.0
    merged_window_s: float = 1.5
    structure_area_ratio: float = 2.0
    structure_offset_fraction: float = 0.35
    structure_offset_px: float = 2.0
    structure_fit_s: float = 1.0
    structure_anchor_ratio: float = 0.75
    structure_step_s: float = 0.25
    ghost_max_delay_s: float = 3.5
    ghost_min_delay_s: float = 0.2
    ghost_path_fraction: float = 0.35
    ghost_path_fraction_min: float = 0.8
    ghost_duration_ratio: float = 0.5

    @classmethod
    def from_dict(cls, d: dict, file=None, where="decision") -> "DecisionConfig":
        known = {f.name: f for f in fields(cls)}
        kw = {}
        for k, v in d.items():
            if k not in known:
                raise ConfigError(file, f"{where}.{k}", f"one of {sorted(known)}", k)
            if k == "prior_logit":
                if isinstance(v, bool) or not isinstance(v, (int, float)):
                    raise ConfigError(file, f"{where}.{k}", "a number", v)
                kw[k] = float(v)
            elif k in ("cnn_reference_prob", "cnn_dot_reference_prob"):
                if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0 <= v < 1:
                    raise ConfigError(file, f"{where}.{k}",
                                      "a probability in [0, 1) (0: the model's threshold)", v)
                kw[k] = float(v)
            else:
                kw[k] = _positive(v, file, f"{where}.{k}", allow_zero=True,
                                  integer=known[k].type in ("int", int))
        return cls(**kw)


@dataclass(frozen=True)
class HueConfig:
    """The paper's hue screening: correlation threshold, time window, histogram bins."""

    threshold: float = 0.85
    window_s: float = 2.0
    bins: int = 32

    @classmethod
    def from_dict(cls, d: dict, file=None, where="hue") -> "HueConfig":
        kw = {}
        for k, v in d.items():
            if k == "threshold":
                if isinstance(v, bool) or not isinstance(v, (int, float)) or not -1 <= v <= 1:
                    raise ConfigError(file, f"{where}.threshold", "a number in [-1, 1]", v)
                kw[k] = float(v)
            elif k == "window_s":
                kw[k] = _positive(v, file, f"{where}.window_s")
            elif k == "bins":
                kw[k] = _positive(v, file, f"{where}.bins", integer=True)
            else:
                raise ConfigError(file, f"{where}.{k}", "one of bins, threshold, window_s", k)
        return cls(**kw)


@dataclass(frozen=True)
class ConfirmConfig:
    """Cross-site confirmation (:mod:`skyfix.identify.confirm`). ``enabled = false`` turns it
    off."""

    enabled: bool = True
    min_detections: int = 30
    min_straightness: float = 0.8
    # the speed route needs both tracks at least this straight: a fast object cannot double
    # back within seconds (a bird's flitting track, 0.2, meeting a treeline tail's)
    min_fast_straightness: float = 0.4
    min_overlap_s: float = 2.0
    max_epochs: int = 200
    max_residual_deg: float = 0.3
    clock_tolerance_s: float = 0.05
    min_consistent_fraction: float = 0.8
    min_convergence_deg: float = 2.0
    min_height_m: float = 30.0
    min_speed_mps: float = 30.0
    max_speed_mps: float = 350.0
    min_size_m: float = 4.0
    # the hover route: two "other" tracks, straight or not, met for at least hover_min_s at
    # a height from hover_min_height_m (above trees and roofs, which two sites can also see
    # as one still object) to hover_max_height_m (below the clouds), at most
    # hover_max_speed_mps (a bird flies at 10-20) and at least hover_min_size_m across: a
    # hovering helicopter (hover_min_s = 0: off)
    hover_min_s: float = 5.0
    hover_min_height_m: float = 50.0
    hover_max_height_m: float = 600.0
    hover_max_speed_mps: float = 5.0
    hover_min_size_m: float = 2.0
    min_cnn_prob: float = 0.5
    # an aircraft track decided with a confidence under this that no other site's track
    # meets as one object with an aircraft's physics becomes "other" (0: off)
    weak_confidence: float = 0.6

    @classmethod
    def from_dict(cls, d: dict, file=None, where: str = "confirm") -> "ConfirmConfig":
        known = {f.name: f for f in fields(cls)}
        kw = {}
        for k, v in d.items():
            key = f"{where}.{k}"
            if k not in known:
                raise ConfigError(file, key, f"one of {sorted(known)}", k)
            if k == "enabled":
                if not isinstance(v, bool):
                    raise ConfigError(file, key, "true or false", v)
                kw[k] = v
            elif k in ("min_straightness", "min_fast_straightness", "min_consistent_fraction",
                       "min_cnn_prob", "weak_confidence"):
                if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0 <= v <= 1:
                    raise ConfigError(file, key, "a fraction in [0, 1]", v)
                kw[k] = float(v)
            else:
                kw[k] = _positive(v, file, key, allow_zero=True,
                                  integer=known[k].type in ("int", int))
        return cls(**kw)


@dataclass(frozen=True)
class IdentifyConfig:
    """Everything the identify stage can be told (see module docstring)."""

    method: str = "track"
    model: Path | None = None
    threads: int = 1
    max_votes_per_track: int = 48
    cnn_scope: str = "all"
    tracker: TrackerConfig = field(default_factory=TrackerConfig)
    decision: DecisionConfig = field(default_factory=DecisionConfig)
    hue: HueConfig = field(default_factory=HueConfig)
    confirm: ConfirmConfig = field(default_factory=ConfirmConfig)
    band: BoundaryBand | None = None
    site_bands: dict = field(default_factory=dict)

    def band_for(self, site: str) -> BoundaryBand | None:
        return self.site_bands.get(site, self.band)

    @classmethod
    def from_dict(cls, d: dict, file=None, where: str = "") -> "IdentifyConfig":
        pre = f"{where}." if where else ""
        kw: dict = {}
        for k, v in d.items():
            key = pre + k
            if k == "method":
                if v not in ("track", "paper"):
                    raise ConfigError(file, key, "'track' or 'paper'", v)
                kw[k] = v
            elif k == "cnn_scope":
                if v not in ("all", "band"):
                    raise ConfigError(file, key, "'all' or 'band'", v)
                kw[k] = v
            elif k == "model":
                if not isinstance(v, str):
                    raise ConfigError(file, key, "a path to an .onnx file", v)
                p = Path(v)
                if not p.is_absolute() and file is not None:
                    p = Path(file).parent / p
                kw[k] = p
            elif k in ("threads", "max_votes_per_track"):
                kw[k] = _positive(v, file, key, integer=True)
            elif k == "tracker":
                kw[k] = _table(TrackerConfig.from_dict, v, file, key)
            elif k == "decision":
                kw[k] = _table(DecisionConfig.from_dict, v, file, key)
            elif k == "hue":
                kw[k] = _table(HueConfig.from_dict, v, file, key)
            elif k == "confirm":
                kw[k] = _table(ConfirmConfig.from_dict, v, file, key)
            elif k == "band":
                kw[k] = _table(BoundaryBand.from_dict, v, file, key)
            elif k == "sites":
                if not isinstance(v, dict):
                    raise ConfigError(file, key, "a table [sites.<name>.band]", v)
                bands = {}
                for site, sv in v.items():
                    if not isinstance(sv, dict) or set(sv) - {"band"}:
                        raise ConfigError(file, f"{key}.{site}", "a table with only 'band'", sv)
                    if "band" in sv:
                        bands[site] = _table(BoundaryBand.from_dict, sv["band"], file,
                                             f"{key}.{site}.band")
                kw["site_bands"] = bands
            else:
                raise ConfigError(file, key, "one of method, model, threads, "
                                  "max_votes_per_track, cnn_scope, tracker, decision, hue, "
                                  "confirm, band, sites", k)
        if kw.get("cnn_scope") == "band" and "band" not in kw and not kw.get("site_bands"):
            raise ConfigError(file, pre + "cnn_scope", "a [band] table when cnn_scope = 'band'")
        return cls(**kw)


def _table(fn, v, file, key):
    if not isinstance(v, dict):
        raise ConfigError(file, key, "a table", v)
    return fn(v, file, key)


def load_identify_config(path: str | Path) -> IdentifyConfig:
    """Read an identify TOML file (or a survey.toml's ``[identify]`` table)."""
    path = Path(path)
    doc = load_toml(path)
    if "identify" in doc and isinstance(doc["identify"], dict) and "origin" in doc:
        return IdentifyConfig.from_dict(doc["identify"], path, "identify")
    return IdentifyConfig.from_dict(doc, path)
