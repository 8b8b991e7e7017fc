"""ADS-B readers that need no decoder: real recordings and files derived from them."""

from __future__ import annotations

import gzip
import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from skyfix.adsb import FPM_MPS, FT_M, KT_MPS, detect_format, read_adsb, write_adsb_csv
from skyfix.errors import ConfigError, DataError

DATA = Path(__file__).parent / "data" / "adsb"
TRACE = DATA / "trace_full_ac671b.json.gz"
NOISY = DATA / "noisy_landing.json.gz"
BRUSSELS = DATA / "brussels_ils.json.gz"


def _dist_km(lat, lon, lat0, lon0):
    return 6371.0 * np.hypot(np.radians(lat - lat0), np.radians(lon - lon0) * np.cos(
        np.radians(lat0)))


@pytest.fixture(scope="module")
def trace():
    return read_adsb(TRACE)


def test_trace_real(trace):
    df, rep = trace
    assert rep.format == "trace" and rep.n_records == 2500 and rep.n_bad == 0
    assert set(df.icao) == {"ac671b"}
    assert {"DAL1812", "DAL2418", "DAL1615", "DAL2927"} == set(df.callsign)
    assert len(df) > 2300 and (np.diff(df.t_unix_s) > 0).all()
    # ends landing at Denver runway 26: threshold about 1615 m MSL, geoid about -17 m
    last = df[df.alt_kind == "geometric"].iloc[-1]
    assert _dist_km(last.lat_deg, last.lon_deg, 39.86, -104.67) < 10
    assert 1550 < last.alt_m < 1700
    # both altitudes kept apart; geometric preferred; ground rows have no altitude
    assert rep.alt_kinds["geometric"] > 2000
    g = df[df.alt_kind == "ground"]
    assert len(g) > 100 and g.alt_m.isna().all()
    both = df.dropna(subset=["alt_baro_m", "alt_geom_m"])
    assert (both.alt_m == both.alt_geom_m).all()
    assert np.nanmax(df.alt_m) < 12500 and np.nanmax(df.groundspeed_mps) < 300
    # kt -> m/s at the boundary: first row 482.0 kt in the file
    raw = json.loads(gzip.decompress(TRACE.read_bytes()))
    r1 = raw["trace"][1]
    row = df[np.abs(df.t_unix_s - (raw["timestamp"] + r1[0])) < 1e-3].iloc[0]
    assert row.groundspeed_mps == pytest.approx(r1[4] * KT_MPS)
    assert row.alt_baro_m == pytest.approx(r1[3] * FT_M)
    assert row.alt_geom_m == pytest.approx(r1[10] * FT_M)
    assert row.vertical_rate_mps == pytest.approx(r1[11] * FPM_MPS)


def test_selection(trace):
    full, _ = trace
    t_mid = full.t_unix_s.median()
    df, rep = read_adsb(TRACE, callsign="dal2927", t_to=t_mid + 1e6)
    assert set(df.callsign) == {"DAL2927"} and rep.n_selected_out == len(full) - len(df)
    df, _ = read_adsb(TRACE, t_from=t_mid, t_to=t_mid + 3600)
    assert df.t_unix_s.between(t_mid, t_mid + 3600).all() and len(df) > 10
    df, _ = read_adsb(TRACE, icao="AC671B")
    assert len(df) == len(full)
    df, _ = read_adsb(TRACE, icao=["abcdef"])
    assert df.empty
    with pytest.raises(ConfigError):
        read_adsb(TRACE, format="nonsense")
    with pytest.raises(ConfigError):
        read_adsb(TRACE, qnh_hpa=13.0)


def test_opensky_records_noisy_landing():
    df, rep = read_adsb(NOISY)
    assert rep.format == "opensky_json" and rep.n_records == 848
    assert set(df.callsign) == {"DLH4TR"} and set(df.icao) == {"3c664e"}
    # 1 Hz records repeat stale positions: the position time is last_position, once
    assert rep.n_stale > 100 and len(df) == 848 - rep.n_stale
    assert not df.duplicated(["lat_deg", "lon_deg"]).any()
    last = df.iloc[-1]
    assert _dist_km(last.lat_deg, last.lon_deg, 47.458, 8.548) < 10  # Zurich
    assert last.alt_kind == "geometric"
    assert last.alt_m == pytest.approx(1575 * FT_M)  # LSZH ~432 m MSL + ~48 m geoid
    assert last.alt_baro_m == pytest.approx(1675 * FT_M)
    assert last.t_unix_s == pytest.approx(1573495798.282)


def test_opensky_records_brussels_barometric_only():
    df, rep = read_adsb(BRUSSELS)
    assert len(df) == 1905 and rep.alt_kinds == {"barometric": 1905}
    assert set(df.callsign) == {"CALIBRA"}
    assert _dist_km(df.lat_deg, df.lon_deg, 50.901, 4.484).max() < 40
    assert df.alt_m.min() == 0.0 and df.alt_m.max() < 1500
    assert df.track_deg.between(0, 360).all()  # -9 in the file -> 351
    assert any("pressure altitudes" in n for n in rep.notes)
    q, _ = read_adsb(BRUSSELS, qnh_hpa=1020.0)
    assert set(q.alt_kind) == {"qnh"}
    assert np.allclose(q.alt_m - df.alt_m, 55.7, atol=2.5)  # ~8.3 m/hPa near the ground


def test_sbs_local_time_and_bad_lines(tmp_path, trace):
    full, _ = trace
    part = full[full.alt_baro_m.notna()].iloc[:120]
    lines = ["garbage line", "MSG,3,1,1,ZZZZZZ,1,2025/02/05,10:00:00.000,,,,1000,,,45,-93,,"]
    for k, r in enumerate(part.itertuples()):
        loc = pd.Timestamp(r.t_unix_s + 2 * 3600, unit="s")
        d, t = loc.strftime("%Y/%m/%d"), loc.strftime("%H:%M:%S.%f")[:-3]
        tv = pd.Timestamp(r.t_unix_s + 2 * 3600 + 0.2, unit="s")
        if k == 0:
            lines.append(f"MSG,1,1,1,AC671B,1,{d},{t},{d},{t},{r.callsign},,,,,,,,0,0,0,0")
        lines.append(f"MSG,3,1,1,AC671B,1,{d},{t},{d},{t},,{round(r.alt_baro_m / FT_M)},,,"
                     f"{r.lat_deg:.6f},{r.lon_deg:.6f},,,0,0,0,0")
        lines.append(f"MSG,4,1,1,AC671B,1,{tv:%Y/%m/%d},{tv:%H:%M:%S.%f}"[:-3]
                     + f",,,,,{r.groundspeed_mps / KT_MPS:.0f},{r.track_deg:.1f},,,"
                     f"{r.vertical_rate_mps / FPM_MPS:.0f},,0,0,0,0")
    lines += ["MSG,3,1,1,AC671B", "MSG,3,1,1,AC671B,1,2025/13/45,xx,,,,1000,,,45.0,-93.0,,,,,,",
              "AIR,,333,,AC671B,,,,,,,,,,,,,,,,,",
              'MSG,1,1,1,AC671B,1,2025/02/05,10:00:00.000,,,"BAD,,,,,,,,,,,,']
    p = tmp_path / "feed.sbs"
    p.write_text("\n".join(lines) + "\n")
    assert detect_format(p) == "sbs"
    df, rep = read_adsb(p, sbs_utc_offset_h=2)
    assert rep.n_bad == 4, rep.bad_examples  # the quoted callsign line is read, harmless
    assert len(df) == len(part)
    assert np.allclose(df.t_unix_s, part.t_unix_s, atol=1e-3)
    assert np.allclose(df.lat_deg, part.lat_deg, atol=1e-6)
    assert np.allclose(df.alt_baro_m, part.alt_baro_m, atol=0.5 * FT_M)
    known = part.groundspeed_mps.notna().to_numpy()  # others: nearest velocity within 10 s
    assert np.allclose(df.groundspeed_mps[known], part.groundspeed_mps[known],
                       atol=0.6 * KT_MPS)
    assert df.groundspeed_mps.notna().sum() > known.sum()
    assert set(df.callsign) == {part.callsign.iloc[0]} and set(df.alt_kind) == {"barometric"}
    df0, _ = read_adsb(p)  # without the offset: two hours late
    assert np.allclose(df0.t_unix_s - df.t_unix_s, 7200.0)


def test_aircraft_json_history_folder(tmp_path, trace):
    full, _ = trace
    part = full[full.alt_baro_m.notna() & full.alt_geom_m.notna()].iloc[:30]
    folder = tmp_path / "history"
    folder.mkdir()
    # two snapshots per position (it is shown again, older, in the next one)
    for k, r in enumerate(part.itertuples()):
        for j, lag in enumerate((0.5, 1.5)):
            now = r.t_unix_s + lag
            acs = [{"hex": "ac671b", "flight": r.callsign + " ", "lat": r.lat_deg,
                    "lon": r.lon_deg, "alt_baro": r.alt_baro_m / FT_M,
                    "alt_geom": r.alt_geom_m / FT_M, "gs": r.groundspeed_mps / KT_MPS,
                    "track": r.track_deg, "seen_pos": lag, "seen": 0.1},
                   {"hex": "4840d6", "seen": 1.0},  # no position: normal
                   {"flight": "NOHEX"},  # bad
                   {"hex": "abcdef", "lat": 1.0, "lon": 2.0, "seen_pos": 75.0}]  # stale
            (folder / f"history_{2 * k + j}.json").write_text(
                json.dumps({"now": now, "aircraft": acs}))
    (folder / "history_99.json").write_text("{broken")
    df, rep = read_adsb(folder)
    assert rep.format == "aircraft_json"
    assert len(df) == 30 and set(df.icao) == {"ac671b"}
    assert np.allclose(df.t_unix_s, part.t_unix_s, atol=1e-6)
    assert np.allclose(df.alt_m, part.alt_geom_m) and set(df.alt_kind) == {"geometric"}
    assert rep.bad["aircraft entry without a 'hex' address"] == 60
    assert any("not valid JSON" in k for k in rep.bad)
    assert rep.n_stale >= 60 + 30
    one, _ = read_adsb(folder / "history_0.json")
    assert len(one) == 1


def test_opensky_state_vector_csv(tmp_path):
    ref, _ = read_adsb(NOISY)
    recs = json.loads(gzip.decompress(NOISY.read_bytes()))
    lines = ["time,icao24,lat,lon,velocity,heading,vertrate,callsign,onground,alert,spi,"
             "squawk,baroaltitude,geoaltitude,lastposupdate,lastcontact"]
    for r in recs:
        lines.append(f"{r['timestamp'] // 1000},{r['icao24']},{r['latitude']},"
                     f"{r['longitude']},{r['groundspeed'] * KT_MPS},{r['track']},"
                     f"{r['vertical_rate'] * FPM_MPS},{r['callsign']},False,False,False,,"
                     f"{r['altitude'] * FT_M},"
                     f"{'' if r.get('geoaltitude') is None else r['geoaltitude'] * FT_M},"
                     f"{r['last_position'] / 1000},{r['timestamp'] / 1000}")
    lines.insert(5, "1,2,3")
    p = tmp_path / "states.csv"
    p.write_text("\n".join(lines) + "\n")
    assert detect_format(p) == "opensky_csv"
    df, rep = read_adsb(p)
    assert rep.n_bad == 1
    assert len(df) == len(ref)
    for c in ("t_unix_s", "lat_deg", "lon_deg", "alt_m", "groundspeed_mps", "track_deg"):
        assert np.allclose(df[c], ref[c], atol=1e-6), c


def test_opensky_rest_states_and_json_lines(tmp_path):
    doc = {"time": 1700000000, "states": [
        ["3c664e", "DLH4TR  ", "Germany", 1699999999, 1700000000, 8.5, 47.5, 1000.0, False,
         70.0, 135.0, -3.0, None, 1050.0, "1000", False, 0],
        ["3c664f", None, "Germany", None, 1700000000, None, None, None, False, None, None,
         None, None, None, None, False, 0],
        "bad"]}
    p = tmp_path / "states.json"
    p.write_text(json.dumps(doc))
    df, rep = read_adsb(p)
    assert len(df) == 1 and rep.n_bad == 1
    r = df.iloc[0]
    assert (r.t_unix_s, r.alt_m, r.alt_kind, r.alt_baro_m) == (1699999999, 1050.0,
                                                                "geometric", 1000.0)
    recs = json.loads(gzip.decompress(BRUSSELS.read_bytes()))[:50]
    jl = tmp_path / "recs.jsonl"
    jl.write_text("\n".join(json.dumps(x) for x in recs) + "\n{oops\n")
    df, rep = read_adsb(jl, format="opensky_json")
    assert len(df) == 50 and rep.n_bad == 1


def test_normalized_csv_round_trip(tmp_path, trace):
    df, _ = trace
    p = write_adsb_csv(df, tmp_path / "adsb.csv")
    back, rep = read_adsb(p)
    assert rep.format == "skyfix" and len(back) == len(df)
    assert (back.alt_kind == df.alt_kind).all()
    assert np.allclose(back.t_unix_s, df.t_unix_s, atol=1e-6)
    assert np.allclose(back.alt_m, df.alt_m, equal_nan=True)


def test_not_adsb_files(tmp_path):
    p = tmp_path / "x.json"
    p.write_text("[1, 2, ")
    with pytest.raises(DataError, match="x.json"):
        read_adsb(p)
    with pytest.raises(FileNotFoundError):
        read_adsb(tmp_path / "missing.json")
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(DataError, match="no aircraft.json"):
        read_adsb(empty)


@pytest.mark.parametrize("name", ["trace_full_ac671b.json.gz", "noisy_landing.json.gz",
                                  "sample_dump1090.bin", "reference_messages.txt"])
def test_corrupted_files_never_crash(tmp_path, name):
    """Random byte damage gives counted bad records (or a clear DataError), no traceback."""
    pytest.importorskip("pyModeS")
    raw = (DATA / name).read_bytes()
    if raw[:2] == b"\x1f\x8b":
        raw = gzip.decompress(raw)
    rng = np.random.default_rng(42)
    fmt = detect_format(DATA / name)
    for trial in range(4):
        b = bytearray(raw)
        for k in rng.integers(0, len(b), max(3, len(b) // 500)):
            b[k] = int(rng.integers(0, 256))
        p = tmp_path / f"bad{trial}"
        p.write_bytes(bytes(b))
        try:
            df, rep = read_adsb(p, format=fmt)
        except DataError:
            continue  # e.g. the JSON document itself no longer parses: named, clear
        assert set(df.columns) >= {"t_unix_s", "lat_deg", "alt_kind"}
        assert df.lat_deg.between(-90, 90).all() and df.lon_deg.between(-180, 180).all()
        assert rep.n_rows == len(df)


def test_trace_with_junk_values(tmp_path):
    doc = json.loads(gzip.decompress(TRACE.read_bytes()))
    rng = np.random.default_rng(1)
    junk = ["x", None, [], {}, True, -1e309, "ground"]
    rows = doc["trace"]
    for k in rng.integers(0, len(rows), 300):
        j = int(rng.integers(0, len(rows[k])))
        rows[k][j] = junk[int(rng.integers(0, len(junk)))]
    rows[5] = "not a row"
    rows[6] = [1.0, 2.0]
    p = tmp_path / "trace.json"
    p.write_text(json.dumps(doc))
    df, rep = read_adsb(p)
    assert rep.n_bad >= 2 and len(df) > 2000
    assert np.isfinite(df.t_unix_s).all() and df.lat_deg.between(-90, 90).all()


def test_records_and_snapshots_with_junk_values(tmp_path):
    recs = json.loads(gzip.decompress(NOISY.read_bytes()))
    rng = np.random.default_rng(2)
    junk = ["x", None, [], {}, True, float("inf"), "1e999", -5]
    keys = sorted(recs[0])
    for k in rng.integers(0, len(recs), 400):
        recs[k][keys[int(rng.integers(0, len(keys)))]] = junk[int(rng.integers(0, len(junk)))]
    recs[3] = "nope"
    p = tmp_path / "recs.json"
    p.write_text(json.dumps(recs))
    df, rep = read_adsb(p)
    assert rep.n_bad >= 1 and len(df) > 400
    assert np.isfinite(df.t_unix_s).all() and df.icao.str.fullmatch("[0-9a-f]{6}").all()
    snap = {"now": 1.7e9, "aircraft": [
        {"hex": "abc123", "lat": "x", "lon": 8.0}, {"hex": "abc124", "lat": 47.0, "lon": 8.0,
                                                   "seen_pos": float("-inf")},
        {"hex": 5}, {"hex": "zzzzzz", "lat": 47.0, "lon": 8.0},
        {"hex": "abc125", "lat": 47.0, "lon": 8.0, "alt_baro": "ground", "gs": "fast"}]}
    q = tmp_path / "aircraft.json"
    q.write_text(json.dumps(snap))
    df, rep = read_adsb(q)
    assert list(df.icao) == ["abc125"] and df.alt_kind.iloc[0] == "ground"
    assert rep.n_bad == 3  # no hex, bad hex, no usable time
