"""Synthetic subjects: a head with person-specific detail and skin texture, and a matching hand.

A :class:`Subject` is what the synthetic benchmark renders. Its head is the procedural FLAME-layout
head with random shape coefficients *plus* detail the shape space cannot express (so a fit of the
parametric model to the data has a real residual, as with a real person):

* wrinkle relief on the forehead (horizontal furrows) and at the outer eye corners (crow's feet),
* a changed nose (a dorsal hump or dip and a different tip) and ears (protrusion and size),
* a hair cap over the scalp, raised a few millimetres, with a soft hairline.

The detail is a per-vertex displacement along the template normals [V, 3] in the canonical
frame. It is put into the ``v_template`` of a *copy* of the head model (``Subject.head``), so it is
carried by the shape/expression blend shapes and the skinning exactly like the rest of the
template: the ground-truth mesh is ``subject.head(shape=subject.shape, expression=..., pose=...)``
and equals ``base_head(same params) + skinned detail``. ``Subject.base_head`` is the plain
procedural head that a fitting pipeline would use.

Skin colour is a per-vertex RGB texture (linear values in [0, 1]): a tone from a small palette,
redder lips, darker brows, hair colour on the cap, low-frequency variation and freckles. The hand
is the procedural MANO-layout hand with random shape coefficients and the same skin tone.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import numpy as np
import torch

from ..models.base import ParametricModel
from ..models.procedural_head import _smoothstep, _vertex_normals, _window  # the head model's own helpers

__all__ = ["Subject", "make_subject", "SKIN_TONES", "HAIR_COLOURS", "SUBJECT_DIFFICULTIES"]

# linear RGB skin tones (light to dark) and hair colours
SKIN_TONES = [
    (0.93, 0.76, 0.66),
    (0.87, 0.68, 0.56),
    (0.78, 0.58, 0.45),
    (0.64, 0.45, 0.33),
    (0.47, 0.32, 0.23),
    (0.36, 0.24, 0.17),
]
HAIR_COLOURS = [(0.10, 0.07, 0.05), (0.30, 0.19, 0.10), (0.55, 0.40, 0.22), (0.20, 0.12, 0.08), (0.45, 0.20, 0.10)]


@dataclass
class Subject:
    """A synthetic person.

    Fields:
        seed: the seed that made it.
        head: head model whose ``v_template`` includes ``detail`` (the ground-truth model).
        base_head: the procedural head without the detail (what a fitter would use).
        shape: head shape coefficients [n_shape] (of both models).
        detail: canonical detail displacement [V, 3] m (``head.v_template − base_head.v_template``).
        face_colors: per-vertex linear RGB [V, 3] in [0, 1].
        hand: the procedural hand model (template at its mean shape).
        hand_shape: hand shape coefficients [n_hand_shape].
        hand_colors: per-vertex linear RGB [Vh, 3] in [0, 1].
        skin_tone: the palette tone [3] the skin was drawn around.
        difficulty: "easy" or "hard" (:func:`make_subject`).
    """

    seed: int
    head: ParametricModel
    base_head: ParametricModel
    shape: torch.Tensor
    detail: torch.Tensor
    face_colors: torch.Tensor
    hand: ParametricModel
    hand_shape: torch.Tensor
    hand_colors: torch.Tensor
    skin_tone: tuple
    difficulty: str = "easy"




def _value_noise(p, rng, *, octaves=3, base_freq=20.0):
    """Smooth scalar noise [N] in ~[-1, 1] at points ``p`` [N, 3] m: a sum of random sinusoids
    (frequencies in 1/m doubling per octave, amplitudes halving)."""
    out = np.zeros(len(p))
    amp, freq, norm = 1.0, base_freq, 0.0
    for _ in range(octaves):
        for _ in range(4):
            k = rng.normal(size=3)
            k = k / np.linalg.norm(k) * freq * 2.0 * np.pi
            out += amp * np.sin(p @ k + rng.uniform(0, 2 * np.pi))
            norm += amp
        amp *= 0.5
        freq *= 2.0
    return out / np.sqrt(norm)


def _detail_heights(p, regions, rng):
    """Normal displacement [V] m and the hair weight [V] in [0, 1]."""
    x, y, z = p.T
    ax = np.abs(x)
    h = np.zeros(len(p))
    front = _smoothstep((z - 0.03) / 0.03)
    # forehead furrows: horizontal sinusoids with a slight random bend, windowed to the forehead
    period = rng.uniform(0.009, 0.013)
    depth = rng.uniform(0.0004, 0.0009)
    bend = rng.uniform(-0.15, 0.15)
    fh = _window(p, (0.0, 0.052, 0.09), (0.05, 0.022, 0.06)) * front
    h += depth * fh * np.sin(2 * np.pi * (y + bend * x * x / 0.05) / period)
    # crow's feet: radial furrows fanning out from each outer eye corner
    for s in (1.0, -1.0):
        cx, cy = s * 0.049, 0.0
        win = _window(p, (cx, cy, 0.07), (0.016, 0.014, 0.06)) * _smoothstep((ax - 0.045) / 0.006)
        ang = np.arctan2(y - cy, s * (x - cx))
        h -= rng.uniform(0.0003, 0.0007) * win * (0.5 + 0.5 * np.cos(ang * rng.integers(5, 8)))
    # nose: dorsal hump (or dip) and a fuller / thinner tip
    hump = rng.uniform(-0.0015, 0.0025)
    h += hump * _window(p, (0.0, -0.012, 0.11), (0.008, 0.012, 0.05)) * front
    h += rng.uniform(-0.0015, 0.0015) * _window(p, (0.0, -0.034, 0.12), (0.011, 0.009, 0.05)) * front
    # ears: protrusion of the shell (both sides, a little asymmetric)
    for s, name in ((1.0, "ear_left"), (-1.0, "ear_right")):
        w = _window(p, (s * 0.08, -0.004, -0.012), (0.03, 0.04, 0.03)) * _smoothstep((s * x - 0.05) / 0.015)
        h += rng.uniform(0.0005, 0.0025) * w
    # hair cap: above a hairline on the forehead, on the whole crown and back of the head, not on
    # the ears or the neck; thickness a few mm with a soft edge
    hairline_front = rng.uniform(0.060, 0.075)
    on_front = _smoothstep((y - hairline_front) / 0.012)
    on_back = _smoothstep((-z + 0.01) / 0.03) * _smoothstep((y + 0.045) / 0.02)
    on_side = _smoothstep((y - 0.035) / 0.015) * _smoothstep((-z + 0.06) / 0.03)
    hair = np.maximum(on_front, np.maximum(on_back, on_side))
    ear_zone = _window(p, (0.0, -0.004, -0.012), (1e9, 0.05, 0.04)) * _smoothstep((ax - 0.055) / 0.01)
    hair = hair * (1.0 - ear_zone) * _smoothstep((0.075 - (0.0 - y)) / 0.02)
    hair = np.clip(hair, 0.0, 1.0)
    thickness = rng.uniform(0.003, 0.006)
    h += thickness * hair * (1.0 + 0.15 * _value_noise(p, rng, octaves=2, base_freq=25.0))
    return h, hair


def _face_colors(p, regions, hair, rng, tone):
    V = len(p)
    tone = np.asarray(tone)
    base = tone[None] * (1.0 + 0.06 * _value_noise(p, rng, octaves=3, base_freq=12.0))[:, None]
    col = base.copy()

    def blend(mask_w, colour):
        nonlocal col
        col = col * (1.0 - mask_w[:, None]) + np.asarray(colour)[None] * mask_w[:, None]

    x, y, z = p.T
    # cheek flush
    for s in (1.0, -1.0):
        w = 0.25 * _window(p, (s * 0.048, -0.03, 0.07), (0.02, 0.018, 0.06))
        blend(w, tone * np.array([1.06, 0.82, 0.80]))
    lips = np.zeros(V)
    lips[regions["lips"]] = 1.0
    lips = lips * _window(p, (0.0, -0.069, 0.09), (0.028, 0.014, 0.06)) ** 0.3
    blend(0.7 * lips, tone * np.array([0.95, 0.55, 0.55]))
    for s in (1.0, -1.0):  # eyebrows: a dark band over each eye
        w = _window(p, (s * 0.033, 0.023, 0.09), (0.024, 0.0065, 0.06))
        blend(0.85 * np.clip(w * 2.5, 0, 1), np.asarray(HAIR_COLOURS[rng.integers(len(HAIR_COLOURS))]) * 0.9)
        w = _window(p, (s * 0.0315, 0.0, 0.09), (0.0065, 0.0055, 0.06))  # iris / pupil
        blend(np.clip(w * 3.0, 0, 1), (0.22, 0.16, 0.12))
    # freckles: sparse dark dots, more on the nose and the cheeks
    n_freckles = int(rng.integers(0, 60))
    face_ids = regions["face"]
    if n_freckles:
        centres = p[rng.choice(face_ids, size=n_freckles)]
        for c in centres:
            w = _window(p, c, (0.003, 0.003, 0.003))
            blend(0.35 * w, tone * 0.75)
    hair_col = np.asarray(HAIR_COLOURS[rng.integers(len(HAIR_COLOURS))])
    strands = 1.0 + 0.12 * _value_noise(p, rng, octaves=1, base_freq=80.0)
    w = np.clip(hair * 1.2, 0, 1)
    col = col * (1.0 - w[:, None]) + (hair_col[None] * strands[:, None]) * w[:, None]
    return np.clip(col, 0.0, 1.0)


SUBJECT_DIFFICULTIES = ("easy", "hard")


def _person_heights(p, rng):
    """[V] m: the large person-specific relief of a "hard" subject, along the template normals:
    brow ridge, cheekbones, nose bridge, lips, chin and jaw line, hollow cheeks (each a smooth
    bump of random height, 1-5 mm) and a low-frequency asymmetric relief (about 3.5 mm) over the
    front of the head. None of it lies in the head model's shape space (a handful of global
    measurements), so a posed template keeps millimetres of error that only learned geometry removes."""
    x, y, z = p.T
    front = _smoothstep((z - 0.02) / 0.04)
    h = 0.0035 * front * _value_noise(p, rng, octaves=2, base_freq=9.0)
    h += rng.uniform(0.0015, 0.004) * _window(p, (0.0, 0.035, 0.09), (0.05, 0.012, 0.05)) * front  # brow ridge
    for sx in (1.0, -1.0):
        h += rng.uniform(0.0015, 0.004) * _window(p, (sx * 0.045, -0.005, 0.07), (0.022, 0.016, 0.05)) * front  # cheekbone
        h -= rng.uniform(0.001, 0.003) * _window(p, (sx * 0.05, -0.04, 0.06), (0.02, 0.02, 0.05)) * front  # cheek hollow
    h += rng.uniform(0.0015, 0.004) * _window(p, (0.0, -0.01, 0.11), (0.012, 0.022, 0.05)) * front  # nose bridge
    h += rng.uniform(0.001, 0.003) * _window(p, (0.0, -0.055, 0.1), (0.022, 0.009, 0.05)) * front  # lips
    h += rng.uniform(-0.003, 0.004) * _window(p, (0.0, -0.09, 0.08), (0.045, 0.018, 0.06)) * front  # chin and jaw line
    return h


NAIL_COLOUR = (0.95, 0.80, 0.78)  # linear RGB the nail plate tends to (pink-white over the nail bed)


def _hand_colors(hand, tone, rng) -> np.ndarray:
    """Per-vertex linear RGB [Vh, 3] of the hand: the skin tone a little less red-yellow, lighter
    palms, nails on the back of each fingertip and darker skin over the knuckles' creases, so that
    the hand reads as a hand (and not a tube) to a detector at 256 px."""
    hv = hand.v_template.double().numpy()
    hand_tone = np.asarray(tone) * np.array([0.97, 0.94, 0.93])
    col = hand_tone[None] * (1.0 + 0.05 * _value_noise(hv, rng, octaves=2, base_freq=30.0))[:, None]
    back = np.zeros(len(hv), dtype=bool)
    back[hand.regions["back"].numpy()] = True
    col = col * np.where(back, 1.0, 1.06)[:, None]  # palms are lighter
    tips = np.zeros(len(hv), dtype=bool)
    tips[hand.regions["fingertips"].numpy()] = True
    nail = tips & back
    col[nail] = 0.35 * col[nail] + 0.65 * np.asarray(NAIL_COLOUR)
    joints = hand.j_regressor.double().numpy() @ hv
    near = np.linalg.norm(hv[:, None] - joints[None, 1:], axis=2).min(1)  # finger joints (not the wrist)
    crease = back & ~nail & (near < 0.007)
    col[crease] *= 0.86
    return np.clip(col, 0.0, 1.0)


def make_subject(seed: int, *, hand_side: str = "right", shape_scale: float = 0.7, difficulty: str = "hard") -> Subject:
    """A synthetic person, deterministic in ``seed``.

    Args:
        seed: identity seed (any int).
        hand_side: "right" or "left", the touching hand.
        shape_scale: standard deviation of the head shape coefficients (unit-variance basis).
        difficulty: "hard" (the default: :func:`_person_heights`, the person-scale relief the
            shape space cannot express, on top of the easy detail; the posed template with
            ground-truth parameters scores a face CD of 1.5-2.1 mm) or "easy" (wrinkles, nose and
            ears, hair only: ~0.4 mm; the benchmark before 2026-12-22). Measured CDs in docs/.

    Returns:
        a :class:`Subject` (CPU tensors, float32 models).
    """
    from ..models.procedural_hand import build_procedural_hand
    from ..models.procedural_head import build_procedural_head

    rng = np.random.default_rng([int(seed), 7321])
    base = build_procedural_head()
    shape = torch.from_numpy(rng.normal(0.0, shape_scale, base.shape_count)).float()
    with torch.no_grad():
        shaped = base.v_template + torch.einsum("vkc,c->vk", base.shapedirs, shape)
    p = shaped.double().numpy()
    faces = base.faces.numpy()
    regions = {k: v.numpy() for k, v in base.regions.items()}
    normals = _vertex_normals(p, faces)
    if difficulty not in SUBJECT_DIFFICULTIES:
        raise ValueError(f"difficulty: expected one of {', '.join(SUBJECT_DIFFICULTIES)}, got {difficulty!r}")
    height, hair = _detail_heights(p, regions, rng)
    if difficulty == "hard":
        # drawn from a generator of its own, so that an easy and a hard subject of one seed share
        # everything else (shape, wrinkles, skin tone, hand; the texture's pattern lies on the moved surface)
        height = height + _person_heights(p, np.random.default_rng([int(seed), 7321, 2]))
    detail = torch.from_numpy(height[:, None] * normals).float()

    head = copy.deepcopy(base)
    head.v_template = base.v_template + detail
    head.name = f"synthetic_head_{seed}"
    for attr in ("expression_names", "expression_regions", "shape_names", "contact_regions"):
        if hasattr(base, attr):
            setattr(head, attr, copy.copy(getattr(base, attr)))

    tone = SKIN_TONES[int(rng.integers(len(SKIN_TONES)))]
    tone = tuple(float(c) for c in np.clip(np.asarray(tone) * rng.uniform(0.95, 1.05, 3), 0, 1))
    face_colors = torch.from_numpy(_face_colors(p + height[:, None] * normals, regions, hair, rng, tone)).float()

    hand = build_procedural_hand(side=hand_side)
    hand_shape = torch.from_numpy(np.clip(rng.normal(0.0, 0.5, hand.shape_count), -1.0, 1.0)).float()
    hand_colors = torch.from_numpy(_hand_colors(hand, tone, rng)).float()
    return Subject(
        seed=int(seed),
        head=head,
        base_head=base,
        shape=shape,
        detail=detail,
        face_colors=face_colors,
        hand=hand,
        hand_shape=hand_shape,
        hand_colors=hand_colors,
        skin_tone=tone,
        difficulty=difficulty,
    )
