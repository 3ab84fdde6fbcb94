"""The map service's store processes (StoreProcesses as ContextMap flush workers): the stores absorb in
child processes and come back the same bit for bit as when add() absorbs them itself; refits,
snapshots, restores and stats in between; a child that dies is an error, not a silent loss."""
import os
import signal
import time

import numpy as np
import pytest

from classmap.core.context_map import ContextMap
from classmap.services.map_service import StoreProcesses
from test_context_map_flush_threads import space, stream


def fill(cm, data, batch, lo=0, hi=None):
    s, a, s2, r, d = data
    hi = len(s) if hi is None else hi
    for start in range(lo, hi, batch):
        sl = slice(start, min(start + batch, hi))
        cm.add(s[sl], a[sl], s2[sl], r[sl], d[sl])


@pytest.mark.parametrize("k", [1, 2])
def test_stores_in_processes_are_the_same_bit_for_bit(k):
    data = stream(9000)
    inline = ContextMap(space(), max_points_per_action=96, refit_every=None, flush_size=40)
    remote = ContextMap(space(), max_points_per_action=96, refit_every=None, flush_size=40)
    workers = StoreProcesses(k)
    remote.set_flush_workers(workers)
    try:
        fill(inline, data, 250, 0, 4000)
        fill(remote, data, 250, 0, 4000)
        # stats from the processes' summaries, without taking the stores back
        st_inline, st_remote = inline.stats(), remote.stats()
        st_inline.pop("memory_bytes"), st_remote.pop("memory_bytes")
        assert st_remote == st_inline
        assert remote._store_list.count(None) >= 1  # (stores held by the processes only)
        # a snapshot takes every store back: the same bytes
        assert remote.snapshot() == inline.snapshot()
        # a refit changes our copies (pop_changed): they are pushed before the next adds there
        assert inline.refit() and remote.refit()
        fill(inline, data, 250, 4000)
        fill(remote, data, 250, 4000)
        assert remote.snapshot() == inline.snapshot()
        exported = remote.export_contexts()
        assert exported == inline.export_contexts()
    finally:
        remote.close()
    assert remote.flush_workers is None
    assert all(not p.is_alive() for p in workers._procs)
    assert remote.snapshot() == inline.snapshot()


def test_a_restored_map_gets_its_stores_into_new_processes():
    data = stream(5000)
    inline = ContextMap(space(), max_points_per_action=64, refit_every=None, flush_size=32)
    fill(inline, data, 200, 0, 2500)
    restored = ContextMap.restore(inline.snapshot())
    restored.set_flush_workers(StoreProcesses(2))
    try:
        fill(inline, data, 200, 2500)
        fill(restored, data, 200, 2500)
        assert restored.snapshot() == inline.snapshot()
    finally:
        restored.close()


def test_a_store_process_that_dies_is_an_error():
    data = stream(2000)
    cm = ContextMap(space(), max_points_per_action=64, refit_every=None, flush_size=32)
    workers = StoreProcesses(1)
    cm.set_flush_workers(workers)
    try:
        fill(cm, data, 200, 0, 1000)
        cm.wait_for_flushes()
        os.kill(workers.pids[0], signal.SIGKILL)
        workers._procs[0].join(10)
        with pytest.raises(RuntimeError, match="store process"):
            fill(cm, data, 200, 1000)
            cm.snapshot()
    finally:
        workers._conns[0].close()


def _store_children(pid):
    """pids of the map process's store processes (named classmap-store)."""
    found = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat") as f:
                ppid = int(f.read().rsplit(")", 1)[1].split()[1])
            with open(f"/proc/{entry}/comm") as f:
                comm = f.read().strip()
        except OSError:
            continue
        if ppid == pid and comm == "classmap-store":
            found.append(int(entry))
    return found


@pytest.mark.skipif(not os.path.isdir("/proc"), reason="finds the store processes in /proc")
def test_a_killed_store_process_stops_the_map_and_a_restart_loses_nothing(tmp_path):
    """The map cannot go on without a store: it stops by itself (exit status 1) without writing a
    checkpoint over the last one; restarted on the same folder it replays its write-ahead log, and
    the worker resends what was not acknowledged: every transition sent is applied once."""
    from classmap.schemas import MapKeys
    from classmap.services.up import free_endpoint
    from classmap.sim_worker.client import MapClient, open_session
    from test_services import healthy, start, stats_of, stop, worker_space
    from waiting import wait_until

    logs, ckpt = str(tmp_path / "logs"), str(tmp_path / "ckpt")
    os.makedirs(logs)
    endpoint = free_endpoint()
    keys = MapKeys("sp")
    router = start("router", "--listen", endpoint, log_dir=logs)
    session = open_session(endpoint)
    map_args = ("--connect", endpoint, "--map", "sp", "--checkpoint", ckpt, "--flush-in", "process",
                "--flush-workers", "2", "--refit-in", "off")
    mp = start("map", *map_args, log_dir=logs)
    client = None
    try:
        wait_until(lambda: healthy(session, keys, "map"), 60, "map service")
        client = MapClient(session, "sp", "w", liveliness=False)
        client.declare_space(worker_space("sp", "w"), timeout=30)
        rng = np.random.default_rng(0)

        def send(k):
            for _ in range(k):
                s = rng.uniform(-1, 1, (256, 4))
                client.send(s, rng.integers(0, 8, 256), s + 0.01, np.zeros(256), np.zeros(256, bool))

        send(20)  # 5,120 transitions: every action's buffer flushed to its store process at least once
        assert client.flush(60)
        # (spawned: each names itself once it has imported what it needs)
        wait_until(lambda: len(_store_children(mp.pid)) == 2, 60, "the map's two store processes")
        stores = _store_children(mp.pid)
        os.kill(stores[0], signal.SIGKILL)
        send(20)  # the next flush to the dead process stops ingest
        wait_until(lambda: mp.poll() is not None, 60, "the map stopping by itself")
        assert mp.returncode == 1
        mp = start("map", *map_args, log_dir=logs)
        wait_until(lambda: healthy(session, keys, "map"), 60, "map service back")
        assert client.flush(120)  # unacknowledged batches resent
        final = stats_of(session, keys).workers["w"]
        assert final.applied_transitions == client.sent_transitions == 40 * 256
        assert final.missing_batches == 0
    finally:
        if client is not None:
            client.close()
        session.close()
        stop(mp)
        stop(router)
