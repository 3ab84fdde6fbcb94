"""Shared service plumbing: queryable threads, replies, checkpoints, signals.

Every zenoh handler here is a bounded FifoChannel drained by our own thread:
zenoh callbacks never block and never call back into zenoh.
"""
from __future__ import annotations

import hashlib
import logging
import os
import signal
import tempfile
import threading
import time
from typing import Any, Callable

import msgpack
import numpy as np
import zenoh

from classmap.schemas import ErrorReply, Message, MessageError, encode

log = logging.getLogger("classmap.services")


def plain(obj: Any) -> Any:
    """numpy scalars/arrays and tuples -> msgpack-friendly Python values."""
    if isinstance(obj, dict):
        return {str(k): plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [plain(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return obj.tolist() if obj.size <= 4096 else f"<array {obj.shape} {obj.dtype}>"
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, (str, int, float, bool, bytes)) or obj is None:
        return obj
    return str(obj)


def reply_error(query: zenoh.Query, reason: str) -> None:
    query.reply_err(encode(ErrorReply(reason=reason)))


def answer_query(query: zenoh.Query, key: str, handle: Callable[[zenoh.Query], Message | bytes]) -> None:
    """Reply to one query with `handle(query)`'s message (or its bytes, already encoded); a
    MessageError/ValueError becomes an error reply with its reason, any other exception is logged
    and answered too. Never raises."""
    with query:  # the final reply is sent when the query is dropped
        try:
            reply = handle(query)
            query.reply(key, reply if type(reply) is bytes else encode(reply))
        except MessageError as exc:
            reply_error(query, exc.reason)
        except ValueError as exc:
            reply_error(query, str(exc))
        except Exception as exc:  # noqa: BLE001 - keep serving
            log.exception("query on %s failed", key)
            reply_error(query, f"internal error: {type(exc).__name__}: {exc}")


def serve_queryable(session: zenoh.Session, key: str, handle: Callable[[zenoh.Query], Message],
                    stop: threading.Event, capacity: int = 256, complete: bool = False,
                    after_reply: Callable[[], None] | None = None) -> threading.Thread:
    """Declare a queryable; answer each query on a dedicated thread.

    `handle(query)` returns the reply message, answered as `answer_query` does, so one
    bad query never stops the service. `complete=True` tells zenoh one
    replica answers fully, so a BEST_MATCHING get goes to one of several replicas.
    `after_reply()` runs once each reply is sent and dropped (e.g. `release_free_memory`
    after a large one).
    """
    queryable = session.declare_queryable(key, zenoh.handlers.FifoChannel(capacity), complete=complete)

    def loop():
        while not stop.is_set():
            try:
                query = queryable.recv()
            except Exception:  # channel closed: session closing
                return
            answer_query(query, key, handle)
            if after_reply is not None:
                after_reply()

    t = threading.Thread(target=loop, name=f"q:{key}", daemon=True)
    t._queryable = queryable  # keep it declared as long as the thread lives
    t.start()
    return t


def query_payload(query: zenoh.Query) -> bytes:
    if query.payload is None:
        raise MessageError("query carries no payload")
    return query.payload.to_bytes()


def atomic_write(path: str, data) -> None:
    """Write to a temporary file in the same folder, fsync, then rename over `path`.

    `data`: bytes, or a list of bytes-like parts written one after the other (a large
    file is then never joined into one more copy in memory).
    """
    parts = [data] if isinstance(data, (bytes, bytearray, memoryview)) else list(data)
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", dir=folder)
    try:
        with os.fdopen(fd, "wb") as f:
            for part in parts:
                f.write(part)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def seal_checkpoint(fmt: str, body: bytes) -> bytes:
    """A checkpoint file's bytes: format tag, sha256 of the body, the body (msgpack map)."""
    return b"".join(seal_checkpoint_parts(fmt, [body]))


def _bin_header(n: int) -> bytes:
    """msgpack's bin 8/16/32 header for n bytes (what packb writes before a bytes value)."""
    if n < 1 << 8:
        return b"\xc4" + n.to_bytes(1, "big")
    if n < 1 << 16:
        return b"\xc5" + n.to_bytes(2, "big")
    if n < 1 << 32:
        return b"\xc6" + n.to_bytes(4, "big")
    raise ValueError(f"{n} bytes do not fit one msgpack bin")


def seal_checkpoint_parts(fmt: str, body_parts: list) -> list:
    """`seal_checkpoint(fmt, b"".join(body_parts))` as parts (the same bytes once joined):
    the sha256 runs over the parts, so a checkpoint of a large map costs no copy of it."""
    digest = hashlib.sha256()
    size = 0
    for part in body_parts:
        digest.update(part)
        size += len(part)
    packer = msgpack.Packer(use_bin_type=True)
    head = (packer.pack_map_header(3) + packer.pack("format") + packer.pack(fmt) + packer.pack("sha256")
            + packer.pack(digest.hexdigest()) + packer.pack("state") + _bin_header(size))
    return [head, *body_parts]


def pack_map_parts(state: dict, big: int = 1 << 20) -> list:
    """`msgpack.packb(state, use_bin_type=True)` as parts (the same bytes once joined):
    top-level bytes values of `big` bytes or more are referenced, not copied."""
    packer = msgpack.Packer(use_bin_type=True)
    parts = [packer.pack_map_header(len(state))]
    for key, value in state.items():
        if isinstance(value, bytes) and len(value) >= big:
            parts.append(packer.pack(key) + _bin_header(len(value)))
            parts.append(value)
        else:
            parts.append(packer.pack(key) + packer.pack(value))
    return parts


_libc_trim = None


def release_free_memory() -> bool:
    """Hand the allocator's free pages back to the OS (glibc `malloc_trim(0)`; elsewhere a no-op).

    A service that builds and drops tens of MB at a time (snapshots, checkpoints, refit
    hand-overs) leaves glibc's per-thread arenas holding the freed pages, fragmented
    between live blocks: its resident memory then follows the largest transients seen so
    far on every thread, not what is live. Returns whether a trim ran.
    """
    global _libc_trim
    if _libc_trim is None:
        try:
            import ctypes

            _libc_trim = ctypes.CDLL("libc.so.6").malloc_trim
            _libc_trim.argtypes = [ctypes.c_size_t]
        except (OSError, AttributeError):
            _libc_trim = False
    if _libc_trim is False:
        return False
    _libc_trim(0)
    return True


def release_free_memory_every(seconds: float, stop: threading.Event | None = None) -> threading.Thread:
    """`release_free_memory()` every `seconds` on a daemon thread (until `stop` is set).

    Besides the large transients, steady traffic (batches decoded on several threads) leaves
    freed pages in the arenas: glibc gives a heap's top back only above a threshold that
    rises to 64 MB, per arena.
    """
    stop = stop if stop is not None else threading.Event()

    def loop():
        while not stop.wait(seconds):
            release_free_memory()

    thread = threading.Thread(target=loop, name="release-free-memory", daemon=True)
    thread.start()
    return thread


def open_checkpoint(path: str, fmt: str) -> bytes:
    """The body of a checkpoint written by `seal_checkpoint(fmt, ...)`.

    ValueError naming the file and what is wrong (unreadable, another format, a
    checksum mismatch), so a service refuses to start over it instead of
    overwriting it with an empty state.
    """
    refuse = "; refusing to start over it (move it away to start afresh)"
    try:
        with open(path, "rb") as f:
            envelope = msgpack.unpackb(f.read(), raw=False)
    except OSError as exc:
        raise ValueError(f"{path} cannot be read ({exc}){refuse}") from None
    except Exception as exc:  # noqa: BLE001 - msgpack raises several unrelated types
        raise ValueError(f"{path} is not a readable checkpoint ({type(exc).__name__}: {exc}){refuse}") from None
    if not isinstance(envelope, dict) or envelope.get("format") != fmt:
        found = envelope.get("format") if isinstance(envelope, dict) else type(envelope).__name__
        raise ValueError(f"{path} is not a {fmt} checkpoint (format {found!r}){refuse}")
    body = envelope.get("state")
    if not isinstance(body, bytes) or hashlib.sha256(body).hexdigest() != envelope.get("sha256"):
        raise ValueError(f"{path}: checksum mismatch, the checkpoint is corrupt{refuse}")
    return body


def open_cli_session(endpoint: str, timeout: float):
    """A client session for a command-line tool, or None after printing why (no router there)."""
    import sys

    from classmap.schemas.client import open_session

    try:
        return open_session(endpoint, connect_timeout_s=timeout)
    except Exception as exc:  # zenoh.ZError: no router there
        print(f"error: cannot reach a router at {endpoint} within {timeout} s ({exc})", file=sys.stderr)
        return None


def install_stop_signals(stop: threading.Event) -> None:
    """SIGINT/SIGTERM set `stop`; so does the death of a launcher that set CLASSMAP_PARENT_PID."""
    def _handler(signum, frame):
        stop.set()

    signal.signal(signal.SIGINT, _handler)
    signal.signal(signal.SIGTERM, _handler)
    watch_parent(stop)


def watch_parent(stop: threading.Event) -> None:
    """If CLASSMAP_PARENT_PID is set (`classmap up` sets it), stop once that process is gone.

    The launcher starts its children in their own sessions (so Ctrl-C reaches only the
    launcher); without this a launcher killed with SIGKILL would leave them running.
    """
    parent = os.environ.get("CLASSMAP_PARENT_PID")
    if not parent:
        return

    def loop():
        while not stop.wait(1.0):
            if os.getppid() != int(parent):
                stop.set()

    threading.Thread(target=loop, name="watch-parent", daemon=True).start()


def wait_until_stopped(stop: threading.Event, every: float = 0.2, tick: Callable[[], None] | None = None) -> None:
    while not stop.is_set():
        stop.wait(every)
        if tick is not None:
            tick()


class RateMeter:
    """Transitions per second over a sliding window of (time, total) samples."""

    def __init__(self, window_s: float = 5.0):
        self.window_s = window_s
        self.samples: list[tuple[float, int]] = []

    def update(self, total: int) -> float:
        now = time.monotonic()
        self.samples.append((now, total))
        while len(self.samples) > 2 and now - self.samples[0][0] > self.window_s:
            self.samples.pop(0)
        (t0, n0), (t1, n1) = self.samples[0], self.samples[-1]
        return (n1 - n0) / (t1 - t0) if t1 > t0 else 0.0
