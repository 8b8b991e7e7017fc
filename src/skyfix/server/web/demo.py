"""A small, deterministic data folder for the web page: uploaded segments, heartbeats, a
located run with crops and an ADS-B comparison. Used by the page's tests and to preview it::

    python -m skyfix.server.web.demo DATA && skyfix server --data DATA --public-read

Everything is generated (no download): segments by the node's own writer from its
synthetic source, uploaded through the server's storage (the same checks as the upload API);
the run from :func:`skyfix.trajectory.make_trajectory`; crops drawn with OpenCV.
"""

from __future__ import annotations

import hashlib
import json
import time
from pathlib import Path

import numpy as np
import pandas as pd

__all__ = ["make_segments", "store_segments", "make_run", "make_demo_data", "DEMO_ORIGIN"]

DEMO_ORIGIN = (52.0, 5.0, 10.0)  # lat_deg, lon_deg, alt_m of the survey origin
SITES_ENU = {"A": (-150.0, -40.0, 1.0), "B": (150.0, 40.0, 2.0)}


def make_segments(spool_root: Path, site: str, starts_unix_s, n_frames: int = 30,
                  fps: float = 1.0, size: int = 32, seed: int = 0) -> list:
    """Segments of ``n_frames`` frames at ``fps`` starting at each time (node format)."""
    from skyfix.node.segment import SegmentWriter, Spool
    from skyfix.node.sources import SyntheticSource

    spool = Spool(Path(spool_root))
    segs = []
    for k, t0 in enumerate(starts_unix_s):
        src = SyntheticSource(size, size, fps, realtime=False, seed=seed + k, start_unix_s=t0,
                              delay_scale_s=0.001)
        f = src.read()
        w = SegmentWriter(spool.dir, site, f.t_host_unix_s, size, size, fps)
        for _ in range(n_frames):
            w.add(f.image, f.t_host_unix_s)
            f = src.read()
        segs.append(w.close({"source": "chrony", "synchronized": True, "offset_s": 0.0004,
                             "stratum": 2}))
    return segs


def _manifest(seg) -> dict:
    files = list(seg.meta()["files"])
    js = seg.json_path
    files.append({"name": js.name, "size": js.stat().st_size,
                  "sha256": hashlib.sha256(js.read_bytes()).hexdigest()})
    return {"files": files}


def store_segments(storage, site: str, segs) -> int:
    """Receive segments through :class:`skyfix.server.storage.Storage` (manifest, chunks,
    complete: the upload API's checks); returns how many were catalogued."""
    n = 0
    for seg in segs:
        m = _manifest(seg)
        storage.start(site, seg.name, m)
        for f in m["files"]:
            data = (Path(seg.json_path).parent / f["name"]).read_bytes()
            storage.write_chunk(site, seg.name, f["name"], 0, data,
                                hashlib.sha256(data).hexdigest())
        n += bool(storage.complete(site, seg.name)["new"])
    return n


def _crop(rng, kind: str, size: int = 24) -> bytes:
    import cv2

    img = np.full((size, size, 3), (200, 160, 120), np.uint8)   # sky, BGR
    img = np.clip(img + rng.normal(0, 6, img.shape), 0, 255).astype(np.uint8)
    c = size // 2
    if kind == "aircraft":
        cv2.line(img, (c - 8, c), (c + 8, c), (40, 40, 40), 2)
        cv2.line(img, (c, c - 6), (c, c + 6), (40, 40, 40), 2)
    else:
        cv2.circle(img, (c, c), 3, (30, 60, 90), -1)
    ok, buf = cv2.imencode(".png", img)
    assert ok
    return buf.tobytes()


def make_run(run_dir: Path, *, n_points: int = 40, n_crops: int = 16, t0_unix_s: float =
             1_800_000_000.0, compare: bool = True, seed: int = 0) -> pd.DataFrame:
    """A run folder: trajectory.csv/.geojson/.kml (one approach, runway frame, per-axis
    sigmas), detect/<site>/<video>.parquet with ``crop_png``, identify/<site>.parquet and,
    with ``compare``, an ADS-B comparison (compare.json, compare_adsb.csv) made by
    :func:`skyfix.compare.compare`; returns the trajectory table."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from skyfix.frames import Geodetic, Runway, enu_to_geodetic
    from skyfix.trajectory import (make_trajectory, write_trajectory_csv,
                                   write_trajectory_geojson, write_trajectory_kml)

    rng = np.random.default_rng(seed)
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    origin = Geodetic(*DEMO_ORIGIN)
    runway = Runway((0.0, 0.0, 0.0), 80.0, "08")
    t = t0_unix_s + np.arange(n_points) * 0.5
    s = np.linspace(-900.0, 600.0, n_points)                    # along the approach, m
    h = np.radians(80.0)
    p = np.column_stack([s * np.sin(h), s * np.cos(h), 120.0 + 0.05 * (s + 900.0)])
    p += rng.normal(0, 1.5, p.shape)
    sig = np.column_stack([np.full(n_points, 3.0), np.full(n_points, 2.0),
                           1.0 + np.abs(s) / 300.0])
    traj = make_trajectory(np.ones(n_points, int), t, p, np.sqrt((sig ** 2).sum(1)),
                           np.full(n_points, 2), origin, runway, sigma_east_m=sig[:, 0],
                           sigma_north_m=sig[:, 1], sigma_up_m=sig[:, 2])
    write_trajectory_csv(traj, run_dir / "trajectory.csv")
    write_trajectory_geojson(traj, run_dir / "trajectory.geojson")
    write_trajectory_kml(traj, run_dir / "trajectory.kml", name=run_dir.name)
    (run_dir / "report.html").write_text("<!DOCTYPE html><html><body><h1>skyfix report "
                                         f"{run_dir.name}</h1></body></html>\n")
    if compare:
        from skyfix.compare import compare as do_compare, write_compare_json

        ta = t0_unix_s + np.arange(0, n_points * 0.5, 1.0) + 0.2
        sa = np.interp(ta - 0.2, t, s)
        pe = np.column_stack([sa * np.sin(h), sa * np.cos(h), 120.0 + 0.05 * (sa + 900.0)])
        pe += rng.normal(0, 2.0, pe.shape)
        lat, lon, alt = enu_to_geodetic(pe, origin)
        adsb = pd.DataFrame({"t_unix_s": ta, "icao": "4ca123", "callsign": "DEMO1",
                             "lat_deg": lat, "lon_deg": lon, "alt_m": alt,
                             "alt_kind": "geometric"})
        res = do_compare(traj, adsb, origin=origin, runway=runway,
                         sites_enu={k: np.asarray(v) for k, v in SITES_ENU.items()})
        write_compare_json(res, run_dir)
    # detections with crops, per site
    kinds = ["aircraft" if (k // 2) % 2 == 0 else "other" for k in range(n_crops)]
    for si, site in enumerate(SITES_ENU):
        idx = [k for k in range(n_crops) if k % len(SITES_ENU) == si]
        det_id = np.asarray([1 * 10**7 + k for k in idx], np.int64)
        n = len(idx)
        az = rng.uniform(0, 360, n)
        el = rng.uniform(10, 80, n)
        ray = np.column_stack([np.cos(np.radians(el)) * np.sin(np.radians(az)),
                               np.cos(np.radians(el)) * np.cos(np.radians(az)),
                               np.sin(np.radians(el))])
        table = pa.table({
            "site": [site] * n, "video": ["seg0.mp4"] * n,
            "frame_index": np.arange(n, dtype=np.int64), "t_unix_s": t0_unix_s + np.arange(n),
            "det_id": det_id, "u_px": rng.uniform(0, 960, n), "v_px": rng.uniform(0, 960, n),
            "bbox_x_px": np.zeros(n, np.int32), "bbox_y_px": np.zeros(n, np.int32),
            "bbox_w_px": np.full(n, 8, np.int32), "bbox_h_px": np.full(n, 8, np.int32),
            "area_px": np.full(n, 20.0), "contrast": np.full(n, 15.0),
            "azimuth_deg": az, "elevation_deg": el, "ray_e": ray[:, 0], "ray_n": ray[:, 1],
            "ray_u": ray[:, 2],
            "crop_png": pa.array([_crop(rng, kinds[k]) for k in idx], pa.binary()),
        }).replace_schema_metadata({"skyfix:complete": "true"})
        d = run_dir / "detect" / site
        d.mkdir(parents=True, exist_ok=True)
        pq.write_table(table, d / "seg0.parquet", row_group_size=3)  # as detect: many groups
        ident = table.drop(["crop_png"]).to_pandas()
        ident["track_id"] = np.where(np.arange(n) % 4 == 3, -1, 1 + np.arange(n) % 2)
        ident["class"] = [kinds[k] for k in idx]
        ident["confidence"] = 0.9
        (run_dir / "identify").mkdir(exist_ok=True)
        ident.to_parquet(run_dir / "identify" / f"{site}.parquet", index=False)
    return traj


def make_demo_data(data_dir: Path, *, now: float | None = None, run_name: str = "approach",
                   n_points: int = 40, n_crops: int = 16, storage=None) -> dict:
    """A data folder: sites A and B with segments over the last 3 h (a gap at B), fresh
    heartbeats for A and B, a stale site C (last heartbeat 2 h ago), a calibrated position per
    site, the run DATA/runs/RUN_NAME and an exported-survey stub. Returns what was made."""
    from skyfix.frames import Geodetic, enu_to_geodetic
    from skyfix.server.catalogue import open_catalogue
    from skyfix.server.storage import Storage

    data_dir = Path(data_dir)
    now = time.time() if now is None else now
    cat = open_catalogue(data_dir) if storage is None else storage.cat
    st = storage or Storage(data_dir, cat)
    made = {"segments": {}, "run": run_name}
    try:
        spool = data_dir.parent / f"{data_dir.name}-spool"
        for site, starts in (("A", [now - 3 * 3600 + k * 1800 for k in range(6)]),
                             ("B", [now - 3 * 3600 + k * 1800 for k in (0, 1, 4, 5)])):
            segs = make_segments(spool / site, site, starts, seed=ord(site[0]))
            made["segments"][site] = store_segments(st, site, segs)
        origin = Geodetic(*DEMO_ORIGIN)
        for site, enu in SITES_ENU.items():
            lat, lon, alt = enu_to_geodetic(np.asarray(enu), origin)
            cat.add_calibration(site, float(lat), float(lon), float(alt), None, "demo")
        for site, temp, queue in (("A", 51.5, 0), ("B", 63.0, 3)):
            cat.add_heartbeat(site, {
                "site": site, "interval_s": 60.0, "disk_free_bytes": 20_000_000_000,
                "disk_total_bytes": 32_000_000_000, "cpu_temperature_c": temp,
                "clock": {"source": "chrony", "synchronized": True, "offset_s": 0.0012,
                          "stratum": 2}, "clock_offset_s": 0.0012, "clock_synchronized": True,
                "last_segment": None, "queue_length": queue, "queue_bytes": queue * 2_000_000,
                "recording": True})
        cat.execute("INSERT INTO heartbeats (site, received_unix_s, payload) VALUES (?, ?, ?)",
                    ("C", now - 7200.0, json.dumps({
                        "site": "C", "interval_s": 60.0, "disk_free_bytes": 900_000_000,
                        "disk_total_bytes": 32_000_000_000, "cpu_temperature_c": 79.0,
                        "clock": {"source": "unknown", "synchronized": None},
                        "clock_offset_s": None, "queue_length": 41, "recording": True})))
        make_run(data_dir / "runs" / run_name, n_points=n_points, n_crops=n_crops)
        sv = data_dir / "exports" / "morning"
        sv.mkdir(parents=True, exist_ok=True)
        (sv / "survey.toml").write_text(
            'name = "morning"\n[origin]\nlat_deg = 52.0\nlon_deg = 5.0\nalt_m = 10.0\n'
            '[[sites]]\nname = "A"\n[[sites]]\nname = "B"\n')
    finally:
        if storage is None:
            cat.close()
    return made


if __name__ == "__main__":  # pragma: no cover - a preview helper
    import sys

    print(make_demo_data(Path(sys.argv[1])))
