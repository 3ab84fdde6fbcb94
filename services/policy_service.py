"""`classmap policy`: answers `classmap/<map>/policy/act` from a replica of the map.

The service keeps a local replica of the context map (restored from the map's
snapshot whenever a new version is published), so an act query costs one local
lookup and an argmax, not a second network hop. The policy object is pluggable:
anything with `act(states, mode) -> actions`, `observe(states, actions,
next_states, rewards, done)` and `set_map(context_map)` (the learning agent
drops in here; one that sets `uses_map_contexts = False` gets the map's first
replica only, then `set_map_version(version)` for each new version). The built-in `CountPolicy` is model-based over signatures:
counts of (signature, action) -> next signature and reward, value iteration on
them, and R-max optimism for pairs tried fewer than `known_after` times in
explore mode (so exploring is itself planned; ties go to the least-tried action).
Transitions reach the policy through its own subscription, a RingChannel that
drops the oldest batches when the policy falls behind: the map is the record of
truth, the policy learns from what it can keep up with.
"""
from __future__ import annotations

import contextlib
import logging
import os
import threading
import time
from typing import Protocol

import numpy as np

log = logging.getLogger("classmap.policy")


def add_arguments(p) -> None:
    p.add_argument("--connect", required=True, help="router endpoint, e.g. tcp/127.0.0.1:7447")
    p.add_argument("--map", default="default", help="name of the shared map")
    p.add_argument("--listen", default=None, metavar="ENDPOINT",
                   help="also accept direct links here, e.g. tcp/127.0.0.1:0, as a zenoh peer: act queries "
                        "from peers (`classmap worker --listen`) then skip the router's hops (about half "
                        "of a bare query's latency on loopback). Direct links bypass the router's "
                        "access-control rules; leave it off where the router enforces any")
    p.add_argument("--name", default=None, help="replica name for health (default: policy-<pid>)")
    p.add_argument("--policy", choices=["counts", "class"], default="class",
                   help="class: classmap.core.agent.ClassPolicy (learns UMaze in `classmap up`); "
                        "counts: R-max planning over the map's signatures")
    p.add_argument("--class-param", action="append", default=[], metavar="NAME=VALUE",
                   help="ClassAgent keyword for --policy class (repeatable, VALUE is JSON), e.g. "
                        "--class-param 'state_dims=[0,1,2,3]'; without any, a space declaring x, y, "
                        "cos_theta, sin_theta first gets core.agent.ROBOT_POSE_SETTINGS")
    p.add_argument("--gamma", type=float, default=0.97)
    p.add_argument("--known-after", type=int, default=3, help="trials after which a pair is known")
    p.add_argument("--buffer", type=int, default=50000, help="transitions kept to relabel on new versions")
    p.add_argument("--observe-max-rate", type=float, default=50000.0,
                   help="transitions/s the policy learns from at most (the rest is skipped)")
    p.add_argument("--observe-max-cpu", type=float, default=None,
                   help="share of one core the policy spends learning from transitions at most, on "
                        "average (batches past it are skipped, like those past --observe-max-rate): the "
                        f"rest is left to act queries, which share the policy's GIL with it (default "
                        f"{OBSERVE_MAX_CPU} for the count policy; 1, no limit, for a policy whose acts "
                        "wait for what it learns, as the class policy's do)")
    p.add_argument("--observe-chunk", type=int, default=None,
                   help=f"transitions the count policy counts between two yields to act queries "
                        f"(default {OBSERVE_CHUNK})")
    p.add_argument("--act-max-wait", type=float, default=0.5,
                   help="seconds an act query waits for the batch a class policy is learning from (0: never)")
    p.add_argument("--switch-interval", type=float, default=None, metavar="SECONDS",
                   help="the process's GIL switch interval: how long an act query's thread waits at most "
                        "for the GIL each time it takes it back while the observe or plan thread holds it "
                        f"(default {SERVING_SWITCH_INTERVAL_S:g}; Python's own is 0.005)")
    p.add_argument("--checkpoint", default=None, help="folder for the policy's checkpoint (restored at start)")
    p.add_argument("--checkpoint-every", type=float, default=30.0)
    p.add_argument("--seed", type=int, default=0)


POLICY_CHECKPOINT_FORMAT = "classmap-count-policy/1"
# CountPolicy.observe counts in chunks of this many transitions, letting act queries in between
OBSERVE_CHUNK = 64
# The policy service's observe thread spends at most this share of one core's time observing, on
# average: observing costs two lookups a transition (~25-80 us), so a map ingesting 100k+
# transitions/s would keep it busy all the time, and act queries wait for the GIL it holds.
OBSERVE_MAX_CPU = 0.5
# The plan thread replans (the count policy's value iteration) every PLAN_EVERY_S at most, and
# spends at most PLAN_MAX_CPU of one core on it on average: under ingest a replan of thousands of
# signatures (200 sweeps, twice) took ~37% of a core replanning every 0.2 s on the 2-core box,
# GIL that act queries waited for. Each plan is the same; only how often it runs adapts.
PLAN_EVERY_S = 0.2
PLAN_MAX_CPU = 0.2
# A count policy relabels its kept transitions on each new map version (2 x buffer_size lookups, then
# a plan) spending at most this share of one core on average: under ingest, with a refit every 2 s,
# relabelling at full speed kept the replica thread busy ~47% of the time (py-spy, 16-core host), GIL
# that act queries waited for. Acts meanwhile answer from the previous version's model.
RELABEL_MAX_CPU = 0.25
# Between two observe chunks the count policy waits (at most this long) while act queries run.
ACT_FIRST_MAX_WAIT_S = 0.005
# The file around any policy's state: format tag + sha256 (services.common.seal_checkpoint).
POLICY_FILE_FORMAT = "classmap-policy-service/1"
_NO_GUARD = contextlib.nullcontext()  # (reusable: it holds nothing)


class Policy(Protocol):
    name: str

    def set_map(self, context_map) -> None: ...

    def observe(self, states, actions, next_states, rewards, done) -> None: ...

    def act(self, states, mode: str = "explore") -> np.ndarray: ...


class _Model:
    """Counts over the signatures of one map version (immutable once published to act)."""

    def __init__(self, cmap, n_actions: int):
        self.cmap = cmap
        self.n_actions = n_actions
        self.index: dict[int, int] = {}  # map signature id -> dense row
        self.n_sa = np.zeros((0, n_actions))
        self.r_sa = np.zeros((0, n_actions))
        self.edges: dict[tuple[int, int, int], int] = {}  # (s, a, s' or -1 terminal) -> count
        self.q_explore = np.zeros((0, n_actions))
        self.q_exploit = np.zeros((0, n_actions))

    def rows(self, signatures: np.ndarray, grow: bool) -> np.ndarray:
        uniq, inv = np.unique(np.asarray(signatures, np.int64), return_inverse=True)
        out = np.empty(len(uniq), np.int64)
        for k, sig in enumerate(uniq.tolist()):
            row = self.index.get(sig)
            if row is None:
                if not grow:
                    row = -1
                else:
                    row = self.index[sig] = len(self.index)
            out[k] = row
        if grow and len(self.index) > len(self.n_sa):
            extra = len(self.index) - len(self.n_sa)
            self.n_sa = np.vstack([self.n_sa, np.zeros((extra, self.n_actions))])
            self.r_sa = np.vstack([self.r_sa, np.zeros((extra, self.n_actions))])
        return out[inv.reshape(-1)]

    def signatures(self, states) -> np.ndarray:
        if self.cmap is None:
            return np.zeros(len(states), np.int64)  # no map yet: one abstract state
        return np.asarray(self.cmap.lookup(np.asarray(states, np.float64)).signatures, np.int64)

    def count(self, states, actions, next_states, rewards, done) -> None:
        n = len(states)
        # one lookup of both ends (one pass of the map's tables, one signature id pass), each distinct
        # state once: a worker's next state is its next transition's state, and a lookup costs tens
        # of us a state against ~0.3 us for finding the repeats
        ends = np.ascontiguousarray(np.concatenate([states, next_states]), dtype=np.float64)
        if len(ends) > 2:
            keys = ends.view(np.dtype((np.void, ends.dtype.itemsize * ends.shape[1]))).reshape(-1)
            _, first, inv = np.unique(keys, return_index=True, return_inverse=True)
            sigs = self.signatures(ends[first])[inv.reshape(-1)] if len(first) < len(ends) else self.signatures(ends)
        else:
            sigs = self.signatures(ends)
        both = self.rows(sigs, grow=True)
        s, s2 = both[:n], both[n:]
        a = np.asarray(actions, np.int64)
        s2 = np.where(np.asarray(done, bool), -1, s2)
        np.add.at(self.n_sa, (s, a), 1.0)
        np.add.at(self.r_sa, (s, a), np.asarray(rewards, float))
        keys, counts = np.unique(np.stack([s, a, s2], 1), axis=0, return_counts=True)
        for (i, j, k), c in zip(keys.tolist(), counts.tolist()):
            self.edges[(i, j, k)] = self.edges.get((i, j, k), 0) + c

    def plan(self, gamma: float, known_after: int, sweeps: int = 200, tol: float = 1e-6,
             between_sweeps=None) -> None:
        """Value iteration (optimistic, then not) into q_explore / q_exploit; ``between_sweeps()``, if
        given, is called after each sweep (CountPolicy lets running act queries go first there)."""
        S, A = self.n_sa.shape
        if S == 0:
            return
        n = np.maximum(self.n_sa, 1.0)
        r_hat = self.r_sa / n
        rmax = max(1.0, float(r_hat.max(initial=0.0)))
        v_max = rmax / (1.0 - gamma)
        if self.edges:
            e = np.array([(i, j, k, c) for (i, j, k), c in self.edges.items()], np.float64)
            src, act, dst, cnt = e[:, 0].astype(int), e[:, 1].astype(int), e[:, 2].astype(int), e[:, 3]
        else:
            src = act = dst = np.zeros(0, int)
            cnt = np.zeros(0)
        p = cnt / n[src, act]
        flat = src * A + act
        live = dst >= 0
        unknown = self.n_sa < known_after
        for optimistic in (True, False):
            v = np.zeros(S + 1)  # v[S] is the terminal state: value 0
            q = np.zeros((S, A))
            for _ in range(sweeps):
                future = np.bincount(flat[live], weights=p[live] * v[dst[live]], minlength=S * A)
                q = r_hat + gamma * future.reshape(S, A)
                if optimistic:
                    q = np.where(unknown, v_max, q)
                else:
                    q = np.where(self.n_sa == 0, 0.0, q)
                v_new = np.append(q.max(1), 0.0)
                if np.max(np.abs(v_new - v)) < tol:
                    v = v_new
                    break
                v = v_new
                if between_sweeps is not None:
                    between_sweeps()
            if optimistic:
                self.q_explore = q
            else:
                self.q_exploit = q


def rest_after(cpu_seconds: float, share: float) -> float:
    """Seconds to rest after work that took ``cpu_seconds`` of a thread's CPU, so that the work takes
    at most ``share`` of one core on average: c (1/share - 1)."""
    return cpu_seconds * (1 / share - 1)


class CpuPacer:
    """Called after each step of a long job, sleeps so that the job takes at most ``share`` of one
    core on average: a step that took c seconds of this thread's CPU is followed by c (1/share - 1)
    seconds of sleep. ``share`` 1: never sleeps."""

    def __init__(self, share: float):
        self.share = share
        self.cpu_seconds = 0.0  # what the steps took, in all
        self._t = time.thread_time()

    def __call__(self) -> None:
        now = time.thread_time()
        step, self._t = now - self._t, now
        self.cpu_seconds += step
        if self.share < 1:
            time.sleep(rest_after(step, self.share))
            self._t = time.thread_time()


class TransitionRing:
    """The last ``capacity`` transitions, in arrays allocated (and written, so resident) at the first
    batch: the policy's largest holding has its full size from the start instead of growing as it
    fills, so its footprint shows at once (and an allocation that cannot be met fails at once).
    Rows are addressed by their position in the stream (``written`` so far); the oldest are
    overwritten."""

    RELABEL_CHUNK = 4096  # rows copied out at a time (the copy is taken under the policy's lock)

    def __init__(self, capacity: int):
        if isinstance(capacity, bool) or int(capacity) != capacity or capacity < 1:
            raise ValueError(f"buffer_size must be a positive int, got {capacity!r}")
        self.capacity = int(capacity)
        self.written = 0
        self._cols = None  # states, actions, next_states, rewards, done

    def __len__(self) -> int:
        return min(self.written, self.capacity)

    def check(self, cols) -> None:
        """ValueError unless the columns have the kept rows' shapes (all or nothing, before any count)."""
        if self._cols is not None:
            for ring, c in zip(self._cols, cols):
                if c.shape[1:] != ring.shape[1:]:
                    raise ValueError(f"transitions of shape {c.shape[1:]} among kept ones of {ring.shape[1:]}")

    def append(self, cols) -> None:
        n = len(cols[1])
        if self._cols is None:
            self._cols = []
            for c in cols:
                a = np.empty((self.capacity,) + c.shape[1:], dtype=c.dtype)
                a.fill(0)  # resident now (np.zeros' pages would come one by one as it fills)
                self._cols.append(a)
        if n > self.capacity:  # only the last capacity rows can be kept
            cols = [c[n - self.capacity:] for c in cols]
            self.written += n - self.capacity
            n = self.capacity
        at = self.written % self.capacity
        first = min(n, self.capacity - at)
        for ring, c in zip(self._cols, cols):
            ring[at:at + first] = c[:first]
            ring[:n - first] = c[first:]
        self.written += n

    def span(self) -> tuple[int, int]:
        """Stream positions [start, end) of the kept rows."""
        return self.written - len(self), self.written

    def rows(self, start: int, end: int) -> list:
        """Copies of the columns of stream positions [start, end), which must still be kept."""
        if not (self.written - len(self) <= start <= end <= self.written):
            raise ValueError(f"rows {start}..{end} are not kept (kept: {self.span()})")
        if self._cols is None or start == end:
            return []
        idx = np.arange(start, end) % self.capacity
        return [c[idx] for c in self._cols]


class CountPolicy:
    """Model-based counts over map signatures with R-max exploration (see module docstring)."""

    name = "counts-rmax"
    thread_safe = True  # act reads a published model; writers take their own lock

    def __init__(self, n_actions: int, gamma: float = 0.97, known_after: int = 3,
                 buffer_size: int = 50000, seed: int = 0, observe_chunk: int | None = None,
                 relabel_max_cpu: float = RELABEL_MAX_CPU):
        if n_actions < 1:
            raise ValueError("n_actions must be >= 1")
        if isinstance(relabel_max_cpu, bool) or not 0 < relabel_max_cpu <= 1:
            raise ValueError(f"relabel_max_cpu must be in (0, 1] (a share of one core), got {relabel_max_cpu!r}")
        self.relabel_max_cpu = float(relabel_max_cpu)
        self.relabel_cpu_seconds = 0.0  # what relabelling for new map versions took, in all
        observe_chunk = OBSERVE_CHUNK if observe_chunk is None else observe_chunk
        if isinstance(observe_chunk, bool) or not isinstance(observe_chunk, int) or observe_chunk < 1:
            raise ValueError(f"observe_chunk must be a positive int, got {observe_chunk!r}")
        self.observe_chunk = observe_chunk
        self.n_actions = n_actions
        self.gamma = gamma
        self.known_after = known_after
        self.buffer_size = buffer_size
        self.rng = np.random.default_rng(seed)
        self._model = _Model(None, n_actions)
        self._lock = threading.Lock()  # serialises writers; act reads the published model
        self._kept = TransitionRing(buffer_size)
        self._dirty = False
        self.observed = 0
        # act calls running now: observe lets them finish before its next chunk (see _yield_to_acts)
        self._acting = 0
        self._acting_lock = threading.Lock()

    @property
    def map_version(self) -> int:
        cm = self._model.cmap
        return int(cm.version) if cm is not None else 0

    def set_map(self, context_map) -> None:
        """New map version: relabel the kept transitions with its signatures, replan, publish."""
        model = _Model(context_map, self.n_actions)
        pace = CpuPacer(self.relabel_max_cpu)
        with self._lock:
            start, end = self._kept.span()  # what is kept now; later batches count into the old model
        step = TransitionRing.RELABEL_CHUNK
        while start < end:
            with self._lock:  # a chunk at a time: rows overwritten meanwhile were the oldest, skipped
                start = max(start, self._kept.span()[0])
                stop = min(end, start + step)
                cols = self._kept.rows(start, stop) if start < stop else []
            # counted a few observe chunks at a time, letting act queries go first in between (a
            # relabelling of the whole ring is 2 x buffer_size lookups: seconds of CPU beside acts)
            step_count = 4 * self.observe_chunk
            for lo in range(0, len(cols[1]) if cols else 0, step_count):
                model.count(*(c[lo:lo + step_count] for c in cols))
                self._yield_to_acts()
                pace()
            start = stop
            time.sleep(0)

        def between_sweeps():
            self._acts_go_first()
            pace()

        model.plan(self.gamma, self.known_after, between_sweeps=between_sweeps)
        pace()
        self.relabel_cpu_seconds += pace.cpu_seconds
        with self._lock:
            self._model = model
            self._dirty = False

    def observe(self, states, actions, next_states, rewards, done) -> None:
        cols = (np.asarray(states, float), np.asarray(actions, np.int64), np.asarray(next_states, float),
                np.asarray(rewards, float), np.asarray(done, bool))
        cmap = self._model.cmap
        if cmap is not None:  # all or nothing: a state the map refuses stops the batch before any count
            cmap.space.validate_states(cols[0], "states")
            cmap.space.validate_states(cols[2], "next_states")
        n = len(cols[1])
        with self._lock:
            self._kept.check(cols)
            # in chunks, between which a waiting act query's thread takes the GIL (act goes first)
            chunk = self.observe_chunk
            for lo in range(0, n, chunk):
                if lo:
                    self._yield_to_acts()
                self._model.count(*(c[lo:lo + chunk] for c in cols))
            self._kept.append(cols)
            self._dirty = True
            self.observed += len(cols[1])

    def _acts_go_first(self) -> None:
        """Between two steps of planning (a sweep: ~50-500 us of the GIL): wait while act calls run."""
        if self._acting:
            self._yield_to_acts()

    def _yield_to_acts(self) -> None:
        """Let the GIL go to act queries between two observe chunks: once, and for as long as an act
        call is running (at most ACT_FIRST_MAX_WAIT_S). An act that waited for the GIL behind a
        chunk then runs without one more chunk's lookups beside it."""
        time.sleep(0)
        if not self._acting:
            return
        deadline = time.monotonic() + ACT_FIRST_MAX_WAIT_S
        while self._acting and time.monotonic() < deadline:
            time.sleep(0.0001)

    def state_bytes(self) -> bytes:
        """What it has learned: the kept transitions (counts are rebuilt from them on any map)."""
        import msgpack

        from classmap.schemas import array_to_wire

        with self._lock:
            cols = self._kept.rows(*self._kept.span())
        return msgpack.packb({"format": POLICY_CHECKPOINT_FORMAT, "n_actions": self.n_actions,
                              "columns": [array_to_wire(c) for c in cols]}, use_bin_type=True)

    def load_state(self, data: bytes) -> None:
        import msgpack

        from classmap.schemas import array_from_wire

        state = msgpack.unpackb(data, raw=False)
        if not isinstance(state, dict) or state.get("format") != POLICY_CHECKPOINT_FORMAT:
            raise ValueError(f"not a {POLICY_CHECKPOINT_FORMAT} checkpoint")
        if state["n_actions"] != self.n_actions:
            raise ValueError(f"checkpoint has {state['n_actions']} actions, the map {self.n_actions}")
        cols = [np.array(array_from_wire(c)) for c in state["columns"]]
        if cols:
            self.observe(*cols)

    def replan(self) -> None:
        with self._lock:
            if not self._dirty:
                return
            self._dirty = False
            self._model.plan(self.gamma, self.known_after, between_sweeps=self._acts_go_first)

    def act(self, states, mode: str = "explore") -> np.ndarray:
        if mode not in ("explore", "exploit"):
            raise ValueError(f"mode must be 'explore' or 'exploit', got {mode!r}")
        with self._acting_lock:
            self._acting += 1
        try:
            return self._act(states, mode)
        finally:
            with self._acting_lock:
                self._acting -= 1

    def _act(self, states, mode: str) -> np.ndarray:
        model = self._model
        states = np.asarray(states, np.float64)
        n = len(states)
        signatures = model.signatures(states)
        q_table = model.q_explore if mode == "explore" else model.q_exploit
        n_sa = model.n_sa  # observe may swap in a longer one meanwhile: rows are checked against this one
        if n == 1:  # one state (a robot's step): the same draws and sums as below, in fewer numpy calls
            row = model.index.get(int(signatures[0]), -1)
            score = 1e-9 * self.rng.random((1, self.n_actions))
            if 0 <= row < min(len(q_table), len(n_sa)):
                score += q_table[row] - 1e-6 * n_sa[row]
            return score.argmax(1).astype(np.int64)
        if n <= 256:  # an act's few states: dict look-ups, no sort
            index = model.index
            rows = np.fromiter((index.get(sig, -1) for sig in signatures.tolist()), np.int64, n)
        else:
            rows = model.rows(signatures, grow=False)
        known = (rows >= 0) & (rows < min(len(q_table), len(n_sa)))
        # Ties (all-unknown rows included) go to the least-tried action, then at random.
        score = 1e-9 * self.rng.random((n, self.n_actions))
        if known.all():
            score += q_table[rows] - 1e-6 * n_sa[rows]
        elif known.any():
            k = rows[known]
            score[known] += q_table[k] - 1e-6 * n_sa[k]
        return score.argmax(1).astype(np.int64)


def replica_from_reply(data: bytes):
    """The policy's replica of the map from a snapshot reply's bytes: a serving copy
    (`ContextMap.serving_copy`: contexts and lookup tables, no stored points) from
    exported contexts, or a full map from a snapshot (a map that ignores `?part=contexts`)."""
    from classmap.core.context_map import SNAPSHOT_MAGIC, ContextMap

    if bytes(data[:len(SNAPSHOT_MAGIC)]) == SNAPSHOT_MAGIC:
        return ContextMap.restore(data)
    return ContextMap.serving_copy(data)


class PolicyService:
    def __init__(self, session, map_name: str = "default", *, name: str | None = None,
                 policy_factory=None, observe_max_rate: float = 50000.0, seed: int = 0,
                 checkpoint_dir: str | None = None, checkpoint_every: float = 30.0, act_max_wait: float = 0.5,
                 observe_max_cpu: float | None = None):
        import zenoh

        from classmap.schemas import MapKeys

        from .common import release_free_memory_every, serve_queryable

        self.session = session
        self.keys = MapKeys(map_name)
        self.name = name or f"policy-{os.getpid()}"
        self.checkpoint_path = (os.path.join(checkpoint_dir, f"{map_name}.{self.name}.policy.ckpt")
                                if checkpoint_dir else None)
        self.checkpoint_every = checkpoint_every
        # Checked before anything is served: a corrupt or foreign file stops the start
        # (ValueError) and is never overwritten.
        self._restored_state = None
        if self.checkpoint_path and os.path.exists(self.checkpoint_path):
            from .common import open_checkpoint

            self._restored_state = open_checkpoint(self.checkpoint_path, POLICY_FILE_FORMAT)
        self.failure: str | None = None  # why the service stopped by itself
        self.policy_factory = policy_factory or (lambda n_actions: CountPolicy(n_actions, seed=seed))
        self.observe_max_rate = observe_max_rate
        if observe_max_cpu is not None and not 0 < observe_max_cpu <= 1:
            raise ValueError(f"observe_max_cpu must be in (0, 1] (a share of one core), got {observe_max_cpu!r}")
        # None: OBSERVE_MAX_CPU, but no limit for a policy that plans as it observes (its acts wait for
        # the batch it learns from anyway, and skipping batches would change what it learns)
        self._observe_max_cpu_arg = observe_max_cpu
        self.skipped_for_cpu = 0  # transitions skipped to keep observing within observe_max_cpu
        if not act_max_wait >= 0:
            raise ValueError(f"act_max_wait must be >= 0 seconds, got {act_max_wait!r}")
        # For a policy that plans as it observes (plans_on_observe, e.g. the class agent), an act query
        # that arrives while it learns from a batch waits (at most this long) for that batch: acting on
        # a plan that lags far behind the workers wastes their steps (a learner answering from a stale
        # plan keeps steering into what it has since tried). The count policy plans on its own timer.
        self.act_max_wait = float(act_max_wait)
        self._learning = threading.Condition()
        self._learning_busy = False
        self._learned_batches = 0
        self.waiting_acts = 0  # act queries waiting for a batch now
        self.act_waits = 0  # act queries that waited, in all
        self.acts_inline = 0  # act queries of a policy whose acts may wait answered in the callback
        self._replica_busy = False  # a replica (or version) is being fetched or installed
        self.policy = None
        self.space = None
        # Policies that do not say they are thread-safe get their calls serialised: act,
        # observe, replan and set_map come from different threads here.
        self._policy_lock = threading.RLock()
        self.started = time.monotonic()
        self.stop = threading.Event()
        self.acts = 0
        self.skipped = 0
        self.rejected = 0
        self.map_version = 0
        self._want_version = 0
        self._refresh = threading.Event()
        self._refresh.set()
        self._versions = session.declare_subscriber(self.keys.version, zenoh.handlers.FifoChannel(64))
        self._transitions = session.declare_subscriber(
            self.keys.transitions_all, zenoh.handlers.RingChannel(32))
        self._threads = [
            threading.Thread(target=self._version_loop, name="versions", daemon=True),
            threading.Thread(target=self._replica_loop, name="replica", daemon=True),
            threading.Thread(target=self._observe_loop, name="observe", daemon=True),
            threading.Thread(target=self._plan_loop, name="plan", daemon=True),
        ]
        for t in self._threads:
            t.start()
        self._threads.append(self._serve_act())
        self._threads.append(serve_queryable(session, self.keys.health(self.name), self._on_health,
                                             self.stop))
        # what decoding and acting freed, besides the replicas released where they are dropped
        self._threads.append(release_free_memory_every(5.0, self.stop))

    def close(self) -> None:
        """Stop the service's threads and undeclare its queryables and subscriptions (a service
        that is only stopped keeps answering act queries of a thread-safe policy in the callback)."""
        self.stop.set()
        for thread in self._threads:
            queryable = getattr(thread, "_queryable", None)
            if queryable is not None:
                try:
                    queryable.undeclare()
                except Exception:  # noqa: BLE001 - the session may be closing already
                    pass
        for sub in (self._versions, self._transitions):
            try:
                sub.undeclare()
            except Exception:  # noqa: BLE001
                pass

    def _make_policy(self, space):
        """The policy for a declared space: policy_factory(n_actions), or (n_actions, space=...)
        for a factory that takes the space (its settings may follow the declared dims)."""
        import inspect

        try:
            takes_space = "space" in inspect.signature(self.policy_factory).parameters
        except (TypeError, ValueError):  # builtins and the like
            takes_space = False
        n_actions = len(space.actions)
        return self.policy_factory(n_actions, space=space) if takes_space else self.policy_factory(n_actions)

    def _guard(self, policy):
        return _NO_GUARD if getattr(policy, "thread_safe", False) else self._policy_lock

    def _version_loop(self) -> None:
        from classmap.schemas import MapVersion, MessageError, decode

        while not self.stop.is_set():
            try:
                sample = self._versions.recv()
            except Exception:
                return
            try:
                msg = decode(sample.payload, MapVersion)
            except MessageError:
                continue
            self._want_version = max(self._want_version, msg.version)
            self._refresh.set()

    def _replica_loop(self) -> None:
        """Fetch the map's snapshot when a new version is announced (and until the first one)."""
        while not self.stop.is_set():
            if not self._refresh.wait(1.0):
                if self.policy is not None:
                    continue
            self._refresh.clear()
            self._replica_busy = True  # (idle() is False meanwhile: a set_map may take the policy)
            try:
                if not self._replica_step():
                    return
            finally:
                self._replica_busy = False

    def _replica_step(self) -> bool:
        """One refresh of the replica (or of the version alone); False: the service must stop."""
        from classmap.schemas import SnapshotReply
        from classmap.schemas.client import RemoteError, query

        from .common import release_free_memory

        if self.policy is not None and not getattr(self.policy, "uses_map_contexts", True):
            # A policy that learns from the transitions alone needs the version, not a replica:
            # fetching one per version cost tens of MB that grew with the map's contexts.
            version = self._want_version
            if version != self.map_version:
                with self._guard(self.policy):
                    self.policy.set_map_version(version)
                self.map_version = version
            return True
        try:
            # the contexts alone: lookups need no stored points (about half a snapshot)
            snap = query(self.session, self.keys.snapshot + "?part=contexts", None, SnapshotReply,
                         timeout=10.0)
        except RemoteError:  # no space declared yet
            snap = None
        except Exception:  # noqa: BLE001
            log.exception("snapshot fetch failed")
            snap = None
        if snap is None:
            self.stop.wait(0.5)
            self._refresh.set()
            return True
        if self.policy is None:
            self.space = snap.space
            policy = self._make_policy(snap.space)
            if self._restored_state is not None and hasattr(policy, "load_state"):
                try:
                    policy.load_state(self._restored_state)
                except Exception as exc:  # noqa: BLE001 - any failure: refuse, keep the file
                    self.failure = (f"{self.checkpoint_path} does not fit this policy and map ({exc}); "
                                    "refusing to start over it (move it away to start afresh)")
                    log.error("%s", self.failure)
                    self.stop.set()
                    return False
                log.info("restored %s", self.checkpoint_path)
            self.policy = policy
            log.info("policy %s for map %s: %d actions", self.name, self.keys.map, len(snap.space.actions))
        if snap.version != self.map_version or self.policy.map_version == 0:
            cmap = replica_from_reply(snap.snapshot)
            version = snap.version
            del snap  # its bytes are in cmap now
            with self._guard(self.policy):
                self.policy.set_map(cmap)
            del cmap
            self.map_version = version
        else:
            del snap
        release_free_memory()  # the reply and the previous replica (tens of MB) are garbage now
        return True

    def _observe_loop(self) -> None:
        from classmap.schemas import MessageError, TransitionBatch, decode, peek_transition_count

        budget_t = time.monotonic()
        budget = 0.0
        # observing a batch that took c seconds of this thread's CPU is followed by c (1/share - 1)
        # seconds in which batches are skipped: on average it takes at most observe_max_cpu of a core
        resume_at = 0.0
        while not self.stop.is_set():
            try:
                sample = self._transitions.recv()
            except Exception:
                return
            policy = self.policy
            if policy is None:
                continue
            now = time.monotonic()
            budget = min(self.observe_max_rate, budget + (now - budget_t) * self.observe_max_rate)
            budget_t = now
            # A batch past the rate or CPU limit is counted from its msgpack alone, not validated: under
            # heavy ingest most batches are skipped, and validating each (~100 us of the GIL per 256
            # transitions) was time taken from act queries. (The map counts bad batches per sender.)
            peeked = peek_transition_count(sample.payload)
            if peeked is not None and (budget < peeked or now < resume_at):
                self.skipped += peeked
                if budget >= peeked:
                    self.skipped_for_cpu += peeked
                continue
            try:
                batch = decode(sample.payload, TransitionBatch)
                if batch.states.shape[1] != len(self.space.dims) or batch.actions.max() >= policy.n_actions:
                    raise ValueError("batch does not fit the map's space")
            except (MessageError, ValueError):
                self.rejected += 1
                continue
            if budget < batch.n:
                self.skipped += batch.n
                continue
            if now < resume_at:
                self.skipped += batch.n
                self.skipped_for_cpu += batch.n
                continue
            budget -= batch.n
            with self._learning:
                self._learning_busy = True
            cpu0 = time.thread_time()
            try:
                with self._guard(policy):
                    policy.observe(batch.states, batch.actions, batch.next_states, batch.rewards, batch.done)
            except ValueError:
                self.rejected += 1
            finally:
                share = self.observe_max_cpu_for(policy)
                if share < 1:
                    resume_at = time.monotonic() + rest_after(time.thread_time() - cpu0, share)
                with self._learning:
                    self._learning_busy = False
                    self._learned_batches += 1
                    self._learning.notify_all()

    def observe_max_cpu_for(self, policy) -> float:
        """The share of one core observing may take for this policy (see observe_max_cpu)."""
        if self._observe_max_cpu_arg is not None:
            return self._observe_max_cpu_arg
        return 1.0 if getattr(policy, "plans_on_observe", False) else OBSERVE_MAX_CPU

    def _plan_loop(self) -> None:
        last_ckpt = time.monotonic()
        pause = PLAN_EVERY_S
        while not self.stop.wait(pause):
            pause = PLAN_EVERY_S
            policy = self.policy
            if policy is not None and hasattr(policy, "replan"):
                cpu0 = time.thread_time()
                with self._guard(policy):
                    policy.replan()
                # a replan that took c seconds of this thread's CPU is followed by c (1/share - 1)
                # seconds without one: planning takes at most PLAN_MAX_CPU of a core on average
                pause = max(PLAN_EVERY_S, rest_after(time.thread_time() - cpu0, PLAN_MAX_CPU))
            if self.checkpoint_path and time.monotonic() - last_ckpt >= self.checkpoint_every:
                self.write_checkpoint()
                last_ckpt = time.monotonic()

    def write_checkpoint(self) -> None:
        from .common import atomic_write, seal_checkpoint

        policy = self.policy
        if self.checkpoint_path and policy is not None and hasattr(policy, "state_bytes") and not self.failure:
            with self._guard(policy):
                data = policy.state_bytes()
            atomic_write(self.checkpoint_path, seal_checkpoint(POLICY_FILE_FORMAT, data))

    def _on_act(self, query, may_wait: bool = True) -> bytes:
        """The reply to one act query, encoded. ``may_wait``: whether it may wait for the batch a
        policy that plans as it observes is learning (not in zenoh's callback: see ``_serve_act``).
        The request is decoded and validated as `decode` does (`decode_act_request`: the same
        refusals and reasons); the reply is written as `encode(ActReply(...))` would
        (`encode_act_reply`: the same bytes) without a model built and dumped for it."""
        from classmap.schemas import decode_act_request, encode_act_reply

        from .common import query_payload

        states, mode, _ = decode_act_request(query_payload(query))
        policy = self.policy
        if policy is None:
            raise ValueError("the policy has no map yet (no space declared)")
        if states.shape[1] != len(self.space.dims):
            raise ValueError(f"states have {states.shape[1]} dimensions, the map declares "
                             f"{len(self.space.dims)}")
        if may_wait and self.act_max_wait > 0 and getattr(policy, "plans_on_observe", False):
            with self._learning:
                if self._learning_busy:
                    seen = self._learned_batches
                    self.waiting_acts += 1
                    self.act_waits += 1
                    try:
                        self._learning.wait_for(lambda: self._learned_batches > seen or self.stop.is_set(),
                                                timeout=self.act_max_wait)
                    finally:
                        self.waiting_acts -= 1
        with self._guard(policy):
            actions = policy.act(states, mode)
        self.acts += 1
        return encode_act_reply(np.asarray(actions, np.int64), self.map_version,
                                getattr(policy, "name", type(policy).__name__))

    def _answers_inline(self, policy) -> bool:
        """Whether act queries are answered inside zenoh's callback: for a thread-safe policy that
        never waits for a batch (the count policy), a thread hand-off costs more than its act."""
        return getattr(policy, "thread_safe", False) and not getattr(policy, "plans_on_observe", False)

    def _serve_act(self) -> threading.Thread:
        """The act queryable. A thread-safe policy that never waits is answered in zenoh's callback
        (no hand-off: the raw zenoh round trip plus the act itself), and so is any other policy while
        answering needs no waiting (``_answered_if_free``); the rest, and queries before a policy
        exists, go to the act thread, so nothing waits inside a callback."""
        import queue

        pending: queue.SimpleQueue = queue.SimpleQueue()

        def on_query(query):
            if self.stop.is_set():  # a stopped service answers nothing (close() undeclares this queryable)
                return
            policy = self.policy
            if policy is not None and self._answers_inline(policy):
                self._answer_act(query)
            elif policy is None or not self._answered_if_free(policy, query):
                pending.put(query)

        def loop():
            while not self.stop.is_set():
                try:
                    query = pending.get(timeout=0.5)
                except queue.Empty:
                    continue
                self._answer_act(query)

        t = threading.Thread(target=loop, name="act", daemon=True)
        t._queryable = self.session.declare_queryable(self.keys.act, on_query, complete=True)  # kept declared
        t.start()
        return t

    def _answered_if_free(self, policy, query) -> bool:
        """A policy whose acts may have to wait (one that plans as it observes, as the class policy,
        or one that is not thread-safe) answered in zenoh's callback when that needs no waiting: it
        is not learning from a batch (its acts wait for that batch: the act thread does) and, if it is
        not thread-safe, nothing else holds it (its lock taken without blocking). Saves the hand-off
        to the act thread; False (nothing done) otherwise."""
        if getattr(policy, "thread_safe", False):
            # (a thread-safe policy gets here only if it plans as it observes, as the class policy
            # does: its acts wait for the batch being learned, none now)
            if self.act_max_wait > 0 and self._learning_busy:
                return False
            return self._answer_inline(query)
        lock = self._policy_lock
        if not lock.acquire(blocking=False):
            return False
        try:
            if self.act_max_wait > 0 and getattr(policy, "plans_on_observe", False) and self._learning_busy:
                return False
            # (if a batch comes meanwhile, its learning waits for this lock: this act, asked before it
            # began, is answered from the plan before it)
            return self._answer_inline(query)
        finally:
            lock.release()

    def _answer_inline(self, query) -> bool:
        """Answer an act query in zenoh's callback, never waiting (``_answered_if_free`` checked that
        nothing needs waiting for); True."""
        from .common import answer_query

        self.acts_inline += 1  # (counted before the reply leaves: whoever got it sees the count)
        answer_query(query, self.keys.act, lambda q: self._on_act(q, may_wait=False))
        return True

    def _answer_act(self, query) -> None:
        """Reply to one act query: the actions, or an error reply with the reason; never raises."""
        from .common import answer_query

        answer_query(query, self.keys.act, self._on_act)

    def idle(self) -> bool:
        """Whether an act query asked now would be answered without waiting for anything: a policy
        exists, no replica is being fetched or installed, no batch is being learned and, for a
        policy that is not thread-safe, nothing holds it (its lock is free this instant; the plan
        thread takes it a moment every 0.2 s). In the health reply's info as ``idle``."""
        policy = self.policy
        if policy is None or self._replica_busy or self._learning_busy:
            return False
        if getattr(policy, "thread_safe", False):
            return True
        if not self._policy_lock.acquire(blocking=False):
            return False
        self._policy_lock.release()
        return True

    def _on_health(self, query):
        from classmap.schemas import Health

        policy = self.policy
        return Health(service=self.name, ready=policy is not None, pid=os.getpid(),
                      uptime_s=time.monotonic() - self.started,
                      detail="serving" if policy is not None else "waiting for the map",
                      info={"acts": self.acts, "act_waits": self.act_waits, "acts_inline": self.acts_inline,
                            "idle": self.idle(),
                            "map_version": self.map_version,
                            "observed": getattr(policy, "observed", 0), "skipped": self.skipped,
                            "skipped_for_cpu": self.skipped_for_cpu,
                            "rejected": self.rejected})


# GIL switch interval of a serving process (Python's default: 5 ms). An act query's thread waits
# for the GIL up to this long each time it takes it back (after every BLAS call or large ufunc,
# which release it) while the observe or plan thread holds it.
SERVING_SWITCH_INTERVAL_S = 0.0005


def tune_for_serving(switch_interval: float | None = None) -> None:
    """This process serves latency-bound queries on few cores: one BLAS thread (an act's products
    are small; waking BLAS threads on a loaded 2-core machine cost more than the product, and
    threadpoolctl lets only one Python thread change OpenBLAS's count, so a per-call limit in the
    act thread was often a no-op) and a short GIL switch interval."""
    import sys

    import classmap.core.context_map  # noqa: F401 - loads numpy's and scipy's BLAS, so the limit covers both

    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # pragma: no cover - threadpoolctl is a dependency
        pass
    else:
        threadpool_limits(1, user_api="blas")
    sys.setswitchinterval(SERVING_SWITCH_INTERVAL_S if switch_interval is None else switch_interval)


def run(args) -> int:
    from classmap.schemas.client import open_session

    from .common import install_stop_signals

    logging.basicConfig(level=logging.INFO, format="%(asctime)s policy %(levelname)s %(message)s")
    if args.policy == "class":
        from classmap.core.agent import ClassPolicy, params_from_strings, settings_for_dims

        try:
            agent_params = params_from_strings(args.class_param)
            ClassPolicy(2, seed=args.seed, **agent_params)  # bad settings fail now, not at the first batch
        except (TypeError, ValueError) as exc:
            log.error("--class-param: %s", exc)
            return 2

        def factory(n, space=None):
            # Without --class-param, the declared space picks the settings (a robot's pose: see
            # core.agent.settings_for_dims), so `docker compose` and `classmap up` need none.
            params = agent_params if args.class_param or space is None else \
                settings_for_dims([d.name for d in space.dims])
            if params:
                log.info("class agent settings: %s", params)
            return ClassPolicy(n, seed=args.seed, **params)
    elif args.class_param:
        log.error("--class-param is for --policy class")
        return 2
    else:
        try:
            CountPolicy(2, observe_chunk=args.observe_chunk)  # a bad chunk fails now, not at the first batch
        except ValueError as exc:
            log.error("--observe-chunk: %s", exc)
            return 2

        def factory(n):
            return CountPolicy(n, gamma=args.gamma, known_after=args.known_after, buffer_size=args.buffer,
                               seed=args.seed, observe_chunk=args.observe_chunk)
    if args.switch_interval is not None and not 0 < args.switch_interval <= 1:
        log.error("--switch-interval must be in (0, 1] seconds, got %r", args.switch_interval)
        return 2
    tune_for_serving(args.switch_interval)
    session = open_session(args.connect, listen=args.listen)
    try:
        service = PolicyService(
            session, args.map, name=args.name, observe_max_rate=args.observe_max_rate, seed=args.seed,
            checkpoint_dir=args.checkpoint, checkpoint_every=args.checkpoint_every, policy_factory=factory,
            act_max_wait=args.act_max_wait, observe_max_cpu=args.observe_max_cpu)
    except ValueError as exc:  # a checkpoint it must not start over
        log.error("%s", exc)
        session.close()
        return 1
    install_stop_signals(service.stop)
    while not service.stop.wait(0.5):
        pass
    service.write_checkpoint()
    session.close()
    return 1 if service.failure else 0


if __name__ == "__main__":  # `python -m classmap.services.policy_service` is `classmap policy`
    import sys

    from classmap.services.cli import console_main

    console_main(["policy", *sys.argv[1:]])
