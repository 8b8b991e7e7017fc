"""The batched / vectorized forms of identify's hot loops give, bit for bit, what the one-at-a-
time forms they replaced give (identify's outputs must not depend on how they are computed)."""

import math

import cv2
import numpy as np
import pandas as pd

from skyfix.identify.classify import Classifier, preprocess_crops
from skyfix.identify.run import _rows
from skyfix.identify.track import (Tracker, TrackerConfig, _angle, _arc_subsample, _cross,
                                   _tangent_basis)


def _pass(rng, n, rate_deg_s=3.0, dt=0.1):
    """A noisy constant-rate pass on the sphere: times (n,), unit rays (n, 3)."""
    t = 1000.0 + dt * np.arange(n) + rng.uniform(0, 0.01, n)
    t[n // 3] = t[n // 3 - 1]  # a same-time detection (a split blob)
    p0 = rng.normal(size=3)
    p0 /= np.linalg.norm(p0)
    e = np.cross(p0, rng.normal(size=3))
    e /= np.linalg.norm(e)
    a = np.radians(rate_deg_s) * (t - t[0])
    r = p0 * np.cos(a)[:, None] + e * np.sin(a)[:, None] + rng.normal(0, 1e-3, (n, 3))
    return t, r / np.linalg.norm(r, axis=1, keepdims=True)


def _one_update(x, P, y, Sinv, H):
    """The one-track Kalman update (2-D matmuls, vector dot and norm)."""
    K = P @ H.T @ Sinv
    x = x + K @ y
    P = (np.eye(6) - K @ H) @ P
    n = np.linalg.norm(x[:3])
    p = x[:3] / n
    v = x[3:] - p * (x[3:] @ p)
    return np.concatenate([p, v]), Tracker._tangent_only(P[None], p[None])[0]


def _one_backward(trk, rays, t):
    """The one-piece backward filter, one detection at a time."""
    k = Tracker(trk.config)
    k._spawn(rays[-1:], -t[-1])
    for z, tt in zip(rays[-2::-1], t[-2::-1]):
        if -tt <= k.t_last[0]:
            continue
        k._predict(-tt)
        y, S, Sinv, H, _, _ = k._innovation(np.array([0]), z[None])
        k.x[0], k.P[0] = _one_update(k.x[0], k.P[0], y[0, 0], Sinv[0, 0], H[0])
    return k.x[0], k.P[0]


def test_backward_filter_of_many_pieces_is_that_of_each_piece():
    rng = np.random.default_rng(3)
    trk = Tracker(TrackerConfig())
    pieces = [_pass(rng, n, rate) for n, rate in [(3, 1.0), (12, 5.0), (40, 20.0), (7, 0.0),
                                                  (25, 2.0)]]
    xs, Ps = trk._filter_backward_many([r for _, r in pieces], [t for t, _ in pieces])
    for i, (t, r) in enumerate(pieces):
        x1, P1 = _one_backward(trk, r, t)
        assert np.array_equal(xs[i], x1)
        assert np.array_equal(Ps[i], P1)
        # and the filter moved: the state is the first ray's direction, not the last one's
        assert float(xs[i][:3] @ r[0]) > float(xs[i][:3] @ r[-1]) or len(t) < 4 \
            or np.allclose(r[0], r[-1], atol=1e-2)


def test_batched_update_is_the_one_track_update():
    rng = np.random.default_rng(5)
    trk = Tracker(TrackerConfig())
    t, r = _pass(rng, 6)
    trk._spawn(r, t[0])
    trk._predict(t[0] + 0.1)
    z = r + rng.normal(0, 1e-3, r.shape)
    z /= np.linalg.norm(z, axis=1, keepdims=True)
    idx = np.array([4, 0, 2])
    y, S, Sinv, H, _, _ = trk._innovation(idx, z)
    want = [_one_update(trk.x[k], trk.P[k], y[j, j], Sinv[j, j], H[j]) for j, k in enumerate(idx)]
    x_before = trk.x.copy()
    trk._update_many(idx, y[np.arange(3), np.arange(3)], Sinv[np.arange(3), np.arange(3)], H)
    for (x1, P1), k in zip(want, idx):
        assert np.array_equal(trk.x[k], x1)
        assert np.array_equal(trk.P[k], P1)
    untouched = [k for k in range(6) if k not in idx]
    assert np.array_equal(trk.x[untouched], x_before[untouched])


def test_cross_is_numpy_cross_and_c_ordered():
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(50, 3)), rng.normal(size=(1, 3))
    c = _cross(a, b)
    assert np.allclose(c, np.cross(a, b), rtol=0, atol=1e-15)
    assert c.flags["C_CONTIGUOUS"]
    assert np.array_equal(_cross(a[3], b[0]), c[3])
    B = _tangent_basis(a / np.linalg.norm(a, axis=1, keepdims=True))
    assert np.allclose(np.einsum("nki,nkj->nij", B, B), np.eye(2), atol=1e-12)


def _arc_loop(t, r, min_step_s, min_arc_rad):
    keep = [0]
    for i in range(1, len(t)):
        if t[i] - t[keep[-1]] >= min_step_s and _angle(r[i], r[keep[-1]]) >= min_arc_rad:
            keep.append(i)
    return keep


def test_arc_subsample_is_the_loop():
    rng = np.random.default_rng(1)
    for n, rate in [(1, 3.0), (2, 50.0), (30, 0.5), (200, 4.0), (200, 40.0)]:
        t, r = _pass(rng, n, rate)
        t = np.unique(t)
        r = r[:len(t)]
        for step, arc in [(0.2, 2.0), (0.0, 0.5), (1.0, 0.1)]:
            want = _arc_loop(t, r, step, math.radians(arc))
            assert _arc_subsample(t.tolist(), r, step, math.radians(arc)) == want
    t, r = _pass(rng, 200, 4.0)
    assert len(_arc_loop(t, r, 0.2, math.radians(2.0))) > 5  # the case is not trivial


def test_rows_give_iterrows_values():
    f = pd.DataFrame({"track_id": np.array([3, 7], np.int64), "x": [1.5, np.nan],
                      "still_piece": [True, False], "site": ["A", "A"]})
    for (_, a), b in zip(f.iterrows(), _rows(f)):
        for c in f.columns:
            va, vb = a[c], getattr(b, c)
            assert type(va) is type(vb)
            assert va == vb or (va != va and vb != vb)
        assert b.get("missing", 42) == 42


def test_predict_proba_in_batches_is_the_whole_array_path():
    rng = np.random.default_rng(2)
    crops = []
    for i in range(23):
        h, w = int(rng.integers(4, 60)), int(rng.integers(4, 60))
        img = rng.integers(0, 255, (h, w, 3), dtype=np.uint8)
        crops.append(cv2.imencode(".png", img)[1].tobytes())
    crops[5], crops[11] = None, b""  # unreadable crops: NaN, and not in any batch
    clf = Classifier(batch_size=4)
    p = clf.predict_proba(crops)
    x, valid = preprocess_crops(crops, clf.input_size)
    want = np.full(len(crops), np.nan, np.float32)
    want[valid] = clf.predict_proba_array(x[valid])
    assert np.array_equal(p, want, equal_nan=True)
    assert np.isnan(p[5]) and np.isnan(p[11]) and np.isfinite(np.delete(p, [5, 11])).all()
