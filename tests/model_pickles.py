"""Writers of small FLAME / MANO files with the same pickle structure as the licensed ones.

The official files are Python 2 protocol-2 pickles: numpy arrays under the numpy 1 path
``numpy.core.multiarray._reconstruct`` with their bytes as Python 2 ``str`` (BINSTRING),
``chumpy.ch.Ch`` objects (state dict with the array under ``'x'``) and a
``scipy.sparse.csc.csc_matrix`` (state dict ``data`` / ``indices`` / ``indptr`` / ``_shape``).
Neither chumpy nor scipy is needed here: :class:`Py2StylePickler` (the pure-Python pickler)
writes the stand-in classes :class:`FakeCh` / :class:`FakeCSC` / :class:`FakeChumpyExpression`
under those module paths, so the bytes reference them exactly as the real files do.

The geometry is synthetic (a sphere of radius 0.1 m, random blend shapes, weights and sparse
regressors); each writer returns the plain numpy arrays it wrote, for the tests' references.
"""

from __future__ import annotations

import copyreg
import pickle
import struct
from pathlib import Path
from types import FunctionType

import numpy as np

try:
    from numpy._core import multiarray as _ma
except ImportError:  # numpy 1.x
    from numpy.core import multiarray as _ma

ROOT_SENTINEL = 2**32 - 1  # the official kintree tables mark the root's parent with this
FLAME_PARENTS = [-1, 0, 1, 1, 1]
MANO_PARENTS = [-1, 0, 1, 2, 0, 4, 5, 0, 7, 8, 0, 10, 11, 0, 13, 14]


# stand-in classes, pickled under the real module paths -------------------------------------------
class FakeCh:
    """Pickles as a terminal ``chumpy.ch.Ch`` holding ``x``."""

    def __init__(self, x):
        self.x = np.asarray(x)

    def __reduce_ex__(self, protocol):
        # chumpy's own __getstate__ keeps the array under 'x' next to bookkeeping fields
        state = {"x": self.x, "_dirty_vars": set(), "_itr": None, "_depends_on_deps": {}}
        return (copyreg.__newobj__, (type(self),), state)


class FakeChumpyExpression:
    """Pickles as a lazy chumpy expression (``chumpy.ch_ops.add`` of two arrays)."""

    def __init__(self, a, b):
        self.a, self.b = FakeCh(a), FakeCh(b)

    def __reduce_ex__(self, protocol):
        return (copyreg.__newobj__, (type(self),), {"a": self.a, "b": self.b, "_itr": None})


class FakeCSC:
    """Pickles as ``scipy.sparse.csc.csc_matrix`` built from a dense [rows, cols] array."""

    def __init__(self, dense, *, duplicate_first: bool = False):
        dense = np.asarray(dense, dtype=np.float64)
        rows, cols = dense.shape
        data, indices, indptr = [], [], [0]
        for j in range(cols):
            nz = np.nonzero(dense[:, j])[0]
            for i in nz:
                if duplicate_first and not data:
                    # split the first entry in two: a valid CSC matrix may hold duplicates (summed)
                    data += [dense[i, j] * 0.25, dense[i, j] * 0.75]
                    indices += [i, i]
                else:
                    data.append(dense[i, j])
                    indices.append(i)
            indptr.append(len(data))
        self.state = {
            "_shape": (rows, cols),
            "maxprint": 50,
            "data": np.asarray(data, dtype=np.float64),
            "indices": np.asarray(indices, dtype=np.int32),
            "indptr": np.asarray(indptr, dtype=np.int32),
        }

    def __reduce_ex__(self, protocol):
        return (copyreg.__newobj__, (type(self),), dict(self.state))


class FakeCSR(FakeCSC):
    """Pickles as ``scipy.sparse._csr.csr_matrix`` (the transpose layout of CSC)."""

    def __init__(self, dense):
        super().__init__(np.asarray(dense).T)
        rows, cols = self.state["_shape"]
        self.state["_shape"] = (cols, rows)


class Py2StylePickler(pickle._Pickler):
    """Protocol-2 pickler that writes like Python 2: bytes and ASCII text as ``str`` (BINSTRING),
    numpy's reconstruct functions under ``numpy.core.multiarray``, and the fake classes under
    chumpy / scipy module paths (``aliases``: object -> (module, name))."""

    def __init__(self, file, *, aliases: dict | None = None):
        super().__init__(file, protocol=2)
        self.aliases = {
            _ma._reconstruct: ("numpy.core.multiarray", "_reconstruct"),
            _ma.scalar: ("numpy.core.multiarray", "scalar"),
            FakeCh: ("chumpy.ch", "Ch"),
            FakeChumpyExpression: ("chumpy.ch_ops", "add"),
            FakeCSC: ("scipy.sparse.csc", "csc_matrix"),
            FakeCSR: ("scipy.sparse._csr", "csr_matrix"),
        }
        self.aliases.update(aliases or {})

    def save_global(self, obj, name=None):
        alias = self.aliases.get(obj)
        if alias is None:
            return super().save_global(obj, name)
        self.write(pickle.GLOBAL + f"{alias[0]}\n{alias[1]}\n".encode("ascii"))
        self.memoize(obj)

    def save_py2_str(self, obj):
        data = obj if isinstance(obj, bytes) else obj.encode("ascii")
        if len(data) < 256:
            self.write(pickle.SHORT_BINSTRING + bytes([len(data)]) + data)
        else:
            self.write(pickle.BINSTRING + struct.pack("<i", len(data)) + data)
        self.memoize(obj)

    def save_text(self, obj):
        if obj.isascii():
            self.save_py2_str(obj)
        else:
            super().save_str(obj)

    dispatch = dict(pickle._Pickler.dispatch)
    dispatch[bytes] = save_py2_str
    dispatch[str] = save_text
    dispatch[FunctionType] = save_global


def write_py2_pickle(path, obj, *, aliases: dict | None = None) -> None:
    """Pickle ``obj`` to ``path`` the way the Python 2 model files were written."""
    with open(path, "wb") as fh:
        Py2StylePickler(fh, aliases=aliases).dump(obj)


# geometry ---------------------------------------------------------------------------------------
def sphere_mesh(n_vertices: int, radius: float = 0.1, seed: int = 0):
    """Vertices [V, 3] (m) and faces [F, 3]: an icosphere for V in (12, 42, 162, 642); otherwise
    Fibonacci-sphere points with random (non-surface) triangles, enough for loader tests."""
    import trimesh

    counts = {12: 0, 42: 1, 162: 2, 642: 3}
    if n_vertices in counts:
        mesh = trimesh.creation.icosphere(subdivisions=counts[n_vertices], radius=radius)
        return np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces, dtype=np.int64)
    i = np.arange(n_vertices) + 0.5
    phi = np.arccos(1.0 - 2.0 * i / n_vertices)
    theta = np.pi * (1.0 + 5.0**0.5) * i
    v = radius * np.stack([np.cos(theta) * np.sin(phi), np.cos(phi), np.sin(theta) * np.sin(phi)], 1)
    rng = np.random.default_rng(seed)
    faces = np.stack([rng.choice(n_vertices, 3, replace=False) for _ in range(2 * n_vertices - 4)])
    return v, faces.astype(np.int64)


def _random_weights(rng, V, J, per_vertex=3):
    w = np.zeros((V, J))
    for v in range(V):
        js = rng.choice(J, size=min(per_vertex, J), replace=False)
        w[v, js] = rng.uniform(0.2, 1.0, size=js.shape[0])
    return w / w.sum(1, keepdims=True)


def _random_regressor(rng, J, V, per_joint=4):
    r = np.zeros((J, V))
    for j in range(J):
        vs = rng.choice(V, size=per_joint, replace=False)
        r[j, vs] = rng.uniform(0.2, 1.0, size=per_joint)
    return r / r.sum(1, keepdims=True)


def _kintree(parents):
    kt = np.zeros((2, len(parents)), dtype=np.int64)
    kt[0] = [ROOT_SENTINEL if p < 0 else p for p in parents]
    kt[1] = np.arange(len(parents))
    return kt


def fake_flame_arrays(*, n_vertices: int = 162, n_expr: int = 100, seed: int = 0) -> dict:
    """Plain arrays of a synthetic FLAME model (300 shape + ``n_expr`` expression components)."""
    rng = np.random.default_rng(seed)
    v, f = sphere_mesh(n_vertices, seed=seed)
    J, V = len(FLAME_PARENTS), v.shape[0]
    reg = _random_regressor(rng, J, V)
    return {
        "v_template": v,
        "f": f.astype(np.uint32),
        "shapedirs": rng.normal(scale=1e-3, size=(V, 3, 300 + n_expr)),
        "posedirs": rng.normal(scale=2e-3, size=(V, 3, (J - 1) * 9)),
        "J_regressor": reg,
        "J": reg @ v,
        "kintree_table": _kintree(FLAME_PARENTS),
        "weights": _random_weights(rng, V, J),
        "bs_style": "lbs",
        "bs_type": "lrotmin",
    }


def fake_mano_arrays(*, n_vertices: int = 162, n_shape: int = 10, seed: int = 0) -> dict:
    """Plain arrays of a synthetic MANO model, plus ``'_fingertips'`` (5 vertex ids, not
    written): MANO's own ids when V = 778, otherwise the 5 vertices farthest along +x."""
    rng = np.random.default_rng(seed)
    v, f = sphere_mesh(n_vertices, seed=seed)
    J, V = len(MANO_PARENTS), v.shape[0]
    reg = _random_regressor(rng, J, V)
    tips = [745, 317, 444, 556, 673] if V == 778 else np.argsort(-v[:, 0])[:5].tolist()
    return {
        "v_template": v,
        "f": f.astype(np.uint32),
        "shapedirs": rng.normal(scale=1e-3, size=(V, 3, n_shape)),
        "posedirs": rng.normal(scale=2e-3, size=(V, 3, (J - 1) * 9)),
        "J_regressor": reg,
        "J": reg @ v,
        "kintree_table": _kintree(MANO_PARENTS),
        "weights": _random_weights(rng, V, J),
        "hands_components": np.linalg.qr(rng.normal(size=(45, 45)))[0],
        "hands_mean": rng.normal(scale=0.1, size=45),
        "hands_coeffs": rng.normal(size=(4, 45)),
        "bs_style": "lbs",
        "bs_type": "lrotmin",
        "_fingertips": tips,
    }


def write_model_pickle(path, arrays: dict) -> None:
    """Write model arrays like the official files: ``shapedirs`` as a chumpy Ch, ``J_regressor``
    as a scipy CSC matrix (when they are plain arrays), keys starting with ``_`` left out."""
    out = {}
    for k, val in arrays.items():
        if k.startswith("_"):
            continue
        if k == "shapedirs" and isinstance(val, np.ndarray):
            val = FakeCh(val)
        elif k == "J_regressor" and isinstance(val, np.ndarray):
            val = FakeCSC(val)
        out[k] = val
    write_py2_pickle(path, out)


def write_fake_flame(path, *, n_vertices: int = 162, n_expr: int = 100, seed: int = 0) -> dict:
    """Write a small ``generic_model.pkl`` look-alike; returns its arrays."""
    arrays = fake_flame_arrays(n_vertices=n_vertices, n_expr=n_expr, seed=seed)
    write_model_pickle(path, arrays)
    return arrays


def write_fake_mano(path, *, n_vertices: int = 162, n_shape: int = 10, seed: int = 0) -> dict:
    """Write a small ``MANO_RIGHT.pkl`` look-alike; returns its arrays (with ``'_fingertips'``)."""
    arrays = fake_mano_arrays(n_vertices=n_vertices, n_shape=n_shape, seed=seed)
    write_model_pickle(path, arrays)
    return arrays


def write_fake_flame_landmarks(path, *, n_faces: int = 320, seed: int = 0):
    """A landmark embedding: ``.npy`` → DECA's ``landmark_embedding.npy`` (a dict saved by
    ``np.save``, 68 full landmarks under a leading axis of 1); otherwise FLAME's
    ``flame_static_embedding.pkl`` (51 landmarks, Python 2 pickle). Returns (faces [L], bary [L, 3])."""
    rng = np.random.default_rng(seed)

    def embedding(n):
        faces = rng.choice(n_faces, size=n, replace=n > n_faces)
        bary = rng.uniform(0.05, 1.0, size=(n, 3))
        return faces, bary / bary.sum(1, keepdims=True)

    if Path(path).suffix == ".npy":
        faces, bary = embedding(68)
        static_faces, static_bary = embedding(51)
        data = {
            "static_lmk_faces_idx": static_faces.astype(np.int64),
            "static_lmk_bary_coords": static_bary,
            "full_lmk_faces_idx": faces[None].astype(np.int64),
            "full_lmk_bary_coords": bary[None],
        }
        np.save(path, data, allow_pickle=True)
    else:
        faces, bary = embedding(51)
        write_py2_pickle(path, {"lmk_face_idx": faces.astype(np.uint32), "lmk_b_coords": bary})
    return faces.astype(np.int64), bary


def fake_flame_masks(vertices: np.ndarray) -> dict:
    """FLAME_masks.pkl-style regions on a sphere facing +z (y up, the subject's left at +x)."""
    v = np.asarray(vertices) / np.abs(vertices).max()
    x, y, z = v.T
    front = z > 0.2
    sel = {
        "face": front & (y < 0.75),
        "forehead": front & (y >= 0.45),
        "nose": front & (np.abs(x) < 0.2) & (np.abs(y + 0.05) < 0.25) & (z > 0.9),
        "lips": front & (np.abs(x) < 0.35) & (y > -0.6) & (y < -0.3),
        "left_eye_region": front & (x > 0.15) & (x < 0.6) & (y > 0.15) & (y < 0.45),
        "right_eye_region": front & (x < -0.15) & (x > -0.6) & (y > 0.15) & (y < 0.45),
        "scalp": (z <= 0.2) & (y > 0.3),
        "neck": y < -0.8,
        "left_ear": (x > 0.85) & (np.abs(y) < 0.35),
        "right_ear": (x < -0.85) & (np.abs(y) < 0.35),
    }
    return {k: np.nonzero(m)[0].astype(np.int64) for k, m in sel.items()}


def write_fake_flame_masks(path, vertices: np.ndarray) -> dict:
    """Write a ``FLAME_masks.pkl`` look-alike for ``vertices``; returns the regions."""
    masks = fake_flame_masks(vertices)
    write_py2_pickle(path, masks)
    return masks


def write_procedural_head_as_flame(folder) -> dict:
    """The procedural head written as the three FLAME files a user hands in: ``generic_model.pkl``
    (its blend shapes padded to FLAME's 300 identity components, then its 50 expression ones;
    float32 to keep the file small), DECA's ``landmark_embedding.npy`` (its landmarks where
    MediaPipe puts them, as the front end's default embeds them) and ``FLAME_masks.pkl`` (its
    regions under their own names). A FLAME model loaded from them poses exactly as the
    procedural head: the reference for the FLAME path through the chain. Returns the paths and
    the procedural head (MediaPipe embedding)."""
    from warpavatar.models.landmark_embedding import MEDIAPIPE_LAYOUT, for_face_landmarks
    from warpavatar.models.procedural_head import build_procedural_head

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    head = for_face_landmarks(build_procedural_head(), MEDIAPIPE_LAYOUT)
    V, S, E = head.vertex_count, head.shape_count, head.expression_count
    assert E == 50, "the FLAME path keeps 50 expression components"
    shapedirs = np.zeros((V, 3, 300 + E), np.float32)
    shapedirs[:, :, :S] = head.shapedirs.numpy()
    shapedirs[:, :, 300:] = head.exprdirs.numpy()
    parents = head.parents.numpy().tolist()
    arrays = {
        "v_template": head.v_template.numpy().astype(np.float64),
        "f": head.faces.numpy().astype(np.uint32),
        "shapedirs": shapedirs,
        "posedirs": head.posedirs.numpy().T.reshape(V, 3, -1).astype(np.float32),
        "J_regressor": head.j_regressor.numpy().astype(np.float64),
        "kintree_table": _kintree(parents),
        "weights": head.lbs_weights.numpy().astype(np.float64),
        "bs_style": "lbs",
        "bs_type": "lrotmin",
    }
    paths = {"flame": folder / "generic_model.pkl", "flame_landmarks": folder / "landmark_embedding.npy",
             "flame_masks": folder / "FLAME_masks.pkl"}
    write_model_pickle(paths["flame"], arrays)
    np.save(paths["flame_landmarks"], {"full_lmk_faces_idx": head.landmark_faces.numpy()[None].astype(np.int64),
                                       "full_lmk_bary_coords": head.landmark_bary.numpy()[None].astype(np.float64)}, allow_pickle=True)
    write_py2_pickle(paths["flame_masks"], {k: v.numpy().astype(np.int64) for k, v in head.regions.items()})
    return {**paths, "head": head}
