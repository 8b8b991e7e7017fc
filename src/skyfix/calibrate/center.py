"""Lens centre from the fish-eye image circle (the paper's Hough circle, with the detect
stage's edge-fit fallback): :func:`lens_center` reads an image or the first frames of a video
and calls :func:`skyfix.detect.lens_circle.find_lens_circle`.

The image circle's centre is where the paper takes the lens axis to be. A real lens's
principal point can sit a few pixels away from it; an orientation fit with ``fit_center``
(sun, stars) measures that, with this centre and its residual as the prior.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from skyfix.errors import DataError

__all__ = ["read_gray_frames", "lens_center"]

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp", ".pgm", ".webp")


def read_gray_frames(path: str | Path, n_frames: int = 30) -> list[np.ndarray]:
    """Grey frames: the image itself, or the first ``n_frames`` of a video."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(2, "No such file", str(path))
    if path.suffix.lower() in IMAGE_SUFFIXES:
        import cv2

        g = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        if g is None:
            raise DataError(path, "not a readable image")
        return [g]
    from skyfix.video import VideoReader

    frames = []
    with VideoReader(path) as reader:
        for frame in reader:
            frames.append(np.array(frame.gray, copy=True))
            if len(frames) >= n_frames:
                break
    if not frames:
        raise DataError(path, "no frames decoded")
    return frames


def lens_center(path: str | Path, n_frames: int = 30, **kwargs):
    """The :class:`skyfix.detect.lens_circle.LensCircle` of an image or video."""
    from skyfix.detect.lens_circle import find_lens_circle

    return find_lens_circle(read_gray_frames(path, n_frames), source=path, **kwargs)
