"""Write a noise analysis to ``OUT/noise/``: CSV tables, PNG plots, a JSON summary.

Files: ``emission.csv`` (one row per receiver, track and reception interval),
``directivity.csv`` (power levels binned by emission angle), ``events.csv`` (LAmax, SEL,
t10 per track and receiver), ``level_vs_angle_track<id>.png`` (one per track), and
``noise.json`` (atmosphere, options, counts).
"""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

import numpy as np

from skyfix.noise.acoustics import band_label

__all__ = ["write_noise_outputs", "plot_level_vs_angle"]


def _write_csv(df, path: Path) -> Path:
    tmp = path.with_name(path.name + ".tmp")
    df.to_csv(tmp, index=False, float_format="%.6f")
    tmp.replace(path)
    return path


def plot_level_vs_angle(result, track_id: int, path: Path, ref_distance_m: float) -> Path | None:
    """Sound power level against emission angle for one track: bands and A, with 1-sigma."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    em = result.emission
    em = em[(em.track_id == track_id) & em.valid]
    if em.empty:
        return None
    fig, ax = plt.subplots(figsize=(8, 5), dpi=110)
    cmap = plt.get_cmap("viridis")
    markers = "osd^v<>p*h"
    receivers = sorted(em.receiver.unique())
    nb = max(len(result.bands), 1)
    for bi, k in enumerate(result.bands):
        col = f"LW_{band_label(k)}_dB"
        if col not in em.columns:
            continue
        color = cmap(bi / max(nb - 1, 1))
        for ri, rname in enumerate(receivers):
            g = em[em.receiver == rname]
            ax.plot(g.emission_angle_deg, g[col], markers[ri % len(markers)], ms=2.5,
                    color=color, alpha=0.35)
        d = result.directivity
        d = d[(d.track_id == track_id) & (d.band == band_label(k))].groupby("angle_lo_deg").agg(
            angle_deg=("angle_deg", "mean"), LW_dB=("LW_dB", "mean"), sigma_dB=("sigma_dB", "max"))
        ax.errorbar(d.angle_deg, d.LW_dB, yerr=d.sigma_dB, color=color, lw=1.2, capsize=2,
                    label=band_label(k))
    for ri, rname in enumerate(receivers):
        g = em[em.receiver == rname]
        ax.errorbar(g.emission_angle_deg, g.LWA_dB, yerr=g.sigma_LWA_dB, fmt=markers[ri % 10],
                    ms=3, color="k", elinewidth=0.5, alpha=0.8,
                    label=f"LWA, {rname}" if len(receivers) > 1 else "LWA")
    ax.set_xlim(0, 180)
    ax.set_xlabel("emission angle from flight direction (deg; 0 ahead, 180 behind)")
    ax.set_ylabel("sound power level L_W (dB re 1 pW)")
    sec = ax.secondary_yaxis("right", functions=(
        lambda x: x - 10 * np.log10(4 * np.pi * ref_distance_m ** 2),
        lambda x: x + 10 * np.log10(4 * np.pi * ref_distance_m ** 2)))
    sec.set_ylabel(f"level at {ref_distance_m:g} m, free field (dB)")
    ax.set_title(f"track {track_id}: sound power against emission angle")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, ncol=2, loc="best")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def write_noise_outputs(result, out_dir: str | Path, atmosphere, options, receivers) -> list[Path]:
    """Write the tables, one plot per track and noise.json; returns the paths written."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    for old in out.glob("level_vs_angle_track*.png"):
        old.unlink()
    paths = [_write_csv(result.emission, out / "emission.csv"),
             _write_csv(result.directivity, out / "directivity.csv"),
             _write_csv(result.events, out / "events.csv")]
    if not result.emission.empty:
        for tid in sorted(result.emission.track_id.unique()):
            p = plot_level_vs_angle(result, int(tid), out / f"level_vs_angle_track{int(tid)}.png",
                                    options.ref_distance_m)
            if p is not None:
                paths.append(p)
    summary = {
        "atmosphere": asdict(atmosphere), "speed_of_sound_mps": atmosphere.c_mps,
        "options": asdict(options),
        "receivers": [{"name": r.name, "source": r.levels.source,
                       "bands": [band_label(k) for k in r.levels.bands],
                       "rows": int(len(r.levels.t_unix_s))} for r in receivers],
        "tracks": sorted(int(t) for t in result.emission.track_id.unique())
        if not result.emission.empty else [],
        "rows": int(len(result.emission)),
        "valid_rows": int(result.emission["valid"].sum()) if not result.emission.empty else 0,
    }
    p = out / "noise.json"
    p.write_text(json.dumps(summary, indent=2))
    paths.append(p)
    return paths
