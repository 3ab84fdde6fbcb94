"""`classmap router`: a zenoh session in router mode (no zenohd binary is on PyPI).

Listens on explicit endpoints (no multicast scouting; it does not cross
containers) until SIGINT/SIGTERM. `--health` also serves
`classmap/<map>/health/router` so launchers can wait for it.
"""
from __future__ import annotations

import logging
import os
import threading
import time


def add_arguments(p) -> None:
    p.add_argument("--listen", default=None, action="append",
                   help="endpoint to listen on (repeatable; default tcp/127.0.0.1:7447)")
    p.add_argument("--connect", default=None, action="append", help="other routers to mesh with")
    p.add_argument("--map", default="default", help="map whose health key the router answers")
    p.add_argument("--config", default=None,
                   help="zenoh router config file (JSON5), e.g. from `python -m classmap.services.acl`: "
                        "authentication, access control, TLS; --listen/--connect still apply")


def run(args) -> int:
    from classmap.schemas import Health, MapKeys
    from classmap.sim_worker.client import open_session

    from .common import install_stop_signals, serve_queryable

    logging.basicConfig(level=logging.INFO, format="%(asctime)s router %(levelname)s %(message)s")
    listen = args.listen or ["tcp/127.0.0.1:7447"]
    if getattr(args, "config", None):
        session = _open_with_config(args.config, listen, args.connect)
    else:
        session = open_session(connect=args.connect, mode="router", listen=listen)
    stop = threading.Event()
    install_stop_signals(stop)
    started = time.monotonic()
    serve_queryable(session, MapKeys(args.map).health("router"),
                    lambda q: Health(service="router", ready=True, pid=os.getpid(),
                                     uptime_s=time.monotonic() - started, detail=",".join(listen)),
                    stop)
    logging.info("router listening on %s", ", ".join(listen))
    print(f"router listening on {', '.join(listen)}", flush=True)
    while not stop.wait(0.5):
        pass
    session.close()
    return 0


def _open_with_config(path: str, listen: list[str], connect: list[str] | None):
    import json

    import zenoh

    conf = zenoh.Config.from_file(path)
    conf.insert_json5("mode", '"router"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", json.dumps(listen))
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(connect))
    return zenoh.open(conf)


if __name__ == "__main__":  # `python -m classmap.services.router` is `classmap router`
    import sys

    from classmap.services.cli import console_main

    console_main(["router", *sys.argv[1:]])
