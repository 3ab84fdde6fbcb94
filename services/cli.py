"""The `classmap` command line.

Each subcommand lives in its own module; modules keep heavy imports inside
`run()`, so `classmap pcd` does not pay for zenoh or MuJoCo imports.
"""
from __future__ import annotations

import argparse
import importlib
import os
import sys
import traceback

# subcommand -> (module, one-line help). Each module provides
# `add_arguments(parser)` and `run(args) -> int`.
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "pcd": ("classmap.services.pcd_demo", "decompose a data file with PCD and draw the steps"),
    "router": ("classmap.services.router", "run a zenoh router (router mode session)"),
    "map": ("classmap.services.map_service", "run the context-map service"),
    "policy": ("classmap.services.policy_service", "run the policy service (act queries)"),
    "worker": ("classmap.sim_worker.worker", "step N environments and publish their transitions"),
    "query": ("classmap.services.query", "query a map service: stats, lookup, snapshot, health"),
    "status": ("classmap.services.status", "live workers, per-worker sent vs received, rejects, map"),
    "up": ("classmap.services.up", "start router, map, policy and N workers; progress; report"),
}


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The parser; with ``only``, just that subcommand's module is imported."""
    parser = argparse.ArgumentParser(prog="classmap", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module_name, help_text) in SUBCOMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        if only is None or name == only:
            module = importlib.import_module(module_name)
            module.add_arguments(p)
            p.set_defaults(_run=module.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    chosen = next((a for a in argv if not a.startswith("-")), None)
    parser = build_parser(only=chosen if chosen in SUBCOMMANDS else "")
    args = parser.parse_args(argv)
    if not getattr(args, "_run", None):
        parser.print_help()
        return 2
    return int(args._run(args) or 0)


def console_main(argv: list[str] | None = None) -> None:
    """The `classmap` script: run `main`, then leave without interpreter finalisation.

    zenoh and warp own native threads; if one of them (or a daemon thread blocked in
    zenoh) touches the interpreter while it finalises, CPython ends that thread with
    a forced unwind through Rust frames and the process aborts (SIGABRT, "FATAL:
    exception not rethrown") after having shut down cleanly. Every service has
    written its checkpoint and closed its session by the time `main` returns, so
    flushing stdio and calling `os._exit` loses nothing and keeps the exit status.
    """
    try:
        code = main(argv)
    except SystemExit as exc:  # argparse errors, --help, explicit exits
        code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
        if exc.code is not None and not isinstance(exc.code, int):
            print(exc.code, file=sys.stderr)
    except KeyboardInterrupt:
        code = 130
    except BaseException:  # noqa: BLE001 - print it like Python would, then exit 1
        traceback.print_exc()
        code = 1
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except Exception:  # noqa: BLE001 - a closed pipe must not change the status
            pass
    os._exit(code)


if __name__ == "__main__":
    console_main()
