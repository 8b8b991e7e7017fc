"""Benchmark of skyfix.simulate.

1. Render speed per core: one 960x960 site, all distractors on (birds, insects, people and
   cars, swaying trees), clouds, sun glare, sensor noise and H.264 encoding included,
   one process, OpenCV single-threaded. Reports frames/s of the frame loop and including the
   per-site set-up. Target >= 60 frames/s per core.
2. The built-in 2-site, 24 s atsugi scenario end to end (2 worker processes). Target < 60 s
   on a 2-core machine.

    python bench/bench_simulate.py [--frames N] [--skip-atsugi]
"""

from __future__ import annotations

import argparse
import os
import platform
import tempfile
import time
from dataclasses import replace
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--skip-atsugi", action="store_true")
    ap.add_argument("--repeat", type=int, default=2)
    args = ap.parse_args()
    import cv2

    cv2.setNumThreads(1)
    from skyfix.simulate import load_scenario, simulate
    from skyfix.simulate.core import _render_site

    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, "
          f"load average {os.getloadavg()[0]:.1f}")
    s = load_scenario("atsugi")
    s = replace(s, sites=s.sites[:1], duration_s=args.frames / s.fps,
                distractors=replace(s.distractors, birds=8, insects=2, ground=5, trees=8))
    best = None
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(args.repeat):
            t0 = time.perf_counter()
            r = _render_site(s, 0, i, str(Path(tmp) / f"r{i}"), False)
            wall = time.perf_counter() - t0
            fps_loop = r["n_frames"] / r["loop_s"]
            fps_cpu = r["n_frames"] / r["loop_cpu_s"]
            fps_all = r["n_frames"] / wall
            print(f"render 960x960, all distractors, encode: {r['n_frames']} frames: "
                  f"{fps_cpu:.1f} frames per CPU-second (one core), wall-clock loop "
                  f"{fps_loop:.1f} frames/s, with set-up {fps_all:.1f} frames/s "
                  f"(set-up {r['init_s']:.2f} s)")
            best = max(best or 0, fps_cpu)
        print(f"BEST render frames per CPU-second (one core): {best:.1f}   target >= 60")
        if not args.skip_atsugi:
            import resource

            t0 = time.perf_counter()
            c0 = time.process_time()
            ch0 = resource.getrusage(resource.RUSAGE_CHILDREN)
            res = simulate("atsugi", Path(tmp) / "atsugi", seed=0, workers=2)
            wall = time.perf_counter() - t0
            ch1 = resource.getrusage(resource.RUSAGE_CHILDREN)
            cpu_children = (ch1.ru_utime + ch1.ru_stime) - (ch0.ru_utime + ch0.ru_stime)
            cpu_main = time.process_time() - c0
            per_site = {k: round(v["init_s"] + v["loop_s"], 1) for k, v in res.timing.items()}
            print(f"atsugi CPU: workers {cpu_children:.1f} s (2 sites, incl. start-up), main "
                  f"{cpu_main:.1f} s -> on 2 idle cores about "
                  f"{cpu_children / 2 + cpu_main:.1f} s wall; per-site wall {per_site}")
            print(f"atsugi 2 sites x 24 s ({sum(res.n_frames.values())} frames): wall {wall:.1f} s"
                  f"   target < 60 s;  per site {res.timing}; "
                  f"load average {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
