"""The HTML report: every figure rendered, embedded, and nothing fetched from outside."""

from __future__ import annotations

import base64
import json
import re
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from skyfix.cli import main
from skyfix.compare import compare, write_compare_json
from skyfix.errors import DataError
from skyfix.frames import Geodetic, Runway, enu_to_geodetic
from skyfix.report import write_report
from skyfix.trajectory import make_trajectory, write_trajectory_csv

ORIGIN = Geodetic(35.4546, 139.4500, 60.0)
RUNWAY = Runway((0.0, 0.0, 0.0), 10.0, "01")
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _approach(t):
    s = 70.0 * t
    h = np.radians(190.0)
    return np.column_stack([(800 - s) * np.sin(h), (800 - s) * np.cos(h),
                            300 - s * np.tan(np.radians(3))])


def _detections(site: str, n: int, rng) -> pd.DataFrame:
    t = 1.7e9 + np.sort(rng.uniform(0, 20, n))
    return pd.DataFrame({"site": site, "video": "seg-0001.mp4", "frame_index": np.arange(n),
                         "t_unix_s": t, "det_id": np.arange(n),
                         "azimuth_deg": rng.uniform(0, 360, n),
                         "elevation_deg": rng.uniform(0, 90, n),
                         "crop_png": [b"\x89PNG fake"] * n})


@pytest.fixture()
def run_folder(tmp_path):
    rng = np.random.default_rng(2)
    out = tmp_path / "OUT"
    tc = np.arange(0, 20, 1 / 30)
    pc = _approach(tc) + rng.normal(0, 1, (tc.size, 3))
    traj = make_trajectory(np.ones(tc.size), 1.7e9 + tc, pc, np.full(tc.size, 2.0),
                           np.full(tc.size, 2), ORIGIN, RUNWAY)
    write_trajectory_csv(traj, out / "trajectory.csv")
    ta = np.arange(-1, 21, 0.5)
    lat, lon, alt = enu_to_geodetic(_approach(ta) + rng.normal(0, 2, (ta.size, 3)), ORIGIN)
    ads = pd.DataFrame({"t_unix_s": 1.7e9 + ta + 0.4, "icao": "86d5a1", "callsign": "ANA1",
                        "lat_deg": lat, "lon_deg": lon, "alt_m": alt, "alt_kind": "geometric"})
    res = compare(traj, ads, origin=ORIGIN, runway=RUNWAY,
                  sites_enu={"A": np.array([-130.0, -500.0, 0.0]),
                             "B": np.array([-60.0, -150.0, 0.0])})
    write_compare_json(res, out)
    for site in ("A", "B"):
        det = _detections(site, 400, rng)
        (out / "detect" / site).mkdir(parents=True)
        pq.write_table(pa.Table.from_pandas(det), out / "detect" / site / "seg-0001.parquet")
        ident = det.drop(columns="crop_png").assign(
            track_id=-1, **{"class": np.where(np.arange(400) % 4 == 0, "aircraft", "other")},
            confidence=0.9)
        (out / "identify").mkdir(exist_ok=True)
        pq.write_table(pa.Table.from_pandas(ident), out / "identify" / f"{site}.parquet")
    steps = [{"from_deg": 90 - 10 * k, "to_deg": 80 - 10 * k,
              "pixel_distance_px": 48.07 + d}
             for k, d in enumerate([-1.2, -0.9, -0.5, -0.2, 0.1, 0.4, 0.7, 0.9, 1.6])]
    (out / "calibration.json").write_text(json.dumps({"p_ave_px_per_deg": 4.807,
                                                      "steps": steps}))
    (out / "classify_eval.json").write_text(json.dumps({"tp": 1176, "fn": 424, "fp": 1,
                                                        "tn": 1599}))
    (out / "noise").mkdir()
    from matplotlib.figure import Figure

    fig = Figure(figsize=(3, 2))
    fig.add_subplot().plot([0, 1], [1, 0])
    fig.savefig(out / "noise" / "spl.png")
    (out / "summary.txt").write_text("1 flight located\n")
    return out


def _images(html: str) -> dict[str, bytes]:
    imgs = {}
    for m in re.finditer(r'<img id="([^"]+)"[^>]*src="([^"]+)"', html):
        src = m.group(2)
        assert src.startswith("data:image/png;base64,"), src[:40]
        imgs[m.group(1)] = base64.b64decode(src.split(",", 1)[1])
    return imgs


def test_report_has_every_figure(run_folder):
    path = write_report(run_folder)
    assert path == run_folder / "report.html"
    html = path.read_text()
    imgs = _images(html)
    expected = {"fig-vertical-profile", "fig-horizontal-plane", "fig-residuals", "fig-angles-A",
                "fig-angles-B", "fig-calibration", "fig-confusion", "fig-noise-0"}
    assert expected == set(imgs)
    for fid, data in imgs.items():
        assert data.startswith(PNG_MAGIC) and len(data) > 2000, fid
    files = {"fig-vertical-profile": "vertical_profile.png",
             "fig-horizontal-plane": "horizontal_plane.png", "fig-residuals": "residuals.png",
             "fig-angles-A": "angles_A.png", "fig-angles-B": "angles_B.png",
             "fig-calibration": "calibration.png", "fig-confusion": "confusion.png"}
    for fid, name in files.items():
        f = run_folder / "report" / name
        assert f.is_file() and f.read_bytes() == imgs[fid], name
    assert imgs["fig-noise-0"] == (run_folder / "noise" / "spl.png").read_bytes()
    # self-contained: no external URLs, scripts or stylesheets
    assert not re.search(r"https?://|<script|<link|@import|url\(", html)
    # the paper's Table 3 numbers from its counts; the compare figures are listed
    for s in ("73.5", "99.9", "86.7", "RMS vertical profile", "1 flight located"):
        assert s in html


def test_report_with_survey_and_missing_inputs(run_folder, tmp_path):
    import sys

    sys.path.insert(0, str(Path(__file__).parent))
    from test_compare import _survey  # a minimal survey.toml with sites A and B

    survey = _survey(tmp_path)
    write_report(run_folder)
    assert (run_folder / "report" / "calibration.png").is_file()
    for f in ("compare.json", "calibration.json", "classify_eval.json"):
        (run_folder / f).unlink()
    assert main(["report", str(run_folder), "--survey", str(survey)]) == 0
    html = (run_folder / "report.html").read_text()
    imgs = _images(html)
    assert {"fig-vertical-profile", "fig-horizontal-plane", "fig-angles-A"} <= set(imgs)
    assert not {"fig-calibration", "fig-confusion", "fig-residuals"} & set(imgs)
    assert not (run_folder / "report" / "calibration.png").exists()
    assert "No compare.json" in html and "No calibration.json" in html


def test_report_rejects_malformed_inputs(run_folder):
    (run_folder / "calibration.json").write_text(json.dumps({"steps": []}))
    with pytest.raises(DataError, match="calibration.json.*p_ave_px_per_deg"):
        write_report(run_folder)
    assert main(["report", str(run_folder)]) == 2
    (run_folder / "calibration.json").unlink()
    (run_folder / "classify_eval.json").write_text(json.dumps({"tp": 3, "fn": -1, "fp": 0,
                                                               "tn": 1}))
    with pytest.raises(DataError, match="classify_eval.json"):
        write_report(run_folder)
    (run_folder / "classify_eval.json").unlink()
    pq.write_table(pa.table({"t_unix_s": [1.0]}), run_folder / "detect" / "A" / "x.parquet")
    with pytest.raises(DataError, match="azimuth_deg"):
        write_report(run_folder)
    with pytest.raises(DataError):
        write_report(run_folder / "nope")


def test_report_without_located_flights(run_folder):
    traj = pd.read_csv(run_folder / "trajectory.csv").iloc[:0]
    traj.to_csv(run_folder / "trajectory.csv", index=False)
    html = write_report(run_folder).read_text()
    assert "holds no located points" in html
    assert "fig-vertical-profile" not in html and "fig-angles-A" in html
