"""Configuration of the fuse stage (time sync, association, triangulation, smoothing).

Loaded from the optional ``[fuse]`` table of survey.toml, a dict, or built directly. Every
value is validated here, in one place; errors name the file and key.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields, replace
from pathlib import Path

from skyfix.errors import ConfigError

__all__ = ["FuseConfig"]


@dataclass(frozen=True)
class FuseConfig:
    """Parameters of :func:`skyfix.fuse.fuse_run`. Units are in the names.

    Most values are gates and limits, not tuned weights: the per-ray noise is measured from
    each track, the clock offsets from the data, the smoother's process noise by maximum
    likelihood over ``process_noise_grid``.
    """

    # which identify rows become ray tracks
    aircraft_class: str = "aircraft"
    min_confidence: float = 0.5
    min_track_detections: int = 5
    # per-ray noise: measured per track from second differences of the pixel track
    sigma_px_floor: float = 0.1
    sigma_px_default: float = 1.0
    # per-axis 1-sigma of an extended object's centroid wander, as a fraction of its blob's
    # extent (larger bbox side). Measured on simulator truth after the area-centroid
    # detection (2026-12-12, atsugi seeds 0 and 1, both sites): 5-6 % on the close pass
    # (< 100 m, 180 px blobs), ~1 % at 100-250 m, ~3 % (0.3-0.4 px) beyond; 0.08 (the
    # figure before that detection change) made sigma_m 4-10x the actual error. 0.03 ->
    # 0.02 (2026-12-13): ten atsugi seeds, four of them never used for tuning, 3D within
    # 500 m 1.07 -> 0.82 m mean, within 1000 m 1.60 -> 1.27 m; none of 12 other surveys
    # worse by more than 0.11 m; the 13-scene robustness sweep neutral (mean 1.61 -> 1.58 m,
    # MPEG-4 2.62 -> 3.01 m) (BENCHMARKS.md `## locate`, "Held-out seeds")
    sigma_size_fraction: float = 0.02
    # correlation time of that centroid wander (the smoother's weighting of it). Measured:
    # the autocorrelation of the centroid error against truth is ~0.5 at 0.33 s on the close
    # pass and 0.2-0.5 at 1 s farther out (2 s made the smoother's sigma ~2x too large)
    corr_time_s: float = 1.0
    # the centroid wander as a 3D covariance of the seen point, common to the sites (plus
    # the aspect-difference part in the rays), instead of an independent error of each ray
    wander_common: bool = True
    noise_window: int = 31
    # also the deviations from a local quadratic over this many samples (0: off): catches
    # centroid error that sticks for a few frames, which second differences miss
    noise_lowfreq_window: int = 15
    # interpolation of ray tracks onto common epochs
    max_gap_s: float = 0.35
    epoch_step_s: float | None = None
    # association
    assoc_step_s: float = 0.2
    assoc_clock_tolerance_s: float = 0.1
    assoc_gate_sigma: float = 4.0
    assoc_min_fraction: float = 0.7
    assoc_min_overlap_s: float = 1.0
    max_range_m: float = 30000.0
    # a located object both this low (above the lowest site) and this slow is a ground
    # object that identify took for an aircraft (trees, masts, parked vehicles): dropped
    ground_height_m: float = 30.0
    ground_speed_mps: float = 5.0
    # clock offsets (stamp = reference time + offset_s)
    estimate_clock_offsets: bool = True
    reference_site: str | None = None
    clock_offsets_s: dict = field(default_factory=dict)
    max_clock_offset_s: float = 0.5
    clock_max_sigma_s: float = 0.05
    clock_prior_sigma_s: float = 0.02
    # aspect-difference error of the clock fit, as a fraction of the blob's extent times
    # sin(angle between the sites' lines of sight), correlated over corr_time_s. Measured
    # on simulator truth (2026-12-12, atsugi): 0.016-0.024 (see skyfix.fuse.sync) before
    # the aspect correction; what that correction leaves is 30-45 % of it (its rendered
    # offsets against the labels', seed 1): 0.01. With aspect_model = "none" use 0.02.
    # Five atsugi seeds, 0.02 -> 0.01: mean |clock error| 3.06 -> 2.01 ms, 3D within 500 m
    # 0.81 -> 0.78 m (0.005: 0.80 m, clock 4.4 ms)
    clock_aspect_fraction: float = 0.01
    # a constant centroid offset across the track, per site and object, of
    # clock_aspect_fraction x extent x sin(angle between the sites' lines of sight) or this
    # many pixels, whichever is more: the clock's sigma_cross_s is the fit's response to it.
    # A time shift moves rays along the motion, and only its part out of the epipolar
    # planes shows, so where an aircraft flies along the baseline the clock signal is as
    # small as such an offset. Measured on simulator truth (2026-12-14, parallel_baseline
    # scenario): per-site constant cross-track offsets 0.01-0.05 px apart between the two
    # sites (RMS 0.035 px), so 0.03 px a site. Real lenses' calibration residuals are
    # larger: set it to yours
    clock_cross_floor_px: float = 0.03
    # the clock fit's own aspect term is this times clock_aspect_fraction (the rays' sigmas
    # in triangulation and the reported sigma_aspect_s keep clock_aspect_fraction): the
    # close pass, where the sites see different points of the body, weighs less in the
    # clocks than in the positions. Ten atsugi seeds (2026-12-13, the structure cut on):
    # B's clock within 2 ms 3 -> 7 of 10 (mean |error| 2.85 -> 1.87 ms, the low bias gone)
    # at 1.5, 5 at 2, 3 at 3 (now high); their positions unchanged
    clock_fit_aspect_scale: float = 1.5
    # prior scale of an object's apparent lag (the along-track offset between the centroids
    # the sites see, as a time shift), as a fraction of its extent / speed. Measured on the
    # atsugi simulations (2026-12-12, 4 surveys): 2.6-3.6 %
    lag_prior_fraction: float = 0.03
    # the group (apparent-lag) fit robust to a run of biased rays: the lag each corr_time_s
    # block of epochs implies on its own is compared with the fit's, and blocks that
    # disagree beyond their own sigma are down-weighted (Cauchy, iterated; skyfix.fuse.sync)
    lag_block_robust: bool = True
    # fit the clocks a second time without the ray samples that the triangulation rejects
    # at the first fit's offsets, where they come in runs lasting clock_refit_min_run_s
    # (skyfix.fuse.core._without_misclosed; single outliers the fit's robust loss handles)
    clock_refit_without_outliers: bool = True
    clock_refit_min_run_s: float = 0.2
    # ... unless a site of the group would lose more than this fraction of its samples
    clock_refit_max_fraction: float = 0.2
    clock_blocks: int = 10
    clock_max_epochs: int = 4000
    # extent consistency (skyfix.fuse.core.extent_consistency): a ray whose blob is larger
    # than the object's physical extent seen from the other sites allows (angular extent x
    # triangulated range, beyond ``extent_ratio_tolerance`` x it plus ``extent_tolerance_px``)
    # gets ``extent_excess_fraction`` x the excess added to its sigma (0 = off): a blob
    # merged with clutter or smeared has its centroid off by up to half the excess
    extent_excess_fraction: float = 0.5
    extent_ratio_tolerance: float = 1.5
    extent_tolerance_px: float = 2.0
    # ... and a ray whose blob exceeds this x the expected extent (+ the pixel tolerance)
    # is dropped (0 = never)
    extent_reject_ratio: float = 2.5
    # partly hidden blobs (skyfix.fuse.tracks._occluded): a ray whose detection has
    # ``occluded_frac`` (the fraction of its blob's outer ring on static structure or the
    # mask edge, skyfix.detect) above this, in a run (at least a quarter of its track's
    # rays within ``occluded_hold_s`` over the limit), gets ``occluded_sigma_fraction`` x its
    # blob's extent (px) added to its sigma (0: dropped). Seen from the ground, the tree,
    # building or skyline it touches stands in front of the aircraft: the blob is the
    # visible part, its centroid off along the hidden side, and the rays still meet.
    # 1 = off; tables without the column count as 0. Measured 2026-12-12 (BENCHMARKS.md
    # `## locate`, "Partly hidden blobs"): demo within 1000 m 1.60 -> 1.11 m, atsugi 10 s
    # at 1280 px 14.8 -> 2.1 m, seed 1 0.34 -> 0.37 m (within 500 m)
    occluded_frac_max: float = 0.1
    occluded_hold_s: float = 0.2
    occluded_sigma_fraction: float = 1.0
    # triangulation and outliers
    outlier_p: float = 1e-3
    min_convergence_deg: float = 1.0
    inflate_from_residuals: bool = True
    # orientation refinement (skyfix.fuse.orientation; three or more sites only): a site
    # that `skyfix calibrate check`'s test flags against the OTHER sites' located aircraft
    # (a ray bias > 0.15 deg at > 3 standard errors) gets its heading and tilt refitted
    # (jointly with its clock offset), its rays recomputed and the fuse rerun; reported in
    # summary.txt, the refined camera in fuse/<site>.camera.refined.toml. A correction
    # larger than refine_max_deg is reported, not applied
    refine_orientation: bool = True
    refine_max_deg: float = 10.0
    refine_max_passes: int = 4
    # ... and one whose heading or tilt sigma (over independent seconds) exceeds this is
    # reported, not applied
    refine_max_sigma_deg: float = 0.2
    # ... and it must make all sites' pooled consistency better by this fraction: level
    # cameras refitted after a bumped one was refined gained 1.0-1.8 % (0.17-0.19 deg
    # "corrections" of what the bumped one's refit left), the bumped ones 27-75 %
    refine_min_gain: float = 0.03
    # also the lens centre (prior sigma refine_center_sigma_px about the current centre), used
    # only where fit_orientation finds it separable from the tilt (on three_sites seeds 1, 3
    # and 11 it was, within 0.4 px of the truth; on seeds 0 and 4 it was held)
    refine_center: bool = True
    # the points a suspect site's orientation is refitted to: "refused", the other sites fused
    # again without it, their clocks estimated without it too, and each hypothesis scored by
    # fusing the whole survey again with it (docs/fuse.md); "triangulated", the other sites'
    # rays triangulated with the clock offsets of the fusion that included it (faster, but a
    # bumped site's dragged clocks enter its own reference: BENCHMARKS.md, locate)
    refine_reference: str = "refused"
    refine_center_sigma_px: float = 3.0
    # smoothing
    smoother: str = "rts"
    # process-noise densities (m^2/s^3) whose innovation likelihoods are compared (a
    # parabola in log q through the best three refines the choice). Half-decade steps
    # from 0.001 (the simulated approaches sat at the old floor, 0.003; 3e-4 gained little
    # more and smoothed a biased lag further along the track)
    process_noise_grid: tuple = (0.001, 0.003, 0.01, 0.03, 0.1, 0.3, 1.0, 3.0, 10.0, 30.0)
    # the process noise chosen per epoch by maximum likelihood over the innovations within
    # this window (s) around it, so that a stretch of worse rays (a close pass) does not
    # set the smoothing of the whole track (0: one value per track, on the grid). Measured
    # (2026-12-12, atsugi / three_sites / crossing runs, grid from 3e-4): 6-10 s a plateau,
    # 3 s noisy (demo 0.57 -> 0.74 m within 500 m), 20 s and one per track let seed 1's
    # close pass lower the far smoothing (0.88 -> 1.01 m)
    process_noise_window_s: float = 8.0
    # with that window: epochs whose innovation lies beyond the chi-square(3) 0.999 gate are
    # down-weighted to it (outliers the triangulation's test let through)
    smoother_robust: bool = True
    split_gap_s: float = 5.0
    # stitching: two located tracks, one starting at most this long (s) after the other
    # ends, are one object when the first, carried on at its end velocity, meets the second's
    # start within stitch_distance_m (or 3 sigma) and both fly the same way; their site
    # tracks are then fused as one group (a pass every site's tracker cut at the same moment,
    # a tree crossing: smoothed alone, its short piece is off by metres). 0: off
    stitch_gap_s: float = 2.0
    stitch_distance_m: float = 15.0
    min_fused_epochs: int = 10
    # aspect correction (skyfix.fuse.aspect): the generic silhouette whose seen centroid
    # offsets each ray is corrected for, "jet", "prop", "helicopter", or "none" (off).
    # Measured (2026-12-12, BENCHMARKS.md "Aspect correction"): "jet" took five atsugi
    # seeds from 0.49-2.45 to 0.20-1.71 m within 500 m and changed the crossing's prop
    # (-0.1 m) and the three-site helicopter (+0.06 m) little; "prop" on a jet was 6x worse
    aspect_model: str = "jet"

    @classmethod
    def from_dict(cls, d: dict, file: str | Path | None = None, where: str = "fuse"
                  ) -> "FuseConfig":
        """Validate ``d`` (e.g. survey.toml's ``[fuse]`` table) and build a config."""
        if not isinstance(d, dict):
            raise ConfigError(file, where, "a table of fuse settings", d)
        known = {f.name: f for f in fields(cls)}
        default = cls()
        kw = {}
        for key, value in d.items():
            full = f"{where}.{key}"
            if key not in known:
                raise ConfigError(file, full, f"one of {sorted(known)}", key)
            ref = getattr(default, key)
            if key == "reference_site":
                if value is not None and not isinstance(value, str):
                    raise ConfigError(file, full, "a site name or 'mean'", value)
            elif key == "epoch_step_s":
                if not _is_num(value) or value <= 0:
                    raise ConfigError(file, full, "a positive number of seconds", value)
                value = float(value)
            elif key == "clock_offsets_s":
                if not isinstance(value, dict) or not all(_is_num(v) for v in value.values()):
                    raise ConfigError(file, full, "a table site = offset_s", value)
                value = {str(k): float(v) for k, v in value.items()}
            elif key == "process_noise_grid":
                if (not isinstance(value, (list, tuple)) or not value
                        or not all(_is_num(v) and v > 0 for v in value)):
                    raise ConfigError(file, full, "a list of positive numbers (m^2/s^3)", value)
                value = tuple(float(v) for v in value)
            elif key == "smoother":
                if value not in ("rts", "none"):
                    raise ConfigError(file, full, "'rts' or 'none'", value)
            elif key == "refine_min_gain":
                if not _is_num(value) or not 0 <= value < 1:
                    raise ConfigError(file, full, "a fraction in [0, 1)", value)
                value = float(value)
            elif key == "refine_reference":
                if value not in ("refused", "triangulated"):
                    raise ConfigError(file, full, "'refused' or 'triangulated'", value)
            elif key == "aspect_model":
                if value not in ("jet", "prop", "helicopter", "none"):
                    raise ConfigError(file, full, "'jet', 'prop', 'helicopter' or 'none'", value)
            elif isinstance(ref, bool):
                if not isinstance(value, bool):
                    raise ConfigError(file, full, "true or false", value)
            elif key == "noise_lowfreq_window":
                if (isinstance(value, bool) or not isinstance(value, int)
                        or not (value == 0 or (value >= 5 and value % 2 == 1))):
                    raise ConfigError(file, full, "0 (off) or an odd integer >= 5", value)
            elif isinstance(ref, int):
                if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                    raise ConfigError(file, full, "a positive integer", value)
            elif isinstance(ref, float):
                if not _is_num(value) or value < 0:
                    raise ConfigError(file, full, "a non-negative number", value)
                value = float(value)
            elif isinstance(ref, str):
                if not isinstance(value, str):
                    raise ConfigError(file, full, "a string", value)
            kw[key] = value
        cfg = replace(default, **kw)
        if not 0 < cfg.outlier_p < 1:
            raise ConfigError(file, f"{where}.outlier_p", "a probability in (0, 1)", cfg.outlier_p)
        if cfg.extent_reject_ratio and cfg.extent_reject_ratio < cfg.extent_ratio_tolerance:
            raise ConfigError(file, f"{where}.extent_reject_ratio",
                              "0 (off) or a ratio >= extent_ratio_tolerance",
                              cfg.extent_reject_ratio)
        if cfg.extent_ratio_tolerance < 1:
            raise ConfigError(file, f"{where}.extent_ratio_tolerance", "a ratio >= 1",
                              cfg.extent_ratio_tolerance)
        if not 0 < cfg.clock_refit_max_fraction <= 1:
            raise ConfigError(file, f"{where}.clock_refit_max_fraction", "a fraction in (0, 1]",
                              cfg.clock_refit_max_fraction)
        if not 0 <= cfg.occluded_frac_max <= 1:
            raise ConfigError(file, f"{where}.occluded_frac_max", "a fraction in [0, 1]",
                              cfg.occluded_frac_max)
        if not 0 < cfg.assoc_min_fraction <= 1:
            raise ConfigError(file, f"{where}.assoc_min_fraction", "a fraction in (0, 1]",
                              cfg.assoc_min_fraction)
        return cfg


def _is_num(v) -> bool:
    return not isinstance(v, bool) and isinstance(v, (int, float)) and math.isfinite(v)
