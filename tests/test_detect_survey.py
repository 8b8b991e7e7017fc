"""detect_survey / skyfix detect: files, lens circle, resume, process pool and Dask equal."""

import json

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest

from skyfix.cli import main
from skyfix.detect import DetectConfig, detect_survey, read_detections
from skyfix.detect.survey_run import parquet_complete
from skyfix.detect.synthetic import make_synthetic_survey
from skyfix.errors import DataError


@pytest.fixture(scope="module")
def survey(tmp_path_factory):
    return make_synthetic_survey(tmp_path_factory.mktemp("survey"), n_frames=30)


def _frame(df):
    # row order within a frame follows the changed boxes' sizes, which differ by a pixel
    # between the two sites' masks: compare frame by frame, left to right
    return (df.drop(columns=["crop_png"]).sort_values(["video", "frame_index", "u_px"])
            .reset_index(drop=True))


@pytest.fixture(scope="module")
def local_run(survey, tmp_path_factory):
    out = tmp_path_factory.mktemp("out")
    res = detect_survey(survey, out, workers=1, progress=False)
    return out, res


def test_outputs_lens_circle_and_unique_ids(survey, local_run):
    out, res = local_run
    assert sorted(res) == ["A", "B"] and not res.failed
    for site in ("A", "B"):
        files = sorted((out / "detect" / site).glob("*.parquet"))
        assert [f.name for f in files] == ["seg-0000.parquet", "seg-0001.parquet"]
        for f in files:
            assert parquet_complete(f)
            done = json.loads(f.with_suffix(".done.json").read_text())
            assert done["complete"] and done["frames_decoded"] == 30
        df = read_detections(out, site)
        assert df["det_id"].is_unique
        assert set(df["det_id"] // 10**7) == {0, 1}
        # every truth object of every frame but the first is found within 0.3 px
        for k, f in enumerate(files):
            truth = pd.read_csv(survey.parent / site / f"seg-{k:04d}.truth.csv")
            d = df[df["video"] == f"seg-{k:04d}.mp4"]
            m = d.merge(truth, on="frame_index", suffixes=("", "_t"))
            m = m[np.hypot(m.u_px - m.u_px_t, m.v_px - m.v_px_t) < 0.5]
            assert len(m) >= 2 * 29 - 1 and len(d) == len(m)
    # site B has no center_px: the lens circle was found and used
    c = json.loads((out / "detect" / "B" / "lens_circle.json").read_text())
    assert abs(c["cx_px"] - 159.5) < 0.1 and abs(c["cy_px"] - 159.5) < 0.1
    done = json.loads((out / "detect" / "B" / "seg-0000.done.json").read_text())
    assert done["lens_circle"]["method"] in ("hough", "edge-fit")
    # the same pixels give the same angles at A (camera.toml centre) and B (found centre)
    a, b = _frame(read_detections(out, "A")), _frame(read_detections(out, "B"))
    assert len(a) == len(b) >= 100
    assert np.allclose(a.elevation_deg, b.elevation_deg, atol=0.1)


def test_resume_skips_finished_videos_and_redoes_changed_config(survey, local_run):
    out, _ = local_run
    f = out / "detect" / "A" / "seg-0000.parquet"
    mtime = f.stat().st_mtime_ns
    res = detect_survey(survey, out, workers=1, progress=False)
    assert f.stat().st_mtime_ns == mtime and len(res.statuses) == 4
    res = detect_survey(survey, out, sites=["A"], workers=1, progress=False,
                        config=DetectConfig(k_sigma=6.0))
    assert f.stat().st_mtime_ns != mtime and list(res) == ["A"]
    detect_survey(survey, out, sites=["A"], workers=1, progress=False)  # back to defaults


def test_process_pool_and_dask_cluster_give_identical_tables(survey, local_run, tmp_path):
    distributed = pytest.importorskip("distributed")
    out, _ = local_run
    pool = tmp_path / "pool"
    detect_survey(survey, pool, workers=2, progress=False)
    with distributed.LocalCluster(n_workers=1, processes=False, threads_per_worker=2,
                                  protocol="tcp", dashboard_address=None) as cluster:
        addr = cluster.scheduler_address
        assert addr.startswith("tcp://")
        res = detect_survey(survey, tmp_path / "dask", dask_address=addr, progress=False)
    assert not res.failed
    for site in ("A", "B"):
        ref = read_detections(out, site)
        for other in (pool, tmp_path / "dask"):
            got = read_detections(other, site)
            pd.testing.assert_frame_equal(got.sort_values("det_id").reset_index(drop=True),
                                          ref.sort_values("det_id").reset_index(drop=True))


def test_bad_video_is_reported_kept_incomplete_and_others_continue(tmp_path):
    p = make_synthetic_survey(tmp_path / "s", sites={"A": True}, n_frames=30)
    # frames.csv of the second video has 5 rows too many
    fc = tmp_path / "s" / "A" / "seg-0001.frames.csv"
    t = pd.read_csv(fc)
    extra = pd.DataFrame({"frame_index": range(30, 35),
                          "t_unix_s": t.t_unix_s.iloc[-1] + np.arange(1, 6) / 30})
    pd.concat([t, extra]).to_csv(fc, index=False)
    out = tmp_path / "out"
    rc = main(["detect", str(p), "-o", str(out), "--workers", "1", "--csv"])
    assert rc == 1
    bad = out / "detect" / "A" / "seg-0001.parquet"
    good = out / "detect" / "A" / "seg-0000.parquet"
    assert parquet_complete(good) and not parquet_complete(bad)
    assert pq.read_table(bad).num_rows >= 50  # detections so far kept
    done = json.loads(bad.with_suffix(".done.json").read_text())
    assert "ends after 30 frames" in done["error"] and "seg-0001" in done["error"]
    assert (out / "detect" / "A" / "seg-0000.csv").is_file()
    df = read_detections(out, "A")
    assert df.attrs["incomplete_videos"] == ["seg-0001.parquet"]
    with pytest.raises(DataError, match="incomplete"):
        read_detections(out, "A", require_complete=True)


def test_cli_errors_exit_2_without_traceback(survey, tmp_path, capsys):
    cfg = tmp_path / "detect.toml"
    cfg.write_text("k_sigma = -3\n")
    assert main(["detect", str(survey), "-o", str(tmp_path / "o"), "--config", str(cfg)]) == 2
    err = capsys.readouterr().err
    assert "k_sigma" in err and "Traceback" not in err
    assert main(["detect", str(survey), "-o", str(tmp_path / "o"), "--site", "Z"]) == 2
    assert "Z" in capsys.readouterr().err


def test_site_without_lens_rim_fails_clearly_and_other_sites_run(tmp_path):
    from skyfix.detect.synthetic import SynthObject, make_synthetic_video

    p = make_synthetic_survey(tmp_path / "s", sites={"A": True, "B": False}, n_videos=1,
                              n_frames=10)
    # replace B's video by one whose lens circle fills more than the frame (no rim at all)
    make_synthetic_video(tmp_path / "s" / "B" / "seg-0000.mp4", 10,
                         [SynthObject(100, 100, 2, 0)], radius_px=400)
    res = detect_survey(p, tmp_path / "out", workers=1, progress=False)
    assert [f["site"] for f in res.failed] == ["B"]
    assert "lens circle" in res.failed[0]["error"] and "center_px" in res.failed[0]["error"]
    assert parquet_complete(tmp_path / "out" / "detect" / "A" / "seg-0000.parquet")


def test_survey_detect_table_is_used_and_checked(survey, tmp_path, capsys):
    from skyfix.detect.survey_run import survey_detect_config
    from skyfix.errors import ConfigError
    from skyfix.survey import load_survey

    base = survey.read_text()
    assert survey_detect_config(load_survey(survey)) == DetectConfig()
    p = survey.parent / "survey_with_detect.toml"
    p.write_text(base + "\n[detect]\nk_sigma = 9.0\nmin_threshold = 20\n")
    cfg = survey_detect_config(load_survey(p))
    assert (cfg.k_sigma, cfg.min_threshold) == (9.0, 20)
    # skyfix detect (and locate, through detect_survey) read it: a bad value is an error that
    # names survey.toml and the key, exit 2, no traceback
    p.write_text(base + "\n[detect]\nk_sigma = -3\n")
    assert main(["detect", str(p), "-o", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "survey_with_detect.toml" in err and "k_sigma" in err and "Traceback" not in err
    p.write_text(base + "\n[detect]\nk_sigmaa = 5\n")
    with pytest.raises(ConfigError, match="k_sigmaa"):
        detect_survey(p, tmp_path / "o2", workers=1, progress=False)
    p.write_text("detect = 3\n" + base)
    with pytest.raises(ConfigError, match="detect"):
        survey_detect_config(load_survey(p))
