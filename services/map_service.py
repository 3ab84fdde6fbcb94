"""`classmap map`: the context-map service.

Subscribes to `classmap/<map>/transitions/*`, validates every batch, applies it
once (per-worker sequence numbers: duplicates are dropped, gaps are reported and
filled by resends), acknowledges on `acks/<worker>`, and serves `declare`,
`lookup`, `stats`, `snapshot` and `health` queryables. Re-decomposition
(`ContextMap.refit`) runs in a separate process on a snapshot while ingest goes
on; the transitions that arrived meanwhile are replayed onto the refitted map
before it replaces the live one, so nothing is lost and ingest never waits for a
refit. State is checkpointed (atomic write + rename) periodically and on SIGTERM.
"""
from __future__ import annotations

import hashlib
import logging
import multiprocessing
import os
import threading
import time
from collections import deque
from concurrent.futures import ProcessPoolExecutor
from typing import Any, Callable

import msgpack
import numpy as np

log = logging.getLogger("classmap.map")

CHECKPOINT_FORMAT = "classmap-map-service/1"


def add_arguments(p) -> None:
    p.add_argument("--connect", required=True, help="router endpoint, e.g. tcp/127.0.0.1:7447")
    p.add_argument("--map", default="default", help="name of the shared map")
    p.add_argument("--checkpoint", default=None, help="folder for checkpoints (restored at start)")
    p.add_argument("--checkpoint-every", type=float, default=30.0, help="seconds between checkpoints")
    p.add_argument("--max-points-per-action", type=int, default=2048)
    p.add_argument("--refit-every", type=float, default=2.0, help="seconds between background refits")
    p.add_argument("--refit-min-new", type=int, default=256, help="new transitions needed to refit")
    p.add_argument("--refit-in", choices=["process", "thread", "off"], default="process")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--flush-in", choices=FLUSH_IN, default="process",
                   help="where the actions' buffers are compressed into their stores: store processes "
                        "(default), threads of the service, or the ingest thread itself")
    p.add_argument("--flush-workers", type=int, default=None,
                   help="store processes or threads of --flush-in (default: one per action up to the "
                        f"cores less one and {MAX_DEFAULT_FLUSH_WORKERS}, {default_flush_workers()} here at most)")


FLUSH_IN = ("process", "thread", "ingest")


# Store processes by default at most: each is an interpreter with numpy and scipy (~81 MB resident,
# mostly shared library pages); four took the benchmark's adds (4 actions) from 10 to 3 us a
# transition on the 16-core host, about what its ingest thread can feed (bench/RESULTS_services.md).
MAX_DEFAULT_FLUSH_WORKERS = 4


def default_flush_workers(n_actions: int | None = None) -> int:
    """Flush workers of a map service by default: one per core less the ingest thread's, at least 1
    (on 2 cores the one still overlaps the stores' work with decoding and the ledgers), at most
    MAX_DEFAULT_FLUSH_WORKERS and one per action."""
    k = min(MAX_DEFAULT_FLUSH_WORKERS, max(1, (os.cpu_count() or 1) - 1))
    return k if n_actions is None else min(k, n_actions)


# Niceness of the refit process: a refit (seconds to a minute of one core) yields the CPU to the
# map's own ingest thread, which then keeps up with the workers (the two share the map's
# scheduling group: the service's session).
REFIT_NICE = 10


def _refit_worker_init() -> None:
    """In the refit process: a lower CPU priority, and die with the service (Linux), even if it
    is killed with SIGKILL."""
    import ctypes
    import signal

    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, int(signal.SIGKILL))  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass
    # PDEATHSIG follows the *thread* that started us and is Linux-only; also watch
    # the parent process itself (orphans of killed maps were seen in CI).
    import os
    import threading
    import time

    try:
        os.nice(REFIT_NICE)
    except OSError:  # not permitted here: refit at the service's priority
        pass
    parent = os.getppid()
    from classmap.schemas.process import tune_malloc

    tune_malloc()  # spawned: the service's own malloc settings are not inherited

    def watch():
        while os.getppid() == parent:
            time.sleep(1.0)
        os._exit(0)

    threading.Thread(target=watch, name="watch-map", daemon=True).start()
    # a fit goes through the actions one after the other: free pages of one go back before the next
    from .common import release_free_memory_every

    release_free_memory_every(2.0)


def _die_with_parent() -> None:
    """In a child process of the service: die with it (Linux), even if it is killed with SIGKILL."""
    import ctypes
    import signal
    import threading

    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, int(signal.SIGKILL))  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass
    # PDEATHSIG follows the *thread* that started us and is Linux-only: also watch the parent itself
    parent = os.getppid()

    def watch():
        while os.getppid() == parent:
            time.sleep(1.0)
        os._exit(0)

    threading.Thread(target=watch, name="watch-map", daemon=True).start()


STORE_PROCESS_NAME = "classmap-store"  # (at most 15 bytes: the kernel's task name)


def _store_process_main(conn) -> None:
    """A store process (StoreProcesses): the PointStores of some actions, driven over ``conn``.
    Every request gets one reply, in order: ("ok", value) or ("err", reason)."""
    _die_with_parent()
    import signal

    # Ctrl-C or a SIGTERM to the service's process group is the service's to handle: it takes the
    # stores back before its final checkpoint, then stops us (and we die with it: PDEATHSIG)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    try:  # its name in ps and /proc/<pid>/comm (the services benchmark counts its CPU as the map's)
        import ctypes

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(15, STORE_PROCESS_NAME.encode())  # PR_SET_NAME
    except (OSError, AttributeError):
        pass
    from classmap.schemas.process import tune_malloc

    tune_malloc()  # spawned: the service's own malloc settings are not inherited
    from classmap.core.store import PointStore, limit_blas_to_one_thread

    limit_blas_to_one_thread()  # (this is the thread that loads OpenBLAS here)
    stores: dict[int, PointStore] = {}
    conn.send(("ok", "ready"))  # imports done (StoreProcesses waits for this before the first buffer)
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):  # the service is gone
            return
        op = msg[0]
        try:
            if op == "add":
                stores[msg[1]].add(msg[2])
                value = None
            elif op == "put":
                stores[msg[1]] = PointStore.from_state(msg[2])
                value = None
            elif op == "get":
                value = stores[msg[1]].to_state()
            elif op == "summary":
                st = stores[msg[1]]
                value = {"n_points": st.n_points, "total_weight": st.total_weight(), "nbytes": st.nbytes,
                         "next_id": int(st._next_id)}
            elif op == "stop":
                conn.send(("ok", None))
                return
            else:
                raise ValueError(f"unknown request {op!r}")
        except Exception as exc:  # noqa: BLE001 - reported to the service, which raises it
            conn.send(("err", f"{type(exc).__name__}: {exc}"))
            continue
        conn.send(("ok", value))


class _StoreReply:
    """The future of one request to a store process (what ContextMap.set_flush_workers expects)."""

    __slots__ = ("_host", "_proc", "ready", "value", "error")

    def __init__(self, host, proc: int):
        self._host, self._proc = host, proc
        self.ready = False
        self.value = self.error = None

    def done(self) -> bool:
        if not self.ready:
            self._host._drain(self._proc, block=False)
        return self.ready

    def result(self):
        while not self.ready:
            self._host._drain(self._proc, block=True)
        if self.error is not None:
            raise RuntimeError(f"store process: {self.error}")
        return self.value


class StoreProcesses:
    """ContextMap flush workers in ``k`` child processes (``ContextMap.set_flush_workers``): action
    a's store lives in process a % k, which absorbs its buffers while the ingest thread goes on.
    Threads of this process (``ContextMap.set_flush_threads``) share its GIL: on the 16-core host
    four of them took the benchmark's adds from 6.3-7.0 to no better than 4.1-4.7 us a transition
    (two threads were the best), while each process has a core of its own. A buffer is pickled to
    its process (~278 KB per 1,024 rows of the benchmark); reading the stores (a snapshot, a
    refit's hand-over) takes their states back, stats ask for a summary. Not thread-safe: the
    map's own lock serialises its callers. Children die with the service (PR_SET_PDEATHSIG)."""

    remote = True
    START_TIMEOUT_S = 120.0

    def __init__(self, k: int):
        if int(k) != k or k < 1:
            raise ValueError(f"store processes must be an integer >= 1, got {k!r}")
        ctx = multiprocessing.get_context("spawn")  # this process runs zenoh threads: no fork
        self.n_processes = int(k)
        self._conns = []
        self._procs = []
        self._waiting: list[deque] = []
        for i in range(self.n_processes):
            parent, child = ctx.Pipe(duplex=True)
            proc = ctx.Process(target=_store_process_main, args=(child,), name=f"classmap-store{i}", daemon=True)
            proc.start()
            child.close()
            self._conns.append(parent)
            self._procs.append(proc)
            self._waiting.append(deque())
        # Ready before the map takes its first buffer: a process's start (an interpreter importing
        # numpy, scipy and the schemas, ~1-2 s of CPU) is not spent beside the first batches, and one
        # that cannot start fails the map's creation, not a later flush.
        for i in range(self.n_processes):
            self._waiting[i].append(_StoreReply(self, i))
        try:
            for i in range(self.n_processes):
                if not self._conns[i].poll(self.START_TIMEOUT_S):
                    raise RuntimeError(f"store process {self._procs[i].pid} did not start within "
                                       f"{self.START_TIMEOUT_S:g} s")
                self._waiting[i][0].result()
        except BaseException:
            self.close()
            raise

    @property
    def pids(self) -> list[int]:
        return [p.pid for p in self._procs]

    def _send(self, a: int, msg) -> _StoreReply:
        i = a % self.n_processes
        reply = _StoreReply(self, i)
        try:
            self._conns[i].send(msg)
        except OSError as exc:  # (BrokenPipeError: it died)
            raise RuntimeError(f"store process {self._procs[i].pid} is gone (exit code "
                               f"{self._procs[i].exitcode}): {exc!r}") from exc
        self._waiting[i].append(reply)
        return reply

    def _drain(self, i: int, block: bool) -> None:
        conn = self._conns[i]
        while self._waiting[i] and (block or conn.poll()):
            try:
                status, value = conn.recv()
            except (EOFError, OSError) as exc:
                raise RuntimeError(f"store process {self._procs[i].pid} is gone (exit code "
                                   f"{self._procs[i].exitcode}): {exc!r}") from exc
            reply = self._waiting[i].popleft()
            if status == "ok":
                reply.value = value
            else:
                reply.error = value
            reply.ready = True
            block = False  # one reply was all a blocking caller waited for; the rest only if there

    def submit(self, a: int, store, rows) -> _StoreReply:
        return self._send(a, ("add", a, np.ascontiguousarray(rows)))

    def push(self, a: int, state: dict) -> None:
        self._send(a, ("put", a, state)).result()

    def pull(self, a: int) -> dict:
        return self._send(a, ("get", a)).result()

    def summary(self, a: int) -> dict:
        return self._send(a, ("summary", a)).result()

    def close(self) -> None:
        """Stop the processes (each answers what it was sent, then the stop), at most ~10 s each."""
        for i, conn in enumerate(self._conns):
            try:
                if self._procs[i].is_alive():
                    conn.send(("stop",))
                    deadline = time.monotonic() + 10.0
                    while conn.poll(max(0.0, deadline - time.monotonic())):
                        conn.recv()  # replies still due, then the stop's; EOF once it has exited
            except (OSError, EOFError):
                pass
            conn.close()
        for proc in self._procs:
            proc.join(10.0)
            if proc.is_alive():
                proc.kill()
                proc.join(5.0)


def _refit_snapshot(snapshot: bytes | str) -> bytes:
    """Runs in the refit process: restore, re-decompose, return the new contexts only.

    `snapshot`: the map's snapshot, or the path of a file holding it (read, then removed).
    """
    from classmap.core.context_map import ContextMap

    from .common import release_free_memory

    if isinstance(snapshot, str):
        path = snapshot
        with open(path, "rb") as f:
            snapshot = f.read()
        if not path.startswith("/proc/"):  # (a /proc/<pid>/fd path names a file already unlinked)
            os.unlink(path)
    cmap = ContextMap.restore(snapshot)
    del snapshot
    release_free_memory()  # restoring's transient copies, before the fit's own working set
    cmap.refit()
    exported = cmap.export_contexts()
    del cmap
    release_free_memory()  # the fit's working set, before the process waits for the next one
    return exported


def default_map_factory(space, max_points_per_action: int, seed: int):
    """ContextMap for a SpaceDeclaration (core's own API; the service refits it itself)."""
    from classmap.core.context_map import ContextMap
    from classmap.core.spaces import Dimension, StateSpace

    state_space = StateSpace(
        dims=[Dimension(d.name, d.kind, d.resolution, d.n_categories) for d in space.dims],
        actions=list(space.actions))
    # refit_every=None: refits are scheduled by the service, off the ingest path.
    return ContextMap(state_space, max_points_per_action=max_points_per_action,
                      refit_every=None, seed=seed)


def default_map_restore(data: bytes):
    from classmap.core.context_map import ContextMap

    return ContextMap.restore(data)


class WorkerLedger:
    """Which of one worker's batch numbers are applied; idempotent ingest."""

    def __init__(self):
        from classmap.schemas import WorkerIngest

        self.contiguous = -1  # every seq <= contiguous is applied (or was acked before)
        self.above: set[int] = set()  # applied seqs beyond a gap
        self.stats = WorkerIngest()
        self.incarnation: str | None = None
        self.retired: set[str] = set()
        self.sent_prior = 0  # transitions sent by earlier incarnations of this worker id
        self.sent_current = 0

    def start_incarnation(self, incarnation: str) -> bool:
        """A new process with this id restarts its seq at 0: a new sequence. True if it changed."""
        if incarnation == self.incarnation:
            return False
        if self.incarnation is not None:
            self.sent_prior += self.sent_current
            self.retired = (self.retired | {self.incarnation}) if len(self.retired) < 64 else {self.incarnation}
        self.incarnation = incarnation
        self.sent_current = 0
        self.contiguous = -1
        self.above = set()
        return True

    def is_new(self, seq: int, first_unacked: int) -> bool:
        # The worker no longer holds seqs < first_unacked: they were acked, not lost.
        if first_unacked - 1 > self.contiguous:
            self.contiguous = first_unacked - 1
            self.above = {s for s in self.above if s > self.contiguous}
            self._advance()
        return seq > self.contiguous and seq not in self.above

    def mark_applied(self, seq: int) -> None:
        if seq == self.contiguous + 1:
            self.contiguous = seq
            self._advance()
        else:
            self.above.add(seq)

    def _advance(self) -> None:
        while self.contiguous + 1 in self.above:
            self.contiguous += 1
            self.above.discard(self.contiguous)

    def missing(self, limit: int = 64) -> list[int]:
        if not self.above:
            return []
        top = max(self.above)
        return [s for s in range(self.contiguous + 1, top) if s not in self.above][:limit]

    def to_state(self) -> dict:
        return {"contiguous": self.contiguous, "above": sorted(self.above),
                "stats": self.stats.model_dump(), "incarnation": self.incarnation,
                "sent_prior": self.sent_prior, "sent_current": self.sent_current,
                "retired": sorted(self.retired)}

    @classmethod
    def from_state(cls, state: dict) -> "WorkerLedger":
        from classmap.schemas import WorkerIngest

        led = cls()
        led.contiguous = int(state["contiguous"])
        led.above = set(int(s) for s in state["above"])
        led.stats = WorkerIngest.model_validate(state["stats"])
        led.stats.live = False
        led.incarnation = state.get("incarnation")
        led.sent_prior = int(state.get("sent_prior", 0))
        led.sent_current = int(state.get("sent_current", 0))
        led.retired = set(state.get("retired", []))
        return led


class MapService:
    """The context-map service on an open zenoh session (see module docstring)."""

    def __init__(self, session, map_name: str = "default", *, checkpoint_dir: str | None = None,
                 checkpoint_every: float = 30.0, max_points_per_action: int = 2048,
                 refit_every: float = 2.0, refit_min_new: int = 256, refit_in: str = "process",
                 seed: int = 0, map_factory: Callable | None = None,
                 map_restore: Callable | None = None, ingest_queue: int = 1024,
                 flush_in: str = "process", flush_workers: int | None = None):
        import zenoh

        from classmap.schemas import MapKeys

        self.session = session
        self.keys = MapKeys(map_name)
        self.map_name = map_name
        self.checkpoint_path = (os.path.join(checkpoint_dir, f"{map_name}.map.ckpt")
                                if checkpoint_dir else None)
        self.checkpoint_every = checkpoint_every
        self.max_points_per_action = max_points_per_action
        self.refit_every = refit_every
        self.refit_min_new = refit_min_new
        self.refit_in = refit_in
        self.seed = seed
        self.map_factory = map_factory or default_map_factory
        self.map_restore = map_restore or default_map_restore
        # Where the stores absorb (ContextMap.set_flush_workers): store processes (StoreProcesses),
        # threads of this process, or the ingest thread itself. Threads need one BLAS thread for
        # their GEMMs, a limit OpenBLAS takes only from the thread that loaded it (the service's
        # main thread here; maps are made later, on a query's thread): where it cannot be taken
        # they absorb in the ingest thread as before.
        if flush_in not in FLUSH_IN:
            raise ValueError(f"flush_in must be one of {FLUSH_IN}, got {flush_in!r}")
        if flush_workers is not None and (int(flush_workers) != flush_workers or flush_workers < 0):
            raise ValueError(f"flush_workers must be an integer >= 0, got {flush_workers!r}")
        self.flush_in = "ingest" if flush_workers == 0 else flush_in
        self.flush_workers = flush_workers
        if self.flush_in == "thread":
            from classmap.core.store import limit_blas_to_one_thread

            try:
                limit_blas_to_one_thread()
            except RuntimeError as exc:
                log.warning("stores absorb in the ingest thread: %s", exc)
                self.flush_in = "ingest"
        self.started = time.monotonic()

        # Two locks, always taken in this order: map_lock (the ContextMap, its replay log and the
        # state sample: held for add() and lookups, which can be long) then lock (ledgers and
        # counters: held briefly), so stats, health and acks never wait for a long add().
        self.map_lock = threading.RLock()
        self.lock = threading.RLock()
        # Lookups take this one instead of map_lock (a lookup reads only the fitted tables, which
        # add() never changes: see ContextMap.lookup), so they never wait for an add() group or a
        # checkpoint; adopting new contexts takes it inside map_lock.
        self.lookup_lock = threading.Lock()
        self._map_info = {"version": 0, "n_contexts": 0, "per_action": [], "map_stats": {}}
        self.space = None
        self.cmap = None
        self.ledgers: dict[str, WorkerLedger] = {}
        self.rejected_by_sender: dict[str, int] = {}
        self.recent_reasons: list[str] = []
        self.transitions_applied = 0
        self.transitions_received = 0
        self.batches_applied = 0
        self.episodes = 0
        self.recent_success: list[bool] = []
        self.learning_curve: list[list[float]] = []
        self.refits = 0
        self.last_refit_s = 0.0
        self.added_since_refit = 0
        self._refit_running = False
        self._sample_states: np.ndarray | None = None  # reservoir for plots
        self._sample_seen = 0
        self._rng = np.random.default_rng(seed)
        self._live: set[str] = set()
        self._ack_publishers: dict[str, Any] = {}
        self._rate_samples: list[tuple[float, int]] = []
        self.stop = threading.Event()
        self.failure: str | None = None  # why the service stopped by itself
        self._closing = False
        # Batches drained into one add() when the map is behind: fewer calls and one ack per
        # worker per group; 16 x 256 transitions hold map_lock ~10-20 ms at most.
        self.max_group_batches = 16
        self._pool = None
        self.timing = {"decode_s": 0.0, "ledger_s": 0.0, "add_s": 0.0, "ack_s": 0.0}

        # Write-ahead log of applied batches since the last checkpoint: an ack means "applied",
        # and the worker then forgets the batch, so after a SIGKILL the map replays the log
        # (a process crash keeps what was written; the OS flushes it) instead of losing them.
        self.wal_path = self.checkpoint_path + ".wal" if self.checkpoint_path else None
        self._wal = None
        if self.checkpoint_path and os.path.exists(self.checkpoint_path):
            self._restore_checkpoint(self.checkpoint_path)
        if self.wal_path:
            replayed = self._replay_wal()
            if replayed:
                log.info("replayed %d batches from the write-ahead log", replayed)
            if replayed or self.space is not None:
                self.write_checkpoint()  # the log's content is now in a checkpoint
                for path in (self.wal_path, self.wal_path + ".prev"):
                    if os.path.exists(path):
                        os.unlink(path)
            os.makedirs(os.path.dirname(os.path.abspath(self.wal_path)), exist_ok=True)
            self._wal = open(self.wal_path, "ab")

        from .common import serve_queryable

        self._version_pub = session.declare_publisher(
            self.keys.version, congestion_control=zenoh.CongestionControl.BLOCK,
            reliability=zenoh.Reliability.RELIABLE)
        self._sub = session.declare_subscriber(
            self.keys.transitions_all, zenoh.handlers.FifoChannel(ingest_queue))
        self._live_sub = session.liveliness().declare_subscriber(
            self.keys.workers_all, zenoh.handlers.FifoChannel(1024), history=True)
        self._threads = [
            threading.Thread(target=self._ingest_loop, name="ingest", daemon=True),
            threading.Thread(target=self._liveliness_loop, name="liveliness", daemon=True),
            threading.Thread(target=self._background_loop, name="refit+checkpoint", daemon=True),
        ]
        from .common import release_free_memory, release_free_memory_every

        for key, handler in ((self.keys.declare, self._on_declare),
                             (self.keys.lookup, self._on_lookup),
                             (self.keys.stats, self._on_stats),
                             (self.keys.snapshot, self._on_snapshot),
                             (self.keys.health("map"), self._on_health)):
            # a snapshot reply is tens of MB, built and dropped: give its pages back
            after = release_free_memory if key == self.keys.snapshot else None
            self._threads.append(serve_queryable(session, key, handler, self.stop, after_reply=after))
        for t in self._threads[:3]:
            t.start()
        # what ingest and queries freed, besides the large transients released where they end
        self._threads.append(release_free_memory_every(5.0, self.stop))

    def _with_flush_workers(self, cmap):
        """The live map, its stores absorbing where ``flush_in`` says (a map without
        ``set_flush_workers``, from a custom factory, as it is)."""
        if self.flush_in == "ingest" or not hasattr(cmap, "set_flush_workers"):
            return cmap
        k = (default_flush_workers(len(cmap.space.actions)) if self.flush_workers is None
             else min(self.flush_workers, len(cmap.space.actions)))
        if self.flush_in == "thread":
            cmap.set_flush_threads(k)
        else:
            cmap.set_flush_workers(StoreProcesses(k))
        return cmap

    # ------------------------------------------------------------ ingest
    def _reject(self, sender: str, reason: str) -> None:
        with self.lock:
            self.rejected_by_sender[sender] = self.rejected_by_sender.get(sender, 0) + 1
            led = self.ledgers.get(sender)
            if led is not None:
                led.stats.rejected += 1
                led.stats.last_reject_reason = reason
            self.recent_reasons = (self.recent_reasons + [f"{sender}: {reason}"])[-20:]
        log.info("rejected a batch from %s: %s", sender, reason)

    def _check_batch(self, batch) -> None:
        """Raise ValueError unless the batch fits the declared space."""
        space = self.space
        if space is None:
            raise ValueError("no space declared on this map yet (declare before sending)")
        dims = len(space.dims)
        if batch.states.shape[1] != dims:
            raise ValueError(f"states have {batch.states.shape[1]} dimensions, the map declares {dims}")
        if int(batch.actions.max()) >= len(space.actions):
            raise ValueError(f"action {int(batch.actions.max())} out of range: the map has "
                             f"{len(space.actions)} actions")

    def _ingest_loop(self) -> None:
        from classmap.schemas import MessageError, TransitionBatch, decode

        while not self.stop.is_set():
            try:
                first = self._sub.recv()
            except Exception:  # channel closed: shutting down
                return
            if self._closing:
                return  # nothing more is applied (or acked) once the final checkpoint is due
            samples = [first]
            # Drain what is already queued into one add() call, but keep the group small
            # enough that the lock (which lookups and stats also take) is held briefly.
            while len(samples) < self.max_group_batches:
                s = self._sub.try_recv()
                if s is None:
                    break
                samples.append(s)
            good = []
            raw: dict[int, bytes | None] = {}
            t0 = time.perf_counter()
            for sample in samples:
                sender = self.keys.last_chunk(sample.key_expr)
                try:
                    batch = decode(sample.payload, TransitionBatch)
                    if batch.worker != sender:
                        raise ValueError(f"worker id {batch.worker!r} differs from key {sender!r}")
                    self._check_batch(batch)
                except MessageError as exc:
                    self._reject(sender, exc.reason)
                    continue
                except ValueError as exc:
                    self._reject(sender, str(exc))
                    continue
                good.append(batch)
                raw[id(batch)] = sample.payload.to_bytes() if self._wal is not None else None
            self.timing["decode_s"] += time.perf_counter() - t0
            if good:
                try:
                    self._apply(good, raw)
                except RuntimeError as exc:  # a store process died: this map cannot go on
                    # (what it acked is in the last checkpoint and the write-ahead log, which a
                    # restarted map replays; no checkpoint is written over them without the stores)
                    self.failure = f"ingest stopped: {exc}"
                    log.error("%s", self.failure)
                    self.stop.set()
                    return

    def _apply(self, batches, raw: dict | None = None) -> None:
        touched: dict[tuple[str, str], WorkerLedger] = {}
        t0 = time.perf_counter()
        with self.lock:
            fresh = []
            seen = set()
            for b in batches:
                led = self.ledgers.get(b.worker)
                if led is None:
                    led = self.ledgers[b.worker] = WorkerLedger()
                    led.stats.live = b.worker in self._live
                led.stats.received_batches += 1
                if b.incarnation in led.retired:  # a late resend of a process that restarted
                    led.stats.duplicate_batches += 1
                    continue
                led.start_incarnation(b.incarnation)
                self.transitions_received += b.n
                touched[(b.worker, b.incarnation)] = led
                if not led.is_new(b.seq, b.first_unacked) or (b.worker, b.incarnation, b.seq) in seen:
                    led.stats.duplicate_batches += 1
                    continue
                seen.add((b.worker, b.incarnation, b.seq))
                fresh.append(b)
            t1 = time.perf_counter()
        # map_lock stays held until the ledger says "applied": a checkpoint (which takes both)
        # never sees a batch in the map but not in the ledger, or the reverse.
        with self.map_lock:
            applied = self._add_all(fresh)
            if self._wal is not None and raw and applied:
                for b in applied:  # before the ack goes out; length-prefixed records
                    data = raw[id(b)]
                    self._wal.write(len(data).to_bytes(4, "little") + data)
                self._wal.flush()
            t2 = time.perf_counter()
            with self.lock:
                for b in applied:
                    led = self.ledgers[b.worker]
                    if b.incarnation == led.incarnation:
                        led.mark_applied(b.seq)
                    led.stats.applied_batches += 1
                    led.stats.applied_transitions += b.n
                    if b.incarnation == led.incarnation:
                        led.sent_current = max(led.sent_current, b.sent_before + b.n)
                    led.stats.sent_transitions = led.sent_prior + led.sent_current
                    led.stats.episodes += len(b.episodes)
                    self.transitions_applied += b.n
                    self.batches_applied += 1
                    for ep in b.episodes:
                        self.episodes += 1
                        self.recent_success = (self.recent_success + [ep.success])[-20:]
                        self._curve_point()
                acks = []
                for (worker, incarnation), led in touched.items():
                    if incarnation != led.incarnation:
                        continue  # superseded within this group
                    led.stats.missing_batches = len(led.missing(limit=1 << 30))
                    led.stats.acked_through = led.contiguous
                    acks.append((worker, incarnation, led.contiguous, led.missing()))
                t3 = time.perf_counter()
        self._send_acks(acks)
        t4 = time.perf_counter()
        self.timing["ledger_s"] += (t1 - t0) + (t3 - t2)
        self.timing["add_s"] += t2 - t1
        self.timing["ack_s"] += t4 - t3

    def _add_all(self, batches):
        """Add the batches to the map in one call; isolate the bad one if it refuses."""
        if not batches:
            return []
        # the float columns are cast to float64 as they are joined: one pass over them, not two
        # (decode allows float, int and uint kinds only: all cast safely to float64)
        cols = [np.concatenate([getattr(b, f) for b in batches], dtype=dtype)
                for f, dtype in (("states", np.float64), ("actions", None), ("next_states", np.float64),
                                 ("rewards", np.float64), ("done", None))]
        try:
            self._add_arrays(*cols)
            self._sample(cols[0])
            return batches
        except ValueError:
            pass
        ok = []
        for b in batches:
            try:
                self._add_arrays(b.states, b.actions, b.next_states, b.rewards, b.done)
                self._sample(b.states)
                ok.append(b)
            except ValueError as exc:
                self._reject(b.worker, f"map refused the batch: {exc}")
        return ok

    def _add_arrays(self, s, a, s2, r, d) -> None:
        s = np.asarray(s, np.float64)
        s2 = np.asarray(s2, np.float64)
        a = np.asarray(a, np.int64)
        r = np.asarray(r, np.float64)
        d = np.asarray(d, bool)
        self.cmap.add(s, a, s2, r, d)
        self.added_since_refit += len(a)

    def _sample(self, states: np.ndarray, size: int = 4096, per_call: int = 64) -> None:
        """Reservoir sample of ingested states (for the report's context plot).

        Once full, at most `per_call` rows of each applied group are offered, each
        standing for n/per_call rows: cheap at any rate, close enough to uniform.
        """
        n = len(states)
        if self._sample_states is None:
            self._sample_states = np.zeros((0, states.shape[1]))
        room = size - len(self._sample_states)
        if room > 0:
            take = np.asarray(states[:room], float)
            self._sample_states = np.vstack([self._sample_states, take])
            self._sample_seen += len(take)
            states = states[room:]
            n = len(states)
        if n:
            pick = self._rng.integers(0, n, size=min(n, per_call))
            stride = n / len(pick)
            seen = self._sample_seen + stride * np.arange(1, len(pick) + 1)
            slots = (self._rng.random(len(pick)) * seen).astype(np.int64)
            keep = slots < size
            self._sample_states[slots[keep]] = states[pick[keep]]
            self._sample_seen += n

    def _curve_point(self) -> None:
        rate = float(np.mean(self.recent_success)) if self.recent_success else 0.0
        self.learning_curve.append([float(self.transitions_applied), float(self.episodes), rate])
        if len(self.learning_curve) > 4000:  # keep it bounded: drop every other point
            self.learning_curve = self.learning_curve[::2]

    def _send_acks(self, acks) -> None:
        import zenoh

        from classmap.schemas import Ack, encode

        for worker, incarnation, through, missing in acks:
            pub = self._ack_publishers.get(worker)
            if pub is None:
                pub = self._ack_publishers[worker] = self.session.declare_publisher(
                    self.keys.acks(worker), congestion_control=zenoh.CongestionControl.BLOCK,
                    reliability=zenoh.Reliability.RELIABLE)
            pub.put(encode(Ack(worker=worker, incarnation=incarnation, acked_through=through,
                               missing=missing)))

    def _liveliness_loop(self) -> None:
        import zenoh

        while not self.stop.is_set():
            try:
                sample = self._live_sub.recv()
            except Exception:
                return
            worker = self.keys.last_chunk(sample.key_expr)
            alive = sample.kind == zenoh.SampleKind.PUT
            with self.lock:
                (self._live.add if alive else self._live.discard)(worker)
                if worker in self.ledgers:
                    self.ledgers[worker].stats.live = alive

    # ------------------------------------------------------------ refit, checkpoint
    def _background_loop(self) -> None:
        last_ckpt = time.monotonic()
        last_refit = time.monotonic()
        while not self.stop.wait(0.1):
            now = time.monotonic()
            if (self.refit_in != "off" and self.cmap is not None and now - last_refit >= self.refit_every
                    and self.added_since_refit >= self.refit_min_new):
                try:
                    self.refit_now()
                except Exception:  # noqa: BLE001 - a failed refit keeps the old map
                    if self.stop.is_set():  # the stop ended the refit process: expected, not a failure
                        log.info("refit interrupted by the stop; keeping the current map")
                    else:
                        log.exception("refit failed; keeping the current map")
                last_refit = time.monotonic()
            if self.checkpoint_path and now - last_ckpt >= self.checkpoint_every:
                self.write_checkpoint()
                last_ckpt = now

    def refit_now(self) -> bool:
        """Refit a copy off the ingest path, then adopt its contexts. True if they changed.

        The live map keeps ingesting while the copy is decomposed (in the refit
        process by default); adopting takes only the copy's contexts, so nothing is
        buffered or replayed however long the refit takes.
        """
        from .common import release_free_memory

        t0 = time.monotonic()
        with self.map_lock:
            if self.cmap is None:
                return False
            # the state is copied under the lock, packed outside it: ingest and lookups do not wait
            # for the packing and checksum (~100 ms for the services benchmark's 4 x 2,048 points)
            if hasattr(self.cmap, "refit_handover"):
                pack = self.cmap.refit_handover()  # no copy of the contexts about to be replaced
            elif hasattr(self.cmap, "snapshot_later"):
                pack = self.cmap.snapshot_later()
            else:  # a map from a custom map_factory
                packed = self.cmap.snapshot()
                pack = lambda: packed  # noqa: E731
            self.added_since_refit = 0
            self._refit_running = True
        try:
            snap = pack()
            del pack  # the copy
            if self.refit_in == "process":
                if self._pool is None:
                    # spawn, not fork: this process runs zenoh threads. One refit per process:
                    # a fit's working set (hundreds of MB on wide spaces) leaves with it.
                    self._pool = ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn"),
                                                     initializer=_refit_worker_init, max_tasks_per_child=1)
                # Handed over in a file, not as an argument: the pool would keep the argument
                # (tens of MB) for the whole refit, plus a pickled copy of it on the way.
                handover, held = self._write_refit_handover(snap)
                del snap
                try:
                    future = self._pool.submit(_refit_snapshot, handover)
                    fitted = future.result()
                    del future  # it holds the result too
                finally:
                    if held is not None:
                        held.close()  # the unlinked file goes with it
                    elif os.path.exists(handover):  # the refit process died before reading it
                        os.unlink(handover)
            else:
                fitted = self.map_restore(snap)
                del snap
                fitted.refit()
            with self.map_lock:
                if hasattr(self.cmap, "wait_for_flushes"):
                    self.cmap.wait_for_flushes()  # (adopting reads the stores: not with lookups held off)
                with self.lookup_lock:
                    changed = self.cmap.adopt_contexts(fitted)
        finally:
            self._refit_running = False
        del fitted
        release_free_memory()  # the hand-over's copies (tens of MB) are garbage now
        self.refits += 1
        self.last_refit_s = time.monotonic() - t0
        if changed:
            self._publish_version()
        return changed

    def _write_refit_handover(self, snap: bytes):
        """The snapshot for the refit process in a temporary file: (path for it, open file or None).

        On Linux the file never has a name (O_TMPFILE; or, where the file system lacks it,
        it is unlinked right after it is written) and the refit process opens it as
        /proc/<our pid>/fd/<n>: it disappears with our descriptor, so a map killed mid-refit
        leaves nothing behind. Elsewhere the refit process removes it once read (`refit_now`
        if it was not).
        """
        import tempfile

        fd_dir = f"/proc/{os.getpid()}/fd"
        fd = path = None
        if hasattr(os, "O_TMPFILE") and os.path.isdir(fd_dir):
            # A file that never has a name: a SIGKILL at any moment, even mid-write,
            # leaves nothing behind (mkstemp + unlink left one when killed in between).
            try:
                fd = os.open(tempfile.gettempdir(), os.O_TMPFILE | os.O_RDWR, 0o600)
            except OSError:  # the file system does not support it: a named file
                fd = None
        if fd is None:
            fd, path = tempfile.mkstemp(prefix=f"classmap-{self.map_name}-refit-", suffix=".snapshot")
        f = os.fdopen(fd, "wb")
        try:
            f.write(snap)
            f.flush()
        except BaseException:
            f.close()
            if path is not None:
                os.unlink(path)
            raise
        by_fd = f"{fd_dir}/{fd}"
        if os.path.exists(by_fd):
            if path is not None:
                os.unlink(path)
            return by_fd, f
        f.close()  # (only a named file gets here: a nameless one needs /proc, checked above)
        return path, None

    def _publish_version(self) -> None:
        from classmap.schemas import MapVersion, encode

        with self.map_lock:
            msg = MapVersion(version=int(self.cmap.version), n_contexts=int(self.cmap.n_contexts()),
                             transitions_applied=self.transitions_applied)
        self._version_pub.put(encode(msg))

    def checkpoint_bytes(self) -> bytes:
        return b"".join(self.checkpoint_parts())

    def checkpoint_parts(self) -> list:
        """The checkpoint file's bytes as parts (joined: `checkpoint_bytes()`): the map's
        snapshot is referenced, not copied twice more into the state and its seal."""
        with self.map_lock, self.lock:
            state = {
                "format": CHECKPOINT_FORMAT,
                "map": self.map_name,
                "space": self.space.model_dump() if self.space else None,
                "snapshot": self.cmap.snapshot() if self.cmap is not None else None,
                "ledgers": {w: led.to_state() for w, led in self.ledgers.items()},
                "rejected_by_sender": dict(self.rejected_by_sender),
                "counters": {"transitions_applied": self.transitions_applied,
                             "transitions_received": self.transitions_received,
                             "batches_applied": self.batches_applied, "episodes": self.episodes,
                             "refits": self.refits},
                "recent_success": list(self.recent_success),
                "learning_curve": self.learning_curve,
                "sample_states": (None if self._sample_states is None
                                  else [list(self._sample_states.shape), self._sample_states.tobytes()]),
            }
        from .common import pack_map_parts, seal_checkpoint_parts

        # A checksum over the state: a torn or altered file is refused, not half-restored.
        return seal_checkpoint_parts(CHECKPOINT_FORMAT, pack_map_parts(state))

    def write_checkpoint(self) -> None:
        from .common import atomic_write, release_free_memory

        with self.map_lock:
            data = self.checkpoint_parts()
            if self.wal_path and self._wal is not None:
                # Everything logged so far is in `data`: start a new log; keep the old one
                # until the checkpoint is on disk (a crash in between replays both).
                self._wal.close()
                os.replace(self.wal_path, self.wal_path + ".prev")
                self._wal = open(self.wal_path, "ab")
        atomic_write(self.checkpoint_path, data)
        del data
        if self.wal_path and os.path.exists(self.wal_path + ".prev"):
            os.unlink(self.wal_path + ".prev")
        release_free_memory()  # the snapshot in it was tens of MB

    def _replay_wal(self) -> int:
        """Apply the logged batches (older log first); the ledgers skip what the checkpoint has."""
        from classmap.schemas import MessageError, TransitionBatch, decode

        n = 0
        for path in (self.wal_path + ".prev", self.wal_path):
            if not os.path.exists(path):
                continue
            with open(path, "rb") as f:
                data = f.read()
            pos = 0
            while pos + 4 <= len(data):
                size = int.from_bytes(data[pos:pos + 4], "little")
                if pos + 4 + size > len(data):
                    break  # a record cut short by the crash: it was never acked
                try:
                    batch = decode(data[pos + 4:pos + 4 + size], TransitionBatch)
                except MessageError as exc:
                    raise ValueError(f"{path}: corrupt write-ahead log record at byte {pos} "
                                     f"({exc.reason}); move it away to start without it") from None
                if self.cmap is None:
                    raise ValueError(f"{path} holds batches but {self.checkpoint_path} no space; "
                                     "move the log away to start without it")
                self._apply([batch])
                pos += 4 + size
                n += 1
        return n

    def _restore_checkpoint(self, path: str) -> None:
        from classmap.schemas import SpaceDeclaration

        refuse = "; refusing to start over it (move it away to start an empty map)"
        try:
            with open(path, "rb") as f:
                state = msgpack.unpackb(f.read(), raw=False)
            if isinstance(state, dict) and "sha256" in state:  # (files before the checksum lack it)
                if hashlib.sha256(state.get("state") or b"").hexdigest() != state["sha256"]:
                    raise ValueError(f"{path}: checksum mismatch, the checkpoint is corrupt{refuse}")
                state = msgpack.unpackb(state["state"], raw=False)
        except ValueError as exc:
            if "checksum mismatch" in str(exc):
                raise
            raise ValueError(f"{path} is not a readable checkpoint ({exc}){refuse}") from None
        except Exception as exc:  # msgpack raises several unrelated types
            raise ValueError(f"{path} is not a readable checkpoint ({type(exc).__name__}: {exc}){refuse}") from None
        if not isinstance(state, dict) or state.get("format") != CHECKPOINT_FORMAT:
            raise ValueError(f"{path} is not a {CHECKPOINT_FORMAT} checkpoint")
        if state["space"] is not None:
            self.space = SpaceDeclaration.model_validate(state["space"])
        if state["snapshot"] is not None:
            self.cmap = self._with_flush_workers(self.map_restore(state["snapshot"]))
        self.ledgers = {w: WorkerLedger.from_state(s) for w, s in state["ledgers"].items()}
        self.rejected_by_sender = dict(state["rejected_by_sender"])
        c = state["counters"]
        self.transitions_applied = c["transitions_applied"]
        self.transitions_received = c["transitions_received"]
        self.batches_applied = c["batches_applied"]
        self.episodes = c["episodes"]
        self.refits = c["refits"]
        self.recent_success = list(state["recent_success"])
        self.learning_curve = list(state["learning_curve"])
        if state["sample_states"] is not None:
            shape, data = state["sample_states"]
            self._sample_states = np.frombuffer(data, float).reshape(shape).copy()
            self._sample_seen = len(self._sample_states)
        log.info("restored %s: %d transitions, %d workers", path, self.transitions_applied, len(self.ledgers))

    # ------------------------------------------------------------ queries
    def _on_declare(self, query):
        from classmap.schemas import SpaceDeclaration, decode

        from .common import query_payload

        space = decode(query_payload(query), SpaceDeclaration)
        if space.map != self.map_name:
            raise ValueError(f"declaration is for map {space.map!r}, this is {self.map_name!r}")
        with self.map_lock, self.lock:
            if self.space is None:
                cmap = self._with_flush_workers(self.map_factory(space, self.max_points_per_action, self.seed))
                self.space, self.cmap = space, cmap
                if self.checkpoint_path:
                    self.write_checkpoint()  # the space first: the log's batches need it to replay
                log.info("map %s declared by %s: %d dims, %d actions", self.map_name, space.sender,
                         len(space.dims), len(space.actions))
            elif not self.space.same_space(space):
                raise ValueError(
                    f"map {self.map_name!r} already holds a different space "
                    f"({len(self.space.dims)} dims {[d.name for d in self.space.dims][:8]}, "
                    f"actions {self.space.actions[:8]}); use another --map name")
            return self.space

    def _on_lookup(self, query):
        from classmap.schemas import LookupReply, LookupRequest, decode

        from .common import query_payload

        req = decode(query_payload(query), LookupRequest)
        cmap = self.cmap  # replaced whole (a restore), never changed under a lookup but by adopt_contexts
        if cmap is None:
            raise ValueError("no space declared on this map yet")
        dims = len(self.space.dims)
        if req.states.shape[1] != dims:
            raise ValueError(f"states have {req.states.shape[1]} dimensions, the map declares {dims}")
        with self.lookup_lock:
            res = cmap.lookup(np.asarray(req.states, np.float64))
            version = int(cmap.version)
        with self.lock:
            applied = None
            if req.worker is not None:
                led = self.ledgers.get(req.worker)
                applied = led.contiguous if led is not None else -1
            return LookupReply(
                contexts=np.asarray(res.contexts, np.int64), margins=np.asarray(res.margins, np.float64),
                signatures=np.asarray(res.signatures, np.int64), version=version,
                n_transitions=self.transitions_applied, applied_through=applied)

    def stats(self):
        from classmap.schemas import Stats

        from .common import plain

        # The map's own numbers only if it is free within a moment; else the last ones seen.
        if self.map_lock.acquire(timeout=0.1):
            try:
                cm = self.cmap
                if cm is not None:
                    self._map_info = {
                        "version": int(cm.version), "n_contexts": int(cm.n_contexts()),
                        "per_action": [int(cm.n_contexts(a)) for a in range(len(self.space.actions))],
                        "map_stats": plain(cm.stats())}
            finally:
                self.map_lock.release()
        info = self._map_info
        map_stats = info["map_stats"]
        with self.lock:
            now = time.monotonic()
            self._rate_samples.append((now, self.transitions_applied))
            while len(self._rate_samples) > 2 and now - self._rate_samples[0][0] > 5.0:
                self._rate_samples.pop(0)
            (t0, n0), (t1, n1) = self._rate_samples[0], self._rate_samples[-1]
            return Stats(
                map=self.map_name, declared=self.space is not None,
                version=info["version"], n_contexts=info["n_contexts"],
                contexts_per_action=list(info["per_action"]),
                memory_bytes=int(map_stats.get("memory_bytes", 0) or 0),
                transitions_applied=self.transitions_applied,
                transitions_received=self.transitions_received,
                batches_applied=self.batches_applied,
                ingest_rate=(n1 - n0) / (t1 - t0) if t1 > t0 else 0.0,
                workers={w: led.stats.model_copy() for w, led in self.ledgers.items()},
                rejected_total=sum(self.rejected_by_sender.values()),
                rejected_by_sender=dict(self.rejected_by_sender),
                recent_reject_reasons=list(self.recent_reasons),
                episodes=self.episodes,
                success_rate_last20=float(np.mean(self.recent_success)) if self.recent_success else None,
                learning_curve=list(self.learning_curve),
                refits=self.refits, last_refit_s=self.last_refit_s,
                pending_refit=self._refit_running,
                uptime_s=now - self.started, space=self.space, map_stats=map_stats,
                timing=dict(self.timing))

    def _on_stats(self, query):
        return self.stats()

    def _on_snapshot(self, query):
        """The map's snapshot; with `?part=contexts` its contexts alone (`export_contexts`, no
        stored points and no state sample: what a serving replica needs, about half the bytes)."""
        from classmap.schemas import SnapshotReply

        part = query.parameters.get("part") if query.parameters is not None else None
        if part not in (None, "all", "contexts"):
            raise ValueError(f"part must be 'all' or 'contexts', got {part!r}")
        with self.map_lock:
            if self.cmap is None:
                raise ValueError("no space declared on this map yet")
            if part == "contexts":
                data = self.cmap.export_contexts()
                sample = np.zeros((0, len(self.space.dims)))
            else:
                data = self.cmap.snapshot()
                sample = (self._sample_states.copy() if self._sample_states is not None
                          else np.zeros((0, len(self.space.dims))))
            return SnapshotReply(version=int(self.cmap.version), n_transitions=self.transitions_applied,
                                 space=self.space, snapshot=data, sample_states=sample)

    def _on_health(self, query):
        from classmap.schemas import Health

        return Health(service="map", ready=True, pid=os.getpid(),
                      uptime_s=time.monotonic() - self.started,
                      detail="serving" if self.space is not None else "waiting for a space declaration",
                      info={"transitions_applied": self.transitions_applied,
                            "version": self._map_info["version"]})

    def close(self) -> None:
        """Stop ingest first, then checkpoint: every batch acked is in the checkpoint."""
        self._closing = True
        # recv() cannot be interrupted from another thread: wake it with a sample of our own.
        self.session.put(self.keys.transitions("_closing"), b"")
        self._threads[0].join(10.0)
        self.stop.set()
        cmap = self.cmap
        if cmap is not None and getattr(cmap, "flush_workers", None) is not None:
            with self.map_lock:
                try:
                    cmap.close()  # what they hold comes back into the map; no thread or process left at exit
                except RuntimeError as exc:
                    self.failure = self.failure or f"the stores could not be taken back: {exc}"
                    log.error("%s", self.failure)
        if self.failure is not None:
            # the stores are gone: the last checkpoint and the write-ahead log hold what was acked
            self.checkpoint_path = None
        if self.checkpoint_path:
            try:
                self.write_checkpoint()
            except Exception:  # noqa: BLE001
                log.exception("final checkpoint failed")
            if self._wal is not None:
                self._wal.close()
                self._wal = None
        if self._pool is not None:
            # a refit in flight is abandoned: the checkpoint above holds every applied transition
            for proc in list(getattr(self._pool, "_processes", {}).values()):
                proc.terminate()
            self._pool.shutdown(wait=False, cancel_futures=True)
        # No thread of ours may still run at interpreter exit: one caught there in
        # native code aborted the process ("FATAL: exception not rethrown", SIGABRT).
        for thread in self._threads[1:3]:  # liveliness, refit+checkpoint (ingest joined above)
            thread.join(10.0)


def run(args) -> int:
    from classmap.schemas.client import open_session

    from .common import install_stop_signals

    logging.basicConfig(level=logging.INFO, format="%(asctime)s map %(levelname)s %(message)s")
    session = open_session(args.connect)
    try:
        service = MapService(session, args.map, checkpoint_dir=args.checkpoint,
                             checkpoint_every=args.checkpoint_every,
                             max_points_per_action=args.max_points_per_action,
                             refit_every=args.refit_every, refit_min_new=args.refit_min_new,
                             refit_in=args.refit_in, seed=args.seed, flush_in=args.flush_in,
                             flush_workers=args.flush_workers)
    except ValueError as exc:  # a checkpoint or log it must not start over: say why, touch nothing
        log.error("%s", exc)
        session.close()
        return 1
    install_stop_signals(service.stop)
    log.info("map %s serving on %s", args.map, args.connect)
    while not service.stop.wait(0.5):
        pass
    service.close()
    session.close()
    return 1 if service.failure else 0


if __name__ == "__main__":  # `python -m classmap.services.map_service` is `classmap map`
    import sys

    from classmap.services.cli import console_main

    console_main(["map", *sys.argv[1:]])
