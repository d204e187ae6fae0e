"""Stage 1, the data: the sequence folder format (:mod:`.sequence`), synthetic subjects and
sequences with ground truth (:mod:`.subject`, :mod:`.synth`), importers of other pipelines'
folders (:mod:`.importers`), and the video front end: frames in (:mod:`.video`), MediaPipe
landmarks (:mod:`.detect`) and ``preprocess`` (:mod:`.preprocess`). Everything later stages read
is a :class:`Sequence`. See docs/sequence_format.md and docs/preprocess.md."""

from .sequence import sequence_fingerprint, is_sequence_folder, Sequence, GroundTruth, load_sequence, save_sequence, write_contact_sheet, FORMAT, VERSION
from .subject import Subject, make_subject, SKIN_TONES, HAIR_COLOURS
from .synth import SEQUENCE_TYPES, SyntheticSequence, generate_sequence, NOISE, depth_estimate_from_depth
from .importers import import_imavatar
from .video import Frames, read_frames, is_video_input
from .detect import LandmarkDetector, Landmarks, MEDIAPIPE_TO_IBUG68, FACE_OVAL, MODEL_FILES, find_model_file
from .preprocess import preprocess

__all__ = [
    "sequence_fingerprint",
    "is_sequence_folder",
    "Sequence",
    "GroundTruth",
    "load_sequence",
    "save_sequence",
    "write_contact_sheet",
    "FORMAT",
    "VERSION",
    "Subject",
    "make_subject",
    "SKIN_TONES",
    "HAIR_COLOURS",
    "SEQUENCE_TYPES",
    "SyntheticSequence",
    "generate_sequence",
    "NOISE",
    "depth_estimate_from_depth",
    "import_imavatar",
    "Frames",
    "read_frames",
    "is_video_input",
    "LandmarkDetector",
    "Landmarks",
    "MEDIAPIPE_TO_IBUG68",
    "FACE_OVAL",
    "MODEL_FILES",
    "find_model_file",
    "preprocess",
]
