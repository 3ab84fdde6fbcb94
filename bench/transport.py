"""Do big zenoh messages survive a router intact? Fragmented vs unfragmented payloads.

Several publisher processes put self-checking payloads (sha256 + publisher id +
sequence number + random bytes) as fast as they can, BLOCK + RELIABLE, through one
`classmap router` to one subscriber process; the subscriber counts payloads that
arrive intact, damaged, out of order, and the holes in each publisher's sequence.
Payloads over zenoh's 64 KiB batch are fragmented; the run compares them with
payloads under it (MapClient keeps transition batches under 48 KiB because of this).

    python -m classmap.bench.transport --sizes 160000 48000 --publishers 4 --seconds 30
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import signal
import struct
import subprocess
import sys
import time


def _publish(endpoint: str, pub_id: int, size: int, seconds: float) -> None:
    import zenoh

    from classmap.sim_worker.client import open_session

    session = open_session(endpoint)
    pub = session.declare_publisher(f"bench/transport/{pub_id}", congestion_control=zenoh.CongestionControl.BLOCK,
                                    reliability=zenoh.Reliability.RELIABLE)
    deadline = time.monotonic() + 30
    while not pub.matching_status.matching and time.monotonic() < deadline:
        time.sleep(0.05)
    t0, n = time.monotonic(), 0
    while time.monotonic() - t0 < seconds:
        body = struct.pack("<II", pub_id, n) + os.urandom(size)
        pub.put(hashlib.sha256(body).digest() + body)
        n += 1
    print(json.dumps({"publisher": pub_id, "sent": n}), flush=True)
    session.close()


def _subscribe(endpoint: str, seconds: float) -> None:
    import zenoh

    from classmap.sim_worker.client import open_session

    session = open_session(endpoint)
    sub = session.declare_subscriber("bench/transport/*", zenoh.handlers.FifoChannel(1024))
    print("ready", flush=True)
    intact = damaged = 0
    seen: dict[int, list[int]] = {}
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        sample = sub.try_recv()
        if sample is None:
            time.sleep(0.001)
            continue
        data = sample.payload.to_bytes()
        if len(data) >= 40 and hashlib.sha256(data[32:]).digest() == data[:32]:
            intact += 1
            pub_id, n = struct.unpack("<II", data[32:40])
            seen.setdefault(pub_id, []).append(n)
        else:
            damaged += 1
    out_of_order = sum(sum(1 for a, b in zip(v, v[1:]) if b <= a) for v in seen.values())
    holes = sum(max(v) + 1 - len(set(v)) for v in seen.values())
    print(json.dumps({"intact": intact, "damaged": damaged, "out_of_order": out_of_order, "holes": holes}),
          flush=True)
    session.close()


def run_case(size: int, publishers: int, seconds: float) -> dict:
    from classmap.services.up import free_endpoint, service_command

    endpoint = free_endpoint()
    py = sys.executable
    router = subprocess.Popen(service_command("router", "--listen", endpoint), stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL, start_new_session=True)
    procs = []
    try:
        sub = subprocess.Popen([py, "-m", "classmap.bench.transport", "--role", "sub", "--endpoint", endpoint,
                                "--seconds", str(seconds + 15)], stdout=subprocess.PIPE, text=True)
        procs.append(sub)
        assert sub.stdout.readline().strip() == "ready"
        pubs = [subprocess.Popen([py, "-m", "classmap.bench.transport", "--role", "pub", "--endpoint", endpoint,
                                  "--id", str(i), "--size", str(size), "--seconds", str(seconds)],
                                 stdout=subprocess.PIPE, text=True) for i in range(publishers)]
        procs += pubs
        sent = sum(json.loads(p.communicate(timeout=seconds + 60)[0].strip().splitlines()[-1])["sent"]
                   for p in pubs)
        got = json.loads(sub.communicate(timeout=60)[0].strip().splitlines()[-1])
        return {"payload_bytes": size, "publishers": publishers, "sent": sent, **got}
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
        router.send_signal(signal.SIGTERM)
        router.wait(20)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[160_000, 48_000])
    ap.add_argument("--publishers", type=int, default=4)
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--role", choices=["main", "pub", "sub"], default="main", help=argparse.SUPPRESS)
    ap.add_argument("--endpoint", help=argparse.SUPPRESS)
    ap.add_argument("--id", type=int, default=0, help=argparse.SUPPRESS)
    ap.add_argument("--size", type=int, default=0, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.role == "pub":
        _publish(args.endpoint, args.id, args.size, args.seconds)
        return 0
    if args.role == "sub":
        _subscribe(args.endpoint, args.seconds)
        return 0
    rows = []
    for size in args.sizes:
        print(f"# {args.publishers} publishers x {size} B payloads for {args.seconds:.0f} s ...", flush=True)
        rows.append(run_case(size, args.publishers, args.seconds))
    print("| payload | publishers | sent | intact | damaged | out of order | holes |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for r in rows:
        print(f"| {r['payload_bytes']:,} B | {r['publishers']} | {r['sent']:,} | {r['intact']:,} | "
              f"{r['damaged']:,} | {r['out_of_order']:,} | {r['holes']:,} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
