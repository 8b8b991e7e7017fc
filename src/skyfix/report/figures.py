"""The report's figures, each a PNG written with matplotlib's Agg canvas (no display).

Each function takes plain data (arrays, dicts), writes one PNG and returns its path; the
reading of run-folder files is in :mod:`skyfix.report`.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

DPI = 110
_META = {"Software": None}  # no URL or version in the PNG text chunks


def _figure(w_in: float, h_in: float):
    from matplotlib.figure import Figure

    return Figure(figsize=(w_in, h_in), dpi=DPI, layout="constrained")


def _save(fig, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, format="png", metadata=_META)
    return path


def flight_path_panels(path_vertical: Path, path_horizontal: Path, cam_xyz: np.ndarray,
                       adsb_xyz: np.ndarray | None, sites_xyz: dict, *,
                       rms_vertical_m: float | None = None,
                       rms_horizontal_m: float | None = None,
                       frame_label: str = "runway frame",
                       adsb_label: str = "ADS-B") -> tuple[Path, Path]:
    """Paper Figure 14: (a) vertical profile z vs x, (b) horizontal plane y vs x.

    Camera path circles, ADS-B squares, sites as vertical lines (a) and triangles (b); the
    x axis is oriented so that the aircraft moves to the left, as in the paper.
    """
    cam_xyz = np.asarray(cam_xyz, float).reshape(-1, 3)
    moving_right = cam_xyz.shape[0] > 1 and cam_xyz[-1, 0] > cam_xyz[0, 0]
    out = []
    for path, (j, ylabel, title, rms) in zip(
            (path_vertical, path_horizontal),
            ((2, "z (up), m", "(a) vertical profile", rms_vertical_m),
             (1, "y (left of x), m", "(b) horizontal plane", rms_horizontal_m))):
        fig = _figure(8.0, 3.6)
        ax = fig.add_subplot()
        ax.plot(cam_xyz[:, 0], cam_xyz[:, j], "o", ms=3.5, mfc="none", mec="tab:blue",
                mew=0.8, label="camera")
        if adsb_xyz is not None and len(adsb_xyz):
            a = np.asarray(adsb_xyz, float).reshape(-1, 3)
            ax.plot(a[:, 0], a[:, j], "s", ms=3.5, mfc="none", mec="tab:red", mew=0.8,
                    label=adsb_label)
        for k, (name, p) in enumerate(sites_xyz.items()):
            if j == 2:
                ax.axvline(p[0], color="k", lw=1.2, label="sites" if k == 0 else None)
                ax.annotate(name, (p[0], 1.0), xycoords=("data", "axes fraction"),
                            xytext=(3, -12), textcoords="offset points", fontsize=8)
            else:
                ax.plot(p[0], p[1], "k^", ms=7, label="sites" if k == 0 else None)
                ax.annotate(name, (p[0], p[1]), xytext=(4, 4), textcoords="offset points",
                            fontsize=8)
        if moving_right:
            ax.invert_xaxis()
        ax.set_xlabel(f"x (along), m  [{frame_label}]")
        ax.set_ylabel(ylabel)
        ax.set_title(title, loc="left", fontsize=10)
        if rms is not None and np.isfinite(rms):
            ax.text(0.99, 0.04, f"RMS = {rms:.2f} m", transform=ax.transAxes, ha="right",
                    fontsize=10, bbox={"fc": "white", "ec": "0.6"})
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="best")
        out.append(_save(fig, path))
    return out[0], out[1]


def angles_vs_time(path: Path, site: str, t_all, az_all, el_all, t_ac, az_ac, el_ac,
                   *, t0: float | None = None, note: str = "") -> Path:
    """Paper Figure 9: azimuth (a) and elevation (b) against time; every detection grey,
    the detections classified as aircraft red."""
    t_all = np.asarray(t_all, float)
    t_ac = np.asarray(t_ac, float)
    if t0 is None:
        t0 = float(np.nanmin(t_all)) if t_all.size else 0.0
    fig = _figure(8.0, 5.2)
    axs = fig.subplots(2, 1, sharex=True)
    for ax, a_all, a_ac, lab in ((axs[0], az_all, az_ac, "azimuth, deg"),
                                 (axs[1], el_all, el_ac, "elevation, deg")):
        ax.plot(t_all - t0, a_all, ".", ms=1.5, color="0.6", rasterized=True,
                label="all detections")
        ax.plot(t_ac - t0, a_ac, ".", ms=2.5, color="tab:red", rasterized=True,
                label="aircraft")
        ax.set_ylabel(lab)
        ax.grid(alpha=0.3)
    axs[0].set_ylim(0, 360)
    el = np.concatenate([np.asarray(el_all, float), np.asarray(el_ac, float)])
    low = float(np.nanmin(el)) if el.size and np.isfinite(el).any() else 0.0
    axs[1].set_ylim(min(0.0, np.floor(low / 10) * 10), 90)  # fish-eyes see below 0 deg
    axs[0].legend(fontsize=8, loc="upper right", markerscale=4)
    import datetime as _dt

    start = _dt.datetime.fromtimestamp(t0, _dt.timezone.utc).strftime("%Y-%m-%d %H:%M:%S")
    axs[1].set_xlabel(f"time since {start} UTC, s")
    axs[0].set_title(f"site {site}: (a) azimuth, (b) elevation" + (f"  [{note}]" if note
                                                                       else ""),
                     loc="left", fontsize=10)
    return _save(fig, path)


def calibration_curve(path: Path, steps: list[dict], p_ave_px_per_deg: float) -> Path:
    """Paper Figure 11: pixel distance of each 10-degree elevation step, with the line of
    ``p_ave`` times the step and each point labelled with its difference from it."""
    labels = [f"{s['from_deg']:g}-{s['to_deg']:g}" for s in steps]
    d = np.array([float(s["pixel_distance_px"]) for s in steps])
    span = np.array([abs(float(s["from_deg"]) - float(s["to_deg"])) for s in steps])
    ref = p_ave_px_per_deg * span
    x = np.arange(len(steps))
    fig = _figure(7.5, 3.8)
    ax = fig.add_subplot()
    ax.plot(x, d, "o-", color="tab:blue", label="measured pixel distance")
    ax.plot(x, ref, ":", color="k", label=f"p_ave = {p_ave_px_per_deg:.3f} px/deg")
    for xi, di, ri in zip(x, d, ref):
        ax.annotate(f"{di - ri:+.2f}", (xi, di), xytext=(0, 7), textcoords="offset points",
                    ha="center", fontsize=8)
    ax.set_xticks(x, labels, rotation=0, fontsize=8)
    ax.set_xlabel("elevation step, deg")
    ax.set_ylabel("pixel distance, px")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return _save(fig, path)


def confusion_matrix(path: Path, tp: int, fn: int, fp: int, tn: int) -> Path:
    """Paper Table 3 as a figure: rows true class, columns predicted; recall per row,
    precision per column, overall accuracy."""
    m = np.array([[tp, fn], [fp, tn]], float)
    fig = _figure(5.2, 4.2)
    ax = fig.add_subplot()
    rows = m.sum(axis=1, keepdims=True)
    ax.imshow(m / np.where(rows > 0, rows, 1), cmap="Blues", vmin=0, vmax=1)
    names = ["aircraft", "non-aircraft"]
    for i in range(2):
        for j in range(2):
            frac = m[i, j] / rows[i, 0] if rows[i, 0] else float("nan")
            ax.text(j, i, f"{int(m[i, j])}\n{100 * frac:.1f} %", ha="center", va="center",
                    color="white" if frac > 0.6 else "black", fontsize=11)
    ax.set_xticks([0, 1], names)
    ax.set_yticks([0, 1], names)
    ax.set_xlabel("predicted")
    ax.set_ylabel("true")
    n = m.sum()
    acc = (tp + tn) / n if n else float("nan")
    ax.set_title(f"classification, N = {int(n)}, accuracy {100 * acc:.1f} %", fontsize=10)
    return _save(fig, path)


def residuals_vs_time(path: Path, t_s, dx_m, dy_m, dz_m, *, offset_s: float | None = None
                      ) -> Path:
    """Camera minus ADS-B in the runway frame (along, cross, vertical) against time, after
    the estimated time offset: trends show clock or calibration problems."""
    t = np.asarray(t_s, float)
    t = t - t.min() if t.size else t
    fig = _figure(8.0, 3.6)
    ax = fig.add_subplot()
    for d, lab, c in ((dx_m, "along (x)", "tab:blue"), (dy_m, "cross (y)", "tab:green"),
                      (dz_m, "vertical (z)", "tab:red")):
        ax.plot(t, d, ".-", ms=3, lw=0.6, color=c, label=lab)
    ax.axhline(0, color="k", lw=0.8)
    ax.set_xlabel("time since the first matched point, s")
    ax.set_ylabel("camera - ADS-B, m")
    ttl = "residuals in the runway frame"
    if offset_s is not None and np.isfinite(offset_s):
        ttl += f" (ADS-B time offset {offset_s:+.3f} s removed)"
    ax.set_title(ttl, loc="left", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return _save(fig, path)
