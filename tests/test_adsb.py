"""ADS-B decoding (pyModeS) against published reference messages, hex and Beast readers."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from skyfix.adsb import FPM_MPS, FT_M, KT_MPS, read_adsb, to_trajectory_table
from skyfix.adsb._table import pressure_altitude_to_qnh_altitude
from skyfix.cli import main
from skyfix.errors import DataError, SkyfixError

DATA = Path(__file__).parent / "data" / "adsb"
REF = DATA / "reference_messages.txt"

pytest.importorskip("pyModeS")

# The 1090 MHz Riddle / pyModeS documentation worked examples
EVEN = "8D40621D58C382D690C8AC2863A7"
ODD = "8D40621D58C386435CC412692AD6"
VELOCITY = "8D485020994409940838175B284F"
IDENT = "8D4840D6202CC371C32CE0576098"


def test_reference_pair_global_cpr_position():
    df, rep = read_adsb(REF)
    assert rep.format == "hex"
    assert list(df["icao"]) == ["40621d"]
    row = df.iloc[0]
    assert row.lat_deg == pytest.approx(52.2572, abs=5e-5)
    assert row.lon_deg == pytest.approx(3.9194, abs=5e-5)
    assert row.alt_baro_m == pytest.approx(38000 * FT_M)
    assert row.alt_kind == "barometric"
    # the pair's position is the newer frame's (even, received at ...402)
    assert row.t_unix_s == pytest.approx(1457996402.0)


def test_reference_file_bad_lines_are_counted_not_raised():
    _, rep = read_adsb(REF)
    assert rep.n_bad == 4
    assert rep.bad["CRC check failed"] == 1
    assert rep.bad["message without a receive time"] == 1
    assert rep.bad["no 14- or 28-digit hex Mode-S message"] == 2
    assert any(w == "line 14" for w, _, _ in rep.bad_examples)


def test_reference_velocity_and_identification():
    from skyfix.adsb.modes import decode_frames

    fr = decode_frames([VELOCITY, IDENT], [0.0, 1.0])
    vel = fr[fr.kind == "velocity"].iloc[0]
    assert vel.icao == "485020"
    assert vel.groundspeed_mps == pytest.approx(159 * KT_MPS, abs=0.01)
    assert vel.track_deg == pytest.approx(182.88, abs=0.01)
    assert vel.vertical_rate_mps == pytest.approx(-832 * FPM_MPS, abs=1e-6)
    ident = fr[fr.kind == "ident"].iloc[0]
    assert (ident.icao, ident.callsign) == ("4840d6", "KLM1023")


def test_locally_referenced_single_frame(tmp_path):
    p = tmp_path / "one.txt"
    p.write_text(f"1457996402.5 {EVEN}\n")
    df, rep = read_adsb(p)
    assert df.empty and "could not be placed" in " ".join(rep.notes)
    df, _ = read_adsb(p, receiver=(52.258, 3.918))
    assert df.lat_deg.iloc[0] == pytest.approx(52.2572, abs=5e-5)
    assert df.lon_deg.iloc[0] == pytest.approx(3.9194, abs=5e-5)


def test_hex_line_styles(tmp_path):
    p = tmp_path / "styles.txt"
    p.write_text("timestamp,rawmsg\n"
                 f"{ODD},1457996400\n"
                 f"2016-03-14T23:00:02Z *{EVEN};\n")
    df, rep = read_adsb(p)
    assert rep.n_bad == 0
    assert df.lat_deg.iloc[0] == pytest.approx(52.2572, abs=5e-5)
    assert df.t_unix_s.iloc[0] == pytest.approx(1457996402.0)


def test_avr_mlat_counter(tmp_path):
    p = tmp_path / "avr.txt"
    c0 = 12_000_000 * 100  # 100 s of a 12 MHz counter
    p.write_text(f"@{c0:012X}{ODD};\n@{c0 + 6_000_000:012X}{EVEN};\n")
    df, rep = read_adsb(p)
    assert rep.time_reference == "relative"
    assert df.t_unix_s.iloc[0] == pytest.approx(100.5)
    df, rep = read_adsb(p, counter_t0_unix_s=1.7e9)
    assert rep.time_reference == "utc" and df.t_unix_s.iloc[0] == pytest.approx(1.7e9 + 100.5)


def test_beast_capture_real():
    df, rep = read_adsb(DATA / "sample_dump1090.bin")
    assert rep.format == "beast"
    assert rep.n_records == 239 and rep.n_bad == 0
    assert rep.time_reference == "relative"
    assert set(df.icao) == {"48520a"} and set(df.callsign) == {"TRA89M"}
    assert len(df) == 2  # two even/odd pairs
    assert np.allclose(df.lat_deg, 43.65, atol=0.02) and np.allclose(df.lon_deg, 1.23, atol=0.01)
    assert np.allclose(df.alt_baro_m, 38000 * FT_M)
    # geometric = baro + GNSS-baro difference of the velocity messages (250 ft)
    assert np.allclose(df.alt_geom_m, (38000 + 250) * FT_M)
    assert np.allclose(df.groundspeed_mps, 395 * KT_MPS, atol=0.01)
    assert (np.diff(df.t_unix_s) > 0).all() and df.t_unix_s.between(0, 60).all()
    df2, _ = read_adsb(DATA / "sample_dump1090.bin", counter_t0_unix_s=1.6e9,
                       alt_source="barometric")
    assert np.allclose(df2.t_unix_s - 1.6e9, df.t_unix_s)
    assert set(df2.alt_kind) == {"barometric"}


def test_beast_escapes_and_garbage(tmp_path):
    data = (DATA / "sample_dump1090.bin").read_bytes()
    # cut a frame in half and add garbage: the rest is still read, damage is counted
    broken = b"\x00\xffjunk" + data[:40] + data[47:] + b"\x1a\x33\x00"
    p = tmp_path / "broken.bin"
    p.write_bytes(broken)
    df, rep = read_adsb(p, format="beast")
    assert rep.n_bad >= 2
    assert len(df) >= 1
    # an escaped 0x1a inside a frame decodes as a single byte
    from skyfix.adsb._table import ReadReport
    from skyfix.adsb.modes import parse_beast

    frame = (b"\x1a\x32" + b"\x00\x00\x00\x00\x1a\x1a\x01" + b"\x10"
             + bytes.fromhex("5D3981E46DC8EB"))
    msgs, t, sig, _ = parse_beast(frame, ReadReport("x", "beast"))
    assert msgs == ["5D3981E46DC8EB"]
    assert t[0] == pytest.approx(((0x1A << 8) | 1) / 12e6) and sig[0] == 0x10


def test_without_pymodes_decoding_formats_say_how_to_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "pyModeS", None)
    with pytest.raises(SkyfixError, match=r"pip install 'skyfix\[adsb\]'"):
        read_adsb(REF)
    with pytest.raises(SkyfixError, match=r"skyfix\[adsb\]"):
        read_adsb(DATA / "sample_dump1090.bin")
    df, _ = read_adsb(DATA / "noisy_landing.json.gz")  # decoded data needs no decoder
    assert len(df) > 500


def test_import_does_not_load_pymodes():
    code = ("import sys, skyfix.adsb, skyfix.cli, skyfix.compare;"
            "skyfix.cli.build_parser();"
            f"skyfix.adsb.read_adsb(r'{DATA / 'brussels_ils.json.gz'}');"
            "assert 'pyModeS' not in sys.modules, 'pyModeS imported eagerly'")
    subprocess.run([sys.executable, "-c", code], check=True)


def test_qnh_conversion():
    assert pressure_altitude_to_qnh_altitude(1234.0, 1013.25) == pytest.approx(1234.0)
    # about 27.3 ft (8.3 m) per hPa near sea level
    assert pressure_altitude_to_qnh_altitude(0.0, 1023.25) == pytest.approx(83.2, abs=1.5)
    assert pressure_altitude_to_qnh_altitude(0.0, 1003.25) == pytest.approx(-83.9, abs=1.5)
    df, _ = read_adsb(REF, qnh_hpa=1003.25)
    assert df.alt_kind.iloc[0] == "qnh"
    # the same pressure difference spans fewer metres aloft (FL380: ~74 % of sea level)
    assert 50 < df.alt_baro_m.iloc[0] - df.alt_m.iloc[0] < 80


def test_to_trajectory_table():
    df, _ = read_adsb(DATA / "noisy_landing.json.gz")
    tr = to_trajectory_table(df)
    assert list(tr.columns) == ["t_unix_s", "lat_deg", "lon_deg", "alt_m"]
    assert (np.diff(tr.t_unix_s) > 0).all() and np.isfinite(tr.to_numpy()).all()
    assert tr.attrs["icao"] == "3c664e"
    with pytest.raises(DataError):
        to_trajectory_table(df.iloc[:0])


def test_cli_adsb(tmp_path, capsys):
    out = tmp_path / "adsb.csv"
    assert main(["adsb", str(DATA / "sample_dump1090.bin"), "-o", str(out), "--t0",
                 "1600000000"]) == 0
    assert "format beast" in capsys.readouterr().out
    back, rep = read_adsb(out)
    assert rep.format == "skyfix" and len(back) == 2
    assert back.t_unix_s.min() > 1.6e9
    tr = tmp_path / "path.csv"
    assert main(["adsb", str(DATA / "noisy_landing.json.gz"), "-o", str(out),
                 "--trajectory", str(tr)]) == 0
    paths = pytest.importorskip("skyfix.simulate.paths")
    sim = paths.read_trajectory_table(tr)  # what the simulator reads
    assert len(sim) > 500 and list(sim.columns) == ["t_unix_s", "lat_deg", "lon_deg", "alt_m"]
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    assert main(["adsb", str(bad), "-o", str(tmp_path / "x.csv")]) == 2
    assert "bad.json" in capsys.readouterr().err
    other = tmp_path / "notes.txt"
    other.write_text("lat,lon\n1,2\n")
    with pytest.raises(DataError, match="not a recognised ADS-B format"):
        read_adsb(other)
    assert main(["adsb", str(REF), "-o", str(tmp_path / "y.csv"), "--from",
                 "2030-01-01"]) == 1  # nothing left: warn, non-zero
