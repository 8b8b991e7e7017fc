"""The identify stage: detections of a site -> tracks, classes and confidences.

``identify_site(df, config, classifier)`` works on one site's detection table in memory;
``identify_run(out_dir, survey)`` reads ``OUT/detect/<site>/*.parquet`` and writes
``OUT/identify/<site>.parquet`` (every detection column except ``crop_png``, plus
``track_id``, ``class``, ``confidence``) and ``OUT/identify/<site>_tracks.csv`` (one row per
track: features, CNN votes, class, confidence).
"""

from __future__ import annotations

import logging
import math
import os
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable

import numpy as np
import pandas as pd

from skyfix.errors import ConfigError, DataError
from skyfix.identify.classify import Classifier
from skyfix.identify.config import IdentifyConfig, load_identify_config
from skyfix.identify.screen import hue_histograms, hue_screen
from skyfix.identify.track import (blob_size_rad, rad_per_px, rays_of, track_features,
                                   track_with_still_pieces)

log = logging.getLogger(__name__)

__all__ = ["identify_site", "identify_run", "decide_tracks", "gated_path", "merged_blobs",
           "inside_larger_blob", "shape_features", "structure_merges", "lag_ghosts",
           "REQUIRED_COLUMNS"]

REQUIRED_COLUMNS = ("t_unix_s", "ray_e", "ray_n", "ray_u")


def _logit(p):
    p = np.asarray(p, float)
    return np.log(p) - np.log1p(-p)


def _vote_rows(idx: np.ndarray, k: int) -> np.ndarray:
    """Up to k rows evenly spread along a track (idx sorted by time)."""
    if len(idx) <= k:
        return idx
    return idx[np.unique(np.linspace(0, len(idx) - 1, k).round().astype(int))]


def _elevation_lengths_per_s(row) -> float:
    """Net elevation rate of a track in body lengths per second (NaN without the columns)."""
    try:
        d_el = abs(float(row.exit_elevation_deg) - float(row.entry_elevation_deg))
        dur, size = float(row.duration_s), float(row.size_median_deg)
        float(row.min_elevation_deg), float(row.max_elevation_deg)
    except (AttributeError, KeyError, TypeError, ValueError):
        return float("nan")
    if not (dur > 0 and size > 0):
        return float("nan")
    return d_el / dur / size


class _Row:
    """One table row as attributes and ``.get`` (what decide_tracks reads of a Series row)."""

    __slots__ = ("_d",)

    def __init__(self, d: dict):
        self._d = d

    def __getattr__(self, name):
        try:
            return self._d[name]
        except KeyError:
            raise AttributeError(name) from None

    def get(self, name, default=None):
        return self._d.get(name, default)


def _rows(f: pd.DataFrame):
    """The rows of ``f`` with the values ``iterrows`` gives (one object array per row, as
    ``f.values``), without building a Series per row."""
    names = list(f.columns)
    for vals in f.to_numpy(object):
        yield _Row(dict(zip(names, vals)))


def is_faint_extended(row, decision) -> bool:
    """Whether a track (a features row: ``area_median_px``, ``contrast_median``,
    ``lengths_per_s``, ``n_detections``) is faint and extended (see
    :class:`~skyfix.identify.config.DecisionConfig` ``w_faint``)."""
    area = row.get("area_median_px", np.nan)
    con = row.get("contrast_median", np.nan)
    if not (decision.faint_contrast > 0 and np.isfinite(area) and np.isfinite(con)
            and area >= decision.faint_min_area_px and con < decision.faint_contrast):
        return False
    # a sustained track that moves body lengths a second is an aircraft in a dark sky (at
    # dusk its contrast is that of a cloud's edge in a bright one); a cloud drifts slower,
    # and the faint fragments that seem faster last a few frames
    lps = row.get("lengths_per_s", np.nan)
    n = row.get("n_detections", 0)
    return not (np.isfinite(lps) and lps >= decision.faint_max_lengths_per_s
                and n >= decision.faint_moving_min_detections)


def decide_tracks(feats: pd.DataFrame, votes: dict[int, np.ndarray], threshold: float,
                  config: IdentifyConfig) -> pd.DataFrame:
    """Add n_votes, cnn_mean_prob, cnn_score, score, class, confidence to track features.

    ``votes``: track_id -> CNN aircraft probabilities of some of its detections (NaN = no
    crop). See :class:`~skyfix.identify.config.DecisionConfig` for the rule.
    """
    c = config.decision
    f = feats.copy()
    n_votes, mean_p, cnn_score, score, elev_lps, faints = [], [], [], [], [], []
    ref = c.cnn_reference_prob if c.cnn_reference_prob > 0 else threshold
    lt_large = float(_logit(np.clip(ref, 1e-6, 1 - 1e-6)))
    ref_dot = c.cnn_dot_reference_prob if c.cnn_dot_reference_prob > 0 else ref
    lt_dot = float(_logit(np.clip(ref_dot, 1e-6, 1 - 1e-6)))
    for row in _rows(f):
        p = votes.get(int(row.track_id), np.zeros(0))
        p = p[np.isfinite(p)]
        n = len(p)
        if n:
            px = row.get("size_median_px", np.nan)
            # zero point: cnn_dot_reference_prob up to cnn_full_size_px, cnn_reference_prob
            # from small_blob_px, logit-linear in between
            lt = lt_large
            if np.isfinite(px) and c.small_blob_px > c.cnn_full_size_px:
                w = min(1.0, max(0.0, (px - c.cnn_full_size_px)
                                 / (c.small_blob_px - c.cnn_full_size_px)))
                lt = lt_dot + w * (lt_large - lt_dot)
            elif np.isfinite(px) and px < c.small_blob_px:
                lt = lt_dot
            lp = _logit(np.clip(p, c.vote_clip, 1 - c.vote_clip)) - lt
            s_cnn = float(np.mean(lp)) * min(1.0, n / max(c.full_votes, 1))
            if np.isfinite(px) and c.cnn_full_size_px > c.cnn_dot_px:
                s_cnn *= min(1.0, max(0.0, (px - c.cnn_dot_px)
                                      / (c.cnn_full_size_px - c.cnn_dot_px)))
        else:
            s_cnn = -3.0  # no evidence of aircraft at all
        z = c.prior_logit + c.w_cnn * s_cnn
        if row.duration_s < c.min_duration_s or row.n_detections < c.min_detections:
            z -= c.short_penalty
        gc = row.gc_residual_deg
        if np.isfinite(gc) and c.gc_tolerance_deg > 0:
            z -= c.w_gc * min(c.gc_cap, max(0.0, gc - c.gc_tolerance_deg) / c.gc_tolerance_deg)
        lps = row.get("lengths_per_s", np.nan)
        if np.isfinite(lps) and c.speed_tolerance_per_s > 0:
            z -= c.w_speed * min(c.speed_cap, max(0.0, lps / c.speed_tolerance_per_s - 1.0))
        net = row.get("net_ratio", np.nan)
        if np.isfinite(net) and c.net_tolerance > 0 and row.duration_s >= c.net_min_duration_s:
            z -= c.w_net * max(0.0, c.net_tolerance - net) / c.net_tolerance
        if np.isfinite(lps) and c.slow_tolerance_per_s > 0 and c.w_slow > 0:
            z -= c.w_slow * max(0.0, c.slow_tolerance_per_s - lps) / c.slow_tolerance_per_s
        curv = row.get("curvature_deg_per_deg", np.nan)
        if np.isfinite(curv) and c.curv_tolerance_deg_per_deg > 0 and c.w_curv > 0:
            z -= c.w_curv * min(c.curv_cap, max(0.0, float(np.log(max(curv, 1e-12)
                                                                    / c.curv_tolerance_deg_per_deg))))
        px = row.get("size_median_px", np.nan)
        if np.isfinite(px) and c.cnn_full_size_px > 0 and c.dot_duration_s > 0 and c.w_dot > 0:
            # a dot has no appearance evidence: only a long steady track says aircraft
            z -= (c.w_dot * max(0.0, 1.0 - px / c.cnn_full_size_px)
                  * max(0.0, 1.0 - row.duration_s / c.dot_duration_s))
        small = not np.isfinite(px) or px <= c.small_blob_px
        jit = row.get("size_jitter", np.nan)
        if small and np.isfinite(jit) and c.jitter_tolerance > 0 and c.w_jitter > 0:
            z -= c.w_jitter * min(c.jitter_cap, max(0.0, jit - c.jitter_tolerance)
                                  / c.jitter_tolerance)
        fr = row.get("detection_fraction", np.nan)
        if small and np.isfinite(fr) and c.fraction_tolerance > 0 and c.w_fraction > 0:
            z -= c.w_fraction * max(0.0, c.fraction_tolerance - fr) / c.fraction_tolerance
        elr = _elevation_lengths_per_s(row)
        if small and np.isfinite(elr) and c.climb_tolerance_per_s > 0 and c.w_climb > 0:
            # level flight at speed v (body lengths/s) moves a body v sin(el) lengths/s in
            # elevation; a climb or descent of w lengths/s adds w cos(el)
            lo, hi = np.radians(row.min_elevation_deg), np.radians(row.max_elevation_deg)
            allowed = (c.speed_tolerance_per_s * np.sin(np.clip(hi, 0, np.pi / 2))
                       + c.climb_tolerance_per_s * np.cos(np.clip(lo, 0, np.pi / 2)))
            z -= c.w_climb * min(c.climb_cap, max(0.0, elr - allowed) / c.climb_tolerance_per_s)
        wob = row.get("wobble_px", np.nan)
        if (np.isfinite(wob) and np.isfinite(px) and c.w_wobble > 0 and c.cnn_full_size_px > 0
                and px < c.cnn_full_size_px):
            # a dot's centroid is its direction to a fraction of a pixel, so a steady flight
            # is a quadratic in time over a few seconds; a larger blob's centroid wanders with
            # its silhouette (merges, occlusion), so the term fades out towards a full crop
            tol = max(c.wobble_tolerance_px + c.wobble_size_fraction * px, 1e-9)
            z -= (c.w_wobble * (1.0 - px / c.cnn_full_size_px)
                  * min(c.wobble_cap, max(0.0, wob - tol) / tol))
        if c.w_still > 0 and bool(row.get("still_piece", False)):
            z -= c.w_still  # a dead stop after moving: static clutter, not an aircraft
        faint = is_faint_extended(row, c)
        if faint and c.w_faint > 0:
            z -= c.w_faint  # a cloud's edge drifting, not an aircraft
        faints.append(faint)
        elev_lps.append(elr)
        n_votes.append(n)
        mean_p.append(float(np.mean(p)) if n else np.nan)
        cnn_score.append(s_cnn)
        score.append(z)
    z = np.asarray(score, float)
    prob = 1 / (1 + np.exp(-c.confidence_slope * z))
    f["elevation_lengths_per_s"] = np.asarray(elev_lps, float)
    f["faint_extended"] = np.asarray(faints, bool)
    f["n_votes"] = np.asarray(n_votes, np.int64)
    f["cnn_mean_prob"] = mean_p
    f["cnn_score"] = cnn_score
    f["score"] = z
    f["class"] = np.where(prob >= 0.5, "aircraft", "other")
    f["confidence"] = np.where(prob >= 0.5, prob, 1 - prob)
    return f


def _unit(x: np.ndarray) -> np.ndarray:
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


def _angle(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle (rad) between unit vectors, stable for small angles."""
    return 2 * np.arcsin(np.clip(np.linalg.norm(a - b, axis=-1) / 2, 0, 1))


def _beside_best(t_unix_s: np.ndarray, rays: np.ndarray, size_rad: np.ndarray,
                 dist_rad: np.ndarray, size_ref_rad, margin_rad: float,
                 floor_rad: float) -> np.ndarray:
    """Of the blobs a gated path claims in one frame, those that are one image with the
    object.

    The gate's radius grows with half the object's own size (a close aircraft is tens of
    degrees across), so a bird or a branch that far from its centroid passes it. The object
    is the claimed blob whose size is nearest the track's (``size_ref_rad``; ties: the one
    nearest the predicted direction, which on a curving close pass can lie nearer a bird
    than the aircraft); another blob is a part of its image only where the two touch:
    their directions within half the sum of their sizes plus ``margin_rad``.

    Parameters
    ----------
    t_unix_s : (M,) times of the claimed blobs (equal times: one frame)
    rays : (M, 3) their unit ENU rays; ``size_rad`` (M,) their angular sizes
    dist_rad : (M,) their angles to the predicted direction
    size_ref_rad : the track's blob size there, scalar or (M,)
    floor_rad : sizes below it count as it

    Returns
    -------
    (M,) bool: which to keep.
    """
    keep = np.ones(len(t_unix_s), bool)
    if len(t_unix_s) < 2:
        return keep
    ref = np.broadcast_to(np.maximum(size_ref_rad, floor_rad), keep.shape)
    misfit = np.abs(np.log(np.maximum(size_rad, floor_rad) / ref))
    _, inv, counts = np.unique(t_unix_s, return_inverse=True, return_counts=True)
    for g in np.nonzero(counts > 1)[0]:
        idx = np.nonzero(inv == g)[0]
        b = idx[np.lexsort((dist_rad[idx], misfit[idx]))[0]]
        near = _angle(rays[idx], rays[b][None, :]) <= 0.5 * (size_rad[idx] + size_rad[b]) + margin_rad
        keep[idx] = near
    return keep


def gated_path(t_unix_s: np.ndarray, rays: np.ndarray, size_rad: np.ndarray,
               track_id: np.ndarray, tracks, config) -> np.ndarray:
    """Detections of other tracks (or none) whose blob contains a track's direction.

    Parameters
    ----------
    t_unix_s : (N,) detection times
    rays : (N, 3) unit ENU rays
    size_rad : (N,) blob angular sizes
    track_id : (N,) tracker output (-1: no track)
    tracks : ids of the tracks whose path is followed (the aircraft tracks)
    config : DecisionConfig (``extend_*`` fields)

    Returns
    -------
    (N,) int64: the track whose gated path claims the detection, -1 where none. Inside a
    track's span its direction is interpolated between its detections; beyond its ends it
    is extrapolated at the rate fitted over ``extend_fit_s`` for up to ``extend_s``,
    stopping after ``extend_coast_s`` without a claimed detection. The radius is
    ``extend_sigma_deg + extend_rate_fraction * rate * dt + extend_accel_deg_s2 * dt^2 / 2``
    (dt from the nearest own detection) plus half the sizes of both blobs.
    """
    c = config
    t = np.asarray(t_unix_s, float)
    owner = np.full(len(t), -1, np.int64)
    if c.extend_s <= 0 or len(t) == 0:
        return owner
    sig = np.radians(c.extend_sigma_deg)
    acc = np.radians(c.extend_accel_deg_s2)
    floor = np.radians(c.extend_size_floor_deg)

    def size_ok(a, b):
        if c.extend_max_size_ratio <= 0:
            return np.ones(np.broadcast(a, b).shape, bool)
        a, b = np.maximum(a, floor), np.maximum(b, floor)
        return np.maximum(a, b) <= c.extend_max_size_ratio * np.minimum(a, b)

    order = np.argsort(t, kind="stable")
    ts = t[order]
    tracks = [int(k) for k in tracks]
    busy = {int(k): np.unique(t[track_id == k]) for k in tracks}
    for k in tracks:
        idx = np.nonzero(track_id == k)[0]
        if len(idx) < 2:
            continue
        idx = idx[np.argsort(t[idx], kind="stable")]
        tk, rk, sk = t[idx], rays[idx], size_rad[idx]
        # inside the span: interpolate between the track's own detections
        lo, hi = np.searchsorted(ts, tk[0], "left"), np.searchsorted(ts, tk[-1], "right")
        cand = order[lo:hi]
        cand = cand[track_id[cand] != k]   # those another path claimed count as the nearest
        if len(cand):
            j = np.clip(np.searchsorted(tk, t[cand]), 1, len(tk) - 1)
            step = np.maximum(tk[j] - tk[j - 1], 1e-9)
            w = np.clip((t[cand] - tk[j - 1]) / step, 0, 1)
            pred = _unit(rk[j - 1] * (1 - w)[:, None] + rk[j] * w[:, None])
            rate = _angle(rk[j - 1], rk[j]) / step
            dt = np.minimum(t[cand] - tk[j - 1], tk[j] - t[cand]).clip(0)
            ps = sk[j - 1] * (1 - w) + sk[j] * w
            grow = np.minimum(c.extend_rate_fraction * rate * dt + 0.5 * acc * dt ** 2,
                              np.radians(c.extend_max_deg))
            r = sig + grow + 0.5 * ps
            # across a longer gap the interpolation is no better than an extrapolation
            d = _angle(rays[cand], pred)
            ok = (d <= r) & (step <= c.extend_coast_s) & size_ok(size_rad[cand], ps)
            # in a frame without a detection of its own: the claimed blob of the track's size
            # is the object, and the others must touch it
            gap = ok & ~np.isin(t[cand], tk)
            ok[gap] = _beside_best(t[cand[gap]], rays[cand[gap]], size_rad[cand[gap]], d[gap],
                                   ps[gap], sig, floor)
            ok &= owner[cand] < 0
            owner[cand[ok]] = k
        # beyond the ends: extrapolate at the fitted rate
        for forward in (True, False):
            end = tk[-1] if forward else tk[0]
            m = tk >= end - c.extend_fit_s if forward else tk <= end + c.extend_fit_s
            if m.sum() < 2 or np.ptp(tk[m]) <= 0:
                continue
            A = np.column_stack([np.ones(m.sum()), tk[m] - end])
            coef = np.linalg.lstsq(A, rk[m], rcond=None)[0]
            p0, v = coef[0], coef[1]
            n0 = np.linalg.norm(p0)
            if n0 <= 0:
                continue
            rate = np.linalg.norm(v - (v @ p0) / n0 ** 2 * p0) / n0
            s_end = float(np.min(sk[m]))
            # where another of the tracks is present (the other half of a split pass), it
            # is the object's direction: the extrapolation stops there
            others = [busy[o] for o in tracks if o != k]
            others = np.unique(np.concatenate(others)) if others else np.zeros(0)
            if forward:
                a, b = np.searchsorted(ts, end, "right"), np.searchsorted(ts, end + c.extend_s,
                                                                          "right")
            else:
                a, b = np.searchsorted(ts, end - c.extend_s, "left"), np.searchsorted(ts, end,
                                                                                      "left")
            rows = order[a:b]
            if not len(rows):
                continue
            ft, inv = np.unique(t[rows], return_inverse=True)
            seq = range(len(ft)) if forward else range(len(ft) - 1, -1, -1)
            last = 0.0
            for i in seq:
                dt = abs(ft[i] - end)
                if dt - last > c.extend_coast_s:
                    break
                if len(others) and np.any(np.isclose(others, ft[i], rtol=0, atol=1e-6)):
                    break
                rr = rows[inv == i]
                rr = rr[track_id[rr] != k]
                if not len(rr):
                    continue
                pred = _unit(p0 + v * (ft[i] - end))
                grow = c.extend_rate_fraction * rate * dt + 0.5 * acc * dt ** 2
                if grow > np.radians(c.extend_max_deg):
                    break  # the prediction no longer says where the object is
                r = sig + grow + 0.5 * s_end
                d = _angle(rays[rr], pred[None, :])
                ok = (d <= r) & size_ok(size_rad[rr], s_end)
                ok[ok] = _beside_best(t[rr[ok]], rays[rr[ok]], size_rad[rr[ok]], d[ok], s_end,
                                      sig, floor)
                ok &= owner[rr] < 0   # one another path claimed may still be the nearest
                if ok.any():
                    owner[rr[ok]] = k
                    last = dt
    return owner


def inside_larger_blob(df: pd.DataFrame, rows: np.ndarray | None = None) -> np.ndarray:
    """(N,) bool: detections whose box lies inside the box of a larger detection of the same
    frame (same video and frame index; boxes from ``bbox_*_px``, areas from ``area_px``);
    with ``rows`` (positions in ``df``) only those are tested, the others are False.

    The detector measures such a blob on its own only where it is clear of the larger
    object's pixels (:func:`skyfix.detect.core._covers`): a bird in the open sky of a close
    aircraft's box, an aircraft in a tree crown's box, not a piece of the larger object.
    """
    cols = ["video", "frame_index", "bbox_x_px", "bbox_y_px", "bbox_w_px", "bbox_h_px",
            "area_px"]
    out = np.zeros(len(df), bool)
    if len(df) < 2 or any(c not in df.columns for c in cols):
        return out
    d = df[cols].reset_index(drop=True)
    d["row"] = np.arange(len(d))
    q = d if rows is None else d.iloc[np.asarray(rows, np.int64)]
    if not len(q):
        return out
    # the tested rows against every blob of their frame
    m = q.merge(d, on=["video", "frame_index"], suffixes=("", "_o"))
    inner = ((m["area_px_o"] > m["area_px"]) & (m["bbox_x_px_o"] <= m["bbox_x_px"])
             & (m["bbox_y_px_o"] <= m["bbox_y_px"])
             & (m["bbox_x_px"] + m["bbox_w_px"] <= m["bbox_x_px_o"] + m["bbox_w_px_o"])
             & (m["bbox_y_px"] + m["bbox_h_px"] <= m["bbox_y_px_o"] + m["bbox_h_px_o"]))
    out[m.loc[inner, "row"].to_numpy()] = True
    return out


def merged_blobs(t_unix_s: np.ndarray, area_px: np.ndarray, track_id: np.ndarray,
                 part_of_track: np.ndarray, tracks, ratio: float, window_s: float,
                 min_detections: int = 5) -> np.ndarray:
    """Detections of the given tracks (or their parts) whose blob is the object plus clutter.

    A blob whose area exceeds ``ratio`` times the lower quartile of the areas of its track's
    own detections within ``window_s`` of it (at least ``min_detections`` of them; the
    quartile, not the median, because a merge can last longer than the other half of the
    window: merges only ever add area) is no image of the object alone: an aircraft's
    image grows with (range before / range now)^2, a few times over a second and a half
    even on a close pass, while a tree, a cloud edge or a ground object it passes merges
    into one blob tens of times its size in a frame. Such a blob's centroid is
    not the object's direction.

    Returns
    -------
    (N,) bool mask.
    """
    t = np.asarray(t_unix_s, float)
    a = np.asarray(area_px, float)
    out = np.zeros(len(t), bool)
    if ratio <= 0 or window_s <= 0 or len(t) == 0:
        return out
    for k in [int(v) for v in tracks]:
        own = np.nonzero(track_id == k)[0]
        if len(own) < min_detections:
            continue
        own = own[np.argsort(t[own], kind="stable")]
        to, ao = t[own], a[own]
        rows = np.nonzero((track_id == k) | (part_of_track == k))[0]
        lo = np.searchsorted(to, t[rows] - window_s, "left")
        hi = np.searchsorted(to, t[rows] + window_s, "right")
        for r, x, y in zip(rows, lo, hi):
            if y - x < min_detections or not np.isfinite(a[r]):
                continue
            q = float(np.nanquantile(ao[x:y], 0.25))
            if q > 0 and a[r] > ratio * q:
                out[r] = True
    return out


def structure_merges(t_unix_s: np.ndarray, rays: np.ndarray, area_px: np.ndarray,
                     size_rad: np.ndarray, track_id: np.ndarray, part_of_track: np.ndarray,
                     tracks, aircraft: np.ndarray, rad_px: float, config) -> np.ndarray:
    """Blobs of an aircraft merged with static structure, whose centroid is off its path.

    Parameters
    ----------
    t_unix_s : (N,) detection times (s)
    rays : (N, 3) unit ENU rays
    area_px : (N,) blob areas (pixels)
    size_rad : (N,) blob angular sizes (rad, :func:`~skyfix.identify.track.blob_size_rad`)
    track_id, part_of_track : (N,) after the gated path
    tracks : ids of the aircraft tracks
    aircraft : (N,) bool, the detections labelled aircraft so far
    rad_px : angular size of a pixel (rad, :func:`~skyfix.identify.track.rad_per_px`)
    config : DecisionConfig (``structure_*`` fields)

    Returns
    -------
    (N,) bool mask of the detections labelled aircraft that are the aircraft merged with
    something that does not move with it (a tree, the treeline, a building): for an aircraft
    track ``k``, a detection labelled aircraft (``k``'s own, one of its parts, or one of
    another aircraft track) at time t is such a merge when

    * its area exceeds ``structure_area_ratio`` times the lower quartile of the areas of
      ``k``'s own detections within ``merged_window_s`` of t (merges only add area; an
      aircraft's own image grows smoothly, as 1 / range^2), and
    * its direction lies off ``k``'s path at t by more than ``structure_offset_fraction``
      times ``k``'s blob size there plus ``structure_offset_px`` pixels (centroid noise),
      yet within its own half size plus ``k``'s size (it holds the aircraft): the structure
      pulls the centroid toward itself, by a fraction of the merged blob's extent.

    A merge begins (or ends) with a jump in area: such a detection is taken only where the
    nearest of ``k``'s own detections that is no such candidate, within ``structure_step_s``
    before it (or after it), is ``structure_area_ratio`` times smaller, or where it
    continues a run of taken ones (no gap over ``structure_step_s``) that stays that many
    times larger than that blob. A close pass grows smoothly, however large it gets, and its
    path, extrapolated over a second, is outrun by its turn: it has no such jump.

    Another aircraft track's detections are candidates when it lies within ``k``'s span and,
    over ``structure_fit_s`` either side of the detection, moved less than
    ``structure_anchor_ratio`` times ``k``'s own motion over the same stretch (the
    merged blob is anchored to the structure: the tracker may follow it as a track of its
    own while the aircraft's track goes on beside it).

    ``k``'s path and size at t come from its own detections within ``structure_fit_s`` of t
    that are not themselves too large (the same area test, or grown from such a one by less
    than sqrt(``structure_area_ratio``) per ``structure_step_s``: an approach), a line in
    time (a quadratic when they lie on both sides of t and there are at least 6), without
    the detection itself. Such a blob is no image of the aircraft alone, and its centroid is not the
    aircraft's direction (fusion would take it for that). An aircraft track at least half of
    whose detections are such merges is the merge, followed as a track: all of it is taken.
    """
    c = config
    t = np.asarray(t_unix_s, float)
    a = np.asarray(area_px, float)
    out = np.zeros(len(t), bool)
    ratio, frac = c.structure_area_ratio, c.structure_offset_fraction
    if ratio <= 0 or len(t) == 0:
        return out
    w_a, w_p = c.merged_window_s, c.structure_fit_s
    noise = c.structure_offset_px * rad_px
    aircraft = np.asarray(aircraft, bool)
    for k in [int(v) for v in tracks]:
        own = np.nonzero(track_id == k)[0]
        if len(own) < 8:
            continue
        own = own[np.argsort(t[own], kind="stable")]
        to, ao, ro, so = t[own], a[own], rays[own], size_rad[own]
        lo = np.searchsorted(to, to - w_a, "left")
        hi = np.searchsorted(to, to + w_a, "right")
        q_own = np.array([np.nanquantile(ao[x:y], 0.25) for x, y in zip(lo, hi)])
        clean = ao <= ratio * q_own
        # an approach grows smoothly: a blob that grew from a clean one by less than
        # sqrt(ratio) within structure_step_s is clean too (forward, then backward)
        step = math.sqrt(ratio)
        for seq in (range(1, len(to)), range(len(to) - 2, -1, -1)):
            for i in seq:
                p = i - 1 if seq.step == 1 else i + 1
                if not clean[i] and clean[p] and abs(to[i] - to[p]) <= c.structure_step_s \
                        and ao[i] <= step * ao[p]:
                    clean[i] = True
        # candidates: labelled aircraft within k's span: k's own, its parts, and the
        # detections of other tracks that lie inside k's span and move slower than k there
        # (a merge is anchored to the structure; a track that carries the aircraft on
        # after k stopped on the structure is not)
        mine = aircraft & (t >= to[0]) & (t <= to[-1]) & ((track_id == k) | (part_of_track == k))
        for j in np.unique(track_id[aircraft & (track_id >= 0) & (track_id != k)]):
            rj = np.nonzero(track_id == j)[0]
            tj = t[rj]
            if tj.min() <= to[0] or tj.max() >= to[-1]:
                continue
            rj = rj[np.argsort(tj, kind="stable")]
            tj = t[rj]
            # j's motion and k's over the same stretch, around each of j's detections
            a0 = np.searchsorted(tj, tj - w_p, "left")
            a1 = np.searchsorted(tj, tj + w_p, "right") - 1
            ends = np.concatenate([tj[a0], tj[a1]])
            pk = _unit(np.column_stack([np.interp(ends, to, ro[:, i]) for i in range(3)]))
            moved_k = _angle(pk[:len(rj)], pk[len(rj):])
            moved_j = _angle(rays[rj[a0]], rays[rj[a1]])
            slow = (a1 > a0) & (moved_j < c.structure_anchor_ratio * moved_k)
            mine[rj[slow & aircraft[rj]]] = True
        cand = np.nonzero(mine)[0]
        if not len(cand):
            continue
        cand = cand[np.argsort(t[cand], kind="stable")]
        x0 = np.searchsorted(to, t[cand] - w_a, "left")
        x1 = np.searchsorted(to, t[cand] + w_a, "right")
        elig = np.zeros(len(cand), bool)
        for i, (r, xa, xb) in enumerate(zip(cand, x0, x1)):
            if xb - xa < 5 or not np.isfinite(a[r]):
                continue
            q = float(np.nanquantile(ao[xa:xb], 0.25))
            if not (q > 0 and a[r] > ratio * q):
                continue
            m = clean & (np.abs(to - t[r]) <= w_p) & (own != r)
            if m.sum() < 4:
                continue
            dt = to[m] - t[r]
            quad = m.sum() >= 6 and dt.min() < 0 < dt.max()
            A = np.column_stack([np.ones(len(dt)), dt] + ([dt * dt] if quad else []))
            coef = np.linalg.lstsq(A, ro[m], rcond=None)[0]
            pred = coef[0] / max(float(np.linalg.norm(coef[0])), 1e-300)
            off = float(_angle(rays[r], pred))
            s_ref = float(np.median(so[m]))
            elig[i] = off > frac * s_ref + noise and off <= 0.5 * size_rad[r] + s_ref
        if not elig.any():
            continue
        # a merge begins (ends) with a jump in area: against a blob of k that is not one
        # within structure_step_s before (after) it, and stays that many times larger
        # while it lasts (a close pass grows smoothly: no jump, however large it gets)
        base_rows = own[~np.isin(own, cand[elig])]
        tb, ab = t[base_rows], a[base_rows]
        ce, te = cand[elig], t[cand[elig]]
        for sgn in (1, -1):
            seq = range(len(ce)) if sgn == 1 else range(len(ce) - 1, -1, -1)
            chain, last = None, None
            for i in seq:
                r, tr_ = ce[i], te[i]
                lo_t, hi_t = (tr_ - c.structure_step_s, tr_) if sgn == 1 else \
                    (tr_, tr_ + c.structure_step_s)
                w = np.nonzero((tb >= lo_t) & (tb <= hi_t) & np.isfinite(ab))[0]
                if len(w):
                    base = float(ab[w[np.argmin(np.abs(tb[w] - tr_))]])  # the nearest
                    chain = base if a[r] >= ratio * base else None
                elif chain is not None and (last is None
                                            or abs(tr_ - last) > c.structure_step_s
                                            or a[r] < ratio * chain):
                    chain = None
                if chain is not None:
                    out[r] = True
                    last = tr_
    # a track most of whose blobs are such merges is the merge itself: all of it goes
    for j in [int(v) for v in tracks]:
        rj = np.nonzero(track_id == j)[0]
        if len(rj) and out[rj].sum() >= 0.5 * len(rj):
            out[rj[aircraft[rj]]] = True
            out[np.nonzero((part_of_track == j) & aircraft)[0]] = True
    return out


def lag_ghosts(t_unix_s: np.ndarray, rays: np.ndarray, size_rad: np.ndarray,
               track_id: np.ndarray, tracks, rad_px: float, config) -> list[int]:
    """Aircraft tracks that retrace another aircraft track's path a moment later: the
    frame-difference ghost of that aircraft.

    Parameters
    ----------
    t_unix_s : (N,) detection times (s)
    rays : (N, 3) unit ENU rays
    size_rad : (N,) blob angular sizes (rad)
    track_id : (N,) track of each detection (-1: none)
    tracks : ids of the aircraft tracks
    rad_px : angular size of a pixel (rad)
    config : DecisionConfig (``ghost_*`` fields)

    Returns
    -------
    Ids of the tracks ``j`` (of ``tracks``) that are ghosts of another, ``k``: a detector
    that differences against a frame some time back (detect's lag mode, 1 s and 3 s by
    default) sees the object also where it was then, in the reference frame, a blob that
    follows the object's path at that delay. ``j`` lasts at most ``ghost_duration_ratio``
    times ``k``'s duration, and at least ``ghost_path_fraction_min`` of its detections lie
    within ``ghost_path_fraction`` of ``k``'s blob size (plus ``structure_offset_px``
    pixels) of where ``k`` was ``ghost_min_delay_s`` to ``ghost_max_delay_s`` before.
    Another aircraft on the same path behind it would have to keep inside that fraction of
    the first one's size all along.
    """
    c = config
    t = np.asarray(t_unix_s, float)
    tracks = [int(v) for v in tracks]
    if c.ghost_max_delay_s <= 0 or len(tracks) < 2:
        return []
    noise = c.structure_offset_px * rad_px
    own = {}
    for k in tracks:
        r = np.nonzero(track_id == k)[0]
        own[k] = r[np.argsort(t[r], kind="stable")]
    ghosts = []
    for j in tracks:
        rj = own[j]
        if len(rj) < 3:
            continue
        dj = t[rj[-1]] - t[rj[0]]
        for k in tracks:
            rk = own[k]
            if k == j or len(rk) < 3 or dj > c.ghost_duration_ratio * (t[rk[-1]] - t[rk[0]]):
                continue
            tk = t[rk]
            if t[rj[0]] < tk[0] + c.ghost_min_delay_s or t[rj[-1]] > tk[-1] + c.ghost_max_delay_s:
                continue
            near = 0
            for r in rj:
                a = np.searchsorted(tk, t[r] - c.ghost_max_delay_s, "left")
                b = np.searchsorted(tk, t[r] - c.ghost_min_delay_s, "right")
                if b <= a:
                    continue
                d = _angle(rays[rk[a:b]], rays[r][None, :])
                i = int(np.argmin(d))
                if d[i] <= c.ghost_path_fraction * size_rad[rk[a + i]] + noise:
                    near += 1
            if near >= c.ghost_path_fraction_min * len(rj):
                ghosts.append(j)
                break
    return ghosts


def shape_features(tr: pd.DataFrame, decision) -> pd.DataFrame:
    """:func:`skyfix.identify.track.track_features` of the tracks of ``tr`` without their
    blobs merged with clutter (:func:`merged_blobs` with the decision's
    ``merged_area_ratio`` and ``merged_window_s``, on every track).

    Such a blob (a tree the object passed, tens of times its area) has the clutter's
    centroid: a few of them, each a jump to the tree and back, halve a track's straightness
    and raise its wobble. Measured (2026-12-12, BENCHMARKS.md identify "shape features"):
    three_sites seeds 1, 3, 4 lost a helicopter or a jet pass at one site that way
    (recall 75 / 94.5 / 91.8 %, with these features 96.7 / 98.2 / 98.9 %).
    """
    tid = tr["track_id"].to_numpy()
    if "area_px" in tr and decision.merged_area_ratio > 0 and (tid >= 0).any():
        mb = merged_blobs(tr["t_unix_s"].to_numpy(float), tr["area_px"].to_numpy(float), tid,
                          np.full(len(tid), -1), np.unique(tid[tid >= 0]),
                          decision.merged_area_ratio, decision.merged_window_s)
        if mb.any():
            return track_features(tr.assign(track_id=np.where(mb, -1, tid)))
    return track_features(tr)


def _leave_tracks(mask: np.ndarray, tid: np.ndarray, part: np.ndarray, cls: np.ndarray,
                  conf: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The detections in ``mask`` leave their tracks and are other (confidence 0.5; ``cls``
    and ``conf`` are set in place). Returns new ``track_id``, ``part_of_track`` (the same
    arrays when ``mask`` is empty)."""
    if not mask.any():
        return tid, part
    tid, part = tid.copy(), part.copy()
    tid[mask] = -1
    part[mask] = -1
    cls[mask] = "other"
    conf[mask] = 0.5
    return tid, part


def identify_site(df: pd.DataFrame, config: IdentifyConfig | None = None,
                  classifier: Classifier | None = None, *, site: str | None = None,
                  file=None, force_aircraft: dict[int, float] | None = None,
                  force_other: Iterable[int] = ()) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Track, classify and decide one site's detections.

    Parameters
    ----------
    df : detection table (docs/architecture.md); ``crop_png`` is used when present
    config : IdentifyConfig (defaults if None)
    classifier : a loaded Classifier (the config's model if None)
    site : site name (selects the site's boundary band)
    force_aircraft : {track_id: confidence} decided aircraft whatever their score (tracks
        that another site confirmed, :mod:`skyfix.identify.confirm`); the steps after the
        decision (ghosts, the gated path, merged blobs) then treat them as aircraft
    force_other : track ids decided other (confidence 0.5) whatever their score: weak
        aircraft tracks that no other site supports (:func:`skyfix.identify.confirm.
        unsupported_tracks`)

    Returns
    -------
    (detections, tracks): detections without ``crop_png`` plus track_id, part_of_track,
    class, confidence (same row order as ``df``); one row per track with features, votes,
    class, confidence. A second blob of a tracked object in the same frame has track_id -1,
    part_of_track = the track, and the track's class. A blob of an aircraft track many times
    its area (:func:`merged_blobs`: the aircraft merged with clutter) has track_id and
    part_of_track -1 and class other.
    """
    config = config or IdentifyConfig()
    if config.method == "paper":
        return _identify_paper(df, config, classifier, site=site, file=file)
    return _decide_site(_site_state(df, config, classifier, site=site, file=file), config,
                        force_aircraft, force_other)


@dataclass
class _SiteState:
    """What :func:`identify_site` (method "track") computes before its decision; none of it
    depends on ``force_aircraft`` or ``force_other``. :func:`_decide_site` decides from it as
    often as needed (the cross-site confirmation decides a site again with the confirmed
    tracks as aircraft and the unsupported ones as other)
    and changes nothing in it. It holds no crops (the CNN has voted): about 200 bytes a
    detection, where the detection table with its crops has some 3 KiB."""

    site: str
    tr: pd.DataFrame         # the tracker's output: detections without crop_png, track ids
    still: np.ndarray        # (N,) bool: detections of still pieces
    rays: np.ndarray         # (N, 3) unit ENU rays
    size_rad: np.ndarray     # (N,) blob angular sizes
    rad_px: float            # angular size of a pixel
    feats: pd.DataFrame      # one row per track: shape features, still_piece, crosses_band
    prob_all: np.ndarray     # (N,) CNN aircraft probabilities (NaN: not asked, unreadable)
    votes: dict = field(default_factory=dict)  # track_id -> probabilities of its vote rows
    threshold: float = 0.5   # the classifier's
    band: bool = False       # the site has a boundary band
    incomplete: list = field(default_factory=list)  # df.attrs["incomplete_videos"]


def _tracked(df: pd.DataFrame, config: IdentifyConfig, classifier: Classifier | None,
             site: str | None, file):
    """The part of :func:`identify_site` both methods share: checks, the tracker, rays,
    track features. Returns (site, band, classifier, tr, still, rays, crops, in_band,
    feats)."""
    missing = [c for c in REQUIRED_COLUMNS if c not in df.columns]
    if missing:
        raise DataError(file, f"detection table lacks columns {missing} "
                        f"(expected the schema of docs/architecture.md)")
    site = site or (str(df["site"].iloc[0]) if "site" in df and len(df) else "")
    band = config.band_for(site)
    if config.cnn_scope == "band" and band is None:
        raise ConfigError(None, "cnn_scope", f"a band for site {site!r}")
    if classifier is None:
        classifier = Classifier(config.model, threads=config.threads)
    tr, still = track_with_still_pieces(df.drop(columns=["crop_png"], errors="ignore"),
                                        config.tracker)
    rays = rays_of(tr)
    tid = tr["track_id"].to_numpy()
    if "crop_png" in df:
        crops = df["crop_png"].to_numpy(object)
    else:
        crops = np.full(len(df), None, object)
        if len(df):
            log.warning("%s: detections have no crop_png column: the CNN cannot vote and "
                        "every track will be 'other'", file or site)
    in_band = band.contains(rays) if band is not None else np.ones(len(df), bool)
    feats = shape_features(tr, config.decision)
    # still pieces cut off moving tracks (cut_where_it_stops): static clutter
    still_ids = set(np.unique(tid[still & (tid >= 0)]).tolist())
    feats["still_piece"] = feats["track_id"].isin(still_ids).to_numpy(bool)
    feats["crosses_band"] = [bool(band.crossed_by(rays[np.sort(np.nonzero(tid == k)[0])]))
                             if band is not None else True for k in feats["track_id"]]
    return site, band, classifier, tr, still, rays, crops, in_band, feats


def _part_of_track(tr: pd.DataFrame) -> np.ndarray:
    return tr["part_of_track"].to_numpy() if "part_of_track" in tr else np.full(len(tr), -1)


def _site_state(df: pd.DataFrame, config: IdentifyConfig, classifier: Classifier | None = None,
                *, site: str | None = None, file=None) -> _SiteState:
    """The tracker, the features and the CNN's votes of one site (method "track"): what
    :func:`_decide_site` decides from."""
    site, band, classifier, tr, still, rays, crops, in_band, feats = _tracked(
        df, config, classifier, site, file)
    t = tr["t_unix_s"].to_numpy(float)
    tid = tr["track_id"].to_numpy()
    prob_all = np.full(len(df), np.nan)
    votes: dict[int, np.ndarray] = {}
    want: list[int] = []
    owners: list[int] = []
    order = np.argsort(t, kind="stable")
    tid_sorted = tid[order]
    for k in feats["track_id"]:
        idx = order[tid_sorted == k]
        if config.cnn_scope == "band":
            idx = idx[in_band[idx]]
        sel = _vote_rows(idx, config.max_votes_per_track)
        want += sel.tolist()
        owners += [int(k)] * len(sel)
    part = _part_of_track(tr)
    untracked = np.nonzero((tid < 0) & (part < 0))[0]
    if config.cnn_scope == "band":
        untracked = untracked[in_band[untracked]]
    want_all = np.asarray(want + untracked.tolist(), np.int64)
    if len(want_all):
        prob_all[want_all] = classifier.predict_proba(list(crops[want_all]))
    owners_arr = np.asarray(owners, np.int64)
    want_arr = np.asarray(want, np.int64)
    for k in feats["track_id"]:
        votes[int(k)] = prob_all[want_arr[owners_arr == k]]
    return _SiteState(site=site, tr=tr, still=still, rays=rays, size_rad=blob_size_rad(tr),
                      rad_px=rad_per_px(tr), feats=feats, prob_all=prob_all, votes=votes,
                      threshold=classifier.threshold, band=band is not None,
                      incomplete=list(df.attrs.get("incomplete_videos", [])))


def _decide_site(state: _SiteState, config: IdentifyConfig,
                 force_aircraft: dict[int, float] | None = None,
                 force_other: Iterable[int] = ()) -> tuple[pd.DataFrame, pd.DataFrame]:
    """The decision of :func:`identify_site` (method "track") from a :class:`_SiteState`:
    track classes, the confirmed tracks (``force_aircraft``), the unsupported ones
    (``force_other``), ghosts, the gated path, merged
    blobs. Returns (detections, tracks) as identify_site does; ``state`` is not changed
    (every array that a step changes is copied first)."""
    tr, still, rays = state.tr, state.still, state.rays
    t = tr["t_unix_s"].to_numpy(float)
    tid = tr["track_id"].to_numpy()
    part = _part_of_track(tr)
    prob_all = state.prob_all
    cls = np.full(len(tr), "other", object)
    conf = np.zeros(len(tr))
    feats = decide_tracks(state.feats, state.votes, state.threshold, config)  # a copy
    if state.band and config.cnn_scope == "band":
        never = ~feats["crosses_band"].to_numpy(bool)
        feats.loc[never, "class"] = "other"
    if force_aircraft:
        fm = feats["track_id"].isin(list(force_aircraft)).to_numpy()
        feats.loc[fm, "class"] = "aircraft"
        feats.loc[fm, "confidence"] = feats.loc[fm, "track_id"].map(force_aircraft)
    fo = feats["track_id"].isin(list(force_other)).to_numpy()
    feats.loc[fo, "class"] = "other"
    feats.loc[fo, "confidence"] = 0.5
    tc = dict(zip(feats["track_id"], feats["class"]))
    tconf = dict(zip(feats["track_id"], feats["confidence"]))
    for k in feats["track_id"]:
        m = tid == k
        cls[m] = tc[k]
        conf[m] = tconf[k]
    for k in feats["track_id"]:  # second blobs of a tracked object take its class
        m = part == k
        cls[m] = tc[k]
        conf[m] = tconf[k]
    u = (tid < 0) & (part < 0)
    pu = np.nan_to_num(prob_all[u], nan=0.0)
    # (untracked_min_prob >= 1: off, untracked detections are aircraft only on the
    # gated path of an aircraft track, below)
    air = (pu >= config.decision.untracked_min_prob) & (config.decision.untracked_min_prob < 1)
    cls[np.nonzero(u)[0][air]] = "aircraft"
    conf[u] = np.where(air, pu, np.where(np.isfinite(prob_all[u]), 1 - pu, 0.5))
    # an aircraft track that retraces another's path a moment later is its
    # frame-difference ghost (the object in the reference frame)
    air_k = [int(k) for k, v in tc.items() if v == "aircraft"]
    size_rad, rad_px = state.size_rad, state.rad_px  # the steps below change ids only
    ghosts = lag_ghosts(t, rays, size_rad, tid, air_k, rad_px, config.decision)
    if ghosts:
        g = np.isin(tid, ghosts) | np.isin(part, ghosts)
        cls[g] = "other"
        conf[g] = 0.5
        for k in ghosts:
            tc[k] = "other"
        gm = feats["track_id"].isin(ghosts).to_numpy()
        feats.loc[gm, "class"] = "other"
        feats.loc[gm, "confidence"] = 0.5
    # the aircraft's gated path: blobs of other tracks (a tree it passes over, the other
    # half of a split close pass) or none that contain its direction become its parts
    air_k = [int(k) for k, v in tc.items() if v == "aircraft"]
    owner = gated_path(t, rays, size_rad, tid, air_k, config.decision)
    take = (owner >= 0) & (tid >= 0) & np.isin(tid, air_k, invert=True)
    take |= (owner >= 0) & (tid < 0) & ((part < 0) | np.isin(part, air_k, invert=True))
    take &= ~still  # the clutter an aircraft track stopped on is not the aircraft
    tid0, part0 = tid, part
    if take.any():
        tid = tid.copy()
        part = part.copy()
        tid[take] = -1
        part[take] = owner[take]
        cls[take] = "aircraft"
        conf[take] = [tconf[k] for k in owner[take]]
    dc = config.decision
    if "area_px" in tr and air_k:
        area = tr["area_px"].to_numpy(float)
        # the aircraft merged with clutter: out of the track (fuse would take its
        # centroid for the aircraft's direction), and not an image of the aircraft
        if dc.merged_area_ratio > 0:
            tid, part = _leave_tracks(
                merged_blobs(t, area, tid, part, air_k, dc.merged_area_ratio,
                             dc.merged_window_s), tid, part, cls, conf)
        # the aircraft merged with a tree or a building: a larger blob off its path
        if dc.structure_area_ratio > 0:
            tid, part = _leave_tracks(
                structure_merges(t, rays, area, size_rad, tid, part, air_k,
                                 cls == "aircraft", rad_px, dc), tid, part, cls, conf)
    if air_k:
        # a blob inside a larger blob's box that the detector measured on its own is a
        # separate object (a bird in a close aircraft's box), not a part of the aircraft
        inner = (part >= 0) & (tid < 0) & (cls == "aircraft")
        inner &= inside_larger_blob(tr, np.flatnonzero(inner))
        if inner.any():
            part = part.copy()
            part[inner] = -1
            cls[inner] = "other"
            conf[inner] = 0.5
    if tid is not tid0 or part is not part0:
        tr = tr.copy()
        tr["track_id"] = tid
        tr["part_of_track"] = part
    out = tr.copy()
    out["class"] = pd.Series(cls, index=out.index, dtype="string")
    out["confidence"] = np.clip(conf, 0, 1)
    if "site" not in feats:
        feats.insert(0, "site", state.site)
    return out, feats


def _identify_paper(df: pd.DataFrame, config: IdentifyConfig, classifier: Classifier | None,
                    *, site: str | None = None, file=None) -> tuple[pd.DataFrame, pd.DataFrame]:
    """identify_site with method "paper" (paper section 3.3: the CNN on band detections,
    hue correlation spreads the label)."""
    site, band, classifier, tr, still, rays, crops, in_band, feats = _tracked(
        df, config, classifier, site, file)
    t = tr["t_unix_s"].to_numpy(float)
    tid = tr["track_id"].to_numpy()
    cls = np.full(len(df), "other", object)
    prob_all = np.full(len(df), np.nan)
    rows = np.nonzero(in_band)[0]
    prob_all[rows] = classifier.predict_proba(list(crops[rows]))
    seed = np.nan_to_num(prob_all, nan=0.0) >= classifier.threshold
    hists = hue_histograms(crops, config.hue.bins)
    label = hue_screen(t, hists, seed, threshold=config.hue.threshold,
                       window_s=config.hue.window_s)
    cls[label] = "aircraft"
    conf = np.where(np.isfinite(prob_all), np.where(label, prob_all, 1 - prob_all),
                    np.where(label, config.hue.threshold, 0.5))
    fr = []
    for k in feats["track_id"]:
        m = tid == k
        fr.append(float(np.mean(label[m])))
    feats["aircraft_fraction"] = fr
    feats["n_votes"] = [int(np.sum(np.isfinite(prob_all[tid == k]))) for k in feats["track_id"]]
    feats["cnn_mean_prob"] = [float(np.nanmean(prob_all[tid == k]))
                              if np.isfinite(prob_all[tid == k]).any() else np.nan
                              for k in feats["track_id"]]
    feats["class"] = np.where(feats["aircraft_fraction"] >= 0.5, "aircraft", "other")
    feats["confidence"] = np.where(feats["class"] == "aircraft", feats["aircraft_fraction"],
                                   1 - feats["aircraft_fraction"])
    out = tr.copy()
    out["class"] = pd.Series(cls, index=out.index, dtype="string")
    out["confidence"] = np.clip(conf, 0, 1)
    if "site" not in feats:
        feats.insert(0, "site", site)
    return out, feats


def _read_site(out_dir: Path, site: str) -> pd.DataFrame:
    try:
        from skyfix.detect import read_detections
    except ImportError:  # detect not installed in this checkout: read the files directly
        read_detections = None
    if read_detections is not None:
        return read_detections(out_dir, site)
    d = out_dir / "detect" / site
    files = sorted(d.glob("*.parquet"))
    if not files:
        raise DataError(d, "no detections for this site (run 'skyfix detect' first)")
    return pd.concat([pd.read_parquet(f) for f in files], ignore_index=True)


def _write_parquet(df: pd.DataFrame, path: Path, complete: bool) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pa.Table.from_pandas(df, preserve_index=False)
    meta = dict(table.schema.metadata or {})
    meta[b"skyfix:complete"] = b"true" if complete else b"false"
    table = table.replace_schema_metadata(meta)
    tmp = path.with_name(path.name + ".tmp")
    pq.write_table(table, tmp)
    tmp.replace(path)


def identify_run(out_dir: str | Path, survey=None, *, config: IdentifyConfig | dict | str | Path
                 | None = None, progress: bool = True, workers: int | None = 1
                 ) -> dict[str, Path]:
    """Run identify on every site of a run folder.

    Parameters
    ----------
    out_dir : the run folder (has ``detect/<site>/``)
    survey : a Survey, a survey.toml path, or None (sites = folders under OUT/detect)
    config : IdentifyConfig, a dict, a TOML path, or None (the survey's ``[identify]`` table
        if it has one, else defaults)
    progress : log one line per site
    workers : processes, one site each (default 1; None: one per site up to the CPU count);
        the results do not depend on it

    Returns
    -------
    {site: path of OUT/identify/<site>.parquet}; ``<site>_tracks.csv`` lies beside it.
    """
    out_dir = Path(out_dir)
    if survey is not None and not hasattr(survey, "sites"):
        from skyfix.survey import load_survey

        survey = load_survey(survey)
    if isinstance(config, (str, Path)):
        config = load_identify_config(config)
    elif isinstance(config, dict):
        config = IdentifyConfig.from_dict(config)
    elif config is None:
        extra = getattr(survey, "extra", {}) or {}
        config = (IdentifyConfig.from_dict(extra["identify"], survey.path, "identify")
                  if isinstance(extra.get("identify"), dict) else IdentifyConfig())
    if survey is not None:
        sites = [s.name for s in survey.sites]
    else:
        ddir = out_dir / "detect"
        if not ddir.is_dir():
            raise DataError(ddir, "no detections (run 'skyfix detect' first)")
        sites = sorted(p.name for p in ddir.iterdir() if p.is_dir())
        if not sites:
            raise DataError(ddir, "no site folders (run 'skyfix detect' first)")
    idir = out_dir / "identify"
    idir.mkdir(parents=True, exist_ok=True)
    n_workers = min(len(sites), os.cpu_count() or 1) if workers is None else min(workers,
                                                                               len(sites))
    result = {}
    clf = None  # the model, loaded once in this process where it is used here
    # the cross-site confirmation decides some sites again: the first pass keeps what the
    # decision starts from (tracks, features, CNN votes; no crops), not to redo it
    keep = survey is not None and config.method == "track" and config.confirm.enabled
    if n_workers > 1:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        # one process per site: the tracker is Python per detection; spawn, as detect does
        with ProcessPoolExecutor(n_workers, mp_context=mp.get_context("spawn")) as pool:
            done = list(pool.map(_identify_one, [out_dir] * len(sites), sites,
                                 [config] * len(sites), [None] * len(sites),
                                 [keep] * len(sites)))
    else:
        clf = Classifier(config.model, threads=config.threads)
        done = [_identify_one(out_dir, site, config, clf, keep) for site in sites]
    states = {}
    for site, p, line, state in done:
        result[site] = p
        if state is not None:
            states[site] = state
        if progress:  # a progress line, as the other stages print theirs (not a warning)
            print(line, file=sys.stderr, flush=True)
    del done
    if keep:
        forced, by, unsupported, notes = _confirm_run(idir, survey, sites, config)
        again = [s for s in sites if s in forced or s in unsupported]
        for site in [s for s in states if s not in again]:
            del states[site]
        # decide those sites again with the confirmed tracks as aircraft (and the
        # unsupported ones as other): the steps after the decision (ghosts, gated path,
        # merged blobs) then apply to them too
        for site in again:
            _redecide_one(out_dir, site, config, states.pop(site), forced.get(site, {}),
                          by.get(site, {}), unsupported.get(site, ()))
        for note in notes:
            if progress:
                print(f"identify: {note}", file=sys.stderr, flush=True)
    return result


def _confirm_run(idir: Path, survey, sites: list[str], config: IdentifyConfig):
    """Cross-site confirmation (:mod:`skyfix.identify.confirm`) on the written tables of
    ``sites``, then the weak aircraft tracks no other site supports. Returns ({site:
    {track_id: confidence}} of the confirmed tracks, {site: {track_id: "site:track"}},
    {site: [track_id]} of the unsupported tracks, notes)."""
    import pyarrow.parquet as pq

    from skyfix.identify.confirm import confirm_across_sites, unsupported_tracks

    pos = {s.name: np.asarray(s.position_enu, float) for s in survey.sites}
    dets, tracks = {}, {}
    for site in sites:
        p, tp = idir / f"{site}.parquet", idir / f"{site}_tracks.csv"
        if site not in pos or not p.is_file() or not tp.is_file():
            continue
        dets[site] = pq.read_table(p).to_pandas()
        tracks[site] = pd.read_csv(tp)
    if len(dets) < 2:
        return {}, {}, {}, []
    new_dets, new_tracks, notes = confirm_across_sites(dets, tracks, pos, config.confirm)
    unsupported, notes2 = unsupported_tracks(new_dets, new_tracks, pos, config.confirm)
    forced, by = {}, {}
    for site, t in new_tracks.items():
        cb = t["confirmed_by"].astype(object)
        c = t[cb.where(cb.notna(), "").astype(str) != ""]
        if len(c):
            forced[site] = dict(zip(c["track_id"].astype(int), c["confidence"].astype(float)))
            by[site] = dict(zip(c["track_id"].astype(int), c["confirmed_by"].astype(str)))
    return forced, by, unsupported, notes + notes2


def _identify_one(out_dir: Path, site: str, config: IdentifyConfig, clf=None,
                  keep_state: bool = False):
    """identify one site of ``out_dir``; returns (site, parquet path, summary line, state):
    the :class:`_SiteState` its decision started from where ``keep_state`` (method "track"),
    else None."""
    if clf is None:
        clf = Classifier(config.model, threads=config.threads)
    df = _read_site(out_dir, site)
    if config.method == "paper":
        dets, tracks = identify_site(df, config, clf, site=site, file=out_dir / "detect" / site)
        state = None
        incomplete = df.attrs.get("incomplete_videos", [])
    else:
        state = _site_state(df, config, clf, site=site, file=out_dir / "detect" / site)
        del df  # the crops
        dets, tracks = _decide_site(state, config)
        incomplete = state.incomplete
    p, line = _write_site(out_dir, site, dets, tracks, incomplete)
    return site, p, line, state if keep_state else None


def _redecide_one(out_dir: Path, site: str, config: IdentifyConfig, state: _SiteState,
                  force_aircraft: dict[int, float], confirmed_by: dict[int, str],
                  force_other: Iterable[int] = ()):
    """decide one site again from its first pass's state with ``force_aircraft`` and
    ``force_other`` (see :func:`identify_site`) and write it; ``confirmed_by``: {track_id:
    "site:track"} for the tracks table's ``confirmed_by`` column (``force_other`` are its
    ``unsupported`` ones). Returns (site, parquet path, summary line)."""
    dets, tracks = _decide_site(state, config, force_aircraft, force_other)
    p, line = _write_site(out_dir, site, dets, tracks, state.incomplete, confirmed_by,
                          force_other)
    return site, p, line


def _write_site(out_dir: Path, site: str, dets: pd.DataFrame, tracks: pd.DataFrame,
                incomplete, confirmed_by: dict[int, str] | None = None,
                unsupported: Iterable[int] = ()):
    """Write OUT/identify/<site>.parquet and <site>_tracks.csv; returns (parquet path,
    summary line)."""
    idir = out_dir / "identify"
    if len(tracks):
        c = tracks["track_id"].map(confirmed_by or {}).astype(object)
        tracks["confirmed_by"] = c.where(c.notna(), "")
        tracks["unsupported"] = tracks["track_id"].isin(list(unsupported))
    p = idir / f"{site}.parquet"
    _write_parquet(dets, p, complete=not incomplete)
    tp = idir / f"{site}_tracks.csv"
    tmp = tp.with_name(tp.name + ".tmp")
    tracks.to_csv(tmp, index=False, float_format="%.6g")
    tmp.replace(tp)
    n_air = int((tracks["class"] == "aircraft").sum()) if len(tracks) else 0
    line = ("identify %s: %d detections, %d tracks, %d aircraft tracks, %d aircraft detections%s"
            % (site, len(dets), len(tracks), n_air, int((dets["class"] == "aircraft").sum()),
               " (INCOMPLETE videos: %s)" % incomplete if incomplete else ""))
    return p, line
