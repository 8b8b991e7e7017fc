"""Benchmarks of the identify stage (results go to BENCHMARKS.md, section "## identify").

    python bench/bench_identify.py                       # speed, Table 3, tracker
    python bench/bench_identify.py --train               # also time training the default recipe
    python bench/bench_identify.py --sim atsugi --work /tmp/bench-id   # simulator survey:
        simulate -> detect -> identify (track method and paper method) -> evaluate vs truth
    python bench/bench_identify.py --skip-basic --eval OUT:SIMDIR [OUT:SIMDIR ...]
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


def bench_table3(model=None, n_per_class=1600, seed=1001, crops_dir=None) -> dict:
    from skyfix.identify.evaluate import evaluate_crops, format_table3
    from skyfix.identify.train import synthetic_crops

    with tempfile.TemporaryDirectory() as tmp:
        if crops_dir:
            d, source = str(crops_dir), f"{crops_dir} (given)"
        else:
            d = tmp
            source = synthetic_crops(d, n_per_class, seed)
        t = evaluate_crops(d, model)
        # also the best recall at precision >= 99.5 % (threshold sweep)
        from skyfix.identify.classify import Classifier
        from skyfix.identify.train import load_crop_dir

        clf = Classifier(model)
        x, y, _ = load_crop_dir(d, clf.input_size)
        p = clf.predict_proba_array(x)
    order = np.argsort(-p)
    tp = np.cumsum(y[order] == 1)
    fp = np.cumsum(y[order] == 0)
    prec = tp / (tp + fp)
    ok = prec >= 0.995
    t["best_recall_at_precision_995"] = float(tp[ok].max() / (y == 1).sum()) if ok.any() else 0.0
    t["source"] = source
    print(format_table3(t))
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


def bench_train(n_per_class=3000, epochs=24, threads=1) -> dict:
    from skyfix.identify.train import synthetic_crops, train

    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        source = synthetic_crops(Path(d) / "crops", n_per_class, 0)
        t1 = time.perf_counter()
        rep = train(Path(d) / "crops", Path(d) / "m.onnx", epochs=epochs, seed=0, threads=threads,
                    progress=False)
        t2 = time.perf_counter()
    rep.update(crop_generation_s=t1 - t0, total_s=t2 - t0, source=source)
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


def bench_eval(out: Path, sim: Path, paper_band_deg: float | None = None) -> dict:
    """identify (current and previous decision, optionally the paper's method) on OUT/detect."""
    from skyfix.identify import IdentifyConfig, identify_run
    from skyfix.identify.evaluate import evaluate_identify

    configs = [("current", IdentifyConfig()),
               ("previous", IdentifyConfig.from_dict(PREVIOUS_DECISION))]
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
    ap.add_argument("--crops", default=None, help="held-out crop set for Table 3 (else "
                    "1600 per class from the simulator, seed 1001)")
    a = ap.parse_args()
    print(f"# identify bench {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}; {machine()}")
    if not a.skip_basic:
        print("speed", json.dumps(bench_speed(a.model)))
        t = bench_table3(a.model, crops_dir=a.crops)
        print("table3", json.dumps({k: t[k] for k in ("tp", "fn", "fp", "tn", "recall_aircraft",
                                                      "precision_aircraft", "accuracy",
                                                      "threshold",
                                                      "best_recall_at_precision_995",
                                                      "source")}))
        print("tracker", json.dumps(bench_tracker()))
    if a.train:
        print("train", json.dumps(bench_train(), default=str))
    for pair in a.eval:
        out, sim = pair.split(":", 1)
        r = bench_eval(Path(out), Path(sim), a.paper_band)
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
