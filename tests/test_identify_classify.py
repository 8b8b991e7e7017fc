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
    # 150 + 150 simulator crops (skyfix.simulate.export_crops, seed 4242, never used in
    # training); measured 93.0 % accuracy, 88.7 % recall, 97.1 % precision (BENCHMARKS.md)
    from skyfix.identify.evaluate import evaluate_crops

    c = evaluate_crops(DATA / "identify_crops")
    assert c["n_aircraft"] == 150 and c["n_other"] == 150
    assert c["accuracy"] >= 0.88
    assert c["recall_aircraft"] >= 0.83
    assert c["precision_aircraft"] >= 0.93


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
