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
import ctypes, sys
from classmap.schemas.process import run_then_exit

class MallInfo2(ctypes.Structure):
    _fields_ = [(name, ctypes.c_size_t) for name in ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks",
                                                     "fsmblks", "uordblks", "fordblks", "keepcost")]

libc = ctypes.CDLL("libc.so.6")
libc.mallinfo2.restype = MallInfo2

def rss():
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * 4096

def entry():
    # a large transient freed once (it raises glibc's dynamic threshold to its size), then 3 MB
    # arrays with live 64 kB blocks between them (as a service's heap holds), all freed; the
    # separators are below both thresholds (heap blocks either way) and large enough that no
    # hole left by the interpreter's start can take them instead of the heap's top
    first = bytearray(8 << 20)
    del first
    mapped0 = libc.mallinfo2().hblkhd
    big, small = [], []
    for _ in range(30):
        big.append(bytearray(3 << 20))
        small.append(bytearray(64 << 10))
    # where malloc put the 3 MB blocks: pages of their own (mmap) or the heap
    mapped = (libc.mallinfo2().hblkhd - mapped0) / (90 << 20)
    full = rss()
    del big
    with open(sys.argv[1], "w") as f:
        f.write(f"{(full - rss()) / (90 << 20)} {mapped}")
    return 0

run_then_exit(entry)
"""


def returned_fraction(tmp_path, env_extra):
    """(share of the freed 3 MB blocks' bytes that left the resident set, share malloc had mmapped)."""
    report = tmp_path / "returned.txt"
    env = {k: v for k, v in os.environ.items() if k != "MALLOC_MMAP_THRESHOLD_"} | env_extra
    subprocess.run([sys.executable, "-c", RETURNS, str(report)], check=True, timeout=120, env=env)
    returned, mapped = (float(x) for x in report.read_text().split())
    return returned, mapped


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc malloc (Linux)")
def test_freed_large_blocks_go_back_to_the_system(tmp_path):
    # run_then_exit fixes the mmap threshold: the 3 MB blocks get pages of their own, and freed,
    # they leave the resident set
    returned, mapped = returned_fraction(tmp_path, {})
    assert mapped > 0.9 and returned > 0.9
    # the probe itself: with a 32 MB threshold (where glibc's dynamic one can climb) the blocks are
    # on the heap, and the same frees leave them resident. Its threshold is checked first: a child
    # whose setting did not take (once under pytest: 99.8 % "returned") fails here, not below
    returned, mapped = returned_fraction(tmp_path, {"MALLOC_MMAP_THRESHOLD_": str(32 << 20)})
    assert mapped < 0.1, f"the control's 3 MB blocks were mmapped ({mapped:.0%}): its threshold did not take"
    assert returned < 0.2
