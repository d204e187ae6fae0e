"""Stage 1, the data: the sequence folder format (:mod:`.sequence`), synthetic subjects and
sequences with ground truth (:mod:`.subject`, :mod:`.synth`), and importers of other pipelines'
folders (:mod:`.importers`). Everything later stages read is a :class:`Sequence`. See
docs/sequence_format.md."""

from .sequence import Sequence, GroundTruth, load_sequence, save_sequence, write_contact_sheet, FORMAT, VERSION
from .subject import Subject, make_subject, SKIN_TONES, HAIR_COLOURS
from .synth import SEQUENCE_TYPES, SyntheticSequence, generate_sequence, NOISE, depth_estimate_from_depth
from .importers import import_imavatar

__all__ = [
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
]
