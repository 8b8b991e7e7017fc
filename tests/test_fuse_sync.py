"""Clock-offset estimation (skyfix.fuse.sync) on synthetic ray tracks with known truth."""

from __future__ import annotations

import numpy as np
import pytest

from skyfix.fuse import FuseConfig, fuse_tracks, tracks_from_table
from skyfix.fuse.synthetic import Aircraft, SceneSpec, make_scene

MS = 1e-3
SITES3 = {"A": (-40.0, 200.0, 1.5), "B": (90.0, 260.0, 1.5), "C": (30.0, 420.0, 1.5)}
# 71 m/s descending approach from the north over the three sites (closest near t = 17 s)
PASS3 = Aircraft((-600.0, 1400.0, 180.0), (25.0, -66.0, -3.5), 0.0, 30.0)
ATSUGI = {"A": (5.8, 131.0, 1.5), "B": (47.3, 164.3, 1.5)}
APPROACH = Aircraft((196.6, 1115.2, 80.2), (-12.16, -68.94, -3.67), 0.0, 24.0)
# the other way, 30 s later: a departure climbing 6 deg at 75 m/s
DEPARTURE = Aircraft((-5.0, -400.0, 20.0), (13.0, 73.7, 7.9), 30.0, 54.0)


def _fuse(spec: SceneSpec, seed: int, cfg: FuseConfig):
    tables, truth, cams = make_scene(spec, seed=seed)
    tracks = [t for s, df in tables.items() for t in tracks_from_table(df, s, cams[s], cfg)]
    names = list(spec.sites_enu)
    res = fuse_tracks(tracks, names, np.array([spec.sites_enu[n] for n in names], float), cfg)
    return res, tables


def _true(spec, ref="A"):
    return {s: spec.clock_offsets_s.get(s, 0.0) - spec.clock_offsets_s.get(ref, 0.0)
            for s in spec.sites_enu}


POINT = FuseConfig(sigma_size_fraction=0.0, clock_aspect_fraction=0.0)


@pytest.mark.parametrize("seed", [0, 1])
def test_pair_without_the_reference_site_sets_its_offset(seed):
    # A (the reference) sees the first 12 s only, C from 13.5 s on: A and C never see the
    # aircraft together; C's offset can come only from its pair with B (B-C), and B's from
    # A-B. The fit used to take epochs only where the reference saw the object: C had no
    # ray in it and stayed "no_data".
    spec = SceneSpec(SITES3, [PASS3], duration_s=30, false_tracks_per_site=0,
                     clock_offsets_s={"A": 0.012, "B": -0.018, "C": 0.030},
                     gap_s={("A", 0): (12.0, 40.0), ("C", 0): (-1.0, 13.5)})
    res, tables = _fuse(spec, seed, POINT)
    off = res.offsets.set_index("site")
    true = _true(spec)
    assert off.loc["C", "status"] == "estimated"
    n_c = int((tables["C"].object_id == 0).sum())
    assert off.loc["C", "n_rays"] > 0.8 * n_c
    for s in ("B", "C"):
        err = off.loc[s, "offset_s"] - true[s]
        assert abs(err) < 3 * off.loc[s, "sigma_s"] + 1 * MS, (s, err)


def test_no_epoch_is_counted_twice_and_full_views_are_unchanged():
    # every site sees the whole pass: the extra anchors add (almost) nothing: every epoch
    # of the fit is one of the reference's frames (a site's rays there are at most the
    # reference's detections, plus one at each end at most)
    spec = SceneSpec(SITES3, [PASS3], duration_s=30, false_tracks_per_site=0,
                     clock_offsets_s={"A": 0.012, "B": -0.018, "C": 0.030})
    res, tables = _fuse(spec, 2, POINT)
    off = res.offsets.set_index("site")
    true = _true(spec)
    n_a = int((tables["A"].object_id == 0).sum())
    assert off.loc["A", "n_rays"] <= n_a
    for s in ("B", "C"):
        assert off.loc[s, "n_rays"] <= n_a + 2
    for s in ("B", "C"):
        assert off.loc[s, "status"] == "estimated"
        assert abs(off.loc[s, "offset_s"] - true[s]) < max(3 * off.loc[s, "sigma_s"], 2 * MS)


def test_near_perfect_rays_give_the_offsets_without_a_frame_phase_bias():
    # each site has its own frame phase (up to one frame, 33 ms), drops frames and jitters
    # nothing: with 0.02 px noise any timing convention error (a half frame = 16.7 ms, an
    # interpolation phase bias) would show; the offsets must come out within 0.3 ms
    spec = SceneSpec(SITES3, [PASS3], duration_s=30, false_tracks_per_site=0,
                     sigma_px=0.02, clock_jitter_s=0.0, drop_fraction=0.05,
                     clock_offsets_s={"A": 0.0123, "B": -0.0311, "C": 0.0217})
    res, _ = _fuse(spec, 5, POINT)
    off = res.offsets.set_index("site")
    true = _true(spec)
    for s in ("B", "C"):
        assert off.loc[s, "status"] == "estimated"
        assert abs(off.loc[s, "offset_s"] - true[s]) < 0.3 * MS, s


def test_two_passes_in_one_survey_are_pooled_into_one_offset():
    # an extended body (flat plates, perspective): each pass alone is biased by the
    # aspect difference of the sites' views (within its sigma); the landing and the
    # departure are pooled into one offset per site, with a smaller sigma than either
    cfg = FuseConfig(sigma_size_fraction=0.0, clock_aspect_fraction=0.02)
    out = {}
    for name, acs in (("app", [APPROACH]), ("dep", [DEPARTURE]), ("both", [APPROACH, DEPARTURE])):
        spec = SceneSpec(ATSUGI, acs, duration_s=56, extended_body=True,
                         false_tracks_per_site=0, clock_offsets_s={"A": 0.020, "B": -0.020})
        res, _ = _fuse(spec, 0, cfg)
        b = res.offsets.set_index("site").loc["B"]
        assert b.status == "estimated"
        out[name] = (b.offset_s + 0.040, b.sigma_s, len(res.tracks))
    assert out["both"][2] == 2
    assert out["both"][1] < min(out["app"][1], out["dep"][1])
    for err, sig, _ in out.values():
        assert abs(err) < 2.5 * sig
