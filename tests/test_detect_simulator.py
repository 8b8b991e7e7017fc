"""Detection on the simulator's "tiny" scenario, against its truth labels."""

import json

import numpy as np
import pytest

from skyfix.cli import main
from skyfix.detect import detect_survey, read_detections
from skyfix.detect.evaluate import evaluate_detections

simulate = pytest.importorskip("skyfix.simulate")


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    root = tmp_path_factory.mktemp("tiny")
    res = simulate.simulate("tiny", root / "sim", seed=0, progress=False, workers=1)
    out = root / "out"
    detect_survey(res.survey_path, out, workers=1, progress=False)
    return res, out


@pytest.mark.slow
def test_tiny_recall_precision_and_centroid_against_truth(tiny):
    res, out = tiny
    ev = evaluate_detections(out, res.truth_dir)
    o = ev.overall
    assert o["n_truth"] > 150
    # the simulator's DIR works as DIR/truth does (as evaluate identify / locate take it)
    assert evaluate_detections(out, res.truth_dir.parent).overall == o
    # every visible aircraft frame, the first ones too (differenced against the frame
    # lag_frames ahead: warmup_backfill)
    assert o["recall"] >= 0.99, ev.format()
    assert o["clear"]["recall"] >= 0.99, ev.format()
    assert o["precision"] >= 0.95, ev.format()
    assert o["n_centroid"] > 150 and o["centroid_rms_px"] <= 0.5, ev.format()
    # the angles of the matched detections agree with the truth camera to < 0.2 deg
    truth = simulate.read_truth(res.truth_dir)
    m = ev.matches[(ev.matches.det_id >= 0) & (ev.matches.site == "A")]
    det = read_detections(out, "A", columns=["det_id", "azimuth_deg", "elevation_deg"])
    det = det.set_index("det_id").loc[m.det_id]
    az, el = truth.cameras["A"].pixel_to_az_el_deg(m.centroid_u_px.to_numpy(),
                                                    m.centroid_v_px.to_numpy())
    assert np.max(np.abs(det.elevation_deg.to_numpy() - el)) < 0.2
    daz = (det.azimuth_deg.to_numpy() - az + 180) % 360 - 180
    assert np.max(np.abs(daz)) < 0.5


@pytest.mark.slow
def test_evaluate_cli_prints_binned_table(tiny, capsys, tmp_path):
    res, out = tiny
    j = tmp_path / "ev.json"
    assert main(["evaluate", "detect", str(out), str(res.truth_dir), "--json", str(j)]) == 0
    text = capsys.readouterr().out
    assert "recall" in text and "slant range (m)" in text and "contrast (grey)" in text
    doc = json.loads(j.read_text())
    by_range = {r["bin"]: r for r in doc["by_range"]}
    assert by_range["0-250"]["n_truth"] == doc["overall"]["n_truth"]  # tiny passes close
    assert main(["evaluate", "detect", str(out), str(tmp_path / "nope")]) == 2
