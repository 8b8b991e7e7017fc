"""N-view triangulation: exactness, honest covariance (chi-square), the paper's formula."""

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from scipy import stats

from scipy.spatial.transform import Rotation

from skyfix.errors import GeometryError
from skyfix.triangulate import (TriangulationFlag, orientation_covariance,
                                paper_forward_intersection, predicted_sigma_m, triangulate)


def rays_to(X, sites):
    v = X[..., None, :] - sites
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def perturb(d, sigma, rng):
    """Isotropic angular noise of 1-sigma ``sigma`` (rad) in both perpendicular directions."""
    b1 = np.cross(d, [0.0, 0.0, 1.0])
    b1 /= np.linalg.norm(b1, axis=-1, keepdims=True)
    b2 = np.cross(d, b1)
    n = rng.normal(0, 1, d.shape[:-1] + (2,)) * np.asarray(sigma)[..., None]
    dd = d + b1 * n[..., :1] + b2 * n[..., 1:]
    return dd / np.linalg.norm(dd, axis=-1, keepdims=True)


site_sets = st.integers(2, 5).flatmap(lambda n: st.lists(
    st.tuples(st.floats(-400, 400), st.floats(-400, 400), st.floats(-5, 30)),
    min_size=n, max_size=n))


@given(site_sets, st.floats(-800, 800), st.floats(-800, 800), st.floats(40, 900))
def test_noise_free_rays_recover_the_point(sites, x, y, z):
    sites = np.array(sites)
    if np.min(np.linalg.norm(sites[:, None] - sites[None], axis=-1) + np.eye(len(sites)) * 1e9) < 20:
        return  # coincident sites: no baseline
    X = np.array([x, y, z])
    d = rays_to(X, sites)
    r = triangulate(sites, d, 1e-3)
    if r.convergence_deg < 0.5:
        return
    np.testing.assert_allclose(r.point_enu, X, atol=1e-6)
    assert np.nanmax(r.residuals_rad) < 1e-9


@pytest.mark.parametrize("n_sites", [2, 3, 5])
def test_covariance_is_honest_chi_square(n_sites):
    rng = np.random.default_rng(42 + n_sites)
    sites = np.array([[0, 0, 0], [150, 10, 2], [-80, 200, 5], [300, -150, 0], [50, -300, 10.0]])[:n_sites]
    X = rng.uniform([-600, -600, 60], [600, 600, 500], (4000, 3))
    sigma = rng.uniform(2e-4, 2e-3, (4000, n_sites))
    d = perturb(rays_to(X, sites), sigma, rng)
    r = triangulate(sites, d, sigma)
    good = (r.flags & TriangulationFlag.ILL_CONDITIONED) == 0
    e = (r.point_enu - X)[good]
    nees = np.einsum("ni,nij,nj->n", e, np.linalg.inv(r.cov_enu[good]), e)
    # mean of chi2(3) is 3 with standard error sqrt(6/n): allow 4 standard errors
    assert abs(nees.mean() - 3.0) < 4 * np.sqrt(6 / len(nees)) + 0.05
    # and the distribution, not only the mean
    assert stats.kstest(nees, stats.chi2(3).cdf).pvalue > 1e-3


def test_invalid_rays_are_ignored_and_flags_set():
    sites = np.array([[0, 0, 0], [150, 0, 0], [0, 150, 0.0]])
    X = np.array([[50.0, 60.0, 300.0], [50.0, 60.0, 300.0]])
    d = rays_to(X, sites)
    d[0, 2] = [0, 0, 1.0]  # a wrong ray, but marked invalid
    valid = np.array([[True, True, False], [True, False, False]])
    r = triangulate(sites, d, 1e-3, valid)
    np.testing.assert_allclose(r.point_enu[0], X[0], atol=1e-6)
    assert r.n_rays.tolist() == [2, 1]
    assert r.flags[1] & TriangulationFlag.FEW_RAYS
    assert np.all(np.isnan(r.point_enu[1]))
    assert np.isnan(r.residuals_rad[0, 2])


def test_flags_for_narrow_convergence_behind_and_below():
    sites = np.array([[0, 0, 0], [10, 0, 0.0]])
    far = np.array([0.0, 5000.0, 300.0])
    r = triangulate(sites, rays_to(far, sites), 1e-3)
    assert r.flags & TriangulationFlag.ILL_CONDITIONED
    below = np.array([60.0, 50.0, -40.0])
    r = triangulate(sites, rays_to(below, sites), 1e-3)
    assert r.flags & TriangulationFlag.BELOW_GROUND
    # rays pointing away from the point they intersect behind the cameras
    up = np.array([60.0, 50.0, 200.0])
    r = triangulate(sites, -rays_to(up, sites), 1e-3)
    assert r.flags & TriangulationFlag.BEHIND_CAMERA


def test_paper_formula_agrees_with_n_view_away_from_singularity():
    rng = np.random.default_rng(0)
    A, B = np.array([0.0, 0.0, 2.0]), np.array([-150.0, 20.0, 2.0])
    X = np.column_stack([rng.uniform(-100, 100, 200), rng.uniform(100, 900, 200), rng.uniform(50, 400, 200)])
    dA, dB = rays_to(X, A[None])[:, 0], rays_to(X, B[None])[:, 0]
    azA = np.degrees(np.arctan2(dA[:, 0], dA[:, 1]))
    elA = np.degrees(np.arcsin(dA[:, 2]))
    azB = np.degrees(np.arctan2(dB[:, 0], dB[:, 1]))
    P = paper_forward_intersection(A, B, azA, elA, azB)
    np.testing.assert_allclose(P, X, atol=1e-6)
    r = triangulate(np.stack([A, B]), np.stack([dA, dB], 1), 1e-3)
    np.testing.assert_allclose(r.point_enu, P, atol=1e-6)


def test_paper_formula_breaks_at_azimuth_90_while_n_view_does_not():
    # Sites on an east-west baseline; the aircraft crosses the line through them (azimuth 90
    # from A, 270 from B), as a landing aircraft passing between the paper's two cameras does.
    # The horizontal rays are then collinear: the tan-slope intersection divides by ~0, while
    # the 3D rays still meet at a good angle.
    rng = np.random.default_rng(5)
    A, B = np.array([0.0, 0.0, 0.0]), np.array([150.0, 0.0, 0.0])
    X = np.column_stack([rng.uniform(30, 120, 500), rng.uniform(-2, 2, 500), rng.uniform(100, 200, 500)])
    sigma = 1e-3
    dA = perturb(rays_to(X, A[None])[:, 0], sigma, rng)
    dB = perturb(rays_to(X, B[None])[:, 0], sigma, rng)
    az = lambda d: np.degrees(np.arctan2(d[:, 0], d[:, 1]))
    P = paper_forward_intersection(A, B, az(dA), np.degrees(np.arcsin(dA[:, 2])), az(dB))
    r = triangulate(np.stack([A, B]), np.stack([dA, dB], 1), sigma)
    err_paper = np.linalg.norm(P - X, axis=-1)
    err_nview = np.linalg.norm(r.point_enu - X, axis=-1)
    assert np.median(err_nview) < 0.5
    assert np.percentile(err_nview, 99) < 5 * np.percentile(r.sigma_m, 99)
    # the same noise sends the tan form's northing far off (scatter across the track)
    assert np.median(err_paper) > 20 * np.median(err_nview)
    assert np.percentile(err_paper, 90) > 50.0
    # exactly on the line (the aircraft midway, 45 degrees up from both): tan(90) and
    # tan(270) are huge and the formula returns a point far from the truth, or NaN
    X0 = np.array([75.0, 0.0, 75.0])
    P = paper_forward_intersection(A, B, 90.0, 45.0, 270.0)
    assert not np.all(np.isfinite(P)) or np.linalg.norm(P - X0) > 10.0
    r0 = triangulate(np.stack([A, B]), rays_to(X0, np.stack([A, B])), sigma)
    np.testing.assert_allclose(r0.point_enu, X0, atol=1e-6)


def test_predicted_sigma_matches_triangulation_covariance():
    sites = np.array([[0, 0, 0], [150, 0, 0], [75, 130, 0.0]])
    X = np.array([[40.0, 300.0, 250.0], [500, -200, 120.0]])
    s = predicted_sigma_m(X, sites, 1e-3)
    r = triangulate(sites, rays_to(X, sites), 1e-3)
    np.testing.assert_allclose(s, r.sigma_m, rtol=1e-6)
    # more sites, smaller predicted error
    assert np.all(predicted_sigma_m(X, sites[:2], 1e-3) > s)


@given(site_sets, st.floats(-800, 800), st.floats(-800, 800), st.floats(40, 900),
       st.integers(0, 2 ** 31 - 1))
def test_orientation_covariance_is_the_triangulations_first_order_response(sites, x, y, z, seed):
    """The analytic covariance equals sum_k J_k S_k J_k^T with J_k from turning site k's ray
    by a small rotation and triangulating again (finite differences)."""
    sites = np.array(sites)
    if np.min(np.linalg.norm(sites[:, None] - sites[None], axis=-1) + np.eye(len(sites)) * 1e9) < 20:
        return
    X = np.array([x, y, z])
    d = rays_to(X, sites)
    tri = triangulate(sites, d, 1e-3, min_convergence_deg=0.0)
    if tri.convergence_deg < 5.0 or tri.flags & TriangulationFlag.BEHIND_CAMERA:
        return
    rng = np.random.default_rng(seed)
    n = len(sites)
    sig = rng.uniform(0.5e-3, 2e-3, n)
    s_rot = rng.uniform(0.0, 3e-3, (n, 3)) * (rng.random((n, 1)) < 0.7)
    C = orientation_covariance(sites, d, X, sig, s_rot)
    X0 = triangulate(sites, d, sig, min_convergence_deg=0.0, iterations=3).point_enu
    h = 1e-6
    C_fd = np.zeros((3, 3))
    for k in range(n):
        for j in range(3):
            dk = d.copy()
            dk[k] = Rotation.from_rotvec(h * np.eye(3)[j]).apply(d[k])
            g = (triangulate(sites, dk, sig, min_convergence_deg=0.0, iterations=3).point_enu
                 - X0) / h
            C_fd += s_rot[k, j] ** 2 * np.outer(g, g)
    scale = max(np.abs(C_fd).max(), 1e-12)
    np.testing.assert_allclose(C / scale, C_fd / scale, atol=1e-4)


def test_orientation_covariance_of_one_turned_site_is_rank_one():
    # two sites 300 m apart, the point 300 m above the midpoint; site A turned about up
    sites = np.array([[-150.0, 0.0, 0.0], [150.0, 0.0, 0.0]])
    X = np.array([0.0, 200.0, 300.0])
    d = rays_to(X, sites)
    s = np.array([[0.0, 0.0, 1e-3], [0.0, 0.0, 0.0]])
    C = orientation_covariance(sites, d, X, 1e-3, s)
    w, V = np.linalg.eigh(C)
    assert w[-1] > 0 and abs(w[0]) < 1e-12 * w[-1] and abs(w[1]) < 1e-12 * w[-1]
    # one rotation axis: a rank-1 covariance; A's turn mostly moves the point along B's
    # (unturned) line of sight, i.e. changes where on B's ray the rays meet
    assert abs(V[:, -1] @ d[1]) > 0.9
    with pytest.raises(GeometryError, match=r"\(N, 3\)"):
        orientation_covariance(sites, d, X, 1e-3, np.zeros((3, 3)))
    # epochs broadcast; an invalid ray (one site left) gives NaN, not a number
    C2 = orientation_covariance(sites, np.stack([d, d]), np.stack([X, X]), 1e-3, s,
                                valid=np.array([[True, True], [True, False]]))
    np.testing.assert_allclose(C2[0], C)
    assert np.isnan(C2[1]).all()
