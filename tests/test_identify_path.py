"""The gated path of an aircraft track (skyfix.identify.run.gated_path)."""

import numpy as np

from skyfix.frames import az_el_to_unit_enu
from skyfix.identify.config import DecisionConfig
from skyfix.identify.run import gated_path


def _ray(az_deg, el_deg):
    r = az_el_to_unit_enu(np.radians(az_deg), np.radians(el_deg))
    return np.asarray(r, float).reshape(-1, 3)


def _scene():
    """An aircraft track at 10 deg/s in azimuth (el 20) for t in [0, 2] s at 10 fps, then
    three seconds on: the same motion seen only inside a stationary tree track's blobs
    (centroids ON the path until t = 3 s), a stationary tree 8 deg off the path, and a
    bird 20 deg away."""
    t, rays, size, tid = [], [], [], []
    for i in range(21):  # the aircraft's own track, id 1
        t.append(i / 10)
        rays.append(_ray(100 + 10 * i / 10, 20))
        size.append(np.radians(1.0))
        tid.append(1)
    for i in range(21, 51):
        ti = i / 10
        if ti <= 3.0:  # merged with tree 2: centroid near the aircraft's direction
            t.append(ti)
            rays.append(_ray(100 + 10 * ti + 0.2, 20.1))
            size.append(np.radians(6.0))
            tid.append(2)
        t.append(ti)  # tree 3: stationary, well off the path
        rays.append(_ray(130, 12))
        size.append(np.radians(6.0))
        tid.append(3)
        t.append(ti)  # a bird far away
        rays.append(_ray(150, 40))
        size.append(np.radians(0.3))
        tid.append(-1)
    for ti in (3.6, 3.7):  # on the predicted path again, but after a gap > extend_coast_s
        t.append(ti)
        rays.append(_ray(100 + 10 * ti, 20))
        size.append(np.radians(1.0))
        tid.append(-1)
    return (np.asarray(t), np.vstack(rays), np.asarray(size), np.asarray(tid))


def test_extrapolated_path_claims_blobs_on_it_only():
    t, rays, size, tid = _scene()
    owner = gated_path(t, rays, size, tid, [1], DecisionConfig())
    on_path = (tid == 2)
    assert np.all(owner[on_path] == 1)  # the merged tree blobs on the aircraft's path
    assert np.all(owner[tid == 3] == -1)  # the tree off the path
    assert np.all(owner[(tid == -1) & (np.abs(rays[:, 2] - _ray(150, 40)[0, 2]) < 1e-9)] == -1)
    late = (tid == -1) & (t > 3.5) & (size > np.radians(0.5))
    assert late.sum() == 2 and np.all(owner[late] == -1)  # extrapolation stopped at the gap
    assert np.all(owner[tid == 1] == -1)  # its own detections are not "claimed"


def test_off_and_split_pass():
    t, rays, size, tid = _scene()
    assert np.all(gated_path(t, rays, size, tid, [1], DecisionConfig(extend_s=0)) == -1)
    # when the continuation is another aircraft track (a split pass), it is not claimed
    owner = gated_path(t, rays, size, tid, [1, 2], DecisionConfig())
    assert np.all(owner[tid == 2] == -1)


def test_interpolated_inside_span():
    # a second blob between two of the track's detections, on the interpolated direction
    t = np.array([0.0, 0.4, 0.2, 0.2])
    rays = np.vstack([_ray(0, 30), _ray(4, 30), _ray(2, 30.05), _ray(10, 30)])
    size = np.radians([1.0, 1.0, 0.5, 0.5])
    tid = np.array([5, 5, -1, 7])
    owner = gated_path(t, rays, size, tid, [5], DecisionConfig())
    assert owner.tolist() == [-1, -1, 5, -1]


def test_size_ratio_keeps_tiny_blobs_off_a_huge_aircrafts_path():
    # a close aircraft (40 deg blob) missed in one frame; a 0.3 deg bird and a 5 deg
    # fragment lie on its interpolated direction in that frame
    t = np.array([0.0, 0.4, 0.2, 0.2])
    rays = np.vstack([_ray(0, 30), _ray(8, 30), _ray(4, 31), _ray(4, 29)])
    size = np.radians([40.0, 40.0, 0.3, 5.0])
    tid = np.array([5, 5, -1, -1])
    off = DecisionConfig(extend_max_size_ratio=0)
    assert gated_path(t, rays, size, tid, [5], off).tolist() == [-1, -1, 5, 5]
    on = DecisionConfig()
    assert on.extend_max_size_ratio == 30
    assert gated_path(t, rays, size, tid, [5], on).tolist() == [-1, -1, -1, 5]
    # beyond the track's end too
    t2 = np.r_[t[:2], 0.5, 0.5]
    rays2 = np.vstack([rays[:2], _ray(10, 30.5), _ray(10, 29.5)])
    assert gated_path(t2, rays2, size, tid, [5], on).tolist() == [-1, -1, -1, 5]
    assert gated_path(t2, rays2, size, tid, [5], off).tolist() == [-1, -1, 5, 5]


def test_a_bird_beside_a_close_aircraft_is_not_its_part():
    """A close aircraft (18 deg blob) whose track ended, its next blob untracked and 6 deg
    behind the extrapolated direction (the pass curves); a bird 11 deg from the aircraft but
    nearer the prediction. Both pass the gate (half the aircraft's size is in its radius);
    only the blob of the aircraft's size is the aircraft, and the bird does not touch it
    (atsugi seed 12, site A frames 460-471: 10 bird detections labelled aircraft)."""
    t = np.r_[np.arange(11) / 10, 1.1, 1.1]
    rays = np.vstack([_ray(10 * ti, 20) for ti in t[:11]] + [_ray(4.5, 20), _ray(16, 20)])
    size = np.radians(np.r_[np.full(11, 18.0), 18.0, 0.6])
    tid = np.r_[np.full(11, 5), -1, -1]
    owner = gated_path(t, rays, size, tid, [5], DecisionConfig())
    assert owner[-2:].tolist() == [5, -1]
    # a second blob that touches the aircraft's (a split image) stays its part
    rays2 = np.vstack([rays[:12], _ray(12.0, 20)])
    assert gated_path(t, rays2, size, tid, [5], DecisionConfig())[-2:].tolist() == [5, 5]


def _pixel_table(rows):
    """Detections from (frame, u, v, w, h, area) at 10 fps; rays from a tangent plane at the
    zenith (1/275 rad a pixel), boxes centred on (u, v)."""
    import pandas as pd

    f, u, v, w, h, a = (np.asarray(c, float) for c in zip(*rows))
    r = np.column_stack([(u - 480) / 275, -(v - 480) / 275, np.ones(len(u))])
    r /= np.linalg.norm(r, axis=1, keepdims=True)
    return pd.DataFrame({
        "site": "A", "video": "seg-0001.mp4", "frame_index": f.astype(int),
        "t_unix_s": 1.7e9 + f / 10, "det_id": np.arange(len(u)), "u_px": u, "v_px": v,
        "bbox_x_px": np.round(u - w / 2).astype(int), "bbox_y_px": np.round(v - h / 2).astype(int),
        "bbox_w_px": w.astype(int), "bbox_h_px": h.astype(int), "area_px": a,
        "contrast": 40.0, "occluded_frac": 0.0, "ray_e": r[:, 0], "ray_n": r[:, 1],
        "ray_u": r[:, 2]})


def test_inside_larger_blob():
    df = _pixel_table([(0, 300, 300, 60, 20, 500), (0, 320, 305, 3, 2, 6),   # inside
                       (0, 340, 300, 3, 2, 6),                                 # beyond its box
                       (1, 320, 305, 3, 2, 6)])                                # another frame
    from skyfix.identify.run import inside_larger_blob

    assert inside_larger_blob(df).tolist() == [False, True, False, False]
    assert inside_larger_blob(df, np.array([0, 2, 3])).tolist() == [False] * 4
    assert inside_larger_blob(df, np.array([1])).tolist() == [False, True, False, False]


def test_a_bird_inside_a_close_aircrafts_box_is_not_its_part():
    """A close aircraft (60 x 20 px box, 500 px) crossing at 3 px a frame, and a bird (6 px)
    inside its box 25 px from its centroid for ten frames: the detector measured the bird on
    its own (clear of the aircraft's pixels, skyfix.detect.core._covers), so it is no part of
    the aircraft's image (atsugi seed 0, site A frames 373 and 437-438)."""
    from unittest import mock

    from skyfix.identify import run
    from skyfix.identify.config import IdentifyConfig

    rows = [(i, 200 + 3 * i, 300, 60, 20, 500) for i in range(40)]
    rows += [(i, 225 + 3 * i + 0.2 * (i - 15), 306, 3, 2, 6) for i in range(15, 25)]
    df = _pixel_table(rows)
    cfg = IdentifyConfig()
    off = run.identify_site(df, cfg, site="A", force_aircraft={0: 0.9})[0]
    bird = df["area_px"].to_numpy() < 10
    with mock.patch.object(run, "inside_larger_blob", lambda d, rows=None: np.zeros(len(d), bool)):
        old = run.identify_site(df, cfg, site="A", force_aircraft={0: 0.9})[0]
    air = off["class"].to_numpy() == "aircraft"
    assert air[~bird].mean() > 0.9
    assert (old["class"].to_numpy()[bird] == "aircraft").any()   # the old rule took it
    assert not air[bird].any()
