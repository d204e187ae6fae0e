"""Stage 2, joint hand-face tracking: the tracker and its losses (:mod:`.tracker`), what the
``track`` command writes and reads (:mod:`.outputs`), and the tracking ablation
(:mod:`.ablation`). See docs/tracking.md."""

from .tracker import TrackingConfig, TrackingResult, HandFaceTracker, PRESETS, config_preset, pose_models, contact_evidence, calibrate_depth_estimate, landmark_loss, smoothness_loss, penetration_loss, evaluate_tracking, evaluate_params, initial_params, hand_side_of, ABLATION
from .outputs import TRACKED_FORMAT, write_tracked_params, load_tracked_params, render_overlays, track_sequence_to_folder
from .ablation import format_table, run_ablation

__all__ = [
    "TrackingConfig",
    "TrackingResult",
    "HandFaceTracker",
    "PRESETS",
    "config_preset",
    "pose_models",
    "contact_evidence",
    "calibrate_depth_estimate",
    "landmark_loss",
    "smoothness_loss",
    "penetration_loss",
    "evaluate_tracking",
    "evaluate_params",
    "initial_params",
    "hand_side_of",
    "ABLATION",
    "TRACKED_FORMAT",
    "write_tracked_params",
    "load_tracked_params",
    "render_overlays",
    "track_sequence_to_folder",
    "format_table",
    "run_ablation",
]
