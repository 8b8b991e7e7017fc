"""Benchmark the foundation geometry: two-site triangulations/s and pixel->ray conversions/s.

Targets (issue 2): >= 1e6 two-site triangulations/s and >= 5e6 pixel->ray/s on one core.
Run: ``OMP_NUM_THREADS=1 python bench/bench_geometry.py`` (prints figures for BENCHMARKS.md).
"""

from __future__ import annotations

import os
import platform
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from skyfix.camera import Camera, Equidistant, KannalaBrandt  # noqa: E402
from skyfix.triangulate import triangulate  # noqa: E402


def best_rate(fn, n, repeats=5):
    best = np.inf
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t)
    return n / best


def main() -> None:
    rng = np.random.default_rng(0)
    M = 1_000_000
    sites = np.array([[0.0, 0.0, 0.0], [150.0, 0.0, 0.0]])
    X = rng.uniform([-500, -500, 50], [500, 500, 600], (M, 3))
    v = X[:, None, :] - sites
    d = v / np.linalg.norm(v, axis=-1, keepdims=True)
    print(f"machine: {platform.processor() or platform.machine()}, python {platform.python_version()}, numpy {np.__version__}")
    for it in (0, 1, 2):
        r = best_rate(lambda: triangulate(sites, d, 1e-3, iterations=it), M)
        print(f"two-site triangulations/s (Gauss-Newton iterations={it}): {r:,.0f}")
    u = rng.uniform(0, 960, M)
    w = rng.uniform(0, 960, M)
    for cam in (Camera(Equidistant(4.807, 480, 480), heading_deg=10, tilt_deg=1, tilt_azimuth_deg=40),
                Camera(KannalaBrandt(275, 276, 480, 480, (0.01, -0.002, 0.0, 0.0)), heading_deg=10)):
        r = best_rate(lambda: cam.pixel_to_ray_enu(u, w), M)
        print(f"pixel->ENU ray/s ({cam.lens.name}): {r:,.0f}")
        r = best_rate(lambda: cam.lens.pixel_to_ray(u, w), M)
        print(f"pixel->camera ray/s ({cam.lens.name}, no rotation): {r:,.0f}")


if __name__ == "__main__":
    main()
