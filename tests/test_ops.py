"""Tests of skyfix.ops: operations judged from simulated days, ADS-B matching, summaries."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from skyfix.frames import Geodetic, Runway, enu_to_geodetic, geodetic_to_enu, runway_to_enu
from skyfix.ops import ClassifyParams, RunwayGeometry, classify_flight, runway_designator
from skyfix.ops.adsb_match import read_adsb_table
from skyfix.ops.survey import SurveyRunway, find_trajectories, survey_flights, summaries
from skyfix.ops.synthetic import (
    arrival, camera_view, departure, hover, overflight, reverse, touch_and_go,
)
from skyfix.trajectory import make_trajectory, write_trajectory_csv

ORIGIN = Geodetic(47.40, 8.55, 420.0)           # survey origin
RWY = SurveyRunway(Geodetic(47.405, 8.56, 425.0), 63.0, 2500.0, "centre", "06/24")
DAY0 = 1_780_000_000.0 - (1_780_000_000.0 % 86400)  # a UTC midnight

# (hour, kind, reciprocal direction, seen by ADS-B)
DAY_PLAN = [
    [(6.2, "arrival", False, True), (6.7, "departure", False, True),
     (7.1, "touch-and-go", False, False), (7.6, "touch-and-go", False, False),
     (8.3, "overflight", False, False), (9.0, "hovering helicopter", False, False),
     (9.4, "arrival", False, True), (10.2, "departure", True, True),
     (11.5, "overflight-aligned", True, True), (13.0, "arrival", True, False)],
    [(6.1, "departure", True, True), (6.5, "arrival", True, True),
     (7.2, "touch-and-go", True, False), (8.8, "hovering helicopter", True, False),
     (9.9, "overflight", True, True), (10.4, "arrival", False, False),
     (12.3, "departure", False, False), (14.8, "overflight", False, True),
     (15.1, "arrival-noroll", True, True)],
]


def _flight(kind: str, rev: bool, seed: int):
    path = {"arrival": arrival(), "arrival-noroll": arrival(roll=False, glide_deg=3.5),
            "departure": departure(climb_deg=6.0 + seed % 3),
            "touch-and-go": touch_and_go(), "overflight": overflight(50.0 + 10 * (seed % 4),
                                                                       350.0 + 20 * seed),
            "overflight-aligned": overflight(0.0, 450.0, offset_m=100.0),
            "hovering helicopter": hover(seed=seed)}[kind]
    return reverse(path) if rev else path


def _to_geodetic(p_rwy):
    enu_rwy = runway_to_enu(p_rwy, Runway((0.0, 0.0, 0.0), RWY.heading_deg))
    return enu_to_geodetic(enu_rwy, RWY.point)


def _simulate(tmp_path):
    rng = np.random.default_rng(11)
    truth, adsb_rows, runs = [], [], []
    for day, plan in enumerate(DAY_PLAN):
        frames = []
        for i, (hour, kind, rev, seen) in enumerate(plan):
            t_full, p_full = _flight(kind, rev, seed=10 * day + i)
            t0 = DAY0 + day * 86400 + hour * 3600
            t, p = camera_view((t_full, p_full))
            p = p + rng.normal(0, 3.0, p.shape)
            lat, lon, alt = _to_geodetic(p)
            enu = geodetic_to_enu(lat, lon, alt, ORIGIN)
            tid = i + 1
            frames.append(make_trajectory(np.full(len(t), tid), t0 + t, enu,
                                          np.full(len(t), 4.0), np.full(len(t), 2), ORIGIN))
            op = {"overflight-aligned": "overflight", "arrival-noroll": "arrival"}.get(kind, kind)
            direction = "" if op in ("overflight", "hovering helicopter") else \
                runway_designator(RWY.heading_deg + (180.0 if rev else 0.0))
            truth.append({"flight_id": f"day{day}/{tid}", "operation": op,
                          "runway_direction": direction, "seen": seen, "day": day,
                          "icao": f"4b{day:01d}{i:03d}" if seen else ""})
            if seen:  # ADS-B: 1 Hz from the whole flight, 25 ft steps, baro-vs-WGS84 bias
                sel = np.arange(0, len(t_full), 2)
                la, lo, al = _to_geodetic(p_full[sel] + rng.normal(0, 8.0, (len(sel), 3)))
                al = np.round((al - 30.0) / 7.62) * 7.62
                adsb_rows.append(pd.DataFrame({
                    "t_unix_s": t0 + t_full[sel], "icao": f"4B{day:01d}{i:03d}",
                    "callsign": f"TST{day}{i:02d}", "lat_deg": la, "lon_deg": lo, "alt_m": al}))
        d = tmp_path / f"day{day}"
        d.mkdir()
        write_trajectory_csv(pd.concat(frames, ignore_index=True), d / "trajectory.csv")
        runs.append(d)
    # distractors: an aircraft 4 km away during an unseen touch-and-go, and one on the
    # same path as an unseen arrival but an hour later
    t_full, p_full = touch_and_go()
    la, lo, al = _to_geodetic(p_full + [0.0, 4000.0, 0.0])
    adsb_rows.append(pd.DataFrame({"t_unix_s": DAY0 + 7.1 * 3600 + t_full, "icao": "aaaaaa",
                                   "callsign": "FAR1", "lat_deg": la, "lon_deg": lo,
                                   "alt_m": al}))
    t_full, p_full = reverse(arrival())
    la, lo, al = _to_geodetic(p_full)
    adsb_rows.append(pd.DataFrame({"t_unix_s": DAY0 + 14.0 * 3600 + t_full, "icao": "bbbbbb",
                                   "callsign": "LATE1", "lat_deg": la, "lon_deg": lo,
                                   "alt_m": al}))
    adsb = pd.concat(adsb_rows, ignore_index=True).sample(frac=1.0, random_state=3)
    adsb.to_csv(tmp_path / "adsb.csv", index=False)
    return runs, pd.DataFrame(truth)


@pytest.fixture(scope="module")
def simulated(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("ops")
    runs, truth = _simulate(tmp)
    return tmp, runs, truth


def test_simulated_days_classified_and_counted_exactly(simulated):
    tmp, runs, truth = simulated
    adsb = read_adsb_table(tmp / "adsb.csv")
    flights, _ = survey_flights(find_trajectories(runs), RWY, adsb)
    m = flights.merge(truth, on="flight_id", suffixes=("", "_true"))
    assert len(m) == len(truth) == len(flights)
    wrong = m[(m.operation != m.operation_true)
              | (m.runway_direction != m.runway_direction_true)]
    assert wrong.empty, wrong[["flight_id", "operation", "operation_true", "runway_direction",
                               "runway_direction_true", "reason"]].to_string()
    # ADS-B: exactly the flights it missed, each matched to its own aircraft
    assert set(m.flight_id[~m.adsb_seen]) == set(truth.flight_id[~truth.seen])
    seen = m[m.adsb_seen]
    assert (seen.adsb_icao == seen.icao).all()
    assert (seen.adsb_horizontal_m < 50).all()
    # lowest heights and speeds are physical
    hov = m[m.operation == "hovering helicopter"]
    assert (hov.track_class == "rotorcraft").all() and (hov.hover_s > 30).all()
    tg = m[m.operation == "touch-and-go"]
    assert (tg.lowest_height_m.abs() < 15).all()
    dep = m[m.operation == "departure"]
    assert dep.median_speed_mps.between(60, 90).all()
    # counts per day and direction
    sums = summaries(flights)
    daily = sums["daily"].set_index("date")
    want = truth.groupby(["day", "operation"]).size().unstack(fill_value=0)
    for day, row in want.iterrows():
        date = pd.Timestamp(DAY0 + day * 86400, unit="s").strftime("%Y-%m-%d")
        for op, n in row.items():
            assert daily.loc[date, op] == n, (date, op)
        assert daily.loc[date, "adsb_missed"] == int((~truth[truth.day == day].seen).sum())
    by_dir = sums["direction"].set_index("runway_direction")
    assert by_dir.loc["06", "arrival"] == 3 and by_dir.loc["24", "arrival"] == 3
    assert by_dir.loc["06", "touch-and-go"] == 2 and by_dir.loc["24", "touch-and-go"] == 1
    assert by_dir.loc["none", "total"] == 6  # 4 overflights, 2 hovering helicopters
    hod = sums["hour_of_day"].set_index("hour")
    assert hod.loc[6, "total"] == 4 and hod.loc[7, "total"] == 3
    assert sums["hourly"].total.sum() == len(truth)


def test_survey_cli_writes_tables_and_plots(simulated, tmp_path, capsys):
    from skyfix.cli import main
    tmp, runs, truth = simulated
    survey = tmp_path / "survey.toml"
    survey.write_text('name = "x"\n[origin]\nlat_deg = 47.4\nlon_deg = 8.55\nalt_m = 420.0\n'
                      f"[runway]\nlat_deg = {RWY.point.lat_deg}\nlon_deg = {RWY.point.lon_deg}\n"
                      f'alt_m = {RWY.point.alt_m}\nheading_deg = 63.0\nname = "06/24"\n'
                      "length_m = 2500.0\n")
    out = tmp_path / "out"
    rc = main(["survey", *map(str, runs), "--runway", str(survey), "--adsb",
               str(tmp / "adsb.csv"), "--timezone", "Europe/Zurich", "-o", str(out)])
    assert rc == 0
    flights = pd.read_csv(out / "flights.csv")
    assert len(flights) == len(truth)
    assert (~flights.adsb_seen).sum() == (~truth.seen).sum()
    for name in ("summary_hourly.csv", "summary_daily.csv", "summary_hour_of_day.csv",
                 "summary_direction.csv"):
        assert pd.read_csv(out / name).total.sum() == len(truth)
    for name in ("ops_daily.png", "ops_hour_of_day.png", "ops_hourly.png", "ops_direction.png",
                 "ops_tracks.png"):
        assert (out / name).stat().st_size > 5000
    # local time: 06:xx UTC is 07:xx or 08:xx in Zurich
    hod = pd.read_csv(out / "summary_hour_of_day.csv")
    assert 6 not in set(hod.hour)
    # the runway as LAT,LON,ALT,HEADING gives the same answer
    out2 = tmp_path / "out2"
    assert main(["survey", str(runs[0]), "--runway",
                 f"{RWY.point.lat_deg},{RWY.point.lon_deg},{RWY.point.alt_m},63", "-o",
                 str(out2)]) == 0
    f2 = pd.read_csv(out2 / "flights.csv")
    assert list(f2.operation) == list(flights[flights.run == "day0"].operation)


def test_survey_cli_errors(simulated, tmp_path, capsys):
    from skyfix.cli import main
    _, runs, _ = simulated
    assert main(["survey", str(tmp_path / "nope"), "--runway", "1,2,3,4", "-o",
                 str(tmp_path / "o")]) == 2
    assert "trajectory.csv" in capsys.readouterr().err
    bad = tmp_path / "s.toml"
    bad.write_text("[runway]\nlat_deg = 47.4\nlon_deg = 8.5\nalt_m = 400\n")
    assert main(["survey", str(runs[0]), "--runway", str(bad), "-o", str(tmp_path / "o")]) == 2
    assert "runway.heading_deg" in capsys.readouterr().err
    assert main(["survey", str(runs[0]), "-o", str(tmp_path / "o")]) == 2
    assert "--runway" in capsys.readouterr().err
    adsb = tmp_path / "a.csv"
    pd.DataFrame({"t_unix_s": [1.0], "icao": ["x"]}).to_csv(adsb, index=False)
    assert main(["survey", str(runs[0]), "--runway", "47.4,8.5,400,63", "--adsb", str(adsb),
                 "-o", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "a.csv" in err and "ADS-B" in err


def test_classify_edge_cases():
    g = RunwayGeometry(90.0, -1000, 1000)
    t = np.arange(0, 2, 0.5)
    assert classify_flight(t, np.zeros((4, 3)), g).operation == "unknown"
    # a go-around: down to 80 m over the runway, then climbs
    x = np.linspace(-3000, 3000, 121)
    z = np.where(x < 0, 80 + np.tan(np.radians(3)) * -x, 80 + np.tan(np.radians(5)) * x)
    s = classify_flight(x / 60.0, np.column_stack([x, np.zeros_like(x), z]), g)
    assert s.operation == "low approach" and s.runway_direction == "09"
    # a level pass far to the side of the runway at 60 m is not a runway operation
    s = classify_flight(x / 60.0, np.column_stack([x, np.full_like(x, 2000.0),
                                                   np.full_like(x, 60.0)]), g)
    assert s.operation == "overflight"
    # a descent that ends high and far from the runway is not an arrival
    zd = 900 - 0.05 * (x + 3000)
    s = classify_flight(x / 60.0, np.column_stack([x, np.zeros_like(x), zd]), g,
                        ClassifyParams(extrapolate_m=2000.0))
    assert s.operation == "overflight"
    assert runway_designator(4.0) == "36" and runway_designator(243.0) == "24"


def test_track_fragments_of_one_flight_are_merged(tmp_path):
    """A touch-and-go whose track was lost for 6 s over the runway is one flight, not an
    arrival plus a departure; a departure a minute later stays separate."""
    t, p = camera_view(touch_and_go())
    cut = np.searchsorted(t, t[len(t) // 2])
    gap = (t > t[cut]) & (t < t[cut] + 6.0)
    keep = ~gap
    ids = np.where(t[keep] <= t[cut], 7, 9)
    t2, p2 = camera_view(departure())
    tt = np.concatenate([t[keep], t2 + t[-1] + 60.0])
    pp = np.vstack([p[keep], p2])
    ids = np.concatenate([ids, np.full(len(t2), 4)])
    lat, lon, alt = _to_geodetic(pp)
    enu = geodetic_to_enu(lat, lon, alt, ORIGIN)
    d = tmp_path / "run"
    d.mkdir()
    write_trajectory_csv(make_trajectory(ids, DAY0 + tt, enu, np.full(len(tt), 3.0),
                                         np.full(len(tt), 2), ORIGIN), d / "trajectory.csv")
    flights, _ = survey_flights(find_trajectories([d]), RWY)
    assert list(flights.operation) == ["touch-and-go", "departure"]
    assert list(flights.track_id) == ["7+9", "4"]
    split, _ = survey_flights(find_trajectories([d]), RWY, merge_gap_s=0)
    assert len(split) == 3


def test_adsb_in_a_receiver_format_is_read(simulated, tmp_path):
    """An SBS-1 (BaseStation) log goes through skyfix.adsb's reader and matches too."""
    tmp, runs, truth = simulated
    adsb = pd.read_csv(tmp / "adsb.csv", dtype={"icao": str})
    one = adsb[adsb.icao == "4B0000"].sort_values("t_unix_s")
    lines = []
    for _, r in one.iterrows():
        ts = pd.Timestamp(r.t_unix_s, unit="s", tz="UTC")
        d, tm = ts.strftime("%Y/%m/%d"), ts.strftime("%H:%M:%S.%f")[:-3]
        lines.append(f"MSG,1,1,1,{r.icao},1,{d},{tm},{d},{tm},{r.callsign},,,,,,,,,,,")
        lines.append(f"MSG,3,1,1,{r.icao},1,{d},{tm},{d},{tm},,{r.alt_m / 0.3048:.0f},,,"
                     f"{r.lat_deg:.6f},{r.lon_deg:.6f},,,0,0,0,0")
    sbs = tmp_path / "log.sbs"
    sbs.write_text("\n".join(lines) + "\n")
    table = read_adsb_table(sbs)
    assert set(table.icao) == {"4b0000"} and len(table) > 50
    flights, _ = survey_flights(find_trajectories(runs[:1]), RWY, table)
    seen = flights[flights.adsb_seen]
    assert list(seen.flight_id) == ["day0/1"] and seen.adsb_callsign.iloc[0] == "TST000"
