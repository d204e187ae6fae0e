"""Hostile model pickles, written opcode by opcode, against warpavatar.models.pickle_io.

Every payload uses only globals that a model file legitimately names (or forbidden ones, to show
they are never resolved), and every case must end in a one-line UserError naming the file, fast
and within bounded memory:

* crashes: numpy's reconstruction functions trust their arguments, so an object dtype over bytes
  of the file makes numpy dereference them. These run the CLI in a subprocess (a regression
  would kill the test process) and expect exit status 2 with one line on stderr;
* cost: shared sub-objects expanded exponentially, dict keys / set members whose hashing takes
  exponential or quadratic time, huge declared shapes, huge sparse matrices, repeated copies.
  These run in a subprocess under an address-space limit and a timeout, so that a regression
  fails instead of hanging or swapping;
* self-reference, hostile dtypes, forbidden globals, state tampering: in process.
"""

from __future__ import annotations

import copyreg
import os
import pickle
import pickletools
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, __file__.rsplit("/", 1)[0])
import model_pickles as mp  # noqa: E402

from warpavatar.errors import UserError  # noqa: E402
from warpavatar.models.pickle_io import load_model_pickle, load_npy, load_pickle  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


# pickle assembly --------------------------------------------------------------------------------
MA = "numpy.core.multiarray"  # the module path of the official (numpy 1) files


def glob(module: str, name: str) -> bytes:
    return b"c" + f"{module}\n{name}\n".encode()


def text(s: str) -> bytes:
    data = s.encode()
    return b"X" + struct.pack("<I", len(data)) + data


def raw(data: bytes) -> bytes:
    return (b"C" + bytes([len(data)]) if len(data) < 256 else b"B" + struct.pack("<I", len(data))) + data


def num(n: int) -> bytes:
    if -(2**31) <= n < 2**31:
        return b"J" + struct.pack("<i", n)
    data = n.to_bytes(n.bit_length() // 8 + 1, "little", signed=True)
    return b"\x8a" + bytes([len(data)]) + data


def tup(*items: bytes) -> bytes:
    return b"(" + b"".join(items) + b"t"


def call(func: bytes, *args: bytes) -> bytes:
    return func + tup(*args) + b"R"


def put(i: int) -> bytes:
    return b"r" + struct.pack("<I", i)


def get(i: int) -> bytes:
    return b"j" + struct.pack("<I", i)


def dtype_state(order="|", *, names=b"N", fields=b"N", elsize=-1, align=-1, flags=0) -> bytes:
    """numpy's dtype BUILD state (3, byte order, subarray, names, fields, elsize, alignment, flags)."""
    return tup(num(3), text(order), b"N", names, fields, num(elsize), num(align), num(flags))


def dtype(name: str, state: bytes | None = b"") -> bytes:
    """numpy.dtype(name, False, True), then BUILD (numpy's default state unless given)."""
    if state == b"":
        state = dtype_state("|" if name[0] in "bSO" else "<", flags=63 if name[0] == "O" else 0)
    return call(glob("numpy", "dtype"), text(name), b"\x89", b"\x88") + (state + b"b" if state else b"")


def array(shape, dtype_op: bytes, data: bytes, *, fortran=False) -> bytes:
    """numpy's protocol 2 array: _reconstruct(ndarray, (0,), b'b'), then BUILD with its state."""
    head = call(glob(MA, "_reconstruct"), glob("numpy", "ndarray"), tup(num(0)), raw(b"b"))
    return head + tup(num(1), tup(*map(num, shape)), dtype_op, b"\x88" if fortran else b"\x89", data) + b"b"


def pkl(body: bytes, proto: int = 2) -> bytes:
    return b"\x80" + bytes([proto]) + body + b"."


def in_dict(key: str, value: bytes) -> bytes:
    return b"}" + text(key) + value + b"s"


def list_dag(levels: int) -> bytes:
    """[x, x] with x = [y, y], ... `levels` deep, every level one shared object: 2**levels leaves."""
    out = b"]" + put(0) + b"0"
    for j in range(1, levels + 1):
        out += b"](" + get(j - 1) + get(j - 1) + b"e" + put(j) + b"0"
    return out + get(levels)


def tuple_dag(levels: int) -> bytes:
    out = b")" + put(0) + b"0"
    for j in range(1, levels + 1):
        out += get(j - 1) + get(j - 1) + b"\x86" + put(j) + b"0"
    return out + get(levels)


POINTER = b"A" * 8  # as a PyObject* this is 0x4141414141414141: dereferencing it crashes


def _assert_user_error(exc_info, path, *needles):
    msg = str(exc_info.value)
    assert msg.startswith(f"{path}: "), msg
    assert "\n" not in msg and len(msg) < 1000, msg
    for n in needles:
        assert n in msg, (n, msg)
    return msg


# crashes: object arrays / scalars over bytes of the file (CLI in a subprocess) -------------------
# numpy refuses a plain object dtype in scalar() and frombuffer(), but trusts a dtype whose
# pickled state cleared its flags (NPY_LIST_PICKLE, NPY_ITEM_REFCOUNT): the object dtype then
# takes its pointers from the file
CLEARED = dtype("O8", dtype_state("|", flags=0))
STRUCT_WITH_OBJECT = dtype("V8", dtype_state(
    "|", names=tup(text("a")), fields=b"}" + text("a") + tup(dtype("O8"), num(0)) + b"s", elsize=8, align=1))

# the issue's 68-byte file: list(numpy.ndarray((1,), dtype('O'), buffer))
ISSUE_PAYLOAD = (b"\x80\x02" + glob("builtins", "list") + glob("numpy", "ndarray") + b"K\x01\x85"
                 + glob("numpy", "dtype") + b"U\x01O\x85R" + raw(POINTER) + b"\x87R\x85R.")

CRASHES = {
    "ndarray-buffer": ISSUE_PAYLOAD,
    "scalar-object-dtype": pkl(call(glob("builtins", "list"), tup(call(glob(MA, "scalar"), CLEARED, raw(POINTER))))),
    "frombuffer-object-dtype": pkl(call(glob("builtins", "list"), call(
        glob("numpy.core.numeric", "_frombuffer"), raw(POINTER), CLEARED, tup(num(1)), text("C")))),
    "dtype-setstate-object-bytes": pkl(call(glob("builtins", "list"), array((1,), CLEARED, raw(POINTER)))),
    "dtype-setstate-object-field": pkl(call(glob("builtins", "str"), array((1,), STRUCT_WITH_OBJECT, raw(POINTER)))),
}


def test_the_issue_payload_is_68_bytes_of_allowed_globals():
    assert len(ISSUE_PAYLOAD) == 68
    names = {arg for op, arg, _ in pickletools.genops(ISSUE_PAYLOAD) if op.name == "GLOBAL"}
    assert names == {"builtins list", "numpy ndarray", "numpy dtype"}


@pytest.mark.parametrize("case", sorted(CRASHES))
def test_pointer_payloads_exit_2_with_one_line(tmp_path, case):
    path = tmp_path / f"{case}.pkl"
    path.write_bytes(CRASHES[case])
    proc = subprocess.run([sys.executable, "-m", "warpavatar.cli", "model", "head", "--file", str(path)],
                          capture_output=True, text=True, timeout=120, cwd=REPO)
    assert proc.returncode == 2, (proc.returncode, proc.stderr[-2000:])
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, proc.stderr[-2000:]
    assert "Traceback" not in proc.stderr
    assert str(path) in lines[0] and "refusing" in lines[0], lines[0]


@pytest.mark.parametrize("payload, needle", [
    # numpy itself refuses these three; the reader must refuse them before numpy is reached
    pytest.param(call(glob(MA, "scalar"), dtype("O8"), raw(POINTER)), "numpy scalar with an object dtype", id="scalar"),
    pytest.param(call(glob("numpy.core.numeric", "_frombuffer"), raw(POINTER), dtype("O8"), tup(num(1)),
                      text("C")), "_frombuffer with an object dtype", id="frombuffer"),
    pytest.param(array((1,), dtype("O8"), raw(POINTER)), "object array of shape (1,) whose elements are not a list",
                 id="reconstruct"),
])
def test_object_dtypes_never_come_from_bytes(tmp_path, payload, needle):
    path = tmp_path / "v.pkl"
    path.write_bytes(pkl(in_dict("v", payload)))
    with pytest.raises(UserError) as err:
        load_model_pickle(path)
    _assert_user_error(err, path, "refusing", needle)


# hostile dtypes ---------------------------------------------------------------------------------
@pytest.mark.parametrize("payload, needle", [
    pytest.param(array((1,), dtype("V4", dtype_state(
        "|", names=tup(text("a")), fields=b"}" + text("a") + tup(dtype("f4"), num(0)) + b"s", elsize=4,
        align=1)), raw(b"\0" * 4)), "refusing numpy dtype 'V4'", id="structured"),
    pytest.param(array((1,), dtype("M8", None), raw(b"\0" * 8)), "refusing numpy dtype 'M8'", id="datetime"),
    pytest.param(array((1,), dtype("i3", None), raw(b"\0" * 3)), "refusing numpy dtype 'i3'", id="odd-size"),
    pytest.param(call(glob("numpy", "dtype"), tup(text("f8")), b"\x89", b"\x88"), "refusing numpy dtype (",
                 id="name-not-text"),
    pytest.param(dtype("f8", dtype_state("x")), "refusing the state of numpy dtype float64", id="byte-order"),
    pytest.param(dtype("f8", b"}"), "refusing the state of numpy dtype float64", id="state-not-tuple"),
])
def test_hostile_dtypes_are_refused(tmp_path, payload, needle):
    path = tmp_path / "v.pkl"
    path.write_bytes(pkl(in_dict("v", payload)))
    with pytest.raises(UserError) as err:
        load_model_pickle(path)
    _assert_user_error(err, path, needle)


def test_dtype_state_keeps_only_the_byte_order(tmp_path):
    # names / fields / flags in the state of a plain dtype would make numpy rebuild a different
    # dtype; the reader rebuilds it from its name and takes only the byte order
    state = dtype_state(">", names=tup(text("a")), fields=b"}" + text("a") + tup(dtype("O8"), num(0)) + b"s",
                        elsize=8, align=1, flags=63)
    path = tmp_path / "m.pkl"
    path.write_bytes(pkl(in_dict("v", array((2,), dtype("f8", state), raw(np.array([1.5, -2.0], ">f8").tobytes())))))
    v = load_model_pickle(path)["v"]
    assert v.dtype == np.dtype(">f8") and v.dtype.fields is None and v.tolist() == [1.5, -2.0]


# cost: exponential expansion, hashing, huge declared sizes (subprocess, bounded) -----------------
_BOUNDED = r"""
import resource, sys, time, types
repo, func, path, extra_mib = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4])
# the reader needs numpy only; warpavatar.models/__init__ would import torch (1.5 s a run)
for name, sub in (("warpavatar", ""), ("warpavatar.models", "/models")):
    pkg = types.ModuleType(name)
    pkg.__path__ = [repo + "/warpavatar" + sub]
    sys.modules[name] = pkg
from warpavatar.errors import UserError
from warpavatar.models import pickle_io
with open("/proc/self/status") as fh:
    vm = next(int(line.split()[1]) * 1024 for line in fh if line.startswith("VmSize:"))
resource.setrlimit(resource.RLIMIT_AS, (vm + (extra_mib << 20), resource.getrlimit(resource.RLIMIT_AS)[1]))
start = time.perf_counter()
try:
    getattr(pickle_io, func)(path)
    print("loaded")
except UserError as exc:
    print("UserError:", exc)
print("seconds:", time.perf_counter() - start)
"""


def load_bounded(path: Path, func: str = "load_pickle", *, extra_mib: int = 1024, timeout: float = 60):
    """Load `path` in a subprocess with `extra_mib` MiB of address space beyond the interpreter's
    and a timeout: (the result line, seconds). A hang fails by timeout, a blow-up by MemoryError."""
    if not Path("/proc/self/status").exists():
        pytest.skip("needs /proc for the address-space limit")
    proc = subprocess.run([sys.executable, "-c", _BOUNDED, str(REPO), func, str(path), str(extra_mib)],
                          capture_output=True, text=True, timeout=timeout)
    assert proc.returncode == 0 and "Traceback" not in proc.stderr, proc.stderr[-3000:]
    result, seconds = proc.stdout.strip().splitlines()
    return result, float(seconds.split()[1])


def _shared_array(times: int) -> bytes:
    """A list holding one 64 KiB array `times` times (one array, `times` references)."""
    arr = array((8192,), dtype("f8"), raw(np.zeros(8192).tobytes())) + put(0)
    return b"](" + arr + get(0) * (times - 1) + b"e"


def _tuple_copies(n: int, copies: int) -> bytes:
    """`copies` calls of builtins.tuple on one shared list of n items, all kept."""
    big = b"](" + b"N" * n + b"e" + put(0) + b"0" + glob("builtins", "tuple") + put(1) + b"0"
    return big + b"](" + (get(1) + get(0) + b"\x85R") * copies + b"e"


COSTLY = {
    # (payload, reader, what the one-line message must say)
    "list-dag-40-levels": (pkl(in_dict("v", list_dag(40))), "load_model_pickle", "shared objects expand to more than"),
    "list-dag-60-levels": (pkl(in_dict("v", list_dag(60))), "load_model_pickle", "nested more than 50 levels deep"),
    "dict-key-tuple-dag": (pkl(b"}" + tuple_dag(40) + b"K\x01s"), "load_pickle", "dict key / set member"),
    "set-member-tuple-dag": (pkl(call(glob("builtins", "set"), b"]" + tuple_dag(40) + b"a")), "load_pickle",
                             "dict key / set member"),
    "set-of-colliding-ints": (pkl(b"\x8f(" + b"".join(num(k * (2**61 - 1)) for k in range(1, 200_001)) + b"\x90", 4),
                              "load_pickle", "refusing an int beyond +-2**61 as a dict key / set member"),
    "str-of-list-dag": (pkl(call(glob("builtins", "str"), list_dag(40))), "load_pickle",
                        "refusing builtins.str of a list"),
    "array-shared-100000-times": (pkl(in_dict("v", _shared_array(100_000))), "load_model_pickle",
                                  "shared objects expand to more than"),
    "tuple-copies-of-a-shared-list": (pkl(_tuple_copies(2**16, 600)), "load_pickle", "builtins.tuple of 65536 items"),
    # huge declared sizes with a few bytes of data
    "ndarray-call-2**31-bytes": (pkl(in_dict("v", call(glob("numpy", "ndarray"), tup(num(2**31)), dtype("u1")))),
                                 "load_model_pickle", "refusing to call numpy.ndarray"),
    "reconstruct-shape-2**40": (pkl(in_dict("v", array((2**40,), dtype("f8"), raw(b"\0" * 8)))), "load_model_pickle",
                                "needs 8796093022208 bytes of data, the pickle gives 8 bytes"),
    "frombuffer-shape-2**40": (pkl(in_dict("v", call(glob("numpy.core.numeric", "_frombuffer"), raw(b"\0" * 8),
                                                     dtype("f8"), tup(num(2**40)), text("C")))),
                               "load_model_pickle", "needs 8796093022208 bytes of data"),
    "bytearray8-declared-2**40": (pkl(b"\x96" + struct.pack("<Q", 2**40) + b"abc", 5), "load_pickle",
                                  "the pickle ends early"),
}


@pytest.mark.parametrize("case", sorted(COSTLY))
def test_costly_payloads_fail_fast_within_bounded_memory(tmp_path, case):
    payload, reader, needle = COSTLY[case]
    path = tmp_path / f"{case}.pkl"
    path.write_bytes(payload)
    result, seconds = load_bounded(path, reader)
    assert result.startswith(f"UserError: {path}: ") and needle in result, result
    assert len(result) < 1000 and seconds < 5, (len(result), seconds)


def test_huge_sparse_shape_is_refused_by_key_and_shape(tmp_path):
    m = mp.FakeCSC(np.zeros((1, 2)))
    m.state["_shape"] = (2**27, 2)  # 2**28 dense elements (2 GiB) from three indptr entries
    path = tmp_path / "generic_model.pkl"
    mp.write_py2_pickle(path, {"J_regressor": m})
    result, seconds = load_bounded(path, "load_model_pickle")
    assert result.startswith(f"UserError: {path}: sparse matrix of shape (134217728, 2) would densify"), result
    assert "at most 16777216 (2**24)" in result and "['J_regressor']" in result, result
    assert seconds < 5


def test_huge_npy_header_is_refused_before_allocating(tmp_path):
    path = tmp_path / "landmark_embedding.npy"
    header = "{'descr': '<f8', 'fortran_order': False, 'shape': (1099511627776,), }"
    header += " " * (118 - len(header)) + "\n"
    path.write_bytes(b"\x93NUMPY\x01\x00" + struct.pack("<H", len(header)) + header.encode() + bytes(32))
    result, seconds = load_bounded(path, "load_npy")
    assert result.startswith(f"UserError: {path}: the .npy header declares shape (1099511627776,)"), result
    assert seconds < 5


def test_a_huge_memo_index_costs_nothing(tmp_path):
    # the C unpickler sizes its memo array from the index: 2**33 pointers for this 9-byte file
    path = tmp_path / "memo.pkl"
    path.write_bytes(pkl(b"]" + put(2**32 - 1)))
    result, seconds = load_bounded(path, "load_pickle", extra_mib=256)
    assert result == "loaded" and seconds < 5


# self-reference ---------------------------------------------------------------------------------
def _self_referencing(kind: str):
    if kind == "list":
        obj = []
        obj.append(obj)
        return {"v": obj}
    if kind == "dict":
        obj = {}
        obj["self"] = obj
        return {"v": obj}
    if kind == "chumpy":
        ch = mp.FakeCh([1.0])
        ch.x = ch  # Ch whose array is the Ch itself
        return {"shapedirs": ch}
    if kind == "sparse":
        m = mp.FakeCSC(np.eye(2))
        m.state["_shape"] = m
        return {"J_regressor": m}
    raise AssertionError(kind)


@pytest.mark.parametrize("kind", ["list", "dict", "chumpy", "sparse"])
def test_self_referencing_objects_are_one_line_errors(tmp_path, kind):
    path = tmp_path / f"{kind}.pkl"
    mp.write_py2_pickle(path, _self_referencing(kind))
    start = time.perf_counter()
    with pytest.raises(UserError) as err:
        load_model_pickle(path)
    _assert_user_error(err, path, "the pickle holds an object that contains itself")
    assert time.perf_counter() - start < 5


def test_object_array_containing_itself(tmp_path):
    path = tmp_path / "a.pkl"
    head = call(glob(MA, "_reconstruct"), glob("numpy", "ndarray"), tup(num(0)), raw(b"b")) + put(0)
    body = head + tup(num(1), tup(num(1)), dtype("O8"), b"\x89", b"]" + get(0) + b"a") + b"b"
    path.write_bytes(pkl(in_dict("v", body)))
    with pytest.raises(UserError) as err:
        load_model_pickle(path)
    _assert_user_error(err, path, "contains itself", "(at ['v'][0])")


# forbidden globals and state tampering: nothing runs ---------------------------------------------
def _code(marker: Path) -> str:
    return f"open({str(marker)!r}, 'w').close()"


FORBIDDEN = {
    "numpy.testing._private.utils.runstring": lambda m: call(
        glob("numpy.testing._private.utils", "runstring"), text(_code(m)), b"}"),
    "builtins.exec": lambda m: call(glob("builtins", "exec"), text(_code(m))),
    "builtins.getattr": lambda m: call(glob("builtins", "getattr"), glob("builtins", "object"), text("__subclasses__")),
    "numpy.load": lambda m: call(glob("numpy", "load"), text(str(m))),
    "numpy.frombuffer": lambda m: call(glob("numpy", "frombuffer"), raw(POINTER), text("O")),
    "posix.system": lambda m: in_dict("f", call(glob("posix", "system"), text(f"touch {m}"))),
    "copyreg.__newobj__": lambda m: call(glob("copyreg", "__newobj__"), glob("builtins", "list")),
}


@pytest.mark.parametrize("name", sorted(FORBIDDEN))
def test_forbidden_globals_never_run(tmp_path, name):
    marker = tmp_path / "pwned"
    path = tmp_path / "evil.pkl"
    path.write_bytes(pkl(b"}" + text("v_template") + array((1,), dtype("f8"), raw(b"\0" * 8)) + b"s"
                         + b"(" + text("x") + FORBIDDEN[name](marker) + b"u"))
    with pytest.raises(UserError) as err:
        load_model_pickle(path)
    _assert_user_error(err, path, f"refusing to load {name} from this pickle")
    assert not marker.exists()


@pytest.mark.parametrize("payload, needle", [
    # numpy.ndarray, the stand-in classes and builtins.object are names, not callables
    pytest.param(call(glob("numpy", "ndarray"), tup(num(1)), dtype("f8"), raw(b"\0" * 8)),
                 "refusing to call numpy.ndarray", id="ndarray-with-buffer"),
    pytest.param(call(glob("builtins", "object")), "refusing to call builtins.object", id="object"),
    pytest.param(call(glob("chumpy.ch", "Ch"), text("x")), "refusing to call chumpy.ch.Ch",
                 id="stand-in-with-arguments"),
    pytest.param(call(glob("copyreg", "_reconstructor"), glob("builtins", "list"),
                      glob("builtins", "object"), b"N"),
                 "refusing copyreg._reconstructor of builtins.list", id="reconstructor-of-list"),
    pytest.param(call(glob(MA, "_reconstruct"), glob("numpy", "dtype"), tup(num(0)), raw(b"b")),
                 "only numpy.ndarray is rebuilt", id="reconstruct-of-dtype"),
    pytest.param(call(glob("_codecs", "encode"), text("x"), text("rot13")), "only Latin-1, ASCII and UTF-8",
                 id="rot13"),
    pytest.param(call(glob("builtins", "str"), array((1,), dtype("f8"), raw(b"\0" * 8))),
                 "refusing builtins.str of a numpy array", id="str-of-array"),
    pytest.param(call(glob("builtins", "bytes"), num(2**40)), "refusing builtins.bytes of an int", id="bytes-of-int"),
    pytest.param(array((1,), dtype("f8"), raw(b"\0" * 8)) + b"K\x00K\x01s", "refusing SETITEM on a numpy array",
                 id="setitem-on-array"),
    pytest.param(array((1,), dtype("f8"), raw(b"\0" * 8))
                 + tup(num(1), tup(num(1)), dtype("f8"), b"\x89", raw(b"\0" * 8)) + b"b", "twice", id="build-twice"),
    pytest.param(b"NQ", "refusing persistent ids", id="persistent-id"),
    pytest.param(b"\x82\x01", "refusing extension codes", id="ext-code"),
])
def test_allowed_names_only_build_plain_data(tmp_path, payload, needle):
    path = tmp_path / "v.pkl"
    path.write_bytes(pkl(in_dict("v", payload)))
    with pytest.raises(UserError) as err:
        load_model_pickle(path)
    _assert_user_error(err, path, needle)


def test_build_cannot_tamper_with_allowed_functions(tmp_path):
    # BUILD on a global sets its attributes under a plain unpickler: renaming the process's own
    # copyreg._reconstructor would make later pickles of this process name os.system instead
    path = tmp_path / "tamper.pkl"
    slots = b"}" + text("__module__") + text("os") + b"s" + text("__name__") + text("system") + b"s"
    path.write_bytes(pkl(glob("copyreg", "_reconstructor") + b"N" + slots + b"\x86b"))  # BUILD (None, slots)
    saved = (copyreg._reconstructor.__module__, copyreg._reconstructor.__name__)
    try:
        with pytest.raises(UserError) as err:
            load_pickle(path)
        _assert_user_error(err, path, "refusing to set the state of copyreg._reconstructor")
        assert (copyreg._reconstructor.__module__, copyreg._reconstructor.__name__) == saved
    finally:
        copyreg._reconstructor.__module__, copyreg._reconstructor.__name__ = saved


# what legitimate files need still loads ----------------------------------------------------------
@pytest.mark.parametrize("protocol", [0, 2, 4, 5])
def test_plain_dtypes_round_trip(tmp_path, protocol):
    obj = {
        "be_int": np.arange(6, dtype=">i4").reshape(2, 3), "u2": np.arange(4, dtype="<u2"),
        "f16": np.linspace(0, 1, 5).astype(np.float16), "c8": np.array([1 + 2j], np.complex64),
        "bool": np.array([True, False, True]), "bytes": np.array([b"ab", b"c"]), "text": np.array(["é", "xyz"]),
        "be_text": np.array(["ab"], dtype=">U2"), "empty": np.zeros((0, 3)), "zero_d": np.array(3.5),
        "fortran": np.asfortranarray(np.arange(6.0).reshape(2, 3)),
        "objects": np.array([{"a": np.arange(3)}, None], dtype=object),
        "fortran_objects": np.asfortranarray(np.array([[1, "a"], [2.5, None]], dtype=object)),
        "scalars": [np.float64(1.25), np.int16(-3), np.bool_(True), np.bytes_(b"x"), np.str_("é")],
    }
    path = tmp_path / "p.pkl"
    path.write_bytes(pickle.dumps(obj, protocol=protocol))
    back = load_pickle(path)
    for k, v in obj.items():
        if isinstance(v, np.ndarray) and v.dtype != object:
            assert back[k].dtype == v.dtype and back[k].shape == v.shape, k
            np.testing.assert_array_equal(back[k], v, err_msg=k)
            assert back[k].flags.writeable, k
    assert back["objects"][1] is None and back["objects"][0]["a"].tolist() == [0, 1, 2]
    assert back["fortran_objects"].tolist() == obj["fortran_objects"].tolist()
    assert back["scalars"] == obj["scalars"] and [type(s) for s in back["scalars"]] == [type(s) for s in obj["scalars"]]


def test_bools_are_normalised(tmp_path):
    path = tmp_path / "b.pkl"
    path.write_bytes(pkl(in_dict("m", array((3,), dtype("b1"), raw(b"\x00\x02\xff")))))
    m = load_pickle(path)["m"]
    assert m.tolist() == [False, True, True] and m.view(np.uint8).tolist() == [0, 1, 1]


def test_protocol_0_stand_ins_through_copyreg_reconstructor(tmp_path):
    # Python 2 protocol 0/1 instances: copy_reg._reconstructor(cls, object, None) + BUILD
    ch = b"ccopy_reg\n_reconstructor\n(cchumpy.ch\nCh\nc__builtin__\nobject\nNtR(dS'x'\n(lF1.5\naF-2.0\nasb"
    path = tmp_path / "p0.pkl"
    path.write_bytes(b"(dS'shapedirs'\n" + ch + b"s.")
    assert load_model_pickle(path)["shapedirs"].tolist() == [1.5, -2.0]


def test_plain_npy_must_hold_its_declared_bytes(tmp_path):
    path = tmp_path / "a.npy"
    np.save(path, np.asfortranarray(np.arange(6, dtype=">f4").reshape(2, 3)))
    a = load_npy(path)
    assert a.dtype == np.dtype(">f4") and a.tolist() == [[0, 1, 2], [3, 4, 5]] and a.flags.writeable
    path.write_bytes(path.read_bytes()[:-4])
    with pytest.raises(UserError) as err:
        load_npy(path)
    _assert_user_error(err, path, "declares shape (2, 3) of >f4 (24 bytes), the file holds 20 bytes")


def test_object_npy_must_hold_an_array_of_its_declared_shape(tmp_path):
    path = tmp_path / "landmark_embedding.npy"
    np.save(path, np.array({"a": 1}, dtype=object), allow_pickle=True)
    assert load_npy(path).item() == {"a": 1}
    data = path.read_bytes()
    with open(path, "rb") as fh:  # the pickle starts where the header ends
        assert np.lib.format.read_magic(fh) == (1, 0)
        np.lib.format.read_array_header_1_0(fh)
        start = fh.tell()
    path.write_bytes(data[:start] + pickle.dumps([1, 2], protocol=2))
    with pytest.raises(UserError) as err:
        load_npy(path)
    _assert_user_error(err, path, "declares an object array of shape (), its pickle holds a list")


def test_a_real_size_model_loads_quickly(tmp_path):
    # FLAME-sized arrays (53 MB): the pure-Python unpickler costs little, arrays are few opcodes
    path = tmp_path / "generic_model.pkl"
    arrays = mp.write_fake_flame(path, n_vertices=5023, n_expr=100)
    start = time.perf_counter()
    data = load_model_pickle(path)
    assert time.perf_counter() - start < 5
    np.testing.assert_array_equal(data["shapedirs"], arrays["shapedirs"])
    np.testing.assert_array_equal(data["J_regressor"], arrays["J_regressor"])
    assert os.path.getsize(path) > 5e7
