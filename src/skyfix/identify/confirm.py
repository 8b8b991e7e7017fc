"""Cross-site confirmation: a track one site's decision called "other" that another site's
track intersects, as one object with an aircraft's physics, is an aircraft.

A single camera has no range: a small aircraft far away (an 11 m light aircraft at 600 m is
a 3 px dot crossing 5-15 of its own blob sizes per second) and a bird nearby look alike to
the per-site decision (:func:`skyfix.identify.run.decide_tracks`), whose speed term is in
body lengths per second. Two sites hundreds of metres apart see the same aircraft along
rays that meet, all along the overlap, at one point that moves like an aircraft; a bird
near one site is not on the other site's rays, and birds seen by both move at bird speeds.

For every pair of tracks at two sites (a candidate: class other, at least
``min_detections`` detections, not a still piece nor faint and extended, mean CNN vote at least
``min_cnn_prob``;
a partner: a candidate or an aircraft track) overlapping by ``min_overlap_s``, the
candidate's rays are triangulated with the partner's interpolated to the same stamps. The
pair is one object when at ``min_consistent_fraction`` of the epochs both rays pass within
``max_residual_deg`` (plus the angular motion in ``clock_tolerance_s``, the sites' clocks)
of the point, the rays converge by ``min_convergence_deg``, and the point is in front of
both. It is an aircraft when its median height above the lowest site is at least
``min_height_m``, its speed (a straight-line fit over the overlap) at most
``max_speed_mps`` (two birds' nearly parallel rays meet far away, "moving" at hundreds of
m/s), and either its speed is at least ``min_speed_mps`` (with both tracks' straightness at
least ``min_fast_straightness``: a fast object cannot double back within seconds, a bird's
flitting track can) or its size (the candidate's blob size times range) at least
``min_size_m``. The size route only with an aircraft partner or
when both tracks go straight (straightness at least ``min_straightness``): two "other"
tracks that do not (a hover, a circle, a swaying crown) could be one tall tree or roof
corner seen from both sites, while a turning light aircraft qualifies by its speed. The
hover route takes two such tracks all the same when they meet for at least ``hover_min_s``
at a height from ``hover_min_height_m`` (above any tree or roof) to ``hover_max_height_m``
(below the clouds), at most ``hover_max_speed_mps`` (5 m/s; a bird flies at 10-20) and at
least ``hover_min_size_m`` across: a hovering helicopter, which neither site's decision calls
aircraft (it barely moves). Where
a third site has an aircraft track of the partner's object overlapping the candidate, the
candidate must not clearly miss that site's rays (consistent at under half of
``min_consistent_fraction``: two rays always meet somewhere in their epipolar plane; three
do not). Not clearly: a third camera a degree off, which the fuse stage refines later,
still meets the aircraft at 60-80 % of the epochs.

Both tracks then become aircraft (confidence 0.5 + half the consistent fraction), and
``confirmed_by`` in ``<site>_tracks.csv`` names the partner; a confirmed track can confirm
another in a second round. ``identify_run`` then decides those sites again with the
confirmed tracks as aircraft (:func:`skyfix.identify.run.identify_site`
``force_aircraft``), so the steps after the decision apply to them.

The other way round (:func:`unsupported_tracks`): an aircraft track that its site decided
with a confidence under ``weak_confidence`` and that no other site's track (aircraft or
candidate) meets as one object with an aircraft's physics becomes "other" (``unsupported``
in ``<site>_tracks.csv``; ``force_other``). Such a track is a marginal call of one camera
(a tree crown's top swaying at the horizon, a bird) that the other sites' rays do not
support, and it could not be located either. A track too short for the test (under
``min_detections``) has no support.
"""

from __future__ import annotations

import math
import numpy as np
import pandas as pd

from skyfix.identify.config import ConfirmConfig
from skyfix.triangulate import TriangulationFlag, triangulate

__all__ = ["ConfirmConfig", "confirm_across_sites", "unsupported_tracks"]


def _track_arrays(dets: pd.DataFrame, tracks: pd.DataFrame, cfg: ConfirmConfig) -> dict:
    """{track_id: (t (n,), rays (n, 3), row of tracks)} of the tracks worth a look."""
    out = {}
    if not len(tracks) or not len(dets):
        return out
    rows = tracks.set_index("track_id")
    d = dets[dets["track_id"] >= 0]
    for tid, g in d.groupby("track_id", sort=False):
        if tid not in rows.index or len(g) < cfg.min_detections:
            continue
        row = rows.loc[tid]
        is_air = row["class"] == "aircraft"
        p_cnn = row.get("cnn_mean_prob", np.nan)
        if not is_air and (bool(row.get("still_piece", False))
                           or bool(row.get("faint_extended", False))
                           or (np.isfinite(p_cnn) and p_cnn < cfg.min_cnn_prob)):
            continue
        g = g.sort_values("t_unix_s")
        t = g["t_unix_s"].to_numpy(float)
        keep = np.concatenate([[True], np.diff(t) > 0])
        rays = g[["ray_e", "ray_n", "ray_u"]].to_numpy(float)[keep]
        out[int(tid)] = (t[keep], rays / np.linalg.norm(rays, axis=-1, keepdims=True), row)
    return out


def _interp_rays(t_q: np.ndarray, t: np.ndarray, rays: np.ndarray, max_gap_s: float):
    """Rays of a track at ``t_q`` (linear in components, renormalized); NaN in gaps."""
    r = np.stack([np.interp(t_q, t, rays[:, c]) for c in range(3)], -1)
    r /= np.linalg.norm(r, axis=-1, keepdims=True)
    i = np.clip(np.searchsorted(t, t_q), 1, len(t) - 1)
    gap = (t[i] - t[i - 1]) > max_gap_s
    r[gap] = np.nan
    return r


def _meet(a, b, pos_a, pos_b, cfg: ConfirmConfig):
    """(consistent fraction, details or None) of track ``a`` (site at ``pos_a``) with track
    ``b``: details (height_m, speed_mps, size_m, range_m of the object they meet at) when
    they are one object (see the module docstring), else None."""
    ta, ra, rowa = a
    tb, rb, _ = b
    t0, t1 = max(ta[0], tb[0]), min(ta[-1], tb[-1])
    if t1 - t0 < cfg.min_overlap_s:
        return 0.0, None
    sel = np.flatnonzero((ta >= t0) & (ta <= t1))
    if len(sel) > cfg.max_epochs:
        sel = sel[np.linspace(0, len(sel) - 1, cfg.max_epochs).round().astype(int)]
    tq, r1 = ta[sel], ra[sel]
    r2 = _interp_rays(tq, tb, rb, 0.5)
    ok = np.isfinite(r2).all(-1)
    if ok.sum() < 10:
        return 0.0, None
    tq, r1, r2 = tq[ok], r1[ok], r2[ok]
    origins = np.stack([pos_a, pos_b])
    tri = triangulate(origins, np.stack([r1, r2], 1), 1e-3, min_convergence_deg=0.0)
    # the candidate's angular rate: the clocks' error moves its ray by rate x tolerance
    step = np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", r1[1:], r1[:-1]), -1, 1)))
    dt = np.diff(tq)
    rate = float(np.median(step / np.where(dt > 0, dt, np.inf))) if len(dt) else 0.0
    tol = math.radians(cfg.max_residual_deg + rate * cfg.clock_tolerance_s)
    good = (np.nanmax(tri.residuals_rad, axis=-1) <= tol) & (
        (tri.flags & int(TriangulationFlag.BEHIND_CAMERA)) == 0)
    frac = float(good.mean())
    if frac < cfg.min_consistent_fraction or good.sum() < 10:
        return frac, None
    if np.median(tri.convergence_deg[good]) < cfg.min_convergence_deg:
        return frac, None
    X = tri.point_enu[good]
    tg = tq[good] - tq[good][0]
    v = (np.array([np.polyfit(tg, X[:, c], 1)[0] for c in range(3)]) if np.ptp(tg) > 0
         else np.zeros(3))
    rng_m = float(np.median(np.linalg.norm(X - pos_a, axis=-1)))
    size_deg = float(rowa.get("size_median_deg", np.nan))
    return frac, {"height_m": float(np.median(X[:, 2]) - min(pos_a[2], pos_b[2])),
                  "speed_mps": float(np.linalg.norm(v)),
                  "size_m": math.radians(size_deg) * rng_m if np.isfinite(size_deg) else 0.0,
                  "range_m": rng_m}


def _is_aircraft(info: dict, cfg: ConfirmConfig, size_route: bool,
                 speed_route: bool = True) -> bool:
    """An aircraft's physics (see the module docstring). ``size_route``: a slow object may
    qualify by its size; ``speed_route``: a fast one by its speed (both tracks straight
    enough, ``min_fast_straightness``)."""
    speed = info["speed_mps"]
    return (info["height_m"] >= cfg.min_height_m and speed <= cfg.max_speed_mps
            and ((speed_route and speed >= cfg.min_speed_mps)
                 or (size_route and info["size_m"] >= cfg.min_size_m)))


def _is_hover(a, b, info: dict, cfg: ConfirmConfig) -> bool:
    """The hover route (see the module docstring): tracks ``a`` and ``b`` met for at least
    ``hover_min_s`` by an object from ``hover_min_height_m`` to ``hover_max_height_m`` up, at
    least ``hover_min_size_m`` across, at most ``hover_max_speed_mps``."""
    if cfg.hover_min_s <= 0:
        return False
    overlap = min(a[0][-1], b[0][-1]) - max(a[0][0], b[0][0])
    return (overlap >= cfg.hover_min_s
            and cfg.hover_min_height_m <= info["height_m"] <= cfg.hover_max_height_m
            and info["size_m"] >= cfg.hover_min_size_m
            and info["speed_mps"] <= cfg.hover_max_speed_mps)


def _third_sites_agree(a, arrays, tracks, sa, sb, pid, names, sites_enu, cfg) -> bool:
    """Whether candidate ``a`` (site ``sa``) is also consistent with every aircraft track of a
    third site that sees the partner's object (consistent with partner ``pid`` of ``sb``)
    while ``a`` does: two rays always meet somewhere in their epipolar plane, three do not."""
    b = arrays[sb][pid]
    pa, pb = np.asarray(sites_enu[sa], float), np.asarray(sites_enu[sb], float)

    def one_object(x, y, px, py) -> bool:
        info = _meet(x, y, px, py, cfg)[1]
        return info is not None and info["speed_mps"] <= cfg.max_speed_mps

    def misses(x, y, px, py) -> bool:
        # clearly another object: under half the consistent fraction. A site whose camera
        # is a degree off (found and refined only by the fuse stage) still meets the
        # aircraft at 60-80 % of the epochs; another object's rays at none
        return _meet(x, y, px, py, cfg)[0] < 0.5 * cfg.min_consistent_fraction

    for sc in names:
        if sc in (sa, sb):
            continue
        pc = np.asarray(sites_enu[sc], float)
        cls = dict(zip(tracks[sc]["track_id"], tracks[sc]["class"]))
        for cid, c in arrays[sc].items():
            if cls.get(cid) != "aircraft":
                continue
            t0, t1 = max(a[0][0], c[0][0]), min(a[0][-1], c[0][-1])
            if t1 - t0 < cfg.min_overlap_s:
                continue
            if one_object(c, b, pc, pb) and misses(a, c, pa, pc):
                return False
    return True


def confirm_across_sites(dets: dict[str, pd.DataFrame], tracks: dict[str, pd.DataFrame],
                         sites_enu: dict[str, np.ndarray], config: ConfirmConfig | None = None
                         ) -> tuple[dict, dict, list[str]]:
    """Relabel "other" tracks that another site's track confirms as an aircraft.

    Parameters
    ----------
    dets : site -> the identify detections table (``t_unix_s``, ``ray_e/n/u``, ``track_id``,
        ``part_of_track``, ``class``, ``confidence``)
    tracks : site -> the identify tracks table (``<site>_tracks.csv``: track_id, class,
        confidence, straightness, still_piece, size_median_deg)
    sites_enu : site -> ENU position (3,), m
    config : ConfirmConfig (defaults if None)

    Returns
    -------
    (dets, tracks, notes): copies with the confirmed tracks' class, confidence and (tracks)
    ``confirmed_by``; one note per confirmed track.
    """
    cfg = config or ConfirmConfig()
    dets = {s: d.copy() for s, d in dets.items()}
    tracks = {s: t.copy() for s, t in tracks.items()}
    for t in tracks.values():
        # (read back from CSV, an empty column is NaN floats)
        c = t["confirmed_by"].astype(object) if "confirmed_by" in t else None
        t["confirmed_by"] = c.where(c.notna(), "") if c is not None else ""
    notes: list[str] = []
    if not cfg.enabled or len(dets) < 2:
        return dets, tracks, notes
    arrays = {s: _track_arrays(dets[s], tracks[s], cfg) for s in dets if s in tracks}
    names = [s for s in arrays if s in sites_enu]
    for _ in range(2):   # a track confirmed in round 1 can confirm another in round 2
        changed = False
        for sa in names:
            ta = tracks[sa]
            cls = dict(zip(ta["track_id"], ta["class"]))
            for tid, a in arrays[sa].items():
                if cls.get(tid) == "aircraft":
                    continue
                best = None
                # a slow object by its size only with an aircraft track, or when both tracks
                # go straight: two "other" tracks that do not (a hover, a circle, a swaying
                # crown) could be one tall tree or roof corner seen from both sites; a fast
                # one (a turning light aircraft) qualifies by its speed
                straight = a[2].get("straightness", 0.0) >= cfg.min_straightness
                fast_a = a[2].get("straightness", 0.0) >= cfg.min_fast_straightness
                for sb in names:
                    if sb == sa:
                        continue
                    cls_b = dict(zip(tracks[sb]["track_id"], tracks[sb]["class"]))
                    for pid, b in arrays[sb].items():
                        size_route = cls_b.get(pid) == "aircraft" or (
                            straight and b[2].get("straightness", 0.0) >= cfg.min_straightness)
                        frac, info = _meet(a, b, np.asarray(sites_enu[sa], float),
                                           np.asarray(sites_enu[sb], float), cfg)
                        speed_route = fast_a and (b[2].get("straightness", 0.0)
                                                  >= cfg.min_fast_straightness)
                        if (info is not None and (_is_aircraft(info, cfg, size_route, speed_route)
                                                  or _is_hover(a, b, info, cfg))
                                and (best is None or frac > best[2])):
                            best = (sb, pid, frac, info)
                if best is None:
                    continue
                sb, pid, frac, info = best
                if not _third_sites_agree(a, arrays, tracks, sa, sb, pid, names, sites_enu,
                                          cfg):
                    continue
                for s, k, partner in ((sa, tid, f"{sb}:{pid}"), (sb, pid, f"{sa}:{tid}")):
                    tt = tracks[s]
                    m = tt["track_id"] == k
                    if (tt.loc[m, "class"] == "aircraft").all():
                        continue
                    conf = 0.5 + 0.5 * frac
                    tt.loc[m, "class"] = "aircraft"
                    tt.loc[m, "confidence"] = conf
                    tt.loc[m, "confirmed_by"] = partner
                    dd = dets[s]
                    md = (dd["track_id"] == k) | (dd.get("part_of_track", -1) == k)
                    dd.loc[md, "class"] = "aircraft"
                    dd.loc[md, "confidence"] = conf
                    notes.append(f"site {s} track {k}: aircraft, confirmed by site "
                                 f"{partner.replace(':', ' track ')} ({100 * frac:.0f} % of "
                                 f"the overlap consistent; height {info['height_m']:.0f} m, "
                                 f"speed {info['speed_mps']:.0f} m/s, size "
                                 f"{info['size_m']:.1f} m)")
                    changed = True
                cls = dict(zip(ta["track_id"], ta["class"]))
        if not changed:
            break
    return dets, tracks, notes


def unsupported_tracks(dets: dict[str, pd.DataFrame], tracks: dict[str, pd.DataFrame],
                       sites_enu: dict[str, np.ndarray], config: ConfirmConfig | None = None
                       ) -> tuple[dict[str, list[int]], list[str]]:
    """Weak aircraft tracks that no other site supports (see the module docstring).

    Parameters are those of :func:`confirm_across_sites` (its output, so that a confirmed
    track supports). Returns ({site: [track_id]}, notes): the tracks to decide "other",
    one note per track. Nothing with ``weak_confidence`` 0, confirmation off, or fewer
    than two sites.
    """
    cfg = config or ConfirmConfig()
    out: dict[str, list[int]] = {}
    notes: list[str] = []
    if not cfg.enabled or cfg.weak_confidence <= 0 or len(dets) < 2:
        return out, notes
    arrays = {s: _track_arrays(dets[s], tracks[s], cfg) for s in dets if s in tracks}
    names = [s for s in arrays if s in sites_enu]
    if len(names) < 2:
        return out, notes
    for sa in names:
        t = tracks[sa]
        weak = t[(t["class"] == "aircraft") & (t["confidence"] < cfg.weak_confidence)]
        pa = np.asarray(sites_enu[sa], float)
        for tid, conf in zip(weak["track_id"].astype(int), weak["confidence"].astype(float)):
            a = arrays[sa].get(tid)
            if a is not None and any(
                    _supports(a, b, pa, np.asarray(sites_enu[sb], float), cfg)
                    for sb in names if sb != sa for b in arrays[sb].values()):
                continue
            out.setdefault(sa, []).append(tid)
            notes.append(f"site {sa} track {tid}: other (aircraft at confidence {conf:.2f}, "
                         f"under {cfg.weak_confidence:g}, and no other site's track meets it)")
    return out, notes


def _supports(a, b, pos_a, pos_b, cfg: ConfirmConfig) -> bool:
    """Whether track ``b`` meets track ``a`` as one object with an aircraft's physics."""
    info = _meet(a, b, pos_a, pos_b, cfg)[1]
    return info is not None and _is_aircraft(info, cfg, size_route=True)
