"""Aircraft identification (paper steps 2-3): tracks, CNN crop classifier, screening.

* :func:`track_detections` / :class:`Tracker`: Kalman filter on viewing directions (unit ENU
  rays), gating, ``linear_sum_assignment``, gap bridging by track stitching;
  :func:`nearest_neighbour_tracks` is the baseline; :func:`track_features` per track.
* :class:`Classifier`: the compact CNN on crops through ONNX Runtime (never torch);
  :mod:`skyfix.identify.train` trains it (``train`` extra).
* :class:`BoundaryBand`, :func:`hue_screen`: the paper's band and hue screening.
* :func:`identify_site`, :func:`identify_run`: the stage (``skyfix identify OUT``).
"""

from skyfix.identify.classify import Classifier, default_model_path, preprocess_crops
from skyfix.identify.config import DecisionConfig, HueConfig, IdentifyConfig, load_identify_config
from skyfix.identify.run import decide_tracks, identify_run, identify_site
from skyfix.identify.screen import (BoundaryBand, hist_correlation, hue_histogram,
                                    hue_histograms, hue_screen)
from skyfix.identify.track import (Tracker, TrackerConfig, nearest_neighbour_tracks,
                                   track_detections, track_features)

__all__ = ["Tracker", "TrackerConfig", "track_detections", "nearest_neighbour_tracks",
           "track_features", "Classifier", "default_model_path", "preprocess_crops",
           "BoundaryBand", "hue_histogram", "hue_histograms", "hist_correlation", "hue_screen",
           "IdentifyConfig", "DecisionConfig", "HueConfig", "load_identify_config",
           "identify_site", "identify_run", "decide_tracks"]
