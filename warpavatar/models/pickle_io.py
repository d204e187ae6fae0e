"""Safe reading of the licensed FLAME / MANO model pickles, without chumpy or scipy.

The official ``generic_model.pkl`` (FLAME) and ``MANO_RIGHT.pkl`` / ``MANO_LEFT.pkl`` files are
Python 2 pickles (protocol 2). Besides plain numpy arrays they hold

* ``chumpy.ch.Ch`` objects (e.g. ``shapedirs``): their pickled state is a dict whose key ``'x'``
  holds the ndarray;
* a ``scipy.sparse`` CSC matrix (``J_regressor``): its state is a dict with ``data``,
  ``indices``, ``indptr`` and ``_shape`` (very old scipy: ``shape``).

A plain ``pickle.load`` would import chumpy and scipy and run whatever callable a tampered file
names. Even numpy's own reconstruction functions are unsafe on hostile input: they trust their
arguments, so an object dtype over bytes from the file (``numpy.ndarray(shape, dtype('O'),
buffer)``, ``scalar(dtype('O'), b'........')``, a dtype whose ``__setstate__`` clears its
object flags) makes numpy read pointers from the file, and the process crashes.

What :class:`RestrictedUnpickler` (and so :func:`load_pickle`, :func:`load_model_pickle` and the
pickle inside an object ``.npy`` read by :func:`load_npy`) guarantees, for any input of N bytes:

* **Nothing from the file is called or imported.** The globals a pickle names resolve through a
  fixed allow-list to inert stand-ins defined here, never to the real objects; numpy's own
  ``_reconstruct`` / ``scalar`` / ``_frombuffer`` / ``ndarray`` / ``dtype`` are never called with
  anything from the file. ``REDUCE`` only invokes this module's *pure constructors of plain
  data*, each checking its arguments: the builtin containers and scalars (``set``, ``dict``,
  ``str``, ``int``, ...: copying only lists, tuples, sets and dicts, decoding only Latin-1 /
  ASCII / UTF-8, never calling ``repr``), ``_codecs.encode`` of text to Latin-1 / ASCII / UTF-8,
  ``copyreg._reconstructor`` of the chumpy / scipy stand-in classes only, and the stand-ins for
  numpy's ``dtype``, ``_reconstruct``, ``scalar`` and ``_frombuffer``. ``numpy.ndarray`` and
  ``builtins.object`` are names only (the class argument of ``_reconstruct``, the base argument of
  ``_reconstructor``). ``NEWOBJ`` only instantiates stand-in classes, ``BUILD`` only sets the
  state of a stand-in (once), ``APPEND`` / ``SETITEM`` / ``ADDITEMS`` only fill real lists, dicts
  and sets; persistent ids, extension codes, out-of-band buffers and ``INST`` / ``OBJ`` are
  refused.
* **numpy only ever sees validated plain data.** A dtype is rebuilt as ``np.dtype(name)`` from a
  checked name (``b1``, ``iN``, ``uN``, ``fN``, ``cN``, ``S<n>``, ``U<n>``, with itemsize > 0, or
  ``O``); of its pickled state (flags, fields, sizes: what numpy would trust) only the
  byte-order character is kept. A numeric array is ``np.frombuffer(raw).copy()`` of exactly
  prod(shape) · itemsize bytes (booleans normalised to 0 / 1, text checked for valid code
  points); an object array is filled from a list of exactly prod(shape) already-loaded objects.
  Object scalars and object arrays from raw bytes are refused.
* **Bounded time and memory.**

  - The pickle machine is the pure-Python one, with a dict memo and no buffer allocated before
    its bytes are read, so the plain objects it builds are O(N); the opcodes whose object is much
    larger than their encoding (``MARK``, empty list / dict / set, small tuples, memo entries)
    are charged to the budget below.
  - Dict keys and set members must be strings, bytes, bools, None, floats or ints below 2**61:
    their hashes are cheap and cannot be made to collide at will (tuple hashes are not cached
    and, like complex and big-int hashes, collide at will), so every dict and set is built in
    linear time.
  - One budget of ``BYTES_PER_FILE_BYTE`` · N + ``SLACK_BYTES`` (16 · N + 256 MiB) bounds what is
    built: every array (a shared one once), every densified sparse matrix, every copy made by a
    constructor. The same bound holds for the result counted *as if every shared object were
    copied at each place it appears*, so that no consumer walking or copying the result
    (``np.asarray``, ``repr``) can blow up either.
  - Conversion is memoised by object id: shared sub-objects are converted once, the pass is
    linear. Containers nest at most ``MAX_DEPTH`` (50) levels along any path; an object that
    contains itself is refused; a sparse matrix densifies to at most ``MAX_SPARSE_DENSE``
    (2**24) elements.
  - A plain ``.npy`` must hold exactly the bytes its header declares (``np.load`` would allocate
    the declared size first); an object ``.npy`` must unpickle to an array of its declared shape.
* **Every failure is a** :class:`UserError` with a one-line message that names the file (and,
  for a problem found while converting, where in the pickle it is, e.g. ``(at ['J_regressor'])``);
  never a crash, a hang or a traceback.

:class:`RestrictedUnpickler` returns the converted tree: numpy arrays (chumpy arrays and sparse
matrices densified), plain containers and scalars, and :class:`ChumpyObject` for chumpy
expressions, which the model loaders reject by key.
"""

from __future__ import annotations

import io
import math
import os
import pickle
import re
import struct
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
    "MAX_DEPTH",
    "MAX_SPARSE_DENSE",
    "BYTES_PER_FILE_BYTE",
    "SLACK_BYTES",
]

# limits -----------------------------------------------------------------------------------------
MAX_DEPTH = 50  # containers / arrays / stand-ins nested along any path of the result
MAX_SPARSE_DENSE = 2**24  # elements of one densified sparse matrix (FLAME's J_regressor: 5 x 5023)
BYTES_PER_FILE_BYTE = 16  # the budget grows with the file: a pickled list of None costs 8 per byte
SLACK_BYTES = 2**28  # room for densified sparse matrices, whose dense size the file does not pay for
_KEY_INT_LIMIT = 2**61 - 2  # below this an int is its own hash (sys.hash_info.modulus is 2**61 - 1)
_MAX_NDIM = 64
_MAX_DIM = 2**62


class _Refusal(ValueError):
    """Why the file is rejected; :class:`RestrictedUnpickler` turns it into a UserError naming
    the file. A ValueError, so that the public ``to_dense`` / ``to_numpy`` keep raising those."""


def _short(text: str, limit: int = 160) -> str:
    """Names and values from the file go into one-line messages: escape control characters
    (a newline would split the message) and bound the length."""
    if not text.isprintable():
        text = text.encode("unicode_escape").decode("ascii")
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _describe(obj: Any) -> str:
    """What an object on the pickle stack is, without calling anything of it."""
    if isinstance(obj, (_Constructor, _Marker, _StandInClass)):
        return obj.path
    if isinstance(obj, (ChumpyObject, SparseMatrix)):
        return f"{obj.class_path} object"
    return {_ArrayRecord: "numpy array", _DtypeRecord: "numpy dtype"}.get(type(obj), type(obj).__name__)


def _a(obj: Any) -> str:
    """``_describe`` with an article, for "refusing X of a list" style messages."""
    what = _describe(obj)
    if isinstance(obj, (_Constructor, _Marker, _StandInClass)):
        return what  # a name: "refusing builtins.str of numpy.dtype"
    return ("an " if what[0] in "aeiou" else "a ") + what


class _Budget:
    """Bytes that converting one file may still allocate (see the module docstring)."""

    def __init__(self, file_size: int):
        self.limit = BYTES_PER_FILE_BYTE * max(int(file_size), 0) + SLACK_BYTES
        self.spent = 0

    def charge(self, nbytes: int, what: str) -> None:
        self.spent += nbytes
        if self.spent > self.limit:
            raise _Refusal(
                f"{what} would take what this file builds past {self.limit} bytes "
                f"({BYTES_PER_FILE_BYTE} per byte of the file + {SLACK_BYTES >> 20} MiB)"
            )


# stand-ins --------------------------------------------------------------------------------------
class ChumpyObject:
    """Inert stand-in for any ``chumpy`` class found in a pickle.

    Only a terminal ``chumpy.ch.Ch`` (state key ``'x'``) carries an array; other chumpy classes
    (``chumpy.ch_ops.add``, ``chumpy.reordering.transpose``, ...) are lazy expressions, kept
    opaque: :meth:`to_numpy` raises for them, and callers report the key.
    """

    class_path = "chumpy.ch.Ch"  # the pickled class, set per instance
    state = None

    def __init__(self, class_path: str | None = None):
        if class_path is not None:
            self.class_path = class_path

    def __setstate__(self, state):
        # keep the state as data; never call anything from it
        self.state = state

    @property
    def is_array(self) -> bool:
        state = self.state
        return isinstance(state, dict) and "x" in state

    def to_numpy(self) -> np.ndarray:
        if not self.is_array:
            raise TypeError(f"{self.class_path} is a chumpy expression, not a stored array")
        return _to_numpy_tree(self)

    def __repr__(self) -> str:
        return f"<stand-in for {self.class_path}>"


class SparseMatrix:
    """Inert stand-in for a scipy CSC / CSR matrix; :meth:`to_dense` rebuilds it with numpy."""

    layout = "csc"  # overwritten by the CSR subclass
    class_path = "scipy.sparse.csc_matrix"
    state = None

    def __setstate__(self, state):
        self.state = state

    def to_dense(self) -> np.ndarray:
        """The dense [rows, cols] array; duplicate entries add up, as in scipy."""
        return _to_numpy_tree(self)

    def __repr__(self) -> str:
        return f"<stand-in for {self.class_path}>"


class _CSCMatrix(SparseMatrix):
    layout = "csc"
    class_path = "scipy.sparse.csc_matrix"


class _CSRMatrix(SparseMatrix):
    layout = "csr"
    class_path = "scipy.sparse.csr_matrix"


class _StandInClass:
    """What a chumpy / scipy class name resolves to: instantiable only by ``NEWOBJ``,
    ``copyreg._reconstructor`` or a call without arguments, always as an inert record."""

    __slots__ = ("path", "cls")

    def __init__(self, path: str, cls: type):
        self.path, self.cls = path, cls

    def new(self):
        obj = self.cls.__new__(self.cls)
        obj.class_path = self.path
        return obj

    def __repr__(self) -> str:
        return f"<stand-in class {self.path}>"


class _Marker:
    """An allowed name that is never called: ``numpy.ndarray`` (the class argument of
    ``_reconstruct``) and ``builtins.object`` (the base argument of ``copyreg._reconstructor``)."""

    __slots__ = ("path",)

    def __init__(self, path: str):
        self.path = path

    def __repr__(self) -> str:
        return f"<{self.path}>"


_NDARRAY = _Marker("numpy.ndarray")
_OBJECT = _Marker("builtins.object")


class _DtypeRecord:
    """``numpy.dtype(name, align, copy)`` as pickled: the dtype is rebuilt from a checked name;
    of the pickled state (flags, fields, sizes, which numpy would trust) only the byte order is
    kept."""

    _NAME = re.compile(r"([biufcSU])([0-9]{1,7})|O[48]?|\?")
    byteorder = "="

    def __init__(self, name):
        if type(name) is not str or not self._NAME.fullmatch(name):
            raise _Refusal(f"refusing numpy dtype {_short(repr(name), 40)}: only bool, integer, float, "
                           "complex, fixed-length bytes / text and object dtypes are allowed")
        try:
            base = np.dtype(object if name.startswith("O") else name)
        except (TypeError, ValueError) as exc:
            raise _Refusal(f"refusing numpy dtype {name!r}: {exc}") from None
        plain = base.kind in "biufcSU" and base.itemsize > 0 and not base.hasobject
        if not (plain or base.kind == "O") or base.fields is not None or base.subdtype is not None:
            raise _Refusal(f"refusing numpy dtype {name!r} ({base})")
        self.base = base

    def __setstate__(self, state):
        if type(state) is not tuple or len(state) < 2 or state[1] not in ("<", ">", "|", "="):
            raise _Refusal(f"refusing the state of numpy dtype {self.base}: not a (version, byte order, ...) tuple")
        self.byteorder = state[1]

    def realise(self) -> np.dtype:
        dt = self.base
        if self.byteorder in "<>" and dt.byteorder != "|":
            dt = dt.newbyteorder(self.byteorder)
        return dt


class _ArrayRecord:
    """A numpy array as pickled (``_reconstruct`` + ``BUILD``, or ``_frombuffer``), validated
    when its state is set and built by :class:`_Converter` (once, however often it is shared)."""

    def __init__(self):
        self.dtype: np.dtype | None = None  # None until the state is set

    def __setstate__(self, state):
        if type(state) is not tuple or len(state) not in (4, 5):
            raise _Refusal("refusing a numpy array state that is not a (version, shape, dtype, fortran, data) tuple")
        if len(state) == 5:
            version, *state = state
            if type(version) is not int or version not in (0, 1):
                raise _Refusal(f"refusing numpy array state version {_short(repr(version), 40)}")
        shape, dtype, fortran, raw = state
        if type(fortran) not in (bool, int) or fortran not in (0, 1):
            raise _Refusal("refusing a numpy array state whose Fortran flag is not a bool")
        self.set(raw, dtype, shape, bool(fortran))

    def set(self, raw, dtype, shape, fortran: bool) -> None:
        if not isinstance(dtype, _DtypeRecord):
            raise _Refusal(f"refusing a numpy array whose dtype is {_a(dtype)}")
        dt = dtype.realise()
        if type(shape) is not tuple or len(shape) > _MAX_NDIM or not all(
                type(d) is int and 0 <= d <= _MAX_DIM for d in shape):
            raise _Refusal("refusing a numpy array whose shape is not a tuple of non-negative ints")
        count = math.prod(shape)
        if dt.kind == "O":
            # numpy pickles object arrays as a flat list of the (already loaded) elements
            if type(raw) is not list or len(raw) != count:
                raise _Refusal(f"refusing an object array of shape {shape} whose elements are not a list of "
                               f"{count} objects")
        else:
            if type(raw) not in (bytes, bytearray, str) or len(raw) != count * dt.itemsize:
                given = f"{len(raw)} bytes" if type(raw) in (bytes, bytearray, str) else f"{_a(raw)}"
                raise _Refusal(f"refusing a numpy array of shape {shape} and dtype {dt}: it needs "
                               f"{count * dt.itemsize} bytes of data, the pickle gives {given}")
        self.raw, self.dtype, self.shape, self.fortran = raw, dt, shape, fortran


class _Constructor:
    """An allowed pure constructor; only :meth:`RestrictedUnpickler.load_reduce` invokes it."""

    __slots__ = ("path", "fn")

    def __init__(self, path: str, fn):
        self.path, self.fn = path, fn

    def __repr__(self) -> str:
        return f"<allowed constructor {self.path}>"


# the allow-list ---------------------------------------------------------------------------------
_ALLOWED: dict[tuple[str, str], Any] = {}


def _allow(*paths: str):
    """Register ``fn(unpickler, *args)`` as the constructor that each ``module.name`` resolves to."""

    def register(fn):
        ctor = _Constructor(paths[0], fn)
        for path in paths:
            _ALLOWED[tuple(path.rsplit(".", 1))] = ctor
        return fn

    return register


_PLAIN_SCALARS = (type(None), bool, int, float, complex, str, bytes)  # what builtins.bool accepts
_TEXT_CODECS = {"latin1", "latin-1", "iso-8859-1", "iso8859-1", "ascii", "utf-8", "utf8"}


_KEY_TYPES = (str, bytes, bool, type(None), float, int)


def _check_key(obj) -> None:
    """Python hashes dict keys and set members itself. A tuple's hash is not cached (a DAG of
    shared tuples hashes in exponential time), and tuple, complex and large-int hashes can be
    made to collide at will (quadratic insertion). str / bytes hashes are salted per process, an
    int below 2**61 is its own hash, floats collide in tiny groups only: allow those."""
    t = type(obj)
    if t not in _KEY_TYPES:
        raise _Refusal(f"refusing {_a(obj)} as a dict key / set member: only strings and numbers are")
    if t is int and not -_KEY_INT_LIMIT <= obj <= _KEY_INT_LIMIT:
        raise _Refusal("refusing an int beyond +-2**61 as a dict key / set member")


def _atom_cost(obj) -> int:
    if type(obj) in (str, bytes, bytearray):
        return len(obj)
    if type(obj) is int:
        return 8 + obj.bit_length() // 8
    if isinstance(obj, np.generic):
        return max(8, obj.itemsize)
    return 8


def _items(u, path: str, obj, *, keys: bool):
    """The elements of a list / tuple / set argument, charged as a copy."""
    if type(obj) not in (list, tuple, set, frozenset):
        raise _Refusal(f"refusing {path} of {_a(obj)}: only lists, tuples and sets are copied")
    u.budget.charge(8 * len(obj), f"{path} of {len(obj)} items")
    if keys:
        for item in obj:
            _check_key(item)
    return obj


@_allow("builtins.list", "__builtin__.list")
def _list(u, items=()):
    return list(_items(u, "builtins.list", items, keys=False))


@_allow("builtins.tuple", "__builtin__.tuple")
def _tuple(u, items=()):
    return tuple(_items(u, "builtins.tuple", items, keys=False))


@_allow("builtins.set", "__builtin__.set")
def _set(u, items=()):
    return set(_items(u, "builtins.set", items, keys=True))


@_allow("builtins.frozenset", "__builtin__.frozenset")
def _frozenset(u, items=()):
    return frozenset(_items(u, "builtins.frozenset", items, keys=True))


@_allow("builtins.dict", "__builtin__.dict")
def _dict(u, items=()):
    if type(items) is dict:
        u.budget.charge(48 * len(items), f"builtins.dict of {len(items)} items")
        return dict(items)  # its keys were checked when it was built
    pairs = _items(u, "builtins.dict", items, keys=False)
    if not all(type(p) is tuple and len(p) == 2 for p in pairs):
        raise _Refusal("refusing builtins.dict of something other than (key, value) pairs")
    u.budget.charge(48 * len(pairs), f"builtins.dict of {len(pairs)} items")
    for key, _ in pairs:
        _check_key(key)
    return dict(pairs)


def _text_codec(path: str, encoding, errors) -> None:
    if type(encoding) is not str or encoding.lower() not in _TEXT_CODECS or errors != "strict":
        raise _Refusal(f"refusing {path} with encoding {_short(repr(encoding), 40)}: only Latin-1, ASCII and "
                       "UTF-8 (strict) are allowed")


@_allow("builtins.str", "__builtin__.str", "__builtin__.unicode")
def _str(u, obj="", encoding=None, errors="strict"):
    # str(x) of anything but text would run its __repr__: only decoding is allowed
    if encoding is None and type(obj) is str:
        return obj
    if type(obj) not in (bytes, bytearray):
        raise _Refusal(f"refusing builtins.str of {_a(obj)}: only text is copied and bytes decoded")
    _text_codec("builtins.str", encoding, errors)
    u.budget.charge(len(obj), "builtins.str")
    return str(obj, encoding)


@_allow("builtins.bytes", "__builtin__.bytes")
def _bytes(u, obj=b"", encoding=None, errors="strict"):
    # bytes(n) would allocate n bytes: only copies and encodings of data from the file
    if encoding is None and type(obj) in (bytes, bytearray):
        data = obj
    elif type(obj) is str:
        _text_codec("builtins.bytes", encoding, errors)
        data = obj
    else:
        raise _Refusal(f"refusing builtins.bytes of {_a(obj)}")
    u.budget.charge(len(data), "builtins.bytes")
    return data.encode(encoding) if type(data) is str else bytes(data)


@_allow("_codecs.encode")
def _codecs_encode(u, obj, encoding="utf-8", errors="strict"):
    # what Python 3 writes for bytes under protocols 0-2: _codecs.encode(text, 'latin1')
    _text_codec("_codecs.encode", encoding, errors)
    if type(obj) is not str:
        raise _Refusal(f"refusing _codecs.encode of {_a(obj)}")
    u.budget.charge(len(obj), "_codecs.encode")
    return obj.encode(encoding)


def _number_arg(path: str, obj, text_ok: bool = True):
    allowed = (bool, int, float) + ((str, bytes) if text_ok else ())
    if type(obj) not in allowed:
        raise _Refusal(f"refusing {path} of {_a(obj)}")
    return obj


@_allow("builtins.int", "__builtin__.int", "__builtin__.long")
def _int(u, obj=0, base=None):
    if base is None:
        return int(_number_arg("builtins.int", obj))
    if type(obj) not in (str, bytes) or type(base) is not int:
        raise _Refusal("refusing builtins.int with a base of something other than text")
    return int(obj, base)  # Python bounds decimal conversions (sys.get_int_max_str_digits)


@_allow("builtins.float", "__builtin__.float")
def _float(u, obj=0.0):
    return float(_number_arg("builtins.float", obj))


@_allow("builtins.complex", "__builtin__.complex")
def _complex(u, real=0.0, imag=None):
    if imag is None:
        return complex(_number_arg("builtins.complex", real))
    return complex(_number_arg("builtins.complex", real, False), _number_arg("builtins.complex", imag, False))


@_allow("builtins.bool", "__builtin__.bool")
def _bool(u, obj=False):
    if type(obj) not in _PLAIN_SCALARS:
        raise _Refusal(f"refusing builtins.bool of {_a(obj)}")
    return bool(obj)


@_allow("copyreg._reconstructor", "copy_reg._reconstructor")
def _reconstructor(u, cls, base, state):
    # protocol 0/1 instances: copyreg._reconstructor(cls, object, None), then BUILD
    if not isinstance(cls, _StandInClass) or base is not _OBJECT or state is not None:
        raise _Refusal(f"refusing copyreg._reconstructor of {_describe(cls)}: only chumpy / scipy.sparse "
                       "stand-ins are rebuilt this way")
    u.budget.charge(256, "an object")
    return cls.new()


@_allow("numpy.dtype")
def _np_dtype(u, name, align=False, copy=False):
    if type(align) not in (bool, int) or type(copy) not in (bool, int):
        raise _Refusal("refusing numpy.dtype with non-bool align / copy arguments")
    u.budget.charge(256, "a dtype")
    return _DtypeRecord(name)


@_allow("numpy.core.multiarray._reconstruct", "numpy._core.multiarray._reconstruct")
def _np_reconstruct(u, cls, shape, typecode):
    # numpy writes _reconstruct(ndarray, (0,), b'b') and sets everything by BUILD
    if cls is not _NDARRAY:
        raise _Refusal(f"refusing numpy _reconstruct of {_describe(cls)}: only numpy.ndarray is rebuilt")
    u.budget.charge(256, "an array")
    return _ArrayRecord()


@_allow("numpy.core.numeric._frombuffer", "numpy._core.numeric._frombuffer")
def _np_frombuffer(u, buf, dtype, shape, order):
    # protocol 5: _frombuffer(bytes of the array in memory order, dtype, shape, 'C' | 'F')
    if type(buf) not in (bytes, bytearray):
        raise _Refusal(f"refusing numpy _frombuffer of {_a(buf)}")
    if isinstance(dtype, _DtypeRecord) and dtype.base.kind == "O":
        raise _Refusal("refusing numpy _frombuffer with an object dtype: objects never come from raw bytes")
    if type(order) is not str or order not in ("C", "F"):
        raise _Refusal(f"refusing numpy _frombuffer with order {_short(repr(order), 40)}")
    u.budget.charge(256, "an array")
    rec = _ArrayRecord()
    rec.set(buf, dtype, shape, order == "F")
    u.built.add(rec)  # complete: a later BUILD on it is refused
    return rec


@_allow("numpy.core.multiarray.scalar", "numpy._core.multiarray.scalar")
def _np_scalar(u, dtype, data):
    if not isinstance(dtype, _DtypeRecord):
        raise _Refusal(f"refusing a numpy scalar whose dtype is {_a(dtype)}")
    if dtype.base.kind == "O":
        raise _Refusal("refusing a numpy scalar with an object dtype: objects never come from raw bytes")
    rec = _ArrayRecord()
    rec.set(data, dtype, (), False)
    return _plain_array(rec, u.budget)[()]


for _mod in ("builtins", "__builtin__"):
    _ALLOWED[(_mod, "object")] = _OBJECT
_ALLOWED[("numpy", "ndarray")] = _NDARRAY
# scipy.sparse matrices, under every module path scipy has used for them
for _mod in ("scipy.sparse.csc", "scipy.sparse._csc", "scipy.sparse"):
    _ALLOWED[(_mod, "csc_matrix")] = _StandInClass("scipy.sparse.csc_matrix", _CSCMatrix)
    _ALLOWED[(_mod, "csc_array")] = _StandInClass("scipy.sparse.csc_array", _CSCMatrix)
for _mod in ("scipy.sparse.csr", "scipy.sparse._csr", "scipy.sparse"):
    _ALLOWED[(_mod, "csr_matrix")] = _StandInClass("scipy.sparse.csr_matrix", _CSRMatrix)
    _ALLOWED[(_mod, "csr_array")] = _StandInClass("scipy.sparse.csr_array", _CSRMatrix)


def _plain_array(rec: _ArrayRecord, budget: _Budget) -> np.ndarray:
    """A validated non-object array record as a fresh, owned numpy array."""
    raw, dt = rec.raw, rec.dtype
    if type(raw) is str:  # Python 2 str, read as Latin-1 text: one character per byte
        try:
            raw = raw.encode("latin-1")
        except UnicodeEncodeError:
            raise _Refusal("refusing array data given as text with characters beyond Latin-1") from None
    count = math.prod(rec.shape)
    budget.charge(count * dt.itemsize, f"a numpy array of shape {rec.shape} and dtype {dt}")
    if dt.kind == "U" and count:
        codes = np.frombuffer(raw, dtype=np.dtype(np.uint32).newbyteorder(dt.byteorder))
        if codes.size and codes.max() > 0x10FFFF:
            raise _Refusal("refusing a numpy text array holding invalid code points")
    flat = np.frombuffer(raw, dtype=dt, count=count) if count else np.empty(0, dt)
    arr = flat.reshape(rec.shape, order="F" if rec.fortran else "C").copy(order="K")
    if dt.kind == "b":
        arr = arr.view(np.uint8) != 0  # numpy expects bools to be 0 / 1
    return arr


# the unpickler ----------------------------------------------------------------------------------
class _Dispatch(dict):
    def __missing__(self, opcode):
        raise _Refusal(f"refusing pickle opcode {bytes([opcode])!r}")


_OPS = pickle._Unpickler.dispatch


def _charged(op: bytes, nbytes: int):
    """The opcodes whose result is much larger than their encoding pay for it."""
    handler = _OPS[op[0]]

    def load(self):
        self.budget.charge(nbytes, "the pickle's containers")
        handler(self)

    return load


def _memo_charged(op: bytes):
    """A new memo entry (an int key and a dict slot) costs about 100 bytes for 1-5 opcode bytes."""
    handler = _OPS[op[0]]

    def load(self):
        before = len(self.memo)
        handler(self)
        if len(self.memo) > before:
            self.budget.charge(96, "the pickle's memo")

    return load


def _refused(why: str):
    def load(self):
        raise _Refusal(f"refusing {why}, which a model file never has")

    return load


class RestrictedUnpickler(pickle._Unpickler):
    """An unpickler that resolves only the allow-listed globals, calls only the allowed pure
    constructors, and returns the converted tree (see the module docstring).

    ``source`` names the file in error messages; ``size`` (default: what the seekable ``file``
    holds from its current position) sets the budget. Every failure of :meth:`load` is a :class:`UserError`.
    The pure-Python unpickler is the base because the C one cannot be restricted this way (it
    calls ``__setstate__`` / ``extend`` / ``__setitem__`` of whatever is on its stack, and sizes
    its memo and byte arrays from declared lengths before reading them).
    """

    def __init__(self, file, *, source: str, size: int | None = None):
        super().__init__(file, encoding="latin1")
        self.source = source
        if size is None:
            here = file.tell()
            size = file.seek(0, io.SEEK_END) - here
            file.seek(here)
        self.budget = _Budget(size)
        self.built: set = set()  # stand-ins whose state is set: BUILD happens once

    def find_class(self, module: str, name: str):
        obj = _ALLOWED.get((module, name))
        if obj is not None:
            return obj
        if (module == "chumpy" or module.startswith("chumpy.")) and all(
                p.isidentifier() for p in module.split(".")) and name.isidentifier():
            # chumpy objects become inert records; the names must look like a class path
            return _StandInClass(f"{module}.{name}", ChumpyObject)
        raise UserError(
            f"{self.source}: refusing to load {_short(f'{module}.{name}')} from this pickle: only numpy "
            "arrays, plain containers, chumpy arrays and scipy sparse matrices are allowed in a model file"
        )

    def load(self) -> Any:
        try:
            return _to_numpy_tree(super().load(), self.budget)
        except UserError:
            raise
        except _Refusal as exc:
            raise UserError(f"{self.source}: {exc}") from None
        except EOFError as exc:
            raise UserError(f"{self.source}: the pickle ends early (truncated or incomplete file)") from exc
        except RecursionError as exc:  # not expected: nothing here recurses deeper than MAX_DEPTH
            raise UserError(f"{self.source}: the pickle is nested too deeply") from exc
        except MemoryError as exc:
            raise UserError(f"{self.source}: not enough memory to read this pickle") from exc
        except Exception as exc:  # UnpicklingError, a malformed opcode argument, ...
            raise UserError(f"{self.source}: not a readable pickle ({type(exc).__name__}: "
                            f"{_short(str(exc))})") from exc

    # opcodes that call, mutate or allocate: each checked ----------------------------------------
    def load_reduce(self):
        args = self.stack.pop()
        func = self.stack[-1]
        if type(args) is not tuple:
            raise _Refusal(f"refusing a call of {_describe(func)} with {_a(args)} of arguments")
        if isinstance(func, _StandInClass) and not args:
            self.budget.charge(256, "an object")
            self.stack[-1] = func.new()
            return
        if not isinstance(func, _Constructor):
            why = ("arrays are only rebuilt through numpy's _reconstruct" if func is _NDARRAY else
                   "only allowed constructors of plain data are called")
            raise _Refusal(f"refusing to call {_describe(func)}: {why}")
        try:
            self.stack[-1] = func.fn(self, *args)
        except _Refusal:
            raise
        except (TypeError, ValueError, OverflowError) as exc:
            raise _Refusal(f"refusing {func.path} with these arguments ({type(exc).__name__}: "
                           f"{_short(str(exc))})") from None

    def _new(self, cls, no_arguments: bool):
        # protocol 2+ instances: copyreg.__newobj__(cls), i.e. cls.__new__(cls), then BUILD
        if not isinstance(cls, _StandInClass) or not no_arguments:
            raise _Refusal(f"refusing to instantiate {_describe(cls)}: only chumpy / scipy.sparse stand-ins "
                           "without arguments are")
        self.budget.charge(256, "an object")
        self.append(cls.new())

    def load_newobj(self):
        args = self.stack.pop()
        self._new(self.stack.pop(), type(args) is tuple and not args)

    def load_newobj_ex(self):
        kwargs = self.stack.pop()
        args = self.stack.pop()
        self._new(self.stack.pop(), type(args) is tuple and not args and type(kwargs) is dict and not kwargs)

    def load_build(self):
        state = self.stack.pop()
        inst = self.stack[-1]
        if not isinstance(inst, (ChumpyObject, SparseMatrix, _ArrayRecord, _DtypeRecord)):
            raise _Refusal(f"refusing to set the state of {_a(inst)}: only stand-ins take a state")
        if inst in self.built:
            raise _Refusal(f"refusing to set the state of {_describe(inst)} twice")
        inst.__setstate__(state)
        self.built.add(inst)

    def _target(self, kind: type, what: str):
        target = self.stack[-1]
        if type(target) is not kind:
            raise _Refusal(f"refusing {what} on {_a(target)}")
        return target

    def load_append(self):
        value = self.stack.pop()
        self._target(list, "APPEND").append(value)

    def load_appends(self):
        items = self.pop_mark()
        self._target(list, "APPENDS").extend(items)

    def load_setitem(self):
        value = self.stack.pop()
        key = self.stack.pop()
        _check_key(key)
        self._target(dict, "SETITEM")[key] = value

    def load_setitems(self):
        items = self.pop_mark()
        target = self._target(dict, "SETITEMS")
        if len(items) % 2:
            raise _Refusal("refusing SETITEMS with a key without a value")
        for i in range(0, len(items), 2):
            _check_key(items[i])
            target[items[i]] = items[i + 1]

    def load_additems(self):
        items = self.pop_mark()
        target = self._target(set, "ADDITEMS")
        for item in items:
            _check_key(item)
        target.update(items)

    def load_frozenset(self):
        items = self.pop_mark()
        for item in items:
            _check_key(item)
        self.budget.charge(216 + 16 * len(items), "the pickle's containers")
        self.append(frozenset(items))

    def load_dict(self):
        items = self.pop_mark()
        if len(items) % 2:
            raise _Refusal("refusing DICT with a key without a value")
        for i in range(0, len(items), 2):
            _check_key(items[i])
        self.budget.charge(64 + 24 * len(items), "the pickle's containers")
        self.append({items[i]: items[i + 1] for i in range(0, len(items), 2)})

    def load_bytearray8(self):
        # the base class allocates the declared size before reading it: read first
        (n,) = struct.unpack("<Q", self.read(8))
        data = self.read(n)
        if len(data) != n:
            raise EOFError
        self.append(bytearray(data))

    dispatch = _Dispatch(_OPS)
    for _op, _fn in {
        pickle.REDUCE: load_reduce, pickle.NEWOBJ: load_newobj, pickle.NEWOBJ_EX: load_newobj_ex,
        pickle.BUILD: load_build, pickle.APPEND: load_append, pickle.APPENDS: load_appends,
        pickle.SETITEM: load_setitem, pickle.SETITEMS: load_setitems, pickle.ADDITEMS: load_additems,
        pickle.FROZENSET: load_frozenset, pickle.DICT: load_dict, pickle.BYTEARRAY8: load_bytearray8,
        pickle.PERSID: _refused("persistent ids"), pickle.BINPERSID: _refused("persistent ids"),
        pickle.INST: _refused("INST (protocol 0 class instances)"),
        pickle.OBJ: _refused("OBJ (protocol 1 class instances)"),
        pickle.EXT1: _refused("extension codes"), pickle.EXT2: _refused("extension codes"),
        pickle.EXT4: _refused("extension codes"),
        pickle.NEXT_BUFFER: _refused("out-of-band buffers"),
        pickle.READONLY_BUFFER: _refused("out-of-band buffers"),
    }.items():
        dispatch[_op[0]] = _fn
    # one opcode byte, a container of 50-200 bytes: the budget pays for those
    for _op, _size in ((pickle.MARK, 64), (pickle.EMPTY_LIST, 56), (pickle.EMPTY_DICT, 64),
                       (pickle.EMPTY_SET, 216), (pickle.TUPLE1, 48), (pickle.TUPLE2, 56), (pickle.TUPLE3, 64)):
        dispatch[_op[0]] = _charged(_op, _size)
    for _op in (pickle.PUT, pickle.BINPUT, pickle.LONG_BINPUT, pickle.MEMOIZE):
        dispatch[_op[0]] = _memo_charged(_op)
    del _op, _fn, _size


# converting the unpickled tree ------------------------------------------------------------------
_ATOMS = frozenset({type(None), bool, int, float, complex, str, bytes, bytearray})


class _Converter:
    """Turns the unpickled tree into the result: array records into arrays, chumpy arrays and
    sparse matrices into dense arrays, containers copied.

    Memoised by object id, so a shared sub-object is converted (and its arrays built) once, and
    the whole pass is linear in the size of the pickle. Alongside each converted object it keeps
    its *expanded* cost (bytes, counting a shared sub-object at every place it appears) and its
    height, so that what a naive consumer would walk stays within the budget and MAX_DEPTH.
    """

    def __init__(self, budget: _Budget):
        self.budget = budget
        self.done: dict[int, tuple[Any, int, int]] = {}  # id -> (value, expanded cost, height)
        self.active: set[int] = set()  # ids being converted: meeting one again is a cycle
        self.path: list[tuple[str, Any]] = []  # where the conversion is, for error messages

    def run(self, obj: Any) -> Any:
        try:
            return self.convert(obj, 0)[0]
        except _Refusal as exc:
            where = self.where()
            raise _Refusal(f"{exc} (at {where})" if where else str(exc)) from None

    def where(self) -> str:
        parts = []
        for kind, label in self.path:
            parts.append(f"[{_short(repr(label), 60)}]" if kind == "key" else
                         f"[{label}]" if kind == "index" else f".{label}")
        return "".join(parts)

    def child(self, kind: str, label, obj, depth: int):
        self.path.append((kind, label))
        out = self.convert(obj, depth + 1)
        self.path.pop()  # left in place on an error, so that the message says where
        return out

    def convert(self, obj: Any, depth: int) -> tuple[Any, int, int]:
        if type(obj) in _ATOMS or isinstance(obj, np.generic):
            return obj, _atom_cost(obj), 0
        if depth > MAX_DEPTH:
            raise _Refusal(f"containers nested more than {MAX_DEPTH} levels deep")
        key = id(obj)  # the unpickled tree is alive throughout, so ids are not reused
        hit = self.done.get(key)
        if hit is not None:
            # converted before, maybe higher up: its deepest container, reached through this path
            if depth + hit[2] - 1 > MAX_DEPTH:
                raise _Refusal(f"containers nested more than {MAX_DEPTH} levels deep")
            return hit
        if key in self.active:
            raise _Refusal("the pickle holds an object that contains itself")
        self.active.add(key)
        out = self.build(obj, depth)
        self.active.discard(key)
        if out[1] > self.budget.limit:
            raise _Refusal(
                f"the pickle's shared objects expand to more than {self.budget.limit} bytes "
                f"({BYTES_PER_FILE_BYTE} per byte of the file + {SLACK_BYTES >> 20} MiB)"
            )
        self.done[key] = out
        return out

    def build(self, obj: Any, depth: int) -> tuple[Any, int, int]:
        t = type(obj)
        if t is list or t is tuple:
            items, cost, height = [], 56 + 8 * len(obj), 0
            for i, v in enumerate(obj):
                value, c, h = self.child("index", i, v, depth)
                items.append(value)
                cost, height = cost + c, max(height, h)
            return (items if t is list else tuple(items)), cost, height + 1
        if t is dict:
            out, cost, height = {}, 64, 0
            for k, v in obj.items():
                value, c, h = self.child("key", k, v, depth)
                out[k] = value
                cost, height = cost + 24 + _atom_cost(k) + c, max(height, h)
            return out, cost, height + 1
        if t is set or t is frozenset:  # members are checked scalars / small tuples: nothing to convert
            return obj, 216 + sum(16 + _atom_cost(k) for k in obj), 1
        if t is _ArrayRecord:
            return self.array(obj, depth)
        if t is _DtypeRecord:
            return obj.realise(), 8, 0
        if isinstance(obj, ChumpyObject):
            if not obj.is_array:
                return obj, 64, 0  # an expression: the loaders report it by key
            value, cost, height = self.child("attr", "x", obj.state["x"], depth)
            try:
                arr = np.asarray(value)
            except (TypeError, ValueError) as exc:
                raise _Refusal(f"chumpy array 'x' is not an array ({_short(str(exc))})") from None
            if arr is not value:
                self.budget.charge(arr.nbytes, "a chumpy array")
            return arr, max(cost, arr.nbytes), height + 1
        if isinstance(obj, SparseMatrix):
            return self.sparse(obj, depth)
        if t in (_Marker, _Constructor, _StandInClass):
            return obj, 8, 0  # a bare allowed name: inert
        raise _Refusal(f"unexpected {t.__name__} in the pickle")  # nothing else can be built

    def array(self, rec: _ArrayRecord, depth: int) -> tuple[Any, int, int]:
        if rec.dtype is None:
            raise _Refusal("a numpy array without its state (numpy's _reconstruct is always followed by BUILD)")
        if rec.dtype.kind != "O":
            arr = _plain_array(rec, self.budget)
            return arr, arr.nbytes, 0
        count = math.prod(rec.shape)
        if len(rec.raw) != count:  # the element list may have grown after BUILD
            raise _Refusal(f"an object array of shape {rec.shape} with {len(rec.raw)} elements")
        self.budget.charge(8 * count, f"an object array of shape {rec.shape}")
        flat = np.empty(count, dtype=object)
        cost, height = 8 * count, 0
        for i, v in enumerate(rec.raw):
            flat[i], c, h = self.child("index", i, v, depth)
            cost, height = cost + c, max(height, h)
        # numpy pickles the elements in C order, whatever the layout
        arr = flat.reshape(rec.shape)
        return (np.asfortranarray(arr) if rec.fortran else arr), cost, height + 1

    def sparse(self, m: SparseMatrix, depth: int) -> tuple[Any, int, int]:
        st = m.state
        if type(st) is not dict:
            raise _Refusal("sparse matrix without a state dict")
        shape_key = "_shape" if "_shape" in st else "shape"
        if any(k not in st for k in (shape_key, "data", "indices", "indptr")):
            have = _short(str(sorted(repr(k) for k in st)))
            raise _Refusal(f"sparse matrix state lacks data/indices/indptr/_shape (has {have})")
        parts, height = {}, 0
        for name in (shape_key, "data", "indices", "indptr"):
            parts[name], _, h = self.child("attr", name, st[name], depth)
            height = max(height, h)
        shape = parts[shape_key]
        if type(shape) not in (tuple, list) or len(shape) != 2 or not all(
                isinstance(s, (int, np.integer)) and not isinstance(s, (bool, np.bool_)) and s >= 0 for s in shape):
            raise _Refusal("sparse matrix shape is not two non-negative integers")
        rows, cols = (int(s) for s in shape)
        if rows * cols > MAX_SPARSE_DENSE:
            raise _Refusal(f"sparse matrix of shape ({rows}, {cols}) would densify to {rows * cols} elements; "
                           f"at most {MAX_SPARSE_DENSE} (2**24) are allowed")
        data, indices, indptr = (parts[k] for k in ("data", "indices", "indptr"))
        if not all(isinstance(a, np.ndarray) for a in (data, indices, indptr)):
            raise _Refusal("sparse matrix data / indices / indptr are not arrays")
        if data.dtype.kind not in "biufc" or indices.dtype.kind not in "iu" or indptr.dtype.kind not in "iu":
            raise _Refusal(f"sparse matrix of dtypes {data.dtype} / {indices.dtype} / {indptr.dtype}: expected "
                           "numbers and integer indices")
        data = data.reshape(-1)
        indices, indptr = indices.reshape(-1).astype(np.int64), indptr.reshape(-1).astype(np.int64)
        major, minor = (cols, rows) if m.layout == "csc" else (rows, cols)
        if indptr.shape[0] != major + 1 or indptr[0] != 0 or np.any(np.diff(indptr) < 0):
            raise _Refusal(f"sparse indptr of length {indptr.shape[0]} does not fit shape ({rows}, {cols})")
        if int(indptr[-1]) != data.shape[0] or data.shape[0] != indices.shape[0]:
            raise _Refusal("sparse data / indices / indptr lengths disagree")
        if indices.size and (indices.min() < 0 or indices.max() >= minor):
            raise _Refusal(f"sparse indices out of range for shape ({rows}, {cols})")
        dtype = data.dtype if data.size else np.dtype(np.float64)
        self.budget.charge(rows * cols * dtype.itemsize, f"sparse matrix of shape ({rows}, {cols})")
        dense = np.zeros((rows, cols), dtype=dtype)
        major_index = np.repeat(np.arange(major), np.diff(indptr))
        if m.layout == "csc":
            np.add.at(dense, (indices, major_index), data)
        else:
            np.add.at(dense, (major_index, indices), data)
        return dense, dense.nbytes, height + 1


def _to_numpy_tree(obj: Any, budget: _Budget | None = None) -> Any:
    """The unpickled tree with stand-ins replaced by numpy arrays (see :class:`_Converter`);
    opaque chumpy expressions are left as :class:`ChumpyObject` for the caller to report."""
    return _Converter(budget or _Budget(0)).run(obj)


# loading ----------------------------------------------------------------------------------------
def _read_bytes(path: str | os.PathLike, what: str) -> bytes:
    p = Path(path)
    if not p.is_file():
        raise UserError(f"{path}: {what} not found (no such file)")
    return p.read_bytes()


def _unpickle(data: bytes, source: str) -> Any:
    return RestrictedUnpickler(io.BytesIO(data), source=source, size=len(data)).load()


def load_pickle(path: str | os.PathLike, *, what: str = "pickle file") -> Any:
    """Load any pickle through :class:`RestrictedUnpickler` (latin1 strings, Python 2 safe), with
    chumpy arrays and sparse matrices converted to dense numpy arrays.

    Raises:
        UserError: missing or truncated file, a forbidden global or opcode, an argument an allowed
        constructor refuses, a malformed array or sparse matrix, a limit exceeded.
    """
    return _unpickle(_read_bytes(path, what), str(path))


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
    go through :class:`RestrictedUnpickler` instead of ``np.load(allow_pickle=True)``.

    A plain array must hold exactly the bytes its header declares (``np.load`` would allocate
    the declared size first); an object array must unpickle to an array of the declared shape.
    """
    from numpy.lib import format as npy_format

    source = str(path)
    data = _read_bytes(path, what)
    fp = io.BytesIO(data)
    try:
        version = npy_format.read_magic(fp)
        if version == (1, 0):
            shape, fortran, dtype = npy_format.read_array_header_1_0(fp)
        elif version in ((2, 0), (3, 0)):
            shape, fortran, dtype = npy_format.read_array_header_2_0(fp)
        else:
            raise ValueError(f"unsupported .npy version {version}")
    except Exception as exc:
        raise UserError(f"{source}: not a readable .npy file ({_short(str(exc))})") from exc
    offset = fp.tell()
    if not dtype.hasobject:
        count = math.prod(shape)
        if len(data) - offset != count * dtype.itemsize:
            raise UserError(f"{source}: the .npy header declares shape {shape} of {dtype} ({count * dtype.itemsize} "
                            f"bytes), the file holds {len(data) - offset} bytes of data")
        if count == 0 or dtype.itemsize == 0:
            return np.zeros(shape, dtype=dtype)
        flat = np.frombuffer(data, dtype=dtype, count=count, offset=offset)
        return flat.reshape(shape, order="F" if fortran else "C").copy(order="K")
    arr = _unpickle(data[offset:], source)
    if not isinstance(arr, np.ndarray) or arr.shape != tuple(shape):
        got = f"shape {arr.shape}" if isinstance(arr, np.ndarray) else f"a {type(arr).__name__}"
        raise UserError(f"{source}: the .npy header declares an object array of shape {shape}, its pickle holds {got}")
    return arr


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
