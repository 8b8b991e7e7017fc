"""Small synthetic fish-eye videos with analytic ground truth (for tests and benchmarks).

A noisy, vertically graded grey sky inside a black-rimmed lens circle, with moving
anti-aliased ellipses ("objects") at known sub-pixel positions. The rendered intensity of an
object is symmetric about its centre, so the true barycentre is the centre itself (pixel
coordinates: x right, y down, origin at the centre of the top-left pixel).

This is not the simulator (``skyfix.simulate``): it has no geometry, only images.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from skyfix.survey import write_frames_csv
from skyfix.video import VideoWriter

__all__ = ["SynthObject", "sky_image", "render_frames", "make_synthetic_video", "write_camera_toml",
           "make_synthetic_survey"]


@dataclass(frozen=True)
class SynthObject:
    """An ellipse moving at constant velocity.

    u0_px, v0_px : centre at frame 0; du_px, dv_px : motion per frame; a_px, b_px : semi-axes;
    contrast : grey levels added at the centre (negative: darker than the sky);
    first_frame, last_frame : frames where it is drawn (inclusive; None = all).
    """

    u0_px: float
    v0_px: float
    du_px: float
    dv_px: float
    a_px: float = 4.0
    b_px: float = 3.0
    contrast: float = -60.0
    first_frame: int = 0
    last_frame: int | None = None

    def center(self, i: int) -> tuple[float, float]:
        return self.u0_px + self.du_px * i, self.v0_px + self.dv_px * i

    def visible(self, i: int) -> bool:
        return i >= self.first_frame and (self.last_frame is None or i <= self.last_frame)


def sky_image(width_px: int, height_px: int, cx_px: float, cy_px: float, radius_px: float,
              sky_top: float = 190.0, sky_bottom: float = 150.0, rim: float = 8.0) -> np.ndarray:
    """Float32 (H, W) noiseless sky: vertical gradient inside the lens circle, dark rim outside."""
    v, u = np.mgrid[0:height_px, 0:width_px].astype(np.float32)
    sky = sky_top + (sky_bottom - sky_top) * v / max(1, height_px - 1)
    r = np.hypot(u - cx_px, v - cy_px)
    inside = np.clip(radius_px - r + 0.5, 0.0, 1.0)  # anti-aliased rim
    return (rim + (sky - rim) * inside).astype(np.float32)


def _draw(img: np.ndarray, obj: SynthObject, u: float, v: float) -> None:
    r = int(np.ceil(max(obj.a_px, obj.b_px))) + 2
    H, W = img.shape
    x0, x1 = max(0, int(u) - r), min(W, int(u) + r + 2)
    y0, y1 = max(0, int(v) - r), min(H, int(v) + r + 2)
    if x0 >= x1 or y0 >= y1:
        return
    yy, xx = np.mgrid[y0:y1, x0:x1].astype(np.float64)
    # supersample 4x4 for an exact-enough area coverage (symmetric about the centre)
    cov = np.zeros_like(xx)
    offs = (np.arange(4) + 0.5) / 4 - 0.5
    for oy in offs:
        for ox in offs:
            cov += (((xx + ox - u) / obj.a_px) ** 2 + ((yy + oy - v) / obj.b_px) ** 2) <= 1.0
    img[y0:y1, x0:x1] += obj.contrast * cov / 16.0


def render_frames(n_frames: int, objects: list[SynthObject], *, width_px: int = 320,
                  height_px: int = 320, cx_px: float | None = None, cy_px: float | None = None,
                  radius_px: float | None = None, noise_sigma: float = 2.0, seed: int = 0,
                  sky: np.ndarray | None = None):
    """Yield (frame_index, uint8 grey frame, truth rows) for ``n_frames`` frames."""
    cx = (width_px - 1) / 2 if cx_px is None else cx_px
    cy = (height_px - 1) / 2 if cy_px is None else cy_px
    R = 0.47 * min(width_px, height_px) if radius_px is None else radius_px
    base = sky_image(width_px, height_px, cx, cy, R) if sky is None else sky
    rng = np.random.default_rng(seed)
    for i in range(n_frames):
        img = base.copy()
        rows = []
        for k, obj in enumerate(objects):
            if not obj.visible(i):
                continue
            u, v = obj.center(i)
            _draw(img, obj, u, v)
            rows.append({"frame_index": i, "object_id": k, "u_px": u, "v_px": v,
                         "size_px": 2 * max(obj.a_px, obj.b_px)})
        if noise_sigma > 0:
            img += rng.normal(0.0, noise_sigma, img.shape).astype(np.float32)
        yield i, np.clip(np.rint(img), 0, 255).astype(np.uint8), rows


def make_synthetic_video(path: str | Path, n_frames: int, objects: list[SynthObject], *,
                         width_px: int = 320, height_px: int = 320, fps: float = 30.0,
                         t0_unix_s: float = 1.7e9, codec: str = "libx264",
                         bitrate_bps: int = 6_000_000, noise_sigma: float = 2.0, seed: int = 0,
                         cx_px: float | None = None, cy_px: float | None = None,
                         radius_px: float | None = None, frames_csv_rows: int | None = None,
                         ) -> pd.DataFrame:
    """Write a synthetic video and its frames.csv; return the truth table.

    ``frames_csv_rows`` writes a frames.csv with a different number of rows (bad-input tests).
    Truth columns: frame_index, object_id, u_px, v_px, size_px.
    """
    path = Path(path)
    truth = []
    with VideoWriter(path, width_px, height_px, fps=fps, codec=codec,
                     bitrate_bps=bitrate_bps) as w:
        for _, img, rows in render_frames(n_frames, objects, width_px=width_px,
                                          height_px=height_px, cx_px=cx_px, cy_px=cy_px,
                                          radius_px=radius_px, noise_sigma=noise_sigma, seed=seed):
            w.write(img)
            truth.extend(rows)
    n_rows = n_frames if frames_csv_rows is None else frames_csv_rows
    write_frames_csv(path.with_suffix(".frames.csv"), t0_unix_s + np.arange(n_rows) / fps)
    return pd.DataFrame(truth, columns=["frame_index", "object_id", "u_px", "v_px", "size_px"])


def write_camera_toml(path: str | Path, *, width_px: int = 320, height_px: int = 320,
                      px_per_deg: float = 1.6, center_px: tuple[float, float] | None = None,
                      heading_deg: float = 0.0, max_theta_deg: float = 95.0) -> Path:
    """An equidistant camera.toml (no ``center_px`` line when ``center_px`` is None)."""
    lines = ['model = "equidistant"', f"px_per_deg = {px_per_deg!r}",
             f"width_px = {width_px}", f"height_px = {height_px}",
             f"heading_deg = {heading_deg!r}", f"max_theta_deg = {max_theta_deg!r}"]
    if center_px is not None:
        lines.append(f"center_px = [{float(center_px[0])!r}, {float(center_px[1])!r}]")
    path = Path(path)
    path.write_text("\n".join(lines) + "\n")
    return path


def make_synthetic_survey(root: str | Path, *, sites: dict[str, bool] | None = None,
                          n_videos: int = 2, n_frames: int = 40, size_px: int = 320,
                          objects: list[SynthObject] | None = None, seed: int = 0,
                          codec: str = "libx264") -> Path:
    """A small survey.toml with synthetic videos; returns its path.

    ``sites`` maps site name -> whether camera.toml has ``center_px`` (False: detect must find
    the lens circle). Every video shows ``objects`` (default: two moving ellipses). Truth of
    each video is written beside it as ``<stem>.truth.csv``.
    """
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    sites = {"A": True, "B": False} if sites is None else sites
    objs = objects if objects is not None else [
        SynthObject(60.3, 100.7, 2.37, 0.61, 4.0, 3.0, -50.0),
        SynthObject(200.1, 250.2, -0.9, -1.3, 2.5, 2.5, 40.0)]
    c = (size_px - 1) / 2
    R = 0.47 * size_px
    lines = ['name = "synthetic"', "[origin]", "lat_deg = 35.45", "lon_deg = 139.45",
             "alt_m = 60.0", ""]
    for k, (name, with_center) in enumerate(sites.items()):
        d = root / name
        d.mkdir(exist_ok=True)
        write_camera_toml(d / "camera.toml", width_px=size_px, height_px=size_px,
                          px_per_deg=R / 95.0, center_px=(c, c) if with_center else None)
        for j in range(n_videos):
            truth = make_synthetic_video(d / f"seg-{j:04d}.mp4", n_frames, objs,
                                         width_px=size_px, height_px=size_px, codec=codec,
                                         t0_unix_s=1.7e9 + j * n_frames / 30.0,
                                         seed=seed + 100 * k + j)
            truth.to_csv(d / f"seg-{j:04d}.truth.csv", index=False)
        lines += ["[[sites]]", f'name = "{name}"', f"lat_deg = {35.45 + 0.001 * k}",
                  "lon_deg = 139.45", "alt_m = 60.0", f'camera = "{name}/camera.toml"',
                  f'videos = ["{name}/seg-*.mp4"]', ""]
    path = root / "survey.toml"
    path.write_text("\n".join(lines))
    return path
