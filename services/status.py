"""`classmap status`: live workers, rates, per-worker sent vs received, rejects, map."""
from __future__ import annotations

import json


def add_arguments(p) -> None:
    p.add_argument("--connect", default="tcp/127.0.0.1:7447", help="router endpoint")
    p.add_argument("--map", default="default")
    p.add_argument("--json", action="store_true")
    p.add_argument("--timeout", type=float, default=5.0)


def live_workers(session, keys, timeout: float = 2.0) -> list[str]:
    """Workers holding a liveliness token right now."""
    replies = session.liveliness().get(keys.workers_all, timeout=timeout)
    return sorted(keys.last_chunk(r.ok.key_expr) for r in replies if r.ok is not None)


def format_stats(stats, live: list[str] | None) -> str:
    lines = [
        f"map {stats.map}: version {stats.version}, {stats.n_contexts} contexts "
        f"{stats.contexts_per_action}, memory {stats.memory_bytes / 1e6:.1f} MB, "
        f"{stats.transitions_applied} transitions applied ({stats.ingest_rate:,.0f}/s), "
        f"{stats.episodes} episodes, success(last 20) "
        f"{'-' if stats.success_rate_last20 is None else f'{stats.success_rate_last20:.0%}'}, "
        f"{stats.rejected_total} rejected, {stats.refits} refits",
        f"{'worker':<28} {'live':>4} {'sent':>10} {'received':>10} {'dup':>5} {'gaps':>5} {'rejected':>8}",
    ]
    names = sorted(set(stats.workers) | set(live or []))
    for w in names:
        s = stats.workers.get(w)
        is_live = (w in live) if live is not None else (s.live if s else False)
        if s is None:
            lines.append(f"{w:<28} {'yes' if is_live else 'no':>4} {'-':>10} {'-':>10}")
            continue
        lines.append(f"{w:<28} {'yes' if is_live else 'no':>4} {s.sent_transitions:>10} "
                     f"{s.applied_transitions:>10} {s.duplicate_batches:>5} {s.missing_batches:>5} "
                     f"{s.rejected:>8}" + (f"  last: {s.last_reject_reason}" if s.last_reject_reason else ""))
    others = {k: v for k, v in stats.rejected_by_sender.items() if k not in stats.workers}
    for k, v in sorted(others.items()):
        lines.append(f"{k:<28} {'?':>4} {'-':>10} {'-':>10} {'':>5} {'':>5} {v:>8}")
    return "\n".join(lines)


def run(args) -> int:
    from classmap.schemas import MapKeys, Stats
    from classmap.sim_worker.client import RemoteError, query

    from .common import open_cli_session

    keys = MapKeys(args.map)
    session = open_cli_session(args.connect, args.timeout)
    if session is None:
        return 1
    try:
        live = live_workers(session, keys, timeout=min(2.0, args.timeout))
        try:
            stats = query(session, keys.stats, None, Stats, args.timeout)
        except RemoteError as exc:
            print(f"error from the map service: {exc}")
            return 1
    finally:
        session.close()
    if stats is None:
        print(f"no map service answered on {keys.stats}; live workers: {', '.join(live) or 'none'}")
        return 1
    if args.json:
        body = stats.model_dump(exclude={"learning_curve"})
        body["live_workers"] = live
        print(json.dumps(body, default=str))
    else:
        print(format_stats(stats, live))
    return 0


if __name__ == "__main__":  # `python -m classmap.services.status` is `classmap status`
    import sys

    from classmap.services.cli import console_main

    console_main(["status", *sys.argv[1:]])
