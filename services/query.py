"""`classmap query stats|lookup|snapshot`: one get against a running map service."""
from __future__ import annotations

import json
import sys

import numpy as np


def add_arguments(p) -> None:
    p.add_argument("what", choices=["stats", "lookup", "snapshot", "health"])
    p.add_argument("--connect", required=True, help="router endpoint, e.g. tcp/127.0.0.1:7447")
    p.add_argument("--map", default="default")
    p.add_argument("--json", action="store_true", help="print JSON instead of a summary")
    p.add_argument("--states", default=None,
                   help="lookup: states as JSON, e.g. '[[0.1, 0.2], [1, 2]]' (default: read stdin)")
    p.add_argument("--out", default=None, help="snapshot: write the map's snapshot bytes here")
    p.add_argument("--service", default="map", help="health: which service")
    p.add_argument("--timeout", type=float, default=5.0)


def _jsonable(obj):
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, bytes):
        return f"<{len(obj)} bytes>"
    if isinstance(obj, dict):
        return {k: _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_jsonable(v) for v in obj]
    return obj


def fetch(session, keys, what: str, timeout: float, states=None, service="map"):
    from classmap.schemas import Health, LookupReply, LookupRequest, SnapshotReply, Stats, encode
    from classmap.sim_worker.client import query

    if what == "stats":
        return query(session, keys.stats, None, Stats, timeout)
    if what == "snapshot":
        return query(session, keys.snapshot, None, SnapshotReply, timeout)
    if what == "health":
        return query(session, keys.health(service), None, Health, timeout)
    req = LookupRequest(states=np.asarray(states, np.float64))
    return query(session, keys.lookup, encode(req), LookupReply, timeout)


def run(args) -> int:
    from classmap.schemas import MapKeys
    from classmap.sim_worker.client import RemoteError

    from .common import open_cli_session

    states = None
    if args.what == "lookup":
        try:
            states = json.loads(args.states if args.states is not None else sys.stdin.read())
            states = np.atleast_2d(np.asarray(states, np.float64))
        except (ValueError, TypeError) as exc:
            print(f"error: --states must be a JSON list of lists of numbers ({exc})", file=sys.stderr)
            return 2
    session = open_cli_session(args.connect, args.timeout)
    if session is None:
        return 1
    try:
        msg = fetch(session, MapKeys(args.map), args.what, args.timeout, states, args.service)
    except RemoteError as exc:
        print(f"error from the service: {exc}", file=sys.stderr)
        return 1
    finally:
        session.close()
    if msg is None:
        print(f"error: no {args.what} reply within {args.timeout} s (is the service up?)", file=sys.stderr)
        return 1
    if args.what == "snapshot" and args.out:
        with open(args.out, "wb") as f:
            f.write(msg.snapshot)
    body = msg.model_dump(exclude={"sample_states"} if args.what == "snapshot" else None)
    if args.what == "lookup":
        body.update(contexts=msg.contexts.tolist(), margins=msg.margins.tolist(),
                    signatures=msg.signatures.tolist())
    if args.json:
        print(json.dumps(_jsonable(body)))
    elif args.what == "stats":
        from .status import format_stats

        print(format_stats(msg, live=None))
    elif args.what == "snapshot":
        print(f"map version {msg.version}, {msg.n_transitions} transitions, snapshot {len(msg.snapshot)} bytes"
              + (f" -> {args.out}" if args.out else ""))
    else:
        for k, v in _jsonable(body).items():
            print(f"{k}: {v}")
    return 0


if __name__ == "__main__":  # `python -m classmap.services.query` is `classmap query`
    import sys

    from classmap.services.cli import console_main

    console_main(["query", *sys.argv[1:]])
