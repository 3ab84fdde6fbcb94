"""Access control on a real router process (127.0.0.1): authentication and ACL rules.

The router runs `classmap router --config` with the configuration from
`classmap.services.acl`; the map service runs in-process on an authenticated
session (the same MapService the `classmap map` process runs), workers are
MapClients on their own authenticated sessions.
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
import zenoh

from classmap.schemas import (
    DimensionSpec, ErrorReply, Health, MapKeys, SpaceDeclaration, Stats, TransitionBatch, decode, encode,
)
from classmap.services.acl import open_authenticated_session, read_users, router_config
from classmap.services.map_service import MapService
from classmap.services.up import free_endpoint, service_command
from classmap.sim_worker.client import MapClient, query
from waiting import wait_until as _wait

MAP = "guarded"
KEYS = MapKeys(MAP)
USERS = [("map", "m-secret", "map"), ("pol", "p-secret", "policy"), ("w1", "w1-secret", "worker"),
         ("w2", "w2-secret", "worker"), ("obs", "o-secret", "observer")]
PW = {n: p for n, p, _ in USERS}
D, A = 3, 4
SPACE = SpaceDeclaration(map=MAP, sender="w1", actions=[f"a{i}" for i in range(A)],
                         dims=[DimensionSpec(name=f"x{i}", resolution=0.1) for i in range(D)])


def _start_router(tmp_path, endpoint, **tls):
    conf = router_config(MAP, USERS, str(tmp_path / "users.dict"), **tls)
    path = tmp_path / "router.json5"
    path.write_text(json.dumps(conf))
    log = open(tmp_path / "router.log", "wb")
    proc = subprocess.Popen(service_command("router", "--config", str(path), "--listen", endpoint, "--map", MAP),
                            stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    return proc


def _session(endpoint, user, **kw):
    return open_authenticated_session(endpoint, user, PW[user], connect_timeout_s=10, **kw)


def _router_up(endpoint, **kw):
    def probe():
        try:
            s = _session(endpoint, "obs", **kw)
        except Exception:
            return False
        try:
            return query(s, KEYS.health("router"), None, Health, timeout=1.0) is not None
        finally:
            s.close()
    return _wait(probe, 30, "router")


def _stop(proc):
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(15)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)


def _plain_config(endpoint, user=None, password=None):
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("connect/timeout_ms", "3000")
    if user:
        conf.insert_json5("transport/auth/usrpwd", json.dumps({"user": user, "password": password}))
    return conf


def test_config_refuses_bad_users(tmp_path):
    with pytest.raises(ValueError, match="role"):
        router_config(MAP, [("map", "x", "map"), ("w", "x", "king")], str(tmp_path / "d"))
    with pytest.raises(ValueError, match="exactly one map"):
        router_config(MAP, [("w", "x", "worker")], str(tmp_path / "d"))
    with pytest.raises(ValueError, match="user name"):
        router_config(MAP, [("map", "x", "map"), ("bad/name", "x", "worker")], str(tmp_path / "d"))
    with pytest.raises(ValueError, match="both"):
        router_config(MAP, USERS, str(tmp_path / "d"), tls_certificate="c.pem")
    (tmp_path / "u.txt").write_text("# comment\nmap:pw:map\nw1:pw\n")
    with pytest.raises(ValueError, match="name:password:role"):
        read_users(str(tmp_path / "u.txt"))


def _all_replies(session, key, timeout=2.0):
    return list(session.get(key, timeout=timeout, consolidation=zenoh.ConsolidationMode.NONE))


def test_strangers_are_refused_and_workers_are_confined_to_their_own_keys(tmp_path):
    endpoint = free_endpoint()
    router = _start_router(tmp_path, endpoint)
    sessions, clients, service = [], [], None
    try:
        _router_up(endpoint)
        # No credentials, or a wrong password: the router refuses the session.
        for conf in (_plain_config(endpoint), _plain_config(endpoint, "w1", "wrong"),
                     _plain_config(endpoint, "nobody", "x")):
            with pytest.raises(Exception):
                zenoh.open(conf).close()
        s_map, s_w1, s_w2, s_obs = (_session(endpoint, u) for u in ("map", "w1", "w2", "obs"))
        sessions += [s_map, s_w1, s_w2, s_obs]
        service = MapService(s_map, MAP, refit_in="off")
        w1 = MapClient(s_w1, MAP, "w1", liveliness=True)
        w2 = MapClient(s_w2, MAP, "w2", liveliness=True)
        clients += [w1, w2]
        assert w1.declare_space(SPACE, timeout=30).actions == SPACE.actions
        assert w1.wait_for_map(15) and w2.wait_for_map(15)
        rng = np.random.default_rng(0)
        n = 16

        def batch():
            return (rng.normal(size=(n, D)), rng.integers(0, A, n), rng.normal(size=(n, D)),
                    np.zeros(n), np.zeros(n, bool))

        # w2 publishes under w1's key: a whole stream the map would take for a new w1 process.
        intruder = s_w2.declare_publisher(KEYS.transitions("w1"), congestion_control=zenoh.CongestionControl.BLOCK,
                                          reliability=zenoh.Reliability.RELIABLE)
        for seq in range(20):
            s, a, s2, r, d = batch()
            intruder.put(encode(TransitionBatch(worker="w1", incarnation="intruder", seq=seq, first_unacked=0,
                                                sent_before=seq * n, states=s, actions=a, next_states=s2,
                                                rewards=r, done=d)))
            w1.send(*batch())
            w2.send(*batch())
        # w2 also tries to serve the map's stats queryable.
        fake = s_w2.declare_queryable(KEYS.stats, lambda q: q.reply(KEYS.stats, encode(ErrorReply(reason="fake"))))
        assert w1.flush(30) and w2.flush(30)
        time.sleep(1.0)  # let anything the router let through arrive
        replies = _all_replies(s_obs, KEYS.stats)
        assert replies, "the observer got no stats"
        stats = [decode(r.ok.payload, Stats) for r in replies if r.ok is not None]
        assert len(stats) == len(replies) == 1, "a reply came from somewhere other than the map"
        st_ = stats[0]
        assert st_.workers["w1"].applied_transitions == w1.sent_transitions == 20 * n
        assert st_.workers["w2"].applied_transitions == w2.sent_transitions == 20 * n
        assert st_.workers["w1"].received_batches == 20 and st_.workers["w1"].duplicate_batches == 0
        assert st_.transitions_applied == 40 * n and st_.rejected_total == 0
        assert service.ledgers["w1"].incarnation == w1.incarnation  # never switched to the intruder's
        # A worker cannot read the map's stats (observers can), nor declare the map's lookup.
        assert not [r for r in _all_replies(s_w1, KEYS.stats) if r.ok is not None]
        # The command line authenticates from the environment (CLASSMAP_ZENOH_USER/PASSWORD).
        argv = [sys.executable, "-m", "classmap.services.query", "stats", "--connect", endpoint, "--map", MAP,
                "--json", "--timeout", "10"]
        base = {k: v for k, v in os.environ.items() if not k.startswith("CLASSMAP_ZENOH_")}
        ok = subprocess.run(argv, env=dict(base, CLASSMAP_ZENOH_USER="obs", CLASSMAP_ZENOH_PASSWORD=PW["obs"]),
                            capture_output=True, text=True, timeout=60)
        assert ok.returncode == 0 and '"transitions_applied": %d' % (40 * n) in ok.stdout, ok.stdout + ok.stderr
        pw_file = tmp_path / "obs.password"
        pw_file.write_text(PW["obs"] + "\n")
        ok = subprocess.run(argv, env=dict(base, CLASSMAP_ZENOH_USER="obs", CLASSMAP_ZENOH_PASSWORD_FILE=str(pw_file)),
                            capture_output=True, text=True, timeout=60)
        assert ok.returncode == 0, ok.stdout + ok.stderr
        for env in (base, dict(base, CLASSMAP_ZENOH_USER="obs", CLASSMAP_ZENOH_PASSWORD="wrong")):
            refused = subprocess.run(argv, env=env, capture_output=True, text=True, timeout=60)
            assert refused.returncode != 0
        half = subprocess.run(argv, env=dict(base, CLASSMAP_ZENOH_USER="obs"), capture_output=True, text=True,
                              timeout=60)
        assert half.returncode != 0 and "go together" in half.stdout + half.stderr
        fake.undeclare()
        intruder.undeclare()
    finally:
        for c in clients:
            c.close()
        if service is not None:
            service.close()
        for s in sessions:
            s.close()
        _stop(router)


@pytest.mark.skipif(shutil.which("openssl") is None, reason="no openssl to make a test certificate")
def test_tls_can_be_switched_on(tmp_path):
    # A test CA and a server certificate it signs (rustls refuses a CA used as the server's own).
    ca, ca_key, cert, key = (tmp_path / n for n in ("ca.pem", "ca.key", "cert.pem", "key.pem"))
    csr, ext = tmp_path / "req.csr", tmp_path / "ext.cnf"
    ext.write_text("subjectAltName=DNS:localhost,IP:127.0.0.1\nbasicConstraints=CA:FALSE\n")
    for argv in (["req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "1", "-subj", "/CN=classmap-test-ca",
                  "-keyout", ca_key, "-out", ca],
                 ["req", "-newkey", "rsa:2048", "-nodes", "-subj", "/CN=localhost", "-keyout", key, "-out", csr],
                 ["x509", "-req", "-in", csr, "-CA", ca, "-CAkey", ca_key, "-CAcreateserial", "-days", "1",
                  "-extfile", ext, "-out", cert]):
        subprocess.run(["openssl", *map(str, argv)], check=True, capture_output=True)
    endpoint = free_endpoint().replace("tcp/", "tls/").replace("127.0.0.1", "localhost")
    router = _start_router(tmp_path, endpoint, tls_certificate=str(cert), tls_private_key=str(key))
    try:
        _router_up(endpoint, tls_root_ca=str(ca))
        with pytest.raises(Exception):  # plain TCP to the TLS port is refused
            zenoh.open(_plain_config(endpoint.replace("tls/", "tcp/"), "obs", PW["obs"])).close()
    finally:
        _stop(router)
