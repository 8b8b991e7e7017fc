"""Fusion on synthetic per-site tracks with known truth (skyfix.fuse.synthetic)."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from skyfix.errors import ConfigError, DataError
from skyfix.frames import az_el_to_unit_enu
from skyfix.fuse import FuseConfig, RayTrack, fuse_run, fuse_tracks, tracks_from_table
from skyfix.fuse.core import triangulate_robust
from skyfix.fuse.evaluate import evaluate_trajectory, trajectory_errors
from skyfix.fuse.smooth import rts_smooth
from skyfix.fuse.synthetic import T0_UNIX_S, Aircraft, SceneSpec, make_scene, synthetic_survey
from skyfix.fuse.tracks import pixel_noise_px
from skyfix.trajectory import read_trajectory_csv
from skyfix.triangulate import paper_forward_intersection

MS = 1e-3

# Atsugi-like: two sites either side of an approach path, landing heading 190 deg
ATSUGI_SITES = {"A": (5.8, 131.0, 1.5), "B": (47.3, 164.3, 1.5)}
# 70 m/s, 3 deg glide, overhead the sites (28.8 m high between them) at t = 14 s
APPROACH = Aircraft(p0_enu=(196.6, 1115.2, 80.2), v_enu=(-12.16, -68.94, -3.67),
                    t_start_s=0.0, t_end_s=24.0)


def run(spec: SceneSpec, seed=0, config=None):
    tables, truth, cams = make_scene(spec, seed=seed)
    # the synthetic blobs have white centroid noise only unless centroid_wander_fraction
    # is set, and no aspect-dependent centroid unless extended_body: the matching model
    # has no size term and no aspect term then
    cfg = config or FuseConfig(sigma_size_fraction=spec.centroid_wander_fraction,
                               clock_aspect_fraction=0.02 if spec.extended_body else 0.0)
    return _fuse_tables(tables, cams, spec.sites_enu, cfg), tables, truth, cams


def _fuse_tables(tables, cams, sites_enu, cfg):
    """fuse_tracks on every site table's ray tracks."""
    tracks = []
    for s, df in tables.items():
        tracks += tracks_from_table(df, s, cams[s], cfg)
    names = list(sites_enu)
    return fuse_tracks(tracks, names, np.array([sites_enu[n] for n in names], float), cfg)


def truth_at(truth, object_id, t_true):
    g = truth[truth.object_id == object_id]
    return np.column_stack([np.interp(t_true, g.t_unix_s, g[c])
                            for c in ("east_m", "north_m", "up_m")])


def errors(res, truth, ref_offset_s, object_id=0, track=0, smoothed=True):
    ft = res.tracks[track]
    P = truth_at(truth, object_id, ft.t_s - ref_offset_s)
    return (ft.p_enu if smoothed else ft.point_enu) - P, ft


# --- ray tracks -------------------------------------------------------------------------

def test_ray_interpolation_across_north_and_zenith():
    # azimuth sweeps through 0/360 while the elevation passes close to the zenith
    t = np.arange(0, 4, 1 / 30)
    az = np.radians(np.mod(340 + 10 * t, 360))
    el = np.radians(60 + 7 * t)          # up to 88 deg
    tr = RayTrack("A", 0, t, az_el_to_unit_enu(az, el), 1e-3)
    tq = t[:-1] + 0.5 / 30
    got, _, valid = tr.sample(tq, max_gap_s=0.2)
    want = az_el_to_unit_enu(np.radians(np.mod(340 + 10 * tq, 360)), np.radians(60 + 7 * tq))
    ang = np.degrees(np.arccos(np.clip(np.sum(got * want, -1), -1, 1)))
    assert valid.all()
    assert ang.max() < 1e-4


def test_ray_track_gaps_and_dropped_frames():
    t = np.arange(0, 10, 1 / 30)
    keep = np.ones(len(t), bool)
    keep[40] = False                      # one dropped frame: bridged
    keep[100:160] = False                 # a 2 s gap: not bridged
    rays = az_el_to_unit_enu(np.radians(30 + t), np.radians(40 + 0 * t))
    tr = RayTrack("A", 0, t[keep], rays[keep], 1e-3)
    _, _, v = tr.sample(np.array([t[40], t[130], t[10], 10.5, -1.0]), max_gap_s=0.35)
    assert v.tolist() == [True, False, True, False, False]


def test_pixel_noise_measured_from_track():
    rng = np.random.default_rng(3)
    t = np.sort(rng.choice(np.arange(0, 40, 1 / 30), 1100, replace=False))
    u = 480 + 100 * np.sin(t / 7) + rng.normal(0, 0.6, len(t))
    v = 300 + 5 * t + rng.normal(0, 0.6, len(t))
    s = pixel_noise_px(t, u, v, window=31, floor_px=0.05, default_px=1.0)
    assert np.median(s) == pytest.approx(0.6, rel=0.12)


# --- smoother ---------------------------------------------------------------------------

def test_rts_smoother_consistent_and_picks_small_q_for_straight_flight():
    rng = np.random.default_rng(0)
    t = np.arange(0, 20, 1 / 30)
    truth = np.column_stack([70 * t, 5 * t, 200 - 3.6 * t])
    R = np.tile(np.diag([4.0, 1.0, 0.25]), (len(t), 1, 1))
    nees, qs = [], []
    for k in range(8):
        z = truth + rng.multivariate_normal(np.zeros(3), R[0], len(t))
        sm = rts_smooth(t, z, R)
        e = sm.p_enu - truth
        nees.append(np.einsum("ei,eij,ej->e", e, np.linalg.inv(sm.cov[:, :3, :3]), e).mean())
        qs.append(sm.q)
        assert np.abs(sm.v_enu[len(t) // 2] - [70, 5, -3.6]).max() < 0.5
    assert 1.5 < np.mean(nees) < 4.5
    assert max(qs) <= 0.3


def test_rts_smoother_follows_a_turn():
    rng = np.random.default_rng(1)
    ac = Aircraft((0, 0, 300), (60, 0, 0), turn_deg_s=6.0)
    t = np.arange(0, 20, 1 / 30)
    truth = ac.position(t)
    R = np.tile(np.eye(3) * 1.0, (len(t), 1, 1))
    z = truth + rng.normal(0, 1.0, truth.shape)
    sm = rts_smooth(t, z, R)
    e = sm.p_enu - truth
    assert np.sqrt((e ** 2).sum(1).mean()) < 0.6          # smoothed well below the 1.7 m noise
    nees = np.einsum("ei,eij,ej->e", e, np.linalg.inv(sm.cov[:, :3, :3]), e).mean()
    assert nees < 6


# --- outliers ---------------------------------------------------------------------------

def test_outlier_ray_is_dropped_and_point_resolved():
    sites = np.array([[0, 0, 0], [400, 0, 0], [0, 400, 0], [400, 400, 0]], float)
    X = np.array([150.0, 220.0, 300.0])
    d = X - sites
    rays = d / np.linalg.norm(d, axis=-1, keepdims=True)
    bad = az_el_to_unit_enu(*[np.radians(a) for a in (10.0, 20.0)])
    rays[2] = bad                               # a gross error at site 3
    sig = np.full(4, 1e-3)
    cfg = FuseConfig()
    tri, valid, chi2, ok = triangulate_robust(sites, rays[None], sig[None], np.ones((1, 4), bool), cfg)
    assert valid[0].tolist() == [True, True, False, True]
    assert ok[0]
    assert np.linalg.norm(tri.point_enu[0] - X) < 1e-6


def test_outlier_rays_rejected_in_fusion():
    sites = {"A": (0, 0, 1), "B": (300, 100, 1), "C": (100, 350, 1)}
    ac = Aircraft((-800, 200, 250), (70, 5, -2), 0, 25)
    base = SceneSpec(sites, [ac], duration_s=25, false_tracks_per_site=0,
                     clock_offsets_s={"B": 0.01})
    clean, _, truth, _ = run(base, seed=2)
    dirty_spec = SceneSpec(sites, [ac], duration_s=25, false_tracks_per_site=0,
                           clock_offsets_s={"B": 0.01}, outlier_fraction=0.03)
    dirty, *_ = run(dirty_spec, seed=2)
    e0, _ = errors(clean, truth, 0.0)
    e1, ft = errors(dirty, truth, 0.0)
    n_injected = 0.03 * 3 * len(ft.t_s)
    assert ft.n_outlier_rays > 0.5 * n_injected
    rms0 = np.sqrt((e0 ** 2).sum(1).mean())
    rms1 = np.sqrt((e1 ** 2).sum(1).mean())
    assert rms1 < 1.5 * rms0 + 0.05


# --- clock offsets ----------------------------------------------------------------------

@pytest.mark.parametrize("seed", [0, 1])
def test_clock_offsets_recovered_two_sites(seed):
    spec = SceneSpec(ATSUGI_SITES, [APPROACH], duration_s=24, sigma_px=0.5,
                     clock_offsets_s={"A": 0.020, "B": -0.020})
    res, *_ = run(spec, seed=seed)
    off = res.offsets.set_index("site")
    assert off.loc["A", "status"] == "reference" and off.loc["A", "offset_s"] == 0.0
    assert off.loc["B", "status"] == "estimated"
    err = off.loc["B", "offset_s"] - (-0.040)
    sig = off.loc["B", "sigma_s"]
    assert abs(err) < 3 * sig + 0.5 * MS
    assert abs(err) < 5 * MS
    assert sig < 5 * MS


@pytest.mark.parametrize("true_b_s", [-0.027, 0.013])
def test_clock_offset_between_scan_grid_points_is_refined(true_b_s):
    # the scan runs on a 20 ms grid; the estimate must come off it (a line search on the
    # rough raw cost used to reject every Gauss-Newton step and return the grid point)
    spec = SceneSpec(ATSUGI_SITES, [APPROACH], duration_s=24, sigma_px=0.5,
                     clock_offsets_s={"A": 0.0, "B": true_b_s})
    res, *_ = run(spec, seed=3)
    b = res.offsets.set_index("site").loc["B"]
    assert b.status == "estimated"
    err = b.offset_s - true_b_s
    assert abs(err) < 3 * b.sigma_s + 0.5 * MS
    assert abs(err) < 3 * MS


def test_clock_offsets_three_sites_mean_reference():
    sites = {"A": (-40, 200, 1.5), "B": (90, 260, 1.5), "C": (30, 420, 1.5)}
    ac = Aircraft((-600, 1400, 180), (25, -66, -3.5), 0, 30)
    spec = SceneSpec(sites, [ac], duration_s=30, false_tracks_per_site=0,
                     clock_offsets_s={"A": 0.012, "B": -0.018, "C": 0.030})
    res, *_ = run(spec, seed=4, config=FuseConfig(reference_site="mean", sigma_size_fraction=0.0))
    off = res.offsets.set_index("site")["offset_s"]
    true = pd.Series({"A": 0.012, "B": -0.018, "C": 0.030})
    true -= true.mean()
    assert np.abs(off - true).max() < 3 * MS
    assert abs(off.sum()) < 1e-9


def test_a_clock_off_by_more_than_the_search_limit_is_flagged():
    # B's stamps 0.7 s off (its NTP lost): the fit can only reach max_clock_offset_s (0.5 s)
    cfg = dict(sigma_size_fraction=0.0, clock_aspect_fraction=0.0)

    def b_of(true_s, **kw):
        spec = SceneSpec(ATSUGI_SITES, [APPROACH], duration_s=24, sigma_px=0.5,
                         clock_offsets_s={"A": 0.0, "B": true_s}, false_tracks_per_site=0)
        res, *_ = run(spec, seed=0, config=FuseConfig(**cfg, **kw))
        return res.offsets.set_index("site").loc["B"]

    b = b_of(0.7)
    assert b.status == "estimated" and bool(b.at_limit) and abs(b.offset_s - 0.5) < 1e-3
    b = b_of(0.3)                                   # an offset inside the limit is not
    assert not bool(b.at_limit) and abs(b.offset_s - 0.3) < 3 * MS
    b = b_of(0.7, clock_max_sigma_s=1e-6)           # not applied: still flagged
    assert b.status == "unobservable" and bool(b.at_limit) and b.offset_s == 0.0
    b = b_of(0.7, max_clock_offset_s=1.0)           # a wider search finds it
    assert not bool(b.at_limit) and abs(b.offset_s - 0.7) < 3 * MS


def test_unobservable_clock_offset_is_not_applied():
    # aircraft flying parallel to the baseline: the epipolar plane never turns
    sites = {"A": (0, -60, 1.5), "B": (0, 60, 1.5)}
    ac = Aircraft((250, -480, 150), (0, 60, 0), 0, 16)
    spec = SceneSpec(sites, [ac], duration_s=16, false_tracks_per_site=0,
                     clock_offsets_s={"A": 0.015, "B": -0.010})
    res, _, truth, _ = run(spec, seed=0)
    b = res.offsets.set_index("site").loc["B"]
    assert b.status == "unobservable"
    assert b.offset_s == 0.0
    assert b.sigma_s > FuseConfig().clock_max_sigma_s
    # the stamps' own error (25 ms here) is then in sigma_m, via clock_prior_sigma_s
    e, ft = errors(res, truth, 0.015)
    rms_e = np.sqrt((e ** 2).sum(1).mean())
    rms_sig = np.sqrt(np.trace(ft.cov_p, axis1=1, axis2=2).mean())
    assert rms_e > 1.0                         # the unobservable offset does cost accuracy
    assert 0.5 < rms_e / rms_sig < 2.0


def _shift_across_track(df: pd.DataFrame, cam, shift_px: float) -> pd.DataFrame:
    """The aircraft's detections moved ``shift_px`` across its image motion (left of it)."""
    from scipy.ndimage import uniform_filter1d

    df = df.copy()
    g = df[df.object_id == 0].sort_values("t_unix_s")
    du = uniform_filter1d(np.gradient(g.u_px.to_numpy()), 31)
    dv = uniform_filter1d(np.gradient(g.v_px.to_numpy()), 31)
    n = np.hypot(du, dv)
    df.loc[g.index, "u_px"] = g.u_px - shift_px * dv / n
    df.loc[g.index, "v_px"] = g.v_px + shift_px * du / n
    ray = cam.pixel_to_ray_enu(df.u_px.to_numpy(), df.v_px.to_numpy())
    df["ray_e"], df["ray_n"], df["ray_u"] = ray[:, 0], ray[:, 1], ray[:, 2]
    return df


def test_cross_track_sigma_predicts_what_a_constant_offset_does_to_the_clock():
    # a flight 4 deg off the line of the sites: a time shift slides the rays almost within
    # their epipolar planes, so a constant 0.06 px across the track at B (twice the
    # per-site floor) moves the clock by sqrt(2) x sigma_cross_s (both sites' floors, in
    # quadrature); the white-noise sigma alone (sigma_stat_s) is a fraction of that.
    # Across the baseline the same offset does next to nothing.
    sites = {"A": (-200, 0, 1.5), "B": (200, 0, 1.5)}
    cfg = FuseConfig(sigma_size_fraction=0.0, clock_aspect_fraction=0.0)
    assert cfg.clock_cross_floor_px == pytest.approx(0.03)
    names = list(sites)
    o = np.array([sites[n] for n in names], float)

    def clock_b(ac, shift_px):
        spec = SceneSpec(sites, [ac], duration_s=20, sigma_px=0.2, false_tracks_per_site=0,
                         clock_offsets_s={"B": 0.015})
        tables, _, cams = make_scene(spec, seed=0)
        tables["B"] = _shift_across_track(tables["B"], cams["B"], shift_px)
        tracks = [t for s, df in tables.items() for t in tracks_from_table(df, s, cams[s], cfg)]
        return fuse_tracks(tracks, names, o, cfg).offsets.set_index("site").loc["B"]

    parallel = Aircraft((-700, 300, 200), (60, -4.2, 0), 0, 20)
    b0 = clock_b(parallel, 0.0)
    assert b0.status == "estimated"
    assert b0.sigma_cross_s > 2 * b0.sigma_stat_s
    assert b0.sigma_s >= b0.sigma_cross_s
    for shift in (0.06, -0.06):
        b = clock_b(parallel, shift)
        moved = b.offset_s - b0.offset_s
        assert abs(moved) == pytest.approx(np.sqrt(2) * b0.sigma_cross_s, rel=0.2)
        assert abs(moved) > 3 * b0.sigma_stat_s
        assert abs(moved) < 2 * b.sigma_s
    across = Aircraft((100, 900, 200), (-10, -60, 0), 0, 20)
    a0, a1 = clock_b(across, 0.0), clock_b(across, 0.06)
    assert a0.sigma_cross_s < 0.05 * b0.sigma_cross_s
    assert abs(a1.offset_s - a0.offset_s) < 1 * MS


def test_aspect_sigma_is_fraction_of_extent_times_sine_of_view_angle():
    from skyfix.fuse.sync import _aspect_sigma

    g = np.radians(35.0)
    rays = np.array([[[0.0, 0.0, 1.0], [np.sin(g), 0.0, np.cos(g)], [0.0, 0.0, 1.0]]])
    t = np.array([0.0, 1.0])
    members = {n: RayTrack(n, 0, t, np.tile([0.0, 0.0, 1.0], (2, 1)), 1e-3, 0.0, e)
               for n, e in (("A", 0.2), ("B", 0.1), ("C", 0.3))}
    valid = np.array([[True, True, False]])
    s = _aspect_sigma(members, ["A", "B", "C"], np.array([0.5]), np.zeros(3), rays, valid, 0.02)
    assert s[0] == pytest.approx([0.02 * 0.2 * np.sin(g), 0.02 * 0.1 * np.sin(g), 0.0])
    # one valid ray: nothing to differ from
    s1 = _aspect_sigma(members, ["A", "B", "C"], np.array([0.5]), np.zeros(3), rays,
                       np.array([[True, False, False]]), 0.02)
    assert np.all(s1 == 0)


def test_extended_body_centroids_differ_between_sites_only_where_their_views_differ():
    from skyfix.fuse.synthetic import _visual_centroid

    t = np.arange(0.0, 24.0, 0.5)
    p = APPROACH.position(t)
    shift = {}
    for name, o in ATSUGI_SITES.items():
        d = p - np.asarray(o)
        shift[name] = _visual_centroid(APPROACH, t, d) - d        # m, site -> centroid
    rng_a = np.linalg.norm(p - np.asarray(ATSUGI_SITES["A"]), axis=-1)
    diff = np.linalg.norm(shift["A"] - shift["B"], axis=-1)
    assert np.all(np.linalg.norm(shift["A"], axis=-1) < APPROACH.wingspan_m / 2)
    assert diff[rng_a < 60].max() > 2.0        # close pass: metres apart on the body
    assert diff[rng_a > 600].max() < 0.5       # far: nearly the same point


@pytest.mark.parametrize("seed", [0, 3])
def test_clock_sigma_covers_the_aspect_difference_of_an_extended_body(seed):
    # the sites see the silhouette centroid of a 30 m aircraft (flat plates, perspective):
    # a different body point from each site on the close pass, which mimics a clock
    # offset; far away a constant one, which is exactly a clock offset on a straight pass
    spec = SceneSpec(ATSUGI_SITES, [APPROACH], duration_s=24, sigma_px=0.5,
                     extended_body=True, clock_offsets_s={"A": 0.020, "B": -0.020})
    # the clock fit weighted by the same aspect term as the rays (scale 1): its statistical
    # sigma alone is then too small, as below
    res, *_ = run(spec, seed=seed, config=FuseConfig(
        sigma_size_fraction=0.0, clock_aspect_fraction=0.02, clock_fit_aspect_scale=1.0))
    b = res.offsets.set_index("site").loc["B"]
    assert b.status == "estimated"
    err = b.offset_s - (-0.040)
    # the default scale (1.5) weights the close pass less in the clock fit: no worse here
    b15 = run(spec, seed=seed)[0].offsets.set_index("site").loc["B"]
    assert abs(b15.offset_s + 0.040) <= abs(err) + 0.5 * MS
    assert abs(b15.offset_s + 0.040) < 2 * b15.sigma_s
    # the part no fit of one straight pass can remove: 2 % of the body's extent over speed
    assert b.sigma_aspect_s == pytest.approx(0.02 * APPROACH.wingspan_m / 70.3, rel=0.25)
    assert b.sigma_s == pytest.approx(np.sqrt(b.sigma_stat_s ** 2 + b.sigma_aspect_s ** 2
                                              + b.sigma_cross_s ** 2))
    assert abs(err) < 2 * b.sigma_s                  # honest with the aspect term ...
    assert abs(err) > 2 * b.sigma_stat_s             # ... and not without it (these seeds)
    assert abs(err) < 20 * MS


def test_group_offsets_close_the_objects_rays_and_share_the_clocks_between_objects():
    from skyfix.fuse.sync import estimate_group_offsets

    spec = SceneSpec(ATSUGI_SITES, [APPROACH], duration_s=24, sigma_px=0.5,
                     false_tracks_per_site=0, clock_offsets_s={"A": 0.0, "B": -0.040})
    tables, truth, cams = make_scene(spec, seed=2)
    # no lag prior: the clocks' sigma is their statistical one
    cfg = FuseConfig(sigma_size_fraction=0.0, lag_prior_fraction=0.0)
    members = {s: tracks_from_table(df, s, cams[s], cfg)[0] for s, df in tables.items()}
    names = list(ATSUGI_SITES)
    o = np.array([ATSUGI_SITES[n] for n in names])
    # the clocks say -25 ms (from other objects, say); this object's rays close at -40 ms
    clock = pd.DataFrame({"site": names, "offset_s": [0.0, -0.025], "sigma_s": [0.0, 0.001],
                          "sigma_stat_s": [0.0, 0.001], "status": ["reference", "estimated"]})
    # the only object of its sites: its own fit, as it is
    off1, sig1, st1 = estimate_group_offsets(members, names, o, cfg, clock, np.array([1, 1]))
    assert st1 == ["reference", "group"]
    assert abs(off1[1] - (-0.040)) < 3 * sig1[1] + 0.5 * MS
    assert sig1[1] < 5 * MS
    # one of several objects: the inverse-variance mean of its fit and the shared clocks
    off2, sig2, st2 = estimate_group_offsets(members, names, o, cfg, clock, np.array([2, 2]))
    w = (off2[1] - (-0.025)) / (off1[1] - (-0.025))
    assert st2 == ["reference", "group"]
    assert w == pytest.approx(0.001 ** 2 / (0.001 ** 2 + sig1[1] ** 2))
    assert 0.05 < w < 0.95
    assert sig2[1] == pytest.approx(1 / np.hypot(1 / 0.001, 1 / sig1[1]))
    # a fit that cannot see the offset: the clocks are kept
    unobs = clock.assign(status=["reference", "unobservable"])
    off3, _, st3 = estimate_group_offsets(members, names, o, cfg, unobs, np.array([1, 1]))
    assert st3 == ["reference", "unobservable"] and off3[1] == -0.025


# --- association ------------------------------------------------------------------------

def test_association_three_aircraft_three_sites_false_tracks_and_fragments():
    sites = {"A": (0, 0, 1), "B": (350, 80, 1), "C": (120, 380, 1)}
    acs = [Aircraft((-900, 100, 300), (70, 5, -2), 0, 25),
           Aircraft((900, 600, 450), (-60, -10, 0), 0, 25),
           Aircraft((100, -900, 200), (5, 75, 3), 0, 25)]
    spec = SceneSpec(sites, acs, duration_s=25, false_tracks_per_site=2,
                     clock_offsets_s={"B": 0.015, "C": -0.02},
                     gap_s={("B", 0): (10.0, 11.5)})
    tables, truth, cams = make_scene(spec, seed=5)
    # split site C's track of aircraft 1 into two identify tracks (a tracker break)
    c = tables["C"]
    m = (c.object_id == 1) & (c.t_unix_s > T0_UNIX_S + 12.0)
    c.loc[m, "track_id"] = 99
    res = _fuse_tables(tables, cams, sites, FuseConfig(sigma_size_fraction=0.0))
    # map every site track to its object through the tables
    obj = {(s, int(t)): int(df[df.track_id == t].object_id.iloc[0])
           for s, df in tables.items() for t in df.track_id.unique()}
    found = {}
    for tid, g in res.association.groupby("track_id"):
        objects = {obj[(r.site, r.site_track_id)] for r in g.itertuples()}
        assert len(objects) == 1, f"track {tid} mixes objects {objects}"
        found[objects.pop()] = set(g.site)
    assert set(found) == {0, 1, 2}                       # no bird was located
    assert all(v == {"A", "B", "C"} for v in found.values())
    frag = res.association[(res.association.site == "C")]
    assert {99} <= set(frag.site_track_id)
    for k, ft in enumerate(res.tracks):
        oid = obj[(next(iter(ft.members)), ft.members[next(iter(ft.members))].track_id
                   if not isinstance(ft.members[next(iter(ft.members))].track_id, tuple)
                   else ft.members[next(iter(ft.members))].track_id[0])]
        e, _ = errors(res, truth, 0.0, object_id=oid, track=k)
        assert np.sqrt((e ** 2).sum(1).mean()) < 5.0


def test_two_sites_two_simultaneous_aircraft():
    acs = [APPROACH, Aircraft((-700, 1200, 300), (40, -50, 0), 0, 24)]
    spec = SceneSpec(ATSUGI_SITES, acs, duration_s=24, false_tracks_per_site=2,
                     clock_offsets_s={"A": 0.02, "B": -0.02})
    res, tables, truth, _ = run(spec, seed=6)
    obj = {(s, int(t)): int(df[df.track_id == t].object_id.iloc[0])
           for s, df in tables.items() for t in df.track_id.unique()}
    pairs = sorted(tuple(sorted(obj[(r.site, r.site_track_id)] for r in g.itertuples()))
                   for _, g in res.association.groupby("track_id"))
    assert pairs == [(0, 0), (1, 1)]


# --- geometry: crossing and N sites -----------------------------------------------------

def test_crossing_geometry_paper_formula_fails_nview_does_not():
    sites = {"A": (0, -60, 1.5), "B": (0, 60, 1.5)}
    ac = Aircraft((250, -480, 150), (0, 60, 0), 0, 16)
    spec = SceneSpec(sites, [ac], duration_s=16, false_tracks_per_site=0)
    res, _, truth, _ = run(spec, seed=1)
    ft = res.tracks[0]
    P = truth_at(truth, 0, ft.t_s)
    a = np.array(sites["A"], float)
    b = np.array(sites["B"], float)
    rays = {s: ft.members[s].sample(ft.t_s, 0.35)[0] for s in "AB"}
    az = {s: np.degrees(np.arctan2(r[:, 0], r[:, 1])) for s, r in rays.items()}
    el_a = np.degrees(np.arcsin(rays["A"][:, 2]))
    paper = paper_forward_intersection(a, b, az["A"], el_a, az["B"])
    abeam = (np.abs(np.mod(az["A"], 360) - 90) < 25) & (np.abs(np.mod(az["B"], 360) - 90) < 25)
    assert abeam.sum() > 30
    e_paper = np.linalg.norm(paper - P, axis=-1)[abeam]
    e_ours = np.linalg.norm(ft.p_enu - P, axis=-1)[abeam]
    e_paper = np.where(np.isfinite(e_paper), e_paper, 1e6)
    assert np.sqrt(np.mean(e_ours ** 2)) < 1.5
    assert np.sqrt(np.mean(e_paper ** 2)) > 10 * np.sqrt(np.mean(e_ours ** 2))


def test_three_sites_better_than_two():
    sites3 = {"A": (-40, 200, 1.5), "B": (90, 260, 1.5), "C": (30, 420, 1.5)}
    ac = Aircraft((-600, 1400, 180), (25, -66, -3.5), 0, 25)
    cfg = FuseConfig(sigma_size_fraction=0.0)
    sm3, sm2 = [], []
    for seed in (7, 8, 9):
        spec3 = SceneSpec(sites3, [ac], duration_s=25, false_tracks_per_site=0,
                          clock_offsets_s={"B": 0.01, "C": -0.01})
        res3, tables, truth, cams = run(spec3, seed=seed)
        tracks2 = []
        for s in ("A", "B"):
            tracks2 += tracks_from_table(tables[s], s, cams[s], cfg)
        res2 = fuse_tracks(tracks2, ["A", "B"], np.array([sites3["A"], sites3["B"]], float), cfg)
        e3, ft3 = errors(res3, truth, 0.0)
        e2, ft2 = errors(res2, truth, 0.0)
        assert np.median(ft3.n_rays) == 3
        raw3 = np.sqrt(((ft3.point_enu - truth_at(truth, 0, ft3.t_s)) ** 2).sum(1).mean())
        raw2 = np.sqrt(((ft2.point_enu - truth_at(truth, 0, ft2.t_s)) ** 2).sum(1).mean())
        assert raw3 < 0.75 * raw2                     # every epoch: the third ray helps
        sm3.append(np.sqrt((e3 ** 2).sum(1).mean()))
        sm2.append(np.sqrt((e2 ** 2).sum(1).mean()))
    assert np.mean(sm3) < np.mean(sm2)


# --- honest sigma -----------------------------------------------------------------------

@pytest.mark.parametrize("wander, size_fraction", [(0.0, 0.0), (0.08, 0.08)])
def test_nees_of_smoothed_positions_is_consistent(wander, size_fraction):
    # white pixel noise only, or also an extended object's wandering visual centroid
    nees = []
    # 0.02: the clock fit's aspect term for rays without the aspect correction (these
    # synthetic tables have no blob areas, so none is made)
    cfg = FuseConfig(sigma_size_fraction=size_fraction, clock_aspect_fraction=0.02)
    for seed in range(3):
        spec = SceneSpec(ATSUGI_SITES, [APPROACH], duration_s=24, false_tracks_per_site=0,
                         clock_offsets_s={"A": 0.02, "B": -0.02}, max_range_m=1500,
                         centroid_wander_fraction=wander)
        res, _, truth, _ = run(spec, seed=10 + seed, config=cfg)
        e, ft = errors(res, truth, 0.02)
        nees.append(np.einsum("ei,eij,ej->e", e, np.linalg.inv(ft.cov_p), e).mean())
    # chi-square with 3 degrees of freedom has mean 3; smoothed errors are correlated in
    # time, so a few runs scatter widely around it
    # with the centroid wander the correlated part is added in full (conservative: NEES < 3)
    lo = 1.0 if wander == 0 else 0.4
    assert lo < np.mean(nees) < 6.0, nees


def _binned_sigma_check(config, seeds=range(3)):
    """Pooled over seeds, per range bin: (rms 3D error / rms sigma_m, mean NEES)."""
    out = {}
    rows = []
    for seed in seeds:
        spec = SceneSpec(ATSUGI_SITES, [APPROACH], duration_s=24, false_tracks_per_site=0,
                         clock_offsets_s={"A": 0.02, "B": -0.02}, max_range_m=1500)
        res, _, truth, _ = run(spec, seed=20 + seed, config=config)
        e, ft = errors(res, truth, 0.02)
        P = truth_at(truth, 0, ft.t_s - 0.02)
        rng = np.linalg.norm(P[:, None, :] - np.array(list(ATSUGI_SITES.values()))[None],
                             axis=-1).max(-1)
        rows.append((rng, (e ** 2).sum(1), np.trace(ft.cov_p, axis1=1, axis2=2),
                     np.einsum("ei,eij,ej->e", e, np.linalg.inv(ft.cov_p), e)))
    rng, e2, s2, nees = (np.concatenate(c) for c in zip(*rows))
    for lo, hi in [(0, 500), (500, 1000), (1000, 1600)]:
        m = (rng > lo) & (rng <= hi)
        out[hi] = (float(np.sqrt(e2[m].mean() / s2[m].mean())), float(nees[m].mean()))
    return out


def test_sigma_is_neither_much_smaller_nor_much_larger_than_the_error_per_range_bin():
    # white centroid noise (0.5 px): the reported sigma_m must match the actual 3D error in
    # every range bin (ratio of RMS error to RMS sigma near 1, NEES near 3), not only on
    # average over the track
    for hi, (ratio, nees) in _binned_sigma_check(FuseConfig(sigma_size_fraction=0.0)).items():
        assert 0.5 < ratio < 2.0, (hi, ratio, nees)
        assert 1.2 < nees < 7.0, (hi, ratio, nees)


def test_sigma_check_detects_an_inflated_model():
    # the same check fails when the model adds a centroid wander the rays do not have
    # (the end-to-end symptom before 2026-12-12: sigma_m 4-20x the error)
    res = _binned_sigma_check(FuseConfig(sigma_size_fraction=0.08), seeds=range(1))
    assert min(r for r, _ in res.values()) < 0.5, res


# --- run folder -------------------------------------------------------------------------

def _write_run(tmp_path, spec, seed=0, runway=None):
    tables, truth, cams = make_scene(spec, seed=seed)
    survey = synthetic_survey(spec.sites_enu, cams, runway_heading_deg=runway)
    (tmp_path / "identify").mkdir()
    for s, df in tables.items():
        df.drop(columns=["object_id"]).to_parquet(tmp_path / "identify" / f"{s}.parquet")
    return survey, truth


def test_fuse_run_writes_every_output(tmp_path):
    spec = SceneSpec(ATSUGI_SITES, [APPROACH], duration_s=20,
                     clock_offsets_s={"A": 0.02, "B": -0.02})
    survey, truth = _write_run(tmp_path, spec, runway=190.0)
    traj = fuse_run(tmp_path, survey)
    for f in ("trajectory.csv", "trajectory.geojson", "trajectory.kml", "summary.txt",
              "fuse/clock_offsets.csv", "fuse/association.csv", "fuse/pairs.csv",
              "fuse/epochs.parquet", "fuse/done.json"):
        assert (tmp_path / f).is_file(), f
    back = read_trajectory_csv(tmp_path / "trajectory.csv")
    assert len(back) == len(traj) > 100
    for c in ("ve_mps", "vn_mps", "vu_mps", "x_rwy_m", "y_rwy_m", "z_rwy_m", "sigma_up_m"):
        assert c in back.columns
    assert back.n_sites.min() == 2
    off = pd.read_csv(tmp_path / "fuse" / "clock_offsets.csv")
    assert list(off.columns[:3]) == ["site", "offset_s", "sigma_s"]
    # speed from the smoother, 70 m/s true
    mid = back.iloc[len(back) // 2]
    assert np.hypot(mid.ve_mps, mid.vn_mps) == pytest.approx(70.0, abs=2.0)
    ev = evaluate_trajectory(back, truth, sites_enu=survey.sites_enu, time_offset_s=0.02)
    row = ev[ev.within_m == 500].iloc[0]
    assert row.n > 50 and row.rms_3d_m < 1.0
    assert "clock offsets" in (tmp_path / "summary.txt").read_text()


def test_fuse_run_missing_identify_table_names_file(tmp_path):
    spec = SceneSpec(ATSUGI_SITES, [APPROACH], duration_s=5)
    _, _, cams = make_scene(spec)
    survey = synthetic_survey(spec.sites_enu, cams)
    with pytest.raises(DataError, match=r"identify[/\\]A\.parquet"):
        fuse_run(tmp_path, survey)


def test_fuse_config_errors_name_the_key():
    with pytest.raises(ConfigError, match="fuse.bogus"):
        FuseConfig.from_dict({"bogus": 1}, "survey.toml")
    with pytest.raises(ConfigError, match="fuse.max_gap_s"):
        FuseConfig.from_dict({"max_gap_s": "x"}, "survey.toml")
    with pytest.raises(ConfigError, match="fuse.smoother"):
        FuseConfig.from_dict({"smoother": "kalman"})
    with pytest.raises(ConfigError, match="fuse.refine_reference.*'refused' or 'triangulated'"):
        FuseConfig.from_dict({"refine_reference": "joint"}, "survey.toml")
    assert FuseConfig.from_dict({"refine_reference": "triangulated"}).refine_reference == "triangulated"
    assert FuseConfig().refine_min_gain == 0.03
    assert FuseConfig.from_dict({"clock_fit_aspect_scale": 2}).clock_fit_aspect_scale == 2.0
    with pytest.raises(ConfigError, match="fuse.clock_fit_aspect_scale"):
        FuseConfig.from_dict({"clock_fit_aspect_scale": -1.0}, "survey.toml")
    with pytest.raises(ConfigError, match=r"fuse.refine_min_gain.*fraction in \[0, 1\)"):
        FuseConfig.from_dict({"refine_min_gain": 1.0}, "survey.toml")
    assert FuseConfig.from_dict({"reference_site": "mean", "epoch_step_s": 0.1}).epoch_step_s == 0.1


def test_evaluate_trajectory_zero_on_truth():
    sites = np.array([[0, 0, 0], [100, 0, 0]], float)
    t = T0_UNIX_S + np.arange(0, 10, 0.1)
    truth = pd.DataFrame({"object_id": 1, "t_unix_s": t, "east_m": 100 * np.arange(100),
                          "north_m": 0.0, "up_m": 100.0})
    traj = pd.DataFrame({"track_id": 1, "t_unix_s": t + 0.5, "east_m": truth.east_m,
                         "north_m": 0.0, "up_m": 103.0, "sigma_m": 1.0})
    err = trajectory_errors(traj, truth, sites_enu=sites, time_offset_s=0.5)
    assert np.allclose(err.err_up_m, 3.0) and np.allclose(err.err_h_m, 0.0)
    ev = evaluate_trajectory(traj, truth, sites_enu=sites, time_offset_s=0.5)
    assert ev.iloc[-1].n == 100
    x = 100.0 * np.arange(100)
    rmax = np.maximum(np.hypot(x, 100), np.hypot(x - 100, 100))
    assert ev[ev.within_m == 500].iloc[0].n == int((rmax <= 500).sum())


def test_fuse_run_without_aircraft_writes_empty_results(tmp_path):
    spec = SceneSpec(ATSUGI_SITES, [], duration_s=20, false_tracks_per_site=2)
    survey, _ = _write_run(tmp_path, spec)
    traj = fuse_run(tmp_path, survey)
    assert len(traj) == 0
    back = pd.read_csv(tmp_path / "trajectory.csv")
    assert len(back) == 0 and "sigma_m" in back.columns
    assert "located tracks: 0" in (tmp_path / "summary.txt").read_text()



def test_centroid_wander_scales_with_the_blob_extent_not_sqrt_area():
    # a thin airframe: a 100 x 10 px box of which 300 px are covered; its centroid wanders
    # over its 100 px length (sqrt(area) = 17 px would understate that 6 times)
    from skyfix.fuse.synthetic import _camera

    n = 40
    t = T0_UNIX_S + np.arange(n) / 30
    df = pd.DataFrame({"t_unix_s": t, "track_id": 1, "class": "aircraft", "confidence": 0.9,
                       "u_px": 300 + 2 * np.arange(n), "v_px": np.full(n, 400.0),
                       "bbox_w_px": 100, "bbox_h_px": 10, "area_px": 300.0})
    cam = _camera(0.0)
    df[["ray_e", "ray_n", "ray_u"]] = cam.pixel_to_ray_enu(df.u_px.to_numpy(), df.v_px.to_numpy())
    (tr,) = tracks_from_table(df, "A", cam, FuseConfig(sigma_size_fraction=0.08))
    want = cam.angular_sigma_rad(df.u_px.to_numpy(), df.v_px.to_numpy(), 8.0)
    np.testing.assert_allclose(tr.sigma_corr_rad, want, rtol=1e-9)
    assert np.all(tr.sigma_rad >= tr.sigma_corr_rad)


def test_summary_names_site_tracks_whose_rays_miss(tmp_path):
    # site B's camera 5 deg off in tilt (not in camera.toml): the pair is rejected, and
    # summary.txt says which site tracks were not located and what to check, not only
    # "located tracks: 0"
    spec = SceneSpec(ATSUGI_SITES, [APPROACH], duration_s=20, false_tracks_per_site=0)
    survey, _ = _write_run(tmp_path, spec, runway=190.0)
    fuse_run(tmp_path, survey)
    good = (tmp_path / "summary.txt").read_text()
    assert "located tracks: 1" in good and "not located" not in good
    p = tmp_path / "identify" / "B.parquet"
    df = pd.read_parquet(p)
    a = np.radians(5.0)  # rotate the rays about the east axis
    n, u = df.ray_n.to_numpy(), df.ray_u.to_numpy()
    df["ray_n"], df["ray_u"] = np.cos(a) * n - np.sin(a) * u, np.sin(a) * n + np.cos(a) * u
    df.to_parquet(p)
    fuse_run(tmp_path, survey)
    bad = (tmp_path / "summary.txt").read_text()
    assert "located tracks: 0" in bad
    assert "site tracks not located (2)" in bad and "heading/tilt" in bad
    assert "site A track 0: best match site B track 0" in bad
    assert "site A track" in bad and "site B track" in bad


def test_summary_names_matched_tracks_that_do_not_triangulate(tmp_path, caplog):
    # the pair is matched, but no epoch reaches min_convergence_deg (as for an aircraft
    # 5 km away seen from sites 50 m apart): the summary says so instead of nothing
    far = Aircraft(p0_enu=(-3000.0, 2500.0, 3000.0), v_enu=(200.0, 0.0, 0.0), t_end_s=10.0)
    spec = SceneSpec(ATSUGI_SITES, [far], duration_s=10, false_tracks_per_site=0,
                     max_range_m=8000.0)
    survey, _ = _write_run(tmp_path, spec, runway=190.0)
    with caplog.at_level("WARNING", logger="skyfix.fuse"):
        fuse_run(tmp_path, survey)
    text = (tmp_path / "summary.txt").read_text()
    assert "located tracks: 0" in text
    assert "matched across sites but not located (2)" in text and "A 0, B 0" in text
    # warned once, not once per fuse pass (the aspect correction's second pass)
    assert sum("triangulates at" in r.getMessage() for r in caplog.records) == 1


def test_association_keeps_the_long_track_of_a_split_over_a_short_one():
    """Site A's tracker split the approach: a 2 s track of its start, and a track that began
    on a still blob at the horizon and then followed the aircraft to the end (the two
    overlap in time, so only one can join B's single track). The long one must: greedy
    cheapest-pair-first took the 2 s pair and left the pass unlocated (a shaking atsugi
    survey, BENCHMARKS.md "Mount shake")."""
    spec = SceneSpec(ATSUGI_SITES, [APPROACH], duration_s=24)
    tables, truth, cams = make_scene(spec, seed=3)
    a = tables["A"]
    air = a[a.object_id == 0]
    a.loc[air.index[air.t_unix_s < T0_UNIX_S + 2.0], "track_id"] = 11
    a.loc[air.index[air.t_unix_s >= T0_UNIX_S + 2.0], "track_id"] = 16
    # the horizon blob that started track 16: a still ray 20 deg away, 0.5-2 s
    still = air[(air.t_unix_s >= T0_UNIX_S + 0.5) & (air.t_unix_s < T0_UNIX_S + 2.0)].copy()
    ray = az_el_to_unit_enu(np.radians(330.0), np.radians(0.6))
    still[["ray_e", "ray_n", "ray_u"]] = ray
    still["track_id"] = 16
    still["det_id"] += 100000
    tables["A"] = pd.concat([a, still]).sort_values(["track_id", "t_unix_s"],
                                                     ignore_index=True)
    res = _fuse_tables(tables, cams, ATSUGI_SITES, FuseConfig(sigma_size_fraction=0.0))
    a_tracks = set(res.association[res.association.site == "A"].site_track_id)
    assert 16 in a_tracks and 11 not in a_tracks
    assert len(res.tracks) == 1 and res.tracks[0].t_s[-1] - res.tracks[0].t_s[0] > 15.0
