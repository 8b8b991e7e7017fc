"""Benchmarks of the identify stage (results go to BENCHMARKS.md, section "## identify").

    python bench/bench_identify.py                       # speed, Table 3, tracker
    python bench/bench_identify.py --train               # also time training the default recipe
    python bench/bench_identify.py --sim atsugi --work /tmp/bench-id   # simulator survey:
        simulate -> detect -> identify (track method and paper method) -> evaluate vs truth
    python bench/bench_identify.py --crops tests/data/identify_crops   # Table 3 by size
    python bench/bench_identify.py --skip-basic --stage-time OUT [OUT ...]
        seconds per part of identify (read, tracker, features, crops + CNN, decision) on
        existing detections OUT/detect, one process, nothing written
    python bench/bench_identify.py --same OUT1/identify OUT2/identify
        assert two identify outputs are the same tables, bit for bit (speed work)
    python bench/bench_identify.py --skip-basic --eval OUT:SIMDIR [OUT:SIMDIR ...]
        [--compare-model OLD.onnx] [--split-depth 0]
        re-run identify on existing detections (OUT/detect) with the current decision and
        with the previous one (before 2026-12-12), scored against SIMDIR/truth

Prints figures as Markdown-ish lines; nothing here is a test.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from pathlib import Path

import numpy as np


def machine() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{cpu}, {os.cpu_count()} cores, load {os.getloadavg()[0]:.1f}"


def bench_speed(model=None, n=4096) -> dict:
    import cv2

    from skyfix.identify.classify import Classifier, preprocess_crops
    from skyfix.identify.synthetic import render_crop

    rng = np.random.default_rng(0)
    crops = [render_crop("aircraft" if i % 2 else "other", rng) for i in range(1024)]
    pngs = [cv2.imencode(".png", c)[1].tobytes() for c in crops]
    pngs = (pngs * (n // len(pngs) + 1))[:n]
    clf = Classifier(model, threads=1, batch_size=512)
    x, _ = preprocess_crops(pngs[:512], clf.input_size)
    clf.predict_proba_array(x)  # warm up
    best_inf, best_all = 0.0, 0.0
    for _ in range(3):
        t0 = time.perf_counter()
        x, _ = preprocess_crops(pngs, clf.input_size)
        t1 = time.perf_counter()
        clf.predict_proba_array(x)
        t2 = time.perf_counter()
        best_inf = max(best_inf, n / (t2 - t1))
        best_all = max(best_all, n / (t2 - t0))
    return {"crops_per_s_inference": best_inf, "crops_per_s_with_png_decode": best_all,
            "threads": 1, "batch": 512, "n": n}


def _best_recall(p: np.ndarray, y: np.ndarray, precision: float = 0.995) -> float:
    """Highest recall over thresholds (cut between distinct scores) at >= precision."""
    if not (y == 1).any():
        return float("nan")
    order = np.argsort(-p, kind="stable")
    ps, ys = p[order], y[order]
    tp = np.cumsum(ys == 1)
    fp = np.cumsum(ys == 0)
    ok = (tp / (tp + fp) >= precision) & np.r_[ps[1:] != ps[:-1], True]
    return float(tp[ok].max() / (y == 1).sum()) if ok.any() else 0.0


# object size bins (simulator truth size_px in labels.csv): a 2-4 px bird and a distant
# aircraft are the same dot; from ~12 px the silhouette shows
SIZE_BINS = (("< 6 px", 0.0, 6.0), ("6-12 px", 6.0, 12.0), (">= 12 px", 12.0, np.inf))


def bench_table3(model=None, n_per_class=1600, seed=1001, crops_dir=None) -> dict:
    """Table 3 overall and by object size (labels.csv size_px) on a held-out crop set."""
    import pandas as pd

    from skyfix.identify.classify import Classifier
    from skyfix.identify.evaluate import confusion_table, format_table3
    from skyfix.identify.train import load_crop_dir, synthetic_crops

    with tempfile.TemporaryDirectory() as tmp:
        if crops_dir:
            d, source = str(crops_dir), f"{crops_dir} (given)"
        else:
            d = tmp
            source = synthetic_crops(d, n_per_class, seed)
        clf = Classifier(model)
        x, y, files = load_crop_dir(d, clf.input_size)
        p = clf.predict_proba_array(x)
        lab_path = Path(d) / "labels.csv"
        size = None
        if lab_path.is_file():
            lab = pd.read_csv(lab_path).set_index("file")
            rel = [f"{Path(f).parent.name}/{Path(f).name}" for f in files]
            size = lab.loc[rel, "size_px"].to_numpy(float)
            kind = lab.loc[rel, "fine_class"].to_numpy(str)
    t = confusion_table(y == 1, p >= clf.threshold)
    t.update(threshold=clf.threshold, model=str(clf.path), source=source,
             best_recall_at_precision_995=_best_recall(p, y))
    print(format_table3(t))
    if size is not None:
        t["by_size"] = {}
        for name, lo, hi in SIZE_BINS:
            m = (size >= lo) & (size < hi)
            c = confusion_table(y[m] == 1, p[m] >= clf.threshold)
            c["best_recall_at_precision_995"] = _best_recall(p[m], y[m])
            t["by_size"][name] = c
            print(f"\n{name}: {c['n_aircraft']} aircraft, {c['n_other']} other; best recall at "
                  f"precision >= 99.5 %: {100 * c['best_recall_at_precision_995']:.1f} %")
            print(format_table3(c))
        t["false_aircraft_by_kind"] = {
            str(k): f"{int(np.sum((p >= clf.threshold) & (kind == k)))}/{int(np.sum(kind == k))}"
            for k in sorted(set(kind[y == 0]))}
    return t


def bench_tracker(seeds=range(6)) -> dict:
    from skyfix.identify.evaluate import track_metrics
    from skyfix.identify.synthetic import synthetic_detections
    from skyfix.identify.track import nearest_neighbour_tracks, track_detections

    tot = {"kf": {"id_switches": 0, "fragments": 0, "impure_detections": 0, "time_s": 0.0},
           "nn": {"id_switches": 0, "fragments": 0, "impure_detections": 0, "time_s": 0.0}}
    n_det = 0
    for seed in seeds:
        df = synthetic_detections(seed, duration_s=60, fps=10, n_aircraft=3, n_birds=4,
                                  n_insects=2, gaps_s=((20, 22.0),), clutter_per_frame=0.3)
        n_det += len(df)
        air = df.object_id.to_numpy() < 100
        for name, f in (("kf", track_detections), ("nn", nearest_neighbour_tracks)):
            t0 = time.perf_counter()
            out = f(df)
            tot[name]["time_s"] += time.perf_counter() - t0
            m = track_metrics(np.where(air, out.object_id, -1),
                              np.where(air | (out.object_id < 0), out.track_id, -1), out.t_unix_s)
            mall = track_metrics(out.object_id, out.track_id, out.t_unix_s)
            tot[name]["id_switches"] += m["id_switches"]
            tot[name]["fragments"] += m["fragments"]
            tot[name]["impure_detections"] += mall["impure_detections"]
    for v in tot.values():
        v["us_per_detection"] = 1e6 * v.pop("time_s") / n_det
    tot["n_detections"] = n_det
    tot["n_scenes"] = len(list(seeds))
    return tot


def bench_train(n_per_class=3000, n_val_per_class=1500, epochs=24, threads=1,
                workers=2) -> dict:
    """Time the default recipe (``skyfix train --synthetic``): rendering vs training."""
    from skyfix.identify.train import synthetic_crop_sets, train

    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        sets = synthetic_crop_sets(d, n_per_class, n_val_per_class, 0, workers=workers)
        t1 = time.perf_counter()
        rep = train(sets["train_dir"], Path(d) / "m.onnx", epochs=epochs, seed=0,
                    threads=threads, progress=False, val_dir=sets["val_dir"])
        t2 = time.perf_counter()
    rep.update(crop_generation_s=t1 - t0, render_s_per_set=sets["render_s_per_set"],
               total_s=t2 - t0, source=sets["source"], load_after=os.getloadavg())
    return rep


def bench_sim(scenario: str, work: Path, seed=0) -> dict:
    from skyfix.detect import detect_survey
    from skyfix.identify import IdentifyConfig, identify_run
    from skyfix.identify.evaluate import evaluate_identify
    from skyfix.simulate import load_scenario, simulate
    from skyfix.survey import load_survey

    work.mkdir(parents=True, exist_ok=True)
    sim = work / scenario
    if not (sim / "survey.toml").is_file():
        simulate(load_scenario(scenario), sim, seed=seed, progress=False)
    survey = load_survey(sim / "survey.toml")
    out = work / f"{scenario}-out"
    detect_survey(survey, out, progress=False)
    res = {}
    # the paper's band: an elevation circle the landing aircraft crosses, +-2 deg
    for name, cfg in (("track", IdentifyConfig()),
                      ("paper", IdentifyConfig.from_dict(
                          {"method": "paper", "band": {"elevation_deg": 45.0}}))):
        t0 = time.perf_counter()
        identify_run(out, survey, config=cfg, progress=False)
        dt = time.perf_counter() - t0
        r = evaluate_identify(out, sim / "truth")
        r["time_s"] = dt
        res[name] = r
        (work / f"{scenario}-{name}.json").write_text(json.dumps(r, indent=2, default=float))
    return res


# the track decision before 2026-12-12 (no slow / curvature / size-jitter / flicker terms,
# CNN votes at full weight whatever the blob size), for before/after figures
PREVIOUS_DECISION = {"decision": {"w_slow": 0.0, "w_curv": 0.0, "w_jitter": 0.0,
                                  "w_fraction": 0.0, "cnn_full_size_px": 0.0, "w_dot": 0.0,
                                  "net_min_duration_s": 2.0, "confidence_slope": 1.0}}


def bench_eval(out: Path, sim: Path, paper_band_deg: float | None = None,
               compare_model: str | None = None, split_depth: int | None = None) -> dict:
    """identify (current and previous decision, optionally the paper's method) on OUT/detect.

    ``compare_model``: also an older model with its own threshold as the CNN zero point (how
    the decision ran before 2026-12-12 11:30 UTC), e.g. the previous default.onnx.
    ``split_depth``: also the tracker with ``split_depth`` (tracks cut where their motion
    changes; the default config uses split_depth 6, so pass 0 to compare without).
    """
    from skyfix.identify import IdentifyConfig, identify_run
    from skyfix.identify.evaluate import evaluate_identify

    configs = [("current", IdentifyConfig()),
               ("previous", IdentifyConfig.from_dict(PREVIOUS_DECISION))]
    if compare_model:
        configs.append((f"model {Path(compare_model).name}", IdentifyConfig.from_dict(
            {"model": str(compare_model),
             "decision": {"cnn_reference_prob": 0.0, "cnn_dot_reference_prob": 0.0}})))
    if split_depth is not None:
        configs.append((f"tracker split_depth {split_depth}", IdentifyConfig.from_dict(
            {"tracker": {"split_depth": split_depth}})))
    if paper_band_deg is not None:
        configs.append(("paper", IdentifyConfig.from_dict(
            {"method": "paper", "band": {"elevation_deg": paper_band_deg}})))
    res = {}
    for name, cfg in configs:
        t0 = time.perf_counter()
        identify_run(out, sim / "survey.toml", config=cfg, progress=False)
        r = evaluate_identify(out, sim / "truth")
        r["time_s"] = time.perf_counter() - t0
        res[name] = r
    identify_run(out, sim / "survey.toml", progress=False)  # leave the current result on disk
    return res


def bench_stage_time(out: Path, model=None) -> dict:
    """Seconds per part of identify on the detections of run folder ``out`` (every site,
    one process, nothing written): Parquet read, tracker, track features, crop decode +
    CNN, decision, gated path, merged blobs, and identify_site in all."""
    import skyfix.identify.run as R
    from skyfix.identify.classify import Classifier
    from skyfix.identify.config import IdentifyConfig

    cfg = IdentifyConfig()
    clf = Classifier(model or cfg.model, threads=cfg.threads)
    acc: dict[str, float] = {}

    def timed(name, f):
        def g(*args, **kw):
            t0 = time.perf_counter()
            try:
                return f(*args, **kw)
            finally:
                acc[name] = acc.get(name, 0.0) + time.perf_counter() - t0
        return g

    saved = {n: getattr(R, n) for n in ("track_with_still_pieces", "track_features",
                                        "decide_tracks", "gated_path", "merged_blobs")}
    saved_pp = Classifier.predict_proba
    res = {}
    try:
        for n, f in saved.items():
            setattr(R, n, timed(n, f))
        Classifier.predict_proba = timed("crops_decode_and_cnn", saved_pp)
        sites = sorted(p.name for p in (out / "detect").iterdir() if p.is_dir())
        for site in sites:
            acc.clear()
            t0 = time.perf_counter()
            df = R._read_site(out, site)
            t1 = time.perf_counter()
            dets, tracks = R.identify_site(df, cfg, clf, site=site)
            t2 = time.perf_counter()
            res[site] = {"detections": len(df), "tracks": len(tracks), "read_s": t1 - t0,
                         **{k + "_s": v for k, v in acc.items()}, "identify_site_s": t2 - t1,
                         "total_s": t2 - t0}
    finally:
        for n, f in saved.items():
            setattr(R, n, f)
        Classifier.predict_proba = saved_pp
    return res


def same_outputs(a: Path, b: Path) -> list[str]:
    """Assert two identify folders (OUT/identify) hold the same tables, bit for bit: every
    ``<site>.parquet`` and ``<site>_tracks.csv`` (pandas assert_frame_equal, check_exact) and
    the ``skyfix:complete`` flag. Returns one line per table."""
    import pandas as pd
    import pyarrow.parquet as pq
    from pandas.testing import assert_frame_equal

    names = sorted(p.name for p in a.iterdir() if p.suffix in (".parquet", ".csv"))
    other = sorted(p.name for p in b.iterdir() if p.suffix in (".parquet", ".csv"))
    assert names == other, (names, other)
    lines = []
    for n in names:
        read = pd.read_parquet if n.endswith(".parquet") else pd.read_csv
        x, y = read(a / n), read(b / n)
        assert_frame_equal(x, y, check_exact=True)
        if n.endswith(".parquet"):
            fa, fb = (pq.read_schema(d / n).metadata.get(b"skyfix:complete") for d in (a, b))
            assert fa == fb, (n, fa, fb)
        lines.append(f"{n}: identical ({len(x)} rows x {x.shape[1]} columns)")
    return lines


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--model", default=None)
    ap.add_argument("--train", action="store_true")
    ap.add_argument("--sim", default=None, help="built-in scenario name")
    ap.add_argument("--work", default="/tmp/bench-identify")
    ap.add_argument("--skip-basic", action="store_true")
    ap.add_argument("--eval", nargs="*", default=[], metavar="OUT:SIMDIR",
                    help="existing detections OUT/detect and simulator folder SIMDIR")
    ap.add_argument("--paper-band", type=float, default=None,
                    help="--eval: also the paper's method, band at this elevation (deg)")
    ap.add_argument("--compare-model", default=None, metavar="OLD.onnx",
                    help="--eval: also this model with its own threshold as zero point")
    ap.add_argument("--split-depth", type=int, default=None,
                    help="--eval: also the tracker with this split_depth (0: no split; the "
                         "default config splits)")
    ap.add_argument("--crops", default=None, help="held-out crop set for Table 3 (else "
                    "1600 per class from the simulator, seed 1001)")
    ap.add_argument("--stage-time", nargs="*", default=[], metavar="OUT",
                    help="seconds per part of identify on the detections OUT/detect "
                         "(nothing written)")
    ap.add_argument("--same", nargs=2, default=None, metavar=("IDENTIFY_A", "IDENTIFY_B"),
                    help="assert two OUT/identify folders hold identical tables, then exit")
    a = ap.parse_args()
    if a.same:
        for line in same_outputs(Path(a.same[0]), Path(a.same[1])):
            print(line)
        print("identical")
        return
    print(f"# identify bench {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}; {machine()}")
    if not a.skip_basic:
        print("speed", json.dumps(bench_speed(a.model)))
        t = bench_table3(a.model, crops_dir=a.crops)
        print("table3", json.dumps({k: t[k] for k in ("tp", "fn", "fp", "tn", "recall_aircraft",
                                                      "precision_aircraft", "accuracy",
                                                      "threshold",
                                                      "best_recall_at_precision_995",
                                                      "source", "by_size",
                                                      "false_aircraft_by_kind") if k in t},
                                       default=float))
        print("tracker", json.dumps(bench_tracker()))
    if a.train:
        print("train", json.dumps(bench_train(), default=str))
    for out in a.stage_time:
        for site, v in bench_stage_time(Path(out), a.model).items():
            print(f"stage-time {out} {site}: " + json.dumps(
                {k: round(x, 3) if isinstance(x, float) else x for k, x in v.items()}),
                flush=True)
    for pair in a.eval:
        out, sim = pair.split(":", 1)
        r = bench_eval(Path(out), Path(sim), a.paper_band, a.compare_model, a.split_depth)
        for name, v in r.items():
            d = v["detections"]
            print(f"eval {Path(sim).name} {name}: detection precision {d['precision_aircraft']:.4f} "
                  f"recall {d['recall_aircraft']:.4f} (tp {d['tp']} fp {d['fp']} fn {d['fn']}); "
                  f"tracks {json.dumps(v['tracks'])}; {v['time_s']:.1f} s", flush=True)
    if a.sim:
        r = bench_sim(a.sim, Path(a.work))
        for name, v in r.items():
            d = v["detections"]
            print(f"sim {a.sim} {name}: detection precision {d['precision_aircraft']:.4f} "
                  f"recall {d['recall_aircraft']:.4f} (tp {d['tp']} fp {d['fp']} fn {d['fn']}); "
                  f"tracks {json.dumps(v['tracks'])}; {v['time_s']:.1f} s")


if __name__ == "__main__":
    main()
