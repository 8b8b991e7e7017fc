"""A still tail that ends where the tracker lost the object, then took up a later blob
(cut_where_it_stops with STILL_GAP_S): the aircraft behind a treeline on atsugi seed 0,
site B, frames 494-600."""

from __future__ import annotations

import math

import numpy as np
import pytest

from skyfix.identify.track import STILL_GAP_S, TrackerConfig, cut_where_it_stops

FPS = 30.0
RAD_PX = 1 / 275.0
ON = TrackerConfig()


def _rays(path_px: np.ndarray, seed: int = 0, noise_px: float = 0.3) -> np.ndarray:
    """Unit rays near az 120, el 20 deg for a 2D path in pixels, with centroid noise."""
    rng = np.random.default_rng(seed)
    p = path_px + rng.normal(0, noise_px, path_px.shape)
    az = math.radians(120) + p[:, 0] * RAD_PX / math.cos(math.radians(20))
    el = math.radians(20) + p[:, 1] * RAD_PX
    return np.stack([np.cos(el) * np.sin(az), np.cos(el) * np.cos(az), np.sin(el)], -1)


def _track(gap_s: float, still_s: float = 1.8, after_n: int = 12, after_px=(-30.0, 12.0),
           v_px_s: float = 15.0, move_s: float = 6.0):
    """Steady motion, a dead stop on a tree's blob for still_s, no detection for gap_s, then
    after_n detections of a small blob after_px from the still place (the aircraft seen again
    between the trees). Returns t, path, and the index ranges of the three pieces."""
    tm = np.arange(int(move_s * FPS)) / FPS
    moving = np.stack([v_px_s * tm, 0.6 * v_px_s * tm], -1)
    n_still = int(still_s * FPS)
    still = np.repeat(moving[-1:] + [[4.0, 2.0]], n_still, axis=0)
    after = np.repeat(still[-1:] + [after_px], after_n, axis=0)
    path = np.concatenate([moving, still, after])
    t = np.concatenate([tm, tm[-1] + (1 + np.arange(n_still)) / FPS])
    t = np.concatenate([t, t[-1] + gap_s + np.arange(after_n) / FPS])
    a, b = len(tm), len(tm) + n_still
    return 1.7e9 + t, path, a, b


def _cut(t, path, seed=0, reverse=False):
    n = len(t)
    if reverse:  # the same track run backwards in time: a still head after a late start
        t = 2 * t[0] - t[::-1] + (t[-1] - t[0])
        path = path[::-1]
    tid, _, still = cut_where_it_stops(np.zeros(n, np.int64), np.full(n, -1, np.int64), t,
                                       _rays(path, seed), RAD_PX, ON)
    if reverse:
        tid, still = tid[::-1], still[::-1]
    return tid, still


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_still_stretch_before_a_gap_is_cut_and_the_reacquired_blob_stays(seed):
    t, path, a, b = _track(gap_s=1.2)
    tid, still = _cut(t, path, seed)
    # the still stretch is its own, still piece (within a few frames of the stop) ...
    first = int(np.argmax(still))
    assert abs(first - a) <= 3
    assert still[a + 3:b].all()
    # ... and the moving part and what the tracker took up after the gap are not
    assert not still[:a - 3].any() and not still[b:].any()
    assert tid[0] == tid[-1] != tid[a + 5]


def test_a_still_head_after_a_late_start_is_cut_the_same_way():
    t, path, a, b = _track(gap_s=1.2)
    tid, still = _cut(t, path, reverse=True)
    assert still[a + 3:b].all()
    assert not still[:a - 3].any() and not still[b:].any()
    assert tid[0] == tid[-1] != tid[a + 5]


def test_without_a_gap_the_later_blob_keeps_the_track_whole():
    # the tracker never lost it (gap of one frame): a stop and a jump is no still tail (the
    # still stretch may be the object pausing); nothing is cut, as before
    t, path, _, _ = _track(gap_s=1 / FPS)
    assert 1 / FPS < STILL_GAP_S
    tid, still = _cut(t, path)
    assert not still.any() and len(np.unique(tid)) == 1


def test_a_gap_in_steady_motion_cuts_nothing():
    # an aircraft hidden for 1.2 s behind a tree, moving before and after: no still stretch
    tm = np.arange(240) / FPS
    t = tm.copy()
    t[150:] += 1.2
    path = np.stack([15.0 * t, 9.0 * t], -1)
    tid, still = _cut(1.7e9 + t, path)
    assert not still.any() and len(np.unique(tid)) == 1


def test_a_short_still_stretch_before_the_gap_is_not_a_tail():
    # still for 0.6 s only (< stop_min_s): a brief pause, not clutter
    t, path, _, _ = _track(gap_s=1.2, still_s=0.6)
    assert 0.6 < ON.stop_min_s
    tid, still = _cut(t, path)
    assert not still.any()


# --- a tail merged with static structure (area step + centroid jump, then still) ----------

def _merged(jump_px=(-25.0, 8.0), area_step=2.1, tail_s=1.1, jitter_px=1.5, seed=0):
    """The receding aircraft of atsugi seed 1, site A, frames 490-556: 18 px/s at ~190 px,
    then the blob of it merged with the trees: area x area_step, the centroid jump_px toward
    the trees, standing there (with jitter_px of outline wobble) until the track ends."""
    rng = np.random.default_rng(seed)
    tm = np.arange(int(4.0 * FPS)) / FPS
    moving = np.stack([18.0 * tm, 6.0 * tm], -1)
    n_tail = int(tail_s * FPS)
    tail = moving[-1] + np.asarray(jump_px) + rng.normal(0, jitter_px, (n_tail, 2))
    path = np.concatenate([moving, tail])
    t = 1.7e9 + np.arange(len(path)) / FPS
    area = np.concatenate([np.full(len(tm), 190.0), np.full(n_tail, 190.0 * area_step)])
    area = area * rng.uniform(0.9, 1.1, len(area))
    return t, path, area, len(tm)


def _cut_area(t, path, area, seed=0):
    n = len(t)
    return cut_where_it_stops(np.zeros(n, np.int64), np.full(n, -1, np.int64), t,
                              _rays(path, seed, 0.1), RAD_PX, ON, area_px=area)


@pytest.mark.parametrize("seed", [0, 1])
def test_a_tail_merged_with_the_treeline_is_cut_at_the_merge(seed):
    t, path, area, k = _merged(seed=seed)
    tid, _, still = _cut_area(t, path, area, seed)
    assert still[k:].all() and not still[:k].any()
    assert tid[0] != tid[-1]
    # without the areas (an older detection table) the rule cannot apply: the tail wobbles
    # too much for the still-tail rule (RMS 2.1 px > stop_spread_px)
    n = len(t)
    _, _, still0 = cut_where_it_stops(np.zeros(n, np.int64), np.full(n, -1, np.int64), t,
                                      _rays(path, seed, 0.1), RAD_PX, ON)
    assert not still0.any()


@pytest.mark.parametrize("kw", [
    {"jump_px": (-2.0, 1.0)},  # the wing joins the blob (area x2) but the centroid stays
    {"area_step": 1.2},  # a jump without a merge: another blob taken up
    {"jitter_px": 6.0},  # the merged blob does not stand on the structure
])
def test_no_merge_cut_without_all_of_step_jump_and_standing(kw):
    t, path, area, _ = _merged(**kw)
    _, _, still = _cut_area(t, path, area)
    assert not still.any()


@pytest.mark.parametrize("seed", [0, 1])
def test_a_head_on_a_structure_blob_the_aircraft_emerged_from_is_cut(seed):
    """The same merge run backwards: the track starts on the blob of a tree with the aircraft
    in it, then follows the aircraft out of it (three_sites seed 1, site A: a 3600 px tree
    blob for 2 s, then the 30 px helicopter 50 px away)."""
    t, path, area, k = _merged(seed=seed)
    n = len(t)
    tr = 2 * t[0] - t[::-1] + (t[-1] - t[0])
    tid, _, still = cut_where_it_stops(np.zeros(n, np.int64), np.full(n, -1, np.int64), tr,
                                       _rays(path[::-1], seed, 0.1), RAD_PX, ON,
                                       area_px=area[::-1])
    head = n - k
    assert still[:head].all() and not still[head:].any()
    assert tid[0] != tid[-1]


def _across_gap(occluded: float, seed: int = 0):
    """Six detections of tree blobs (1500 px, 30 px of wander, ring occluded_frac
    ``occluded``) over 1.5 s, 2.5 s without detection, then 3.5 s of a departing jet
    (115 -> 40 px, 15 px/s): three_sites seed 3, site A, frames 332-555."""
    rng = np.random.default_rng(seed)
    t_head = np.linspace(0.0, 1.5, 6)
    head = np.array([[0.0, 0.0]]) + rng.normal(0, 15.0, (6, 2))
    tj = 4.0 + np.arange(int(3.5 * FPS)) / FPS
    jet = np.stack([70.0 + 15.0 * (tj - 4.0), 100.0 + 5.0 * (tj - 4.0)], -1)
    t = 1.7e9 + np.concatenate([t_head, tj])
    path = np.concatenate([head, jet])
    area = np.concatenate([rng.uniform(700, 2000, 6), np.linspace(115, 40, len(tj))])
    occ = np.concatenate([np.full(6, occluded), np.zeros(len(tj))])
    return t, path, area, occ


@pytest.mark.parametrize("occluded, cut", [(0.6, True), (0.0, False)])
def test_a_head_of_structure_blobs_across_a_gap_is_cut(occluded, cut):
    """The head on the trees is cut; the same sizes on open sky (a receding aircraft seen
    again after a gap, fourfold smaller) are not."""
    t, path, area, occ = _across_gap(occluded)
    n = len(t)
    tid, _, still = cut_where_it_stops(np.zeros(n, np.int64), np.full(n, -1, np.int64), t,
                                       _rays(path, 0, 0.1), RAD_PX, ON, occluded_frac=occ,
                                       area_px=area)
    assert still[:6].all() == cut and not still[6:].any()
    assert (tid[0] != tid[-1]) == cut
