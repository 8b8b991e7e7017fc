"""Node and server figures: timing fit cost, segment recording speed at 960x960, and upload
throughput of full-size segments to a real server on 127.0.0.1.

    python bench/bench_node_server.py [--seconds 10]

(The many-node soak is tests/test_server_soak.py: pytest -s prints its figures.)
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=10.0, help="segment length to record")
    args = ap.parse_args()
    from skyfix.node.segment import SegmentWriter, Spool
    from skyfix.node.sources import SyntheticSource
    from skyfix.node.timing import fit_frame_times
    from skyfix.node.uploader import Uploader
    from skyfix.server.testing import ServerProcess

    out = {}
    rng = np.random.default_rng(0)
    n = 1800
    k = np.sort(rng.choice(n + 30, n, replace=False))
    host = 1.8e9 + k / 30 + rng.exponential(0.003, n)
    best = min(_timed(lambda: fit_frame_times(host, 30.0)) for _ in range(3))
    out["fit_1800_frames_s"] = round(best, 3)

    tmp = Path(tempfile.mkdtemp())
    spool = Spool(tmp / "node")
    src = SyntheticSource(960, 960, 30.0, realtime=False, seed=1)
    frames = [src.read() for _ in range(int(args.seconds * 30))]
    # sky-like frames: gradient + sensor noise, so the encoder has real work
    noise = [np.clip(f.image.astype(np.int16) + rng.normal(0, 3, f.image.shape), 0, 255)
             .astype(np.uint8) for f in frames[:30]]
    t0 = time.perf_counter()
    w = SegmentWriter(spool.dir, "bench", frames[0].t_host_unix_s, 960, 960, 30.0)
    for i, f in enumerate(frames):
        w.add(noise[i % 30], f.t_host_unix_s)
    t_add = time.perf_counter() - t0
    seg = w.close()
    t_all = time.perf_counter() - t0
    out["record_960x960_fps"] = round(len(frames) / t_add, 1)
    out["record_realtime_factor"] = round(len(frames) / 30.0 / t_all, 2)
    out["segment_bytes"] = seg.size_bytes()
    out["segment_s"] = args.seconds

    with ServerProcess(tmp / "server") as srv:
        tok = srv.add_token("bench")
        up = Uploader(srv.url, tok, "bench")
        t0 = time.perf_counter()
        assert up.upload(seg) == "complete"
        dt = time.perf_counter() - t0
        up.close()
    out["upload_s"] = round(dt, 3)
    out["upload_MB_per_s"] = round(seg.size_bytes() / dt / 1e6, 1)
    print(json.dumps(out, indent=1))


def _timed(fn) -> float:
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


if __name__ == "__main__":
    main()
