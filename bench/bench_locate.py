"""Benchmark of `locate` (issue 6): accuracy against simulator truth and speed vs decoding.

    python bench/bench_locate.py [--out DIR] [--scenarios atsugi crossing three_sites]
                                 [--speed-seconds 60] [--no-speed]
    python bench/bench_locate.py --fuse-only DEMO_DIR [DEMO_DIR ...] [--true-camera C]
                                 [--fuse-set KEY=VALUE ...]

Accuracy: for each scenario, simulate (seed 0), run locate, and report RMS errors (vertical,
horizontal, 3D) by the aircraft's largest distance to the sites, next to the paper's
two-site formula (eqs. 3-5, NTP stamps, height from site A) on the same rays, plus the clock
offsets against truth. The along-track part of the error is reported too: the simulator's
truth is the aircraft's reference point, while a camera sees the silhouette's centroid.

Fuse only (``--fuse-only``): re-run fusion alone on the cached identify tables of finished
``skyfix demo -o DIR`` folders (DIR/survey with its truth, DIR/run), so that fusion is
measured apart from detect and identify (which change independently): clock offsets against
truth (estimated, sigma = statistical (+) aspect (+) cross-track), the objects' apparent
lags, 3D RMS by range, mean NEES (3D) and along the mean line of sight. ``--true-camera C``
re-projects site C's detections through its true camera (truth/sites.toml), to measure
fusion apart from a deliberately wrong camera.toml. ``--fuse-set aspect_model='"none"'``
overrides a ``[fuse]`` key (a TOML value) on top of the survey's table, to compare settings
on the same tables.

Speed: a 2-site atsugi survey lengthened to ``--speed-seconds`` s at 960x960; wall time of
locate (detect + identify + fuse) against the wall time of only decoding its videos
(skyfix.video.VideoReader, the same number of processes as detect uses).
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace
from pathlib import Path

import numpy as np
import pandas as pd


def _decode(path: str) -> int:
    from skyfix.video import VideoReader

    n = 0
    with VideoReader(path) as r:
        for _ in r:
            n += 1
    return n


def oracle_identify(run: Path, oracle: Path, truth, max_extra_px: float = 2.0) -> None:
    """Label ``run``'s detections from the simulator's truth into ``oracle/identify``.

    BENCHMARK ONLY, to measure fusion apart from identification: a detection is the aircraft
    when its barycentre lies inside that frame's true aircraft bounding box (+ max_extra_px);
    one detection per object and frame (the nearest to the true centroid); track_id = the
    object id. Everything else gets track_id -1, class "other".
    """
    (oracle / "identify").mkdir(parents=True, exist_ok=True)
    for site, lab in truth.labels.items():
        det = pd.concat([pd.read_parquet(p) for p in sorted((run / "detect" / site).glob("*.parquet"))],
                        ignore_index=True).drop(columns=["crop_png"], errors="ignore")
        lab = lab[(lab["class"] == "aircraft") & lab["visible"]]
        m = det.reset_index().merge(lab, on="frame_index", suffixes=("", "_t"))
        cu = m["centroid_u_px"] if "centroid_u_px" in m else m["u_px_t"]
        cv = m["centroid_v_px"] if "centroid_v_px" in m else m["v_px_t"]
        inside = ((m.u_px >= m.bbox_x_px_t - max_extra_px)
                  & (m.u_px <= m.bbox_x_px_t + m.bbox_w_px_t + max_extra_px)
                  & (m.v_px >= m.bbox_y_px_t - max_extra_px)
                  & (m.v_px <= m.bbox_y_px_t + m.bbox_h_px_t + max_extra_px))
        m = m[inside].assign(d=np.hypot(m.u_px - cu, m.v_px - cv)[inside])
        best = m.sort_values("d").groupby(["frame_index", "object_id"]).head(1)
        det["track_id"] = np.int64(-1)
        det["class"] = "other"
        det["confidence"] = 1.0
        det.loc[best["index"].to_numpy(), "track_id"] = best["object_id"].to_numpy(np.int64)
        det.loc[best["index"].to_numpy(), "class"] = "aircraft"
        det.to_parquet(oracle / "identify" / f"{site}.parquet", index=False)


def accuracy(name: str, root: Path, seed: int = 0, oracle: bool = False) -> dict:
    from skyfix.fuse import fuse_run
    from skyfix.fuse.evaluate import summarize_errors, trajectory_errors
    from skyfix.pipeline import locate, paper_method_points
    from skyfix.simulate import load_scenario, read_truth, simulate
    from skyfix.survey import load_survey

    scen = load_scenario(name)
    t0 = time.perf_counter()
    survey_toml = root / name / "survey" / "survey.toml"
    if not (survey_toml.is_file() and (root / name / "survey" / "truth" / "sites.toml").is_file()):
        simulate(scen, root / name / "survey", seed=seed)
    t_sim = time.perf_counter() - t0
    res = locate(survey_toml, root / name / "run", progress=False)
    survey = load_survey(survey_toml)
    truth = read_truth(root / name / "survey" / "truth")
    run = root / name / "run"
    traj = res.trajectory
    timings = dict(res.timings_s)
    if oracle:
        run = root / name / "run_oracle_identify"
        oracle_identify(root / name / "run", run, truth)
        t0 = time.perf_counter()
        traj = fuse_run(run, survey)
        timings = {"fuse": time.perf_counter() - t0}
    if not len(traj):
        return {"name": name, "empty": True, "timings": timings, "sites": len(survey.sites),
                "oracle": oracle}
    offs = pd.read_csv(run / "fuse" / "clock_offsets.csv")
    ref = offs.loc[offs.reference.astype(bool), "site"].iloc[0]
    t_off = truth.clock_offsets_s[ref]
    err = trajectory_errors(traj, truth, sites_enu=survey.sites_enu, time_offset_s=t_off)
    ours = summarize_errors(err)
    paper = paper_method_points(run, survey, traj)
    perr = trajectory_errors(traj, truth, sites_enu=survey.sites_enu, time_offset_s=t_off,
                             points=paper)
    finite = np.isfinite(perr.err_3d_m.to_numpy())
    theirs = summarize_errors(perr[finite])
    # along-track / cross-track split of our error
    v = traj[["ve_mps", "vn_mps", "vu_mps"]].to_numpy(float)
    tv = traj.set_index(["track_id", "t_unix_s"])
    idx = pd.MultiIndex.from_arrays([err.track_id, err.t_unix_s])
    vv = tv.loc[idx, ["ve_mps", "vn_mps", "vu_mps"]].to_numpy(float)
    u = vv / np.linalg.norm(vv, axis=1, keepdims=True)
    E = err[["err_east_m", "err_north_m", "err_up_m"]].to_numpy(float)
    along = (E * u).sum(1)
    clock = [(r.site, 1e3 * r.offset_s, 1e3 * r.sigma_s,
              1e3 * (truth.clock_offsets_s[r.site] - t_off), r.status) for r in offs.itertuples()]
    del v
    return {"name": name, "ours": ours, "paper": theirs, "paper_nonfinite": int((~finite).sum()),
            "clock": clock, "along_mean_m": float(np.mean(along)) if len(along) else np.nan,
            "n_tracks": int(traj.track_id.nunique()) if len(traj) else 0,
            "timings": timings, "simulate_s": t_sim, "sites": len(survey.sites),
            "oracle": oracle, "empty": False}


class _ScenarioAircraft:
    """A simulator path as a skyfix.fuse.synthetic aircraft (duck-typed)."""

    def __init__(self, scen, ac):
        from skyfix.simulate.paths import make_path

        self.path = make_path(ac.path, scen.runway, scen.origin, scen.start_unix_s)
        self.t_start_s, self.t_end_s = ac.t_start_s, min(ac.t_end_s, scen.duration_s)
        self.wingspan_m = ac.wingspan_m

    def position(self, t):
        return self.path.position_enu(t)


def synthetic_accuracy(name: str, seeds=range(5), sigma_px: float = 0.5,
                       wander: float = 0.0) -> dict:
    """Fusion alone on synthetic ray tracks in the scenario's geometry (sites, paths,
    clock offsets), pixel noise ``sigma_px``, 1% dropped frames, one bird per site, and
    optionally an extended object's centroid wander (fraction of the blob size; fusion is
    then configured with the same ``sigma_size_fraction``, else with none)."""
    from skyfix.fuse import FuseConfig, fuse_tracks, tracks_from_table
    from skyfix.fuse.evaluate import summarize_errors
    from skyfix.fuse.synthetic import T0_UNIX_S, SceneSpec, make_scene
    from skyfix.simulate import load_scenario
    from skyfix.triangulate import paper_forward_intersection

    scen = load_scenario(name)
    sites = {s.name: tuple(map(float, s.position_enu)) for s in scen.sites}
    offs = {s.name: s.clock_offset_s for s in scen.sites}
    acs = [_ScenarioAircraft(scen, a) for a in scen.aircraft]
    names = list(sites)
    O = np.array([sites[n] for n in names])
    rows, prow, clock = [], [], []
    t_fuse = []
    for seed in seeds:
        spec = SceneSpec(sites, acs, duration_s=scen.duration_s, fps=scen.fps,
                         clock_offsets_s=offs, sigma_px=sigma_px, drop_fraction=0.01,
                         false_tracks_per_site=1, max_range_m=2500.0,
                         centroid_wander_fraction=wander)
        tables, truth, cams = make_scene(spec, seed=seed)
        cfg = FuseConfig(sigma_size_fraction=wander)
        tracks = []
        for s_, df in tables.items():
            tracks += tracks_from_table(df, s_, cams[s_], cfg)
        t0 = time.perf_counter()
        res = fuse_tracks(tracks, names, O, cfg)
        t_fuse.append(time.perf_counter() - t0)
        ref = res.offsets.loc[res.offsets.reference, "site"].iloc[0]
        for r in res.offsets.itertuples():
            clock.append((r.site, 1e3 * (r.offset_s - (offs[r.site] - offs[ref])), 1e3 * r.sigma_s,
                          r.status))
        for ft in res.tracks:
            oid = int(tables[next(iter(ft.members))].pipe(
                lambda d: d[d.track_id == (ft.members[next(iter(ft.members))].track_id
                                           if not isinstance(ft.members[next(iter(ft.members))].track_id, tuple)
                                           else ft.members[next(iter(ft.members))].track_id[0])].object_id.iloc[0]))
            g = truth[truth.object_id == oid]
            tt = ft.t_s - offs[ref]
            P = np.column_stack([np.interp(tt, g.t_unix_s, g[c]) for c in ("east_m", "north_m", "up_m")])
            rmax = np.linalg.norm(P[:, None] - O[None], axis=-1).max(-1)
            e = ft.p_enu - P
            rows.append(pd.DataFrame({"err_up_m": e[:, 2], "err_h_m": np.hypot(e[:, 0], e[:, 1]),
                                      "err_3d_m": np.linalg.norm(e, axis=-1),
                                      "sigma_m": np.sqrt(np.trace(ft.cov_p, axis1=1, axis2=2)),
                                      "range_max_m": rmax}))
            ra = ft.members[names[0]].sample(ft.t_s, cfg.max_gap_s)[0] if names[0] in ft.members else None
            rb = ft.members[names[1]].sample(ft.t_s, cfg.max_gap_s)[0] if names[1] in ft.members else None
            if ra is not None and rb is not None:
                pp = paper_forward_intersection(O[0], O[1], np.degrees(np.arctan2(ra[:, 0], ra[:, 1])),
                                                np.degrees(np.arcsin(np.clip(ra[:, 2], -1, 1))),
                                                np.degrees(np.arctan2(rb[:, 0], rb[:, 1])))
                ep = pp - P
                ok = np.isfinite(ep).all(1)
                prow.append(pd.DataFrame({"err_up_m": ep[ok, 2], "err_h_m": np.hypot(ep[ok, 0], ep[ok, 1]),
                                          "err_3d_m": np.linalg.norm(ep[ok], axis=-1),
                                          "sigma_m": np.nan, "range_max_m": rmax[ok]}))
    del T0_UNIX_S
    err = pd.concat(rows, ignore_index=True)
    perr = pd.concat(prow, ignore_index=True) if prow else err.iloc[:0]
    return {"ours": summarize_errors(err), "paper": summarize_errors(perr), "clock": clock,
            "fuse_s": float(np.median(t_fuse)), "n_seeds": len(list(seeds)), "sites": len(names)}


def speed(root: Path, seconds: float, workers: int | None) -> dict:
    from skyfix.pipeline import locate
    from skyfix.simulate import load_scenario, simulate
    from skyfix.survey import load_survey

    scen = load_scenario("atsugi")
    scen = replace(scen, duration_s=float(seconds))
    sim = simulate(scen, root / "speed" / "survey", seed=1)
    survey = load_survey(sim.survey_path)
    videos = [str(v.video) for s in survey.sites for v in s.videos]
    n_proc = workers or min(len(videos), os.cpu_count() or 1)
    t0 = time.perf_counter()
    with ProcessPoolExecutor(n_proc) as ex:
        frames = sum(ex.map(_decode, videos))
    t_decode = time.perf_counter() - t0
    t0 = time.perf_counter()
    res = locate(sim.survey_path, root / "speed" / "run", workers=workers, progress=False)
    t_locate = time.perf_counter() - t0
    return {"frames": frames, "decode_s": t_decode, "locate_s": t_locate,
            "ratio": t_locate / t_decode, "timings": res.timings_s, "processes": n_proc}


def fuse_only(root: Path, true_cameras=(), overrides: dict | None = None) -> dict:
    """Fusion alone on a finished demo folder's identify tables, against its truth."""
    import tomllib

    from skyfix.camera import camera_from_dict
    from skyfix.fuse import FuseConfig, fuse_tracks, tracks_from_table
    from skyfix.fuse.evaluate import summarize_errors, trajectory_errors
    from skyfix.fuse.run import _camera_for_sigma, resolve_config, trajectory_table
    from skyfix.simulate import read_truth
    from skyfix.survey import load_survey

    root = Path(root)
    survey = load_survey(root / "survey" / "survey.toml")
    cfg: FuseConfig = resolve_config(survey, None)
    if overrides:
        cfg = FuseConfig.from_dict({**survey.extra.get("fuse", {}), **overrides},
                                   "--fuse-set")
    st = tomllib.loads((root / "survey" / "truth" / "sites.toml").read_text())
    tracks = []
    for site in survey.sites:
        df = pd.read_parquet(root / "run" / "identify" / f"{site.name}.parquet")
        cam = _camera_for_sigma(site, root / "run")
        if site.name in true_cameras:
            cam = camera_from_dict(st["sites"][site.name]["camera_true"])
            ray = cam.pixel_to_ray_enu(df.u_px.to_numpy(float), df.v_px.to_numpy(float))
            df = df.assign(ray_e=ray[:, 0], ray_n=ray[:, 1], ray_u=ray[:, 2])
        tracks += tracks_from_table(df, site.name, cam, cfg)
    t0 = time.perf_counter()
    res = fuse_tracks(tracks, [s.name for s in survey.sites], survey.sites_enu, cfg)
    t_fuse = time.perf_counter() - t0
    truth = read_truth(root / "survey" / "truth")
    offs = res.offsets
    ref = offs.loc[offs.reference, "site"].iloc[0]
    t_off = truth.clock_offsets_s[ref]
    traj = trajectory_table(res, survey)
    err = trajectory_errors(traj, truth, sites_enu=survey.sites_enu, time_offset_s=t_off)
    nees, nees_los = [], []
    for ft in res.tracks:
        e = err[err.track_id == ft.track_id]
        if not len(e):
            continue
        i = np.searchsorted(ft.t_s, e.t_unix_s.to_numpy())
        E = e[["err_east_m", "err_north_m", "err_up_m"]].to_numpy(float)
        P = ft.cov_p[i]
        nees.append(np.einsum("ni,nij,nj->n", E, np.linalg.inv(P), E))
        los = ft.p_enu[i][:, None] - survey.sites_enu[None]
        u = (los / np.linalg.norm(los, axis=-1, keepdims=True)).mean(1)
        u /= np.linalg.norm(u, axis=-1, keepdims=True)
        nees_los.append((E * u).sum(1) ** 2 / np.einsum("ni,nij,nj->n", u, P, u))
    clock = [(r.site, 1e3 * r.offset_s, 1e3 * r.sigma_s,
              1e3 * getattr(r, "sigma_aspect_s", np.nan),
              1e3 * getattr(r, "sigma_cross_s", np.nan),
              1e3 * (truth.clock_offsets_s[r.site] - t_off), r.status) for r in offs.itertuples()]
    lags = [(int(r.track_id), r.site, 1e3 * r.apparent_lag_s)
            for r in res.association.drop_duplicates(["track_id", "site"]).itertuples()
            if "apparent_lag_s" in res.association and r.apparent_lag_s != 0]
    return {"name": root.name, "summary": summarize_errors(err), "clock": clock, "lags": lags,
            "nees": float(np.mean(np.concatenate(nees))) if nees else np.nan,
            "nees_los": float(np.mean(np.concatenate(nees_los))) if nees_los else np.nan,
            "n_tracks": len(res.tracks), "fuse_s": t_fuse}


def _fuse_only_lines(r: dict, true_cameras) -> list[str]:
    s = r["summary"].set_index("within_m")

    def g(w):
        return f"{s.loc[w, 'rms_3d_m']:.2f}" if w in s.index and s.loc[w, "n"] else "-"
    tc = f", true camera for {', '.join(true_cameras)}" if true_cameras else ""
    out = [f"- {r['name']}{tc}: {r['n_tracks']} track(s); 3D RMS <= 250 m {g(250.0)}, <= 500 m "
           f"{g(500.0)}, <= 1000 m {g(1000.0)}, all {g(np.inf)} m; NEES {r['nees']:.2f} "
           f"(along the lines of sight {r['nees_los']:.2f}); fuse {r['fuse_s']:.1f} s"]
    for site, est, sig, asp, cross, true, stt in r["clock"]:
        if stt != "reference":
            out.append(f"  - clock {site}: {est:+.2f} ms +- {sig:.2f} (aspect part {asp:.2f}, "
                       f"cross-track {cross:.2f}), true {true:+.2f}, error {est - true:+.2f} ms "
                       f"({stt})")
    if r["lags"]:
        out.append("  - apparent lags: " + ", ".join(f"track {t} {s_} {v:+.1f} ms"
                                                     for t, s_, v in r["lags"]))
    return out


def _table(df: pd.DataFrame, sigma: bool = True) -> list[str]:
    out = []
    for r in df.itertuples():
        w = "all" if not np.isfinite(r.within_m) else f"<= {r.within_m:.0f} m"
        if r.n == 0:
            out.append(f"| {w} | 0 | - | - | - | - |")
        else:
            sg = f"{r.rms_sigma_m:.2f}" if sigma else "-"
            out.append(f"| {w} | {r.n} | {r.rms_vertical_m:.2f} | {r.rms_horizontal_m:.2f} | "
                       f"{r.rms_3d_m:.2f} | {sg} |")
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="/tmp/skyfix-bench-locate")
    ap.add_argument("--scenarios", nargs="*", default=["atsugi", "crossing", "three_sites"])
    ap.add_argument("--speed-seconds", type=float, default=60.0)
    ap.add_argument("--no-speed", action="store_true")
    ap.add_argument("--synthetic", nargs="*", default=["atsugi", "crossing", "three_sites"],
                    help="scenarios whose geometry is used for synthetic ray tracks")
    ap.add_argument("--workers", type=int, default=None)
    ap.add_argument("--fuse-only", nargs="+", metavar="DEMO_DIR",
                    help="only re-run fusion on finished `skyfix demo -o DIR` folders")
    ap.add_argument("--true-camera", nargs="*", default=[], metavar="SITE",
                    help="with --fuse-only: re-project these sites through their true camera")
    ap.add_argument("--fuse-set", nargs="*", default=[], metavar="KEY=VALUE",
                    help="with --fuse-only: [fuse] keys (TOML values) over the survey's")
    args = ap.parse_args(argv)
    if args.fuse_only:
        import tomllib

        over = {}
        for kv in args.fuse_set:
            key, eq, value = kv.partition("=")
            try:
                over[key.strip()] = tomllib.loads(f"v = {value}")["v"]
            except tomllib.TOMLDecodeError:
                eq = ""
            if not eq or not key.strip():
                ap.error(f"--fuse-set {kv!r}: expected KEY=VALUE with a TOML value "
                         "(strings quoted: aspect_model='\"none\"')")
        lines = [f"fuse settings over the surveys': {over}"] if over else []
        for d in args.fuse_only:
            lines += _fuse_only_lines(fuse_only(Path(d), tuple(args.true_camera), over),
                                      args.true_camera)
        print("\n".join(lines))
        return 0
    root = Path(args.out)
    root.mkdir(parents=True, exist_ok=True)
    lines = [f"machine: {platform.node()} {platform.machine()}, {os.cpu_count()} cores, "
             f"Python {platform.python_version()}; {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}"]
    variants = [(n, 0.0) for n in args.synthetic]
    if "atsugi" in args.synthetic:
        variants.insert(1, ("atsugi", 0.08))
    for name, wander in variants:
        r = synthetic_accuracy(name, wander=wander)
        extra = f", centroid wander {wander:g} of the blob size" if wander else ""
        lines += ["", f"### {name}: fusion alone on synthetic ray tracks ({r['sites']} sites, "
                      f"the scenario's sites, paths and clock offsets, 0.5 px noise{extra}, "
                      f"{r['n_seeds']} seeds pooled; fuse {r['fuse_s']:.1f} s per run)", "",
                  "| aircraft within | epochs | vertical RMS m | horizontal RMS m | 3D RMS m | "
                  "reported sigma_m (RMS) |", "|---|---|---|---|---|---|"]
        lines += _table(r["ours"])
        lines += ["", "paper's formula on the same rays (site clocks as stamped):", "",
                  "| aircraft within | epochs | vertical RMS m | horizontal RMS m | 3D RMS m | - |",
                  "|---|---|---|---|---|---|"]
        lines += _table(r["paper"], sigma=False)
        cl = pd.DataFrame(r["clock"], columns=["site", "err_ms", "sigma_ms", "status"])
        for site, g in cl.groupby("site"):
            est = g[g.status == "estimated"]
            lines.append(f"- clock {site}: status {', '.join(sorted(set(g.status)))}"
                         + (f"; |error| max {est.err_ms.abs().max():.2f} ms, RMS "
                            f"{np.sqrt(np.mean(est.err_ms ** 2)):.2f} ms, reported sigma median "
                            f"{est.sigma_ms.median():.2f} ms" if len(est) else ""))
        print("\n".join(lines[-25:]), flush=True)
    for name in args.scenarios:
        for oracle in (False, True):
            r = accuracy(name, root, oracle=oracle)
            how = ("identify bypassed: detections labelled from truth" if oracle
                   else "end to end: detect, identify, fuse")
            if r["empty"]:
                lines += ["", f"### {name} ({how}): no aircraft located", ""]
                print("\n".join(lines[-3:]), flush=True)
                continue
            lines += ["", f"### {name} ({how}; {r['sites']} sites, {r['n_tracks']} located track(s))", "",
                      "skyfix (N-view, clock offsets estimated, RTS smoothed):", "",
                      "| aircraft within | epochs | vertical RMS m | horizontal RMS m | 3D RMS m | "
                      "reported sigma_m (RMS) |", "|---|---|---|---|---|---|"]
            lines += _table(r["ours"])
            lines += ["", f"paper's formula (eqs. 3-5, NTP stamps) on the same rays"
                          f" ({r['paper_nonfinite']} epochs without a finite point):", "",
                      "| aircraft within | epochs | vertical RMS m | horizontal RMS m | 3D RMS m | - |",
                      "|---|---|---|---|---|---|"]
            lines += _table(r["paper"], sigma=False)
            lines += ["", f"mean along-track error {r['along_mean_m']:+.2f} m", "",
                      "| site | estimated ms | sigma ms | true ms | error ms | status |",
                      "|---|---|---|---|---|---|"]
            for site, est, sig, true, st in r["clock"]:
                lines.append(f"| {site} | {est:+.2f} | {sig:.2f} | {true:+.2f} | {est - true:+.2f} | {st} |")
            lines.append("")
            lines.append("times: simulate (or reuse) %.1f s, " % r["simulate_s"]
                         + ", ".join(f"{k} {v:.1f} s" for k, v in r["timings"].items()))
            print("\n".join(lines[-40:]), flush=True)
    if not args.no_speed:
        s = speed(root, args.speed_seconds, args.workers)
        lines += ["", f"### speed: 2-site atsugi survey, {args.speed_seconds:g} s at 960x960 "
                      f"({s['frames']} frames)", "",
                  f"decode only ({s['processes']} processes): {s['decode_s']:.1f} s; locate: "
                  f"{s['locate_s']:.1f} s (" + ", ".join(f"{k} {v:.1f} s"
                                                        for k, v in s["timings"].items())
                  + f"); ratio {s['ratio']:.2f}x (target <= 1.5x)"]
    print("\n".join(lines))
    (root / "bench_locate.md").write_text("\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
