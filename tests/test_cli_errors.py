"""User mistakes on the command line: exit 2, no traceback, a message that names the file
(or the option), the key or line, and what was expected. One case per mistake found in the
CLI quality sweep; every case failed (traceback, silent acceptance, or a vague message)
before its fix."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from skyfix.cli import main
from skyfix.frames import Geodetic
from skyfix.trajectory import make_trajectory, write_trajectory_csv

ORIGIN = Geodetic(35.4665, 139.4497, 100.0)
CAMERA_TOML = """model = "equidistant"
px_per_deg = 2.4035
center_px = [239.5, 239.5]
width_px = 480
height_px = 480
heading_deg = 0.0
"""


def _err(argv: list[str], capsys) -> str:
    """Run the CLI in-process; assert a user-error exit (2) and return stderr.

    An exception escaping ``main`` (what a user sees as a traceback) fails the test."""
    rc = main([str(a) for a in argv])
    captured = capsys.readouterr()
    assert rc == 2, (rc, captured.out, captured.err)
    assert "Traceback" not in captured.err
    return captured.err


def _frames(path: Path, n: int = 5) -> None:
    path.write_text("frame_index,t_unix_s\n"
                    + "".join(f"{i},{1653030000.0 + i / 30:.6f}\n" for i in range(n)))


@pytest.fixture()
def survey(tmp_path) -> Path:
    """A two-site survey in format v1 (videos are placeholders: validate without --videos
    does not decode them)."""
    lines = ['name = "qa"', "[origin]", "lat_deg = 35.4665", "lon_deg = 139.4497",
             "alt_m = 100.0"]
    for name, lon in (("A", 139.4494), ("B", 139.4500)):
        d = tmp_path / name
        d.mkdir()
        (d / "camera.toml").write_text(CAMERA_TOML)
        (d / "seg-0001.mp4").write_bytes(b"\0" * 16)
        _frames(d / "seg-0001.frames.csv")
        lines += ["[[sites]]", f'name = "{name}"', "lat_deg = 35.4665", f"lon_deg = {lon}",
                  "alt_m = 101.5", f'camera = "{name}/camera.toml"',
                  f'videos = ["{name}/seg-*.mp4"]']
    (tmp_path / "survey.toml").write_text("\n".join(lines) + "\n")
    return tmp_path / "survey.toml"


@pytest.fixture()
def traj(tmp_path) -> Path:
    t = 1653030000.0 + np.arange(0, 4, 0.1)
    p = np.column_stack([40 + 5 * (t - t[0]), -110 + 60 * (t - t[0]), np.full(t.size, 150.0)])
    df = make_trajectory(np.ones(t.size), t, p, np.full(t.size, 2.0), np.full(t.size, 2),
                         ORIGIN)
    return write_trajectory_csv(df, tmp_path / "run" / "trajectory.csv")


@pytest.fixture()
def afile(tmp_path) -> Path:
    """A plain file where a folder is expected."""
    f = tmp_path / "afile"
    f.write_text("x")
    return f


# survey.toml / frames.csv (skyfix validate) -----------------------------------------------

def test_validate_sites_entry_that_is_not_a_table(tmp_path, capsys):
    s = tmp_path / "survey.toml"
    s.write_text('sites = ["A"]\n[origin]\nlat_deg = 1\nlon_deg = 2\nalt_m = 3\n')
    err = _err(["validate", s], capsys)
    assert f"{s}: key 'sites[0]': expected a [[sites]] table" in err


def test_validate_binary_survey_toml(tmp_path, capsys):
    s = tmp_path / "survey.toml"
    s.write_bytes(b"\xde\xad\xbe\xef" * 100)
    err = _err(["validate", s], capsys)
    assert str(s) in err and "UTF-8" in err


def test_validate_frames_csv_row_with_an_extra_field(survey, capsys):
    fc = survey.parent / "A" / "seg-0001.frames.csv"
    rows = fc.read_text().splitlines()
    rows[3] += ",7"  # line 4
    fc.write_text("\n".join(rows) + "\n")
    err = _err(["validate", survey], capsys)
    assert f"{fc}, line 4: expected 2 fields" in err


def test_validate_frames_csv_not_utf8(survey, capsys):
    fc = survey.parent / "B" / "seg-0001.frames.csv"
    fc.write_bytes(b"frame_index,t_unix_s\n0,\xff\xfe\n")
    err = _err(["validate", survey], capsys)
    assert str(fc) in err and "UTF-8" in err


def test_validate_backwards_timestamp_message_is_plain(survey, capsys):
    fc = survey.parent / "A" / "seg-0001.frames.csv"
    fc.write_text("frame_index,t_unix_s\n0,1653030000.5\n1,1653030000.25\n")
    err = _err(["validate", survey], capsys)
    assert f"{fc}, line 3: non-monotonic timestamp 1653030000.25 (previous 1653030000.5)" in err
    assert "np.float64" not in err


def test_validate_warns_about_an_unknown_site_key_and_a_single_site(tmp_path, capsys, caplog):
    d = tmp_path / "A"
    d.mkdir()
    (d / "camera.toml").write_text(CAMERA_TOML)
    (d / "seg-0001.mp4").write_bytes(b"\0")
    _frames(d / "seg-0001.frames.csv")
    s = tmp_path / "survey.toml"
    s.write_text('[origin]\nlat_deg = 1\nlon_deg = 2\nalt_m = 3\n[[sites]]\nname = "A"\n'
                 'lat_deg = 1\nlon_deg = 2\nalt_m = 3\ncamera = "A/camera.toml"\n'
                 'videos = ["A/*.mp4"]\nvideo = "A/x.mp4"\n')
    assert main(["validate", str(s)]) == 0
    cap = capsys.readouterr()
    assert "key 'sites[0].video' is not a survey site key" in caplog.text
    assert "only one site" in cap.err and "ok (1 warning)" in cap.out


# trajectory CSV (skyfix compare, survey, noise, report) -----------------------------------

def test_compare_trajectory_with_a_non_numeric_cell(traj, tmp_path, capsys):
    rows = traj.read_text().splitlines()
    parts = rows[3].split(",")
    parts[1] = "abc"
    rows[3] = ",".join(parts)
    traj.write_text("\n".join(rows) + "\n")
    err = _err(["compare", traj, tmp_path / "adsb.csv"], capsys)
    assert f"{traj}, line 4: column 't_unix_s': expected a number, got 'abc'" in err


def test_survey_trajectory_with_a_short_row(traj, tmp_path, capsys):
    rows = traj.read_text().splitlines()
    rows[5] = rows[5].rsplit(",", 1)[0]
    traj.write_text("\n".join(rows) + "\n")
    err = _err(["survey", traj, "--runway", "35.4665,139.4497,100,5", "-o", tmp_path / "sv"],
               capsys)
    assert f"{traj}, line 6: expected" in err and "fields as in the header" in err


def test_compare_unknown_track_and_bad_numbers(traj, tmp_path, capsys):
    import pandas as pd

    from skyfix.trajectory import read_trajectory_csv

    tr = read_trajectory_csv(traj)
    ads = tmp_path / "adsb.csv"
    pd.DataFrame({"t_unix_s": tr.t_unix_s, "icao": "abc123", "callsign": "T1",
                  "lat_deg": tr.lat_deg, "lon_deg": tr.lon_deg, "alt_m": tr.alt_m,
                  "alt_kind": "geometric", "groundspeed_mps": 60.0, "track_deg": 5.0,
                  "vertical_rate_mps": 0.0}).to_csv(ads, index=False)
    err = _err(["compare", traj, ads, "--track", "99"], capsys)
    assert f"{traj}: no track_id 99" in err and "expected one of [1]" in err
    assert "'--max-offset': expected a positive" in _err(
        ["compare", traj, ads, "--max-offset", "-3"], capsys)
    assert "'--offset': expected a finite" in _err(["compare", traj, ads, "--offset", "nan"],
                                                    capsys)
    afile = tmp_path / "afile"
    afile.write_text("x")
    err = _err(["compare", traj, ads, "-o", afile / "x"], capsys)
    assert f"'-o': expected a folder ({afile} is a file)" in err


# ADS-B -------------------------------------------------------------------------------------

def test_adsb_empty_and_binary_files(tmp_path, capsys):
    empty = tmp_path / "empty.sbs"
    empty.write_text("")
    assert f"{empty}: is empty: expected an ADS-B recording" in _err(
        ["adsb", empty, "-o", tmp_path / "a.csv"], capsys)
    blob = np.random.default_rng(0).integers(0, 256, 20000, dtype=np.uint8)
    blob[blob == 0x1A] = 0  # no Beast frame markers: a video, not a capture
    video = tmp_path / "seg.mp4"
    video.write_bytes(b"\x00\x00\x00\x20ftypisom\x80\x81" + blob.tobytes())
    assert f"{video}: binary data that is not a Beast capture" in _err(
        ["adsb", video, "-o", tmp_path / "a.csv"], capsys)


def test_adsb_option_mistakes(tmp_path, capsys):
    sbs = tmp_path / "x.sbs"
    sbs.write_text("MSG,3,1,1,4CA2D6,1,2020/01/01,10:00:00.000,2020/01/01,10:00:00.000,,1000,"
                   ",,51.5,-0.1,,,,,,0\n")
    out = tmp_path / "a.csv"
    assert f"'-o/--output': expected an output file path (it is a folder), got '{tmp_path}'" in \
        _err(["adsb", sbs, "-o", tmp_path], capsys)
    assert "'--receiver': expected LAT in [-90, 90]" in _err(
        ["adsb", sbs, "-o", out, "--receiver", "95,10"], capsys)
    assert "'--to': expected a time after --from" in _err(
        ["adsb", sbs, "-o", out, "--from", "2030-01-01", "--to", "2020-01-01"], capsys)
    assert "'--sbs-utc-offset': expected hours in [-14, 14]" in _err(
        ["adsb", sbs, "-o", out, "--sbs-utc-offset", "99"], capsys)
    assert not out.exists()  # nothing written before the options were checked


# plan, simulate, report ----------------------------------------------------------------------

def test_plan_coincident_sites_and_a_huge_grid(capsys):
    assert "'--site/--survey': expected at least two sites 1 m or more apart" in _err(
        ["plan", "--site", "0,0", "--site", "0,0"], capsys)
    assert "'--extent-m/--step-m': expected at most" in _err(
        ["plan", "--site", "0,0", "--site", "100,0", "--extent-m", "1e7", "--step-m", "1"],
        capsys)
    assert "'--step-m': expected a positive number, got nan" in _err(
        ["plan", "--site", "0,0", "--site", "100,0", "--step-m", "nan"], capsys)


def test_simulate_output_is_a_file_and_bad_crop_size(afile, capsys):
    assert f"'-o/--out': expected a folder (it is a file), got '{afile}'" in _err(
        ["simulate", "tiny", "-o", afile], capsys)
    assert f"'-o/--out': expected a folder ({afile} is a file)" in _err(
        ["simulate", "tiny", "-o", afile / "x"], capsys)
    assert "'--size': expected a crop size in [4, 1024] px, got 0" in _err(
        ["simulate", "crops", "-o", afile.parent / "crops", "--n", "2", "--size", "0"], capsys)


def test_report_on_a_folder_that_is_not_a_run(tmp_path, capsys):
    err = _err(["report", tmp_path], capsys)
    assert f"{tmp_path}: holds none of a run folder's outputs (expected one of trajectory.csv" \
        in err
    assert not (tmp_path / "report.html").exists()


# noise -----------------------------------------------------------------------------------

def _levels(path: Path) -> Path:
    t = 1653030000.0 + np.arange(0, 4, 0.125)
    path.write_text("t_unix_s,LA_dB\n" + "".join(f"{x:.3f},70.0\n" for x in t))
    return path


def test_noise_toml_typo_missing_recording_and_short_row(traj, tmp_path, capsys):
    lev = _levels(tmp_path / "lev.csv")
    cfg = tmp_path / "noise.toml"
    body = ('[[receivers]]\nname = "M1"\neast_m = 0\nnorth_m = 0\nup_m = 1.5\n'
            'levels = "lev.csv"\n')
    cfg.write_text("[atmosphere]\nhumidty_pct = 75.0\n" + body)
    err = _err(["noise", traj.parent, "--config", cfg], capsys)
    assert f"{cfg}: key 'atmosphere.humidty_pct'" in err and "did you mean 'humidity_pct'" in err
    cfg.write_text(body.replace("lev.csv", "nope.csv"))
    err = _err(["noise", traj.parent, "--config", cfg], capsys)
    assert f"{cfg}: key 'receivers[0].levels': expected an existing file" in err
    rows = lev.read_text().splitlines()
    rows[4] = rows[4].split(",")[0]
    lev.write_text("\n".join(rows) + "\n")
    cfg.write_text(body)
    err = _err(["noise", traj.parent, "--config", cfg], capsys)
    assert f"{lev}, line 5: expected 2 fields as in the header (t_unix_s,LA_dB), got 1" in err


def test_noise_flags(traj, tmp_path, afile, capsys):
    lev = _levels(tmp_path / "lev.csv")
    base = ["noise", traj.parent, "--levels", lev, "--receiver-enu", "0,0,1.5"]
    assert "'--humidity-pct': expected a relative humidity in [0, 100] %, got 150.0" in _err(
        base + ["--humidity-pct", "150"], capsys)
    assert "'--angle-bin-deg': expected a bin width" in _err(base + ["--angle-bin-deg", "0"],
                                                             capsys)
    assert f"'-o/--out': expected a folder ({afile} is a file)" in _err(
        base + ["-o", afile / "x"], capsys)


# survey (ops) ------------------------------------------------------------------------------

def test_survey_runway_out_of_range_and_bad_output(traj, afile, capsys):
    assert "'--runway': expected LAT in [-90, 90]" in _err(
        ["survey", traj, "--runway", "135,139,0,5", "-o", afile.parent / "sv"], capsys)
    assert f"'-o/--out': expected a folder ({afile} is a file)" in _err(
        ["survey", traj, "--runway", "35.4665,139.4497,100,5", "-o", afile / "x"], capsys)
    assert "'--adsb-horizontal-m': expected a positive distance" in _err(
        ["survey", traj, "--runway", "35.4665,139.4497,100,5", "--adsb-horizontal-m", "-1",
         "-o", afile.parent / "sv"], capsys)


# node, server ------------------------------------------------------------------------------

def test_node_data_dir_under_a_file_and_negative_runtime(tmp_path, afile, capsys):
    cfg = tmp_path / "node.toml"
    cfg.write_text(f'site = "A"\ndata_dir = "{afile}/spool"\n[camera]\nsource = "synthetic"\n')
    err = _err(["node", "check", "--config", cfg], capsys)
    assert f"{cfg}: key 'data_dir': expected a folder for the spool ({afile} is a file)" in err
    cfg.write_text('site = "A"\ndata_dir = "spool"\n[camera]\nsource = "synthetic"\n')
    assert "'--max-runtime-s': expected a positive number of seconds, got -5.0" in _err(
        ["node", "run", "--config", cfg, "--max-runtime-s", "-5"], capsys)


def test_server_data_db_camera_and_listen_options(tmp_path, afile, capsys):
    data = tmp_path / "srv"
    assert f"'--data': expected a folder (it is a file), got '{afile}'" in _err(
        ["server", "tokens", "add", "A", "--data", afile], capsys)
    notdb = tmp_path / "levels.csv"
    notdb.write_text("t_unix_s,LA_dB\n" * 100)
    assert f"'--db': expected an SQLite catalogue file (file is not a database), got '{notdb}'" \
        in _err(["server", "sites", "list", "--data", data, "--db", f"sqlite:///{notdb}"],
                capsys)
    assert f"{tmp_path}: expected a readable file (Is a directory)" in _err(
        ["server", "sites", "register", "A", "--lat-deg", "35", "--lon-deg", "139",
         "--alt-m", "0", "--camera", tmp_path, "--data", data], capsys)
    assert f"'-o': expected a new or empty folder ({afile} is a file)" in _err(
        ["server", "export", "--from", "2020-01-01", "--to", "2030-01-01", "-o", afile,
         "--data", data], capsys)
    assert "'--port': expected a TCP port in [1, 65535], got 99999" in _err(
        ["server", "--data", data, "--port", "99999"], capsys)
    assert "'--ssl-keyfile': expected --ssl-certfile with it" in _err(
        ["server", "--data", data, "--ssl-keyfile", "k.pem"], capsys)


# calibrate ---------------------------------------------------------------------------------

def test_calibrate_options_checked_before_work(survey, tmp_path, afile, capsys):
    video = tmp_path / "none.mp4"  # never opened: the options fail first
    assert "'--frames': expected a positive number of frames, got -5" in _err(
        ["calibrate", "center", video, "--frames", "-5"], capsys)
    assert f"{tmp_path}: expected a readable file (Is a directory)" in _err(
        ["calibrate", "center", video, "--camera", tmp_path, "--write"], capsys)
    assert f"'--json': expected an output file in a folder ({afile} is a file)" in _err(
        ["calibrate", "check", tmp_path, "--survey", survey, "--json", afile / "x.json"], capsys)
    assert "'--rms-threshold-deg': expected a positive angle" in _err(
        ["calibrate", "check", tmp_path, "--survey", survey, "--rms-threshold-deg", "-1"],
        capsys)
    assert "'--n-k': expected a number of Kannala-Brandt coefficients in 0..4, got -1" in _err(
        ["calibrate", "markers", tmp_path / "m.csv", "--n-k", "-1"], capsys)


def test_output_folder_mistake_in_a_real_process(tmp_path, afile):
    """The same mistakes through the console entry point: no traceback reaches the user."""
    r = subprocess.run([sys.executable, "-m", "skyfix", "simulate", "tiny", "-o",
                        str(afile / "x")], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    assert "Traceback" not in r.stderr
    assert f"'-o/--out': expected a folder ({afile} is a file)" in r.stderr
