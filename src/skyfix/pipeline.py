"""End-to-end runs: ``locate`` (detect -> identify -> fuse) and ``demo`` (simulate + locate).

``locate`` reuses finished stages: detection resumes per video (``done.json`` markers), the
identify tables are reused while they are newer than every detection table of their site,
and fusion always reruns (seconds). Nothing is ever presented as complete when a stage
failed: a failing stage raises, and a stage missing from the installation raises a clear
:class:`~skyfix.errors.SkyfixError`.
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import pandas as pd

from skyfix.errors import SkyfixError
from skyfix.survey import Survey, load_survey

__all__ = ["locate", "LocateResult", "demo", "DemoResult", "evaluate_locate",
           "paper_method_points"]


@dataclass
class LocateResult:
    """What :func:`locate` produced."""

    out_dir: Path
    trajectory: pd.DataFrame
    timings_s: dict = field(default_factory=dict)
    reused: dict = field(default_factory=dict)
    failed: list = field(default_factory=list)  # incomplete videos / site errors of detect

    @property
    def complete(self) -> bool:
        """False when a video could not be detected whole (the run used what was read)."""
        return not self.failed


def _say(progress: bool, msg: str) -> None:
    if progress:
        print(msg, file=sys.stderr, flush=True)


def _stage(module: str, name: str):
    import importlib

    try:
        return getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError):
        raise SkyfixError(f"the {module.split('.')[-1]} stage ({module}.{name}) is not available "
                          "in this installation of skyfix; cannot locate") from None


def _subset(survey: Survey, sites) -> Survey:
    if not sites:
        return survey
    for s in sites:
        survey.site(s)  # ConfigError naming the survey and its sites if unknown
    keep = set(sites)
    return replace(survey, sites=tuple(s for s in survey.sites if s.name in keep))


#: clock offsets larger than this (s) between sites' frames.csv spans are not a clock error
TIME_OVERLAP_MARGIN_S = 60.0


def _utc(t: float) -> str:
    import datetime as _dt

    d = _dt.datetime.fromtimestamp(t, _dt.timezone.utc)
    return d.strftime("%Y-%m-%d %H:%M:%S.%f")[:-4] + "Z"


def check_time_overlap(survey: Survey) -> list[str]:
    """Check that the sites' frames.csv times overlap; warnings for sites that overlap none.

    A site whose frames span no other site's (within ``TIME_OVERLAP_MARGIN_S``) cannot be
    fused: usually a time zone or clock mistake in its frames.csv. Returns one warning per
    such site; raises DataError naming the survey when no two sites overlap at all.
    """
    from skyfix.errors import DataError

    span = {}
    for site in survey.sites:
        t = [seg.timestamps() for seg in site.videos]
        span[site.name] = (min(float(x[0]) for x in t), max(float(x[-1]) for x in t))
    m = TIME_OVERLAP_MARGIN_S
    alone = [a for a, (a0, a1) in span.items()
             if not any(b != a and a0 - m <= b1 and b0 - m <= a1 for b, (b0, b1) in span.items())]
    if len(span) < 2 or not alone:
        return []
    spans = "; ".join(f"{n}: {_utc(a)} to {_utc(b)}" for n, (a, b) in span.items())
    hint = ("frames.csv t_unix_s must be UTC POSIX seconds from the site's clock: check each "
            "site's clock and time zone")
    if len(alone) == len(span):
        raise DataError(survey.path, f"no two sites recorded at the same time ({spans}); {hint}")
    return [f"site {n}'s frames overlap no other site's in time (its detections cannot be "
            f"fused; {spans}); {hint}" for n in alone]


def _prepend_summary(summary: Path, lines: list[str]) -> None:
    from skyfix.fsutil import atomic_write_bytes

    old = summary.read_text() if summary.is_file() else ""
    atomic_write_bytes(summary, ("\n".join(lines) + "\n\n" + old).encode())


def _identify_is_fresh(out: Path, survey: Survey) -> bool:
    for site in survey.sites:
        ident = out / "identify" / f"{site.name}.parquet"
        dets = list((out / "detect" / site.name).glob("*.parquet"))
        if not ident.is_file() or not dets:
            return False
        if ident.stat().st_mtime < max(p.stat().st_mtime for p in dets):
            return False
    return True


def locate(survey_path: str | Path, out_dir: str | Path, *, sites=None, workers: int | None = None,
           dask_address: str | None = None, progress: bool = True,
           fuse_config=None) -> LocateResult:
    """Run detect, identify and fuse on a survey; write the run folder ``out_dir``.

    Parameters
    ----------
    survey_path : survey.toml
    out_dir : run folder (see docs/architecture.md); finished stages in it are reused
    sites : site names to use (default all; fusion needs at least two)
    workers : local detection processes (default: CPU count)
    dask_address : ``tcp://HOST:PORT`` of a Dask scheduler for detection
    progress : stage messages and progress bars on stderr
    fuse_config : FuseConfig or dict (default: survey.toml's ``[fuse]`` table)
    """
    # only the chosen sites are read: a survey with a broken site runs without it
    survey = _subset(load_survey(survey_path, sites=sites or None), sites)
    if len(survey.sites) < 2:
        raise SkyfixError(f"{survey.path}: locating needs at least two sites, got "
                          f"{[s.name for s in survey.sites]}")
    time_warnings = check_time_overlap(survey)
    for w in time_warnings:
        print(f"skyfix locate: warning: {w}", file=sys.stderr, flush=True)
    detect_survey = _stage("skyfix.detect", "detect_survey")
    identify_run = _stage("skyfix.identify", "identify_run")
    from skyfix.fuse import fuse_run

    from skyfix.fsutil import ensure_output_dir

    out = ensure_output_dir(out_dir, "-o")
    timings, reused = {}, {}
    names = [s.name for s in survey.sites]

    _say(progress, f"[1/3] detect: {len(names)} sites, "
                   f"{sum(len(s.videos) for s in survey.sites)} videos -> {out / 'detect'}")
    t0 = time.perf_counter()
    det = detect_survey(survey, out, sites=names, workers=workers, dask_address=dask_address,
                        progress=progress)
    failed = list(getattr(det, "failed", []) or [])
    timings["detect"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    if _identify_is_fresh(out, survey):
        reused["identify"] = True
        _say(progress, "[2/3] identify: reusing " + str(out / "identify"))
    else:
        reused["identify"] = False
        _say(progress, "[2/3] identify: tracks and aircraft classification")
        identify_run(out, survey, progress=progress, workers=workers)
    timings["identify"] = time.perf_counter() - t0

    _say(progress, "[3/3] fuse: association, clock offsets, triangulation, smoothing")
    t0 = time.perf_counter()
    traj = fuse_run(out, survey, config=fuse_config)
    timings["fuse"] = time.perf_counter() - t0
    n_tracks = traj["track_id"].nunique() if len(traj) else 0
    shake = _shake_notes(getattr(det, "statuses", []) or [])
    if shake:
        _prepend_summary(out / "summary.txt", shake)
    if time_warnings:
        _prepend_summary(out / "summary.txt", [f"WARNING: {w}" for w in time_warnings])
    if failed:
        _mark_incomplete(out / "summary.txt", failed)
    _say(progress, f"done: {n_tracks} located track(s), {len(traj)} epochs -> "
                   f"{out / 'trajectory.csv'} (summary: {out / 'summary.txt'})")
    return LocateResult(out, traj, timings, reused, failed)


def _shake_notes(statuses: list[dict]) -> list[str]:
    """A line per site whose camera was seen to shake (detect's done.json)."""
    lines = []
    for site in dict.fromkeys(s.get("site") for s in statuses):
        st = [s for s in statuses if s.get("site") == site and s.get("shaking")
              and s.get("shake_rms_deg")]
        if st:
            x = max(s["shake_rms_deg"][0] for s in st)
            y = max(s["shake_rms_deg"][1] for s in st)
            lines.append(f"NOTE: site {site}: the camera shakes (up to {x:.3f} / {y:.3f} deg RMS "
                         f"about x / y in {len(st)} video(s)); its detections were moved to the "
                         "camera's mean pose (docs/detect.md, 'Mount shake')")
    return lines


def _mark_incomplete(summary: Path, failed: list) -> None:
    """Put an INCOMPLETE banner at the top of summary.txt, naming what was not detected."""
    lines = [f"INCOMPLETE RUN: {len(failed)} video(s) or site(s) were not detected whole; "
             "the results below use only what could be read:"]
    from skyfix.detect.survey_run import describe_failure

    lines += [f"  {describe_failure(f)}" for f in failed]
    _prepend_summary(summary, lines)


# --- demo -----------------------------------------------------------------------------

@dataclass
class DemoResult:
    """What :func:`demo` measured."""

    out_dir: Path
    trajectory: pd.DataFrame
    errors: pd.DataFrame           # evaluate_trajectory of skyfix
    paper_errors: pd.DataFrame     # the paper's two-site formula on the same rays
    clock: pd.DataFrame            # site, estimated, sigma, true (relative to the reference)
    report: str
    timings_s: dict = field(default_factory=dict)


def paper_method_points(out_dir: str | Path, survey: Survey, trajectory: pd.DataFrame,
                        site_a: str | None = None, site_b: str | None = None) -> np.ndarray:
    """The paper's forward intersection (eqs. 3-5) at the trajectory's rows, on the same rays.

    Uses the paper's synchronization (the sites' own NTP stamps, no offset estimate) and the
    rays of sites ``site_a`` and ``site_b`` (default: the survey's first two) of the site
    tracks fusion associated into each located track. Returns (n, 3) ENU points (NaN where
    a site has no ray).
    """
    from skyfix.fuse import FuseConfig, load_site_tracks
    from skyfix.fuse.run import resolve_config
    from skyfix.fuse.tracks import merge_tracks
    from skyfix.triangulate import paper_forward_intersection

    out = Path(out_dir)
    cfg: FuseConfig = resolve_config(survey, None)
    names = [s.name for s in survey.sites]
    a, b = site_a or names[0], site_b or names[1]
    tracks = load_site_tracks(out, survey, cfg)
    by_key = {(t.site, t.track_id): t for t in tracks}
    assoc = pd.read_csv(out / "fuse" / "association.csv")
    pts = np.full((len(trajectory), 3), np.nan)
    pa, pb = survey.site(a).position_enu, survey.site(b).position_enu
    for tid, idx in trajectory.groupby("track_id").indices.items():
        rows = assoc[assoc.track_id == tid]
        rays = {}
        for s in (a, b):
            parts = [by_key[(s, int(i))] for i in rows[rows.site == s].site_track_id
                     if (s, int(i)) in by_key]
            if parts:
                tr = merge_tracks(sorted(parts, key=lambda r: r.t_start_s))
                rays[s] = tr.sample(trajectory["t_unix_s"].to_numpy(float)[idx], cfg.max_gap_s)[0]
        if len(rays) < 2:
            continue
        ra, rb = rays[a], rays[b]
        az_a = np.degrees(np.arctan2(ra[:, 0], ra[:, 1]))
        el_a = np.degrees(np.arcsin(np.clip(ra[:, 2], -1, 1)))
        az_b = np.degrees(np.arctan2(rb[:, 0], rb[:, 1]))
        pts[idx] = paper_forward_intersection(pa, pb, az_a, el_a, az_b)
    return pts


def demo(out_dir: str | Path | None = None, *, scenario: str = "atsugi", seed: int = 0,
         workers: int | None = None, progress: bool = True) -> DemoResult:
    """Simulate a built-in scenario, locate it and compare with the truth and the paper.

    Writes ``DIR/survey`` (the simulated survey and its truth), ``DIR/run`` (the locate run
    folder) and ``DIR/run/demo_report.txt``; prints the report.
    """
    from skyfix.simulate import load_scenario, simulate

    out = Path(out_dir) if out_dir is not None else Path("skyfix-demo")
    timings = {}
    scen = load_scenario(scenario)
    _say(progress, f"skyfix demo: simulating the {scen.name!r} scenario "
                   f"({len(scen.sites)} sites, {scen.duration_s:g} s at {scen.fps:g} fps) "
                   f"-> {out / 'survey'}")
    t0 = time.perf_counter()
    sim = simulate(scen, out / "survey", seed=seed, progress=progress, workers=workers)
    timings["simulate"] = time.perf_counter() - t0
    res = locate(sim.survey_path, out / "run", workers=workers, progress=progress)
    timings.update(res.timings_s)
    ev = evaluate_locate(out / "run", sim.truth_dir, survey_path=sim.survey_path,
                         trajectory=res.trajectory, name=scen.name, timings=timings)
    (out / "run" / "demo_report.txt").write_text(ev.report)
    print(ev.report)
    return replace(ev, out_dir=out)


def evaluate_locate(run_dir: str | Path, truth_dir: str | Path, *,
                    survey_path: str | Path | None = None, trajectory: pd.DataFrame | None = None,
                    name: str | None = None, timings: dict | None = None) -> DemoResult:
    """Compare a locate run with simulator truth, beside the paper's formula on the same rays.

    Parameters
    ----------
    run_dir : the locate run folder (``trajectory.csv``, ``fuse/``, per-site tables)
    truth_dir : the simulator's ``DIR`` or ``DIR/truth``
    survey_path : survey.toml of the run (default: ``DIR/survey.toml`` beside the truth)
    trajectory : the trajectory table (default: read ``run_dir/trajectory.csv``)
    name, timings : shown in the report (default name: the survey folder's)

    Returns
    -------
    DemoResult (``out_dir`` = run_dir): RMS errors binned by the aircraft's largest distance
    to the sites, the same for the paper's eqs. 3-5 on the same rays, and the clock offsets
    against truth (relative to the reference site).
    """
    from skyfix.errors import DataError
    from skyfix.fuse.evaluate import summarize_errors, trajectory_errors
    from skyfix.simulate import read_truth

    run = Path(run_dir)
    truth = read_truth(truth_dir)
    if survey_path is None:
        survey_path = truth.path.parent / "survey.toml"
        if not survey_path.is_file():
            raise DataError(survey_path, "no survey.toml beside the simulator truth; "
                                         "give the survey explicitly")
    offs_path = run / "fuse" / "clock_offsets.csv"
    # the sites the run used (``locate --sites``): the others need not be readable
    run_sites = ([str(x) for x in pd.read_csv(offs_path).site] if offs_path.is_file()
                 else None)
    survey = load_survey(survey_path, sites=run_sites)
    if trajectory is None:
        tp = run / "trajectory.csv"
        if not tp.is_file():
            raise DataError(tp, "no trajectory here: run `skyfix locate` first")
        trajectory = pd.read_csv(tp)
    traj = trajectory
    if name is None:
        import tomllib
        try:
            name = tomllib.loads(truth.scenario_text).get("name")
        except tomllib.TOMLDecodeError:
            name = None
        name = name or Path(survey_path).resolve().parent.name
    timings = dict(timings or {})
    if not len(traj):
        report = (f"skyfix: scenario {name!r}: no aircraft was located. The identify "
                  f"stage classified no track as an aircraft at two sites (see "
                  f"{run / 'identify'}/<site>_tracks.csv and "
                  f"{run / 'fuse' / 'pairs.csv'}); there is nothing to compare with "
                  "the truth.\n")
        empty = pd.DataFrame()
        return DemoResult(run, traj, empty, empty, empty, report, timings)
    if not offs_path.is_file():
        raise DataError(offs_path, "missing: the fuse stage did not finish in this run folder")
    offs = pd.read_csv(offs_path)
    ref = offs.loc[offs.reference.astype(bool), "site"].iloc[0]
    missing = sorted(set(offs.site) - set(truth.clock_offsets_s))
    if missing:
        raise DataError(truth.path / "sites.toml", f"no truth for site(s) {missing} of the run")
    t_off = truth.clock_offsets_s[ref]
    sites_enu = survey.sites_enu
    err = trajectory_errors(traj, truth, sites_enu=sites_enu, time_offset_s=t_off)
    errors = summarize_errors(err)
    paper = paper_method_points(run, survey, traj)
    perr = trajectory_errors(traj, truth, sites_enu=sites_enu, time_offset_s=t_off, points=paper)
    ok = np.isfinite(perr["err_3d_m"].to_numpy(float))
    paper_errors = summarize_errors(perr[ok])
    clock = pd.DataFrame({
        "site": offs.site, "estimated_ms": 1e3 * offs.offset_s, "sigma_ms": 1e3 * offs.sigma_s,
        "true_ms": [1e3 * (truth.clock_offsets_s[s] - t_off) for s in offs.site],
        "status": offs.status})
    clock["error_ms"] = clock.estimated_ms - clock.true_ms
    report = _demo_report(name, traj, errors, paper_errors, clock, ref, timings,
                          len(perr) - int(ok.sum()), len(perr))
    return DemoResult(run, traj, errors, paper_errors, clock, report, timings)


def _fmt_table(df: pd.DataFrame, sigma: bool = True) -> list[str]:
    lines = ["  within   epochs   vertical  horizontal        3D   median 3D"
             + ("    sigma_m(rms)" if sigma else "")]
    for r in df.itertuples():
        w = "all" if not np.isfinite(r.within_m) else f"{r.within_m:.0f} m"
        if r.n == 0:
            lines.append(f"  {w:>7s} {0:8d}          -           -         -           -")
            continue
        lines.append(f"  {w:>7s} {r.n:8d} {r.rms_vertical_m:8.2f} m {r.rms_horizontal_m:9.2f} m "
                     f"{r.rms_3d_m:7.2f} m {r.median_3d_m:9.2f} m"
                     + (f" {r.rms_sigma_m:9.2f} m" if sigma else ""))
    return lines


def _demo_report(name, traj, errors, paper_errors, clock, ref, timings, n_paper_fail, n) -> str:
    lines = [f"skyfix: scenario {name!r}",
             f"located tracks: {traj['track_id'].nunique() if len(traj) else 0}, "
             f"epochs: {len(traj)}", "",
             "RMS error against the simulator's truth, skyfix (N-view, clock offsets "
             "estimated, RTS smoothed),", "by the aircraft's largest distance to the sites:"]
    lines += _fmt_table(errors)
    lines += ["", "the paper's two-site formula (eqs. 3-5; NTP stamps, height from site A "
                  "only) on the same rays:"]
    lines += _fmt_table(paper_errors, sigma=False)
    if n_paper_fail:
        lines.append(f"  (the formula gave no finite point at {n_paper_fail} of {n} epochs)")
    if len(paper_errors) and paper_errors["n"].iloc[-1]:
        worst = paper_errors["max_3d_m"].iloc[-1]
        if worst > 10 * paper_errors["median_3d_m"].iloc[-1]:
            lines.append(f"  (its largest error, {worst:.0f} m, comes where it is singular: "
                         "the two azimuths equal or opposite, i.e. the aircraft on the line "
                         "through the sites, or both near 90/270 deg; such epochs dominate its "
                         "RMS, not its median)")
    lines += ["", f"clock offsets relative to site {ref} (stamp = reference time + offset):",
              "      site  estimated         true    error   status"]
    for r in clock.itertuples():
        sig = f"+-{r.sigma_ms:5.2f}" if np.isfinite(r.sigma_ms) else "       "
        lines.append(f"  {r.site:>8s} {r.estimated_ms:+8.2f} ms {sig} {r.true_ms:+8.2f} ms "
                     f"{r.error_ms:+7.2f} ms  {r.status}")
    if timings:
        lines += ["", "time: " + ", ".join(f"{k} {v:.1f} s" for k, v in timings.items())]
    return "\n".join(lines) + "\n"
