"""Render a scenario into a survey (format v1) plus ``truth/``; read the truth back.

Layout written by :func:`simulate` (see ``docs/architecture.md``)::

    DIR/survey.toml                 survey format v1 (+ [runway], + [simulator])
    DIR/<site>/camera.toml          the camera as *written* (install errors not applied)
    DIR/<site>/seg-0001.mp4         H.264 video (+ seg-0001.frames.csv, the site's clock)
    DIR/truth/trajectories.csv      aircraft, true time, at every frame time of any site
    DIR/truth/<site>/labels.parquet per site and frame, every object drawn
    DIR/truth/sites.toml            clocks, dropped frames, true cameras
    DIR/truth/scenario.toml         copy of the scenario

Clock convention: a frames.csv stamp = true time + clock_offset_s + drift + jitter. Dropped
frames leave gaps in true time; frame_index stays contiguous.
"""

from __future__ import annotations

import os
import shutil
import sys
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from skyfix.camera import camera_from_dict
from skyfix.errors import ConfigError, DataError
from skyfix.frames import enu_to_geodetic
from skyfix.fsutil import ensure_output_dir
from skyfix.simulate.scenario import Scenario, load_scenario

__all__ = ["simulate", "SimulationResult", "read_truth", "Truth", "site_frame_times",
           "LABEL_COLUMNS", "TRAJECTORY_TRUTH_COLUMNS"]

LABEL_COLUMNS = ("frame_index", "video", "t_true_unix_s", "object_id", "class", "fine_class",
                 "u_px", "v_px", "size_px", "bbox_x_px", "bbox_y_px", "bbox_w_px", "bbox_h_px",
                 "visible", "range_m", "centroid_u_px", "centroid_v_px", "contrast",
                 "visible_fraction")
TRAJECTORY_TRUTH_COLUMNS = ("object_id", "kind", "t_unix_s", "east_m", "north_m", "up_m",
                            "lat_deg", "lon_deg", "alt_m", "ve_mps", "vn_mps", "vu_mps")


@dataclass(frozen=True)
class SimulationResult:
    """Paths written by :func:`simulate` and a few counts."""

    survey_path: Path
    truth_dir: Path
    n_frames: dict = field(default_factory=dict)      # site -> frames written
    wall_s: float = 0.0
    timing: dict = field(default_factory=dict)        # site -> {init_s, loop_s}


@dataclass
class Truth:
    """Ground truth read back by :func:`read_truth`.

    trajectories : DataFrame (TRAJECTORY_TRUTH_COLUMNS), aircraft, true time
    labels : site -> DataFrame (LABEL_COLUMNS)
    clock_offsets_s : site -> clock offset (stamp = true time + offset)
    cameras : site -> true Camera
    sites : site -> the raw sites.toml table (jitter, drift, dropped frames, position)
    scenario_text : the scenario TOML
    """

    trajectories: pd.DataFrame
    labels: dict
    clock_offsets_s: dict
    cameras: dict
    sites: dict
    scenario_text: str
    path: Path | None = None

    def site_positions_enu(self) -> dict:
        return {k: np.array(v["position_enu_m"], float) for k, v in self.sites.items()}


# --- time -----------------------------------------------------------------------------

def site_frame_times(scen: Scenario, site_index: int, seed: int):
    """True times, stamps and dropped nominal frame numbers of one site.

    Returns (t_true_unix_s (n,), t_stamp_unix_s (n,), dropped (list of nominal numbers),
    start_phase_s).
    """
    site = scen.sites[site_index]
    rng = np.random.default_rng([seed, site_index, 11])
    phase = site.start_phase_s if site.start_phase_s is not None else float(
        rng.uniform(0, 1.0 / scen.fps))
    N = scen.n_frames
    k = np.arange(N)
    keep = np.ones(N, bool)
    if site.drop_rate > 0:
        keep[1:] &= rng.random(N - 1) >= site.drop_rate
    for d in site.dropped_frames:
        if d < N:
            keep[d] = False
    t_true = scen.start_unix_s + phase + k[keep] / scen.fps
    jit = (np.clip(rng.normal(0, 1, len(t_true)), -3, 3) * site.clock_jitter_s
           if site.clock_jitter_s > 0 else np.zeros(len(t_true)))
    stamp = (t_true + site.clock_offset_s
             + site.clock_drift_ppm * 1e-6 * (t_true - scen.start_unix_s) + jit)
    # jitter is far smaller than a frame interval, but keep stamps strictly increasing anyway
    for i in range(1, len(stamp)):
        if stamp[i] <= stamp[i - 1]:
            stamp[i] = stamp[i - 1] + 1e-6
    return t_true, stamp, [int(x) for x in k[~keep]], phase


# --- writing --------------------------------------------------------------------------

def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        return repr(float(v))
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(type(v))


def _toml_table(name: str, d: dict) -> list[str]:
    lines = [f"[{name}]"] if name else []
    subs = []
    for k, v in d.items():
        if isinstance(v, dict):
            subs.append((k, v))
        else:
            lines.append(f"{k} = {_toml_value(v)}")
    for k, v in subs:
        lines.append("")
        lines += _toml_table(f"{name}.{k}" if name else k, v)
    return lines


def _camera_written_toml(site) -> str:
    d = site.camera.to_dict()
    if not site.write_center:
        d.pop("center_px", None)
    lines = [f"# camera of site {site.name} (as installed; written by skyfix simulate)"]
    lines += [f"{k} = {_toml_value(v)}" for k, v in d.items()]
    return "\n".join(lines) + "\n"


def _write_survey(scen: Scenario, out: Path, seed: int, videos: dict) -> Path:
    lines = [f"# survey written by skyfix simulate from {scen.source}, seed {seed}",
             f"name = {_toml_value(scen.name)}", "",
             "[origin]", f"lat_deg = {scen.origin.lat_deg!r}",
             f"lon_deg = {scen.origin.lon_deg!r}", f"alt_m = {scen.origin.alt_m!r}", ""]
    if scen.runway is not None:
        r = scen.runway
        lines += ["[runway]", f"lat_deg = {r.lat_deg!r}", f"lon_deg = {r.lon_deg!r}",
                  f"alt_m = {r.alt_m!r}", f"heading_deg = {r.heading_deg!r}",
                  f"name = {_toml_value(r.name)}", ""]
    lines += ["[simulator]", f"scenario = {_toml_value(scen.name)}", f"seed = {seed}",
              'truth = "truth"', ""]
    for s in scen.sites:
        lines += ["[[sites]]", f"name = {_toml_value(s.name)}", f"lat_deg = {s.lat_deg!r}",
                  f"lon_deg = {s.lon_deg!r}", f"alt_m = {s.alt_m!r}",
                  f'camera = "{s.name}/camera.toml"', f'videos = ["{s.name}/seg-*.mp4"]', ""]
    p = out / "survey.toml"
    p.write_text("\n".join(lines), encoding="utf-8")
    return p


def _write_truth_meta(scen: Scenario, out: Path, seed: int, site_meta: dict) -> None:
    tdir = out / "truth"
    tdir.mkdir(parents=True, exist_ok=True)
    sites = {}
    for s in scen.sites:
        m = site_meta[s.name]
        cam = s.camera_true.to_dict()
        sites[s.name] = {
            "clock_offset_s": s.clock_offset_s, "clock_jitter_s": s.clock_jitter_s,
            "clock_drift_ppm": s.clock_drift_ppm, "start_phase_s": m["phase"],
            "n_frames": m["n_frames"], "dropped_frames": m["dropped"],
            "position_enu_m": list(s.position_enu), "lat_deg": s.lat_deg,
            "lon_deg": s.lon_deg, "alt_m": s.alt_m, "camera_true": cam,
        }
    text = ["# ground truth of skyfix simulate: stamp = true time + clock_offset_s "
            "(+ drift_ppm * 1e-6 * (true time - start) + jitter)",
            f"scenario = {_toml_value(scen.name)}", f"seed = {seed}",
            f"start_unix_s = {scen.start_unix_s!r}", f"fps = {scen.fps!r}", ""]
    text += _toml_table("sites", sites)
    (tdir / "sites.toml").write_text("\n".join(text) + "\n", encoding="utf-8")
    (tdir / "scenario.toml").write_text(scen.text or f'name = "{scen.name}"\n', encoding="utf-8")


def _write_trajectories(scen: Scenario, out: Path, t_all: np.ndarray) -> None:
    from skyfix.simulate.paths import make_path

    rows = []
    for a in scen.aircraft:
        path = make_path(a.path, scen.runway, scen.origin, scen.start_unix_s)
        t_rel = t_all - scen.start_unix_s
        lo, hi = path.t_range_s
        keep = (t_rel >= max(a.t_start_s, lo)) & (t_rel <= min(a.t_end_s, hi))
        if not keep.any():
            continue
        tr = t_rel[keep]
        p = path.position_enu(tr)
        v = path.velocity_enu(tr)
        lat, lon, alt = enu_to_geodetic(p, scen.origin)
        rows.append(pd.DataFrame({
            "object_id": np.full(len(tr), a.object_id, np.int64), "kind": a.kind,
            "t_unix_s": t_all[keep], "east_m": p[:, 0], "north_m": p[:, 1], "up_m": p[:, 2],
            "lat_deg": lat, "lon_deg": lon, "alt_m": alt,
            "ve_mps": v[:, 0], "vn_mps": v[:, 1], "vu_mps": v[:, 2]}))
    df = (pd.concat(rows, ignore_index=True) if rows
          else pd.DataFrame({c: [] for c in TRAJECTORY_TRUTH_COLUMNS}))
    fmt = {c: "%.6f" for c in ("east_m", "north_m", "up_m", "ve_mps", "vn_mps", "vu_mps", "t_unix_s")}
    df = df.copy()
    for c, _ in fmt.items():
        if len(df):
            df[c] = df[c].round(6)
    if len(df):
        for c in ("lat_deg", "lon_deg"):
            df[c] = df[c].round(9)
        df["alt_m"] = df["alt_m"].round(6)
    df.to_csv(out / "truth" / "trajectories.csv", index=False)


# --- rendering one site -----------------------------------------------------------------

def _shake_labels(shaker, k: int, frame_labels: list) -> None:
    """Move frame ``k``'s labels (centre, barycentre, box) to where the shake put them."""
    for lab in frame_labels:
        if lab is None:
            continue
        u, v = shaker.move_point(k, lab["u_px"], lab["v_px"])
        du, dv = u - lab["u_px"], v - lab["v_px"]
        lab["u_px"], lab["v_px"] = u, v
        for key, dd in (("centroid_u_px", du), ("centroid_v_px", dv)):
            if lab.get(key) is not None and np.isfinite(lab[key]):
                lab[key] = lab[key] + dd
        lab["bbox_x_px"] = int(lab["bbox_x_px"] + round(du))
        lab["bbox_y_px"] = int(lab["bbox_y_px"] + round(dv))


def _render_site(scen: Scenario, site_index: int, seed: int, out: str, progress: bool) -> dict:
    """Render one site's video(s), frames.csv and labels.parquet; returns a summary dict."""
    import cv2

    from skyfix.video import VideoWriter
    from skyfix.simulate.objects import AircraftObject, Canvas, make_distractors, render_objects
    from skyfix.simulate.paths import make_path
    from skyfix.simulate.sky import NoiseBank, SkyRenderer, exposure_gain

    cv2.setNumThreads(1)
    t_init0 = time.perf_counter()
    out = Path(out)
    site = scen.sites[site_index]
    cam = site.camera_true
    t_true, stamp, dropped, phase = site_frame_times(scen, site_index, seed)
    t_rel = t_true - scen.start_unix_s
    rng_static = np.random.default_rng([seed, site_index, 21])
    rng_obj = np.random.default_rng([seed, site_index, 31])
    rng_noise = np.random.default_rng([seed, site_index, 41])
    sky = SkyRenderer(cam, site.position_enu, scen.sky, rng_static, cloud_seed=seed)
    noise = NoiseBank(rng_noise, (cam.height_px, cam.width_px), scen.sky.noise_sigma)
    gain = exposure_gain(np.random.default_rng([seed, site_index, 51]), t_rel,
                         scen.sky.exposure_changes_per_min)
    objs = []
    for a in scen.aircraft:
        path = make_path(a.path, scen.runway, scen.origin, scen.start_unix_s)
        tint = (float(rng_obj.normal(0, 2)), float(rng_obj.normal(0, 2)))
        objs.append(AircraftObject(a, path, cam, site.position_enu, t_rel,
                                   scen.sky.visibility_m, tint))
    distractors = make_distractors(scen.distractors, cam, t_rel, rng_obj, site.camera_height_m,
                                   scen.sky.brightness, scen.duration_s)
    for d in distractors:
        if hasattr(d, "draw_trunk"):
            d.draw_trunk(sky)
    objs += distractors
    # open sky (1) / ground ring, skyline, trunks, lens surround (0): hides air objects
    sky_frac = sky.sky_mask.astype(np.float32) * np.float32(1.0 / 255.0)
    shaker = None
    if site.shake_rms_deg > 0:
        from skyfix.simulate.shake import Shaker, shake_angles_rad

        shaker = Shaker(cam, shake_angles_rad(np.random.default_rng([seed, site_index, 61]),
                                              t_rel, site.shake_rms_deg, site.shake_tau_s))

    sdir = out / site.name
    sdir.mkdir(parents=True, exist_ok=True)
    seg_len = (int(round(scen.video.segment_s * scen.fps)) if scen.video.segment_s > 0
               else len(t_true))
    labels: list[dict] = []
    videos: list = []
    writer = None
    n_in_seg = 0
    from skyfix.survey import write_frames_csv

    seg_start = 0
    t_loop0 = time.perf_counter()
    c_loop0 = time.process_time()
    it = range(len(t_true))
    if progress:
        from tqdm import tqdm

        it = tqdm(it, desc=f"site {site.name}", unit="frame", file=sys.stderr)
    for k in it:
        if writer is None:
            name = f"seg-{len(videos) + 1:04d}.mp4"
            videos.append(name)
            writer = VideoWriter(sdir / name, cam.width_px, cam.height_px, scen.fps,
                                codec=scen.video.codec, bitrate_bps=scen.video.bitrate_bps,
                                preset=scen.video.preset)
            n_in_seg = 0
            seg_start = k
        t = float(t_rel[k])
        Y, U, V = sky.sky_planes(t)
        canvas = Canvas(Y, U, V, None, sky_frac=sky_frac)
        # every object in depth order: labels count only what nothing nearer hides; objects
        # sample the bare sky, then the ground ring goes on, then they are drawn
        frame_labels = render_objects(objs, k, canvas,
                                      before_draw=lambda: sky.compose(Y, U, V))
        if shaker is not None:
            shaker.apply(k, Y, U, V)
            _shake_labels(shaker, k, frame_labels)
        if gain[k] != 1.0:
            cv2.convertScaleAbs(Y, dst=Y, alpha=float(gain[k]))
        noise.apply(Y)
        writer.write_planes(Y, U, V)
        for lab in frame_labels:
            if lab is not None:
                lab["frame_index"] = n_in_seg
                lab["video"] = videos[-1]
                labels.append(lab)
        n_in_seg += 1
        if n_in_seg >= seg_len or k == len(t_true) - 1:
            writer.close()
            write_frames_csv(sdir / videos[-1].replace(".mp4", ".frames.csv"),
                             stamp[seg_start:k + 1])
            writer = None
    t_loop1 = time.perf_counter()
    c_loop1 = time.process_time()
    (sdir / "camera.toml").write_text(_camera_written_toml(site), encoding="utf-8")
    tdir = out / "truth" / site.name
    tdir.mkdir(parents=True, exist_ok=True)
    df = pd.DataFrame(labels)
    if len(df):
        df["t_true_unix_s"] = np.round(t_true[df["k"].to_numpy()], 6)  # as trajectories.csv
    else:
        df = pd.DataFrame({c: [] for c in LABEL_COLUMNS + ("k",)})
    df = df[list(LABEL_COLUMNS)].astype({
        "frame_index": "int64", "object_id": "int64", "bbox_x_px": "int32",
        "bbox_y_px": "int32", "bbox_w_px": "int32", "bbox_h_px": "int32", "visible": "bool",
        "visible_fraction": "float64"})
    df.to_parquet(tdir / "labels.parquet", index=False)
    if shaker is not None:
        sh = np.degrees(shaker.delta)
        pd.DataFrame({"k": np.arange(len(t_true)), "t_true_unix_s": np.round(t_true, 6),
                      "rot_x_deg": sh[:, 0], "rot_y_deg": sh[:, 1], "rot_z_deg": sh[:, 2]}
                     ).to_csv(tdir / "shake.csv", index=False)
    return {"site": site.name, "n_frames": len(t_true), "dropped": dropped, "phase": phase,
            "t_true": t_true, "init_s": t_loop0 - t_init0, "loop_s": t_loop1 - t_loop0,
            "loop_cpu_s": c_loop1 - c_loop0}


def simulate(scenario: Scenario | str | Path, out_dir: str | Path, *, seed: int = 0,
             progress: bool = False, workers: int | None = None) -> SimulationResult:
    """Render ``scenario`` into ``out_dir`` (a survey plus ``truth/``).

    Parameters
    ----------
    scenario : a :class:`Scenario`, a scenario file, or a built-in name
    out_dir : output folder (created; existing survey files in it are replaced)
    seed : random seed; the same seed gives the same bytes
    progress : show a progress bar per site on stderr
    workers : processes (default: min(number of sites, CPU count)); one site per process
    """
    t0 = time.perf_counter()
    scen = scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
    if not isinstance(seed, (int, np.integer)) or isinstance(seed, bool) or seed < 0:
        raise ConfigError(None, "seed", "a non-negative integer", seed)
    out = ensure_output_dir(out_dir, "out_dir")  # a file in the way: ConfigError, not OSError
    for s in scen.sites:  # stale segments from an earlier run would join the survey
        d = out / s.name
        if d.is_dir():
            for f in list(d.glob("seg-*.mp4")) + list(d.glob("seg-*.frames.csv")):
                f.unlink()
    if (out / "truth").is_dir():
        shutil.rmtree(out / "truth")
    (out / "survey.toml").unlink(missing_ok=True)  # written last: a failed run leaves none
    n = len(scen.sites)
    if workers is None:
        workers = min(n, os.cpu_count() or 1)
    results = []
    if workers <= 1 or n == 1:
        for i in range(n):
            results.append(_render_site(scen, i, int(seed), str(out), progress))
    else:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(max_workers=min(workers, n),
                                 mp_context=mp.get_context("spawn")) as ex:
            futs = [ex.submit(_render_site, scen, i, int(seed), str(out), progress)
                    for i in range(n)]
            results = [f.result() for f in futs]
    meta = {r["site"]: r for r in results}
    t_all = np.unique(np.concatenate([r["t_true"] for r in results]))
    _write_truth_meta(scen, out, int(seed), meta)
    _write_trajectories(scen, out, t_all)
    survey = _write_survey(scen, out, int(seed), {})
    return SimulationResult(survey, out / "truth", {k: v["n_frames"] for k, v in meta.items()},
                            time.perf_counter() - t0,
                            {k: {"init_s": v["init_s"], "loop_s": v["loop_s"],
                                 "loop_cpu_s": v["loop_cpu_s"]} for k, v in meta.items()})


# --- reading --------------------------------------------------------------------------

def read_truth(truth_dir: str | Path) -> Truth:
    """Read ``DIR/truth`` (or ``DIR``) written by :func:`simulate`."""
    p = Path(truth_dir)
    if not (p / "sites.toml").is_file() and (p / "truth" / "sites.toml").is_file():
        p = p / "truth"
    sp = p / "sites.toml"
    if not sp.is_file():
        raise DataError(sp, "no simulator truth here (expected truth/sites.toml)")
    try:
        doc = tomllib.loads(sp.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(sp, None, f"valid TOML ({exc})") from None
    sites = doc.get("sites", {})
    cams = {name: camera_from_dict(s["camera_true"], sp) for name, s in sites.items()}
    labels = {}
    for name in sites:
        lp = p / name / "labels.parquet"
        labels[name] = pd.read_parquet(lp) if lp.is_file() else None
    tp = p / "trajectories.csv"
    traj = pd.read_csv(tp) if tp.is_file() else pd.DataFrame()
    st = p / "scenario.toml"
    return Truth(trajectories=traj, labels=labels,
                 clock_offsets_s={n: float(s["clock_offset_s"]) for n, s in sites.items()},
                 cameras=cams, sites=sites,
                 scenario_text=st.read_text(encoding="utf-8") if st.is_file() else "", path=p)
