"""The head avatar with hand contacts: canonical SDF, backward deformation, ray-marched rendering.

See docs/avatar.md. Importing this package is light (no Warp initialisation).
"""

from .config import AvatarConfig
from .deformer import ContactDeformer, FrameBatch, FrameState, blend_offsets, inverse_deform
from .losses import contact_loss, contact_regulariser, eikonal_loss, lbs_loss, mask_loss, rgb_loss
from .marching import MarchResult, implicit_surface_points, march_rays, ray_sphere_interval
from .model import LABEL_BACKGROUND, LABEL_FACE, LABEL_HAND, HandAvatar, HeadAvatar, RayBatch, gather_pixels, sample_rays
from .networks import DeformationNetwork, GeometryNetwork, HandTextureNetwork, PositionalEncoding, RenderingNetwork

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
]
