"""Faults with real processes and real signals on 127.0.0.1, every wait bounded.

SIGKILL of the map mid-stream, SIGKILL and restart of the router, SIGKILL of a
worker, a stalled (SIGSTOPped) map, and a worker cut off inside a network
namespace. Workers are real `classmap worker` processes stepping MuJoCo; each
writes a summary (what it sent) that the map's per-worker counters must match:
every transition sent is applied exactly once.
"""
import json
import os
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from classmap.schemas import Health, LookupReply, LookupRequest, MapKeys, Stats, encode
from classmap.services.up import free_endpoint, service_command
from classmap.sim_worker.client import RemoteError, open_session, query
from waiting import wait_until

ENV = "PointMaze_UMaze-v3"  # real MuJoCo, 4 dims, 8 actions
MAP = "faults"
KEYS = MapKeys(MAP)


class Procs:
    """The processes one test started; everything left is killed at the end."""

    def __init__(self, log_dir):
        self.log_dir = log_dir
        self.all: list[subprocess.Popen] = []

    def start(self, kind, *args, name=None, prefix=()):
        log = open(os.path.join(self.log_dir, f"{name or kind}-{len(self.all)}.log"), "wb")
        proc = subprocess.Popen([*prefix, *service_command(kind, *args)], stdout=log,
                                stderr=subprocess.STDOUT, env=dict(os.environ, PYTHONUNBUFFERED="1"),
                                start_new_session=True)
        self.all.append(proc)
        return proc

    def cleanup(self):
        for proc in reversed(self.all):
            if proc.poll() is None:
                proc.kill()
                proc.wait(10)


@pytest.fixture
def procs(tmp_path):
    p = Procs(str(tmp_path))
    yield p
    p.cleanup()


def healthy(session, service):
    try:
        h = query(session, KEYS.health(service), None, Health, timeout=1.0)
    except RemoteError:
        return False
    return h is not None


def stats(session):
    try:
        return query(session, KEYS.stats, None, Stats, timeout=3.0)
    except RemoteError:
        return None


def applied(session, worker):
    s = stats(session)
    return s.workers[worker].applied_transitions if s and worker in s.workers else 0


def start_cluster(procs, tmp_path, endpoint=None, checkpoint_every="30"):
    endpoint = endpoint or free_endpoint()
    ckpt = str(tmp_path / "ckpt")
    procs.start("router", "--listen", endpoint, "--map", MAP)
    session = open_session(endpoint)
    wait_until(lambda: healthy(session, "router"), 30, "router")
    map_args = ("--connect", endpoint, "--map", MAP, "--refit-every", "1", "--max-points-per-action", "256",
                "--checkpoint", ckpt, "--checkpoint-every", checkpoint_every)
    procs.start("map", *map_args)
    procs.start("policy", "--connect", endpoint, "--map", MAP, "--name", "pol")
    wait_until(lambda: healthy(session, "map"), 60, "map")
    return endpoint, session, map_args


def start_worker(procs, endpoint, name, tmp_path, batch=32, prefix=()):
    return procs.start("worker", "--connect", endpoint, "--map", MAP, "--env", ENV, "--envs", "2",
                       "--id", name, "--batch", str(batch), "--seed", "1",
                       "--summary", str(tmp_path / f"{name}.json"), name=name, prefix=prefix)


def finish_worker(proc, tmp_path, name, signalled=False):
    """SIGINT the worker (once: a second one racing its exit would kill the interpreter
    after Python restored the default handler); it flushes and writes what it sent."""
    if not signalled and proc.poll() is None:
        proc.send_signal(signal.SIGINT)
    assert proc.wait(60) == 0, f"{name} did not end with every batch acknowledged"
    return json.loads((tmp_path / f"{name}.json").read_text())


def assert_exactly_once(session, summaries):
    final = wait_until(lambda: (lambda s: s if s and all(
        w in s.workers and s.workers[w].applied_transitions >= summ["sent_transitions"]
        for w, summ in summaries.items()) else None)(stats(session)), 30, "everything applied")
    for w, summ in summaries.items():
        led = final.workers[w]
        assert summ["sent_transitions"] > 0
        assert led.applied_transitions == summ["sent_transitions"], (w, led, summ)
        assert led.missing_batches == 0 and led.rejected == 0, (w, led)
    return final


def test_sigkill_of_the_map_mid_stream_restores_contexts_and_applies_everything_once(procs, tmp_path):
    endpoint, session, map_args = start_cluster(procs, tmp_path, checkpoint_every="2")
    w = start_worker(procs, endpoint, "w-kill-map", tmp_path)
    wait_until(lambda: (lambda s: s and s.n_contexts > 0 and s.workers.get("w-kill-map")
                        and s.workers["w-kill-map"].applied_transitions > 1500)(stats(session)),
               90, "contexts and a stream")
    time.sleep(2.5)  # past one periodic checkpoint, then more is applied and acked after it
    before = stats(session)
    procs.all[1].send_signal(signal.SIGKILL)  # the map
    procs.all[1].wait(10)
    time.sleep(1.0)  # the worker goes on stepping, holding what is not acknowledged
    # a refit's snapshot hand-over (a temporary file) does not outlive the killed map
    import glob
    import tempfile

    assert glob.glob(os.path.join(tempfile.gettempdir(), f"classmap-{MAP}-refit-*")) == []
    procs.start("map", *map_args)
    restored = wait_until(lambda: stats(session), 60, "map back")
    assert restored.n_contexts > 0 and restored.transitions_applied > 0  # from the checkpoint
    reply = query(session, KEYS.lookup, encode(LookupRequest(states=np.zeros((2, 4)))), LookupReply)
    assert reply.contexts.shape == (2, 8)
    assert before.transitions_applied > 0
    wait_until(lambda: applied(session, "w-kill-map") > before.workers["w-kill-map"].applied_transitions,
               60, "the stream resumes")
    summary = finish_worker(w, tmp_path, "w-kill-map")
    assert_exactly_once(session, {"w-kill-map": summary})
    session.close()


def test_router_sigkill_and_restart_everyone_reconnects_nothing_lost(procs, tmp_path):
    endpoint, session, _ = start_cluster(procs, tmp_path)
    w = start_worker(procs, endpoint, "w-router", tmp_path)
    wait_until(lambda: applied(session, "w-router") > 300, 90, "a stream")
    session.close()
    router = procs.all[0]
    router.send_signal(signal.SIGKILL)
    router.wait(10)
    time.sleep(1.5)  # everyone is cut off; the worker buffers
    procs.start("router", "--listen", endpoint, "--map", MAP)
    session = open_session(endpoint)
    wait_until(lambda: healthy(session, "map") and healthy(session, "pol"), 60, "services reconnected")
    mark = applied(session, "w-router")
    wait_until(lambda: applied(session, "w-router") > mark + 300, 60, "the worker streams again")
    summary = finish_worker(w, tmp_path, "w-router")
    assert_exactly_once(session, {"w-router": summary})
    for proc in procs.all[1:3]:
        assert proc.poll() is None  # the map and the policy survived the router's death
    session.close()


def _status(endpoint):
    r = subprocess.run([sys.executable, "-m", "classmap.services.cli", "status", "--connect", endpoint,
                        "--map", MAP, "--json"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stdout + r.stderr
    return json.loads(r.stdout.strip().splitlines()[-1])


def test_sigkill_of_a_worker_is_noticed_only_by_status(procs, tmp_path):
    endpoint, session, _ = start_cluster(procs, tmp_path)
    keep = start_worker(procs, endpoint, "w-keep", tmp_path)
    doomed = start_worker(procs, endpoint, "w-doomed", tmp_path)
    wait_until(lambda: applied(session, "w-keep") > 200 and applied(session, "w-doomed") > 200, 90, "streams")
    assert {"w-keep", "w-doomed"} <= set(_status(endpoint)["live_workers"])
    doomed.send_signal(signal.SIGKILL)
    doomed.wait(10)
    body = wait_until(lambda: (lambda b: b if "w-doomed" not in b["live_workers"] else None)(_status(endpoint)),
                      30, "status shows the worker gone")
    assert "w-keep" in body["live_workers"] and body["workers"]["w-doomed"]["live"] is False
    mark = applied(session, "w-keep")
    wait_until(lambda: applied(session, "w-keep") > mark + 200, 60, "the other worker goes on")
    summary = finish_worker(keep, tmp_path, "w-keep")
    final = assert_exactly_once(session, {"w-keep": summary})
    assert final.rejected_total == 0
    for proc in procs.all[:3]:
        assert proc.poll() is None
    session.close()


def test_a_stalled_map_holds_workers_back_and_nothing_is_dropped(procs, tmp_path):
    endpoint, session, _ = start_cluster(procs, tmp_path)
    batch, window = 8, 64  # the client's default window of unacknowledged batches
    names = ["w-slow-a", "w-slow-b"]
    workers = {n: start_worker(procs, endpoint, n, tmp_path, batch=batch) for n in names}
    wait_until(lambda: all(applied(session, n) > 100 for n in names), 90, "streams")
    before = stats(session)
    the_map = procs.all[1]
    the_map.send_signal(signal.SIGSTOP)  # a map that does not keep up at all
    try:
        time.sleep(5.0)  # unthrottled, a worker would send thousands of transitions meanwhile
        for proc in workers.values():
            proc.send_signal(signal.SIGINT)  # end while the map is stalled; they flush on resume
        time.sleep(1.0)
    finally:
        the_map.send_signal(signal.SIGCONT)
    summaries = {n: finish_worker(p, tmp_path, n, signalled=True) for n, p in workers.items()}
    for n in names:
        # What a worker sent during the stall is bounded by its window (+ the last partial batch
        # and what the map acked between our stats query and the SIGSTOP: a few groups).
        sent_during = summaries[n]["sent_transitions"] - before.workers[n].applied_transitions
        assert sent_during <= (window + 1 + 16) * batch, (n, sent_during)
    assert_exactly_once(session, summaries)
    session.close()


NETNS = "classmap-faults"


def _netns_available():
    if shutil.which("ip") is None:
        return "no `ip` command"
    r = subprocess.run(["ip", "netns", "add", NETNS + "-probe"], capture_output=True, text=True)
    if r.returncode != 0:
        return f"`ip netns add` not permitted here: {r.stderr.strip()}"
    subprocess.run(["ip", "netns", "del", NETNS + "-probe"], capture_output=True)
    return None


# A relay run inside the namespace: its own loopback 127.0.0.1:PORT -> the router's unix socket.
# Everything stays on loopback; the namespace's `lo` going down is the cut.
RELAY = r"""
import socket, sys, threading
port, path = int(sys.argv[1]), sys.argv[2]
srv = socket.socket(); srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
srv.bind(("127.0.0.1", port)); srv.listen(16)
print("relay ready", flush=True)
def pump(a, b):
    try:
        while True:
            data = a.recv(65536)
            if not data:
                break
            b.sendall(data)
    except OSError:
        pass
    for s in (a, b):
        try:
            s.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass
while True:
    c, _ = srv.accept()
    u = socket.socket(socket.AF_UNIX); u.connect(path)
    threading.Thread(target=pump, args=(c, u), daemon=True).start()
    threading.Thread(target=pump, args=(u, c), daemon=True).start()
"""


def test_a_worker_cut_off_in_a_network_namespace_reconnects_and_loses_nothing(procs, tmp_path):
    reason = _netns_available()
    if reason:
        pytest.skip(reason)
    ns = f"{NETNS}-{os.getpid()}"
    sock = f"/tmp/classmap-faults-{os.getpid()}.sock"
    subprocess.run(["ip", "netns", "add", ns], check=True)
    try:
        subprocess.run(["ip", "netns", "exec", ns, "ip", "link", "set", "lo", "up"], check=True)
        endpoint = free_endpoint()
        procs.start("router", "--listen", endpoint, "--listen", f"unixsock-stream/{sock}", "--map", MAP)
        session = open_session(endpoint)
        wait_until(lambda: healthy(session, "router"), 30, "router")
        procs.start("map", "--connect", endpoint, "--map", MAP, "--refit-every", "1",
                    "--max-points-per-action", "256")
        procs.start("policy", "--connect", endpoint, "--map", MAP, "--name", "pol")
        wait_until(lambda: healthy(session, "map"), 60, "map")
        inner = 17447
        relay_log = open(tmp_path / "relay.log", "wb")
        relay = subprocess.Popen(["ip", "netns", "exec", ns, sys.executable, "-c", RELAY, str(inner), sock],
                                 stdout=relay_log, stderr=subprocess.STDOUT, start_new_session=True)
        procs.all.append(relay)
        wait_until(lambda: b"relay ready" in (tmp_path / "relay.log").read_bytes(), 30, "relay")
        name = "w-netns"
        w = start_worker(procs, f"tcp/127.0.0.1:{inner}", name, tmp_path, prefix=("ip", "netns", "exec", ns))
        wait_until(lambda: applied(session, name) > 200, 90, "the namespaced worker streams")
        subprocess.run(["ip", "netns", "exec", ns, "ip", "link", "set", "lo", "down"], check=True)  # the cut
        try:
            # The router notices at lease expiry (10 s by default) and the token vanishes.
            wait_until(lambda: name not in _status(endpoint)["live_workers"], 40, "the cut worker to vanish")
            assert w.poll() is None  # the worker waits, holding what is not acknowledged
        finally:
            subprocess.run(["ip", "netns", "exec", ns, "ip", "link", "set", "lo", "up"], check=True)
        wait_until(lambda: name in _status(endpoint)["live_workers"], 60, "the worker to reconnect")
        mark = applied(session, name)
        wait_until(lambda: applied(session, name) > mark + 100, 60, "the stream resumes")
        summary = finish_worker(w, tmp_path, name)
        assert_exactly_once(session, {name: summary})
        session.close()
    finally:
        procs.cleanup()
        subprocess.run(["ip", "netns", "del", ns], capture_output=True)
        if os.path.exists(sock):
            os.unlink(sock)


def test_a_corrupt_or_foreign_checkpoint_is_refused_and_left_as_it_was(procs, tmp_path):
    import hashlib

    import msgpack

    from classmap.services.map_service import CHECKPOINT_FORMAT

    endpoint = free_endpoint()
    procs.start("router", "--listen", endpoint, "--map", MAP)
    ckpt = tmp_path / "ckpt"
    ckpt.mkdir()
    path = ckpt / f"{MAP}.map.ckpt"
    body = msgpack.packb({"format": CHECKPOINT_FORMAT}, use_bin_type=True)
    cases = {
        "not a readable checkpoint": b"\xc1 this is not msgpack",
        "checksum mismatch": msgpack.packb({"format": CHECKPOINT_FORMAT, "sha256": hashlib.sha256(b"x").hexdigest(),
                                            "state": body}, use_bin_type=True),
        "is not a classmap-map-service": msgpack.packb({"format": "someone-else/3"}, use_bin_type=True),
    }
    for words, data in cases.items():
        path.write_bytes(data)
        proc = procs.start("map", "--connect", endpoint, "--map", MAP, "--checkpoint", str(ckpt), name="bad-map")
        assert proc.wait(60) != 0, words
        logs = b"".join(open(os.path.join(procs.log_dir, f), "rb").read()
                        for f in os.listdir(procs.log_dir) if f.startswith("bad-map"))
        assert words.encode() in logs, (words, logs[-600:])
        assert path.read_bytes() == data  # never overwritten
        for f in os.listdir(procs.log_dir):
            if f.startswith("bad-map"):
                os.unlink(os.path.join(procs.log_dir, f))
    # the policy service refuses its own corrupt or foreign checkpoints the same way
    from classmap.services.common import seal_checkpoint
    from classmap.services.policy_service import POLICY_FILE_FORMAT

    pol_path = ckpt / f"{MAP}.pol.policy.ckpt"
    sealed = seal_checkpoint(POLICY_FILE_FORMAT, b"state")
    cases = {
        "not a readable checkpoint": b"\xc1 garbage",
        "checksum mismatch": sealed.replace(b"state", b"stat3"),
        "is not a classmap-policy-service/1 checkpoint": seal_checkpoint("classmap-count-policy/0", b"x"),
    }
    for words, data in cases.items():
        pol_path.write_bytes(data)
        proc = procs.start("policy", "--connect", endpoint, "--map", MAP, "--name", "pol",
                           "--checkpoint", str(ckpt), name="bad-policy")
        assert proc.wait(60) == 1, words
        logs = b"".join(open(os.path.join(procs.log_dir, f), "rb").read()
                        for f in os.listdir(procs.log_dir) if f.startswith("bad-policy"))
        assert words.encode() in logs and b"Traceback" not in logs, (words, logs[-600:])
        assert pol_path.read_bytes() == data
        for f in os.listdir(procs.log_dir):
            if f.startswith("bad-policy"):
                os.unlink(os.path.join(procs.log_dir, f))
