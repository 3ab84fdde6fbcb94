"""Which compute backend runs PCD's hot path: the numpy reference or warp kernels.

warp is optional at import time: ``classmap.core`` imports without it (and
without a GPU). Everything here imports warp lazily, once, and remembers a
failure instead of raising it again and again. ``single_threaded_blas`` keeps
OpenBLAS to one thread around small products, where waking threads costs more
than the work.
"""
from __future__ import annotations

import math
from contextlib import nullcontext

try:  # optional: keep OpenBLAS from spawning threads for small products
    from threadpoolctl import ThreadpoolController as _ThreadpoolController
except ImportError:  # pragma: no cover - threadpoolctl is a dependency
    _ThreadpoolController = None

DEVICES = ("auto", "cpu", "cuda")
_BLAS_CONTROLLER = None
_BLAS_THREAD_GETTERS: list = []

_warp_module = None
_warp_error: Exception | None = None

# Fraction of a CUDA device's memory that its stream-ordered pool keeps mapped after frees. CUDA's default
# threshold, 0, hands freed memory back to the driver at every synchronisation, so every call of a kernel
# path maps its arrays again (measured on an H100 for the cut scan alone: 4M x 4 9.07 -> 6.41 ms held).
# Set once per device when a PCD device path first takes it, unless the process set a threshold of its own;
# None leaves the device as it is.
CUDA_MEMPOOL_HOLD: float | None = 0.25
_HELD_DEVICES: set = set()


def import_warp():
    """Return the initialised ``warp`` module; ImportError (with the cause) if it cannot load."""
    global _warp_module, _warp_error
    if _warp_module is not None:
        return _warp_module
    if _warp_error is not None:
        raise ImportError(f"warp-lang is not usable here: {_warp_error}") from _warp_error
    try:
        import warp as wp  # noqa: PLC0415 - lazy on purpose: core must import without warp

        # No banner or per-module compile lines on stdout: services log through their own channels.
        if hasattr(wp, "LOG_WARNING"):
            wp.config.log_level = wp.LOG_WARNING
        else:  # older warp
            wp.config.quiet = True
        wp.init()
    except Exception as exc:  # broken installs raise more than ImportError (OSError, RuntimeError)
        _warp_error = exc
        raise ImportError(f"warp-lang is not usable here: {exc}") from exc
    _warp_module = wp
    return wp


def warp_available() -> bool:
    """True when warp imports and initialises (its CPU device is then always there)."""
    try:
        import_warp()
    except ImportError:
        return False
    return True


def cuda_available() -> bool:
    """True when warp sees at least one CUDA device."""
    if not warp_available():
        return False
    return import_warp().get_cuda_device_count() > 0


def resolve_device(device: str = "auto") -> str:
    """Map a user's device choice to ``"cpu"`` or ``"cuda"``.

    ``"auto"`` takes CUDA when warp sees a CUDA device, else CPU (also when warp
    is missing). ``"cuda"`` without a CUDA device is an error, not a silent
    fallback: asking for the GPU and getting the CPU would only show up as a
    mysteriously slow run.
    """
    if not isinstance(device, str) or device not in DEVICES:
        raise ValueError(f"device must be one of {DEVICES}, got {device!r}")
    if device == "cpu":
        return "cpu"
    if device == "cuda":
        if not cuda_available():
            why = "warp-lang is not usable here" if not warp_available() else "warp sees no CUDA device"
            raise ValueError(f"device='cuda' was requested but {why}")
        return "cuda"
    return "cuda" if cuda_available() else "cpu"


def hold_cuda_memory(dev, fraction: float | None = None):
    """Apply ``CUDA_MEMPOOL_HOLD`` to the warp device ``dev`` (once; a no-op for the CPU, for a device whose
    pool already has a nonzero threshold, or without mempool support). ``fraction``: set that threshold
    instead, whatever the pool had (0: CUDA's default), and leave the device so from then on (the
    benchmarks' ``--mempool-hold``). Returns ``dev``."""
    if not getattr(dev, "is_cuda", False):
        return dev
    wp = import_warp()
    if fraction is not None:
        wp.set_mempool_release_threshold(dev, release_threshold_bytes(fraction, dev.total_memory))
        _HELD_DEVICES.add(str(dev))
        return dev
    if CUDA_MEMPOOL_HOLD is None or str(dev) in _HELD_DEVICES:
        return dev
    _HELD_DEVICES.add(str(dev))
    if wp.is_mempool_supported(dev) and wp.get_mempool_release_threshold(dev) == 0:
        wp.set_mempool_release_threshold(dev, release_threshold_bytes(CUDA_MEMPOOL_HOLD, dev.total_memory))
    return dev


def release_threshold_bytes(threshold, total_memory: int) -> int:
    """A mempool release threshold in bytes: ``threshold`` in (0, 1] is that fraction of
    ``total_memory``, a larger one a number of bytes, 0 or less CUDA's default 0. (warp converts
    fractions itself but hands 0.0 to its C call as a float, which ctypes refuses.)"""
    threshold = float(threshold)
    if not math.isfinite(threshold):
        raise ValueError(f"a mempool release threshold must be finite, got {threshold}")
    if threshold <= 0:
        return 0
    return int(threshold * total_memory) if threshold <= 1 else int(threshold)


def warp_device(device: str = "auto"):
    """The ``warp.Device`` for a device choice (``"cpu"`` is warp's CPU device here); a CUDA device
    keeps freed memory mapped (`hold_cuda_memory`)."""
    wp = import_warp()
    resolved = resolve_device(device)
    return hold_cuda_memory(wp.get_device("cuda:0" if resolved == "cuda" else "cpu"))


def single_threaded_blas():
    """Context limiting BLAS to one thread (a no-op without threadpoolctl).

    For the many small GEMMs and decompositions of a point store, a stream's
    decomposition and small prune nodes: a multi-threaded OpenBLAS spends far
    longer waking threads than computing (measured 20x-600x slower on a loaded
    2-core machine; a 30 x 30 eigh 15 ms on two threads, 0.2 ms on one).
    Where BLAS already runs one thread (a serving process that set it once at start), it is a
    no-op: that check is one C call per library, the limiter ~40 us (a fifth of a one-state
    context lookup).
    """
    global _BLAS_CONTROLLER, _BLAS_THREAD_GETTERS
    if _ThreadpoolController is None:
        return nullcontext()
    if _BLAS_CONTROLLER is None:
        _BLAS_CONTROLLER = _ThreadpoolController()
        _BLAS_THREAD_GETTERS = [lib.get_num_threads
                                for lib in _BLAS_CONTROLLER.select(user_api="blas").lib_controllers]
    if all(get() == 1 for get in _BLAS_THREAD_GETTERS):
        return nullcontext()
    return _BLAS_CONTROLLER.limit(limits=1, user_api="blas")
