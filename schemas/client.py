"""The zenoh client side of the protocol, as a robot would reuse it.

Imports only `classmap.schemas`, numpy and zenoh (it lives here, not in
`classmap.sim_worker`, whose package imports Gymnasium and MuJoCo: the services,
the benchmarks and a robot need neither; `classmap.sim_worker.client` re-exports it). `MapClient` declares the
space, publishes numbered transition batches (BLOCK + RELIABLE, after a matching
subscriber exists), keeps every batch until the map acknowledges it and resends
the unacknowledged ones after a reconnect or a silence, and asks the policy for
actions with `ConsolidationMode.NONE` gets. Nothing here blocks inside a zenoh
callback: acks and matching events go through FifoChannels to our own thread.
"""
from __future__ import annotations

import json
import os
import threading
import time
from collections import OrderedDict
from typing import Iterable, Sequence

import numpy as np
import zenoh

from classmap.schemas import (
    Ack,
    ActReply,
    ActRequest,
    EpisodeSummary,
    ErrorReply,
    MapKeys,
    MessageError,
    SpaceDeclaration,
    TransitionBatch,
    arrays_checksum,
    check_name,
    decode,
    encode,
)


# Credentials and TLS trust for every session a classmap command opens (the ACL
# router of services/acl.py refuses sessions without them). Environment rather
# than flags: passwords stay out of `ps` and compose files pass them as secrets.
ENV_USER = "CLASSMAP_ZENOH_USER"
ENV_PASSWORD = "CLASSMAP_ZENOH_PASSWORD"
ENV_PASSWORD_FILE = "CLASSMAP_ZENOH_PASSWORD_FILE"
ENV_ROOT_CA = "CLASSMAP_ZENOH_ROOT_CA"


def credentials_from_env(environ=None) -> tuple[str | None, str | None, str | None]:
    """(user, password, tls root CA path) from the CLASSMAP_ZENOH_* variables; ValueError if inconsistent."""
    env = os.environ if environ is None else environ
    user = env.get(ENV_USER) or None
    password = env.get(ENV_PASSWORD) or None
    password_file = env.get(ENV_PASSWORD_FILE) or None
    if password_file:
        if password:
            raise ValueError(f"set {ENV_PASSWORD} or {ENV_PASSWORD_FILE}, not both")
        try:
            with open(password_file) as f:
                password = f.read().strip()
        except OSError as exc:
            raise ValueError(f"{ENV_PASSWORD_FILE}={password_file} cannot be read: {exc}") from None
    if bool(user) != bool(password):
        raise ValueError(f"{ENV_USER} and a password ({ENV_PASSWORD} or {ENV_PASSWORD_FILE}) go together; "
                         f"only {'the user' if user else 'the password'} is set")
    root_ca = env.get(ENV_ROOT_CA) or None
    if root_ca and not os.path.isfile(root_ca):
        raise ValueError(f"{ENV_ROOT_CA}={root_ca} is not a file")
    return user, password, root_ca


def zenoh_config(
    mode: str = "client",
    connect: str | Sequence[str] | None = None,
    listen: str | Sequence[str] | None = None,
    connect_timeout_s: float | None = None,
    user: str | None = None,
    password: str | None = None,
    tls_root_ca: str | None = None,
) -> zenoh.Config:
    """Explicit endpoints, no multicast scouting (it does not cross containers).

    A client waits for its router forever (`connect/timeout_ms = -1`) instead of
    failing when it starts first, and reconnects after a router restart.
    `connect_timeout_s` bounds that wait instead (one-shot tools: query, status).
    `user`/`password` authenticate to an access-controlled router and
    `tls_root_ca` trusts its certificate for tls/ endpoints; for a client left
    without them they come from CLASSMAP_ZENOH_USER, CLASSMAP_ZENOH_PASSWORD (or
    CLASSMAP_ZENOH_PASSWORD_FILE) and CLASSMAP_ZENOH_ROOT_CA.
    """
    if mode in ("client", "peer") and user is None and password is None:
        user, password, env_ca = credentials_from_env()
        tls_root_ca = tls_root_ca or env_ca
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    if connect:
        eps = [connect] if isinstance(connect, str) else list(connect)
        conf.insert_json5("connect/endpoints", json.dumps(eps))
        timeout_ms = -1 if connect_timeout_s is None else int(connect_timeout_s * 1000)
        conf.insert_json5("connect/timeout_ms", str(timeout_ms))
    if listen:
        eps = [listen] if isinstance(listen, str) else list(listen)
        conf.insert_json5("listen/endpoints", json.dumps(eps))
    if user:
        conf.insert_json5("transport/auth/usrpwd", json.dumps({"user": user, "password": password}))
    if tls_root_ca:
        conf.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(os.path.abspath(tls_root_ca)))
    return conf


_zenoh_log_on = False


def _init_zenoh_log() -> None:
    global _zenoh_log_on
    if not _zenoh_log_on:
        zenoh.init_log_from_env_or("error")
        _zenoh_log_on = True


def open_session(connect: str | Sequence[str] | None = None, mode: str | None = None,
                 listen: str | Sequence[str] | None = None,
                 connect_timeout_s: float | None = None) -> zenoh.Session:
    """A zenoh session; raises zenoh.ZError if `connect_timeout_s` passes with no router.

    ``mode`` None: a client, or a peer where ``listen`` is given. A peer with a ``listen`` endpoint: other peers of the same router connect to
    this session directly (the router tells them where), so queries between two peers skip
    the router's two hops (a bare act query on loopback: p50 0.56 -> 0.28 ms on the 2-core
    box, bench/RESULTS_services.md "Session 11"). Such direct links bypass the router's
    access-control rules: keep clients (the default) where the router enforces any. A peer
    opened before its router returns at once and connects when the router comes.

    zenoh's own errors (a link closed because a peer stopped reading, ...) go to
    stderr; RUST_LOG overrides the level.
    """
    _init_zenoh_log()
    if mode is None:
        mode = "client" if not listen else "peer"
    return zenoh.open(zenoh_config(mode=mode, connect=connect, listen=listen,
                                   connect_timeout_s=connect_timeout_s))


class RemoteError(RuntimeError):
    """A service answered a get with an error reply."""


def _first_reply(replies, expected):
    """First reply of a get: decoded message, RemoteError on an error reply, None if none came."""
    for reply in replies:
        if reply.ok is not None:
            return decode(reply.ok.payload, expected)
        err = reply.err
        try:
            reason = decode(err.payload, ErrorReply).reason
        except MessageError:
            reason = err.payload.to_bytes().decode("utf-8", "replace")
            if reason == "Timeout":  # zenoh's own reply when the queryable did not answer in time
                return None
        raise RemoteError(reason)
    return None


def query(session: zenoh.Session, key: str, payload: bytes | None, expected, timeout: float = 5.0):
    """One get with ConsolidationMode.NONE (default consolidation waits for the timeout)."""
    replies = session.get(
        key, payload=payload, timeout=timeout,
        consolidation=zenoh.ConsolidationMode.NONE,
    )
    return _first_reply(replies, expected)


class MapClient:
    """One worker's (or robot's) connection to a shared map.

    Parameters: an open zenoh session, the map name, a worker id, how many
    unacknowledged batches may be outstanding before `send` blocks (back
    pressure instead of loss), and after how many seconds without an ack the
    outstanding batches are resent. Keep workers x max_unacked_batches below
    the map's ingest queue (1024 batches): then a slow map never makes the
    router block (a router blocked for `wait_before_close` closes the link).
    """

    def __init__(self, session: zenoh.Session, map_name: str, worker_id: str, *,
                 max_unacked_batches: int = 64, resend_after_s: float = 5.0,
                 act_timeout_s: float = 2.0, liveliness: bool = True,
                 stop_event: threading.Event | None = None):
        self.session = session
        self.keys = MapKeys(map_name)
        self.worker_id = check_name(worker_id, "worker id")
        self.incarnation = os.urandom(8).hex()  # seq restarts at 0 with every client
        self.max_unacked_batches = int(max_unacked_batches)
        self.resend_after_s = float(resend_after_s)
        self.next_seq = 0
        self.sent_transitions = 0
        self.sent_batches = 0
        self.resent_batches = 0
        self.acked_through = -1
        self.policy_failures = 0
        self._unacked: OrderedDict[int, bytes] = OrderedDict()
        self._cond = threading.Condition()
        self._put_lock = threading.Lock()  # one put at a time on our publisher (send vs resends)
        self._last_progress = time.monotonic()
        self._closed = False
        self._stop = stop_event or threading.Event()  # set it to end blocking waits early
        self._silence_limit = self.resend_after_s
        self._never_put: set[int] = set()  # kept while no map matched: put them once one does

        self._publisher = session.declare_publisher(
            self.keys.transitions(self.worker_id),
            congestion_control=zenoh.CongestionControl.BLOCK,
            reliability=zenoh.Reliability.RELIABLE,
        )
        self._acks = session.declare_subscriber(
            self.keys.acks(self.worker_id), zenoh.handlers.FifoChannel(1024))
        self._matching = self._publisher.declare_matching_listener(zenoh.handlers.FifoChannel(64))
        self._act = session.declare_querier(
            self.keys.act, consolidation=zenoh.ConsolidationMode.NONE, timeout=act_timeout_s)
        self._token = (session.liveliness().declare_token(self.keys.worker_token(self.worker_id))
                       if liveliness else None)
        self._threads = [
            threading.Thread(target=self._ack_loop, name="acks", daemon=True),
            threading.Thread(target=self._matching_loop, name="matching", daemon=True),
        ]
        for t in self._threads:
            t.start()

    # ---------------------------------------------------------- handshake
    def declare_space(self, space: SpaceDeclaration, timeout: float = 60.0,
                      stop: threading.Event | None = None) -> SpaceDeclaration:
        """Declare (or check) the map's space; retries until the map answers or timeout.

        Raises RemoteError if the map holds a different space, TimeoutError if no map answered.
        """
        deadline = time.monotonic() + timeout
        payload = encode(space)
        while True:
            reply = query(self.session, self.keys.declare, payload, SpaceDeclaration,
                          timeout=min(2.0, max(0.1, deadline - time.monotonic())))
            if reply is not None:
                return reply
            if time.monotonic() >= deadline or (stop is not None and stop.is_set()):
                raise TimeoutError(f"no context-map service answered on {self.keys.declare}")
            time.sleep(0.1)

    def wait_for_map(self, timeout: float | None = None) -> bool:
        """Wait until the map's transition subscriber matches our publisher.

        A put right after a subscriber appears is often lost while routes settle.
        """
        deadline = None if timeout is None else time.monotonic() + timeout
        while not self._publisher.matching_status.matching:
            if self._closed or self._stop.is_set() or (
                    deadline is not None and time.monotonic() >= deadline):
                return False
            time.sleep(0.01)
        return True

    # ---------------------------------------------------------- transitions
    # zenoh fragments messages bigger than its 64 KiB batches, and fragments of big
    # messages from several publishers relayed by one router arrived spliced
    # together (bench/transport.py); below this size a batch is never fragmented.
    max_payload_bytes = 48 * 1024

    def send(self, states, actions, next_states, rewards, done,
             episodes: Iterable[EpisodeSummary] = ()) -> int:
        """Publish transitions; returns the seq of the last batch. Raises ValueError (nothing sent) on bad input.

        Rows go out in as many numbered batches as keep each encoded batch under
        `max_payload_bytes` (the episodes ride on the last one). Blocks while
        `max_unacked_batches` batches wait for their ack. With no map subscribed
        a batch is only kept: the matching listener resends it when a map appears
        (a put with no matching subscriber would just vanish).
        """
        arrays = [np.asarray(states), np.asarray(actions), np.asarray(next_states),
                  np.asarray(rewards), np.asarray(done)]
        episodes = list(episodes)
        row_bytes = sum(a[:1].nbytes for a in arrays if a.ndim) or 1
        rows = max(1, (self.max_payload_bytes - 1024) // row_bytes)
        split = arrays[0].ndim > 0 and len(arrays[0]) > rows
        # validates everything before anything is sent (signed only when it is sent whole)
        whole = self._batch(arrays, episodes, seq=self.next_seq, signed=not split)
        if not split:
            return self._publish(whole)
        seq = -1
        for lo in range(0, whole.n, rows):
            last = lo + rows >= whole.n
            seq = self._publish(self._batch([a[lo:lo + rows] for a in arrays],
                                            episodes if last else [], seq=self.next_seq))
        return seq

    def _batch(self, arrays, episodes, seq: int, signed: bool = True) -> TransitionBatch:
        with self._cond:
            first_unacked = next(iter(self._unacked), seq)
            return TransitionBatch(
                worker=self.worker_id, incarnation=self.incarnation, seq=seq, first_unacked=first_unacked,
                sent_before=self.sent_transitions, states=arrays[0], actions=arrays[1],
                next_states=arrays[2], rewards=arrays[3], done=arrays[4], episodes=episodes,
                sent_at=time.time(), checksum=arrays_checksum(*arrays) if signed else None)

    def _publish(self, batch: TransitionBatch) -> int:
        payload = encode(batch)
        seq = batch.seq
        self._wait_for_room()
        with self._cond:
            self._unacked[seq] = payload
            self.next_seq += 1
            self.sent_transitions += batch.n
            self.sent_batches += 1
            if len(self._unacked) == 1:
                self._last_progress = time.monotonic()
        if self._publisher.matching_status.matching:
            with self._put_lock:
                self._publisher.put(payload)
        else:
            with self._cond:
                self._never_put.add(seq)
        return seq

    def put_raw(self, payload: bytes) -> None:
        """Publish bytes as they are on this worker's key (tests of rejection use it)."""
        with self._put_lock:
            self._publisher.put(payload)

    def _wait_for_room(self) -> None:
        with self._cond:
            while (len(self._unacked) >= self.max_unacked_batches and not self._closed
                   and not self._stop.is_set()):
                self._cond.wait(0.1)
                self._resend_if_stale_locked()

    def _resend_if_stale_locked(self) -> None:
        # Silence (no ack progress) is rare: a reconnect shows as a matching change (then all
        # is resent) and a gap as `missing` in an ack. A slow map is silent too, so resend
        # only the newest batch: if the others were lost the map now sees the gap and lists
        # it in its next ack; if they were only queued the copy is a cheap duplicate.
        if self._unacked and time.monotonic() - self._last_progress > self._silence_limit:
            self._resend_locked(only=[next(reversed(self._unacked))])
            self._silence_limit = min(8 * self.resend_after_s, 2 * self._silence_limit)

    def _resend_locked(self, only: Iterable[int] | None = None) -> None:
        seqs = list(self._unacked) if only is None else [s for s in only if s in self._unacked]
        self._last_progress = time.monotonic()
        for s in seqs:
            with self._put_lock:
                self._publisher.put(self._unacked[s])
            if s in self._never_put:
                self._never_put.discard(s)
            else:
                self.resent_batches += 1

    def maintain(self) -> None:
        """Resend outstanding batches if the map has been silent too long (call in your loop)."""
        with self._cond:
            self._resend_if_stale_locked()

    @property
    def unacked(self) -> int:
        with self._cond:
            return len(self._unacked)

    def flush(self, timeout: float = 10.0) -> bool:
        """Wait until every batch is acknowledged (resending when silent); True if all were."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while self._unacked and time.monotonic() < deadline and not self._closed:
                self._cond.wait(0.05)
                self._resend_if_stale_locked()
            return not self._unacked

    def _ack_loop(self) -> None:
        for sample in self._acks:
            try:
                ack = decode(sample.payload, Ack)
            except MessageError:
                continue
            if ack.incarnation != self.incarnation:
                continue  # an ack for an earlier process with our id
            with self._cond:
                if ack.acked_through > self.acked_through:
                    self.acked_through = ack.acked_through
                    self._last_progress = time.monotonic()
                    self._silence_limit = self.resend_after_s
                while self._unacked:
                    s = next(iter(self._unacked))
                    if s > self.acked_through:
                        break
                    del self._unacked[s]
                if ack.missing:
                    self._resend_locked(ack.missing)
                self._cond.notify_all()

    def _matching_loop(self) -> None:
        previous = None  # the first event only reports the state at declaration
        for status in self._matching:
            if status.matching:
                with self._cond:
                    if previous is False:
                        # A map came back (restart, reconnect): what it has not acked may be lost.
                        self._resend_locked()
                    else:
                        self._resend_locked(only=sorted(self._never_put))
                    self._never_put.clear()
            previous = status.matching

    # ---------------------------------------------------------- actions
    def act(self, states, mode: str = "explore") -> np.ndarray | None:
        """Actions for a batch of states from the policy service; None if none answered."""
        req = ActRequest(states=np.asarray(states), mode=mode, worker=self.worker_id)
        try:
            reply = _first_reply(self._act.get(payload=encode(req)), ActReply)
        except (RemoteError, MessageError):
            reply = None
        if reply is None:
            self.policy_failures += 1
            return None
        return np.asarray(reply.actions)

    def close(self) -> None:
        self._closed = True
        with self._cond:
            self._cond.notify_all()
        for obj in (self._token, self._act, self._matching, self._acks, self._publisher):
            if obj is not None:
                try:
                    obj.undeclare()
                except Exception:  # already undeclared by a closing session
                    pass
