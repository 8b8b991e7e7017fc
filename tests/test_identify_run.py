"""The identify stage end to end on synthetic detection tables: API, files, CLI, config."""

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest

from skyfix.cli import main
from skyfix.errors import ConfigError
from skyfix.identify import IdentifyConfig, identify_run, identify_site
from skyfix.identify.config import load_identify_config
from skyfix.identify.synthetic import make_crop_set, synthetic_detections


CROPS = Path(__file__).parent / "data" / "identify_crops"


def held_out_crop_scene() -> pd.DataFrame:
    """A synthetic scene whose crops are held-out simulator crops of the true class (with
    its truth columns ``object_id``, ``truth_class``)."""
    df = synthetic_detections(11, duration_s=20, fps=5, n_aircraft=2, n_birds=3, n_insects=1,
                              clutter_per_frame=0.2)
    rng = np.random.default_rng(2)
    pool = {c: [p.read_bytes() for p in sorted((CROPS / c).glob("*.png"))]
            for c in ("aircraft", "other")}
    df["crop_png"] = [pool[c][rng.integers(len(pool[c]))] for c in
                      np.where(df.truth_class == "aircraft", "aircraft", "other")]
    return df


@pytest.fixture(scope="module")
def scene():
    return held_out_crop_scene()


def _check_contract(dets, df):
    expected = [c for c in df.columns if c != "crop_png"] + ["track_id", "part_of_track",
                                                             "class", "confidence"]
    assert list(dets.columns) == expected
    # at most one detection per track and frame (fuse takes one direction per frame)
    tracked = dets[dets.track_id >= 0]
    assert not tracked.duplicated(["track_id", "t_unix_s"]).any()
    assert len(dets) == len(df)
    assert dets["track_id"].dtype == np.int64
    assert set(dets["class"].unique()) <= {"aircraft", "other"}
    assert dets["confidence"].between(0, 1).all()


def test_identify_site_labels_whole_tracks_and_finds_the_aircraft(scene):
    dets, tracks = identify_site(scene)
    _check_contract(dets, scene)
    # every detection of a track carries the track's class
    per_track = dets[dets.track_id >= 0].groupby("track_id")["class"].nunique()
    assert (per_track == 1).all()
    truth = scene.truth_class.to_numpy() == "aircraft"
    pred = dets["class"].to_numpy() == "aircraft"
    recall = (truth & pred).sum() / truth.sum()
    precision = (truth & pred).sum() / max(pred.sum(), 1)
    assert recall >= 0.9
    assert precision >= 0.95
    assert {"duration_s", "rate_median_deg_s", "gc_residual_deg", "n_votes", "class",
            "confidence", "crosses_band"} <= set(tracks.columns)


def test_paper_method_runs_band_and_hue_screening(scene):
    cfg = IdentifyConfig.from_dict({"method": "paper", "band": {"elevation_deg": 30.0}})
    dets, tracks = identify_site(scene, cfg)
    _check_contract(dets, scene)
    assert "aircraft_fraction" in tracks


def _write_out(tmp_path, df, site="A"):
    d = tmp_path / "OUT" / "detect" / site
    d.mkdir(parents=True)
    import pyarrow as pa

    t = pa.Table.from_pandas(df.drop(columns=["object_id", "truth_class"]), preserve_index=False)
    pq.write_table(t.replace_schema_metadata({"skyfix:complete": "true"}),
                   d / "seg-0001.parquet")
    return tmp_path / "OUT"


def test_identify_run_and_cli_write_the_contract_files(tmp_path, scene, capsys):
    out = _write_out(tmp_path, scene)
    paths = identify_run(out, None, progress=False)
    assert set(paths) == {"A"}
    t = pq.read_table(paths["A"])
    assert t.schema.metadata[b"skyfix:complete"] == b"true"
    dets = t.to_pandas()
    assert "crop_png" not in dets and {"track_id", "class", "confidence"} <= set(dets)
    tracks = pd.read_csv(out / "identify" / "A_tracks.csv")
    assert set(tracks.track_id) == set(dets.track_id[dets.track_id >= 0])
    # CLI, with a config file selecting the paper's method
    cfg = tmp_path / "identify.toml"
    cfg.write_text('method = "paper"\n[band]\nelevation_deg = 25.0\n')
    assert main(["identify", str(out), "--config", str(cfg), "-q"]) == 0
    assert "A:" in capsys.readouterr().out
    # user mistakes: exit 2 with a message, no traceback
    assert main(["identify", str(tmp_path / "missing")]) == 2
    cfg.write_text('methd = "paper"\n')
    assert main(["identify", str(out), "--config", str(cfg)]) == 2
    assert "methd" in capsys.readouterr().err


def test_config_validation_names_file_and_key(tmp_path):
    p = tmp_path / "identify.toml"
    p.write_text('[tracker]\nmax_gap_s = "long"\n')
    with pytest.raises(ConfigError, match=r"identify.toml: key 'tracker.max_gap_s'"):
        load_identify_config(p)
    p.write_text('cnn_scope = "band"\n')
    with pytest.raises(ConfigError, match="band"):
        load_identify_config(p)
    p.write_text('[sites.A.band]\nline = [[80.0, 10.0], [100.0, 10.0]]\n')
    cfg = load_identify_config(p)
    assert cfg.band_for("A") is not None and cfg.band_for("B") is None


def test_evaluate_classify_cli_prints_table_3_and_json(tmp_path, capsys):
    make_crop_set(tmp_path / "crops", 30, seed=77)
    js = tmp_path / "cm.json"
    assert main(["evaluate", "classify", str(tmp_path / "crops"), "--json", str(js)]) == 0
    text = capsys.readouterr().out
    assert "Precision [%]" in text and "Recall [%]" in text
    d = json.loads(js.read_text())
    assert d["tp"] + d["fn"] == 30 and d["fp"] + d["tn"] == 30
    assert main(["evaluate", "classify", str(tmp_path / "nothing")]) == 2


def test_train_cli_rejects_bad_arguments(tmp_path):
    assert main(["train", "-o", str(tmp_path / "m.onnx")]) == 2
    assert main(["train", str(tmp_path), "--synthetic", "-o", str(tmp_path / "m.onnx")]) == 2
    assert main(["train", str(tmp_path / "none"), "-o", str(tmp_path / "m.onnx")]) == 2


@pytest.mark.parametrize("opt, value", [("--epochs", "-1"), ("--epochs", "0"),
                                        ("--epochs", "2.5"), ("--threads", "0"),
                                        ("--n-per-class", "-5"), ("--n-val-per-class", "0"),
                                        ("--workers", "0"), ("--seed", "-3")])
def test_train_cli_rejects_nonsense_numbers_naming_the_option(tmp_path, capsys, opt, value):
    # `--epochs -1` used to train 0 steps and report an untrained model as written
    make_crop_set(tmp_path / "cr", 6, seed=3)
    out = tmp_path / "m.onnx"
    with pytest.raises(SystemExit) as exc:
        main(["train", str(tmp_path / "cr"), "-o", str(out), f"{opt}={value}"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert opt in err and value in err
    assert not out.exists()


def test_train_function_rejects_nonsense_options(tmp_path):
    pytest.importorskip("torch")
    from skyfix.identify.train import train

    make_crop_set(tmp_path / "cr", 6, seed=3)
    for kw, key in (({"epochs": 0}, "epochs"), ({"epochs": -1}, "epochs"),
                    ({"batch_size": 0}, "batch_size"), ({"lr": -1.0}, "lr"),
                    ({"lr": float("nan")}, "lr"), ({"val_fraction": 1.0}, "val_fraction"),
                    ({"max_steps": 0}, "max_steps"), ({"threads": 0}, "threads")):
        with pytest.raises(ConfigError, match=key):
            train(tmp_path / "cr", tmp_path / "m.onnx", progress=False, **kw)
    assert not (tmp_path / "m.onnx").exists()


def test_track_decision_combines_votes_and_features():
    from skyfix.identify.run import decide_tracks

    feats = pd.DataFrame({
        "track_id": [0, 1, 2, 3, 4],
        "n_detections": [100, 100, 3, 100, 100],
        "duration_s": [10.0, 10.0, 0.2, 10.0, 10.0],
        "gc_residual_deg": [0.3, 0.3, 0.1, 12.0, 0.3],
        "lengths_per_s": [2.0, 2.0, 2.0, 2.0, 20.0],
    })
    votes = {0: np.full(20, 0.97), 1: np.full(20, 0.1), 2: np.full(3, 0.97),
             3: np.full(20, 0.97), 4: np.full(20, 0.97)}
    out = decide_tracks(feats, votes, 0.5, IdentifyConfig())
    # aircraft-like votes and motion; other votes; too short; wandering; too many lengths/s
    assert out["class"].tolist() == ["aircraft", "other", "other", "other", "other"]
    assert out["confidence"].between(0.5, 1).all()
    assert out["n_votes"].tolist() == [20, 20, 3, 20, 20]


def test_train_cli_with_a_separate_validation_set(tmp_path, capsys):
    pytest.importorskip("torch")
    import json as _json

    from skyfix.identify.classify import Classifier

    make_crop_set(tmp_path / "cr", 16, seed=3)
    make_crop_set(tmp_path / "val", 12, seed=4)
    out = tmp_path / "m.onnx"
    assert main(["train", str(tmp_path / "cr"), "-o", str(out), "--epochs", "1",
                 "--threads", "1", "--val-dir", str(tmp_path / "val")]) == 0
    assert "32 training and 24 validation crops" in capsys.readouterr().out
    rep = _json.loads(Classifier(out).metadata["skyfix:train_report"])
    assert rep["n_train"] == 32 and rep["n_val"] == 24 and rep["val_source"] == "val"
    assert main(["train", str(tmp_path / "cr"), "-o", str(tmp_path / "x.onnx"), "--epochs", "1",
                 "--val-dir", str(tmp_path / "nope")]) == 2
    assert main(["train", "--synthetic", "-o", str(tmp_path / "y.onnx"),
                 "--val-dir", str(tmp_path / "val")]) == 2


def test_identify_run_in_two_processes_gives_the_same_tables(tmp_path, scene):
    out = _write_out(tmp_path, scene, "A")
    b = out / "detect" / "B"
    b.mkdir()
    (b / "seg-0001.parquet").write_bytes((out / "detect" / "A" / "seg-0001.parquet").read_bytes())
    one = {s: pq.read_table(p).to_pandas() for s, p in identify_run(out, None, progress=False,
                                                                     workers=1).items()}
    two = {s: pq.read_table(p).to_pandas() for s, p in identify_run(out, None, progress=False,
                                                                     workers=2).items()}
    assert set(one) == set(two) == {"A", "B"}
    for s in one:
        pd.testing.assert_frame_equal(one[s], two[s])
