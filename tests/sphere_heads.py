"""A sphere 'head' with face-like regions, shared by the scenario and prior tests."""

import numpy as np
import trimesh

from warpavatar.prior.scenarios import HeadSurface

R = 0.09  # radius [m]


def sphere_head(subdivisions: int, *, half_width: float, nose: bool) -> HeadSurface:
    """Icosphere of radius R with regions cut by coordinates (y up, z forward, +x the subject's
    left): cheeks, chin and forehead on the front, the jaw low on the sides, optionally a nose
    patch on the front pole. ``half_width`` [m]: half height of the cheeks, half width of the chin."""
    m = trimesh.creation.icosphere(subdivisions=subdivisions, radius=R)
    v = np.asarray(m.vertices)
    x, y, z = v.T
    front = z > 0.03
    regions = {
        "cheek_left": np.nonzero(front & (x > 0.03) & (np.abs(y + 0.02) < half_width))[0],
        "cheek_right": np.nonzero(front & (x < -0.03) & (np.abs(y + 0.02) < half_width))[0],
        "chin": np.nonzero((z > 0.02) & (y < -0.06) & (np.abs(x) < half_width))[0],
        "forehead": np.nonzero(front & (y > 0.04) & (np.abs(x) < 0.04))[0],
    }
    if nose:
        regions["nose"] = np.nonzero((z > 0.08) & (np.abs(x) < 0.012) & (np.abs(y) < 0.02))[0]
    regions["jaw"] = np.nonzero((y < -0.03) & (y > -0.08) & (np.abs(x) > 0.04) & (z > -0.02))[0]
    return HeadSurface(v, np.asarray(m.faces, dtype=np.int64), regions)
