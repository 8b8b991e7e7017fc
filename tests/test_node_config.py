"""node.toml loading: defaults, relative paths, and errors that name the file and key."""

from pathlib import Path

import pytest

from skyfix.errors import ConfigError
from skyfix.node.config import load_node_config


def write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "node.toml"
    p.write_text(text)
    return p


def test_minimal_config_defaults_and_relative_paths(tmp_path):
    (tmp_path / "tok").write_text("secret-token\n")
    cfg = load_node_config(write(tmp_path, 'site = "A-1"\ndata_dir = "spool"\n'
                                 '[upload]\nurl = "http://127.0.0.1:9/"\ntoken_file = "tok"\n'))
    assert cfg.site == "A-1"
    assert cfg.data_dir == tmp_path / "spool"
    assert (cfg.camera.width_px, cfg.camera.height_px, cfg.camera.fps) == (960, 960, 30.0)
    assert cfg.segment.duration_s == 60.0 and cfg.segment.codec == "libx264"
    assert cfg.upload.url == "http://127.0.0.1:9" and cfg.upload.token == "secret-token"
    assert cfg.disk.full_policy == "stop"


@pytest.mark.parametrize("body, key", [
    ('data_dir = "x"\n', "site"),
    ('site = "../etc"\ndata_dir = "x"\n', "site"),
    ('site = "A"\n', "data_dir"),
    ('site = "A"\ndata_dir = "x"\n[camera]\nsource = "webcam"\n', "camera.source"),
    ('site = "A"\ndata_dir = "x"\n[camera]\nfps = 0\n', "camera.fps"),
    ('site = "A"\ndata_dir = "x"\n[camera]\nwidth_px = 961\n', "camera.width_px"),
    ('site = "A"\ndata_dir = "x"\n[camera]\nsource = "file"\n', "camera.path"),
    ('site = "A"\ndata_dir = "x"\n[segment]\nduration_s = "60"\n', "segment.duration_s"),
    ('site = "A"\ndata_dir = "x"\n[segment]\nduraton_s = 60\n', "segment.duraton_s"),
    ('site = "A"\ndata_dir = "x"\n[disk]\nfull_policy = "panic"\n', "disk.full_policy"),
    ('site = "A"\ndata_dir = "x"\n[upload]\nurl = "ftp://x"\ntoken = "t"\n', "upload.url"),
    ('site = "A"\ndata_dir = "x"\n[upload]\nurl = "http://x"\n', "upload.token"),
    ('site = "A"\ndata_dir = "x"\n[upload]\ntoken_file = "missing"\n', "upload.token_file"),
    ('site = "A"\ndata_dir = "x"\n[location]\nlat_deg = 1\nlon_deg = 2\n', "location.alt_m"),
])
def test_errors_name_file_and_key(tmp_path, body, key):
    p = write(tmp_path, body)
    with pytest.raises(ConfigError) as ei:
        load_node_config(p)
    assert ei.value.key == key
    assert str(p) in str(ei.value)


def test_bad_toml_and_missing_file(tmp_path):
    with pytest.raises(ConfigError, match="valid TOML"):
        load_node_config(write(tmp_path, "site = \n"))
    with pytest.raises(ConfigError, match="nope.toml: expected an existing TOML file"):
        load_node_config(tmp_path / "nope.toml")


def test_cli_check_reports_config_error_without_traceback(tmp_path, capsys):
    from skyfix.cli import main

    p = write(tmp_path, 'site = "A"\ndata_dir = "x"\n[camera]\nsource = "webcam"\n')
    assert main(["node", "check", "--config", str(p)]) == 2
    err = capsys.readouterr().err
    assert "camera.source" in err and "Traceback" not in err
