"""Safe reading of the licensed FLAME / MANO model pickles, without chumpy or scipy.

The official ``generic_model.pkl`` (FLAME) and ``MANO_RIGHT.pkl`` / ``MANO_LEFT.pkl`` files are
Python 2 pickles (protocol 2). Besides plain numpy arrays they hold

* ``chumpy.ch.Ch`` objects (e.g. ``shapedirs``): their pickled state is a dict whose key ``'x'``
  holds the ndarray;
* a ``scipy.sparse`` CSC matrix (``J_regressor``): its state is a dict with ``data``,
  ``indices``, ``indptr`` and ``_shape`` (very old scipy: ``shape``).

A plain ``pickle.load`` would import chumpy and scipy and, worse, run whatever callable a
tampered file names. :class:`RestrictedUnpickler` resolves only an allow-list of globals: the
numpy functions that rebuild arrays, dtypes and scalars, a few inert builtins, and inert
stand-ins for the chumpy and scipy.sparse classes. Anything else raises :class:`UserError`
naming the file and the forbidden global, before it is called.
"""

from __future__ import annotations

import copyreg
import io
import os
import pickle
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import UserError

__all__ = [
    "AtLeast",
    "ModelFile",
    "ChumpyObject",
    "SparseMatrix",
    "RestrictedUnpickler",
    "load_pickle",
    "load_model_pickle",
    "load_npy",
]


# stand-ins --------------------------------------------------------------------------------------
class ChumpyObject:
    """Inert stand-in for any ``chumpy`` class found in a pickle.

    Only a terminal ``chumpy.ch.Ch`` (state key ``'x'``) carries an array; other chumpy classes
    (``chumpy.ch_ops.add``, ``chumpy.reordering.transpose``, ...) are lazy expressions, kept
    opaque: :meth:`to_numpy` raises for them, and callers report the key.
    """

    class_path = "chumpy.ch.Ch"  # overwritten per subclass built by _chumpy_class

    def __setstate__(self, state):
        # keep the state as data; never call anything from it
        self.state = state

    @property
    def is_array(self) -> bool:
        state = getattr(self, "state", None)
        return isinstance(state, dict) and "x" in state

    def to_numpy(self) -> np.ndarray:
        if not self.is_array:
            raise TypeError(f"{self.class_path} is a chumpy expression, not a stored array")
        return np.asarray(_to_numpy_tree(self.state["x"]))

    def __repr__(self) -> str:
        return f"<stand-in for {self.class_path}>"


_chumpy_classes: dict[str, type] = {}


def _chumpy_class(module: str, name: str) -> type:
    """One stand-in subclass per chumpy class path, so the error messages can name it."""
    path = f"{module}.{name}"
    if path not in _chumpy_classes:
        _chumpy_classes[path] = type(f"ChumpyStandIn_{name}", (ChumpyObject,), {"class_path": path})
    return _chumpy_classes[path]


class SparseMatrix:
    """Inert stand-in for a scipy CSC / CSR matrix; :meth:`to_dense` rebuilds it with numpy."""

    layout = "csc"  # overwritten by the CSR subclass
    class_path = "scipy.sparse.csc_matrix"

    def __setstate__(self, state):
        self.state = state

    def to_dense(self) -> np.ndarray:
        """The dense [rows, cols] array; duplicate entries add up, as in scipy."""
        st = getattr(self, "state", None)
        if not isinstance(st, dict):
            raise ValueError("sparse matrix without a state dict")
        shape = st.get("_shape", st.get("shape"))
        if shape is None or any(k not in st for k in ("data", "indices", "indptr")):
            raise ValueError(f"sparse matrix state lacks data/indices/indptr/_shape (has {sorted(st)})")
        rows, cols = (int(s) for s in _to_numpy_tree(shape))
        data = np.asarray(_to_numpy_tree(st["data"])).reshape(-1)
        indices = np.asarray(_to_numpy_tree(st["indices"])).reshape(-1).astype(np.int64)
        indptr = np.asarray(_to_numpy_tree(st["indptr"])).reshape(-1).astype(np.int64)
        major, minor = (cols, rows) if self.layout == "csc" else (rows, cols)
        if indptr.shape[0] != major + 1 or indptr[0] != 0 or np.any(np.diff(indptr) < 0):
            raise ValueError(f"sparse indptr of length {indptr.shape[0]} does not fit shape ({rows}, {cols})")
        if int(indptr[-1]) != data.shape[0] or data.shape[0] != indices.shape[0]:
            raise ValueError("sparse data / indices / indptr lengths disagree")
        if indices.size and (indices.min() < 0 or indices.max() >= minor):
            raise ValueError(f"sparse indices out of range for shape ({rows}, {cols})")
        major_index = np.repeat(np.arange(major), np.diff(indptr))
        dense = np.zeros((rows, cols), dtype=data.dtype if data.size else np.float64)
        if self.layout == "csc":
            np.add.at(dense, (indices, major_index), data)
        else:
            np.add.at(dense, (major_index, indices), data)
        return dense

    def __repr__(self) -> str:
        return f"<stand-in for {self.class_path}>"


class _CSCMatrix(SparseMatrix):
    layout = "csc"
    class_path = "scipy.sparse.csc_matrix"


class _CSRMatrix(SparseMatrix):
    layout = "csr"
    class_path = "scipy.sparse.csr_matrix"


# the allow-list ---------------------------------------------------------------------------------
def _numpy_multiarray():
    try:  # numpy >= 2
        from numpy._core import multiarray
    except ImportError:  # numpy 1.x
        from numpy.core import multiarray
    return multiarray


def _numpy_frombuffer():
    try:
        from numpy._core.numeric import _frombuffer
    except ImportError:
        from numpy.core.numeric import _frombuffer
    return _frombuffer


def _build_allowed() -> dict[tuple[str, str], Any]:
    ma = _numpy_multiarray()
    allowed: dict[tuple[str, str], Any] = {}
    # numpy: array, dtype and scalar reconstruction under the numpy 1 and numpy 2 module names
    for mod in ("numpy.core.multiarray", "numpy._core.multiarray"):
        allowed[(mod, "_reconstruct")] = ma._reconstruct
        allowed[(mod, "scalar")] = ma.scalar
    for mod in ("numpy.core.numeric", "numpy._core.numeric"):
        allowed[(mod, "_frombuffer")] = _numpy_frombuffer()
    allowed[("numpy", "ndarray")] = np.ndarray
    allowed[("numpy", "dtype")] = np.dtype
    # builtins that only build containers / plain values (python 2 and 3 module names)
    for mod in ("builtins", "__builtin__"):
        for name in ("object", "set", "frozenset", "list", "dict", "tuple", "str", "int", "float",
                     "complex", "bool"):
            allowed[(mod, name)] = getattr(__import__("builtins"), name)
    allowed[("__builtin__", "unicode")] = str
    allowed[("__builtin__", "long")] = int
    # python 3 protocol <= 2 writes bytes as _codecs.encode(text, 'latin1'): a pure conversion
    allowed[("_codecs", "encode")] = __import__("codecs").encode
    # protocol 0/1 object reconstruction; its class argument is itself resolved through this list
    for mod in ("copyreg", "copy_reg"):
        allowed[(mod, "_reconstructor")] = copyreg._reconstructor
    # scipy.sparse matrices (every module path scipy has used for them)
    for mod in ("scipy.sparse.csc", "scipy.sparse._csc", "scipy.sparse"):
        allowed[(mod, "csc_matrix")] = _CSCMatrix
        allowed[(mod, "csc_array")] = _CSCMatrix
    for mod in ("scipy.sparse.csr", "scipy.sparse._csr", "scipy.sparse"):
        allowed[(mod, "csr_matrix")] = _CSRMatrix
        allowed[(mod, "csr_array")] = _CSRMatrix
    return allowed


_ALLOWED: dict[tuple[str, str], Any] | None = None


class RestrictedUnpickler(pickle.Unpickler):
    """An unpickler that resolves only the allow-listed globals (see the module docstring).

    ``source`` names the file in error messages.
    """

    def __init__(self, file, *, source: str):
        super().__init__(file, encoding="latin1")
        self.source = source

    def find_class(self, module: str, name: str):
        global _ALLOWED
        if _ALLOWED is None:
            _ALLOWED = _build_allowed()
        obj = _ALLOWED.get((module, name))
        if obj is not None:
            return obj
        if module == "chumpy" or module.startswith("chumpy."):
            # chumpy objects become inert records; the class name must look like a class name
            if name.isidentifier():
                return _chumpy_class(module, name)
        raise UserError(
            f"{self.source}: refusing to load {module}.{name} from this pickle: only numpy arrays, "
            "plain containers, chumpy arrays and scipy sparse matrices are allowed in a model file"
        )

    def persistent_load(self, pid):
        raise UserError(f"{self.source}: the pickle uses persistent ids, which a model file never has")


# loading ----------------------------------------------------------------------------------------
def _read_bytes(path: str | os.PathLike, what: str) -> bytes:
    p = Path(path)
    if not p.is_file():
        raise UserError(f"{path}: {what} not found (no such file)")
    return p.read_bytes()


def _unpickle(data: bytes, source: str) -> Any:
    try:
        return RestrictedUnpickler(io.BytesIO(data), source=source).load()
    except UserError:
        raise
    except EOFError as exc:
        raise UserError(f"{source}: the pickle ends early (truncated or incomplete file)") from exc
    except RecursionError as exc:
        raise UserError(f"{source}: the pickle is nested too deeply") from exc
    except Exception as exc:  # UnpicklingError, or a bad argument to an allowed constructor
        raise UserError(f"{source}: not a readable pickle ({type(exc).__name__}: {exc})") from exc


def _to_numpy_tree(obj: Any, depth: int = 0) -> Any:
    """Replace stand-ins by numpy arrays (chumpy arrays, dense sparse matrices), recursively.

    Opaque chumpy expressions are left as :class:`ChumpyObject` for the caller to report.
    """
    if depth > 50:
        raise ValueError("containers nested more than 50 levels deep")
    if isinstance(obj, ChumpyObject):
        return obj.to_numpy() if obj.is_array else obj
    if isinstance(obj, SparseMatrix):
        return obj.to_dense()
    if isinstance(obj, dict):
        return {k: _to_numpy_tree(v, depth + 1) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_to_numpy_tree(v, depth + 1) for v in obj]
    if isinstance(obj, tuple):
        return tuple(_to_numpy_tree(v, depth + 1) for v in obj)
    return obj


def load_pickle(path: str | os.PathLike, *, what: str = "pickle file") -> Any:
    """Load any pickle through :class:`RestrictedUnpickler` (latin1 strings, Python 2 safe) and
    convert chumpy arrays and sparse matrices to dense numpy arrays.

    Raises:
        UserError: missing or truncated file, a forbidden global, a malformed sparse matrix.
    """
    source = str(path)
    obj = _unpickle(_read_bytes(path, what), source)
    try:
        return _to_numpy_tree(obj)
    except (TypeError, ValueError) as exc:
        raise UserError(f"{source}: {exc}") from exc


def load_model_pickle(path: str | os.PathLike) -> dict[str, Any]:
    """A FLAME / MANO model pickle as a dict of numpy arrays (and plain values).

    ``chumpy.ch.Ch`` arrays become ndarrays, ``scipy.sparse`` matrices become dense ndarrays,
    chumpy expressions stay :class:`ChumpyObject` (the model loaders reject them by key).
    """
    obj = load_pickle(path, what="model file")
    if not isinstance(obj, dict):
        raise UserError(f"{path}: expected a pickled dict of model arrays, got {type(obj).__name__}")
    return {str(k): v for k, v in obj.items()}


def load_npy(path: str | os.PathLike, *, what: str = ".npy file") -> np.ndarray:
    """Load a ``.npy`` file; object arrays (a pickled dict, as in DECA's ``landmark_embedding.npy``)
    go through :class:`RestrictedUnpickler` instead of ``np.load(allow_pickle=True)``."""
    from numpy.lib import format as npy_format

    source = str(path)
    data = _read_bytes(path, what)
    fp = io.BytesIO(data)
    try:
        version = npy_format.read_magic(fp)
        if version == (1, 0):
            _, _, dtype = npy_format.read_array_header_1_0(fp)
        elif version in ((2, 0), (3, 0)):
            _, _, dtype = npy_format.read_array_header_2_0(fp)
        else:
            raise ValueError(f"unsupported .npy version {version}")
    except Exception as exc:
        raise UserError(f"{source}: not a readable .npy file ({exc})") from exc
    if not dtype.hasobject:
        try:
            return np.load(io.BytesIO(data), allow_pickle=False)
        except Exception as exc:
            raise UserError(f"{source}: not a readable .npy file ({exc})") from exc
    obj = _unpickle(data[fp.tell():], source)
    try:
        return _to_numpy_tree(obj)
    except (TypeError, ValueError) as exc:
        raise UserError(f"{source}: {exc}") from exc


# checked access to a model file's arrays -------------------------------------------------------
class AtLeast:
    """A shape entry that must be ``>= n``; ``text`` is how the expectation is printed."""

    def __init__(self, n: int, text: str | None = None):
        self.n = int(n)
        self.text = text or f">= {n}"

    def ok(self, d: int) -> bool:
        return d >= self.n


def _shape_text(shape) -> str:
    parts = []
    for s in shape:
        parts.append("*" if s is None else (s.text if isinstance(s, AtLeast) else str(s)))
    return "(" + ", ".join(parts) + ("," if len(parts) == 1 else "") + ")"


class ModelFile:
    """The arrays of one loaded model file, each fetched with a key, shape and dtype check whose
    :class:`UserError` names the file, the key, the expected and the actual shape."""

    def __init__(self, path: str | os.PathLike, data: dict[str, Any], *, what: str):
        self.path = str(path)
        self.data = data
        self.what = what  # e.g. "FLAME model", for the missing-key hint

    def error(self, key: str, message: str) -> UserError:
        return UserError(f"{self.path}: {key!r} {message}")

    def has(self, key: str) -> bool:
        return key in self.data

    def array(self, key: str, shape: tuple, *, integer: bool = False, hint: str = "") -> np.ndarray:
        """``data[key]`` as an ndarray of the given shape (entries: int, None = any, AtLeast).

        ``integer``: the values must be whole numbers (returned as int64); otherwise they must
        be finite real numbers (returned as float64). ``hint`` is appended to a shape error.
        """
        if key not in self.data:
            raise UserError(
                f"{self.path}: missing key {key!r} (found {sorted(self.data)}); is this a {self.what} file?"
            )
        value = self.data[key]
        if isinstance(value, ChumpyObject):
            raise self.error(key, f"is a chumpy expression ({value.class_path}), not a stored array; "
                             "re-save the file with plain arrays")
        try:
            arr = np.asarray(value)
        except Exception as exc:
            raise self.error(key, f"is not an array ({type(value).__name__})") from exc
        if arr.dtype.kind not in "biuf":
            raise self.error(key, f"has dtype {arr.dtype}, expected numbers")
        want = _shape_text(shape)
        ok = arr.ndim == len(shape) and all(
            s is None or (s.ok(d) if isinstance(s, AtLeast) else s == d) for s, d in zip(shape, arr.shape)
        )
        if not ok:
            raise self.error(key, f"has shape {tuple(arr.shape)}, expected {want}" + (f" ({hint})" if hint else ""))
        if integer:
            if arr.dtype.kind == "f":
                if not np.all(np.isfinite(arr)) or np.any(arr != np.round(arr)):
                    raise self.error(key, "must hold whole numbers (indices)")
            return arr.astype(np.int64)
        arr = arr.astype(np.float64)
        if not np.all(np.isfinite(arr)):
            raise self.error(key, "holds NaN or infinite values")
        return arr

    # structure checks shared by the FLAME and MANO loaders ----------------------------------
    def faces(self, key: str, vertex_count: int) -> np.ndarray:
        """Triangle indices [F, 3] (int64), each in [0, vertex_count)."""
        f = self.array(key, (None, 3), integer=True)
        if f.shape[0] == 0:
            raise self.error(key, "has no triangles")
        if f.min() < 0 or f.max() >= vertex_count:
            raise self.error(key, f"indexes vertices {int(f.min())}..{int(f.max())}, but 'v_template' has "
                             f"{vertex_count} vertices")
        return f

    def kintree_parents(self, key: str, joint_count: int) -> np.ndarray:
        """Parent per joint [J] (int64, −1 at the root) from a kintree table [2, J] whose second
        row is 0..J−1; every other joint's parent must come before it."""
        kt = self.array(key, (2, joint_count), integer=True)
        if not np.array_equal(kt[1], np.arange(joint_count)):
            raise self.error(key, f"second row is {kt[1].tolist()}, expected joint ids 0..{joint_count - 1}")
        parents = kt[0].copy()
        parents[0] = -1  # the root's entry is a sentinel (2**32 - 1 in the official files)
        bad = [j for j in range(1, joint_count) if not 0 <= parents[j] < j]
        if bad:
            raise self.error(key, f"joint {bad[0]} has parent {int(parents[bad[0]])}; each joint's parent "
                             "must be an earlier joint")
        return parents

    def skin_weights(self, key: str, vertex_count: int, joint_count: int) -> np.ndarray:
        """Skinning weights [V, J]: non-negative rows that sum to 1 (to 1e-3)."""
        w = self.array(key, (vertex_count, joint_count))
        if w.min() < -1e-6:
            raise self.error(key, f"has a negative weight ({w.min():.3g})")
        worst = float(np.abs(w.sum(1) - 1.0).max())
        if worst > 1e-3:
            raise self.error(key, f"rows must sum to 1 (worst row is off by {worst:.3g})")
        return w

    def regressor(self, key: str, joint_count: int, vertex_count: int) -> np.ndarray:
        """Joint regressor [J, V] (a sparse matrix in the official files, densified)."""
        return self.array(key, (joint_count, vertex_count))
