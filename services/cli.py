"""The `classmap` command line.

Each subcommand lives in its own module; modules keep heavy imports inside
`run()`, so `classmap pcd` does not pay for zenoh or MuJoCo imports.
"""
from __future__ import annotations

import argparse
import importlib
import sys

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
    """The `classmap` script: `main`, then exit without interpreter finalisation
    (`classmap.schemas.process.run_then_exit` says why)."""
    from classmap.schemas.process import run_then_exit

    run_then_exit(lambda: main(argv))


if __name__ == "__main__":
    console_main()
