"""Located tracks that continue one another are fused as one (``FuseConfig.stitch_gap_s``):
a pass that every site's tracker cut at the same moment (a tree crossing)."""

from __future__ import annotations

import numpy as np
import pytest

from skyfix.errors import ConfigError
from skyfix.fuse import FuseConfig, RayTrack, fuse_tracks, tracks_from_table
from skyfix.fuse.tracks import merge_tracks
from skyfix.fuse.core import _joins
from skyfix.fuse.synthetic import T0_UNIX_S, SceneSpec, make_scene

from test_fuse import APPROACH, ATSUGI_SITES, truth_at
from test_fuse_robust import OFFSETS


def _split_scene(cut_s=15.5, gap_s=0.2, seed=0):
    """The atsugi-like approach, each site's track cut at true time ``cut_s`` into two
    tracks (ids 0 and 1), with ``gap_s`` of it lost between them."""
    spec = SceneSpec(ATSUGI_SITES, [APPROACH], duration_s=24, sigma_px=0.5,
                     false_tracks_per_site=0, clock_offsets_s=OFFSETS)
    tables, truth, cams = make_scene(spec, seed=seed)
    for s, df in tables.items():
        tt = df.t_unix_s.to_numpy() - T0_UNIX_S - OFFSETS[s]
        air = df["track_id"].to_numpy() >= 0
        df = df[~(air & (tt > cut_s) & (tt < cut_s + gap_s))].copy()
        tt = df.t_unix_s.to_numpy() - T0_UNIX_S - OFFSETS[s]
        late = (df["track_id"].to_numpy() >= 0) & (tt >= cut_s + gap_s)
        df.loc[late, "track_id"] = df["track_id"].max() + 1
        tables[s] = df
    return spec, tables, truth, cams


def _fuse(spec, tables, cams, **kw):
    cfg = FuseConfig(**kw)
    tracks = []
    for s, df in tables.items():
        tracks += tracks_from_table(df, s, cams[s], cfg)
    names = list(spec.sites_enu)
    return fuse_tracks(tracks, names, np.array([spec.sites_enu[n] for n in names], float), cfg)


def _rms(res, truth, t0=None, t1=None):
    e = []
    for ft in res.tracks:
        tt = ft.t_s - OFFSETS["A"]
        rel = tt - T0_UNIX_S
        m = np.ones(len(tt), bool)
        if t0 is not None:
            m &= (rel >= t0) & (rel <= t1)
        e.append(np.linalg.norm(ft.p_enu[m] - truth_at(truth, 0, tt[m]), axis=1))
    e = np.concatenate(e)
    return float(np.sqrt(np.mean(e ** 2))), len(e)


def test_a_pass_cut_at_both_sites_is_fused_as_one_track():
    spec, tables, truth, cams = _split_scene()
    apart = _fuse(spec, tables, cams, stitch_gap_s=0.0)
    assert len(apart.tracks) == 2                 # two groups: nothing bridges the cut
    one = _fuse(spec, tables, cams)
    assert len(one.tracks) == 1
    ids = one.association
    assert sorted(ids.site_track_id[ids.site == "A"]) == sorted(
        apart.association.site_track_id[apart.association.site == "A"])
    assert set(ids.track_id) == {1}
    # the piece after the cut, smoothed with the pass before it rather than alone
    e_apart, n_apart = _rms(apart, truth, 15.7, 24.0)
    e_one, n_one = _rms(one, truth, 15.7, 24.0)
    assert n_one == pytest.approx(n_apart, abs=3)
    assert e_one < e_apart, (e_one, e_apart)


def test_joins_needs_the_gap_the_way_and_the_place():
    spec, tables, truth, cams = _split_scene()
    a, b = _fuse(spec, tables, cams, stitch_gap_s=0.0).tracks
    cfg = FuseConfig()
    assert _joins(a, b, cfg) and not _joins(b, a, cfg)          # in time order only
    assert not _joins(a, b, FuseConfig(stitch_gap_s=0.01))      # the gap is ~0.2 s
    shifted = type(b)(**{**b.__dict__, "p_enu": b.p_enu + [0.0, 0.0, 200.0]})
    assert not _joins(a, shifted, cfg)                          # another place
    turned = type(b)(**{**b.__dict__, "v_enu": -b.v_enu})
    assert not _joins(a, turned, cfg)                           # the other way


def test_a_gap_longer_than_stitch_gap_keeps_the_pieces_apart():
    spec, tables, truth, cams = _split_scene(gap_s=3.0)
    assert len(_fuse(spec, tables, cams).tracks) == 2


def test_merged_ids_stay_flat_and_config():
    def piece(ids, t0):
        t = T0_UNIX_S + t0 + np.arange(3.0)
        return RayTrack("A", ids, t, np.tile([0.0, 0.0, 1.0], (3, 1)), 1e-4, 0.0, 1e-3, 1e-4)

    assert merge_tracks([piece(3, 0.0)]).track_id == 3
    joined = merge_tracks([piece(1, 0.0), merge_tracks([piece(2, 5.0), piece(3, 10.0)]),
                           piece(4, 15.0)])
    assert joined.track_id == (1, 2, 3, 4)
    assert FuseConfig.from_dict({"stitch_gap_s": 0}).stitch_gap_s == 0.0
    with pytest.raises(ConfigError, match="stitch_gap_s"):
        FuseConfig.from_dict({"stitch_gap_s": -1})
