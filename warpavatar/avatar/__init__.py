"""Stage 3, the head avatar with hand contacts: the networks (canonical SDF, backward
deformation, contact deformer, rendering; :mod:`.model`, :mod:`.networks`, :mod:`.deformer`,
:mod:`.marching`, :mod:`.losses`), and fitting them to a sequence: options
(:mod:`.fit_config`), per-frame inputs (:mod:`.frames`), the contact prior's choice
(:mod:`.prior_choice`), warm starts (:mod:`.warm_start`), the training loop and run folders
(:mod:`.trainer`), rendering (:mod:`.render`); then the export of a fitted run
(:mod:`.export`) and its evaluation against ground truth (:mod:`.evaluate`). See docs/avatar.md
and docs/fit.md. Importing this package does not initialise Warp."""

from .config import AvatarConfig
from .deformer import ContactDeformer, FrameBatch, FrameState, blend_offsets, inverse_deform
from .losses import contact_loss, contact_regulariser, eikonal_loss, lbs_loss, mask_loss, rgb_loss
from .marching import MarchResult, implicit_surface_points, march_rays, ray_sphere_interval
from .model import LABEL_BACKGROUND, LABEL_FACE, LABEL_HAND, HandAvatar, HeadAvatar, RayBatch, gather_pixels, sample_rays
from .networks import DeformationNetwork, GeometryNetwork, HandTextureNetwork, PositionalEncoding, RenderingNetwork, TemplateResidualGeometry
from .fit_config import PARAM_SOURCES, PRIOR_KINDS, CONTACT_GAP, FitConfig
from .frames import FrameData, resolve_params, build_models, frame_data_from_params, contact_site_mask, hand_in_head_frame, contact_gate, contact_centre, canonical_template
from .prior_choice import fit_prior
from .warm_start import warm_start_geometry, warm_start_blendshapes
from .render import render_frame, normal_image
from .trainer import build_avatar, make_optimizers, latest_checkpoint, Trainer, load_run
from .export import export_run
from .surface import extract_face_mesh, face_grid
from .evaluate import FACE_REGIONS, EVAL_SEED, face_region_mask, contact_region_mask, pressed_region_mask, evaluate_run, frame_mesh_metrics, vertex_error_mm, headline, HEADLINE_KEYS, TEMPLATE_PAIRS, format_against_template

__all__ = [
    "AvatarConfig",
    "HeadAvatar",
    "HandAvatar",
    "FrameBatch",
    "FrameState",
    "RayBatch",
    "sample_rays",
    "gather_pixels",
    "ContactDeformer",
    "PositionalEncoding",
    "GeometryNetwork",
    "TemplateResidualGeometry",
    "DeformationNetwork",
    "RenderingNetwork",
    "HandTextureNetwork",
    "MarchResult",
    "march_rays",
    "ray_sphere_interval",
    "implicit_surface_points",
    "inverse_deform",
    "blend_offsets",
    "rgb_loss",
    "mask_loss",
    "lbs_loss",
    "contact_loss",
    "contact_regulariser",
    "eikonal_loss",
    "LABEL_BACKGROUND",
    "LABEL_FACE",
    "LABEL_HAND",
    "PARAM_SOURCES",
    "PRIOR_KINDS",
    "CONTACT_GAP",
    "FitConfig",
    "FrameData",
    "resolve_params",
    "build_models",
    "frame_data_from_params",
    "contact_site_mask",
    "hand_in_head_frame",
    "contact_gate",
    "contact_centre",
    "canonical_template",
    "fit_prior",
    "warm_start_geometry",
    "warm_start_blendshapes",
    "render_frame",
    "normal_image",
    "build_avatar",
    "make_optimizers",
    "latest_checkpoint",
    "Trainer",
    "load_run",
    "extract_face_mesh",
    "export_run",
    "face_grid",
    "FACE_REGIONS",
    "EVAL_SEED",
    "face_region_mask",
    "contact_region_mask",
    "pressed_region_mask",
    "evaluate_run",
    "frame_mesh_metrics",
    "vertex_error_mm",
    "headline",
    "HEADLINE_KEYS",
    "TEMPLATE_PAIRS",
    "format_against_template",
]
