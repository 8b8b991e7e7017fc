"""Crop classifier: ONNX Runtime without torch, shapes, training and export."""

import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from skyfix.errors import DataError
from skyfix.identify.classify import Classifier, default_model_path, preprocess_crops
from skyfix.identify.evaluate import confusion_table, format_table3
from skyfix.identify.synthetic import make_crop_set

DATA = Path(__file__).parent / "data"


def test_default_model_is_one_small_self_contained_file():
    p = default_model_path()
    assert p.is_file()
    assert p.stat().st_size < 2_000_000
    assert [f.name for f in p.parent.iterdir() if f.name.startswith("default.onnx")] == \
        ["default.onnx"]  # no side file with weights
    import onnx

    m = onnx.load(str(p), load_external_data=False)
    assert not any(t.data_location == onnx.TensorProto.EXTERNAL for t in m.graph.initializer)


def test_inference_runs_without_torch_and_gives_probabilities():
    code = (
        "import sys, numpy as np\n"
        "from skyfix.identify import Classifier\n"
        "from skyfix.identify.synthetic import render_crop\n"
        "rng = np.random.default_rng(0)\n"
        "crops = [render_crop('aircraft', rng) for _ in range(5)] + [b'', None]\n"
        "p = Classifier().predict_proba(crops)\n"
        "assert p.shape == (7,), p.shape\n"
        "assert np.all((p[:5] >= 0) & (p[:5] <= 1)) and np.isnan(p[5:]).all(), p\n"
        "print('torch' in sys.modules)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "False"


def test_preprocess_pads_to_square_and_scales():
    img = np.zeros((10, 20, 3), np.uint8)
    img[:, :, 2] = 255
    x, valid = preprocess_crops([img, cv2.imencode(".png", img)[1].tobytes(), b""], 32)
    assert x.shape == (3, 3, 32, 32) and x.dtype == np.float32
    assert valid.tolist() == [True, True, False]
    assert np.allclose(x[0, 2], 1.0) and np.allclose(x[0, :2], 0.0)  # BGR order kept
    assert np.array_equal(x[0], x[1])


def test_default_model_on_held_out_simulator_crops():
    # 800 + 800 crops of today's simulator (skyfix.simulate.export_crops(n_per_class=800,
    # seed=2026): other scenes than the training seed 0 and validation seed 1), padded to a
    # square and resized to the model's 32 x 32 as the classifier does (same network input,
    # 1.8 MB). Measured with the shipped model (BENCHMARKS.md, 2026-12-12 "Retrained"):
    # recall 59.1 %, precision 99.8 % (1 false positive), accuracy 79.5 %; the model before
    # (trained on the older simulator) scores precision 82.2 % here and fails these floors.
    import pandas as pd

    from skyfix.identify.evaluate import evaluate_crops

    c = evaluate_crops(DATA / "identify_crops")
    assert c["n_aircraft"] == 800 and c["n_other"] == 800
    assert c["precision_aircraft"] >= 0.985
    assert c["recall_aircraft"] >= 0.53
    assert c["accuracy"] >= 0.75
    # by object size: from 12 px the silhouette shows (measured 68.4 % / 99.6 %); below 6 px
    # a bird and an aircraft are the same dot (measured 35.6 % recall, no false positive)
    lab = pd.read_csv(DATA / "identify_crops" / "labels.csv")
    clf = Classifier()
    x, _ = preprocess_crops([cv2.imread(str(DATA / "identify_crops" / f)) for f in lab.file])
    pred = clf.predict_proba_array(x) >= clf.threshold
    air = (lab["class"] == "aircraft").to_numpy()
    big, dot = (lab.size_px >= 12).to_numpy(), (lab.size_px < 6).to_numpy()
    assert np.mean(pred[air & big]) >= 0.62
    assert np.sum(pred[~air & big]) <= 4
    assert np.sum(pred[~air & dot]) <= 3          # dots: the model abstains, the track decides


def test_shipped_model_is_what_the_synthetic_recipe_writes():
    # `skyfix train --synthetic` must reproduce the shipped model: its metadata names the
    # recipe the CLI runs (crop counts, seeds, epochs, validation set)
    import json

    from skyfix.cli.train import (SYNTHETIC_EPOCHS, SYNTHETIC_N_PER_CLASS,
                                  SYNTHETIC_N_VAL_PER_CLASS)

    clf = Classifier()
    src = clf.metadata["skyfix:trained_on"]
    assert src == (f"skyfix.simulate.export_crops(n_per_class={SYNTHETIC_N_PER_CLASS}, seed=0); "
                   f"validation skyfix.simulate.export_crops("
                   f"n_per_class={SYNTHETIC_N_VAL_PER_CLASS}, seed=1)")
    rep = json.loads(clf.metadata["skyfix:train_report"])
    assert rep["epochs"] == SYNTHETIC_EPOCHS and rep["seed"] == 0
    assert rep["n_train"] == 2 * SYNTHETIC_N_PER_CLASS
    assert rep["n_val"] == 2 * SYNTHETIC_N_VAL_PER_CLASS   # thousands: a 99.5 % cut means
    assert rep["val_precision"] >= 0.995 and 0.5 <= clf.threshold < 1  # something


def test_confusion_table_reproduces_the_papers_table_3():
    # Table 3: 1176 / 424 aircraft, 1 / 1599 non-aircraft
    y = np.r_[np.ones(1600, bool), np.zeros(1600, bool)]
    pred = np.r_[np.ones(1176, bool), np.zeros(424, bool), np.ones(1, bool), np.zeros(1599, bool)]
    c = confusion_table(y, pred)
    assert (c["tp"], c["fn"], c["fp"], c["tn"]) == (1176, 424, 1, 1599)
    assert round(100 * c["recall_aircraft"], 1) == 73.5
    assert round(100 * c["recall_other"], 1) == 99.9
    assert round(100 * c["precision_aircraft"], 1) == 99.9
    assert round(100 * c["precision_other"], 1) == 79.0  # 1599 / 2023; the paper prints 79.9
    assert round(100 * c["accuracy"], 1) == 86.7
    text = format_table3(c)
    assert "1176" in text and "86.7" in text


def test_missing_model_is_a_clear_error(tmp_path):
    with pytest.raises(DataError, match="model file not found"):
        Classifier(tmp_path / "nope.onnx")
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"not onnx")
    with pytest.raises(DataError, match="not a loadable ONNX model"):
        Classifier(bad)


def test_tiny_training_run_exports_one_onnx_matching_torch(tmp_path):
    torch = pytest.importorskip("torch")
    import onnxruntime as ort

    from skyfix.identify.train import build_model, export_onnx, load_crop_dir, train

    make_crop_set(tmp_path / "crops", 24, seed=5)
    rep = train(tmp_path / "crops", tmp_path / "m" / "model.onnx", epochs=1, max_steps=3,
                seed=1, batch_size=16, threads=1, progress=False)
    assert rep["steps"] == 3
    assert sorted(f.name for f in (tmp_path / "m").iterdir()) == ["model.onnx"]
    clf = Classifier(tmp_path / "m" / "model.onnx")
    x, y, _ = load_crop_dir(tmp_path / "crops")
    p = clf.predict_proba_array(x)
    assert p.shape == (48,) and np.all((p >= 0) & (p <= 1))
    assert clf.classes == ["other", "aircraft"]
    # a model's ONNX export matches torch within 1e-4
    torch.manual_seed(0)
    model = build_model(8)
    model.train()
    with torch.no_grad():  # non-trivial BatchNorm statistics
        for _ in range(3):
            model(torch.from_numpy(x))
    model.eval()
    export_onnx(model, tmp_path / "e.onnx", 32, {"skyfix:classes": "other,aircraft"})
    with torch.no_grad():
        ref = model(torch.from_numpy(x)).numpy()
    sess = ort.InferenceSession(str(tmp_path / "e.onnx"), providers=["CPUExecutionProvider"])
    got = sess.run(None, {"crop": x})[0]
    assert np.max(np.abs(got - ref)) < 1e-4
