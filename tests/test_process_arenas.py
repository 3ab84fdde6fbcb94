"""Commands run through run_then_exit get at most MALLOC_ARENAS glibc malloc arenas, however many
threads allocate (counted from glibc's own malloc_info report in a real child process)."""
import os
import subprocess
import sys

import pytest

from classmap.schemas.process import MALLOC_ARENAS

CHILD = r"""
import ctypes, sys, threading
from classmap.schemas.process import run_then_exit

def entry():
    # all six threads alive at once, each holding malloc'd blocks (1 kB: below the mmap threshold
    # and above Python's small-object allocator), so none can take over an arena a finished
    # thread left behind
    together = threading.Barrier(6)

    def work():
        blocks = [bytearray(1000) for _ in range(200)]
        together.wait(30)
        del blocks
    threads = [threading.Thread(target=work) for _ in range(6)]
    for t in threads: t.start()
    for t in threads: t.join()
    libc = ctypes.CDLL("libc.so.6")
    libc.fopen.restype = ctypes.c_void_p
    libc.fopen.argtypes = [ctypes.c_char_p, ctypes.c_char_p]
    libc.malloc_info.argtypes = [ctypes.c_int, ctypes.c_void_p]
    libc.fclose.argtypes = [ctypes.c_void_p]
    f = libc.fopen(sys.argv[1].encode(), b"w")
    libc.malloc_info(0, f)
    libc.fclose(f)
    return 0

run_then_exit(entry)
"""


def arenas(tmp_path, env_extra):
    report = tmp_path / "malloc_info.xml"
    env = {k: v for k, v in os.environ.items() if k != "MALLOC_ARENA_MAX"} | env_extra
    subprocess.run([sys.executable, "-c", CHILD, str(report)], check=True, timeout=120, env=env)
    return report.read_text().count("<heap nr=")


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc malloc arenas (Linux)")
def test_threads_share_the_capped_arenas(tmp_path):
    assert arenas(tmp_path, {}) <= MALLOC_ARENAS
    # the probe itself: with the limit raised by the user, the same threads get arenas of their own
    assert arenas(tmp_path, {"MALLOC_ARENA_MAX": "8"}) > MALLOC_ARENAS


RETURNS = r"""
import sys
from classmap.schemas.process import run_then_exit

def rss():
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * 4096

def entry():
    # a large transient freed once (it raises glibc's dynamic threshold to its size), then 3 MB
    # arrays with small live blocks between them (as a service's heap holds), all freed
    first = bytearray(8 << 20)
    del first
    big, small = [], []
    for _ in range(30):
        big.append(bytearray(3 << 20))
        small.append(bytearray(3000))
    full = rss()
    del big
    with open(sys.argv[1], "w") as f:
        f.write(str((full - rss()) / (90 << 20)))
    return 0

run_then_exit(entry)
"""


def returned_fraction(tmp_path, env_extra):
    report = tmp_path / "returned.txt"
    env = {k: v for k, v in os.environ.items() if k != "MALLOC_MMAP_THRESHOLD_"} | env_extra
    subprocess.run([sys.executable, "-c", RETURNS, str(report)], check=True, timeout=120, env=env)
    return float(report.read_text())


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc malloc (Linux)")
def test_freed_large_blocks_go_back_to_the_system(tmp_path):
    # run_then_exit fixes the mmap threshold: the freed 3 MB blocks leave the resident set
    assert returned_fraction(tmp_path, {}) > 0.9
    # the probe itself: with blocks of this size on the heap (a 32 MB threshold, where glibc's
    # dynamic one can climb), the same frees leave them resident
    assert returned_fraction(tmp_path, {"MALLOC_MMAP_THRESHOLD_": str(32 << 20)}) < 0.2
