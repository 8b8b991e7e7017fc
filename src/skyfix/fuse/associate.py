"""Association: which track at one site is the same aircraft as which track at another.

For every pair of tracks from two different sites that overlap in time, the two rays are
sampled on a common grid and their closest approach is computed. The miss distance is
normalized by its expected 1-sigma (each ray's angular sigma times its range, plus the
displacement a clock offset of up to ``assoc_clock_tolerance_s`` can cause at the ray's
angular rate). A pair is consistent when, over at least ``assoc_min_fraction`` of the
overlap, the normalized miss is within ``assoc_gate_sigma``, both ranges are positive and
below ``max_range_m`` and the point is above ground.

Groups are then built greedily, the consistent pair with the most evidence first (its
common samples times how far its median normalized miss squared lies inside the gate, so
that a long agreement outranks a short one; ties: the cheaper): two groups merge only if
no site would hold two tracks overlapping in time (fragments of one track at one site,
disjoint in time, may join) and every pair of time-overlapping tracks from different sites
in the merged group is itself consistent.
This handles N sites, several simultaneous aircraft, broken tracks and one-site false tracks.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

from skyfix.fuse.config import FuseConfig
from skyfix.fuse.tracks import RayTrack

__all__ = ["PairScore", "score_pair", "associate", "closest_approach"]


@dataclass(frozen=True)
class PairScore:
    """Consistency of two tracks from two sites (see module docstring)."""

    n_common: int
    fraction_consistent: float
    median_chi2: float
    accepted: bool


def closest_approach(oa, da, ob, db):
    """Closest approach of rays ``oa + s da`` and ``ob + t db`` (unit da, db; (..., 3)).

    Returns (s, t, miss_m, midpoint (..., 3)); s, t are the ranges along each ray (NaN for
    parallel rays).
    """
    w0 = oa - ob
    b = np.einsum("...i,...i->...", da, db)
    dd = np.einsum("...i,...i->...", da, w0)
    e = np.einsum("...i,...i->...", db, w0)
    den = 1.0 - b * b
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where(den > 1e-12, (b * e - dd) / den, np.nan)
    t = e + b * s
    pa = oa + s[..., None] * da
    pb = ob + t[..., None] * db
    return s, t, np.linalg.norm(pa - pb, axis=-1), 0.5 * (pa + pb)


def score_pair(ta: RayTrack, tb: RayTrack, oa: np.ndarray, ob: np.ndarray,
               config: FuseConfig) -> PairScore | None:
    """Score two tracks from sites at ``oa``, ``ob`` (ENU m); None if they barely overlap."""
    t0, t1 = max(ta.t_start_s, tb.t_start_s), min(ta.t_end_s, tb.t_end_s)
    if t1 - t0 < config.assoc_min_overlap_s:
        return None
    n = max(5, int(np.ceil((t1 - t0) / config.assoc_step_s)) + 1)
    tq = np.linspace(t0, t1, n)
    ra, sa, va = ta.sample(tq, config.max_gap_s)
    rb, sb, vb = tb.sample(tq, config.max_gap_s)
    wa = ta.angular_rate_rad_s(tq, config.max_gap_s)
    wb = tb.angular_rate_rad_s(tq, config.max_gap_s)
    v = va & vb
    if v.sum() < 3:
        return None
    ra, rb, sa, sb = ra[v], rb[v], sa[v], sb[v]
    wa = np.nan_to_num(wa[v], nan=0.0)
    wb = np.nan_to_num(wb[v], nan=0.0)
    s, t, miss, mid = closest_approach(oa, ra, ob, rb)
    tau = config.assoc_clock_tolerance_s
    with np.errstate(invalid="ignore"):
        sig2 = (s * sa) ** 2 + (t * sb) ** 2 + (tau * s * wa) ** 2 + (tau * t * wb) ** 2
        chi2 = miss ** 2 / np.maximum(sig2, 1e-6)
        ground = min(oa[2], ob[2]) - 10.0
        geom = ((s > 0) & (t > 0) & (s < config.max_range_m) & (t < config.max_range_m)
                & (mid[:, 2] > ground))
    gate2 = config.assoc_gate_sigma ** 2
    ok = geom & (chi2 <= gate2)
    frac = float(ok.mean())
    cost = float(np.median(np.where(geom, np.minimum(chi2, 100 * gate2), 100 * gate2)))
    return PairScore(int(v.sum()), frac, cost, frac >= config.assoc_min_fraction)


def _overlap_s(a: RayTrack, b: RayTrack) -> float:
    return min(a.t_end_s, b.t_end_s) - max(a.t_start_s, b.t_start_s)


def associate(tracks: list[RayTrack], sites_enu: dict[str, np.ndarray],
              config: FuseConfig) -> tuple[list[list[int]], pd.DataFrame]:
    """Group tracks (indices into ``tracks``) that see the same object.

    Returns (groups with tracks from at least two sites, the table of scored pairs with
    columns site_a, track_a, site_b, track_b, n_common, fraction_consistent, median_chi2,
    accepted).
    """
    rows = []
    good: dict[tuple[int, int], float] = {}
    evidence: dict[tuple[int, int], float] = {}
    gate2 = config.assoc_gate_sigma ** 2
    for i, a in enumerate(tracks):
        for j in range(i + 1, len(tracks)):
            b = tracks[j]
            if a.site == b.site:
                continue
            sc = score_pair(a, b, sites_enu[a.site], sites_enu[b.site], config)
            if sc is None:
                continue
            rows.append({"site_a": a.site, "track_a": a.track_id, "site_b": b.site,
                         "track_b": b.track_id, "n_common": sc.n_common,
                         "fraction_consistent": sc.fraction_consistent,
                         "median_chi2": sc.median_chi2, "accepted": sc.accepted})
            if sc.accepted:
                good[(i, j)] = sc.median_chi2
                evidence[(i, j)] = sc.n_common * (gate2 - min(sc.median_chi2, gate2))
    pairs = pd.DataFrame(rows, columns=["site_a", "track_a", "site_b", "track_b", "n_common",
                                        "fraction_consistent", "median_chi2", "accepted"])
    group_of = {i: i for i in range(len(tracks))}
    members = {i: [i] for i in range(len(tracks))}
    tol = 2 * config.max_gap_s

    def compatible(ga: list[int], gb: list[int]) -> bool:
        for i in ga:
            for j in gb:
                ti, tj = tracks[i], tracks[j]
                ov = _overlap_s(ti, tj)
                if ti.site == tj.site:
                    if ov > tol:
                        return False
                elif ov >= config.assoc_min_overlap_s and (min(i, j), max(i, j)) not in good:
                    return False
        return True

    # most evidence first: common samples times how far inside the gate they are (a pair
    # that agrees over 2 s must not keep the 15 s track of a split at the other site out)
    for (i, j) in sorted(good, key=lambda ij: (-evidence[ij], good[ij])):
        gi, gj = group_of[i], group_of[j]
        if gi == gj or not compatible(members[gi], members[gj]):
            continue
        members[gi].extend(members.pop(gj))
        for k in members[gi]:
            group_of[k] = gi
    groups = [sorted(m, key=lambda k: (tracks[k].site, tracks[k].t_start_s))
              for m in members.values() if len({tracks[k].site for k in m}) >= 2]
    groups.sort(key=lambda m: min(tracks[k].t_start_s for k in m))
    return groups, pairs
