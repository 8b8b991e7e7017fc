"""Recall in the hard regimes: exposure steps, a head-on approach that barely moves, and the
evaluation's split into all visible aircraft vs the issue's condition (clear sky)."""

import dataclasses
import json
import math

import cv2
import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from skyfix.detect.config import DetectConfig
from skyfix.detect.core import FrameDetector
from skyfix.detect.evaluate import (_bin_table, evaluate_detections, label_conditions,
                                    match_detections)
from skyfix.detect.synthetic import SynthObject, render_frames, sky_image
from skyfix.detect.video_detect import DETECTION_SCHEMA

W = H = 320


def _cloudy_sky(seed=3):
    sky = sky_image(W, H, 159.5, 159.5, 150.4)
    rng = np.random.default_rng(seed)
    for _ in range(40):
        u, v = rng.uniform(40, 280, 2)
        cv2.circle(sky, (int(u), int(v)), int(rng.uniform(4, 12)),
                   float(sky[int(v), int(u)] + rng.uniform(15, 30)), -1)
    return cv2.GaussianBlur(sky, (0, 0), 2)


def test_exposure_step_is_compensated_in_lag_mode():
    # auto-exposure steps the gain by 7 % at frame 15: against the frame 10 back, every cloud
    # "changes"; scaled by the measured exposure ratio, only the aircraft does
    mask = np.zeros((H, W), np.uint8)
    cv2.circle(mask, (W // 2, H // 2), 140, 255, -1)
    sky = _cloudy_sky()
    obj = SynthObject(100, 150, 0.6, 0.2, 3.0, 3.0, -50.0)
    res = {}
    for tol in (0.0, 0.015):
        det = FrameDetector(mask, DetectConfig(mode="lag", lag_frames=10,
                                               exposure_tolerance=tol))
        hits = false = 0
        for i, img, truth in render_frames(40, [obj], width_px=W, height_px=H, sky=sky, seed=1):
            if i >= 15:
                img = cv2.convertScaleAbs(img, alpha=1.07)
            blobs = det.process(img)
            if i < 15:
                continue
            t = truth[0]
            ok = [b for b in blobs if math.hypot(b.u_px - t["u_px"], b.v_px - t["v_px"]) < 1.0]
            hits += bool(ok)
            false += len(blobs) - len(ok)
        res[tol] = (hits, false, det.exposure_frames)
    assert res[0.0][1] >= 5                      # uncompensated: clouds detected
    assert res[0.015] == (25, 0, 10)             # every frame found, nothing false; the 10
    assert abs(det.gain - 1.0) < 1e-6            # frames whose reference predates the step


def _write_run(root, dets, labels, mask=None, complete=True, done=True):
    out = root / "out"
    site = out / "detect" / "A"
    site.mkdir(parents=True)
    n = len(dets)
    cols = {f.name: [None] * n for f in DETECTION_SCHEMA}
    cols.update({"site": ["A"] * n, "video": ["seg-0001.mp4"] * n,
                 "frame_index": [d[0] for d in dets], "det_id": list(range(n)),
                 "u_px": [float(d[1]) for d in dets], "v_px": [float(d[2]) for d in dets],
                 "contrast": [20.0] * n})
    pq.write_table(pa.Table.from_pydict(cols, schema=DETECTION_SCHEMA), site / "seg-0001.parquet")
    if done:
        (site / "seg-0001.done.json").write_text(json.dumps({"complete": complete,
                                                             "error": None if complete
                                                             else "cut at frame 3"}))
    if mask is not None:
        cv2.imwrite(str(site / "mask.png"), mask)
    truth = root / "truth" / "A"
    truth.mkdir(parents=True)
    pd.DataFrame(labels).to_parquet(truth / "labels.parquet")
    return out, root / "truth"


def _label(f, cls, u, v, size=10.0, vf=1.0, box=None, range_m=600.0):
    x, y, w, h = box if box is not None else (u - size / 2, v - 2, size, 4)
    return {"frame_index": f, "video": "seg-0001.mp4", "class": cls, "u_px": u, "v_px": v,
            "centroid_u_px": u, "centroid_v_px": v, "size_px": size, "visible": True,
            "range_m": range_m, "contrast": 30.0, "visible_fraction": vf,
            "bbox_x_px": x, "bbox_y_px": y, "bbox_w_px": w, "bbox_h_px": h}


def test_evaluation_splits_raw_and_clear_recall_and_names_the_reasons(tmp_path):
    mask = np.full((100, 200), 255, np.uint8)
    mask[:, 150:] = 0  # the right of the image is masked
    labels = [
        _label(0, "aircraft", 20, 20),                      # clear, detected
        _label(1, "aircraft", 20, 20),                      # clear, missed
        _label(2, "aircraft", 20, 20, vf=0.4),              # occluded, missed
        _label(3, "aircraft", 60, 50),                      # against a tree, missed
        _label(3, "tree", 70, 60, box=(55, 45, 30, 30)),
        _label(4, "aircraft", 170, 50),                     # outside the mask, missed
    ]
    out, truth = _write_run(tmp_path, [(0, 20.2, 20.1), (4, 120.0, 20.0)], labels, mask)
    ev = evaluate_detections(out, truth)
    o = ev.overall
    assert (o["n_truth"], o["n_matched"]) == (5, 1) and o["recall"] == pytest.approx(0.2)
    assert (o["clear"]["n_truth"], o["clear"]["n_matched"]) == (2, 1)
    assert o["clear"]["recall"] == pytest.approx(0.5)
    cond = dict(zip(ev.matches.frame_index, ev.matches.condition))
    assert cond == {0: "clear", 1: "clear", 2: "occluded", 3: "against-trees",
                    4: "outside-mask"}
    text = ev.format()
    assert "clear aircraft" in text and "recall 50.0%" in text and "recall 20.0%" in text
    assert "WARNING" not in text and o["incomplete"] == []


def test_evaluation_warns_about_unfinished_videos(tmp_path):
    labels = [_label(0, "aircraft", 20, 20)]
    out, truth = _write_run(tmp_path / "a", [(0, 20.0, 20.0)], labels, done=False)
    ev = evaluate_detections(out, truth)
    assert ev.incomplete and "no .done.json" in ev.incomplete[0]
    assert ev.format().startswith("WARNING: incomplete")
    out, truth = _write_run(tmp_path / "b", [(0, 20.0, 20.0)], labels, complete=False)
    assert "cut at frame 3" in evaluate_detections(out, truth).incomplete[0]


def _dets(rows):
    return pd.DataFrame([{"video": "seg-0001.mp4", "frame_index": f, "det_id": i, "u_px": u,
                          "v_px": v, "area_px": a} for i, (f, u, v, a) in enumerate(rows)])


def test_match_rule_needs_radius_from_extent_and_a_compatible_area():
    # a 40 x 12 px aircraft (visible bbox area 480 px^2) passing in front of a swaying tree
    tree = _label(1, "tree", 135, 65, size=90.0, box=(85, 15, 90, 90))
    labels = [_label(f, "aircraft", 120, 50, size=40.0, box=(100, 44, 40, 12)) for f in range(4)]
    labels.insert(1, tree)
    dets = _dets([
        (0, 121.0, 51.0, 300.0),    # the aircraft's own blob: matches
        (1, 125.0, 55.0, 3850.0),   # the tree's 3850 px blob, 7 px away: not the aircraft
        (2, 142.0, 50.0, 300.0),    # 22 px away: inside 0.5 x 40 + 3 = 23 px
        (3, 144.5, 50.0, 300.0),    # 24.5 px away: beyond half the extent + blur
    ])
    lab, d = match_detections(dets, pd.DataFrame(labels))
    air = lab[lab["class"] == "aircraft"].set_index("frame_index")
    assert list(air["det_id"]) == [0, -1, 2, -1]
    assert air.loc[0, "err_px"] == pytest.approx(math.hypot(1, 1))
    # the huge blob is the tree's (inside its box), not a second part of the aircraft
    assert list(d["truth_class"]) == ["aircraft", "tree", "aircraft", ""]
    # the old loose rule (0.75 x size, no area test) would have credited both
    lab_old, _ = match_detections(dets, pd.DataFrame(labels), match_size_factor=0.75,
                                  match_blur_px=0.0, match_area_factor=math.inf)
    assert list(lab_old[lab_old["class"] == "aircraft"]["det_id"]) == [0, 1, 2, 3]


def test_match_rule_tiny_dot_gets_the_absolute_area_allowance():
    # a 2 px aircraft (visible bbox 2 x 1): its blurred 20 px blob matches, a 60 px one not
    labels = [_label(f, "aircraft", 50, 50, size=2.0, box=(49, 50, 2, 1)) for f in range(2)]
    lab, _ = match_detections(_dets([(0, 51.0, 50.0, 20.0), (1, 51.0, 50.0, 60.0)]),
                              pd.DataFrame(labels))
    assert list(lab["det_id"]) == [0, -1]
    # without area_px (older detection tables) only the radius applies
    lab, _ = match_detections(_dets([(1, 51.0, 50.0, 60.0)]).drop(columns="area_px"),
                              pd.DataFrame(labels))
    assert list(lab["det_id"]) == [-1, 0]


def test_contrast_bins_take_the_magnitude_of_a_sky_brighter_aircraft():
    # truth contrast is signed: a sunlit aircraft brighter than the sky is negative
    m = pd.DataFrame({"contrast": [-12.0, 12.0, -3.0, 50.0], "det_id": [1, -1, 2, 3],
                      "err_px": [1.0, np.nan, 2.0, 0.5], "size_px": [9.0] * 4})
    t = _bin_table(m, "contrast", (0.0, 5.0, 20.0, math.inf), 5.0, magnitude=True)
    assert list(t["n_truth"]) == [1, 2, 1]
    assert list(t["recall"]) == [1.0, 0.5, 1.0]
    # signed, as the range bins are: the negative contrasts fall in no bin
    assert list(_bin_table(m, "contrast", (0.0, 5.0, 20.0, math.inf), 5.0)["n_truth"]) == [0, 1, 1]


def test_label_conditions_without_mask_or_visible_fraction():
    air = pd.DataFrame([_label(0, "aircraft", 20, 20)]).drop(columns="visible_fraction")
    assert list(label_conditions(air, air, None)) == ["clear"]


simulate = pytest.importorskip("skyfix.simulate")


@pytest.mark.slow
def test_far_head_on_approach_recall_with_hold(tmp_path):
    # the atsugi approach from 960 m to 650 m, seen from site B: the jet flies toward the
    # camera at ~0.03 px/frame, so the difference image finds it only now and then; held
    # between those frames (the default) it is found in most frames, the first second too
    from skyfix.detect import detect_survey
    from skyfix.simulate.scenario import load_scenario

    sc = load_scenario("atsugi")
    sc = dataclasses.replace(sc, duration_s=5.0, sites=sc.sites[1:])
    res = simulate.simulate(sc, tmp_path / "sim", seed=0, workers=1)
    rec = {}
    for name, cfg in (("default", DetectConfig()), ("no hold", DetectConfig(hold_frames=0)),
                      ("no backfill", DetectConfig(warmup_backfill=False))):
        out = tmp_path / name.replace(" ", "_")
        detect_survey(res.survey_path, out, workers=1, progress=False, config=cfg)
        assert (out / "detect" / "B" / "mask.png").is_file()
        ev = evaluate_detections(out, res.truth_dir)
        far = ev.clear_by_range.set_index("bin").loc["500-1000"]
        assert far["n_truth"] == 150
        rec[name] = far["recall"]
    # misses left: the first frames beyond ~930 m, where the jet moves < 1 px in 30 frames
    assert rec["default"] >= 0.85, rec
    assert rec["no hold"] <= rec["default"] - 0.2, rec
    # without the backfill the first 30 frames (no reference 30 frames back) are lost
    assert rec["no backfill"] <= rec["default"] - 0.1, rec


def _circle(r=140):
    m = np.zeros((H, W), np.uint8)
    cv2.circle(m, (W // 2, H // 2), r, 255, -1)
    return m


def test_warmup_frames_are_differenced_against_the_frame_lag_ahead():
    # 0.12 px/frame: against the oldest frame (process) the first frames have moved < 1 px;
    # kept and differenced against the frame 20 ahead (process_delayed) they are found
    obj = SynthObject(100.3, 150.6, 0.12, 0.05, 2.5, 2.0, -40.0)
    cfg = DetectConfig(mode="lag", lag_frames=20, hold_frames=0, long_lag_frames=0)
    plain, delayed = FrameDetector(_circle(), cfg), FrameDetector(_circle(), cfg)
    found_plain, found_delayed, order = set(), set(), []
    for i, img, truth in render_frames(45, [obj], width_px=W, height_px=H, seed=2):
        t = truth[0]
        if any(math.hypot(b.u_px - t["u_px"], b.v_px - t["v_px"]) < 0.5
               for b in plain.process(img)):
            found_plain.add(i)
        for (k, tk), blobs in delayed.process_delayed(img, (i, t)):
            order.append(k)
            if any(math.hypot(b.u_px - tk["u_px"], b.v_px - tk["v_px"]) < 0.5 for b in blobs):
                found_delayed.add(k)
    # frames 0-19 wait; frame 20 finishes frame 0, then itself; ...
    assert order[:4] == [0, 20, 1, 21] and sorted(order) == list(range(45))
    assert not delayed.backfill_pending
    early = set(range(20))
    assert early <= found_delayed                          # every warm-up frame found
    assert not found_plain & {0, 1, 2, 3} and len(found_plain & early) <= 16
    assert set(range(20, 45)) <= found_delayed


def test_video_rows_in_frame_order_with_crops_of_their_own_frame(tmp_path):
    from skyfix.camera import load_camera_toml
    from skyfix.detect.synthetic import make_synthetic_video, write_camera_toml
    from skyfix.detect.video_detect import _crop_png, detect_video
    from skyfix.survey import VideoSegment, frames_csv_for
    from skyfix.video import VideoReader

    obj = SynthObject(90.0, 160.0, 1.5, 0.4, 3.0, 3.0, -60.0)
    p = tmp_path / "seg.mp4"
    make_synthetic_video(p, 40, [obj])
    cam = load_camera_toml(write_camera_toml(tmp_path / "camera.toml", center_px=(159.5, 159.5)))
    for short in (False, True):  # a video shorter than lag_frames: all frames flushed at the end
        cfg = DetectConfig(lag_frames=60 if short else 30, chunk_frames=7)
        df = detect_video(VideoSegment(p, frames_csv_for(p)), cam, "A", cfg)
        assert df["frame_index"].is_monotonic_increasing and df["det_id"].is_unique
        assert set(df["frame_index"]) == set(range(40))  # frame 0 included
    frames = {f.index: f for f in VideoReader(p) if f.index in (0, 5)}
    for k in (0, 5):
        r = df[df.frame_index == k].iloc[0]
        png = cv2.imdecode(np.frombuffer(r.crop_png, np.uint8), cv2.IMREAD_COLOR)
        ref = _crop_png(frames[k], int(r.bbox_x_px), int(r.bbox_y_px), int(r.bbox_w_px),
                        int(r.bbox_h_px), cfg)
        assert r.crop_png == ref and png.shape[0] >= 16


def test_blob_of_a_mostly_hidden_aircraft_counts_neither_way():
    # an aircraft sinking behind the treeline: 15 % of it unhidden (the truth's "not visible",
    # not required for recall); its visible part's blob is that aircraft, not a false one
    hidden = dict(_label(0, "aircraft", 60, 50, size=12.0, vf=0.15, box=(55, 48, 12, 4)),
                  visible=False)
    gone = dict(_label(1, "aircraft", 60, 50, vf=0.0, box=(0, 0, 0, 0)), visible=False)
    dets = _dets([(0, 61.0, 50.0, 30.0),    # the visible part's blob: hidden, neither way
                  (0, 90.0, 50.0, 30.0),    # far from it: false
                  (0, 58.0, 49.0, 4000.0),  # far larger than the part (a tree): false
                  (1, 61.0, 50.0, 30.0)])   # nothing of the aircraft unhidden: false
    _, d = match_detections(dets, pd.DataFrame([hidden, gone]))
    assert list(d["truth_class"]) == ["aircraft-hidden", "", "", ""]
    # older labels without visible_fraction: as before, unmatched
    _, d = match_detections(dets, pd.DataFrame([hidden, gone]).drop(columns="visible_fraction"))
    assert list(d["truth_class"]) == ["", "", "", ""]


def test_identify_evaluation_skips_hidden_aircraft_blobs(tmp_path):
    from skyfix.identify.evaluate import evaluate_identify

    hidden = dict(_label(1, "aircraft", 60, 50, size=12.0, vf=0.15, box=(55, 48, 12, 4)),
                  visible=False)
    labels = pd.DataFrame([_label(0, "aircraft", 40, 50, size=12.0, box=(35, 48, 12, 4)),
                           hidden])
    labels["object_id"] = 1
    (tmp_path / "truth" / "A").mkdir(parents=True)
    labels.to_parquet(tmp_path / "truth" / "A" / "labels.parquet")
    dets = _dets([(0, 40.0, 50.0, 30.0), (1, 61.0, 50.0, 30.0), (1, 150.0, 20.0, 30.0)])
    dets["track_id"] = [0, 0, 1]
    dets["class"] = ["aircraft", "aircraft", "aircraft"]
    (tmp_path / "run" / "identify").mkdir(parents=True)
    dets.to_parquet(tmp_path / "run" / "identify" / "A.parquet")
    res = evaluate_identify(tmp_path / "run", tmp_path)
    c = res["detections"]
    # the hidden part's blob is neither a true nor a false positive; the far blob is false
    assert (c["tp"], c["fp"], c["n_aircraft"] + c["n_other"]) == (1, 1, 2)
    assert res["per_site"]["A"]["n_hidden"] == 1
    assert res["per_site"]["A"]["hidden_labelled_aircraft"] == 1
