"""Soak: several nodes upload back to back to a real server for a bounded time.

Prints the figures it held (segments/s and MB/s accepted, per-segment latency) and checks
that nothing was lost: every segment sent is catalogued once with the right SHA-256.
Duration: SKYFIX_SOAK_S seconds (default 20)."""

import hashlib
import json
import os
import threading
import time

import numpy as np
import pytest

from skyfix.node.segment import LocalSegment, Spool, atomic_write_bytes
from skyfix.node.uploader import Uploader
from skyfix.server.testing import ServerProcess, segment_files_ok
from skyfix.video import VideoWriter

pytestmark = pytest.mark.slow
N_NODES = 4
N_FRAMES = 30


def template_video(path, size=192, seed=0):
    rng = np.random.default_rng(seed)
    with VideoWriter(path, size, size, 30.0, bitrate_bps=20_000_000) as w:
        for _ in range(N_FRAMES):
            w.write(rng.integers(0, 255, (size, size), dtype=np.uint8))
    return path.read_bytes()


def write_segment(spool: Spool, name: str, video: bytes, t0: float) -> LocalSegment:
    """A valid segment made of a template video and fresh frames.csv / JSON."""
    frames = "frame_index,t_unix_s\n" + "".join(f"{i},{t0 + i / 30:.6f}\n"
                                               for i in range(N_FRAMES))
    files = []
    for fname, data in ((f"{name}.mp4", video), (f"{name}.frames.csv", frames.encode())):
        (spool.dir / fname).write_bytes(data)
        files.append({"name": fname, "size": len(data),
                      "sha256": hashlib.sha256(data).hexdigest()})
    meta = {"name": name, "t_start_unix_s": t0, "t_end_unix_s": t0 + (N_FRAMES - 1) / 30,
            "n_frames": N_FRAMES, "files": files, "fps_nominal": 30.0,
            "timing": {"dropped_frames": 0}}
    atomic_write_bytes(spool.dir / f"{name}.json", json.dumps(meta).encode())
    return LocalSegment(name, spool.dir)


def test_soak_many_nodes_nothing_lost(tmp_path):
    duration_s = float(os.environ.get("SKYFIX_SOAK_S", "20"))
    srv = ServerProcess(tmp_path / "server")
    srv.start()
    video = template_video(tmp_path / "template.mp4")
    sites = [f"soak{i}" for i in range(N_NODES)]
    tokens = {s: srv.add_token(s) for s in sites}
    sent: dict[str, list[LocalSegment]] = {s: [] for s in sites}
    latency: list[float] = []
    errors: list[str] = []
    stop_at = time.monotonic() + duration_s

    def node(site: str) -> None:
        spool = Spool(tmp_path / site)
        up = Uploader(srv.url, tokens[site], site, timeout_s=30)
        i = 0
        try:
            while time.monotonic() < stop_at and i < 100_000:
                seg = write_segment(spool, f"seg{i:06d}", video, 1.9e9 + i)
                t = time.monotonic()
                try:
                    assert up.upload(seg) == "complete"
                except Exception as exc:  # noqa: BLE001 - recorded and failed below
                    errors.append(f"{site} {seg.name}: {exc!r}")
                    return
                latency.append(time.monotonic() - t)
                sent[site].append(seg)
                i += 1
        finally:
            up.close()

    t0 = time.monotonic()
    threads = [threading.Thread(target=node, args=(s,)) for s in sites]
    for th in threads:
        th.start()
    for th in threads:
        th.join(duration_s + 120)
    elapsed = time.monotonic() - t0
    try:
        assert not errors, errors
        assert not any(th.is_alive() for th in threads)
        import httpx

        total_segments = 0
        for s in sites:
            r = httpx.get(f"{srv.url}/api/v1/sites/{s}/segments",
                          params={"limit": 100000}, headers=srv.auth(tokens[s]), timeout=30)
            rows = {row["name"]: row for row in r.json()["segments"]}
            assert len(rows) == len(sent[s])  # nothing lost, nothing doubled
            for seg in sent[s]:
                row = rows[seg.name]
                assert {f["name"]: f["sha256"] for f in row["files"]} == {
                    f["name"]: f["sha256"] for f in seg.meta()["files"]} | {
                    seg.json_path.name: hashlib.sha256(seg.json_path.read_bytes()).hexdigest()}
                assert segment_files_ok(srv.data_dir, s, row["files"])
            total_segments += len(rows)
        seg_bytes = sum(f.stat().st_size for f in (tmp_path / sites[0] / "spool")
                        .glob("seg000000.*"))
        fig = {"nodes": N_NODES, "duration_s": round(elapsed, 1),
               "segments": total_segments, "segment_bytes": seg_bytes,
               "segments_per_s": round(total_segments / elapsed, 2),
               "MB_per_s": round(total_segments * seg_bytes / elapsed / 1e6, 2),
               "latency_p50_s": round(float(np.median(latency)), 3),
               "latency_p95_s": round(float(np.quantile(latency, 0.95)), 3),
               "lost": 0, "cpu_cores": os.cpu_count()}
        print("\nSOAK", json.dumps(fig))
        assert total_segments >= N_NODES
    finally:
        srv.stop()
    assert "Exception in ASGI application" not in srv.log_path.read_text()  # no 500s
