"""Calibration: lens centre, lens model, orientation, and checking a run (``skyfix calibrate``).

* :mod:`.center`: lens centre from the image circle (the detect stage's finder).
* :mod:`.markers`: the paper's section-4 marker experiment (p_ave, per-angle corrections,
  Figure 11) and a Kannala-Brandt fit to the same markers.
* :mod:`.checkerboard`: intrinsics from checkerboard corners (OpenCV fisheye where it works,
  the project's own model beyond 180 degrees), with sigmas and cross-validation.
* :mod:`.orientation`: heading, tilt (centre, scale, clock offset) from landmarks, the sun,
  an ADS-B aircraft pass or stars.
* :mod:`.check`: per-site residuals against located aircraft, flagging a bumped camera.

Submodules import their heavy dependencies lazily; import them directly.
"""

__all__ = ["center", "markers", "checkerboard", "orientation", "check"]
