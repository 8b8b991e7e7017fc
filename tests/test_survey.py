"""Survey format v1 loading: a valid survey, and errors that name the file and key/line."""

import numpy as np
import pytest

from skyfix.errors import ConfigError, DataError
from skyfix.survey import load_survey, read_frames_csv, write_frames_csv
from skyfix.video import VideoWriter

CAMERA = """model = "equidistant"
width_px = 64
height_px = 64
px_per_deg = 0.3
center_px = [32.0, 32.0]
heading_deg = 10.0
"""


def make_survey(root, n_frames=6, sites=("A", "B"), camera=CAMERA, frames_rows=None):
    lines = ['name = "test"', "[origin]", "lat_deg = 35.45", "lon_deg = 139.45", "alt_m = 40.0"]
    for i, s in enumerate(sites):
        d = root / s
        d.mkdir()
        (d / "camera.toml").write_text(camera)
        with VideoWriter(d / "seg-0001.mp4", 64, 64, codec="mpeg4") as w:
            for k in range(n_frames):
                w.write(np.full((64, 64), 20 * k, np.uint8))
        rows = n_frames if frames_rows is None else frames_rows
        write_frames_csv(d / "seg-0001.frames.csv", 1.6e9 + np.arange(rows) / 30)
        lines += ["[[sites]]", f'name = "{s}"', f"lat_deg = {35.45 + 0.001 * i}", "lon_deg = 139.45",
                  "alt_m = 41.0", f'camera = "{s}/camera.toml"', f'videos = ["{s}/*.mp4"]']
    lines += ["[runway]", "lat_deg = 35.44", "lon_deg = 139.45", "alt_m = 40.0", "heading_deg = 10.0"]
    (root / "survey.toml").write_text("\n".join(lines) + "\n")
    return root / "survey.toml"


def test_valid_survey_loads(tmp_path):
    s = load_survey(make_survey(tmp_path), check_videos=True)
    assert [x.name for x in s.sites] == ["A", "B"]
    assert s.sites[0].camera.heading_deg == 10.0
    assert len(s.sites[1].videos) == 1
    assert len(s.sites[1].videos[0].timestamps()) == 6
    # site B is 0.001 deg (about 111 m) north of the origin
    assert abs(s.sites[1].position_enu[1] - 110.9) < 0.5
    assert s.runway is not None and s.runway.heading_deg == 10.0
    assert s.sites_enu.shape == (2, 3)


def test_frame_count_mismatch_is_an_error(tmp_path):
    with pytest.raises(DataError, match="has 5 rows but seg-0001.mp4 has 6 frames"):
        load_survey(make_survey(tmp_path, frames_rows=5), check_videos=True)


def test_missing_center_defers_to_detect(tmp_path):
    s = load_survey(make_survey(tmp_path, camera=CAMERA.replace("center_px = [32.0, 32.0]\n", "")))
    assert s.sites[0].camera is None
    cam = s.sites[0].camera_with_center((31.0, 33.0))
    assert (cam.lens.cx_px, cam.lens.cy_px) == (31.0, 33.0)


@pytest.mark.parametrize("edit, key", [
    (lambda t: t.replace('lat_deg = 35.45\nlon_deg = 139.45\nalt_m = 41.0\ncamera = "A', 'lon_deg = 139.45\nalt_m = 41.0\ncamera = "A'), "sites[0].lat_deg"),
    (lambda t: t.replace('videos = ["B/*.mp4"]', 'videos = ["B/*.mkv"]'), "sites[1].videos"),
    (lambda t: t.replace('name = "A"', 'name = "../A"'), "sites[0].name"),
    (lambda t: t.replace('camera = "B/camera.toml"', 'camera = "B/nope.toml"'), "sites[1].camera"),
    (lambda t: t.replace("[origin]\n", "[origin]\nlat_deg_x = 1\n").replace("lat_deg = 35.45\nlon_deg = 139.45\nalt_m = 40.0", "lon_deg = 139.45\nalt_m = 40.0", 1), "origin.lat_deg"),
    (lambda t: t.replace("heading_deg = 10.0", "heading_deg = nan"), "runway.heading_deg"),
])
def test_survey_errors_name_file_and_key(tmp_path, edit, key):
    p = make_survey(tmp_path)
    p.write_text(edit(p.read_text()))
    with pytest.raises(ConfigError) as info:
        load_survey(p)
    assert str(p) in str(info.value) and f"'{key}'" in str(info.value)


def test_unknown_camera_model_names_camera_file(tmp_path):
    p = make_survey(tmp_path, camera=CAMERA.replace("equidistant", "fisheye9"))
    with pytest.raises(ConfigError, match=r"A/camera.toml: key 'model'"):
        load_survey(p)


@pytest.mark.parametrize("text, line, what", [
    ("frame,t\n0,1.0\n", 1, "header"),
    ("frame_index,t_unix_s\n0,1.0\n1,1.0\n", 3, "duplicate timestamp"),
    ("frame_index,t_unix_s\n0,1.0\n1,0.9\n", 3, "non-monotonic"),
    ("frame_index,t_unix_s\n0,1.0\n0,1.1\n", 3, "duplicate"),
    ("frame_index,t_unix_s\n0,1.0\n2,1.1\n", 3, "expected 1"),
    ("frame_index,t_unix_s\n0,nan\n", 2, "finite"),
    ("frame_index,t_unix_s\n0,abc\n", 2, "expected an integer"),
    # a frames.csv in milliseconds (a common logger default) is not silently accepted
    ("frame_index,t_unix_s\n0,1653030000042.1\n1,1653030000075.4\n", 2, "milliseconds"),
])
def test_frames_csv_errors(tmp_path, text, line, what):
    p = tmp_path / "x.frames.csv"
    p.write_text(text)
    with pytest.raises(DataError) as info:
        read_frames_csv(p)
    assert f"line {line}" in str(info.value) and what in str(info.value) and str(p) in str(info.value)


def test_frames_csv_round_trip(tmp_path):
    t = 1.7e9 + np.cumsum(np.full(100, 1 / 30))
    p = write_frames_csv(tmp_path / "a.frames.csv", t)
    np.testing.assert_allclose(read_frames_csv(p), t, atol=1e-6)


def test_sites_selection_skips_a_broken_site(tmp_path):
    """A site with no videos stops the whole survey, unless the user leaves it out."""
    path = make_survey(tmp_path, sites=("A", "B", "C"))
    for f in (tmp_path / "C").glob("seg-*"):
        f.unlink()
    with pytest.raises(ConfigError, match=r"sites\[2\]\.videos.*--sites"):
        load_survey(path)
    s = load_survey(path, sites=["A", "B"])
    assert [x.name for x in s.sites] == ["A", "B"]
    assert len(s.sites[1].videos) == 1
    with pytest.raises(ConfigError, match=r"a site named 'D' \(have \['A', 'B', 'C'\]\)"):
        load_survey(path, sites=["A", "D"])
