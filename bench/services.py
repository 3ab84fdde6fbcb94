"""Services benchmark on loopback, every number from one run side by side.

    .venv/bin/python -m classmap.bench.services [--seconds 5] [--publishers 1,2,4,8] [--out DIR]
    .venv/bin/python -m classmap.bench.services components   # the same costs in-process, no network
                                                             # (lookups after one refit: a map with contexts)

It starts its own zenoh router on a free 127.0.0.1 port (a bare router session, as
`classmap router` opens without --config) and the map and policy services as
processes, and needs only the package and its protocol dependencies (numpy, scipy,
msgpack, pydantic, eclipse-zenoh, threadpoolctl; matplotlib for the plot, optional):
no MuJoCo, no Gymnasium, no benchmark data. Progress lines go to stderr; `--out DIR`
writes results.md (the table), results.json (every number) and, with matplotlib,
services.png there. Settings that follow the machine (`nproc`): the default
publisher counts are 1, 2, 4 below 8 cores and 1, 2, 4, 8 from 8 cores on. With
the defaults a run takes about 2-3 minutes on a quiet machine (5 s per ingest
measurement, 3 measurements per publisher count).

1. ingest: P publisher processes send 256-transition batches (16-dim float32
   states) as fast as the map's acknowledgements allow, through the real
   protocol (`MapClient`: BLOCK + RELIABLE, seq numbers, acks); we report
   transitions/s received and applied by the map service and the number lost,
   next to P raw zenoh publishers putting the very same encoded bytes to a bare
   Python subscriber (FifoChannel, no decode) in the same run.
2. act latency: single-state and 64-state act queries paced at 1k queries/s
   while one publisher ingests; p50/p99 (and idle, for reference), next to the same
   gets answered by a bare callback queryable (the raw zenoh round trip), and the
   policy process's CPU time per query.
3. visibility: a probe batch's delay from put until a lookup on the map reports
   it applied (`applied_through`), p50/p99, while one publisher ingests.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import shlex
import signal
import subprocess
import sys
import tempfile
import threading
import time

import numpy as np

DIMS = 16
ACTIONS = 4
BATCH = 256
_T0 = time.monotonic()


def progress(message: str) -> None:
    """One progress line on stderr (the table goes to stdout at the end)."""
    print(f"[{time.monotonic() - _T0:6.1f} s] {message}", file=sys.stderr, flush=True)


def default_publishers(cores: int | None = None) -> list[int]:
    """Publisher counts of the ingest runs: 1, 2, 4 below 8 cores, 1, 2, 4, 8 from 8 on (each
    publisher is a process of its own: more of them than cores measure the scheduler)."""
    cores = cores or os.cpu_count() or 1
    return [1, 2, 4] + ([8] if cores >= 8 else [])


def publisher_counts(values) -> list[int]:
    """--publishers as given: "1,2,4,8", "1 2 4" or both mixed; positive ints."""
    out = []
    for v in values:
        for part in str(v).split(","):
            if not part.strip():
                continue
            try:
                n = int(part)
            except ValueError:
                raise argparse.ArgumentTypeError(f"publisher count {part!r} is not an integer") from None
            if n < 1:
                raise argparse.ArgumentTypeError(f"publisher count must be >= 1, got {n}")
            out.append(n)
    if not out:
        raise argparse.ArgumentTypeError("no publisher count given")
    return out


def _space(sender: str):
    from classmap.schemas import DimensionSpec, SpaceDeclaration

    return SpaceDeclaration(map="bench", sender=sender, actions=[f"a{i}" for i in range(ACTIONS)],
                            dims=[DimensionSpec(name=f"s{i}", resolution=0.05) for i in range(DIMS)])


def _batches(seed: int, k: int = 8):
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(k):
        s = rng.normal(size=(BATCH, DIMS)).astype(np.float32)
        out.append((s, rng.integers(0, ACTIONS, BATCH), s + 0.01 * rng.normal(size=s.shape).astype(np.float32),
                    rng.normal(size=BATCH).astype(np.float32), rng.random(BATCH) < 0.01))
    return out


def publish_main(args) -> int:
    """One publisher process: service mode (MapClient) or raw mode (bare puts)."""
    import zenoh

    from classmap.schemas import TransitionBatch, encode
    from classmap.schemas.client import MapClient, open_session

    session = open_session(args.connect)
    data = _batches(hash(args.id) % 1000)
    result = {"id": args.id, "mode": args.mode}
    if args.mode == "raw":
        pub = session.declare_publisher(f"bench/raw/{args.id}", congestion_control=zenoh.CongestionControl.BLOCK,
                                        reliability=zenoh.Reliability.RELIABLE)
        payloads = [encode(TransitionBatch(worker=args.id, seq=i, first_unacked=i, sent_before=0, states=s,
                                           actions=a, next_states=s2, rewards=r, done=d))
                    for i, (s, a, s2, r, d) in enumerate(data)]
        while not pub.matching_status.matching:
            time.sleep(0.01)
        t0 = time.time()
        n = 0
        while time.time() - t0 < args.seconds:
            pub.put(payloads[n % len(payloads)])
            n += 1
        result.update(sent_batches=n, t_start=t0, t_end=time.time(), payload_bytes=len(payloads[0]))
    else:
        client = MapClient(session, "bench", args.id, liveliness=False)
        client.declare_space(_space(args.id), timeout=60)
        client.wait_for_map(30)
        t0 = time.time()
        n = 0
        while time.time() - t0 < args.seconds:
            if args.rate:
                wait = t0 + n / args.rate - time.time()
                if wait > 0:
                    time.sleep(wait)
            client.send(*data[n % len(data)])
            n += 1
        acked = client.flush(120)
        result.update(sent_batches=n, sent_transitions=client.sent_transitions, all_acked=acked,
                      resent_batches=client.resent_batches, t_start=t0, t_end=time.time())
        client.close()
    session.close()
    print(json.dumps(result), flush=True)
    return 0


def components_main(args) -> dict:
    """In-process costs of the pieces the map and policy services run per message (no network)."""
    from classmap.core.context_map import ContextMap
    from classmap.core.spaces import Dimension, StateSpace
    from classmap.schemas import ActRequest, TransitionBatch, decode, encode

    out = {}
    data = _batches(3)
    payloads = [encode(TransitionBatch(worker="c", seq=i, first_unacked=0, sent_before=0, states=s, actions=a,
                                       next_states=s2, rewards=r, done=d)) for i, (s, a, s2, r, d) in enumerate(data)]
    t0 = time.perf_counter()
    k = 0
    while time.perf_counter() - t0 < 2.0:
        decode(payloads[k % len(payloads)], TransitionBatch)
        k += 1
    out["decode_batch_us"] = 1e6 * (time.perf_counter() - t0) / k
    space = StateSpace(dims=[Dimension(f"s{i}", "continuous", 0.05) for i in range(DIMS)],
                       actions=[f"a{i}" for i in range(ACTIONS)])
    cmap = ContextMap(space, max_points_per_action=args.max_points, refit_every=None)
    t0 = time.perf_counter()
    n = 0
    while time.perf_counter() - t0 < args.seconds:
        s, a, s2, r, d = data[n // BATCH % len(data)]
        cmap.add(s.astype(np.float64), a, s2.astype(np.float64), r.astype(np.float64), d)
        n += BATCH
    out["contextmap_add_per_s"] = n / (time.perf_counter() - t0)
    if args.refit:
        # lookups of a map with contexts (an unfitted map has no pieces: a lookup costs nothing)
        t0 = time.perf_counter()
        cmap.refit()
        out["refit_s"] = time.perf_counter() - t0
        out["lookup_pieces"] = int(len(cmap._lk_const))
        out["contexts"] = cmap.n_contexts()
    states = data[0][0].astype(np.float64)
    t0 = time.perf_counter()
    for i in range(500):
        cmap.lookup(states[i % BATCH][None])
    out["contextmap_lookup_single_us"] = 1e6 * (time.perf_counter() - t0) / 500
    t0 = time.perf_counter()
    for i in range(200):
        cmap.lookup(states[:64])
    out["contextmap_lookup_64_us"] = 1e6 * (time.perf_counter() - t0) / 200
    req = encode(ActRequest(states=states[:1]))
    t0 = time.perf_counter()
    for i in range(2000):
        decode(req, ActRequest)
    out["decode_act_us"] = 1e6 * (time.perf_counter() - t0) / 2000
    return out


def rawsub_main(args) -> int:
    import zenoh

    from classmap.schemas.client import open_session

    session = open_session(args.connect)
    sub = session.declare_subscriber("bench/raw/**", zenoh.handlers.FifoChannel(4096))
    ready = args.ready
    open(ready, "w").close()
    counts = {"messages": 0, "bytes": 0, "t_first": None, "t_last": None, "invalid": 0}
    if args.decode:
        from classmap.schemas import MessageError, TransitionBatch, decode
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *a: stop.set())
    while not stop.is_set():
        s = sub.try_recv()
        if s is None:
            time.sleep(0.0005)
            continue
        data = s.payload.to_bytes()  # the bytes a decoder would get, nothing more
        if args.decode:
            try:
                decode(data, TransitionBatch)
            except MessageError:
                counts["invalid"] += 1
        now = time.time()
        counts["t_first"] = counts["t_first"] or now
        counts["t_last"] = now
        counts["messages"] += 1
        counts["bytes"] += len(data)
    with open(args.result, "w") as f:
        json.dump(counts, f)
    session.close()
    return 0


def router_main(args) -> int:
    """The benchmark's router: a zenoh session in router mode listening on --listen, as `classmap
    router` opens one without --config (that command's module imports the worker package, which
    imports MuJoCo; the benchmark needs neither)."""
    from classmap.schemas.client import open_session

    session = open_session(mode="router", listen=[args.listen])
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *a: stop.set())
    signal.signal(signal.SIGINT, lambda *a: stop.set())
    print(f"router listening on {args.listen}", flush=True)
    while not stop.wait(0.2):
        pass
    session.close()
    return 0


def rawreply_main(args) -> int:
    """The zenoh floor of an act query: a queryable whose callback answers every get with the
    same encoded one-action ActReply (no decode, no policy, no thread hand-off)."""
    from classmap.schemas import ActReply, encode
    from classmap.schemas.client import open_session

    session = open_session(args.connect, listen=args.listen)
    reply = encode(ActReply(actions=np.zeros(args.n_actions, np.int64), map_version=1, policy="raw"))
    key = args.key

    def answer(query):
        query.reply(key, reply)

    queryable = session.declare_queryable(key, answer, complete=True)
    open(args.ready, "w").close()
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *a: stop.set())
    while not stop.wait(0.2):
        pass
    queryable.undeclare()
    session.close()
    return 0


# ------------------------------------------------------------------ orchestration

def _module_cmd(*a):
    return [sys.executable, "-m", "classmap.bench.services", *a]


def _spawn(argv, log):
    return subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=log, text=True, start_new_session=True,
                            env=dict(os.environ, PYTHONUNBUFFERED="1"))


STORE_PROCESS_NAME = "classmap-store"  # what the map's store processes call themselves (/proc/<pid>/comm)


def _cpu_seconds(pid: int) -> tuple[float, float]:
    """(CPU seconds of process pid and its store processes, of its other child processes) from /proc:
    the map's own threads and the store processes that absorb for it (services.map_service.StoreProcesses),
    and its refit process, a measure of work that does not grow with the machine's load."""
    tick = os.sysconf("SC_CLK_TCK")

    def own(p):
        try:
            with open(f"/proc/{p}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
        except OSError:
            return 0.0, None, 0.0
        # utime + stime, ppid, cutime + cstime (children already waited for: ended refit processes)
        return (int(fields[11]) + int(fields[12])) / tick, int(fields[1]), (int(fields[13]) + int(fields[14])) / tick

    mine, _, ended_children = own(pid)
    children = ended_children
    for entry in os.listdir("/proc"):
        if entry.isdigit() and int(entry) != pid:
            t, ppid, _ = own(int(entry))
            if ppid == pid:
                try:
                    with open(f"/proc/{entry}/comm") as f:
                        store = f.read().strip() == STORE_PROCESS_NAME
                except OSError:
                    store = False
                if store:
                    mine += t
                else:
                    children += t
    return mine, children


def machine_description() -> str:
    model = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    model = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return f"{model}, nproc {os.cpu_count()}, {platform.system()} {platform.release()}"


def source_commit() -> str:
    """The git commit of the package's source tree (+ "-dirty" if it has changes), or "unknown"
    (a copy without .git)."""
    here = os.path.dirname(os.path.abspath(__file__))
    try:
        head = subprocess.run(["git", "-C", here, "rev-parse", "--short", "HEAD"], capture_output=True,
                              text=True, timeout=10)
        if head.returncode != 0:
            return "unknown"
        dirty = subprocess.run(["git", "-C", here, "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=10)
        return head.stdout.strip() + ("-dirty" if dirty.stdout.strip() else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def _versions() -> dict:
    from importlib import metadata

    out = {}
    for name in ("eclipse-zenoh", "pydantic", "numpy", "scipy", "msgpack"):
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out


def _pct(xs, q):
    return float(np.percentile(np.asarray(xs), q)) if len(xs) else float("nan")


def run_bench(args) -> dict:
    from classmap.schemas import ActReply, ActRequest, LookupReply, LookupRequest, MapKeys, Stats, encode
    from classmap.services.up import free_endpoint, service_command, stop_processes
    from classmap.schemas.client import MapClient, open_session, query

    tmp = tempfile.mkdtemp(prefix="classmap-bench-")
    log = open(os.path.join(tmp, "services.log"), "w")
    endpoint = free_endpoint()
    keys = MapKeys("bench")
    procs = {}
    results = {"machine": machine_description(), "nproc": os.cpu_count(), "commit": source_commit(),
               "command": " ".join([os.path.basename(sys.executable), "-m", "classmap.bench.services",
                                    *(args.argv or [])]),
               "python": platform.python_version(), "versions": _versions(),
               "started_utc": time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime()),
               "publishers": list(args.publishers), "policy_args": args.policy_args, "act_route": args.act_route,
               "endpoint": endpoint, "seconds": args.seconds,
               "log": os.path.join(tmp, "services.log"), "load_average_start": os.getloadavg()}
    try:
        progress(f"router on {endpoint}, map service (log: {results['log']})")
        procs["router"] = subprocess.Popen(_module_cmd("router", "--listen", endpoint), stdout=log,
                                           stderr=log, start_new_session=True)
        session = open_session(endpoint)
        procs["map"] = subprocess.Popen(service_command(
            "map", "--connect", endpoint, "--map", "bench", "--refit-every", str(args.refit_every),
            "--max-points-per-action", str(args.max_points)), stdout=log, stderr=log, start_new_session=True)
        setup = MapClient(session, "bench", "bench-setup", liveliness=False)
        setup.declare_space(_space("bench-setup"), timeout=60)

        def stats():
            return query(session, keys.stats, None, Stats, timeout=20.0)

        ingest = []
        for p in ([] if args.act_only else args.publishers):
            # -- through the services
            progress(f"ingest, {p} publisher(s): through the map service, {args.seconds:g} s")
            before = stats()
            cpu_before = _cpu_seconds(procs["map"].pid)
            pubs = [_spawn(_module_cmd("publish", "--connect", endpoint, "--mode", "service",
                                       "--id", f"svc-{p}-{i}", "--seconds", str(args.seconds)), log)
                    for i in range(p)]
            outs = [json.loads(pr.communicate(timeout=args.seconds + 120)[0].strip().splitlines()[-1])
                    for pr in pubs]
            after = stats()
            cpu_after = _cpu_seconds(procs["map"].pid)
            t0 = min(o["t_start"] for o in outs)
            t1 = max(o["t_end"] for o in outs)
            sent = sum(o["sent_transitions"] for o in outs)
            applied = sum(after.workers[o["id"]].applied_transitions for o in outs)
            received = after.transitions_received - before.transitions_received
            # -- raw zenoh, same bytes: a bare subscriber, then one that also decodes + validates
            raw_rates = {}
            for variant in ("bare", "decode"):
                progress(f"ingest, {p} publisher(s): raw zenoh, {'bare subscriber' if variant == 'bare' else 'subscriber that decodes + validates'}")
                ready = os.path.join(tmp, f"ready-{p}-{variant}")
                res_path = os.path.join(tmp, f"raw-{p}-{variant}.json")
                extra = ["--decode"] if variant == "decode" else []
                sub = subprocess.Popen(_module_cmd("rawsub", "--connect", endpoint, "--ready", ready,
                                                   "--result", res_path, *extra), stdout=log, stderr=log,
                                       start_new_session=True)
                deadline = time.monotonic() + 60
                while not os.path.exists(ready) and time.monotonic() < deadline:
                    time.sleep(0.05)
                raws = [_spawn(_module_cmd("publish", "--connect", endpoint, "--mode", "raw",
                                           "--id", f"raw-{p}-{i}", "--seconds", str(args.seconds)), log)
                        for i in range(p)]
                routs = [json.loads(pr.communicate(timeout=args.seconds + 120)[0].strip().splitlines()[-1])
                         for pr in raws]
                time.sleep(0.5)
                sub.send_signal(signal.SIGTERM)
                sub.wait(30)
                with open(res_path) as f:
                    raw = json.load(f)
                raw_rates[variant] = (raw["messages"] * BATCH / (raw["t_last"] - raw["t_first"])
                                      if raw["messages"] > 1 else 0.0)
                if variant == "bare":
                    raw_sent = sum(o["sent_batches"] for o in routs)
                    raw_received = raw["messages"]
            raw_rate = raw_rates["bare"]
            row = {"publishers": p, "sent": sent, "received": received, "applied": applied,
                   "lost": sent - applied, "all_acked": all(o["all_acked"] for o in outs),
                   "resent_batches": sum(o["resent_batches"] for o in outs),
                   "seconds": t1 - t0, "applied_per_s": applied / (t1 - t0),
                   "received_per_s": received / (t1 - t0),
                   "raw_per_s": raw_rate, "raw_decode_per_s": raw_rates["decode"],
                   "raw_sent": raw_sent * BATCH, "raw_received": raw_received * BATCH,
                   "payload_bytes": routs[0]["payload_bytes"],
                   "map_cpu_s": cpu_after[0] - cpu_before[0], "refit_cpu_s": cpu_after[1] - cpu_before[1]}
            row["map_cpu_us_per_transition"] = 1e6 * row["map_cpu_s"] / max(1, applied)
            row["ratio_to_raw"] = row["applied_per_s"] / raw_rate if raw_rate else float("nan")
            ingest.append(row)
            progress(f"ingest, {p} publisher(s): applied {row['applied_per_s']:,.0f}/s, raw {raw_rate:,.0f}/s "
                     f"({row['ratio_to_raw']:.3f}x), lost {row['lost']}, map CPU "
                     f"{row['map_cpu_us_per_transition']:.2f} us/transition, load {os.getloadavg()[0]:.1f}")
        results["ingest"] = ingest
        if args.act_only:
            progress(f"warm-up: one publisher for {args.seconds:g} s, then the first refit with contexts")
            # a fitted map for the act runs: one publisher, then the first refit with contexts
            warm = _spawn(_module_cmd("publish", "--connect", endpoint, "--mode", "service", "--id", "warm",
                                      "--seconds", str(args.seconds)), log)
            warm_out = json.loads(warm.communicate(timeout=args.seconds + 120)[0].strip().splitlines()[-1])
            deadline = time.monotonic() + 180
            while time.monotonic() < deadline:
                st = stats()
                if st.refits >= 1 and st.n_contexts > len(st.contexts_per_action):
                    break
                time.sleep(1.0)
            results["warm_publisher_per_s"] = warm_out["sent_transitions"] / (warm_out["t_end"] - warm_out["t_start"])
        if args.ingest_only:
            results["map_final"] = _map_final(stats())
            setup.close()
            session.close()
            return results  # the finally below stops the services

        # -- act latency and visibility while one publisher ingests
        progress(f"act: policy service (counts policy) and a raw zenoh queryable, queried "
                 f"{'directly (zenoh peers)' if args.act_route == 'direct' else 'through the router'}")
        # direct: the policy and the querier are zenoh peers linked to each other (`--listen`), as
        # `classmap up` runs policy and workers; router: every query crosses the router both ways
        peer_listen = ["--listen", "tcp/127.0.0.1:0"] if args.act_route == "direct" else []
        procs["policy"] = subprocess.Popen(service_command("policy", "--connect", endpoint, "--map", "bench",
                                                           "--name", "policy", "--policy", "counts",
                                                           *peer_listen, *shlex.split(args.policy_args)),
                                           stdout=log, stderr=log, start_new_session=True)
        querier_states = np.random.default_rng(5).normal(size=(64, DIMS))

        def policy_health():
            from classmap.schemas import Health

            try:
                return query(session, keys.health("policy"), None, Health, timeout=5.0)
            except Exception:  # noqa: BLE001 - a number for the table, not a reason to stop
                return None
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline:
            try:
                if query(session, keys.act, encode(ActRequest(states=querier_states[:1])), ActReply, 1.0):
                    break
            except Exception:  # noqa: BLE001 - policy not ready yet
                time.sleep(0.2)
        import zenoh

        act_session = session if args.act_route == "router" else open_session(endpoint, listen="tcp/127.0.0.1:0")
        act_q = act_session.declare_querier(keys.act, consolidation=zenoh.ConsolidationMode.NONE, timeout=2.0)
        # the same gets to a bare callback queryable (the zenoh floor), interleaved with the policy's
        raw_key = "bench/rawact"
        ready = os.path.join(tmp, "ready-rawact")
        procs["rawreply"] = subprocess.Popen(_module_cmd("rawreply", "--connect", endpoint, "--key", raw_key,
                                                         "--ready", ready, "--n-actions", "1", *peer_listen),
                                             stdout=log, stderr=log, start_new_session=True)
        deadline = time.monotonic() + 60
        while not os.path.exists(ready) and time.monotonic() < deadline:
            time.sleep(0.05)
        raw_q = act_session.declare_querier(raw_key, consolidation=zenoh.ConsolidationMode.NONE, timeout=2.0)
        # the bare queryable through the router too (the bench's own session is a client), for scale
        routed_raw_q = (None if act_session is session else
                        session.declare_querier(raw_key, consolidation=zenoh.ConsolidationMode.NONE, timeout=2.0))

        def act_latencies(n_states: int, seconds: float, rate: float = 1000.0, querier=None, name: str = ""):
            # the CPU of the process that answers: the policy's, or the raw queryable's (zenoh's own share)
            raw = any(querier is q for q in (raw_q, routed_raw_q) if q is not None)
            server = procs["rawreply" if raw else "policy"]
            querier = querier or act_q
            spies = []
            if args.spy and name:  # the answering process, and the policy's beside the raw queryable's runs
                spies = [_start_spy(args.spy, name, server.pid, seconds)]
                if server is not procs["policy"]:
                    spies.append(_start_spy(args.spy, name + "_policy", procs["policy"].pid, seconds))
            payload = encode(ActRequest(states=querier_states[:n_states], mode="explore"))
            lat = []
            failures = 0
            cpu0 = _cpu_seconds(server.pid)[0]
            policy_cpu0 = _cpu_seconds(procs["policy"].pid)[0]
            t0 = time.perf_counter()
            k = 0
            while time.perf_counter() - t0 < seconds:
                target = t0 + k / rate
                # sleep, not spin, to just before the next send: a spinning querier takes a core
                # from the services on a 2-core machine
                while (wait := target - time.perf_counter()) > 0:
                    time.sleep(wait - 2e-4) if wait > 4e-4 else None
                ts = time.perf_counter()
                got = False
                for reply in querier.get(payload=payload):
                    got = reply.ok is not None
                    break
                if got:
                    lat.append(time.perf_counter() - ts)
                else:
                    failures += 1
                k += 1
            elapsed = time.perf_counter() - t0
            cpu = _cpu_seconds(server.pid)[0] - cpu0
            for spy in spies:
                if spy is not None:
                    spy.wait(60)
            # the policy's CPU per second: in the raw queryable's runs, what it spends unqueried
            # (observing, planning, relabelling after a new map version) beside the act runs
            policy_cpu_per_s = (_cpu_seconds(procs["policy"].pid)[0] - policy_cpu0) / elapsed
            return {"p50_ms": _pct(lat, 50) * 1e3, "p99_ms": _pct(lat, 99) * 1e3, "n": len(lat),
                    "failures": failures, "achieved_qps": len(lat) / elapsed,
                    "policy_cpu_us_per_query": 1e6 * cpu / max(1, len(lat)), "policy_cpu_per_s": policy_cpu_per_s}

        time.sleep(3.0)  # let the policy fetch its replica and plan before timing it
        progress("act, idle: raw queryable, single state, 64 states (2 s each, 1k queries/s)")
        act = {} if routed_raw_q is None else {
            "raw_routed_idle_single": act_latencies(1, 2.0, querier=routed_raw_q, name="raw_routed_idle_single")}
        act |= {"raw_idle_single": act_latencies(1, 2.0, querier=raw_q, name="raw_idle_single"),
               "idle_single": act_latencies(1, 2.0, name="idle_single"),
               "idle_batch64": act_latencies(64, 2.0, name="idle_batch64")}
        load_seconds = 4 * args.act_seconds + 10
        loader = _spawn(_module_cmd("publish", "--connect", endpoint, "--mode", "service", "--id", "load",
                                    "--seconds", str(load_seconds)), log)
        time.sleep(3.0)  # let the loader start publishing
        progress(f"act, under ingest (one publisher): raw queryable {args.act_seconds / 2:g} s, "
                 f"single and 64 states {args.act_seconds:g} s each")
        before = stats()
        health_before = policy_health()
        act["raw_ingest_single"] = act_latencies(1, args.act_seconds / 2, querier=raw_q, name="raw_ingest_single")
        act["ingest_single"] = act_latencies(1, args.act_seconds, name="ingest_single")
        act["ingest_batch64"] = act_latencies(64, args.act_seconds, name="ingest_batch64")
        mid = stats()
        act["ingest_rate_during"] = (mid.transitions_applied - before.transitions_applied) / max(
            1e-9, mid.uptime_s - before.uptime_s)
        health_after = policy_health()
        if health_before is not None and health_after is not None:
            # what the policy learned from meanwhile: transitions it counted, and those it skipped past
            # its --observe-max-rate (batches its ring buffer dropped while it was behind are in neither)
            span = max(1e-9, health_after.uptime_s - health_before.uptime_s)
            for k in ("observed", "skipped"):
                act[f"policy_{k}_per_s"] = (health_after.info.get(k, 0) - health_before.info.get(k, 0)) / span
        results["act"] = act
        progress("act: " + ", ".join(f"{k} p50/p99 {v['p50_ms']:.2f}/{v['p99_ms']:.2f} ms"
                                     for k, v in act.items() if isinstance(v, dict)))

        loader.send_signal(signal.SIGTERM)
        loader.wait(60)
        last, deadline = -1, time.monotonic() + 90  # let the map drain what the loader left queued
        while time.monotonic() < deadline:
            now_applied = stats().transitions_applied
            if now_applied == last:
                break
            last = now_applied
            time.sleep(1.0)

        # -- visibility: put -> lookup says applied, with ingest paced at half of what 1 publisher got
        if args.visibility_rate:
            paced_rate = args.visibility_rate / BATCH  # the same load for every tree compared
        else:
            one_publisher = (results["ingest"][0]["applied_per_s"] if results["ingest"]
                             else results["warm_publisher_per_s"])
            paced_rate = max(1.0, 0.5 * one_publisher / BATCH)
        progress(f"visibility: a publisher paced at {paced_rate * BATCH:,.0f} transitions/s, probes for "
                 f"{args.act_seconds * 2:g} s")
        pacer = _spawn(_module_cmd("publish", "--connect", endpoint, "--mode", "service", "--id", "paced",
                                   "--seconds", str(args.act_seconds * 3 + 10), "--rate", f"{paced_rate:.3f}"), log)
        time.sleep(3.0)
        probe = MapClient(session, "bench", "probe", liveliness=False)
        probe.wait_for_map(10)
        small = _batches(9, 1)[0]
        delays = []
        lookup_payload = encode(LookupRequest(states=querier_states[:1], worker="probe"))
        t_end = time.monotonic() + args.act_seconds * 2
        while time.monotonic() < t_end or len(delays) < 20:
            if time.monotonic() > t_end + 60:
                break
            t0 = time.perf_counter()
            seq = probe.send(*[c[:16] for c in small])
            while time.perf_counter() - t0 < 30.0:
                r = query(session, keys.lookup, lookup_payload, LookupReply, timeout=5.0)
                if r is not None and r.applied_through is not None and r.applied_through >= seq:
                    delays.append(time.perf_counter() - t0)
                    break
                # one poll per ms, not back to back: the map would spend its CPU answering them
                time.sleep(0.001)
            time.sleep(0.02)
        results["visibility"] = {"p50_ms": _pct(delays, 50) * 1e3, "p99_ms": _pct(delays, 99) * 1e3,
                                 "n": len(delays), "paced_transitions_per_s": paced_rate * BATCH}
        progress(f"visibility: p50 {results['visibility']['p50_ms']:.1f} ms, p99 "
                 f"{results['visibility']['p99_ms']:.1f} ms over {len(delays)} probes")
        pacer.send_signal(signal.SIGTERM)
        pacer.wait(60)
        results["map_final"] = _map_final(stats())
        probe.close()
        setup.close()
        if act_session is not session:
            act_session.close()
        session.close()
    finally:
        progress("stopping the services")
        for name in ("rawreply", "policy", "map", "router"):  # in this order, each given 30 s
            stop_processes(procs, [name], signal.SIGTERM, timeout=30.0)
        log.close()
    return results


def _start_spy(folder: str, name: str, pid: int, seconds: float):
    """py-spy (next to this Python, or on PATH) sampling every thread of `pid` for `seconds`, without
    pausing it (--nonblocking), into folder/<name>.txt as collapsed stacks (--format raw), idle
    frames included: where the answering process's threads are, waiting or not. None without py-spy."""
    import shutil

    exe = os.path.join(os.path.dirname(sys.executable), "py-spy")
    exe = exe if os.path.exists(exe) else shutil.which("py-spy")
    if exe is None:
        progress("--spy: no py-spy next to this Python or on PATH")
        return None
    os.makedirs(folder, exist_ok=True)
    return subprocess.Popen([exe, "record", "--nonblocking", "--threads", "--idle", "--format", "raw", "-r", "250",
                             "-d", str(max(1, int(seconds))), "-p", str(pid), "-o", os.path.join(folder, f"{name}.txt")],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def _map_final(final) -> dict:
    return {"transitions_applied": final.transitions_applied, "refits": final.refits,
            "batches_applied": final.batches_applied, "timing": final.timing,
            "last_refit_s": final.last_refit_s, "n_contexts": final.n_contexts,
            "memory_bytes": final.memory_bytes, "rejected": final.rejected_total}


def table(results: dict) -> str:
    lines = [f"machine: {results['machine']}; {results['seconds']} s per ingest run; batches of {BATCH} "
             f"transitions, {DIMS}-dim float32 states; loopback through one router",
             f"command: `{results.get('command', '')}`; commit {results.get('commit', '?')}; "
             f"started {results.get('started_utc', '?')} UTC; Python {results.get('python', '?')}; "
             + ", ".join(f"{k} {v}" for k, v in (results.get("versions") or {}).items()), "",
             "| publishers | applied/s (map service) | received/s | raw zenoh/s (same bytes) | raw + decode/validate /s "
             "| applied / raw | sent | applied | lost | map CPU us / transition | refit CPU s |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in results["ingest"]:
        lines.append(f"| {r['publishers']} | {r['applied_per_s']:,.0f} | {r['received_per_s']:,.0f} | "
                     f"{r['raw_per_s']:,.0f} | {r['raw_decode_per_s']:,.0f} | {r['ratio_to_raw']:.3f} | "
                     f"{r['sent']:,} | {r['applied']:,} | {r['lost']} | "
                     f"{r.get('map_cpu_us_per_transition', float('nan')):.2f} | {r.get('refit_cpu_s', float('nan')):.1f} |")
    a = results.get("act")
    if a is None:  # --ingest-only
        return "\n".join(lines + _map_lines(results))
    lines += ["", "| act query | p50 ms | p99 ms | achieved q/s | failures | answering process CPU us / query "
                  "| policy process CPU s/s |", "|---|---|---|---|---|---|---|"]
    route = results.get("act_route", "router")
    for k in ("raw_routed_idle_single", "raw_idle_single", "idle_single", "idle_batch64", "raw_ingest_single",
              "ingest_single", "ingest_batch64"):
        v = a.get(k)
        if v is None:
            continue
        name = (k.replace("raw_routed_", "raw zenoh queryable through the router, ")
                .replace("raw_", "raw zenoh queryable, ").replace("_", ", "))
        if k != "raw_routed_idle_single":
            name += f" ({route})"
        cpu = f"{v.get('policy_cpu_us_per_query', float('nan')):,.0f}"
        lines.append(f"| {name} | {v['p50_ms']:.3f} | {v['p99_ms']:.3f} | "
                     f"{v['achieved_qps']:,.0f} | {v['failures']} | {cpu} | {v.get('policy_cpu_per_s', float('nan')):.2f} |")
    for k in ("single", "batch64"):
        for phase in ("idle", "ingest"):
            if f"raw_{phase}_single" in a:
                raw = a[f"raw_{phase}_single"]
                lines.append(f"{phase}, {k}: p50 / p99 = {a[f'{phase}_{k}']['p50_ms'] / raw['p50_ms']:.1f}x / "
                             f"{a[f'{phase}_{k}']['p99_ms'] / raw['p99_ms']:.1f}x the raw zenoh queryable's")
    lines.append(f"\ningest during the loaded act runs: {a['ingest_rate_during']:,.0f} transitions/s")
    if "policy_observed_per_s" in a:
        lines.append(f"the policy meanwhile counted {a['policy_observed_per_s']:,.0f} transitions/s and skipped "
                     f"{a['policy_skipped_per_s']:,.0f}/s (policy options: {results.get('policy_args') or 'defaults'})")
    v = results["visibility"]
    lines.append(f"visibility (put -> lookup reports it applied): p50 {v['p50_ms']:.1f} ms, "
                 f"p99 {v['p99_ms']:.1f} ms over {v['n']} probes, while another publisher sends "
                 f"{v['paced_transitions_per_s']:,.0f} transitions/s")
    return "\n".join(lines + _map_lines(results))


def _map_lines(results: dict) -> list[str]:
    lines = [f"load average (1 min) at the start {results['load_average_start'][0]:.2f}, "
             f"at the end {results['load_average_end'][0]:.2f}"]
    m = results["map_final"]
    lines.append(f"map at the end: {m['transitions_applied']:,} transitions, {m['refits']} refits "
                 f"(last {m['last_refit_s']:.2f} s), {m['n_contexts']} contexts, {m['rejected']} rejected")
    t = m.get("timing") or {}
    if t and m.get("batches_applied"):
        per = {k: 1e6 * v / m["batches_applied"] for k, v in t.items()}
        total = sum(per.values())
        lines.append("map ingest thread, per applied batch of 256: " + ", ".join(
            f"{k[:-2]} {v:,.0f} us ({v / total:.0%})" for k, v in per.items()))
    return lines


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="classmap.bench.services")
    sub = parser.add_subparsers(dest="cmd")
    pub = sub.add_parser("publish")
    pub.add_argument("--connect", required=True)
    pub.add_argument("--mode", choices=["service", "raw"], required=True)
    pub.add_argument("--id", required=True)
    pub.add_argument("--seconds", type=float, default=5.0)
    pub.add_argument("--rate", type=float, default=0.0, help="batches/s (0: as fast as acks allow)")
    rr = sub.add_parser("rawreply")
    rr.add_argument("--connect", required=True)
    rr.add_argument("--key", required=True)
    rr.add_argument("--ready", required=True)
    rr.add_argument("--n-actions", type=int, default=1)
    rr.add_argument("--listen", default=None, help="run as a peer accepting direct links here")
    ro = sub.add_parser("router")
    ro.add_argument("--listen", required=True)
    rs = sub.add_parser("rawsub")
    rs.add_argument("--connect", required=True)
    rs.add_argument("--ready", required=True)
    rs.add_argument("--result", required=True)
    rs.add_argument("--decode", action="store_true", help="also decode + validate every batch")
    parser.add_argument("--seconds", type=float, default=5.0)
    parser.add_argument("--act-seconds", type=float, default=4.0)
    parser.add_argument("--publishers", nargs="+", default=None,
                        help="publisher counts of the ingest runs, e.g. 1,2,4,8 or 1 2 4 (default: 1,2,4; "
                             "1,2,4,8 from 8 cores on)")
    parser.add_argument("--refit-every", type=float, default=2.0)
    parser.add_argument("--max-points", type=int, default=2048)
    parser.add_argument("--ingest-only", action="store_true", help="only the ingest runs (no act, no visibility)")
    parser.add_argument("--visibility-rate", type=float, default=0.0,
                        help="transitions/s of the paced publisher during the visibility probes "
                             "(0: half the 1-publisher rate of this run)")
    parser.add_argument("--act-only", action="store_true",
                        help="no ingest runs: one publisher for --seconds, the first refit, then act and visibility")
    parser.add_argument("--act-route", choices=["direct", "router"], default="direct",
                        help="direct: the policy, the raw queryable and the act querier are zenoh peers linked "
                             "to each other (as `classmap up` runs policy and workers), plus one raw run "
                             "through the router for scale; router: all act queries through the router")
    parser.add_argument("--policy-args", default="", metavar="ARGS",
                        help="extra options of the policy service, e.g. '--observe-max-rate 10000 --observe-chunk 16'")
    parser.add_argument("--spy", default=None, metavar="DIR",
                        help="py-spy record (collapsed stacks, every thread, idle frames too) of the process "
                             "answering each act run into DIR/<run>.txt (py-spy next to this Python or on PATH)")
    parser.add_argument("--out", default=None, metavar="DIR",
                        help="folder for results.md, results.json and services.png (created if missing)")
    comp = sub.add_parser("components", help="in-process costs: decode, ContextMap.add and lookup")
    comp.add_argument("--seconds", type=float, default=5.0)
    comp.add_argument("--max-points", type=int, default=2048)
    comp.add_argument("--no-refit", dest="refit", action="store_false",
                      help="time lookups on the unfitted map (no contexts yet), as before")
    args = parser.parse_args(argv)
    if args.cmd == "components":
        print(json.dumps(components_main(args)))
        return 0
    if args.cmd == "publish":
        return publish_main(args)
    if args.cmd == "rawsub":
        return rawsub_main(args)
    if args.cmd == "rawreply":
        return rawreply_main(args)
    if args.cmd == "router":
        return router_main(args)
    try:
        args.publishers = publisher_counts(args.publishers) if args.publishers else default_publishers()
    except argparse.ArgumentTypeError as exc:
        parser.error(str(exc))
    args.argv = list(sys.argv[1:] if argv is None else argv)
    if args.out:
        os.makedirs(args.out, exist_ok=True)  # before the run: a bad path fails now, not after minutes
    progress(f"classmap.bench.services: nproc {os.cpu_count()}, publishers {args.publishers}, "
             f"{args.seconds:g} s per ingest measurement, load {os.getloadavg()[0]:.1f}")
    results = run_bench(args)
    results["load_average_end"] = os.getloadavg()
    results["wall_s"] = time.monotonic() - _T0
    text = table(results)
    if args.out:
        write_out(args.out, results, text)
    print(text)
    progress(f"done in {results['wall_s']:.0f} s" + (f"; results in {args.out}" if args.out else ""))
    return 0


def write_out(folder: str, results: dict, text: str) -> None:
    """results.md (the table), results.json (every number), services.log (the services' output)
    and services.png (with matplotlib) in `folder`."""
    import shutil

    with open(os.path.join(folder, "results.md"), "w") as f:
        f.write(text + "\n")
    with open(os.path.join(folder, "results.json"), "w") as f:
        json.dump(results, f, indent=1)
    if os.path.exists(results.get("log", "")):
        shutil.copyfile(results["log"], os.path.join(folder, "services.log"))
    try:
        plot(results, os.path.join(folder, "services.png"))
    except ImportError:
        progress("matplotlib missing: no services.png")


def plot(results: dict, path: str) -> None:
    """Ingest rates (map service vs raw zenoh) by publisher count; act p50/p99 against the raw queryable."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    ing = results.get("ingest") or []
    ax = axes[0]
    if ing:
        pubs = [r["publishers"] for r in ing]
        for key, label in (("applied_per_s", "map service, applied"), ("raw_decode_per_s", "raw + decode"),
                           ("raw_per_s", "raw zenoh")):
            ax.plot(pubs, [r[key] for r in ing], "o-", label=label)
        ax.axhline(200_000, color="grey", ls="--", lw=1, label="target 200k/s")
        ax.set_xscale("log", base=2)
        ax.set_yscale("log")
        ax.set_xticks(pubs, [str(p) for p in pubs])
        ax.legend(fontsize=8)
    ax.set_xlabel("publishers")
    ax.set_ylabel("transitions/s")
    ax.set_title("ingest")
    ax = axes[1]
    act = results.get("act") or {}
    names = [k for k in ("raw_idle_single", "idle_single", "idle_batch64", "raw_ingest_single", "ingest_single",
                         "ingest_batch64") if k in act]
    x = np.arange(len(names))
    ax.bar(x - 0.2, [act[k]["p50_ms"] for k in names], 0.4, label="p50")
    ax.bar(x + 0.2, [act[k]["p99_ms"] for k in names], 0.4, label="p99")
    ax.axhline(0.5, color="grey", ls=":", lw=1)
    ax.axhline(3.0, color="grey", ls="--", lw=1)
    ax.set_xticks(x, [k.replace("_", "\n", 1) for k in names], fontsize=7)
    ax.set_yscale("log")
    ax.set_ylabel("ms")
    ax.set_title("act latency at 1k queries/s (targets 0.5 / 3 ms)")
    ax.legend(fontsize=8)
    fig.suptitle(f"{results.get('machine', '')}, commit {results.get('commit', '?')}", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
