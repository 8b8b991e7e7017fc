"""Mount-shake stabilizer against the simulator's truth (BENCHMARKS.md "Mount shake").

    skyfix simulate bench/scenarios/atsugi_shake.toml -o SIM
    python bench/bench_stabilize.py SIM [--sites A B]

For every site video: the turn that :class:`skyfix.detect.stabilize.Stabilizer` measures in
each frame against the truth's (``SIM/truth/<site>/shake.csv``, matched by time), both less
their means: per axis (camera x, y, z) the truth's RMS, the estimate's, their correlation,
the regression slope of estimate on truth, the RMS error (deg), and the stabilizer's CPU time
per frame. A still survey (no shake.csv) gives the noise of the measure.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import pandas as pd


def measure(sim: Path, site_name: str) -> list[str]:
    from skyfix.detect.stabilize import Stabilizer
    from skyfix.detect.video_detect import lens_px_per_deg
    from skyfix.survey import load_survey
    from skyfix.video import VideoReader

    survey = load_survey(sim / "survey.toml", sites=[site_name])
    site = survey.sites[0]
    out = []
    truth_file = sim / "truth" / site_name / "shake.csv"
    truth = pd.read_csv(truth_file) if truth_file.is_file() else None
    for seg in site.videos:
        t_stamp = seg.timestamps()
        fps = 1.0 / float(np.median(np.diff(t_stamp)))
        st = Stabilizer(site.camera, None, fps, lens_px_per_deg(site.camera) / 4.807)
        est = np.full((len(t_stamp), 3), np.nan)
        cpu = 0.0
        for fr in VideoReader(seg.video):
            if fr.index >= len(t_stamp):
                break
            c0 = time.process_time()
            r = st.update(fr.gray)
            cpu += time.process_time() - c0
            if r is not None:
                est[fr.index] = r[0]
        est = np.degrees(est)
        if truth is not None:
            tt = truth["t_true_unix_s"].to_numpy()
            # stamps carry the site's clock offset: match by the nearest true time after
            # removing the median difference of the first frames
            off = float(np.median(t_stamp[:30] - tt[:30]))
            k = np.clip(np.searchsorted(tt, t_stamp - off - 0.5 / fps), 0, len(tt) - 1)
            k = np.where(np.abs(tt[np.minimum(k + 1, len(tt) - 1)] - (t_stamp - off))
                         < np.abs(tt[k] - (t_stamp - off)), np.minimum(k + 1, len(tt) - 1), k)
            tr = truth[["rot_x_deg", "rot_y_deg", "rot_z_deg"]].to_numpy()[k]
        else:
            tr = np.zeros_like(est)
        ok = np.all(np.isfinite(est), axis=1)
        e = est[ok] - est[ok].mean(axis=0)
        g = tr[ok] - tr[ok].mean(axis=0)
        line = [f"{site_name} {seg.video.name}: {len(st.centre) if st.active else 0} corners, "
                f"{ok.sum()} of {len(est)} frames, {1e3 * cpu / max(1, len(est)):.2f} ms/frame"]
        for i, ax in enumerate("xyz"):
            sd_t, sd_e = float(g[:, i].std()), float(e[:, i].std())
            corr = float(np.corrcoef(g[:, i], e[:, i])[0, 1]) if sd_t > 0 else float("nan")
            slope = float(np.polyfit(g[:, i], e[:, i], 1)[0]) if sd_t > 0 else float("nan")
            line.append(f"  {ax}: truth {sd_t:.4f}  measured {sd_e:.4f}  corr {corr:.3f}  "
                        f"slope {slope:.3f}  error {float((e[:, i] - g[:, i]).std()):.4f} deg")
        out += line
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("sim", type=Path, help="a simulated survey (skyfix simulate ... -o SIM)")
    ap.add_argument("--sites", nargs="+", help="site names (default all)")
    args = ap.parse_args()
    import cv2

    from skyfix.survey import load_survey

    cv2.setNumThreads(1)
    names = args.sites or [s.name for s in load_survey(args.sim / "survey.toml").sites]
    for n in names:
        print("\n".join(measure(args.sim, n)), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
