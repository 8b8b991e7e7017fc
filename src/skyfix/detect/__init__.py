"""Per-site moving-object detection (the paper's step 1, section 3.1).

``find_lens_circle`` (Hough + edge-fit fallback), :class:`DetectConfig`, ``detect_video``
(one video -> detection table), ``detect_survey`` (all videos, parallel, resumable ->
``OUT/detect/<site>/*.parquet``), ``read_detections``. See ``docs/detect.md``.
"""

from skyfix.detect.config import MODES, DetectConfig
from skyfix.detect.lens_circle import LensCircle, find_lens_circle
from skyfix.detect.survey_run import detect_survey, read_detections, site_camera
from skyfix.detect.video_detect import (DETECTION_SCHEMA, VideoStatus, build_mask, detect_video,
                                        iter_video_detections)

__all__ = ["DetectConfig", "MODES", "LensCircle", "find_lens_circle", "detect_video",
           "iter_video_detections", "detect_survey", "read_detections", "site_camera",
           "build_mask", "DETECTION_SCHEMA", "VideoStatus"]
