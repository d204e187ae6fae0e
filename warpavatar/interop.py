"""Glue between torch tensors and Warp arrays.

Every op in :mod:`warpavatar.ops` launches its kernels through these helpers, so device
mapping, stream sharing and lazy initialisation live in one place.
"""

from __future__ import annotations

import contextlib
import threading

import torch

__all__ = [
    "init_warp",
    "warp_device",
    "torch_stream",
    "to_warp",
    "WarpMesh",
    "cpu_threads",
    "native_stderr_without",
    "native_stderr_filtered",
]

_init_lock = threading.Lock()
_initialised = False


# What Warp's native library prints on stderr when a machine has no CUDA driver. On a CPU-only
# machine that is the expected state, not a warning worth a line on every command; a user who
# asks for ``--device cuda`` there gets the commands' own one-line error instead.
_NO_DRIVER_MESSAGE = "Could not find or load the NVIDIA CUDA driver"


@contextlib.contextmanager
def native_stderr_filtered(drop):
    """Run the body with file descriptor 2 captured (native code writes there, past Python's
    sys.stderr), then pass on every captured line for which ``drop(line)`` is false."""
    import os
    import sys
    import tempfile

    try:
        fd = sys.stderr.fileno()
    except (AttributeError, OSError, ValueError):
        # sys.stderr is not a file (redirect_stderr, a test's capture): native code still writes
        # to descriptor 2, so that is the one to capture; the kept lines go to sys.stderr
        fd = 2
    try:
        os.fstat(fd)
    except OSError:  # no descriptor 2 at all (embedded): nothing to capture
        yield
        return
    sys.stderr.flush()
    saved = os.dup(fd)
    with tempfile.TemporaryFile(mode="w+b") as capture:
        os.dup2(capture.fileno(), fd)
        try:
            yield
        finally:
            sys.stderr.flush()
            os.dup2(saved, fd)
            os.close(saved)
            capture.seek(0)
            kept = [line for line in capture.read().decode(errors="replace").splitlines(True) if not drop(line)]
            if kept:
                sys.stderr.write("".join(kept))
                sys.stderr.flush()


def native_stderr_without(*messages: str):
    """:func:`native_stderr_filtered` dropping the lines that contain any of ``messages``."""
    return native_stderr_filtered(lambda line: any(m in line for m in messages))


def init_warp():
    """Initialise Warp once (quietly) and return the ``warp`` module."""
    global _initialised
    import warp as wp

    if not _initialised:
        with _init_lock:
            if not _initialised:
                # module-load chatter off; warnings and errors stay (Warp >= 1.10 has log_level)
                if hasattr(wp.config, "log_level"):
                    wp.config.log_level = wp.LOG_WARNING
                else:
                    wp.config.quiet = True
                with native_stderr_without(_NO_DRIVER_MESSAGE):
                    wp.init()
                _initialised = True
    return wp


def warp_device(device: torch.device | str):
    """The Warp device matching a torch device (``cpu`` or ``cuda:N``)."""
    wp = init_warp()
    device = torch.device(device)
    if device.type == "cpu":
        return wp.get_device("cpu")
    if device.type == "cuda":
        index = device.index if device.index is not None else torch.cuda.current_device()
        return wp.get_device(f"cuda:{index}")
    raise ValueError(f"unsupported device {device}: expected cpu or cuda")


def torch_stream(device: torch.device | str):
    """Context manager that makes Warp launch on torch's current stream for ``device``.

    On CPU it does nothing. On CUDA, kernels then order correctly with the surrounding torch
    work without explicit synchronisation.
    """
    wp = init_warp()
    device = torch.device(device)
    if device.type != "cuda":
        return contextlib.nullcontext()
    stream = wp.stream_from_torch(torch.cuda.current_stream(device))
    return wp.ScopedStream(stream)


def to_warp(tensor: torch.Tensor, dtype=None, *, requires_grad: bool = False):
    """A Warp view of a contiguous torch tensor (no copy).

    ``dtype`` is a Warp type such as ``wp.vec3``; the tensor's trailing dimensions must match it.
    The caller keeps ``tensor`` alive for as long as the view is used.
    """
    wp = init_warp()
    tensor = tensor.detach()
    if not tensor.is_contiguous():
        tensor = tensor.contiguous()
    return wp.from_torch(tensor, dtype=dtype, requires_grad=requires_grad)


class WarpMesh:
    """A ``wp.Mesh`` whose vertices follow a torch tensor, refitted instead of rebuilt.

    ``vertices`` [V, 3] float32, ``faces`` [F, 3] integer. Call :meth:`update` with new
    vertices of the same shape (a frame of a deforming mesh): the BVH is refitted, which is far
    cheaper than a rebuild and keeps the mesh id stable.
    """

    def __init__(self, vertices: torch.Tensor, faces: torch.Tensor, *, support_winding_number: bool = True):
        wp = init_warp()
        if vertices.ndim != 2 or vertices.shape[1] != 3:
            raise ValueError(f"vertices: expected shape [V, 3], got {list(vertices.shape)}")
        if faces.ndim != 2 or faces.shape[1] != 3:
            raise ValueError(f"faces: expected shape [F, 3], got {list(faces.shape)}")
        self.device = vertices.device
        wdev = warp_device(self.device)
        self._points = wp.array(vertices.detach().to(torch.float32).cpu().numpy(), dtype=wp.vec3, device=wdev)
        self._indices = wp.array(
            faces.detach().to(torch.int32).reshape(-1).cpu().numpy(), dtype=wp.int32, device=wdev
        )
        self.mesh = wp.Mesh(points=self._points, indices=self._indices, support_winding_number=support_winding_number)
        self.vertex_count = int(vertices.shape[0])
        self.face_count = int(faces.shape[0])

    @property
    def id(self) -> int:
        return int(self.mesh.id)

    def update(self, vertices: torch.Tensor) -> None:
        """Copy new vertex positions [V, 3] in and refit the BVH."""
        wp = init_warp()
        if tuple(vertices.shape) != (self.vertex_count, 3):
            raise ValueError(f"vertices: expected shape [{self.vertex_count}, 3], got {list(vertices.shape)}")
        src = to_warp(vertices.detach().to(device=self.device, dtype=torch.float32), dtype=wp.vec3)
        with torch_stream(self.device):
            wp.copy(self._points, src)
            self.mesh.refit()


def terms_to_floats(terms: dict) -> dict[str, float]:
    """Loss terms (scalar tensors) as floats, read back in one transfer: a ``float()`` per term
    is a host sync each, and on a GPU every sync waits for the step's queue to drain."""
    out = {k: float(v) for k, v in terms.items() if not torch.is_tensor(v)}
    keys = [k for k, v in terms.items() if torch.is_tensor(v)]
    if keys:
        # float64: exact for float32 and float64 terms alike (what float() of each would give)
        out.update(zip(keys, torch.stack([terms[k].detach().double().reshape(()) for k in keys]).tolist()))
    return {k: out[k] for k in terms}


MATMUL_PRECISIONS = ("highest", "high")


@contextlib.contextmanager
def matmul_precision(precision: str):
    """Temporarily set torch's float32 matrix-product precision: "highest" (full float32) or
    "high" (TF32 tensor cores on GPUs that have them, a 10-bit mantissa in the products and
    float32 sums; no effect on a CPU); restored afterwards."""
    if precision not in MATMUL_PRECISIONS:
        raise ValueError(f"matmul precision: expected one of {', '.join(MATMUL_PRECISIONS)}, got {precision!r}")
    old = torch.get_float32_matmul_precision()
    torch.set_float32_matmul_precision(precision)
    try:
        yield
    finally:
        torch.set_float32_matmul_precision(old)


@contextlib.contextmanager
def cpu_threads(count: int | None, device: str):
    """Temporarily set torch's intra-op thread count (CPU only); restored afterwards."""
    if count is None or not str(device).startswith("cpu"):
        yield
        return
    old = torch.get_num_threads()
    torch.set_num_threads(int(count))
    try:
        yield
    finally:
        torch.set_num_threads(old)

