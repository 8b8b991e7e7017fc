"""The re-decision of a confirmed site (skyfix.identify.run): decided again from the first
pass's state (tracks, features, CNN votes), it gives what a fresh identify_site with
force_aircraft gives, and the state stays as it was."""

import copy
import math
from types import SimpleNamespace

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

import skyfix.identify.run as run
from skyfix.identify import IdentifyConfig, identify_run, identify_site
from skyfix.identify.classify import Classifier

from test_identify_run import CROPS, held_out_crop_scene


@pytest.fixture(scope="module")
def scene():
    """Synthetic detections with held-out simulator crops of the true class."""
    return held_out_crop_scene().drop(columns=["object_id", "truth_class"])


@pytest.fixture(scope="module")
def clf():
    return Classifier()


def _forced(tracks):
    """Two of the longest 'other' tracks, as a cross-site confirmation would force them."""
    other = tracks[tracks["class"] == "other"].sort_values("n_detections", ascending=False)
    assert len(other) >= 2
    return {int(k): c for k, c in zip(other["track_id"].iloc[:2], (0.93, 0.71))}


def _assert_same(a, b):
    pd.testing.assert_frame_equal(a[0], b[0])
    pd.testing.assert_frame_equal(a[1], b[1])


def _assert_state_equal(s, ref):
    for name in ref.__dataclass_fields__:
        x, y = getattr(s, name), getattr(ref, name)
        if isinstance(y, pd.DataFrame):
            pd.testing.assert_frame_equal(x, y)
        elif isinstance(y, np.ndarray):
            np.testing.assert_array_equal(x, y)
        elif isinstance(y, dict):
            assert x.keys() == y.keys()
            for k in y:
                np.testing.assert_array_equal(x[k], y[k])
        else:
            assert x == y, name


def dot_and_post():
    """A dot (crops of other things) 40 px/s for 8 s at 30 fps, merged for 1 s with a tree
    into a blob 40 times its area, passing at 6 s over a post seen in every frame: the
    tracker cuts the dot at the merge; forced aircraft, the post's gated path takes the dot's
    blobs that pass it, and the dot's merged blobs leave its track."""
    img = [p.read_bytes() for p in sorted((CROPS / "other").glob("*.png"))]
    fps, rad_px, n = 30.0, 1 / 275.0, 240
    tm = np.arange(n) / fps
    rng = np.random.default_rng(4)
    px = np.stack([40.0 * tm, 16.0 * tm], -1) + rng.normal(0, 0.3, (n, 2))
    merged = (tm >= 3.0) & (tm < 4.0)
    px[merged] += [4.0, 3.0]  # the merged blob's centroid is pulled towards the tree
    px = np.concatenate([px, [240.0, 96.0] + rng.normal(0, 0.2, (n, 2))])
    az = math.radians(120) + px[:, 0] * rad_px / math.cos(math.radians(20))
    el = math.radians(20) + px[:, 1] * rad_px
    r = np.stack([np.cos(el) * np.sin(az), np.cos(el) * np.cos(az), np.sin(el)], -1)
    m2 = np.concatenate([merged, np.zeros(n, bool)])
    df = pd.DataFrame({"site": "A", "t_unix_s": 1.7e9 + np.concatenate([tm, tm]),
                       "ray_e": r[:, 0], "ray_n": r[:, 1], "ray_u": r[:, 2],
                       "bbox_w_px": np.where(m2, 120.0, np.repeat([20.0, 22.0], n)),
                       "bbox_h_px": np.where(m2, 80.0, np.repeat([10.0, 11.0], n)),
                       "area_px": np.where(m2, 6000.0, np.repeat([150.0, 160.0], n)),
                       "crop_png": [img[i] for i in rng.integers(len(img), size=2 * n)]})
    return df.sort_values("t_unix_s", kind="stable").reset_index(drop=True)


@pytest.mark.parametrize("which", ["synthetic", "dot_and_post"])
def test_the_decision_from_the_state_equals_a_fresh_identify_site(scene, clf, which):
    df = scene if which == "synthetic" else dot_and_post()
    cfg = IdentifyConfig()
    state = run._site_state(df, cfg, clf, site="A")
    ref = copy.deepcopy(state)
    first = run._decide_site(state, cfg)
    _assert_same(first, identify_site(df, cfg, clf, site="A"))
    tracks = first[1]
    if which == "synthetic":
        tries = [_forced(tracks)]
    else:  # the longest track (the post), then all
        assert (tracks["class"] == "other").all()
        post = int(tracks.sort_values("n_detections")["track_id"].iloc[-1])
        tries = [{post: 0.9}, {int(k): 0.8 for k in tracks["track_id"]}]
    for forced in tries:
        again = run._decide_site(state, cfg, forced)
        fresh = identify_site(df, cfg, clf, site="A", force_aircraft=forced)
        _assert_same(again, fresh)
        # the forced tracks changed the result (else the comparison would prove little)
        t = again[1].set_index("track_id")
        for k, c in forced.items():
            assert t.loc[k, "class"] == "aircraft" and t.loc[k, "confidence"] == c
        assert (again[0]["class"] == "aircraft").sum() > (first[0]["class"] == "aircraft").sum()
        if which == "dot_and_post":  # the steps after the decision changed track ids
            assert (again[0]["track_id"] != first[0]["track_id"]).any()
        # nothing of the decision stayed in the state
        _assert_state_equal(state, ref)
        # the returned tables are the caller's: changing them changes no later decision
        again[0]["track_id"] = -5
        again[1]["class"] = "other"
        _assert_same(run._decide_site(state, cfg, forced), fresh)
    _assert_same(run._decide_site(state, cfg), first)
    _assert_state_equal(state, ref)


@pytest.mark.parametrize("workers", [1, 2])
def test_identify_run_writes_the_confirmed_site_as_a_fresh_forced_run(tmp_path, scene, clf,
                                                                     monkeypatch, workers):
    """Site A with two confirmed tracks, site B with an unsupported aircraft track."""
    out = tmp_path / "OUT"
    for site in ("A", "B"):
        d = out / "detect" / site
        d.mkdir(parents=True)
        t = pa.Table.from_pandas(scene.assign(site=site), preserve_index=False)
        pq.write_table(t.replace_schema_metadata({"skyfix:complete": "true"}),
                       d / "seg-0001.parquet")
    cfg = IdentifyConfig()
    _, tracks = identify_site(scene, cfg, clf, site="A")
    forced = _forced(tracks)
    by = {k: f"B:{i}" for i, k in enumerate(forced)}
    weak = [int(tracks.loc[tracks["class"] == "aircraft", "track_id"].iloc[0])]
    calls = []

    def confirm(idir, survey, sites, config):  # what the cross-site confirmation found
        calls.append(sorted(p.name for p in idir.iterdir()))
        return {"A": forced}, {"A": by}, {"B": weak}, []

    monkeypatch.setattr(run, "_confirm_run", confirm)
    survey = SimpleNamespace(sites=[SimpleNamespace(name="A"), SimpleNamespace(name="B")],
                             extra={})
    identify_run(out, survey, progress=False, workers=workers)
    assert calls == [["A.parquet", "A_tracks.csv", "B.parquet", "B_tracks.csv"]]
    # what the re-decision wrote before it reused the first pass: a fresh run, forced
    ref = tmp_path / "REF"
    (ref / "identify").mkdir(parents=True)
    for site, f, b, o in (("A", forced, by, ()), ("B", None, None, weak)):
        df = run._read_site(out, site)
        run._write_site(ref, site, *identify_site(df, cfg, clf, site=site, force_aircraft=f,
                                                  force_other=o), [], b, o)
        pd.testing.assert_frame_equal(pq.read_table(out / "identify" / f"{site}.parquet")
                                      .to_pandas(),
                                      pq.read_table(ref / "identify" / f"{site}.parquet")
                                      .to_pandas())
        assert ((out / "identify" / f"{site}_tracks.csv").read_bytes()
                == (ref / "identify" / f"{site}_tracks.csv").read_bytes())
    a = pd.read_csv(out / "identify" / "A_tracks.csv").set_index("track_id")
    for k in forced:
        assert a.loc[k, "class"] == "aircraft" and a.loc[k, "confirmed_by"] == by[k]
    b = pd.read_csv(out / "identify" / "B_tracks.csv").set_index("track_id")
    assert b.loc[weak[0], "class"] == "other" and b.loc[weak[0], "confidence"] == 0.5
    assert b["unsupported"].sum() == 1 and b.loc[weak[0], "unsupported"]
    assert not a["unsupported"].any()
    dets_b = pq.read_table(out / "identify" / "B.parquet").to_pandas()
    assert (dets_b.loc[dets_b["track_id"] == weak[0], "class"] == "other").all()
