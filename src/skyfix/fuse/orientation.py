"""Refine a bumped site's orientation from the other sites' located aircraft (locate, 3+ sites).

A camera whose heading or tilt is off (knocked, re-installed, never calibrated) sends rays
that miss the other sites' by a nearly constant angle; the clock fit then absorbs part of it
(a heading error along the flight direction looks like a time shift) and drags the other
clocks. With three or more sites, :func:`skyfix.calibrate.check.check_run_detail` compares
each site's aircraft detections with the aircraft located from the OTHER sites and flags a
site whose residuals carry a significant bias (``bias > 0.15 deg`` at more than 3 standard
errors over independent seconds; see docs/calibrate.md "## check"). That is the gate here.

Every site is then a hypothesis (:func:`find_refinement`). With ``refine_reference =
"refused"`` (the default) the other sites are fused again without it, their clocks
estimated without it too (:func:`_loo_reference`), and its heading and tilt (and the lens
centre where separable, ``refine_center``) are fitted
(:func:`skyfix.calibrate.orientation.fit_orientation`) to its detections' pixels against the
directions to the points they locate, jointly with its clock offset against their clock
(the points are shifted along their track by the trial offset; the correlation is
reported). With ``"triangulated"`` the points are the other sites' rays triangulated with
the joint fit's clock offsets, which the bumped camera has dragged. Each hypothesis that
could be applied is scored by the pooled consistency of all sites with it, the survey fused
again with it (``"refused"``); the best is applied when it passes the gate (at least 0.15
deg at 3 sigma, below ``refine_max_deg``, sigmas below ``refine_max_sigma_deg``) and makes
the sites more consistent. Applied: the site's rays are recomputed from ``u_px, v_px``
through the refined :class:`skyfix.camera.Camera`, the scoring fusion becomes the run's, and
the check is repeated (a second site, or a second pass on the same site once the others'
clocks are no longer dragged), up to ``refine_max_passes`` times.
"""

from __future__ import annotations

import contextlib
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from skyfix.errors import SkyfixError

__all__ = ["OrientationRefinement", "refine_site_orientation", "find_refinement"]

log = logging.getLogger("skyfix.fuse")


@dataclass
class OrientationRefinement:
    """One site's orientation correction found by the fuse stage.

    ``camera`` is the refined camera (None when not applied). Angles in degrees; the deltas
    are refined minus given; ``sigma_*`` 1-sigma; ``corr_heading_offset`` the correlation of
    heading and clock offset in the joint fit (NaN when the clock was held).
    """

    site: str
    applied: bool
    reason: str
    camera_before: object
    camera: object | None
    delta_heading_deg: float
    sigma_heading_deg: float
    tilt_e_deg: float
    tilt_n_deg: float
    sigma_tilt_e_deg: float
    sigma_tilt_n_deg: float
    offset_s: float = math.nan
    sigma_offset_s: float = math.nan
    corr_heading_offset: float = math.nan
    rms_before_deg: float = math.nan
    rms_after_deg: float = math.nan
    n: int = 0
    check_reason: str = ""
    extra: dict = field(default_factory=dict)

    @property
    def tilt_deg(self) -> float:
        return math.hypot(self.tilt_e_deg, self.tilt_n_deg)

    @property
    def tilt_azimuth_deg(self) -> float:
        return math.degrees(math.atan2(self.tilt_e_deg, self.tilt_n_deg)) % 360.0

    def summary_line(self) -> str:
        """The OUT/summary.txt line."""
        b = self.camera_before
        what = (f"site {self.site}: orientation refined from the other sites' aircraft: "
                if self.applied else f"site {self.site}: orientation correction NOT applied "
                f"({self.reason}): ")
        s = (f"{what}heading {b.heading_deg:.3f} -> {b.heading_deg + self.delta_heading_deg:.3f}"
             f" deg ({self.delta_heading_deg:+.3f} +- {self.sigma_heading_deg:.3f}), tilt "
             f"{b.tilt_deg:.3f} -> {self.tilt_deg:.3f} deg toward azimuth "
             f"{self.tilt_azimuth_deg:.1f} (east {self.tilt_e_deg:+.3f} +- "
             f"{self.sigma_tilt_e_deg:.3f}, north {self.tilt_n_deg:+.3f} +- "
             f"{self.sigma_tilt_n_deg:.3f}); ray RMS {self.rms_before_deg:.3f} -> "
             f"{self.rms_after_deg:.3f} deg over {self.n} detections")
        if math.isfinite(self.corr_heading_offset) and self.extra.get("is_reference"):
            s += (f"; fitted jointly with its clock against the other sites' (+- "
                  f"{1e3 * self.sigma_offset_s:.1f} ms, correlation with heading "
                  f"{self.corr_heading_offset:+.2f}; it stays the clock reference)")
        elif math.isfinite(self.corr_heading_offset):
            s += (f"; fitted jointly with its clock offset ({1e3 * self.offset_s:+.1f} +- "
                  f"{1e3 * self.sigma_offset_s:.1f} ms, correlation with heading "
                  f"{self.corr_heading_offset:+.2f})")
        s += f"; gate (calibrate check flags): {self.check_reason}."
        scored = self.extra.get("scored", {})
        if not self.applied and len(scored) > 1:
            s += (" Hypotheses scored (all sites' consistency with each refitted, now "
                  f"{self.extra.get('consistency_before_deg', math.nan):.3f} deg): "
                  + ", ".join(f"{k} {v:.3f}" for k, v in sorted(scored.items(),
                                                                key=lambda kv: kv[1])) + ".")
        if self.applied:
            s += (f" Rays recomputed through fuse/{self.site}.camera.refined.toml: RECALIBRATE "
                  "this camera (skyfix calibrate) or copy that file to its camera.toml.")
        else:
            s += " Check this camera's installation and recalibrate it."
        return s


def _shifted_directions(S: dict, p_ref: np.ndarray, offset0_s: float):
    """``offset_s -> (n, 3)`` unit ENU directions from the site to the reference points,
    each moved along its own track to the detection stamp minus ``offset_s``."""
    # times relative to the first detection: a trial offset's finite-difference step
    # (~1e-8 s) is below the resolution of a UNIX time (~2e-7 s)
    t_rel = S["t"] - S["t"].min()
    k = S["k"]
    groups = []
    for kk in np.unique(k):
        sel = np.flatnonzero(k == kk)
        o = sel[np.argsort(t_rel[sel])]
        groups.append((sel, t_rel[o], p_ref[o]))

    def direction(offset_s: float) -> np.ndarray:
        p = np.empty((t_rel.size, 3))
        for sel, tt, pp in groups:
            tq = t_rel[sel] + (offset0_s - offset_s)
            p[sel] = np.stack([np.interp(tq, tt, pp[:, c]) for c in range(3)], -1)
        d = p - S["pos"]
        return d / np.linalg.norm(d, axis=-1, keepdims=True)

    return direction


def refine_site_orientation(S: dict, p_ref: np.ndarray, offset_s: float, *, fit_offset: bool,
                            site: str = "", sigma_px: float = 1.0,
                            center_sigma_px: float | None = None) -> OrientationRefinement:
    """Fit heading and tilt (and the clock offset) of a site to reference points.

    Parameters
    ----------
    S : the site's paired detections (:class:`skyfix.calibrate.check.CheckDetail` ``matched``)
    p_ref : (n, 3) ENU points (m) the detections should see (NaN: not known)
    offset_s : the site's current clock offset (stamp = reference time + offset)
    fit_offset : fit the offset jointly (False for the clock-reference site)
    center_sigma_px : prior 1-sigma (px) of the lens centre for a trial fit with it free;
        its result is used only when the data separate centre and tilt (None: never)
    """
    from skyfix.calibrate.orientation import ObservationSet, fit_orientation

    m = np.isfinite(p_ref).all(-1)
    Sm = {key: (val[m] if isinstance(val, np.ndarray) and val.shape[:1] == m.shape else val)
          for key, val in S.items()}
    cam = S["cam"]
    obs = ObservationSet("located by the other sites", Sm["u"], Sm["v"],
                         _shifted_directions(Sm, p_ref[m], offset_s), 0.0, sigma_px,
                         uses_offset=fit_offset)
    fit = fit_orientation(cam, [obs], fit_offset=fit_offset, offset_s=offset_s)
    center_note = "held"
    if center_sigma_px:
        # the lens centre too, only where the data separate it from the tilt (one pass
        # seldom does: fit_orientation's separability warning); else heading/tilt only
        try:
            fc = fit_orientation(cam, [obs], fit_offset=fit_offset, offset_s=offset_s,
                                 center_prior=(cam.lens.cx_px, cam.lens.cy_px,
                                               center_sigma_px))
        except SkyfixError:
            fc = None
        if fc is not None and fc.success and not fc.warnings:
            fit, center_note = fc, "fitted"
        elif fc is not None:
            center_note = "held (not separable from the tilt: " + "; ".join(fc.warnings)[:80] + ")"
    d0 = _shifted_directions(Sm, p_ref[m], offset_s)(offset_s)
    ang0 = np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", Sm["ray"], d0), -1, 1)))
    names = list(fit.param_names)
    cov = np.asarray(fit.covariance)
    corr = math.nan
    if fit_offset and "offset_s" in names:
        i, j = names.index("heading_deg"), names.index("offset_s")
        corr = float(cov[i, j] / math.sqrt(cov[i, i] * cov[j, j]))
    # the fit's sigmas treat every detection as independent; the reference points' errors
    # (and the detections') are correlated within a second: count independent seconds
    # instead, as check.py does for its bias standard errors
    n_sec = np.unique(np.floor(Sm["t"])).size
    inflate = math.sqrt(max(Sm["t"].size / max(n_sec, 1), 1.0))
    p = fit.params
    s = {k: float(v) * inflate for k, v in fit.sigmas.items()}
    # the refined camera's stated sigma: also at least the refit's residual RMS per located
    # track. Its residuals are mostly the reference points' own errors (the other sites'
    # aspect and clock biases), which are shared within a track, so each track is one
    # independent look at the orientation; the per-detection sigma misses that
    floor = float(fit.rms_deg) / math.sqrt(max(np.unique(Sm["k"]).size, 1))
    refined = fit.camera.with_orientation_sigma(
        max(s["heading_deg"], floor), max(s["tilt_e_deg"], s["tilt_n_deg"], floor))
    tilt_az = math.radians(cam.tilt_azimuth_deg)
    return OrientationRefinement(
        site=site, applied=False, reason="", camera_before=cam, camera=refined,
        delta_heading_deg=float((p["heading_deg"] - cam.heading_deg + 180) % 360 - 180),
        sigma_heading_deg=float(s["heading_deg"]),
        tilt_e_deg=float(p["tilt_e_deg"]), tilt_n_deg=float(p["tilt_n_deg"]),
        sigma_tilt_e_deg=float(s["tilt_e_deg"]), sigma_tilt_n_deg=float(s["tilt_n_deg"]),
        offset_s=float(p.get("offset_s", offset_s)),
        sigma_offset_s=float(s.get("offset_s", math.nan)), corr_heading_offset=corr,
        rms_before_deg=float(np.sqrt(np.mean(ang0 ** 2))), rms_after_deg=float(fit.rms_deg),
        n=int(m.sum()),
        extra={"center": center_note, "cx_px": float(fit.camera.lens.cx_px),
               "cy_px": float(fit.camera.lens.cy_px),
               "tilt_before_e_deg": cam.tilt_deg * math.sin(tilt_az),
               "tilt_before_n_deg": cam.tilt_deg * math.cos(tilt_az)})


def consistency_deg(det) -> float:
    """Pooled RMS angle (deg) between every site's rays and the points the OTHER sites locate
    there (leave-one-site-out; each angle clipped at 5 deg so a stray pairing cannot rule)."""
    sq, n = 0.0, 0
    for S in det.matched.values():
        p = S.get("p_loo")
        if p is None:
            continue
        m = np.isfinite(p).all(-1)
        d = p[m] - S["pos"]
        d /= np.linalg.norm(d, axis=-1, keepdims=True)
        a = np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", S["ray"][m], d), -1, 1)))
        sq += float(np.sum(np.minimum(a, 5.0) ** 2))
        n += int(m.sum())
    return math.sqrt(sq / n) if n else math.nan


# what a trial fusion of part of the survey may raise where the whole survey fused: a
# hypothesis then falls back (reference) or goes unscored, and the run goes on
_TRIAL_ERRORS = (SkyfixError, ValueError, np.linalg.LinAlgError)


class _Held(logging.Handler):
    """Holds the log records of a trial fusion instead of showing them."""

    def __init__(self):
        super().__init__()
        self.records: list[logging.LogRecord] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.records.append(record)


@contextlib.contextmanager
def _held_log():
    """Hold what the hypothesis fusions log (an unobservable clock, an unlocated pair): it is
    about a trial, not the run. Yields the held records, to be replayed (``log.handle``)
    should that fusion become the run's."""
    h = _Held()
    handlers, propagate = log.handlers[:], log.propagate
    log.handlers, log.propagate = [h], False
    try:
        yield h.records
    finally:
        log.handlers, log.propagate = handlers, propagate


def _loo_reference(out_dir, survey, cfg, cameras: dict, site: str, offsets: dict,
                   all_tracks: list, cache: dict | None = None
                   ) -> tuple[dict, float, float] | None:
    """A site's detections paired with the aircraft that the OTHER sites alone locate.

    The other sites' tracks are fused again without ``site`` (their clocks estimated
    without it too), so that neither a bumped camera's rays nor the clock offsets they drag
    enter its reference. Returns ``(S, offset0_s, base_s)``: ``S`` the paired detections
    (:func:`skyfix.calibrate.check.pair_detections`, times in the clock of the fusion's
    reference site), the site's offset against that clock (s, from ``offsets``), and that
    clock's own offset in ``offsets`` (stamp = survey reference time + base_s). None when
    fewer than two other sites remain or they locate nothing. ``cache``: fusions of the
    other sites by the cameras they were made with (a later pass that refined only this
    site fuses the others as before).
    """
    from skyfix.calibrate.check import _camera_of, _site_detections
    from skyfix.fuse.core import fuse_tracks
    from skyfix.fuse.run import orientation_sigma

    idx = [k for k, s in enumerate(survey.sites) if s.name != site]
    if len(idx) < 2:
        return None
    names = [survey.sites[k].name for k in idx]
    others = [t for t in all_tracks if t.site != site]
    det = _site_detections(Path(out_dir), site)
    if not others or det is None or not det["t_unix_s"].size:
        return None
    from skyfix.camera import camera_to_toml

    sobj = next(s for s in survey.sites if s.name == site)
    cam = cameras.get(site) or _camera_of(sobj, Path(out_dir))
    key = (site, tuple(sorted((n, camera_to_toml(c)) for n, c in cameras.items() if n != site)))
    res = None if cache is None else cache.get(key)
    if res is None:
        sig = orientation_sigma(survey, out_dir, cameras)[idx]

        def fuse(c):
            with _held_log():
                return fuse_tracks(others, names, survey.sites_enu[idx], c, sig)

        try:
            res = fuse(cfg)
        except _TRIAL_ERRORS as exc:   # the others alone do not fuse: triangulated instead
            log.info("site %s: the other sites fused without it failed (%s)", site, exc)
            return None
        unobs = res.offsets[res.offsets.status == "unobservable"]
        if res.tracks and len(unobs) == 1:
            res = _clock_scan(fuse, lambda r: _paired(r, det, cam, sobj, site, offsets), cfg,
                              str(unobs.site.iloc[0]), float(unobs.sigma_s.iloc[0]),
                              site) or res
        if cache is not None:
            cache[key] = res
    return _paired(res, det, cam, sobj, site, offsets)


def _paired(res, det, cam, sobj, site: str, offsets: dict):
    """``(S, offset0_s, base_s)`` of :func:`_loo_reference` from the other sites' fusion
    ``res`` (None when it locates nothing or no detection pairs)."""
    from skyfix.calibrate.check import pair_detections

    if not res.tracks:
        return None
    ref_rows = res.offsets[res.offsets.reference.astype(bool)]
    base_s = offsets.get(str(ref_rows.site.iloc[0]), 0.0) if len(ref_rows) else 0.0
    offset0_s = offsets.get(site, 0.0) - base_s
    tracks = [(ft.track_id, ft.t_s, ft.p_enu) for ft in res.tracks]
    S = pair_detections(det, cam, sobj.position_enu, tracks, offset0_s)
    return (S, offset0_s, base_s) if S["t"].size else None


def _clock_scan(fuse, paired, cfg, other: str, sigma_s: float, site: str):
    """The other sites' fusion with the clock of ``other`` (unobservable from the other
    sites alone) fixed where the refitted site's camera sees their points best.

    Two far sites alone may not fix each other's clocks (one pass parallel to their
    baseline: a time shift slides a ray within its epipolar plane); their points are then
    shifted along the track by that clock's error (55 ms at 85 m/s is 4.7 m on the
    three-site survey of BENCHMARKS.md "An unobservable clock in the reference"), and the
    refit takes it into the tilt. The refitted site's own rays see the shift: its heading,
    tilt and clock are refitted (``paired``: a fusion -> its paired detections) for trial
    offsets of ``other`` (a grid of 0.02 s within +-3 sigma, at most
    ``max_clock_offset_s``, then 0.005 s around the best), and the trial whose refit
    leaves the smallest residual RMS is returned (``fuse``: a config -> the fusion). None
    when no trial fuses.
    """
    from dataclasses import replace

    span = min(cfg.max_clock_offset_s, max(3.0 * sigma_s, 0.1)) if np.isfinite(sigma_s) \
        else cfg.max_clock_offset_s
    fixed = dict(cfg.clock_offsets_s)
    results = {}

    def trial(x):
        x = round(float(x), 6)
        if x in results:
            return results[x][0]
        try:
            res = fuse(replace(cfg, clock_offsets_s={**fixed, other: x}))
            o = paired(res)
            rms = (math.inf if o is None else
                   refine_site_orientation(o[0], o[0]["p"], o[1], fit_offset=True).rms_after_deg)
        except _TRIAL_ERRORS:
            res, rms = None, math.inf
        results[x] = (rms, res)
        return rms

    step = 0.02
    grid = np.arange(-span, span + 1e-9, step)
    best = min(grid, key=trial)
    best = min(np.arange(best - step, best + step + 1e-9, step / 4), key=trial)
    rms, res = results[round(float(best), 6)]
    if res is None or not np.isfinite(rms):
        return None
    log.info("site %s: the other sites' clock %s is unobservable without it; scanned: %+.3f s "
             "(refit RMS %.3f deg)", site, other, best, rms)
    return res


def _refused_check(out_dir, survey, cfg, cameras: dict):
    """The check of the survey fused again with ``cameras`` (every clock estimated again),
    and that fusion (:class:`skyfix.fuse.core.FuseResult`, what it logged held in its
    ``log_records``)."""
    from skyfix.calibrate.check import check_run_detail
    from skyfix.fuse.core import fuse_tracks
    from skyfix.fuse.run import load_site_tracks, orientation_sigma

    with _held_log() as records:
        res = fuse_tracks(load_site_tracks(out_dir, survey, cfg, cameras),
                          [s.name for s in survey.sites], survey.sites_enu, cfg,
                          orientation_sigma(survey, out_dir, cameras))
    res.log_records = records
    offsets = {str(s): float(o) for s, o in zip(res.offsets.site, res.offsets.offset_s)}
    return check_run_detail(out_dir, survey, cameras=cameras, offsets=offsets,
                            tracks=[(ft.track_id, ft.t_s, ft.p_enu) for ft in res.tracks]), res


def find_refinement(out_dir, survey, cfg, reference_site: str | None,
                    cameras: dict, loo_cache: dict | None = None
                    ) -> OrientationRefinement | None:
    """Check run ``out_dir`` (written) and refine the site whose correction explains most.

    The gate (first pass): :func:`skyfix.calibrate.check.check_run_detail` flags a site (a
    significant ray bias against the other sites' located aircraft). Every site with a
    leave-one-out reference is then a hypothesis: its heading, tilt and clock are refitted
    against the other sites (fused again without it, ``refine_reference = "refused"``, or
    their rays triangulated, ``"triangulated"``), and the pooled consistency of ALL sites
    (:func:`consistency_deg`) scored with the refitted camera, after fusing the survey again
    with it (``"refused"``; then only for hypotheses not below the gate). The best-scoring
    hypothesis is applied if it passes :func:`_gate_reason` and improves on the cameras as
    they are by ``refine_min_gain``. (check.py's own suspect, the most significant bias, can
    name a good site whose reference contains the bumped one.) Later passes (``cameras``:
    sites refined so far) need no flag for those sites (a site not yet refined still needs
    the flag).
    Returns None when there is no hypothesis; the returned refinement's ``applied`` says
    whether it passed, its ``extra["fused"]`` the scoring fusion of an applied one.
    ``loo_cache``: a dict kept over the passes (:func:`_loo_reference`).
    """
    from skyfix.calibrate.check import check_run_detail
    from skyfix.fuse.run import load_site_tracks

    if len(survey.sites) < 3:
        return None
    try:
        det = check_run_detail(out_dir, survey, cameras=cameras)
    except SkyfixError as exc:
        log.warning("orientation check skipped: %s", exc)
        return None
    if not det.loo:
        return None
    flagged = [r for r in det.results if r.flagged]
    if not flagged and not cameras:
        return None   # the gate: no site's residuals carry a significant bias
    base = consistency_deg(det)
    refused = cfg.refine_reference == "refused"
    all_tracks = load_site_tracks(out_dir, survey, cfg, cameras) if refused else None
    center = cfg.refine_center_sigma_px if cfg.refine_center else None
    hyps = []
    for r in det.results:
        S = det.matched.get(r.site)
        if not r.n or S is None or "p_loo" not in S:
            continue
        if cameras and not flagged and r.site not in cameras:
            continue   # later passes without a flag only revisit the refined sites
        off = det.offsets.get(r.site, 0.0)
        is_ref = reference_site is not None and r.site == reference_site
        try:
            loo = (_loo_reference(out_dir, survey, cfg, cameras, r.site, det.offsets, all_tracks,
                                  loo_cache) if refused else None)
            if loo is not None:
                # its clock against the fusion of the others, whose reference clock need
                # not be the survey's: always fitted, then put back on the survey's clock
                S2, off2, base_s = loo
                ref = refine_site_orientation(S2, S2["p"], off2, fit_offset=True,
                                              site=r.site, center_sigma_px=center)
                ref.offset_s = 0.0 if is_ref else ref.offset_s + base_s
            else:
                ref = refine_site_orientation(S, S["p_loo"], off, fit_offset=not is_ref,
                                              site=r.site, center_sigma_px=center)
        except SkyfixError as exc:
            log.warning("site %s: orientation refit failed: %s", r.site, exc)
            continue
        ref.reason = _gate_reason(ref, cfg)
        ref.extra.update(consistency_before_deg=base, is_reference=is_ref)
        hyps.append(ref)
    if not hyps:
        return None
    # score: the pooled consistency of all sites with the hypothesis applied. "refused":
    # the whole survey fused again with it (every clock estimated again). A correction below
    # the gate is not scored there: it leaves the sites as they are (its score would be the
    # current consistency, which an applied one must beat by refine_min_gain). One too large or too
    # uncertain is: should it explain the most, nothing is applied
    for ref in hyps:
        if refused and ref.extra["gate"] == "small":
            continue
        cams = {**cameras, ref.site: ref.camera}
        try:
            if refused:
                d2, ref.extra["fused"] = _refused_check(out_dir, survey, cfg, cams)
            else:
                d2 = check_run_detail(out_dir, survey, cameras=cams,
                                      offsets={ref.site: ref.offset_s})
        except _TRIAL_ERRORS as exc:
            log.warning("site %s: orientation hypothesis not scored: %s", ref.site, exc)
            ref.reason = f"not scored: {exc}"
            continue
        ref.extra["consistency_after_deg"] = consistency_deg(d2)
        log.info("orientation hypothesis %s: consistency %.3f -> %.3f deg", ref.site, base,
                 ref.extra["consistency_after_deg"])
    scored = [h for h in hyps if "consistency_after_deg" in h.extra]
    if scored:
        ref = min(scored, key=lambda h: h.extra["consistency_after_deg"])
    else:   # none passes the gate: report the most significant
        ref = max(hyps, key=lambda h: h.extra["significance"])
    for h in hyps:
        if h is not ref:
            h.extra.pop("fused", None)
    ref.extra["scored"] = {h.site: h.extra["consistency_after_deg"] for h in scored}
    ref.check_reason = "; ".join(f"{f.site}: {f.reason}" for f in flagged) or "refit pass"
    if not ref.reason:
        after = ref.extra["consistency_after_deg"]
        if not after < (1.0 - cfg.refine_min_gain) * base:
            ref.reason = (f"the refit does not make the sites more consistent by "
                          f"fuse.refine_min_gain = {cfg.refine_min_gain:g} ({base:.3f} -> "
                          f"{after:.3f} deg)")
        else:
            ref.applied = True
    if not ref.applied:
        ref.camera = None
        ref.extra.pop("fused", None)
    return ref


def _gate_reason(ref: OrientationRefinement, cfg) -> str:
    """Why a refit may not be applied ("" when it passes): too large, too uncertain, or
    below check.py's bias threshold (0.15 deg) at 3 sigma. Stores its significance and the
    gate's kind ("", "large", "uncertain", "small") in ``ref.extra``."""
    dt = math.hypot(ref.tilt_e_deg - ref.extra["tilt_before_e_deg"],
                    ref.tilt_n_deg - ref.extra["tilt_before_n_deg"])
    big = max(abs(ref.delta_heading_deg), dt)
    sig = max(abs(ref.delta_heading_deg) / max(ref.sigma_heading_deg, 1e-9),
              dt / max(ref.sigma_tilt_e_deg, ref.sigma_tilt_n_deg, 1e-9))
    ref.extra["significance"] = sig
    min_deg = 0.15   # check.py's bias threshold, in every pass: smaller ones did not help
    worst_sigma = max(ref.sigma_heading_deg, ref.sigma_tilt_e_deg, ref.sigma_tilt_n_deg)
    ref.extra["gate"] = ""
    if big > cfg.refine_max_deg:
        ref.extra["gate"] = "large"
        return f"correction {big:.2f} deg exceeds fuse.refine_max_deg = {cfg.refine_max_deg}"
    if not worst_sigma <= cfg.refine_max_sigma_deg:
        ref.extra["gate"] = "uncertain"
        return (f"too uncertain: sigma {worst_sigma:.3f} deg > fuse.refine_max_sigma_deg"
                f" = {cfg.refine_max_sigma_deg} (too few detections seen by the others)")
    if big < min_deg or sig < 3:
        ref.extra["gate"] = "small"
        return (f"correction {big:.3f} deg at {sig:.1f} sigma: below the gate "
                f"({min_deg} deg at 3 sigma)")
    return ""
