"""Access control for a classmap router: user/password authentication, ACL rules, TLS.

`router_config()` builds the zenoh router configuration (a JSON5-compatible dict)
for one map: every process authenticates with a user name and password from a
credentials file, and the router's access-control rules (default: deny) let

- each worker put only under `transitions/<its user name>`, hear only
  `acks/<its user name>`, hold only `workers/<its user name>`, and query the map
  (declare, lookup) and the policy (act);
- only the map's user serve the map's queryables (declare, lookup, stats,
  snapshot, health/map), receive transitions, publish acks and map versions;
- only policy users serve `policy/act` and their health key;
- observer users (`classmap status`, `classmap query`) query stats, lookups,
  snapshots and health, and list live workers.

A worker's user name is its worker id. TLS is switched on by giving a
certificate and key (the router then listens on `tls/...`; clients pass the CA).

    python -m classmap.services.acl --map default --users users.txt --out router.json5
    classmap router --config router.json5 --listen tls/0.0.0.0:7447

`users.txt` holds one `name:password:role` a line (role: worker, map, policy,
observer); the router reads the `name:password` pairs from the dictionary file
written beside the config.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from typing import Iterable

from classmap.schemas import MapKeys, check_name

ROLES = ("worker", "map", "policy", "observer")

# zenoh 1.x ACL message types
_PUB = ["put", "delete"]
_ALL_MESSAGES = ["put", "delete", "declare_subscriber", "query", "reply", "declare_queryable",
                 "liveliness_token", "liveliness_query", "declare_liveliness_subscriber"]


def _rule(rule_id: str, messages: list[str], flows: list[str], keys: list[str]) -> dict:
    return {"id": rule_id, "messages": messages, "flows": flows, "permission": "allow", "key_exprs": keys}


def read_users(path: str) -> list[tuple[str, str, str]]:
    """`name:password:role` lines (blank lines and # comments skipped); ValueError if malformed."""
    users = []
    with open(path) as f:
        for n, line in enumerate(f, 1):
            line = line.strip()
            if not line or line.startswith("#"):
                continue
            parts = line.split(":")
            if len(parts) != 3 or not parts[1]:
                raise ValueError(f"{path}:{n}: expected name:password:role")
            users.append((parts[0], parts[1], parts[2]))
    return users


def router_config(map_name: str, users: Iterable[tuple[str, str, str]], dictionary_file: str, *,
                  router_user: str = "router", router_password: str | None = None,
                  tls_certificate: str | None = None, tls_private_key: str | None = None) -> dict:
    """zenoh router configuration: usrpwd authentication + default-deny ACL for `map_name`.

    `users`: (name, password, role) with role in ROLES. The `name:password` pairs are
    written to `dictionary_file` (mode 0600). Raises ValueError on a bad name or role.
    """
    keys = MapKeys(map_name)
    root = keys.root
    users = list(users)
    by_role: dict[str, list[str]] = {r: [] for r in ROLES}
    seen = set()
    for name, password, role in users:
        check_name(name, "user name")
        if role not in ROLES:
            raise ValueError(f"user {name!r}: role {role!r} is not one of {ROLES}")
        if name in seen:
            raise ValueError(f"user {name!r} is listed twice")
        if not password or ":" in password or "\n" in password:
            raise ValueError(f"user {name!r}: the password must be non-empty, without ':' or newlines")
        seen.add(name)
        by_role[role].append(name)
    if len(by_role["map"]) != 1:
        raise ValueError(f"exactly one map user is needed, got {by_role['map']}")

    rules, subjects, policies = [], [], []

    def grant(subject_id: str, names: list[str], granted: list[dict]):
        if not names:
            return
        subjects.append({"id": subject_id, "usernames": names})
        rules.extend(granted)
        policies.append({"id": f"p-{subject_id}", "subjects": [subject_id], "rules": [r["id"] for r in granted]})

    # The map: receives every worker's transitions, serves its queryables, publishes acks/versions.
    map_serves = [keys.declare, keys.lookup, keys.stats, keys.snapshot, keys.health("map")]
    grant("s-map", by_role["map"], [
        _rule("map-sub", ["declare_subscriber"], ["ingress"], [keys.transitions_all, keys.version]),
        _rule("map-hear", ["put"], ["egress"], [keys.transitions_all]),
        _rule("map-serve", ["declare_queryable"], ["ingress"], map_serves),
        _rule("map-queries-in", ["query"], ["egress"], map_serves),
        _rule("map-reply", ["reply"], ["ingress"], map_serves),
        _rule("map-publish", _PUB, ["ingress"], [f"{root}/acks/*", keys.version, keys.transitions("_closing")]),
        _rule("map-live", ["declare_liveliness_subscriber", "liveliness_query"], ["ingress"], [keys.workers_all]),
        _rule("map-live-out", ["liveliness_token", "reply"], ["egress"], [keys.workers_all]),
    ])
    # Policy replicas: learn from transitions and versions, fetch snapshots, serve act.
    policy_serves = [keys.act] + [keys.health(n) for n in by_role["policy"]]
    grant("s-policy", by_role["policy"], [
        _rule("pol-sub", ["declare_subscriber"], ["ingress"], [keys.transitions_all, keys.version]),
        _rule("pol-hear", ["put"], ["egress"], [keys.transitions_all, keys.version]),
        _rule("pol-snapshot", ["query"], ["ingress"], [keys.snapshot]),
        _rule("pol-snapshot-reply", ["reply"], ["egress"], [keys.snapshot]),
        _rule("pol-serve", ["declare_queryable"], ["ingress"], policy_serves),
        _rule("pol-queries-in", ["query"], ["egress"], policy_serves),
        _rule("pol-reply", ["reply"], ["ingress"], policy_serves),
    ])
    # Each worker: its own keys only (one subject per worker: the rule names its keys).
    for w in by_role["worker"]:
        grant(f"s-worker-{w}", [w], [
            _rule(f"w-{w}-put", _PUB, ["ingress"], [keys.transitions(w)]),
            _rule(f"w-{w}-acks", ["declare_subscriber"], ["ingress"], [keys.acks(w)]),
            _rule(f"w-{w}-acks-in", ["put"], ["egress"], [keys.acks(w)]),
            _rule(f"w-{w}-token", ["liveliness_token"], ["ingress"], [keys.worker_token(w)]),
            _rule(f"w-{w}-ask", ["query"], ["ingress"], [keys.declare, keys.lookup, keys.act]),
            _rule(f"w-{w}-answers", ["reply"], ["egress"], [keys.declare, keys.lookup, keys.act]),
        ])
    # Observers: read-only queries.
    observed = [keys.stats, keys.snapshot, keys.lookup, f"{root}/health/*"]
    grant("s-observer", by_role["observer"], [
        _rule("obs-ask", ["query"], ["ingress"], observed),
        _rule("obs-answers", ["reply"], ["egress"], observed),
        _rule("obs-live", ["liveliness_query"], ["ingress"], [keys.workers_all]),
        _rule("obs-live-answers", ["reply", "liveliness_token"], ["egress"], [keys.workers_all]),
    ])
    # Everyone may ask the router's own health key (launchers wait for it).
    router_health = [keys.health("router")]
    everyone = [n for n, _, _ in users]
    grant("s-everyone", everyone, [
        _rule("all-router-health", ["query"], ["ingress"], router_health),
        _rule("all-router-health-reply", ["reply"], ["egress"], router_health),
        # Declarations flowing out tell a client who listens (a publisher's matching status,
        # a querier's routes); they carry no data, and what it may send stays ruled above.
        _rule("all-see-declarations", ["declare_subscriber", "declare_queryable"], ["egress"], [f"{root}/**"]),
    ])

    folder = os.path.dirname(os.path.abspath(dictionary_file))
    os.makedirs(folder, exist_ok=True)
    fd = os.open(dictionary_file, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        for name, password, _ in users:
            f.write(f"{name}:{password}\n")

    usrpwd = {"dictionary_file": os.path.abspath(dictionary_file)}
    if router_password:  # only needed when this router connects to other authenticated routers
        usrpwd.update(user=router_user, password=router_password)
    conf: dict = {
        "mode": "router",
        "scouting": {"multicast": {"enabled": False}},
        "transport": {"auth": {"usrpwd": usrpwd}},
        "access_control": {"enabled": True, "default_permission": "deny", "rules": rules,
                           "subjects": subjects, "policies": policies},
    }
    if tls_certificate or tls_private_key:
        if not (tls_certificate and tls_private_key):
            raise ValueError("TLS needs both a certificate and its private key")
        conf["transport"]["link"] = {"tls": {
            "listen_certificate": os.path.abspath(tls_certificate),
            "listen_private_key": os.path.abspath(tls_private_key)}}
    return conf


def client_config(connect: str | list[str], user: str, password: str, *,
                  tls_root_ca: str | None = None, connect_timeout_s: float | None = None):
    """A zenoh client config that authenticates (and trusts `tls_root_ca` for tls/ endpoints)."""
    from classmap.sim_worker.client import zenoh_config

    return zenoh_config(connect=connect, connect_timeout_s=connect_timeout_s, user=user, password=password,
                        tls_root_ca=tls_root_ca)


def open_authenticated_session(connect, user: str, password: str, **kw):
    import zenoh

    return zenoh.open(client_config(connect, user, password, **kw))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m classmap.services.acl", description=__doc__.splitlines()[0])
    p.add_argument("--map", default="default")
    p.add_argument("--users", required=True, help="file of name:password:role lines")
    p.add_argument("--out", required=True, help="router config to write (JSON, a subset of JSON5)")
    p.add_argument("--dictionary", default=None, help="name:password file for the router "
                                                      "(default: <out>.users, mode 0600)")
    p.add_argument("--tls-cert", default=None, help="router certificate (PEM): switches TLS on")
    p.add_argument("--tls-key", default=None, help="its private key (PEM)")
    args = p.parse_args(argv)
    try:
        conf = router_config(args.map, read_users(args.users), args.dictionary or args.out + ".users",
                             tls_certificate=args.tls_cert, tls_private_key=args.tls_key)
    except (OSError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    with open(args.out, "w") as f:
        json.dump(conf, f, indent=1)
    print(f"wrote {args.out} ({len(conf['access_control']['rules'])} rules)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
