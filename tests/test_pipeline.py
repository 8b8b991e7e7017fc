"""skyfix.pipeline (locate, demo) and the `skyfix locate` / `skyfix demo` commands."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from skyfix.cli import main
from skyfix.errors import SkyfixError
from skyfix.pipeline import _stage, demo, locate


def _mini_survey(tmp_path, n_sites=2):
    lines = ['name = "mini"', "[origin]", "lat_deg = 35.0", "lon_deg = 139.0", "alt_m = 50.0"]
    for k, name in enumerate("AB"[:n_sites]):
        d = tmp_path / name
        d.mkdir()
        (d / "camera.toml").write_text('model = "equidistant"\npx_per_deg = 4.8\n'
                                       "center_px = [479.5, 479.5]\nwidth_px = 960\n"
                                       "height_px = 960\nheading_deg = 0.0\n")
        (d / "seg-0001.mp4").write_bytes(b"")
        (d / "seg-0001.frames.csv").write_text("frame_index,t_unix_s\n0,100.0\n1,100.033\n")
        lines += ["[[sites]]", f'name = "{name}"', f"lat_deg = {35.0 + 0.001 * k}",
                  "lon_deg = 139.0", "alt_m = 50.0", f'camera = "{name}/camera.toml"',
                  f'videos = ["{name}/*.mp4"]']
    p = tmp_path / "survey.toml"
    p.write_text("\n".join(lines) + "\n")
    return p


def test_locate_cli_missing_survey(tmp_path, capsys):
    rc = main(["locate", str(tmp_path / "nope.toml"), "-o", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert rc == 2
    assert "nope.toml" in err and "Traceback" not in err


def test_locate_cli_bad_workers(tmp_path, capsys):
    p = _mini_survey(tmp_path)
    rc = main(["locate", str(p), "-o", str(tmp_path / "out"), "--workers", "0"])
    assert rc == 2
    assert "--workers" in capsys.readouterr().err


def test_locate_cli_unknown_and_too_few_sites(tmp_path, capsys):
    p = _mini_survey(tmp_path)
    rc = main(["locate", str(p), "-o", str(tmp_path / "out"), "--sites", "A", "Z"])
    err = capsys.readouterr().err
    assert rc == 2 and "'Z'" in err
    rc = main(["locate", str(p), "-o", str(tmp_path / "out"), "--sites", "A"])
    err = capsys.readouterr().err
    assert rc == 2 and "at least two sites" in err


def test_locate_needs_two_sites(tmp_path):
    p = _mini_survey(tmp_path, n_sites=1)
    with pytest.raises(SkyfixError, match="at least two sites"):
        locate(p, tmp_path / "out", progress=False)


def test_demo_cli_bad_seed(capsys):
    assert main(["demo", "--seed", "-1"]) == 2
    assert "--seed" in capsys.readouterr().err


def test_missing_stage_is_a_clear_error():
    with pytest.raises(SkyfixError, match="not available"):
        _stage("skyfix.no_such_stage", "run")


@pytest.mark.slow
def test_locate_tiny_end_to_end_and_reuse(tmp_path, capsys):
    from skyfix.fuse.evaluate import evaluate_trajectory
    from skyfix.simulate import load_scenario, read_truth, simulate
    from skyfix.trajectory import read_trajectory_csv

    sim = simulate(load_scenario("tiny"), tmp_path / "survey", seed=0)
    out = tmp_path / "run"
    res = locate(sim.survey_path, out, workers=1, progress=False)
    for f in ("trajectory.csv", "trajectory.geojson", "trajectory.kml", "summary.txt",
              "fuse/clock_offsets.csv", "identify/A.parquet", "identify/B.parquet"):
        assert (out / f).is_file(), f
    traj = read_trajectory_csv(out / "trajectory.csv")
    assert traj.track_id.nunique() == 1 and len(traj) > 50
    truth = read_truth(sim.truth_dir)
    from skyfix.survey import load_survey

    survey = load_survey(sim.survey_path)
    ev = evaluate_trajectory(traj, truth, sites_enu=survey.sites_enu,
                             time_offset_s=truth.clock_offsets_s["A"])
    assert ev.iloc[-1].n == len(traj)
    assert ev.iloc[-1].rms_3d_m < 3.0
    off = pd.read_csv(out / "fuse" / "clock_offsets.csv").set_index("site")
    true_rel = truth.clock_offsets_s["B"] - truth.clock_offsets_s["A"]
    assert abs(off.loc["B", "offset_s"] - true_rel) < 0.01
    # a second run reuses detect and identify and gives the same trajectory
    res2 = locate(sim.survey_path, out, workers=1, progress=False)
    assert res2.reused["identify"] is True
    assert np.allclose(res2.trajectory[["east_m", "north_m", "up_m"]].to_numpy(),
                       res.trajectory[["east_m", "north_m", "up_m"]].to_numpy())
    assert res.complete and "INCOMPLETE" not in (out / "summary.txt").read_text()
    # a truncated video: the run uses what could be read, says so, and exits 1
    video = sorted((sim.survey_path.parent / "B").glob("*.mp4"))[0]
    video.write_bytes(video.read_bytes()[:20000])
    rc = main(["locate", str(sim.survey_path), "-o", str(out), "--quiet", "--workers", "1"])
    captured = capsys.readouterr()
    assert rc == 1
    assert "Traceback" not in captured.err and video.name in captured.err
    summary = (out / "summary.txt").read_text()
    assert summary.startswith("INCOMPLETE RUN") and video.name in summary


def test_locate_cli_output_is_a_file(tmp_path, capsys):
    p = _mini_survey(tmp_path)
    (tmp_path / "afile").write_text("x")
    rc = main(["locate", str(p), "-o", str(tmp_path / "afile"), "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2 and "Traceback" not in err and "afile" in err and "-o" in err


@pytest.mark.slow
def test_demo_on_tiny_reports_both_methods(tmp_path, capsys):
    res = demo(tmp_path / "demo", scenario="tiny", progress=False, workers=1)
    out = capsys.readouterr().out
    assert "paper's two-site formula" in out and "clock offsets" in out
    assert (tmp_path / "demo" / "run" / "demo_report.txt").is_file()
    assert res.errors.iloc[-1].n > 50
    assert np.isfinite(res.errors.iloc[-1].rms_3d_m)
    b = res.clock.set_index("site").loc["B"]
    assert abs(b.error_ms) < 10
    # the evaluate CLIs on the same run give the demo's own figures and clean errors
    js = tmp_path / "loc.json"
    rc = main(["evaluate", "locate", str(tmp_path / "demo" / "run"),
               str(tmp_path / "demo" / "survey"), "--json", str(js)])
    printed = capsys.readouterr().out
    assert rc == 0 and "scenario 'tiny'" in printed
    doc = json.loads(js.read_text())
    # from trajectory.csv, which keeps 0.1 mm
    assert np.isclose(doc["errors"][-1]["rms_3d_m"], res.errors.iloc[-1].rms_3d_m, rtol=0,
                      atol=1e-4)
    assert np.isclose(doc["clock"][1]["error_ms"], b.error_ms)
    ji = tmp_path / "ident.json"
    rc = main(["evaluate", "identify", str(tmp_path / "demo" / "run"),
               str(tmp_path / "demo" / "survey" / "truth"), "--json", str(ji)])
    printed = capsys.readouterr().out
    ident = json.loads(ji.read_text())
    assert rc == 0 and "Precision [%]" in printed
    assert ident["tracks"]["passes_found"] >= 1
    assert ident["detections"]["tp"] + ident["detections"]["fn"] > 50
    rc = main(["evaluate", "locate", str(tmp_path / "nothing"), str(tmp_path / "demo" / "survey")])
    err = capsys.readouterr().err
    assert rc == 2 and "trajectory.csv" in err and "Traceback" not in err
    rc = main(["evaluate", "identify", str(tmp_path / "demo" / "run"), str(tmp_path)])
    err = capsys.readouterr().err
    assert rc == 2 and "sites.toml" in err and "Traceback" not in err


def _shift_frames(site_dir, dt_s):
    (site_dir / "seg-0001.frames.csv").write_text(
        f"frame_index,t_unix_s\n0,{100.0 + dt_s}\n1,{100.033 + dt_s}\n")


def test_locate_sites_that_never_overlap_in_time_is_a_clear_error(tmp_path, capsys):
    """A site's frames.csv in local time (9 h off UTC): exit 2 before any detection, not an
    empty 'no aircraft located' run."""
    p = _mini_survey(tmp_path)
    _shift_frames(tmp_path / "B", 9 * 3600)
    rc = main(["locate", str(p), "-o", str(tmp_path / "out"), "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2 and "Traceback" not in err
    assert "no two sites recorded at the same time" in err and "time zone" in err
    assert not (tmp_path / "out" / "detect").exists()


def test_time_overlap_warns_for_one_site_alone(tmp_path):
    from skyfix.pipeline import check_time_overlap
    from skyfix.survey import load_survey

    p = _mini_survey(tmp_path)
    assert check_time_overlap(load_survey(p)) == []
    c = tmp_path / "C"
    c.mkdir()
    for f in ("camera.toml", "seg-0001.mp4"):
        (c / f).write_bytes((tmp_path / "A" / f).read_bytes())
    _shift_frames(c, 3600)
    p.write_text(p.read_text() + '[[sites]]\nname = "C"\nlat_deg = 35.002\nlon_deg = 139.0\n'
                 'alt_m = 50.0\ncamera = "C/camera.toml"\nvideos = ["C/*.mp4"]\n')
    warnings = check_time_overlap(load_survey(p))
    assert len(warnings) == 1 and warnings[0].startswith("site C's frames overlap no other")
    _shift_frames(c, 30)  # 30 s: within a clock error's reach, still fused
    assert check_time_overlap(load_survey(p)) == []
