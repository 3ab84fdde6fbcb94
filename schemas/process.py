"""Process exit for commands that own native threads (zenoh, warp).

Shared by the services' command line and the sim worker (which must not import
the services), so it lives beside the wire protocol, with no heavy imports.
"""
from __future__ import annotations

import os
import sys
import traceback
from typing import Callable


def run_then_exit(entry: Callable[[], int | None]) -> None:
    """Run ``entry() -> int`` and leave the process without interpreter finalisation.

    zenoh and warp own native threads; if one of them (or a daemon thread blocked in
    zenoh) touches the interpreter while it finalises, CPython ends that thread with
    a forced unwind through Rust frames and the process aborts (SIGABRT, "FATAL:
    exception not rethrown") after having shut down cleanly. A command that has
    closed its session and written what it must by the time ``entry`` returns
    loses nothing by flushing stdio and calling `os._exit`, and keeps its status.
    """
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
