"""Detection benchmarks (issue 4): speed, memory, accuracy. Prints figures for BENCHMARKS.md.

    python bench/bench_detect.py speed  [--video V.mp4] [--frames N] [--rounds R] [--modes lag]
                                        [--baseline OTHER/src]
    python bench/bench_detect.py perframe --video V.mp4 --baseline OTHER/src [--frames N]
    python bench/bench_detect.py profile --video V.mp4 [--config detect.toml] [--lines _detect]
    python bench/bench_detect.py memory [--seconds S]
    python bench/bench_detect.py accuracy --sim DIR [--out OUT] [--mode diff]

speed: one process pinned to one core, decoder and OpenCV single-threaded; frames/s (from
the process's CPU time, the machine being shared; wall time printed beside) for
decode only, decode + detect (the full per-video path: detection, crops, angles, Arrow rows)
for each mode, and decode + OpenCV MOG2 for reference. Without --video a 960x960 H.264
synthetic sky video is written (x264 "medium" preset, CABAC like a camera's encoder).
``--baseline OTHER/src`` also times another version's detection (its ``skyfix/video.py``,
``detect/core.py`` and ``detect/video_detect.py``, e.g. a ``git archive`` of HEAD) in the
same process, interleaved with this one's: before/after under the same load. A control run
with the same code on both sides (2026-12-12, shared machine, 300 frames, 10 rounds) gave the
baseline's slot 10 points of overhead less (63.2 vs 53.0 %): run it twice with the roles
swapped (``PYTHONPATH`` and ``--baseline`` exchanged) and compare the pairs. perframe: the
detector alone (``FrameDetector.process_delayed``) on decoded frames kept in memory, this
version against ``--baseline``'s, alternated run by run in one process; prints the median of
the paired time ratios (a control with the same code on both sides gave 0.95-1.05).
memory: peak RSS sampled while detecting a long synthetic video, every 300 frames (flat =
constant memory). accuracy: ``skyfix detect`` + ``skyfix evaluate detect`` on a simulator
survey (run ``skyfix simulate atsugi -o DIR`` first).
"""

from __future__ import annotations

import argparse
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def _pin_one_core() -> str:
    try:
        cpu = sorted(os.sched_getaffinity(0))[0]
        os.sched_setaffinity(0, {cpu})
        return f"pinned to CPU {cpu}"
    except (AttributeError, OSError):
        return "not pinned"


def cpu_model() -> str:
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True).stdout
        for line in out.splitlines():
            if line.startswith("Model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def make_video(path: Path, n_frames: int, size: int = 960, preset: str = "medium",
               seed: int = 0) -> None:
    """A 960x960 sky video quickly: 8 precomputed noise fields cycled, two moving objects."""
    from skyfix.detect.synthetic import SynthObject, _draw, sky_image
    from skyfix.survey import write_frames_csv
    from skyfix.video import VideoWriter

    c = (size - 1) / 2
    base = sky_image(size, size, c, c, 0.47 * size)
    rng = np.random.default_rng(seed)
    noise = [rng.normal(0, 1.8, base.shape).astype(np.float32) for _ in range(8)]
    objs = [SynthObject(150.0, 300.0, 1.7, 0.3, 9.0, 4.0, -45.0),
            SynthObject(700.0, 700.0, -0.4, -0.9, 3.0, 3.0, -30.0)]
    with VideoWriter(path, size, size, bitrate_bps=3_000_000, preset=preset) as w:
        for i in range(n_frames):
            img = base + noise[i % 8]
            for o in objs:
                u, v = o.center(i % 300)
                _draw(img, o, u, v)
            w.write(np.clip(img, 0, 255).astype(np.uint8))
    write_frames_csv(path.with_suffix(".frames.csv"), 1.7e9 + np.arange(n_frames) / 30.0)


def _camera_for(video: Path):
    from skyfix.camera import Camera, Equidistant, load_camera_toml
    from skyfix.video import VideoReader

    cam_toml = video.parent / "camera.toml"
    if cam_toml.is_file():
        try:
            return load_camera_toml(cam_toml)
        except Exception:  # noqa: BLE001 - fall back to a generic camera
            pass
    with VideoReader(video) as r:
        W, H = r.width_px, r.height_px
    return Camera(Equidistant(0.47 * W / 95.0, (W - 1) / 2, (H - 1) / 2), W, H)


def _median_range(x) -> str:
    x = np.asarray(x, float)
    return f"median {np.median(x):.1f}, range {x.min():.1f} .. {x.max():.1f}"


_BASELINE_MODULES = ("skyfix.video", "skyfix.detect.core", "skyfix.detect.video_detect")


def _load_baseline(src: Path) -> dict:
    """The per-video detection modules of another version (``src``: its ``src/`` folder),
    loaded beside this one's: {module name: module}. The rest of skyfix is shared."""
    import importlib.util

    saved = {k: sys.modules[k] for k in _BASELINE_MODULES if k in sys.modules}
    mods = {}
    try:
        for name in _BASELINE_MODULES:
            path = Path(src, *name.split(".")).with_suffix(".py")
            spec = importlib.util.spec_from_file_location(name, path)
            m = importlib.util.module_from_spec(spec)
            sys.modules[name] = m  # the next baseline module imports this one
            spec.loader.exec_module(m)
            mods[name] = m
    finally:
        for k in _BASELINE_MODULES:
            sys.modules.pop(k, None)
        sys.modules.update(saved)
    return mods


def bench_speed(video: Path | None, n_frames: int, modes=("diff", "lag", "background"),
                reps: int = 3, mog2_ref: bool = True, config: Path | None = None,
                rounds: int = 5, baseline: Path | None = None) -> dict:
    """Decode only vs decode + detect (full per-video path), interleaved in this process.

    Each of ``rounds`` rounds times decode-only and decode + detect of every mode back to
    back, ``reps`` times interleaved (decode, detect, decode, detect, ...; the order
    reversed every other round), keeping each one's best CPU time of the round, so that
    both sides of a round's overhead ratio ``(t_full - t_decode) / t_decode`` see the same
    load of the shared machine. Printed per round, then the median and range of the ratio
    and of the frames/s over the rounds. Returns the per-round figures. ``baseline``: the
    ``src/`` of another version, whose detection is timed as mode ``<mode>@base`` in the same
    rounds (see :func:`_load_baseline`).
    """
    import cv2

    from skyfix.detect import DetectConfig
    from skyfix.detect.video_detect import iter_video_detections
    from skyfix.survey import VideoSegment, frames_csv_for
    from skyfix.video import VideoReader

    cv2.setNumThreads(1)
    pin = _pin_one_core()
    tmp = None
    if video is None:
        tmp = tempfile.TemporaryDirectory()
        video = Path(tmp.name) / "sky960.mp4"
        make_video(video, n_frames)
    seg = VideoSegment(video, frames_csv_for(video))
    cam = _camera_for(video)
    print(f"video {video} ({cam.width_px}x{cam.height_px}); {pin}; cv2 threads 1, "
          f"decoder threads 1; {rounds} rounds of {reps} interleaved passes each (best CPU "
          "time of a round's passes; order alternated between rounds)")

    def decode_only():
        n = 0
        with VideoReader(video, threads=1) as r:
            for _f in r:
                n += 1
        return n

    def cpu_time(fn):
        # CPU time of this (single-threaded) process: the machine is shared, so wall time
        # measures the other users' load; CPU time is what one core spends on this work
        t, w = time.process_time(), time.perf_counter()
        fn()
        return time.process_time() - t, time.perf_counter() - w

    from dataclasses import replace

    n = decode_only()
    base_cfg = DetectConfig.from_toml(config) if config else DetectConfig()
    fulls, rows_of = {}, {}
    for mode in modes:
        def full(cfg=replace(base_cfg, mode=mode), mode=mode):
            rows = 0
            for t in iter_video_detections(seg, cam, "A", cfg):
                rows += t.num_rows
            rows_of[mode] = rows
        fulls[mode] = full
    if baseline is not None:
        old = _load_baseline(baseline)
        print(f"baseline: {', '.join(m.__file__ for m in old.values())}")
        for mode in list(modes):
            def full_base(cfg=replace(base_cfg, mode=mode), mode=f"{mode}@base"):
                rows = 0
                saved = sys.modules["skyfix.video"]
                sys.modules["skyfix.video"] = old["skyfix.video"]  # its VideoReader
                try:
                    for t in old["skyfix.detect.video_detect"].iter_video_detections(
                            seg, cam, "A", cfg):
                        rows += t.num_rows
                finally:
                    sys.modules["skyfix.video"] = saved
                rows_of[mode] = rows
            fulls[f"{mode}@base"] = full_base
        modes = tuple(m for mode in modes for m in (mode, f"{mode}@base"))
    names = ["decode"] + list(modes)
    res: dict[str, list] = {k: [] for k in names}
    wall: dict[str, list] = {k: [] for k in names}
    for r in range(rounds):
        order = names if r % 2 == 0 else names[::-1]
        best = {k: (1e9, 1e9) for k in names}
        for _ in range(reps):  # interleaved passes: decode, detect, decode, detect, ...
            for k in order:
                t, w = cpu_time(decode_only if k == "decode" else fulls[k])
                best[k] = (min(best[k][0], t), min(best[k][1], w))
        for k in names:
            res[k].append(best[k][0])
            wall[k].append(best[k][1])
        td = res["decode"][-1]
        line = "  ".join(f"{k} {n / res[k][-1]:6.1f}/s (+{100 * (res[k][-1] - td) / td:5.1f} %)"
                         for k in modes)
        print(f"round {r + 1}: decode {n / td:6.1f}/s ({1e3 * td / n:.2f} ms/frame)  {line}",
              flush=True)
    td = np.array(res["decode"])
    print(f"decode only        : frames/s {_median_range(n / td)}; wall "
          f"{_median_range(n / np.array(wall['decode']))}")
    out = {"frames": n, "decode_s": td.tolist()}
    for k in modes:
        tt = np.array(res[k])
        ratio = 100 * (tt - td) / td
        out[k] = tt.tolist()
        print(f"decode + {k:10s}: frames/s {_median_range(n / tt)}; added over decode (per "
              f"round) {_median_range(ratio)} %; detection {_median_range(1e3 * (tt - td) / n)}"
              f" ms/frame; {rows_of[k] / n:.2f} detections/frame")

    def mog2():
        m = cv2.createBackgroundSubtractorMOG2()
        k = 0
        with VideoReader(video, threads=1) as r:
            for f in r:
                m.apply(f.gray)
                k += 1
        return k

    if mog2_ref:
        t0 = time.process_time()
        decode_only()
        t1 = time.process_time()
        mog2()
        tm, tdm = time.process_time() - t1, t1 - t0
        print(f"decode + MOG2 (ref): {n / tm:7.1f} frames/s  (+{100 * (tm - tdm) / tdm:5.1f}% "
              "over decode; background subtraction alone, no blobs)")
    if tmp:
        tmp.cleanup()
    return out


def bench_perframe(video: Path, baseline: Path, n_frames: int = 300, reps: int = 16,
                   config: Path | None = None) -> None:
    """CPU ms/frame of ``FrameDetector.process_delayed`` (+ ``flush_delayed``) over the first
    ``n_frames`` decoded frames (kept in memory), this version and ``baseline``'s
    alternated run by run (order swapped every other run), one process on one core."""
    import cv2

    from skyfix.detect import DetectConfig
    from skyfix.detect.core import FrameDetector
    from skyfix.detect.video_detect import build_mask
    from skyfix.video import VideoReader

    cv2.setNumThreads(1)
    pin = _pin_one_core()
    Base = _load_baseline(baseline)["skyfix.detect.core"].FrameDetector
    cam = _camera_for(video)
    cfg = DetectConfig.from_toml(config) if config else DetectConfig()
    mask = build_mask(cam, cfg, video.parent.name)
    grays = []
    with VideoReader(video) as r:
        for f in r:
            grays.append(f.gray)  # the decoder's planes (row stride as in the pipeline)
            if len(grays) >= n_frames:
                break
    res: dict[str, list] = {"this": [], "base": []}
    for k in range(reps):
        for name in (("base", "this") if k % 2 == 0 else ("this", "base")):
            det = (Base if name == "base" else FrameDetector)(mask, cfg)
            t = time.process_time()
            for g in grays:
                det.process_delayed(g, None, copy=False)
            det.flush_delayed()
            res[name].append(1e3 * (time.process_time() - t) / len(grays))
    b, n = np.array(res["base"]), np.array(res["this"])
    print(f"{video}: {pin}; {len(grays)} frames, {reps} runs each; detector CPU ms/frame: "
          f"baseline {_median_range(b)}; this {_median_range(n)}; paired this/baseline "
          f"median {np.median(n / b):.3f}")


def bench_profile(video: Path, config: Path | None = None, top: int = 25,
                  lines: str | None = None) -> None:
    """cProfile (CPU time) of the full per-video path on one core: the share of decode,
    detection, crops and table rows, then the top functions by own time. ``lines``: comma-
    separated FrameDetector methods (e.g. ``_detect,_long_lag,_object``) timed line by line
    instead (``line_profiler``, if installed; its per-line overhead inflates short lines)."""
    import cProfile
    import pstats

    import cv2

    from skyfix.detect import DetectConfig
    from skyfix.detect.video_detect import iter_video_detections
    from skyfix.survey import VideoSegment, frames_csv_for

    cv2.setNumThreads(1)
    pin = _pin_one_core()
    seg = VideoSegment(video, frames_csv_for(video))
    cam = _camera_for(video)
    cfg = DetectConfig.from_toml(config) if config else DetectConfig()
    if lines:
        try:
            from line_profiler import LineProfiler
        except ImportError:
            sys.exit("profile --lines needs line_profiler (pip install line_profiler)")
        from skyfix.detect.core import FrameDetector

        lp = LineProfiler()
        for name in lines.split(","):
            lp.add_function(getattr(FrameDetector, name))
        run = lp(lambda: sum(t.num_rows for t in iter_video_detections(
            seg, cam, video.parent.name, cfg)))
        rows = run()
        print(f"{video}: {pin}; {rows} rows; line timings (us):")
        lp.print_stats(output_unit=1e-6, stripzeros=True)
        return
    pr = cProfile.Profile(time.process_time)
    rows = 0
    t = time.process_time()
    pr.enable()
    for tab in iter_video_detections(seg, cam, video.parent.name, cfg):
        rows += tab.num_rows
    pr.disable()
    total = time.process_time() - t
    st = pstats.Stats(pr)
    cum = {}
    for (file, _line, name), (_cc, _nc, _tt, ct, _callers) in st.stats.items():
        cum[(Path(file).name, name)] = cum.get((Path(file).name, name), 0.0) + ct
    parts = {
        "decode (VideoReader)": cum.get(("video.py", "__iter__"), 0.0),
        "detection (FrameDetector)": cum.get(("core.py", "process_delayed"), 0.0)
        + cum.get(("core.py", "flush_delayed"), 0.0),
        "  of which per-region measure": cum.get(("core.py", "_measure"), 0.0),
        "crops (colour + PNG)": cum.get(("video_detect.py", "_crop_png"), 0.0),
        "  of which imencode": cum.get(("~", "<built-in method cv2.imencode>"), 0.0)
        or cum.get(("~", "<imencode>"), 0.0),
        "rows (angles, Arrow table)": cum.get(("video_detect.py", "_table"), 0.0),
    }
    print(f"{video}: {pin}; {rows} rows; CPU {total:.2f} s under cProfile")
    for k, v in parts.items():
        print(f"  {k:32s} {v:6.2f} s  {100 * v / total:5.1f} %")
    st.sort_stats("tottime").print_stats(top)


def _rss_mb() -> float:
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith("VmRSS"):
                return int(line.split()[1]) / 1024
    return float("nan")


def bench_memory(seconds: float) -> None:
    import resource

    from skyfix.detect import DetectConfig
    from skyfix.detect.video_detect import iter_video_detections
    from skyfix.survey import VideoSegment, frames_csv_for

    with tempfile.TemporaryDirectory() as d:
        video = Path(d) / "long.mp4"
        n = int(seconds * 30)
        make_video(video, n, preset="ultrafast")
        seg = VideoSegment(video, frames_csv_for(video))
        cam = _camera_for(video)
        samples = []
        cfg = DetectConfig(chunk_frames=300)
        base = _rss_mb()
        frames = [0]

        def progress(k):
            frames[0] += k
            samples.append((frames[0], _rss_mb()))

        rows = 0
        for t in iter_video_detections(seg, cam, "A", cfg, progress=progress):
            rows += t.num_rows  # the table is dropped, as the Parquet writer does
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        print(f"{n} frames ({seconds:g} s at 30 fps) 960x960, {rows} detections; RSS before "
              f"{base:.0f} MB, peak {peak:.0f} MB (includes writing the video)")
        print("frames  RSS_MB")
        for k, r in samples:
            print(f"{k:6d}  {r:6.1f}")
        first, last = samples[0][1], samples[-1][1]
        print(f"growth from first sample to last: {last - first:+.1f} MB")


def bench_accuracy(sim: Path, out: Path, mode: str) -> None:
    from skyfix.detect import DetectConfig, detect_survey
    from skyfix.detect.evaluate import evaluate_detections

    t = time.perf_counter()
    detect_survey(sim / "survey.toml", out, config=DetectConfig(mode=mode), progress=False)
    print(f"detect ({mode}) {time.perf_counter() - t:.1f} s")
    ev = evaluate_detections(out, sim / "truth")
    print(ev.format())


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="what", required=True)
    s = sub.add_parser("speed")
    s.add_argument("--video", type=Path)
    s.add_argument("--frames", type=int, default=300)
    s.add_argument("--modes", default="diff,lag,background")
    s.add_argument("--reps", type=int, default=3, help="interleaved passes of each per round")
    s.add_argument("--rounds", type=int, default=5)
    s.add_argument("--no-mog2", action="store_true")
    s.add_argument("--config", type=Path, help="detect.toml (e.g. with the site's tree masks)")
    s.add_argument("--baseline", type=Path, help="src/ of another version, timed alongside")
    pf = sub.add_parser("perframe")
    pf.add_argument("--video", type=Path, required=True)
    pf.add_argument("--baseline", type=Path, required=True, help="src/ of another version")
    pf.add_argument("--frames", type=int, default=300)
    pf.add_argument("--reps", type=int, default=16)
    pf.add_argument("--config", type=Path)
    pr = sub.add_parser("profile")
    pr.add_argument("--video", type=Path, required=True)
    pr.add_argument("--config", type=Path)
    pr.add_argument("--lines", help="FrameDetector methods to time line by line, e.g. "
                    "_detect,_long_lag")
    m = sub.add_parser("memory")
    m.add_argument("--seconds", type=float, default=60.0)
    a = sub.add_parser("accuracy")
    a.add_argument("--sim", type=Path, required=True)
    a.add_argument("--out", type=Path)
    a.add_argument("--mode", default="diff")
    args = ap.parse_args()
    print(f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}; {cpu_model()}; "
          f"{os.cpu_count()} CPUs; python {sys.version.split()[0]}")
    if args.what == "speed":
        bench_speed(args.video, args.frames, tuple(args.modes.split(",")), args.reps,
                    not args.no_mog2, args.config, args.rounds, args.baseline)
    elif args.what == "perframe":
        bench_perframe(args.video, args.baseline, args.frames, args.reps, args.config)
    elif args.what == "profile":
        bench_profile(args.video, args.config, lines=args.lines)
    elif args.what == "memory":
        bench_memory(args.seconds)
    else:
        out = args.out or Path(tempfile.mkdtemp()) / "out"
        bench_accuracy(args.sim, out, args.mode)
    return 0


if __name__ == "__main__":
    sys.exit(main())
