"""Detection and classification: thresholds, the RBF network, training, evaluation, Detector.

``Detector.load()`` reads the model shipped in the wheel (``models/default.npz``, reproduced by
``tools/train_default_model``); ``.detect(accel, fs, speed=None)`` gives :class:`Event` s and
``.stream(fs)`` the same block by block. Two designs share the API (docs/detection.md): the
paper's per-sample RBF on the signal and its thresholded scales (``FeatureConfig(kind="paper")``,
thresholds per speed band from ``railfbg calibrate-thresholds``), and the shipped two-stage one
(``kind="event"``): candidate events where a scale rises above its running noise level, then one
feature vector per candidate into an RBF classifier with an output per class. Modules: corpus
(simulated passes), training, thresholds, baselines, evaluate and report (``railfbg evaluate``).
Track memory (:class:`TrackMap`, ``detect(..., track_map=tm)``): trackmap (the sites), align
(odometry on landmarks), memory (one run against a map), routes (``railfbg evaluate-routes``).
"""

from railfbg.detect.backend import DetectorBackend
from railfbg.detect.config import FeatureConfig
from railfbg.detect.detector import Detector, DetectorStream
from railfbg.detect.events import Event, EventRule, EventTracker
from railfbg.detect.features import FeatureStream, features
from railfbg.detect.rbf import ModelFileError, RBFNetwork, nearest_widths
from railfbg.detect.trackmap import Site, TrackMap, TrackMapError

__all__ = [
    "Detector",
    "DetectorBackend",
    "DetectorStream",
    "Event",
    "EventRule",
    "EventTracker",
    "FeatureConfig",
    "FeatureStream",
    "ModelFileError",
    "RBFNetwork",
    "Site",
    "TrackMap",
    "TrackMapError",
    "features",
    "nearest_widths",
]
