"""Process exit for commands that own native threads (zenoh, warp).

Shared by the services' command line and the sim worker (which must not import
the services), so it lives beside the wire protocol, with no heavy imports.
"""
from __future__ import annotations

import os
import sys
import traceback
from typing import Callable


MALLOC_ARENAS = 2  # glibc malloc arenas per process (its default is 8 per core)
_M_ARENA_MAX = -8  # mallopt's parameter number (malloc.h)
MMAP_THRESHOLD = 256 * 1024  # bytes: larger blocks get pages of their own, returned when freed
_M_MMAP_THRESHOLD = -3


def limit_malloc_arenas(n: int = MALLOC_ARENAS) -> bool:
    """Cap glibc's malloc arenas at ``n`` for this process (the same as MALLOC_ARENA_MAX=n),
    unless MALLOC_ARENA_MAX is set already. Returns whether the cap was set.

    A service's threads (zenoh's, ingest, refit hand-over, replies) each get an arena of
    their own by default; the tens of MB a thread builds and drops then stay behind in
    its arena, fragmented between live blocks, where malloc_trim cannot return them. In
    the soak the map stepped up 95 MB and kept it when its contexts went from 5 to 53;
    with two arenas the same step was 25 MB, the model's own growth (bench/RESULTS_soak.md,
    runs 10 and 11). Call it before the process starts threads; a no-op off glibc.
    """
    if "MALLOC_ARENA_MAX" in os.environ:
        return False
    try:
        import ctypes

        return bool(ctypes.CDLL("libc.so.6").mallopt(_M_ARENA_MAX, int(n)))
    except (OSError, AttributeError):
        return False


def fix_mmap_threshold(nbytes: int = MMAP_THRESHOLD) -> bool:
    """Give every malloc block above ``nbytes`` its own pages (mmap), returned to the system when
    it is freed, for this process (as MALLOC_MMAP_THRESHOLD_=nbytes), unless
    MALLOC_MMAP_THRESHOLD_ is set already. Returns whether it was set.

    glibc's threshold is dynamic by default: each freed mmapped block raises it to that block's
    size (up to 32 MB), so after the first large transient, arrays of up to that size come from
    the heap, where the live blocks between them keep their pages resident after they are freed.
    A service's large transients (a refit's hand-over and contexts, snapshots, relabelling) then
    left its resident memory at its high-water mark: in the soak the map grew 1.24x after warm-up
    with the dynamic threshold and 1.08x with this one (bench/RESULTS_soak.md, runs 13 and 14),
    at no measurable cost per transition. A fixed threshold also turns the dynamic one off."""
    if "MALLOC_MMAP_THRESHOLD_" in os.environ:
        return False
    try:
        import ctypes

        return bool(ctypes.CDLL("libc.so.6").mallopt(_M_MMAP_THRESHOLD, int(nbytes)))
    except (OSError, AttributeError):
        return False


def tune_malloc() -> None:
    """A long-running process's malloc settings: capped arenas and a fixed mmap threshold. Call it
    before the process starts threads (spawned children call it again: settings are per process)."""
    limit_malloc_arenas()
    fix_mmap_threshold()


def run_then_exit(entry: Callable[[], int | None]) -> None:
    """Run ``entry() -> int`` and leave the process without interpreter finalisation.

    zenoh and warp own native threads; if one of them (or a daemon thread blocked in
    zenoh) touches the interpreter while it finalises, CPython ends that thread with
    a forced unwind through Rust frames and the process aborts (SIGABRT, "FATAL:
    exception not rethrown") after having shut down cleanly. A command that has
    closed its session and written what it must by the time ``entry`` returns
    loses nothing by flushing stdio and calling `os._exit`, and keeps its status.
    The process's malloc is tuned first (`tune_malloc`: capped arenas, fixed mmap threshold).
    """
    tune_malloc()
    try:
        code = entry()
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
    os._exit(int(code or 0))
