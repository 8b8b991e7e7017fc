"""The shared trajectory table and its writers."""

import json
import xml.etree.ElementTree as ET

import numpy as np
import pandas as pd
import pytest

from skyfix.errors import DataError
from skyfix.frames import Geodetic, Runway, geodetic_to_enu
from skyfix.trajectory import (TRAJECTORY_COLUMNS, make_trajectory, read_trajectory_csv,
                               write_trajectory_csv, write_trajectory_geojson,
                               write_trajectory_kml)

ORIGIN = Geodetic(35.4546, 139.4500, 45.0)


def sample():
    t = 1.65e9 + np.arange(20) * 0.1
    p = np.column_stack([np.zeros(20), 500 - 7 * np.arange(20), 30 + 0.4 * np.arange(20)])
    return make_trajectory(np.repeat([1, 2], 10), t, p, np.full(20, 0.8), np.full(20, 2), ORIGIN,
                           runway=Runway((0.0, -150.0, 0.0), 190.0), ve_mps=np.zeros(20),
                           vn_mps=np.full(20, -70.0), vu_mps=np.full(20, 4.0))


def test_csv_round_trip_and_geodetic_columns(tmp_path):
    df = sample()
    back = read_trajectory_csv(write_trajectory_csv(df, tmp_path / "trajectory.csv"))
    assert list(back.columns[:10]) == list(TRAJECTORY_COLUMNS)
    np.testing.assert_allclose(back.north_m, df.north_m, atol=1e-6)
    enu = geodetic_to_enu(back.lat_deg, back.lon_deg, back.alt_m, ORIGIN)
    np.testing.assert_allclose(enu, back[["east_m", "north_m", "up_m"]].to_numpy(), atol=1e-3)
    # runway heading 190: x points south-ish, so a point north of the runway origin is at x < 0
    assert np.all(back.x_rwy_m < 0)
    np.testing.assert_allclose(back.z_rwy_m, back.up_m, atol=1e-6)


def test_missing_or_nan_columns_are_errors(tmp_path):
    df = sample().drop(columns=["sigma_m"])
    p = tmp_path / "t.csv"
    df.to_csv(p, index=False)
    with pytest.raises(DataError, match="missing columns \\['sigma_m'\\]"):
        read_trajectory_csv(p)
    df = sample()
    df.loc[3, "up_m"] = np.nan
    df.to_csv(p, index=False)
    with pytest.raises(DataError, match="line 5"):
        read_trajectory_csv(p)


def test_geojson_and_kml(tmp_path):
    df = sample()
    gj = json.loads(write_trajectory_geojson(df, tmp_path / "t.geojson").read_text())
    assert [f["properties"]["track_id"] for f in gj["features"]] == [1, 2]
    c = np.array(gj["features"][0]["geometry"]["coordinates"])
    np.testing.assert_allclose(c[:, 1], df.lat_deg[:10], atol=1e-8)
    root = ET.parse(write_trajectory_kml(df, tmp_path / "t.kml")).getroot()
    ns = {"k": "http://www.opengis.net/kml/2.2"}
    coords = root.findall(".//k:coordinates", ns)
    assert len(coords) == 2
    first = coords[0].text.split()[0].split(",")
    assert abs(float(first[1]) - df.lat_deg[0]) < 1e-7
