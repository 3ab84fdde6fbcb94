"""The services over a real zenoh router: real processes, real signals, 127.0.0.1 only.

Each test module starts its own router on a random free port, so parallel runs
do not collide. Loops are bounded by deadlines; no assertion is about time.
"""
import json
import os
import signal
import subprocess
import sys
import time

import msgpack
import numpy as np
import pytest

from classmap.schemas import (
    ActReply, ActRequest, DimensionSpec, Health, LookupReply, LookupRequest, MapKeys, SpaceDeclaration,
    Stats, TransitionBatch, encode,
)
from classmap.services.up import free_endpoint, service_command
from classmap.sim_worker.client import MapClient, RemoteError, open_session, query
from waiting import wait_until

ENV = "PointMaze_UMaze-v3"  # real MuJoCo through the sim_worker adapter: 4 dims, 8 actions


def worker_space(map_name, sender):
    """The space a worker on ENV declares (the same declaration as the worker process)."""
    from classmap.sim_worker.worker import make_envs

    envs, space = make_envs(ENV, 1, 0)
    envs.close()
    return SpaceDeclaration(map=map_name, sender=sender, dims=[DimensionSpec(**d) for d in space["dims"]],
                            actions=space["actions"])


_STARTED: list = []  # every process a test started; the fixture below kills what is left


@pytest.fixture(autouse=True)
def _no_leftover_workers():
    mark = len(_STARTED)
    yield
    for proc in _STARTED[mark:]:
        if proc.poll() is None and proc.args[2] == "classmap.sim_worker.worker":
            proc.kill()
            proc.wait(10)


def start(kind, *args, log_dir):
    log = open(os.path.join(log_dir, f"{kind}-{len(os.listdir(log_dir))}.log"), "wb")
    proc = subprocess.Popen(service_command(kind, *args), stdout=log, stderr=subprocess.STDOUT,
                            env=dict(os.environ, PYTHONUNBUFFERED="1"), start_new_session=True)
    _STARTED.append(proc)
    return proc


def stop(proc, sig=signal.SIGTERM, timeout=20):
    if proc.poll() is None:
        proc.send_signal(sig)
    try:
        return proc.wait(timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        return proc.wait(5)


def cli(*args, timeout=60):
    """Run a `classmap` subcommand; returns (exit code, stdout)."""
    r = subprocess.run([sys.executable, "-m", "classmap.services.cli", *args], capture_output=True,
                       text=True, timeout=timeout)
    return r.returncode, r.stdout + r.stderr


def status_live(endpoint):
    code, out = cli("status", "--connect", endpoint, "--map", "svc", "--json")
    assert code == 0, out
    body = json.loads(out.strip().splitlines()[-1])
    return set(body["live_workers"]), body


def stats_of(session, keys):
    return query(session, keys.stats, None, Stats, timeout=3.0)


def live(session, keys):
    return sorted(keys.last_chunk(r.ok.key_expr)
                  for r in session.liveliness().get(keys.workers_all, timeout=2.0) if r.ok is not None)


def healthy(session, keys, service):
    try:
        h = query(session, keys.health(service), None, Health, timeout=1.0)
    except RemoteError:
        return False
    return h is not None and h.ready


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    """router + map + policy processes on a free port; yields (endpoint, session, keys, dirs)."""
    logs = str(tmp_path_factory.mktemp("logs"))
    ckpt = str(tmp_path_factory.mktemp("ckpt"))
    endpoint = free_endpoint()
    keys = MapKeys("svc")
    procs = {"router": start("router", "--listen", endpoint, "--map", "svc", log_dir=logs)}
    session = open_session(endpoint)
    wait_until(lambda: healthy(session, keys, "router"), 30, "router")
    procs["map"] = start("map", "--connect", endpoint, "--map", "svc", "--refit-every", "1",
                         "--checkpoint", ckpt, log_dir=logs)
    procs["policy"] = start("policy", "--connect", endpoint, "--map", "svc", "--name", "policy",
                            log_dir=logs)
    wait_until(lambda: healthy(session, keys, "map"), 60, "map service")
    # declare the space the workers will declare, so every test can run on its own
    declarer = MapClient(session, "svc", "fixture", liveliness=False)
    declarer.declare_space(worker_space("svc", "fixture"), timeout=30)
    declarer.close()
    # the policy is ready once it holds the declared map: before that every act is refused (a
    # worker then acts at random), which on a loaded machine can outlast a short test's workers
    wait_until(lambda: healthy(session, keys, "policy"), 60, "the policy service to hold the map")
    yield {"endpoint": endpoint, "session": session, "keys": keys, "logs": logs, "ckpt": ckpt,
           "procs": procs}
    session.close()
    for name in ("policy", "map", "router"):
        stop(procs[name])


def test_bad_messages_are_rejected_and_counted_while_good_ones_flow(cluster):
    session, keys = cluster["session"], cluster["keys"]
    space = worker_space("svc", "probe")
    client = MapClient(session, "svc", "probe", liveliness=False)
    bad_client = MapClient(session, "svc", "vandal", liveliness=False)
    try:
        assert client.declare_space(space, timeout=30).actions == space.actions
        assert client.declare_space(space, timeout=10).actions == space.actions  # again: same space is fine
        other = space.model_copy(update={"actions": ["only"]})
        with pytest.raises(RemoteError, match="different space"):
            client.declare_space(other, timeout=10)
        assert client.wait_for_map(10) and bad_client.wait_for_map(10)
        before = stats_of(session, keys)
        rng = np.random.default_rng(1)
        good = 0
        n = 64
        wrong_dim = TransitionBatch(worker="vandal", seq=0, first_unacked=0, sent_before=0,
                                    states=np.zeros((n, 5)), actions=np.zeros(n, np.int64),
                                    next_states=np.zeros((n, 5)), rewards=np.zeros(n), done=np.zeros(n, bool))
        nan_body = wrong_dim.model_dump()
        nan_body.update(kind="transitions", states=["<f8", [n, 4], np.full((n, 4), np.nan).tobytes()],
                        next_states=["<f8", [n, 4], np.zeros((n, 4)).tobytes()])
        bad_action = wrong_dim.model_copy(update={
            "states": np.zeros((n, 4)), "next_states": np.zeros((n, 4)), "actions": np.full(n, 8)})
        spoofed = wrong_dim.model_copy(update={"worker": "probe", "states": np.zeros((n, 4)),
                                               "next_states": np.zeros((n, 4))})
        damaged = wrong_dim.model_copy(update={"states": np.zeros((n, 4)), "next_states": np.zeros((n, 4)),
                                               "checksum": 12345})
        bad_payloads = [b"\xc1not msgpack", msgpack.packb({"kind": "transitions"}), encode(wrong_dim),
                        msgpack.packb(nan_body, use_bin_type=True), encode(bad_action), encode(spoofed),
                        encode(damaged)]
        for i in range(30):
            rows = 1500 if i == 3 else n  # 1500 rows encode to ~100 KB: sent as several batches
            client.send(rng.normal(size=(rows, 4)), rng.integers(0, 8, rows), rng.normal(size=(rows, 4)),
                        np.zeros(rows), np.zeros(rows, bool))
            good += rows
            if i < len(bad_payloads):
                bad_client.put_raw(bad_payloads[i])
        assert client.flush(20)
        after = wait_until(lambda: (lambda s: s if s.rejected_by_sender.get("vandal", 0) -
                                    before.rejected_by_sender.get("vandal", 0) >= len(bad_payloads) else None)(
            stats_of(session, keys)), 20, "rejections counted")
        assert after.rejected_by_sender["vandal"] - before.rejected_by_sender.get("vandal", 0) == len(bad_payloads)
        probe = after.workers["probe"]
        assert probe.applied_transitions == good == client.sent_transitions
        assert probe.duplicate_batches == 0 and probe.missing_batches == 0
        reasons = " | ".join(after.recent_reject_reasons)
        assert client.sent_batches >= 30 + 2 and client.sent_batches == client.next_seq
        for words in ("not msgpack", "the map declares 4", "NaN or Inf", "out of range", "differs from key",
                      "damaged on the way"):
            assert words in reasons
        # queries with bad input get an error reply, and the service keeps answering
        with pytest.raises(RemoteError, match="dimensions"):
            query(session, keys.lookup, encode(LookupRequest(states=np.zeros((2, 3)))), LookupReply)
        with pytest.raises(RemoteError, match="not msgpack"):
            query(session, keys.lookup, b"\xc1", LookupReply)
        reply = query(session, keys.lookup, encode(LookupRequest(states=np.zeros((3, 4)), worker="probe")),
                      LookupReply)
        assert reply.contexts.shape == (3, 8) and reply.applied_through == client.next_seq - 1
        act = wait_until(lambda: _act(session, keys, np.zeros((5, 4))), 30, "policy answers")
        assert act.actions.shape == (5,) and act.actions.max() < 8
        with pytest.raises(RemoteError, match="dimensions"):
            query(session, keys.act, encode(ActRequest(states=np.zeros((1, 7)))), ActReply)
        # the query CLI against the same service
        ep = cluster["endpoint"]
        code, out = cli("query", "lookup", "--connect", ep, "--map", "svc", "--json",
                        "--states", "[[0, 0, 0, 0], [1, 1, 0, 0]]")
        assert code == 0, out
        body = json.loads(out.strip().splitlines()[-1])
        assert np.asarray(body["contexts"]).shape == (2, 8) and len(body["signatures"]) == 2
        code, out = cli("query", "lookup", "--connect", ep, "--map", "svc", "--states", "[[0, 0]]")
        assert code == 1 and "dimensions" in out
        snap_file = cluster["ckpt"] + "/snap.bin"
        code, out = cli("query", "snapshot", "--connect", ep, "--map", "svc", "--out", snap_file)
        assert code == 0 and os.path.getsize(snap_file) > 0, out
        code, out = cli("query", "stats", "--connect", ep, "--map", "svc", "--json")
        assert code == 0 and json.loads(out.strip().splitlines()[-1])["rejected_by_sender"]["vandal"] >= 6
    finally:
        client.close()
        bad_client.close()


def _act(session, keys, states):
    try:
        return query(session, keys.act, encode(ActRequest(states=states)), ActReply, timeout=2.0)
    except RemoteError:
        return None


def test_duplicates_are_dropped_and_gaps_reported_then_filled(cluster):
    session, keys = cluster["session"], cluster["keys"]
    client = MapClient(session, "svc", "dupes", liveliness=False)
    try:
        assert client.wait_for_map(10)
        n = 16
        mk = lambda seq: encode(TransitionBatch(  # noqa: E731
            worker="dupes", seq=seq, first_unacked=0, sent_before=seq * n, states=np.ones((n, 4)) * seq,
            actions=np.zeros(n, np.int64), next_states=np.ones((n, 4)), rewards=np.zeros(n),
            done=np.zeros(n, bool)))
        for seq in (0, 1, 1, 0, 3, 4, 3):  # duplicates of 0, 1, 3; seq 2 missing
            client.put_raw(mk(seq))
        s = wait_until(lambda: (lambda st: st if "dupes" in st.workers and
                                st.workers["dupes"].received_batches >= 7 else None)(stats_of(session, keys)),
                       20, "dupes ingested")
        w = s.workers["dupes"]
        assert (w.applied_batches, w.duplicate_batches, w.missing_batches, w.acked_through) == (4, 3, 1, 1)
        client.put_raw(mk(2))
        w = wait_until(lambda: (lambda st: st.workers["dupes"] if st.workers["dupes"].applied_batches == 5
                                else None)(stats_of(session, keys)), 20, "gap filled")
        assert (w.missing_batches, w.acked_through, w.applied_transitions) == (0, 4, 5 * n)
    finally:
        client.close()


def test_late_worker_is_used_killed_worker_disappears_sent_equals_received(cluster, tmp_path):
    session, keys, endpoint, logs = cluster["session"], cluster["keys"], cluster["endpoint"], cluster["logs"]

    def worker(name, seed):
        return start("worker", "--connect", endpoint, "--map", "svc", "--env", ENV, "--envs", "2",
                     "--id", name, "--batch", "64", "--seed", str(seed), "--act-timeout", "5",
                     "--summary", str(tmp_path / f"{name}.json"), log_dir=logs)

    def applied(name):
        s = stats_of(session, keys)
        return s.workers[name].applied_transitions if s and name in s.workers else 0

    first = worker("first", 1)
    doomed = worker("doomed", 3)
    wait_until(lambda: applied("first") > 0 and applied("doomed") > 0, 60, "first workers' transitions")
    late = worker("late", 2)
    wait_until(lambda: applied("late") > 0, 60, "the late worker's transitions")
    assert {"first", "late", "doomed"} <= set(live(session, keys))
    assert {"first", "late", "doomed"} <= status_live(endpoint)[0]
    doomed.send_signal(signal.SIGKILL)
    doomed.wait(10)
    wait_until(lambda: "doomed" not in live(session, keys), 20, "the killed worker to vanish")
    shown, body = status_live(endpoint)
    assert "doomed" not in shown and {"first", "late"} <= shown
    assert body["workers"]["doomed"]["live"] is False
    s = stats_of(session, keys)
    assert not s.workers["doomed"].live and s.workers["first"].live and s.workers["late"].live
    # the rest goes on
    a0, b0 = applied("first"), applied("late")
    wait_until(lambda: applied("first") > a0 and applied("late") > b0, 30, "the others to go on")
    assert stop(first, signal.SIGINT) == 0 and stop(late, signal.SIGINT) == 0
    final = stats_of(session, keys)
    for name in ("first", "late"):
        summary = json.loads((tmp_path / f"{name}.json").read_text())
        w = final.workers[name]
        assert summary["all_acked"] and summary["unacked_batches"] == 0
        assert summary["sent_transitions"] == w.applied_transitions == w.sent_transitions > 0
        assert w.duplicate_batches == 0 or summary["resent_batches"] > 0
        assert w.missing_batches == 0
        # the policy answered this worker (it is used, not just heard)
        assert summary["decisions"] > summary["random_decisions"]
    d = final.workers["doomed"]
    assert d.missing_batches == 0 and d.applied_transitions == d.sent_transitions


def test_map_restart_from_checkpoint_loses_nothing(cluster, tmp_path):
    """SIGTERM checkpoints the map; the worker resends what was not acked once it is back."""
    session, keys, endpoint, logs = cluster["session"], cluster["keys"], cluster["endpoint"], cluster["logs"]
    procs = cluster["procs"]
    name = "survivor"
    w = start("worker", "--connect", endpoint, "--map", "svc", "--env", ENV, "--envs", "2", "--id", name,
              "--batch", "32", "--summary", str(tmp_path / "s.json"), log_dir=logs)
    wait_until(lambda: (lambda s: s and name in s.workers and s.workers[name].applied_transitions > 0)(
        stats_of(session, keys)), 60, "survivor transitions")
    assert stop(procs["map"], signal.SIGTERM) == 0
    time.sleep(1.0)  # the worker keeps stepping and buffering while no map is there
    procs["map"] = start("map", "--connect", endpoint, "--map", "svc", "--refit-every", "1",
                         "--checkpoint", cluster["ckpt"], log_dir=logs)
    wait_until(lambda: healthy(session, keys, "map"), 60, "map service back")
    wait_until(lambda: (lambda s: s and s.workers[name].applied_transitions > 0 and
                        s.workers[name].live)(stats_of(session, keys)), 30, "survivor back")
    assert stop(w, signal.SIGINT) == 0
    summary = json.loads((tmp_path / "s.json").read_text())
    final = stats_of(session, keys).workers[name]
    assert summary["sent_transitions"] == final.applied_transitions
    assert final.missing_batches == 0


@pytest.mark.parametrize("as_peer", [False, True], ids=["client", "peer"])
def test_worker_started_before_its_router_waits_and_connects(tmp_path, as_peer):
    logs = str(tmp_path)
    endpoint = free_endpoint()
    keys = MapKeys("early")
    worker = start("worker", "--connect", endpoint, "--map", "early", "--env", ENV, "--envs", "2",
                   "--id", "early-bird", "--batch", "32", "--max-transitions", "256",
                   *(["--listen", "tcp/127.0.0.1:0"] if as_peer else []),
                   "--summary", str(tmp_path / "w.json"), log_dir=logs)
    procs = []
    try:
        time.sleep(2.0)  # the worker is up (imports done or nearly) with no router to talk to
        assert worker.poll() is None
        procs.append(start("router", "--listen", endpoint, "--map", "early", log_dir=logs))
        procs.append(start("map", "--connect", endpoint, "--map", "early", "--refit-in", "off", log_dir=logs))
        assert worker.wait(90) == 0
        summary = json.loads((tmp_path / "w.json").read_text())
        session = open_session(endpoint)
        try:
            s = stats_of(session, keys)
        finally:
            session.close()
        assert summary["sent_transitions"] >= 256
        assert s.workers["early-bird"].applied_transitions == summary["sent_transitions"]
    finally:
        stop(worker, signal.SIGKILL)
        for p in reversed(procs):
            stop(p)


def test_a_listening_policy_answers_peers_directly_even_with_the_router_gone(tmp_path):
    """`classmap policy --listen`: a peer session's act queries take the direct link (what
    `classmap up` runs), so they are still answered after the router is killed, while a
    client's, which all cross the router, are not."""
    logs = str(tmp_path)
    endpoint = free_endpoint()
    keys = MapKeys("direct")
    router = start("router", "--listen", endpoint, "--map", "direct", log_dir=logs)
    session = open_session(endpoint)
    peer = None
    procs = []
    try:
        wait_until(lambda: healthy(session, keys, "router"), 30, "router")
        procs.append(start("map", "--connect", endpoint, "--map", "direct", "--refit-in", "off", log_dir=logs))
        procs.append(start("policy", "--connect", endpoint, "--map", "direct", "--name", "policy",
                           "--policy", "counts", "--listen", "tcp/127.0.0.1:0", log_dir=logs))
        wait_until(lambda: healthy(session, keys, "map"), 60, "map service")
        declarer = MapClient(session, "direct", "fixture", liveliness=False)
        declarer.declare_space(worker_space("direct", "fixture"), timeout=30)
        declarer.close()
        wait_until(lambda: healthy(session, keys, "policy"), 60, "the policy service to hold the map")
        peer = open_session(endpoint, listen="tcp/127.0.0.1:0")  # listening: a peer
        states = np.zeros((3, 4))
        wait_until(lambda: _act(peer, keys, states) is not None, 30, "an act answered to the peer")
        assert _act(session, keys, states) is not None  # and through the router
        stop(router, signal.SIGKILL)
        time.sleep(0.5)
        assert _act(session, keys, states) is None  # the client's only way went with the router
        replies = [_act(peer, keys, states) for _ in range(5)]
        assert all(r is not None and r.actions.shape == (3,) for r in replies)
    finally:
        if peer is not None:
            peer.close()
        session.close()
        stop(router, signal.SIGKILL)
        for p in reversed(procs):
            stop(p)


def test_up_links_policy_and_workers_to_each_other_on_the_routers_host():
    from classmap.services.up import peer_listen

    assert peer_listen("tcp/127.0.0.1:7447") == ["--listen", "tcp/127.0.0.1:0"]
    assert peer_listen("tcp/[::1]:7447") == ["--listen", "tcp/[::1]:0"]
    assert peer_listen("tls/example.org:7447") == []  # an access-controlled router: clients only


def test_a_restarted_worker_with_the_same_id_is_not_taken_for_duplicates(cluster):
    session, keys = cluster["session"], cluster["keys"]
    n = 8
    sent = 0
    for life in range(2):  # the same worker id, two processes' worth of clients, seq from 0 each time
        client = MapClient(session, "svc", "phoenix", liveliness=False)
        try:
            assert client.wait_for_map(10)
            for _ in range(3):
                client.send(np.zeros((n, 4)), np.zeros(n, np.int64), np.ones((n, 4)), np.zeros(n), np.zeros(n, bool))
                sent += n
            assert client.flush(20)
        finally:
            client.close()
    w = stats_of(session, keys).workers["phoenix"]
    assert w.applied_transitions == w.sent_transitions == sent
    assert w.applied_batches == 6 and w.missing_batches == 0


def test_the_policy_replicates_the_maps_contexts_alone(cluster):
    """`snapshot?part=contexts` is the map's contexts without its stored points: a serving copy
    built from it answers lookups like the map; the policy service serves from one."""
    from classmap.core.context_map import ContextMap
    from classmap.schemas import SnapshotReply
    from classmap.services.policy_service import replica_from_reply

    session, keys = cluster["session"], cluster["keys"]
    client = MapClient(session, "svc", "replicated", liveliness=False)
    try:
        assert client.wait_for_map(10)
        rng = np.random.default_rng(7)
        n = 256
        for _ in range(8):  # enough new transitions for a refit
            s = rng.uniform(-1, 1, (n, 4))
            client.send(s, rng.integers(0, 8, n), s + rng.normal(0, 0.05, (n, 4)), np.zeros(n), np.zeros(n, bool))
        assert client.flush(30)
    finally:
        client.close()

    def settled():  # both parts of one map version (a refit may land between two queries)
        st = stats_of(session, keys)
        if st is None or st.version < 1 or st.pending_refit:
            return None
        full = query(session, keys.snapshot, None, SnapshotReply, timeout=10.0)
        part = query(session, keys.snapshot + "?part=contexts", None, SnapshotReply, timeout=10.0)
        return (full, part) if full.version == part.version else None

    full, part = wait_until(settled, 60, "a refitted map")
    assert len(part.snapshot) < len(full.snapshot) and len(part.sample_states) == 0
    served, whole = replica_from_reply(part.snapshot), replica_from_reply(full.snapshot)
    assert served._serving_only and not whole._serving_only
    probe = rng.uniform(-1, 1, (50, 4))
    reply = query(session, keys.lookup, encode(LookupRequest(states=probe)), LookupReply, timeout=10.0)
    if reply.version == part.version:
        np.testing.assert_array_equal(served.lookup(probe).contexts, reply.contexts)
    np.testing.assert_array_equal(served.lookup(probe).contexts, whole.lookup(probe).contexts)
    np.testing.assert_array_equal(served.signature_table(), whole.signature_table())
    with pytest.raises(ValueError, match="serving copy"):
        served.add(probe, np.zeros(50, np.int64), probe, np.zeros(50), np.zeros(50, bool))
    with pytest.raises(RemoteError, match="part must be"):
        query(session, keys.snapshot + "?part=stores", None, SnapshotReply, timeout=10.0)
    with pytest.raises(ValueError, match="contexts export"):
        ContextMap.serving_copy(b"\x00" * 64)
    # the policy took a replica of this map (its act answers: test_late_worker_...)
    def policy_on_a_refitted_map():
        try:
            h = query(session, keys.health("policy"), None, Health, timeout=5.0)
        except RemoteError:
            return None
        return h if h is not None and h.ready and h.info["map_version"] >= 1 else None

    wait_until(policy_on_a_refitted_map, 60, "policy on a refitted map")


def test_checkpoints_and_snapshots_are_built_in_parts_without_extra_copies(tmp_path):
    """seal_checkpoint_parts / pack_map_parts are the same bytes as sealing a packed state,
    with the large values referenced; atomic_write writes the parts."""
    import hashlib

    from classmap.services.common import (
        atomic_write, open_checkpoint, pack_map_parts, release_free_memory, seal_checkpoint,
        seal_checkpoint_parts)

    rng = np.random.default_rng(3)
    for size in (0, 200, 60_000, 3_000_000):
        blob = rng.bytes(size)
        state = {"format": "x/1", "snapshot": blob, "ledgers": {"w": {"contiguous": 3, "above": [5, 7]}},
                 "sample": None, "curve": [[1.0, 2.0, 0.5]]}
        body = msgpack.packb(state, use_bin_type=True)
        parts = pack_map_parts(state)
        assert b"".join(parts) == body
        if size >= 1 << 20:
            assert any(p is blob for p in parts)  # referenced, not copied
        sealed = seal_checkpoint_parts("x/1", parts)
        assert b"".join(sealed) == seal_checkpoint("x/1", body) == msgpack.packb(
            {"format": "x/1", "sha256": hashlib.sha256(body).hexdigest(), "state": body}, use_bin_type=True)
        path = str(tmp_path / f"c{size}.ckpt")
        atomic_write(path, sealed)
        assert msgpack.unpackb(open_checkpoint(path, "x/1"), raw=False)["snapshot"] == blob
    assert release_free_memory() in (True, False)
    assert release_free_memory() is True or not sys.platform.startswith("linux")
